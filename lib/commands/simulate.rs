//! `delaytrack simulate`: the Monte Carlo run of the delay-aware consensus filter (eq. 12-13)
//! over the scenario's trials, writing the output folder (`scenario.json`, `truth.csv`,
//! `estimates.csv`, `measurements.csv`, `mse.csv`, `summary.json`, with FDI `fdi.csv` and
//! `fdi_mse.csv`).

use std::path::Path;
use std::time::Instant;

use indicatif::ProgressBar;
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

/// A finished Monte Carlo run: its summary, the MSE series, and trial 0 in full when asked for
/// ([`simulate_with_trial0`]).
#[derive(Debug, Clone)]
pub struct SimulationRun {
    pub summary: SimulationSummary,
    pub mse: Vec<f64>,
    pub trial0: Option<simulation::TrialResult>,
    pub gains: ResolvedGains,
}

/// `delaytrack simulate`: Monte Carlo over the trials, writing the output folder.
pub fn simulate(sc: &Scenario, out: &Path, ui: Ui) -> Result<SimulationSummary, CommandError> {
    let gains = resolve_gains(sc, ui)?;
    Ok(simulate_with(sc, gains, out, ui)?.summary)
}

/// [`simulate`] with gains already resolved, returning the mean MSE series too. Each trial
/// streams its rows to the files as it steps, so the memory per trial does not grow with the
/// run's length (only the mean MSE series does, 8 bytes a step); fault detection's comparison
/// (faults injected) holds each trial whole.
pub fn simulate_with(sc: &Scenario, gains: ResolvedGains, out: &Path, ui: Ui) -> Result<SimulationRun, CommandError> {
    simulate_run(sc, gains, out, ui, false)
}

/// [`simulate_with`], also returning trial 0 in full (truth, measurements, estimates).
pub fn simulate_with_trial0(
    sc: &Scenario,
    gains: ResolvedGains,
    out: &Path,
    ui: Ui,
) -> Result<SimulationRun, CommandError> {
    simulate_run(sc, gains, out, ui, true)
}

fn simulate_run(
    sc: &Scenario,
    gains: ResolvedGains,
    out: &Path,
    ui: Ui,
    keep_trial0: bool,
) -> Result<SimulationRun, CommandError> {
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
    let fdi_filters = setup.as_ref().filter(|_| sc.fdi.enabled);
    let mut sums = TrialSums { mse: &mut mse, per_trial_ss: &mut per_trial_ss, ss };
    let trial0;
    if let Some(acc) = &mut fdi_acc {
        let files = (&mut w, &mut fdi_csv);
        trial0 = run_whole_trials(sc, &gains, fdi_filters, acc, files, &mut sums, &pb, keep_trial0)?;
    } else {
        let files = TrialFiles { series: w, fdi: fdi_csv };
        let (files, kept) = stream_trials(sc, &gains, fdi_filters, out, files, &mut sums, &pb, keep_trial0)?;
        (w, fdi_csv, trial0) = (files.series, files.fdi, kept);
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
    Ok(SimulationRun { summary, mse, trial0, gains })
}

/// What every trial adds to the run: its squared error per step to the sum `mse` (in trial
/// order, so the bits are those of a sequential run) and its steady-state mean.
struct TrialSums<'a> {
    mse: &'a mut Vec<f64>,
    per_trial_ss: &'a mut Vec<f64>,
    ss: usize,
}

/// Trials run in parallel a group at a time; each trial's seeds depend on its number only.
fn group_size() -> u64 {
    (2 * rayon::current_num_threads() as u64).max(1)
}

