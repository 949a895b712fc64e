//! `delaytrack simulate`: the Monte Carlo run of the delay-aware consensus filter (eq. 12-13)
//! over the scenario's trials, writing the output folder (`scenario.json`, `truth.csv`,
//! `estimates.csv`, `measurements.csv`, `mse.csv`, `summary.json`, with FDI `fdi.csv` and
//! `fdi_mse.csv`).

use std::path::Path;
use std::time::Instant;

use serde::Serialize;

use super::fdi_summary::{FdiAcc, FdiSummary};
use super::{resolve_gains, CommandError, Ui};
use crate::io::output::{self, ResolvedScenarioJson, SeriesWriters};
use crate::math::fdi::FdiSetup;
use crate::math::filter::DelayCompensation;
use crate::math::gain::ResolvedGains;
use crate::run::scenario::Scenario;
use crate::run::simulation::ci95;
use crate::run::simulation::{self, steady_state_start, tail_mean};

/// `summary.json` of `simulate`.
#[derive(Debug, Clone, Serialize)]
pub struct SimulationSummary {
    pub scenario: String,
    pub gains_method: String,
    pub steps: u64,
    pub trials: u64,
    pub steady_state_mse: f64,
    /// Half-width of the 95% confidence interval of `steady_state_mse` over the trials.
    pub steady_state_mse_ci95: f64,
    pub final_mse: f64,
    pub rho_delay_free: f64,
    pub rho_augmented: f64,
    pub stable: bool,
    /// How `rho_augmented` was computed (dense, or Krylov-Schur on the sparse operator for large N).
    pub rho_method: String,
    pub taubar: usize,
    pub max_delay: usize,
    /// Fault detection and isolation, when the scenario enables it or injects faults.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fdi: Option<FdiSummary>,
    /// Under a link model: the model and what `rho_augmented` means for it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub links: Option<LinksSummary>,
    pub elapsed_s: f64,
}

/// `summary.json`'s `links` object (only under a link model, [`crate::run::link_model`]).
#[derive(Debug, Clone, Serialize)]
pub struct LinksSummary {
    pub model: crate::run::link_model::LinkModel,
    /// Whether `rho_augmented` (with the delays `taubar_ij`) certifies this run's filter.
    pub certified_by_rho_augmented: bool,
    pub note: String,
}

impl LinksSummary {
    pub fn of(sc: &Scenario) -> Option<Self> {
        use crate::run::link_model::Processing;
        let m = sc.links;
        if m.is_fixed() {
            return None;
        }
        let (certified, note) = match (m.processing, m.drop > 0.0) {
            (Processing::Hold, false) => {
                (true, "hold without loss is the fixed-delay filter with taubar_ij: rho_augmented certifies it".into())
            }
            (Processing::Hold, true) => {
                (false, "hold with losses: the lag grows over a loss run; no certificate, Monte Carlo only".into())
            }
            (Processing::OnArrival, false) => (
                false,
                "on-arrival: a switched loop with lags in [tau_min_ij, taubar_ij]; rho_augmented is one frozen pattern (every link at taubar_ij), not a certificate; see `delaytrack links`".into(),
            ),
            (Processing::OnArrival, true) => {
                (false, "on-arrival with losses: unbounded lags; no certificate, Monte Carlo only".into())
            }
        };
        Some(LinksSummary { model: m, certified_by_rho_augmented: certified, note })
    }
}

/// A finished Monte Carlo run: its summary, the MSE series, and trial 0 in full.
#[derive(Debug, Clone)]
pub struct SimulationRun {
    pub summary: SimulationSummary,
    pub mse: Vec<f64>,
    pub trial0: simulation::TrialResult,
    pub gains: ResolvedGains,
}

/// `delaytrack simulate`: Monte Carlo over the trials, writing the output folder.
pub fn simulate(sc: &Scenario, out: &Path, ui: Ui) -> Result<SimulationSummary, CommandError> {
    let gains = resolve_gains(sc, ui)?;
    Ok(simulate_with(sc, gains, out, ui)?.summary)
}

/// [`simulate`] with gains already resolved, returning the series too.
pub fn simulate_with(sc: &Scenario, gains: ResolvedGains, out: &Path, ui: Ui) -> Result<SimulationRun, CommandError> {
    let t0 = Instant::now();
    // with matrix weights in the gains file the filters run them (and the radii are theirs)
    let sc = &*sc.with_weights_of(&gains);
    let cl = sc.system.closed_loop(gains.K.clone())?;
    let (rho_augmented, rho_delay_free) = match &sc.system.matrix_weights {
        Some(W) => matrix_weight_radii(sc, &gains.K, W)?,
        None => (
            match crate::math::gain::local::cached_rho(&sc.system, &gains) {
                Some(r) => r,
                None => cl.rho_augmented(&sc.system.delays)?,
            },
            cl.rho_delay_free()?,
        ),
    };
    if sc.system.matrix_weights.is_some() && sc.fdi.enabled {
        return Err(CommandError::Input(
            "fdi.enabled: fault detection is set up from the scalar-weight steady state; the gains file carries matrix weights".into(),
        ));
    }
    let mut w = SeriesWriters::create(out)?;
    output::write_json(&out.join("scenario.json"), &ResolvedScenarioJson::new(sc, &gains.K))?;
    let pb = ui.bar(sc.trials, "Monte Carlo trials");
    let mut mse = vec![0.0; sc.steps as usize + 1];
    let ss = steady_state_start(sc.steps);
    let mut per_trial_ss = Vec::with_capacity(sc.trials as usize);
    let mut trial0 = None;
    // FDI: set up once (S_i from the predicted steady state); an error is fatal only when enabled
    if sc.system.matrix_weights.is_some() && !sc.faults.is_empty() {
        tracing::warn!(
            "matrix consensus weights: no FDI comparison of the faults (set up from the scalar-weight steady state)"
        );
    }
    let setup = if sc.fdi.enabled || (!sc.faults.is_empty() && sc.system.matrix_weights.is_none()) {
        match FdiSetup::new(&sc.system, &sc.fdi, &gains.K) {
            Ok(s) => Some(s),
            Err(e) if sc.fdi.enabled => return Err(e.into()),
            Err(e) => {
                tracing::warn!("{e}: no FDI comparison");
                None
            }
        }
    } else {
        None
    };
    let mut fdi_csv = match sc.fdi.enabled {
        true => Some(output::CsvWriter::for_rows::<output::FdiRow>(&out.join("fdi.csv"))?),
        false => None,
    };
    let mut fdi_acc = setup.clone().map(|s| FdiAcc::new(sc, s));
    // trials run in parallel (rayon), a chunk at a time so memory stays bounded; each trial's
    // seeds depend on its number only, and everything below (files, sums) goes in trial order,
    // so the output is the same bytes as a sequential run
    let run_one = |trial: u64| -> Result<_, CommandError> {
        let inputs = simulation::TrialInputs::generate(sc, trial);
        let mut filters = simulation::make_filters_with(
            sc,
            &gains.K,
            DelayCompensation::Exact,
            setup.as_ref().filter(|_| sc.fdi.enabled),
        );
        let (xhat, status) = simulation::run_trial_filters(sc, trial, &mut filters, &inputs.y)?;
        Ok((trial, inputs, xhat, status))
    };
    let chunk = 2 * rayon::current_num_threads() as u64;
    let chunks = (0..sc.trials).step_by(chunk.max(1) as usize).map(|c0| {
        use rayon::prelude::*;
        (c0..(c0 + chunk).min(sc.trials)).into_par_iter().map(run_one).collect::<Result<Vec<_>, _>>()
    });
    for done in chunks {
        for (trial, inputs, xhat, status) in done? {
            let mse_k = simulation::mse_per_step(&inputs.truth, &xhat);
            if let Some(w) = &mut fdi_csv {
                for (k0, sk) in status.iter().enumerate() {
                    output::write_fdi_step(w, trial, k0 as u64 + 1, sk)?;
                }
            }
            if let Some(a) = &mut fdi_acc {
                a.add_trial(sc, &gains.K, trial, &inputs, (&xhat, &status))?;
            }
            let r = simulation::TrialResult { inputs, xhat, mse: mse_k };
            w.write_trial(trial, &r.inputs.truth, &r.inputs.y, &sc.system.graph, &r.xhat)?;
            for (m, v) in mse.iter_mut().zip(&r.mse) {
                *m += v;
            }
            per_trial_ss.push(tail_mean(&r.mse, ss));
            if trial == 0 {
                trial0 = Some(r);
            }
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    w.finish()?;
    if let Some(w) = fdi_csv {
        w.finish()?;
    }
    let fdi = fdi_acc.map(|a| a.finish(sc, &gains.K, out)).transpose()?;
    for m in &mut mse {
        *m /= sc.trials as f64;
    }
    output::write_mse(&out.join("mse.csv"), &mse)?;
    let steady_state_mse = tail_mean(&mse, ss);
    let summary = SimulationSummary {
        scenario: sc.name.clone(),
        gains_method: gains.record.method.clone(),
        steps: sc.steps,
        trials: sc.trials,
        steady_state_mse,
        steady_state_mse_ci95: ci95(&per_trial_ss),
        final_mse: mse[sc.steps as usize],
        rho_delay_free,
        rho_augmented,
        stable: rho_augmented < 1.0,
        rho_method: if sc.system.matrix_weights.is_some() {
            format!(
                "dense eigen-solve of the matrix-weight error recursion, order {}",
                cl.minimal_order(&sc.system.delays)
            )
        } else if cl.dense_for(&sc.system.delays) {
            format!("dense eigen-solve, order {}", cl.minimal_order(&sc.system.delays))
        } else {
            format!("Krylov-Schur on the block-sparse step operator, order {}", cl.minimal_order(&sc.system.delays))
        },
        taubar: sc.system.delays.taubar(),
        max_delay: sc.system.delays.max_delay(),
        fdi,
        links: LinksSummary::of(sc),
        elapsed_s: t0.elapsed().as_secs_f64(),
    };
    output::write_json(&out.join("summary.json"), &summary)?;
    let trial0 = trial0.ok_or_else(|| CommandError::Input("trials must be at least 1".into()))?;
    Ok(SimulationRun { summary, mse, trial0, gains })
}

/// `(rho_augmented, rho_delay_free)` with matrix weights `W`: the dense spectral radius of the
/// homogeneous error recursion with `A_ij = (I - K_i D_i) W_ij F^(tau_ij+1)`
/// ([`crate::math::prediction::MsePredictor::augmented_matrix_weights`]) for the scenario's delays
/// and for none.
pub fn matrix_weight_radii(
    sc: &Scenario,
    K: &[nalgebra::Matrix6<f64>],
    W: &crate::math::system::MatrixWeights,
) -> Result<(f64, f64), CommandError> {
    use crate::math::prediction::MsePredictor;
    let zero = crate::math::network::Delays::constant(&sc.system.graph, 0, 0)
        .map_err(|e| CommandError::Input(e.to_string()))?;
    let radius = |d: &crate::math::network::Delays| -> Result<f64, CommandError> {
        let fail = |e: String| CommandError::Input(format!("matrix consensus weights: {e}"));
        let p = MsePredictor::with_weights(&sc.system, d, &sc.system.W).map_err(|e| fail(e.to_string()))?;
        let A = p.augmented_matrix_weights(K, W).map_err(|e| fail(e.to_string()))?;
        crate::math::linalg::spectral_radius(&A).map_err(|e| fail(e.to_string()))
    };
    Ok((radius(&sc.system.delays)?, radius(&zero)?))
}