/// The trials held whole, as fault detection's comparison needs them (it reruns each trial
/// with and without faults and FDI): a group of trials at a time, in parallel (rayon), and
/// everything after (files, sums) in trial order, so the output is the same bytes as a
/// sequential run.
#[allow(clippy::too_many_arguments)]
fn run_whole_trials(
    sc: &Scenario,
    gains: &ResolvedGains,
    fdi: Option<&FdiSetup>,
    acc: &mut FdiAcc,
    (w, fdi_csv): (&mut SeriesWriters, &mut Option<output::CsvWriter>),
    sums: &mut TrialSums,
    pb: &ProgressBar,
    keep_trial0: bool,
) -> Result<Option<simulation::TrialResult>, CommandError> {
    let run_one = |trial: u64| -> Result<_, CommandError> {
        let inputs = simulation::TrialInputs::generate(sc, trial);
        let mut filters = simulation::make_filters_with(sc, &gains.K, DelayCompensation::Exact, fdi);
        let (xhat, status) = simulation::run_trial_filters(sc, trial, &mut filters, &inputs.y)?;
        Ok((trial, inputs, xhat, status))
    };
    let chunk = group_size();
    let chunks = (0..sc.trials).step_by(chunk as usize).map(|c0| {
        use rayon::prelude::*;
        (c0..(c0 + chunk).min(sc.trials)).into_par_iter().map(run_one).collect::<Result<Vec<_>, _>>()
    });
    let mut trial0 = None;
    for done in chunks {
        for (trial, inputs, xhat, status) in done? {
            let mse_k = simulation::mse_per_step(&inputs.truth, &xhat);
            if let Some(w) = fdi_csv.as_mut() {
                for (k0, sk) in status.iter().enumerate() {
                    output::write_fdi_step(w, trial, k0 as u64 + 1, sk)?;
                }
            }
            acc.add_trial(sc, &gains.K, trial, &inputs, (&xhat, &status))?;
            let r = simulation::TrialResult { inputs, xhat, mse: mse_k };
            w.write_trial(trial, &r.inputs.truth, &r.inputs.y, &sc.system.graph, &r.xhat)?;
            for (m, v) in sums.mse.iter_mut().zip(&r.mse) {
                *m += v;
            }
            sums.per_trial_ss.push(tail_mean(&r.mse, sums.ss));
            if trial == 0 && keep_trial0 {
                trial0 = Some(r);
            }
            pb.inc(1);
        }
    }
    Ok(trial0)
}

/// The files a trial's rows go to: the output's own for the first trial of a group, parts for
/// the others (appended in trial order when the group ends).
struct TrialFiles {
    series: SeriesWriters,
    fdi: Option<output::CsvWriter>,
}

impl TrialFiles {
    fn part_prefix(out: &Path, trial: u64) -> std::path::PathBuf {
        out.join(format!(".part-{trial}-"))
    }

    fn parts(out: &Path, trial: u64, fdi: bool) -> Result<Self, CommandError> {
        let prefix = Self::part_prefix(out, trial);
        let fdi_part = std::path::PathBuf::from(format!("{}fdi.csv", prefix.display()));
        Ok(TrialFiles {
            series: SeriesWriters::create_parts(&prefix)?,
            fdi: if fdi { Some(output::CsvWriter::create_part(&fdi_part)?) } else { None },
        })
    }

    /// Appends the parts of a later trial and removes them.
    fn append(&mut self, parts: TrialFiles, out: &Path, trial: u64) -> Result<(), CommandError> {
        self.series.append(parts.series)?;
        if let (Some(w), Some(p)) = (self.fdi.as_mut(), parts.fdi) {
            p.finish()?;
            w.append(&std::path::PathBuf::from(format!("{}fdi.csv", Self::part_prefix(out, trial).display())))?;
        }
        Ok(())
    }
}

/// One trial stepping through its steps, its rows streamed to its files.
struct TrialCursor<'a> {
    trial: u64,
    sc: &'a Scenario,
    stream: simulation::TrialStream,
    runner: simulation::TrialRunner<Vec<crate::math::filter::SensorFilter>>,
    files: TrialFiles,
    tail: simulation::TailMean,
    /// Trial 0 in full, when asked for.
    kept: Option<simulation::TrialResult>,
}

impl<'a> TrialCursor<'a> {
    /// Trial `trial` at step 0 (written); also its squared error at step 0.
    fn new(
        sc: &'a Scenario,
        gains: &ResolvedGains,
        fdi: Option<&FdiSetup>,
        trial: u64,
        mut files: TrialFiles,
        keep: bool,
    ) -> Result<(Self, f64), CommandError> {
        let filters = simulation::make_filters_with(sc, &gains.K, DelayCompensation::Exact, fdi);
        let stream = simulation::TrialStream::new(sc, trial);
        let x_0 = stream.x_0();
        let xs = vec![sc.system.xhat_0; sc.n()];
        files.series.write_start(trial, &x_0, &xs)?;
        let mse_0 = simulation::mse_per_step(&[x_0], std::slice::from_ref(&xs))[0];
        let mut tail = simulation::TailMean::new(steady_state_start(sc.steps));
        tail.push(mse_0);
        let kept = keep.then(|| simulation::TrialResult {
            inputs: simulation::TrialInputs { truth: vec![x_0], y: Vec::new() },
            xhat: vec![xs],
            mse: vec![mse_0],
        });
        let runner = simulation::TrialRunner::for_trial(sc, trial, filters);
        Ok((TrialCursor { trial, sc, stream, runner, files, tail, kept }, mse_0))
    }

    /// Up to `steps` more steps, written: their squared errors.
    fn advance(&mut self, steps: u64) -> Result<Vec<f64>, CommandError> {
        let mut mse = Vec::with_capacity(steps as usize);
        for _ in 0..steps {
            let Some(s) = self.stream.next_step() else { break };
            let (xs, status) = self.runner.step(&s.y)?;
            self.files.series.write_step(self.trial, s.k, (&s.x, &s.y), &self.sc.system.graph, &xs)?;
            if let Some(w) = self.files.fdi.as_mut() {
                output::write_fdi_step(w, self.trial, s.k, &status)?;
            }
            let m = simulation::mse_per_step(&[s.x], std::slice::from_ref(&xs))[0];
            self.tail.push(m);
            mse.push(m);
            if let Some(r) = self.kept.as_mut() {
                r.inputs.truth.push(s.x);
                r.inputs.y.push(s.y);
                r.xhat.push(xs);
                r.mse.push(m);
            }
        }
        Ok(mse)
    }
}

/// Steps every trial of a group takes before the group's squared errors are summed.
const STREAM_BLOCK: u64 = 256;

/// The trials streamed: a group at a time, the group's trials stepping in parallel (rayon) a
/// block of steps at a time, each writing its rows as it goes (the group's first trial into the
/// output's files, the others into parts appended in trial order when the group ends) and its
/// squared errors added in trial order, so the output is the same bytes as a sequential run.
#[allow(clippy::too_many_arguments)]
fn stream_trials(
    sc: &Scenario,
    gains: &ResolvedGains,
    fdi: Option<&FdiSetup>,
    out: &Path,
    files: TrialFiles,
    sums: &mut TrialSums,
    pb: &ProgressBar,
    keep_trial0: bool,
) -> Result<(TrialFiles, Option<simulation::TrialResult>), CommandError> {
    use rayon::prelude::*;
    let mut trial0 = None;
    let mut main = Some(files);
    let group = group_size();
    for g0 in (0..sc.trials).step_by(group as usize) {
        let trials = g0..(g0 + group).min(sc.trials);
        let mut cursors = Vec::with_capacity(group as usize);
        for t in trials.clone() {
            let f = match main.take() {
                Some(f) => f,
                None => TrialFiles::parts(out, t, sc.fdi.enabled)?,
            };
            let (c, mse_0) = TrialCursor::new(sc, gains, fdi, t, f, t == 0 && keep_trial0)?;
            sums.mse[0] += mse_0;
            cursors.push(c);
        }
        let mut k = 1;
        while k <= sc.steps {
            let n = STREAM_BLOCK.min(sc.steps + 1 - k);
            let block: Vec<Vec<f64>> = cursors.par_iter_mut().map(|c| c.advance(n)).collect::<Result<_, _>>()?;
            for m in &block {
                for (j, v) in m.iter().enumerate() {
                    sums.mse[k as usize + j] += v;
                }
            }
            k += n;
        }
        let mut cursors = cursors.into_iter();
        let Some(first) = cursors.next() else { continue };
        let mut files = first.files;
        sums.per_trial_ss.push(first.tail.mean());
        trial0 = trial0.or(first.kept);
        for c in cursors {
            files.append(c.files, out, c.trial)?;
            sums.per_trial_ss.push(c.tail.mean());
        }
        main = Some(files);
        pb.inc(trials.end - trials.start);
    }
    let files = main.ok_or_else(|| CommandError::Input("a group of trials without a trial".into()))?;
    Ok((files, trial0))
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
