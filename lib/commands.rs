//! The work behind each `delaytrack` subcommand, as library functions that tests call.
//! `bins/delaytrack.rs` only parses arguments and maps [`CommandError`] to exit codes.
#![allow(non_snake_case)]

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use thiserror::Error;

use crate::analysis::{analyze, AnalysisError, AnalysisReport, ClosedLoop};
use crate::fdi::{FdiError, FdiSetup, FdiStatus};
use crate::filter::{DelayCompensation, FilterError};
use crate::gain::{optimal, tuned, GainError, GainsFile};
use crate::output::{self, OutputError, ResolvedScenarioJson, SeriesWriters};
use crate::scenario::{GainMethod, Overrides, ResolvedGains, Scenario, ScenarioError};
use crate::simulation::{self, steady_state_start, tail_mean};

/// A command failed. [`CommandError::exit_code`] is 2 for bad input, 1 otherwise.
#[derive(Debug, Error)]
pub enum CommandError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Gain(#[from] GainError),
    #[error(transparent)]
    Filter(#[from] FilterError),
    #[error(transparent)]
    Analysis(#[from] AnalysisError),
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error(transparent)]
    Fdi(#[from] FdiError),
    #[error("{0}")]
    Input(String),
    #[error("{0}")]
    Failed(String),
    /// A failure that carries its own exit code (the deployment: 128 + signal, timeouts).
    #[error("{msg}")]
    Exit { code: i32, msg: String },
}

impl CommandError {
    /// 2 for bad input (scenario, gains file, recorded data), 1 for failures at run time.
    pub fn exit_code(&self) -> i32 {
        match self {
            CommandError::Scenario(_) | CommandError::Input(_) => 2,
            CommandError::Gain(GainError::File { .. } | GainError::Shape { .. } | GainError::LmiUnavailable) => 2,
            CommandError::Output(OutputError::Parse { .. }) => 2,
            CommandError::Exit { code, .. } => *code,
            _ => 1,
        }
    }
}

/// Terminal presentation: progress bars only on a terminal and without `--quiet`.
#[derive(Debug, Clone, Copy)]
pub struct Ui {
    pub quiet: bool,
}

impl Ui {
    pub fn bar(&self, len: u64, msg: &str) -> ProgressBar {
        if self.quiet || !std::io::stderr().is_terminal() {
            return ProgressBar::hidden();
        }
        let pb = ProgressBar::new(len);
        pb.set_style(
            ProgressStyle::with_template("{msg:>28} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        pb.set_message(msg.to_string());
        pb
    }

    pub fn spinner(&self, msg: &str) -> ProgressBar {
        if self.quiet || !std::io::stderr().is_terminal() {
            return ProgressBar::hidden();
        }
        let pb = ProgressBar::new_spinner();
        pb.set_message(msg.to_string());
        pb.enable_steady_tick(std::time::Duration::from_millis(120));
        pb
    }
}

/// Resolves the scenario's gains: read the file, tune, or solve the LMI.
pub fn resolve_gains(sc: &Scenario, ui: Ui) -> Result<ResolvedGains, CommandError> {
    match sc.spec.gains.method {
        GainMethod::File => Ok(sc.read_gains_file()?),
        GainMethod::Tuned => {
            let pb = ui.spinner("tuning gains (augmented rho)");
            let t = tuned::design(&sc.W, &sc.F(), &sc.Dbar, &[&sc.delays], |n| {
                pb.set_message(format!("tuning gains: {n} evaluations"))
            })?;
            pb.finish_and_clear();
            let mut info = serde_json::Map::new();
            info.insert("a".into(), t.a.into());
            info.insert("b".into(), t.b.into());
            info.insert("rho_augmented".into(), t.rho.into());
            info.insert("evaluations".into(), t.evaluations.into());
            info.insert("delays".into(), serde_json::to_value(sc.delays.matrix()).unwrap_or_default());
            Ok(ResolvedGains { record: GainsFile::new("tuned", info, &sc.positions, &t.K), K: t.K })
        }
        GainMethod::Lmi => lmi_gains(sc, ui),
        GainMethod::Optimal => optimal_gains(sc, ui, std::slice::from_ref(&sc.delays), "optimal"),
        GainMethod::RobustOptimal => optimal_gains(sc, ui, &optimal::robust_sets(sc), "robust-optimal"),
        GainMethod::Local => {
            let pb = ui.spinner("local gains (per sensor) and their certificate");
            let g = crate::gain::local::resolve(sc)?;
            pb.finish_and_clear();
            Ok(g)
        }
    }
}

/// The LMI gain as the optimiser's start, when one is at hand: designed (feature `lmi`), else
/// the scenario's gains file if it reads.
fn lmi_start(sc: &Scenario, ui: Ui) -> Option<Vec<nalgebra::Matrix6<f64>>> {
    if cfg!(feature = "lmi") {
        if let Ok(g) = lmi_gains(sc, ui) {
            return Some(g.K);
        }
    }
    sc.read_gains_file().ok().map(|g| g.K)
}

/// `optimal` / `robust-optimal`: minimises the (worst) predicted steady-state MSE over `sets`.
fn optimal_gains(
    sc: &Scenario,
    ui: Ui,
    sets: &[crate::network::Delays],
    method: &str,
) -> Result<ResolvedGains, CommandError> {
    // The predicted MSE is not convex in K: start from the LMI gain (when it is at hand and
    // stable) and from the best tuned-family gain, and keep the better optimum.
    let start = lmi_start(sc, ui);
    let pb = ui.spinner("optimising gains (predicted MSE)");
    let mut progress =
        |it: usize, j: f64| pb.set_message(format!("optimising gains: iteration {it}, predicted MSE {j:.4e}"));
    let from_tuned = optimal::design(sc, sets, None, optimal::OptimalOptions::default(), &mut progress);
    let d = match start
        .as_deref()
        .map(|k| optimal::design(sc, sets, Some(k), optimal::OptimalOptions::default(), &mut progress))
    {
        Some(Ok(from_lmi)) => match from_tuned {
            Ok(t) if t.predicted_mse < from_lmi.predicted_mse => t,
            _ => from_lmi,
        },
        _ => from_tuned?,
    };
    pb.finish_and_clear();
    let mut info = serde_json::Map::new();
    info.insert("predicted_mse".into(), d.predicted_mse.into());
    info.insert("predicted_mse_per_set".into(), serde_json::to_value(&d.predicted_per_set).unwrap_or_default());
    info.insert("start".into(), d.start.clone().into());
    info.insert("start_predicted_mse".into(), d.start_mse.into());
    info.insert("rho_augmented".into(), serde_json::to_value(&d.rho).unwrap_or_default());
    info.insert("certified_stable".into(), true.into());
    info.insert("iterations".into(), d.iterations.into());
    info.insert("stopped_by".into(), d.stop.as_str().into());
    info.insert("relative_gradient".into(), d.relative_gradient.into());
    info.insert("evaluations".into(), d.evaluations.into());
    info.insert("design_seconds".into(), d.seconds.into());
    info.insert("delays".into(), serde_json::to_value(sc.delays.matrix()).unwrap_or_default());
    if sets.len() > 1 {
        info.insert(
            "delay_sets".into(),
            serde_json::to_value(sets.iter().map(|s| s.matrix().to_vec()).collect::<Vec<_>>()).unwrap_or_default(),
        );
    }
    Ok(ResolvedGains { record: GainsFile::new(method, info, &sc.positions, &d.K), K: d.K })
}

#[cfg(feature = "lmi")]
fn lmi_gains(sc: &Scenario, ui: Ui) -> Result<ResolvedGains, CommandError> {
    use crate::gain::lmi;
    let pb = ui.spinner("solving the LMI (clarabel)");
    let d = match sc.spec.gains.alpha {
        Some(a) => lmi::design_lmi(&sc.W, &sc.F(), &sc.Dbar, a),
        None => lmi::design_lmi_best_alpha(&sc.W, &sc.F(), &sc.Dbar, 0.5, 1.0, 1e-4),
    }
    .map_err(|e| GainError::Design(e.to_string()))?;
    pb.finish_and_clear();
    let cl = ClosedLoop::new(sc.W.clone(), sc.F(), sc.Dbar.clone(), d.gains.clone())?;
    let mut info = serde_json::Map::new();
    info.insert("alpha".into(), d.alpha.into());
    info.insert("margin".into(), d.margin.into());
    info.insert("status".into(), d.status.clone().into());
    info.insert("iterations".into(), d.iterations.into());
    info.insert("solve_seconds".into(), d.solve_seconds.into());
    info.insert("rho_delay_free".into(), cl.rho_delay_free()?.into());
    Ok(ResolvedGains { record: GainsFile::new("lmi", info, &sc.positions, &d.gains), K: d.gains })
}

#[cfg(not(feature = "lmi"))]
fn lmi_gains(_sc: &Scenario, _ui: Ui) -> Result<ResolvedGains, CommandError> {
    Err(GainError::LmiUnavailable.into())
}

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

/// `summary.json`'s `links` object (only under a link model, [`crate::link_model`]).
#[derive(Debug, Clone, Serialize)]
pub struct LinksSummary {
    pub model: crate::link_model::LinkModel,
    /// Whether `rho_augmented` (with the delays `taubar_ij`) certifies this run's filter.
    pub certified_by_rho_augmented: bool,
    pub note: String,
}

impl LinksSummary {
    fn of(sc: &Scenario) -> Option<Self> {
        use crate::link_model::Processing;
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

/// One injected fault in `summary.json`'s `fdi.faults`.
#[derive(Debug, Clone, Serialize)]
pub struct FaultSummary {
    pub sensor: usize,
    pub kind: String,
    pub start: u64,
    pub end: Option<u64>,
    pub magnitude: f64,
    /// Trials in which the faulty sensor was flagged during the fault (run with FDI).
    pub detected_trials: u64,
    pub trials: u64,
    /// Per trial: the first step in `start..=end` at which the sensor is flagged (`null`: never).
    pub detection_step: Vec<Option<u64>>,
    /// `detection_step - start` over the detected trials.
    pub detection_delay_mean: f64,
    pub detection_delay_max: Option<u64>,
}

/// `summary.json`'s `fdi` object: detection, false alarms, and the MSE with and without
/// isolation on the same trials (same truth and noise).
#[derive(Debug, Clone, Serialize)]
pub struct FdiSummary {
    pub enabled: bool,
    pub window: usize,
    pub p_fa: f64,
    pub warmup: u64,
    pub hold: u64,
    /// Fraction of a degraded neighbour's weight moved to `w_ii` ([`crate::fdi::FdiSpec::downweight`]).
    pub downweight: f64,
    /// Augmented spectral radius while sensor `s` alone is isolated (`K_s = 0`) and its
    /// neighbours down-weight it by `downweight`, per `s` ([`crate::fdi::isolated_radii`]); and
    /// the same without down-weighting. Each certifies one configuration held fixed, not
    /// arbitrary switching between them.
    pub rho_isolated: Vec<f64>,
    pub rho_isolated_no_downweight: Vec<f64>,
    /// Where `S_i` comes from.
    pub covariance: String,
    /// `gamma_i` per sensor.
    pub threshold: Vec<f64>,
    /// Satterthwaite scale `g_i` and dof `h_i` of the windowed statistic.
    pub scale: Vec<f64>,
    pub dof: Vec<f64>,
    pub faults: Vec<FaultSummary>,
    /// Flag onsets per 1000 armed sensor-steps in the fault-free runs with FDI.
    pub false_alarms_per_1000: f64,
    /// Fraction of armed sensor-steps flagged in the fault-free runs with FDI.
    pub flagged_fraction_fault_free: f64,
    /// Flag onsets at sensors (or steps) without an active fault, per 1000 such armed
    /// sensor-steps, in the runs with the faults and FDI (neighbours pulled by the fault count).
    pub false_alarms_per_1000_with_faults: f64,
    /// Armed sensor-steps counted in each rate.
    pub sensor_steps_fault_free: u64,
    pub sensor_steps_with_faults: u64,
    /// Steady-state MSE (last half of the steps, mean over trials) of the same trials: with the
    /// faults and FDI, with the faults and no FDI, without faults (no FDI), without faults with FDI.
    pub mse_with_fdi: f64,
    pub mse_without_fdi: f64,
    pub mse_fault_free: f64,
    pub mse_fault_free_fdi: f64,
    pub ratio_with_fdi_to_fault_free: f64,
    pub ratio_without_fdi_to_fault_free: f64,
    /// The same per sensor.
    pub sensor_mse_with_fdi: Vec<f64>,
    pub sensor_mse_without_fdi: Vec<f64>,
    pub sensor_mse_fault_free: Vec<f64>,
}

/// Accumulates the four runs of every trial for [`FdiSummary`].
struct FdiAcc {
    setup: FdiSetup,
    ss: usize,
    /// Mean MSE series: with FDI, without, fault-free, fault-free with FDI.
    mse: [Vec<f64>; 4],
    sensor: [Vec<f64>; 3],
    detection: Vec<Vec<Option<u64>>>,
    fa_clean: (u64, u64, u64),
    fa_fault: (u64, u64),
}

/// Flag onsets and flagged steps among the armed steps (`k > warmup`) where `counted(k, i)`.
fn count_alarms(
    status: &[Vec<Option<FdiStatus>>],
    warmup: u64,
    counted: impl Fn(u64, usize) -> bool,
) -> (u64, u64, u64) {
    let (mut onsets, mut flagged, mut steps) = (0, 0, 0);
    for (k0, sk) in status.iter().enumerate() {
        let k = k0 as u64 + 1;
        if k <= warmup {
            continue;
        }
        for (i, s) in sk.iter().enumerate() {
            if !counted(k, i) {
                continue;
            }
            let now = s.is_some_and(|s| s.flagged);
            let before = k0 > 0 && status[k0 - 1][i].is_some_and(|s| s.flagged);
            steps += 1;
            flagged += now as u64;
            onsets += (now && !before) as u64;
        }
    }
    (onsets, flagged, steps)
}

/// Squared error per sensor averaged over the 6 states and the steps from `from`.
fn sensor_tail_mse(truth: &[nalgebra::Vector6<f64>], xhat: &[Vec<nalgebra::Vector6<f64>>], from: usize) -> Vec<f64> {
    let n = xhat[0].len();
    let rows = &xhat[from.min(xhat.len())..];
    (0..n)
        .map(|i| {
            rows.iter()
                .zip(&truth[from.min(truth.len())..])
                .map(|(xs, x)| (x - xs[i]).norm_squared() / 6.0)
                .sum::<f64>()
                / rows.len().max(1) as f64
        })
        .collect()
}

impl FdiAcc {
    fn new(sc: &Scenario, setup: FdiSetup) -> Self {
        let len = sc.steps as usize + 1;
        FdiAcc {
            setup,
            ss: steady_state_start(sc.steps),
            mse: std::array::from_fn(|_| vec![0.0; len]),
            sensor: std::array::from_fn(|_| vec![0.0; sc.n()]),
            detection: vec![Vec::new(); sc.faults.len()],
            fa_clean: (0, 0, 0),
            fa_fault: (0, 0),
        }
    }

    /// Runs the counterfactuals of one trial; `main` is the configured run (its estimates and
    /// FDI statuses), reused where it is one of the four.
    fn add_trial(
        &mut self,
        sc: &Scenario,
        K: &[nalgebra::Matrix6<f64>],
        trial: u64,
        inputs: &simulation::TrialInputs,
        main: (&simulation::Estimates, &simulation::FdiTrace),
    ) -> Result<(), CommandError> {
        let run = |y: &[Vec<Vec<f64>>], fdi: bool| {
            let mut f = simulation::make_filters_with(sc, K, DelayCompensation::Exact, fdi.then_some(&self.setup));
            simulation::run_trial_filters(sc, trial, &mut f, y)
        };
        let clean = if sc.faults.is_empty() {
            None
        } else {
            Some(simulation::TrialInputs::generate_with_faults(sc, trial, &[]))
        };
        let main_owned = (main.0.clone(), main.1.clone());
        let with = if sc.fdi.enabled { main_owned.clone() } else { run(&inputs.y, true)? };
        let without = if sc.fdi.enabled { run(&inputs.y, false)? } else { main_owned };
        let (free, free_fdi) = match &clean {
            Some(c) => (run(&c.y, false)?, run(&c.y, true)?),
            None => (without.clone(), with.clone()),
        };
        let truth = &inputs.truth;
        for (acc, (x, _)) in self.mse.iter_mut().zip([&with, &without, &free, &free_fdi]) {
            for (a, v) in acc.iter_mut().zip(simulation::mse_per_step(truth, x)) {
                *a += v;
            }
        }
        for (acc, (x, _)) in self.sensor.iter_mut().zip([&with, &without, &free]) {
            for (a, v) in acc.iter_mut().zip(sensor_tail_mse(truth, x, self.ss)) {
                *a += v;
            }
        }
        for (f, det) in sc.faults.iter().zip(&mut self.detection) {
            let last = f.end.unwrap_or(sc.steps).min(sc.steps);
            let k = (f.start..=last).find(|&k| with.1[k as usize - 1][f.sensor].is_some_and(|s| s.flagged));
            det.push(k);
        }
        let w = self.setup.spec.warmup;
        let c = count_alarms(&free_fdi.1, w, |_, _| true);
        self.fa_clean = (self.fa_clean.0 + c.0, self.fa_clean.1 + c.1, self.fa_clean.2 + c.2);
        let healthy = |k: u64, i: usize| !sc.faults.iter().any(|f| f.sensor == i && f.active(k));
        let c = count_alarms(&with.1, w, healthy);
        self.fa_fault = (self.fa_fault.0 + c.0, self.fa_fault.1 + c.2);
        Ok(())
    }

    fn finish(mut self, sc: &Scenario, K: &[nalgebra::Matrix6<f64>], out: &Path) -> Result<FdiSummary, CommandError> {
        let t = sc.trials as f64;
        for m in self.mse.iter_mut().chain(self.sensor.iter_mut()) {
            m.iter_mut().for_each(|v| *v /= t);
        }
        let mut w =
            output::CsvWriter::create(&out.join("fdi_mse.csv"), "step,with_fdi,without_fdi,fault_free,fault_free_fdi")?;
        for k in 0..=sc.steps as usize {
            w.row(&[k as u64], &[self.mse[0][k], self.mse[1][k], self.mse[2][k], self.mse[3][k]])?;
        }
        w.finish()?;
        let ss = self.ss;
        let m: Vec<f64> = self.mse.iter().map(|v| tail_mean(v, ss)).collect();
        let faults = sc
            .faults
            .iter()
            .zip(&self.detection)
            .map(|(f, d)| {
                let delays: Vec<u64> = d.iter().flatten().map(|k| k - f.start).collect();
                FaultSummary {
                    sensor: f.sensor,
                    kind: f.kind.as_str().into(),
                    start: f.start,
                    end: f.end,
                    magnitude: f.magnitude,
                    detected_trials: delays.len() as u64,
                    trials: sc.trials,
                    detection_step: d.clone(),
                    detection_delay_mean: delays.iter().sum::<u64>() as f64 / delays.len() as f64,
                    detection_delay_max: delays.iter().max().copied(),
                }
            })
            .collect();
        let per_1000 = |a: u64, b: u64| if b == 0 { f64::NAN } else { 1000.0 * a as f64 / b as f64 };
        let tests = &self.setup.tests;
        Ok(FdiSummary {
            enabled: sc.fdi.enabled,
            window: self.setup.spec.window,
            p_fa: self.setup.spec.p_fa,
            warmup: self.setup.spec.warmup,
            hold: self.setup.spec.hold,
            downweight: self.setup.spec.downweight,
            rho_isolated: crate::fdi::isolated_radii(sc, K, self.setup.spec.downweight)?,
            rho_isolated_no_downweight: crate::fdi::isolated_radii(sc, K, 0.0)?,
            covariance: "predicted steady state of the error recursion (prediction::innovation_covariances)".into(),
            threshold: tests.iter().map(|t| t.threshold).collect(),
            scale: tests.iter().map(|t| t.scale).collect(),
            dof: tests.iter().map(|t| t.dof).collect(),
            faults,
            false_alarms_per_1000: per_1000(self.fa_clean.0, self.fa_clean.2),
            flagged_fraction_fault_free: self.fa_clean.1 as f64 / self.fa_clean.2.max(1) as f64,
            false_alarms_per_1000_with_faults: per_1000(self.fa_fault.0, self.fa_fault.1),
            sensor_steps_fault_free: self.fa_clean.2,
            sensor_steps_with_faults: self.fa_fault.1,
            mse_with_fdi: m[0],
            mse_without_fdi: m[1],
            mse_fault_free: m[2],
            mse_fault_free_fdi: m[3],
            ratio_with_fdi_to_fault_free: m[0] / m[2],
            ratio_without_fdi_to_fault_free: m[1] / m[2],
            sensor_mse_with_fdi: std::mem::take(&mut self.sensor[0]),
            sensor_mse_without_fdi: std::mem::take(&mut self.sensor[1]),
            sensor_mse_fault_free: std::mem::take(&mut self.sensor[2]),
        })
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
    let cl = ClosedLoop::new(sc.W.clone(), sc.F(), sc.Dbar.clone(), gains.K.clone())?;
    let rho_augmented = match crate::gain::local::cached_rho(sc, &gains) {
        Some(r) => r,
        None => cl.rho_augmented(&sc.delays)?,
    };
    let rho_delay_free = cl.rho_delay_free()?;
    let mut w = SeriesWriters::create(out)?;
    output::write_json(&out.join("scenario.json"), &ResolvedScenarioJson::new(sc, &gains.K))?;
    let pb = ui.bar(sc.trials, "Monte Carlo trials");
    let mut mse = vec![0.0; sc.steps as usize + 1];
    let ss = steady_state_start(sc.steps);
    let mut per_trial_ss = Vec::with_capacity(sc.trials as usize);
    let mut trial0 = None;
    // FDI: set up once (S_i from the predicted steady state); an error is fatal only when enabled
    let setup = if sc.fdi.enabled || !sc.faults.is_empty() {
        match FdiSetup::new(sc, &gains.K) {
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
        true => Some(output::CsvWriter::create(&out.join("fdi.csv"), output::FDI_CSV_HEADER)?),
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
                    for (i, s) in sk.iter().enumerate() {
                        if let Some(s) = s {
                            let key = [trial, k0 as u64 + 1, i as u64];
                            w.row(&key, &[s.statistic, s.threshold, s.flagged as u64 as f64])?;
                        }
                    }
                }
            }
            if let Some(a) = &mut fdi_acc {
                a.add_trial(sc, &gains.K, trial, &inputs, (&xhat, &status))?;
            }
            let r = simulation::TrialResult { inputs, xhat, mse: mse_k };
            for (k, x) in r.inputs.truth.iter().enumerate() {
                w.truth.row(&[trial, k as u64], x.as_slice())?;
            }
            for (k0, yk) in r.inputs.y.iter().enumerate() {
                for (i, yi) in yk.iter().enumerate() {
                    for (r_, &v) in yi.iter().enumerate() {
                        w.measurements
                            .row(&[trial, k0 as u64 + 1, i as u64, sc.graph.neighbors(i)[r_] as u64], &[v])?;
                    }
                }
            }
            output::write_estimates(&mut w.estimates, trial, &r.xhat)?;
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
        rho_method: if cl.dense_for(&sc.delays) {
            format!("dense eigen-solve, order {}", cl.minimal_order(&sc.delays))
        } else {
            format!("Krylov-Schur on the block-sparse step operator, order {}", cl.minimal_order(&sc.delays))
        },
        taubar: sc.delays.taubar(),
        max_delay: sc.delays.max_delay(),
        fdi,
        links: LinksSummary::of(sc),
        elapsed_s: t0.elapsed().as_secs_f64(),
    };
    output::write_json(&out.join("summary.json"), &summary)?;
    let trial0 = trial0.ok_or_else(|| CommandError::Input("trials must be at least 1".into()))?;
    Ok(SimulationRun { summary, mse, trial0, gains })
}

/// Half-width of a 95% normal confidence interval of the mean of `v`.
pub fn ci95(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    if v.len() < 2 {
        return f64::NAN;
    }
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    1.96 * (var / n).sqrt()
}

/// `delaytrack analyze`.
pub fn analyze_scenario(
    sc: &Scenario,
    scan_limit: usize,
    ui: Ui,
) -> Result<(AnalysisReport, ResolvedGains), CommandError> {
    let gains = resolve_gains(sc, ui)?;
    let cl = ClosedLoop::new(sc.W.clone(), sc.F(), sc.Dbar.clone(), gains.K.clone())?;
    let pb = ui.bar(scan_limit as u64 + 4, "analysis");
    let rep = analyze(&cl, &sc.delays, &sc.worst_case_delays(), scan_limit, |m| {
        pb.set_message(m.to_string());
        pb.inc(1)
    })?;
    pb.finish_and_clear();
    Ok((rep, gains))
}

/// The information limit of the scenario's delays ([`crate::info_limit`]); `None` for the
/// `range` noise model (`analyze --json` reports it as `info_limit_mse`).
pub fn info_limit_mse(sc: &Scenario) -> Option<f64> {
    crate::info_limit::info_limit(sc, &sc.delays).ok().map(|l| l.mse)
}

/// `delaytrack design`: designs gains and writes a gains file.
pub fn design(sc: &Scenario, out: &Path, ui: Ui) -> Result<GainsFile, CommandError> {
    let g = resolve_gains(sc, ui)?;
    output::write_json(out, &g.record)?;
    Ok(g.record)
}

/// `delaytrack filter`: runs the filter on recorded measurements and writes `estimates.csv`.
pub fn replay(sc: &Scenario, measurements: &Path, out: &Path, ui: Ui) -> Result<PathBuf, CommandError> {
    let rec = output::read_measurements(measurements, sc)?;
    let gains = resolve_gains(sc, ui)?;
    std::fs::create_dir_all(out).map_err(|e| OutputError::Io { path: out.display().to_string(), source: e })?;
    let path = out.join("estimates.csv");
    let mut w = output::CsvWriter::create(&path, "trial,step,sensor,px,py,pz,vx,vy,vz")?;
    for (t, y) in rec.iter().enumerate() {
        let mut filters = simulation::make_filters(sc, &gains.K, DelayCompensation::Exact);
        let xhat = simulation::run_filters(&mut filters, y, sc.xhat_0)?;
        output::write_estimates(&mut w, t as u64, &xhat)?;
    }
    w.finish()?;
    output::write_json(&out.join("scenario.json"), &ResolvedScenarioJson::new(sc, &gains.K))?;
    Ok(path)
}

/// Loads a scenario with overrides; a thin wrapper for the CLI.
pub fn load(path: Option<&Path>, ov: &Overrides) -> Result<Scenario, CommandError> {
    Ok(Scenario::load(path, ov)?)
}

/// One method of `delaytrack compare`.
#[derive(Debug, Clone, Serialize)]
pub struct CompareMethod {
    pub method: String,
    /// Mean over the trials of the per-step MSE, averaged over the last half of the steps.
    pub steady_state_mse: f64,
    pub steady_state_mse_ci95: f64,
    pub ratio_to_centralized_kf: f64,
    /// `steady_state_mse / info_limit` (the information limit of the network's delays).
    pub ratio_to_info_limit: Option<f64>,
    /// Messages (one estimate, or one origin's measurement packet, over one link) and scalars
    /// sent per step, for the methods that run on the network.
    pub messages_per_step: Option<usize>,
    pub scalars_per_step: Option<usize>,
    /// Exact predicted steady-state MSE where a prediction exists (Riccati for the KF, the
    /// augmented error recursion for the exact-compensation consensus filters).
    pub predicted_mse: Option<f64>,
    /// Augmented spectral radius for the scenario's delays (consensus filters with a fixed gain).
    pub rho_augmented: Option<f64>,
    /// Certified stable (augmented radius < 1, or detectability for the Kalman baselines);
    /// `null` where no certificate applies (time-varying linearisation).
    pub stable: Option<bool>,
    pub note: String,
}

/// `compare.json`.
#[derive(Debug, Clone, Serialize)]
pub struct CompareReport {
    /// The link-model sweep of the same scenario ([`crate::link_report::links`]).
    pub links: Option<crate::link_report::LinksReport>,
    pub scenario: String,
    pub steps: u64,
    pub trials: u64,
    pub taubar: usize,
    pub max_delay: usize,
    pub gains_method: String,
    /// Range-difference noise of the nonlinear TDOA baselines (`sigma_r / dbar`).
    pub nonlinear_sigma_d: f64,
    /// The information limit: the steady-state MSE of the best estimator at each sensor from the
    /// data the delayed network can have delivered ([`crate::info_limit`]), averaged over sensors
    /// and states; `null` for the `range` noise model.
    pub info_limit: Option<f64>,
    pub info_limit_per_sensor: Option<Vec<f64>>,
    /// The delay-aware weights of `consensus_optimal_weights` (`w[i][j]`, rows sum to 1) and the
    /// rule that stopped their optimiser.
    pub optimal_weights: Option<Vec<Vec<f64>>>,
    pub optimal_weights_stop: Option<String>,
    /// Design time of the delay-aware optimal gain [s].
    pub optimal_design_seconds: Option<f64>,
    /// The rule that stopped the optimal gain's optimiser (`gradient`, `relative-decrease`,
    /// `line-search`, `iteration-cap`).
    pub optimal_stopped_by: Option<String>,
    pub methods: Vec<CompareMethod>,
    pub elapsed_s: f64,
}

struct Acc {
    name: String,
    sum: Vec<f64>,
    per_trial: Vec<f64>,
}

impl Acc {
    fn new(name: &str, steps: u64) -> Self {
        Acc { name: name.to_string(), sum: vec![0.0; steps as usize + 1], per_trial: Vec::new() }
    }
    fn add(&mut self, mse: &[f64], ss: usize) {
        for (a, v) in self.sum.iter_mut().zip(mse) {
            *a += v;
        }
        self.per_trial.push(tail_mean(mse, ss));
    }
}

/// `delaytrack compare`: every method on the same trials (same truth and measurements; the
/// nonlinear TDOA baselines measure the same truth with their own noise stream). Writes
/// `compare.json` and `compare_mse.csv` (`step,METHOD1,...`) into `out`.
pub fn compare(sc: &Scenario, out: &Path, ui: Ui) -> Result<CompareReport, CommandError> {
    use crate::baselines::{centralized_kf::CentralizedKf, flooding, local, mse_single, nonlinear_tdoa};
    use crate::prediction::MsePredictor;
    let t0 = Instant::now();
    std::fs::create_dir_all(out).map_err(|e| OutputError::Io { path: out.display().to_string(), source: e })?;
    let gains = resolve_gains(sc, ui)?;
    let is_optimal = matches!(sc.spec.gains.method, GainMethod::Optimal);
    let (opt_K, opt_info) = if is_optimal {
        (gains.K.clone(), gains.record.info.clone())
    } else {
        let g = optimal_gains(sc, ui, std::slice::from_ref(&sc.delays), "optimal")?;
        (g.K, g.record.info)
    };
    // delay-aware weights jointly with the gains, from the optimal gain and Metropolis weights
    let joint = {
        let pb = ui.spinner("optimising weights and gains (predicted MSE)");
        let r = crate::gain::weights::design_joint(
            sc,
            &sc.delays,
            &opt_K,
            &sc.W,
            crate::gain::weights::JointOptions::default(),
            |it, j| pb.set_message(format!("weights and gains: iteration {it}, predicted MSE {j:.4e}")),
        );
        pb.finish_and_clear();
        r.ok()
    };
    let sc_w = joint.as_ref().map(|j| {
        let mut s = sc.clone();
        s.W = j.W.clone();
        s
    });
    let ab = match (
        gains.record.info.get("a").and_then(|v| v.as_f64()),
        gains.record.info.get("b").and_then(|v| v.as_f64()),
    ) {
        (Some(a), Some(b)) => (a, b),
        _ => optimal::design(
            sc,
            std::slice::from_ref(&sc.delays),
            None,
            optimal::OptimalOptions { max_iterations: 0, ..Default::default() },
            |_, _| {},
        )
        .ok()
        .and_then(|d| d.start_ab)
        .unwrap_or((0.3, 0.3)),
    };
    let sigma_d = nonlinear_tdoa::comparable_sigma(sc);
    let kf = CentralizedKf::new(sc);
    let ss = steady_state_start(sc.steps);
    let own = format!("consensus_{}", gains.record.method.replace('-', "_"));
    let limit = crate::info_limit::info_limit(sc, &sc.delays).ok();
    let mut names = vec!["centralized_kf".to_string()];
    if limit.is_some() {
        names.push("flooding".into());
    }
    names.extend([own.clone(), format!("{own}_naive")]);
    if !is_optimal {
        names.push("consensus_optimal".into());
    }
    if joint.is_some() {
        names.push("consensus_optimal_weights".into());
    }
    names.extend(["local_kf", "nonlinear_ekf", "nonlinear_consensus"].map(String::from));
    let mut acc: Vec<Acc> = names.iter().map(|n| Acc::new(n, sc.steps)).collect();
    let pb = ui.bar(sc.trials, "compare: trials");
    // trials run in parallel (rayon), a chunk at a time so memory stays bounded; each trial's
    // seeds depend on its number only and the sums below go in trial order, so the files are
    // the same bytes as a sequential run. One trial gives the MSE series of every method.
    let run_one = |trial: u64| -> Result<Vec<Vec<f64>>, CommandError> {
        let inputs = simulation::TrialInputs::generate(sc, trial);
        let mut mse = Vec::with_capacity(names.len());
        let xk = kf.run(&inputs.y).map_err(|e| CommandError::Failed(e.to_string()))?;
        mse.push(mse_single(&inputs.truth, &xk));
        if limit.is_some() {
            let xf = flooding::run_flooding(sc, &inputs.y).map_err(|e| CommandError::Failed(e.to_string()))?;
            mse.push(simulation::mse_per_step(&inputs.truth, &xf));
        }
        let mut runs = vec![(&gains.K, DelayCompensation::Exact), (&gains.K, DelayCompensation::Naive)];
        if !is_optimal {
            runs.push((&opt_K, DelayCompensation::Exact));
        }
        for (K, comp) in runs {
            let mut f = simulation::make_filters(sc, K, comp);
            let xh = simulation::run_trial_filters(sc, trial, &mut f, &inputs.y)?.0;
            mse.push(simulation::mse_per_step(&inputs.truth, &xh));
        }
        if let (Some(j), Some(scw)) = (&joint, &sc_w) {
            let mut f = simulation::make_filters(scw, &j.K, DelayCompensation::Exact);
            let xh = simulation::run_trial_filters(scw, trial, &mut f, &inputs.y)?.0;
            mse.push(simulation::mse_per_step(&inputs.truth, &xh));
        }
        let xl = local::run_local(sc, &inputs.y).map_err(|e| CommandError::Failed(e.to_string()))?;
        mse.push(simulation::mse_per_step(&inputs.truth, &xl));
        let yn = nonlinear_tdoa::measure(sc, &inputs, trial, sigma_d);
        let xe = nonlinear_tdoa::ekf(sc, &yn, sigma_d).map_err(|e| CommandError::Failed(e.to_string()))?;
        mse.push(mse_single(&inputs.truth, &xe));
        match nonlinear_tdoa::run_consensus(sc, &yn, ab.0, ab.1) {
            Ok(xn) => mse.push(simulation::mse_per_step(&inputs.truth, &xn)),
            Err(_) => mse.push(vec![f64::INFINITY; sc.steps as usize + 1]),
        }
        Ok(mse)
    };
    let chunk = (2 * rayon::current_num_threads()).max(1) as u64;
    for c0 in (0..sc.trials).step_by(chunk as usize) {
        use rayon::prelude::*;
        let done = (c0..(c0 + chunk).min(sc.trials)).into_par_iter().map(run_one).collect::<Result<Vec<_>, _>>()?;
        for mse in done {
            for (a, m) in acc.iter_mut().zip(&mse) {
                a.add(m, ss);
            }
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    for a in &mut acc {
        for v in &mut a.sum {
            *v /= sc.trials as f64;
        }
    }
    // certificates and predictions
    let pred = MsePredictor::from_scenario(sc).ok();
    let predict = |K: &[nalgebra::Matrix6<f64>]| pred.as_ref().and_then(|p| p.predict(K).ok()).map(|p| p.mse);
    let cert = |K: &[nalgebra::Matrix6<f64>]| optimal::certify_with_radius(sc, K, &sc.delays);
    let (own_stable, own_rho) = cert(&gains.K)?;
    let naive_rho = if sc.delays.max_delay() <= 30 {
        Some(ClosedLoop::new(sc.W.clone(), sc.F(), sc.Dbar.clone(), gains.K.clone())?.rho_augmented_naive(&sc.delays)?)
    } else {
        None
    };
    let (opt_stable, opt_rho) = cert(&opt_K)?;
    let local_ok = sc.H.iter().all(|H| local::locally_detectable(&sc.F(), H));
    let riccati = kf.riccati().and_then(|r| r.ok()).map(|r| r.mse);
    let relay = flooding::relay(&sc.graph, &sc.delays);
    let (cons_msg, cons_scalars) = flooding::consensus_messages(&sc.graph);
    let mut methods = Vec::new();
    for a in &acc {
        let n = a.name.as_str();
        let (predicted_mse, rho_augmented, stable, note) = if n == "flooding" {
            (
                limit.as_ref().map(|l| l.mse),
                None,
                Some(true),
                format!(
                    "raw time-stamped measurements relayed hop by hop (1 + tau per hop), delayed-measurement KF at every sensor: reaches the information limit; up to {} KF steps per sensor and step",
                    relay.lags.iter().map(|l| l.iter().max().copied().unwrap_or(0) + 1).max().unwrap_or(1)
                ),
            )
        } else if n == "centralized_kf" {
            (
                riccati,
                None,
                Some(true),
                "all measurements, no delay: the lower bound; predicted = trace(P_posterior)/6 of the DARE".to_string(),
            )
        } else if n == own {
            (
                predict(&gains.K),
                own_rho,
                Some(own_stable),
                format!("scenario gains ({}), exact compensation F^(tau+1)", gains.record.method),
            )
        } else if n == format!("{own}_naive") {
            (None, naive_rho, naive_rho.map(|r| r < 1.0), "same gains, naive F instead of F^(tau+1); rho of its homogeneous recursion (the velocity-driven error term is not stationary: no prediction)".to_string())
        } else if n == "consensus_optimal" {
            (
                predict(&opt_K),
                opt_rho,
                Some(opt_stable),
                "delay-aware gains minimising the predicted MSE (gains.method = optimal)".to_string(),
            )
        } else if let (Some(j), "consensus_optimal_weights") = (&joint, n) {
            (
                Some(j.predicted_mse),
                j.rho,
                Some(true),
                format!(
                    "delay-aware weights (row-stochastic on the edges) and gains jointly minimising the predicted MSE, every iterate certified; {} iterations, stopped by the {} rule (relative gradient {:.1e}), {:.1} s",
                    j.iterations,
                    j.stop.as_str(),
                    j.relative_gradient,
                    j.seconds
                ),
            )
        } else if n == "local_kf" {
            (
                None,
                None,
                Some(local_ok),
                "each sensor alone with its own H_i (position rank 2): not detectable".to_string(),
            )
        } else if n == "nonlinear_ekf" {
            (None, None, None, format!("range-difference TDOA eq. (3)-(4), centralised EKF, sigma_d = {sigma_d:.4}"))
        } else {
            (None, None, None, format!("range-difference TDOA, consensus with per-step tuned-family gain (a = {:.4}, b = {:.4}) from H_i(xhat)", ab.0, ab.1))
        };
        methods.push(CompareMethod {
            method: a.name.clone(),
            steady_state_mse: tail_mean(&a.sum, ss),
            steady_state_mse_ci95: ci95(&a.per_trial),
            ratio_to_centralized_kf: f64::NAN,
            ratio_to_info_limit: limit.as_ref().map(|l| tail_mean(&a.sum, ss) / l.mse),
            messages_per_step: match n {
                "flooding" => Some(relay.packets_per_step),
                "centralized_kf" | "local_kf" | "nonlinear_ekf" => None,
                _ => Some(cons_msg),
            },
            scalars_per_step: match n {
                "flooding" => Some(relay.scalars_per_step),
                "centralized_kf" | "local_kf" | "nonlinear_ekf" => None,
                _ => Some(cons_scalars),
            },
            predicted_mse,
            rho_augmented,
            stable,
            note,
        });
    }
    let base = methods[0].steady_state_mse;
    for m in &mut methods {
        m.ratio_to_centralized_kf = m.steady_state_mse / base;
    }
    // compare_mse.csv
    let header = format!("step,{}", names.join(","));
    let mut w = output::CsvWriter::create(&out.join("compare_mse.csv"), &header)?;
    for k in 0..=sc.steps as usize {
        let row: Vec<f64> = acc.iter().map(|a| a.sum[k]).collect();
        w.row(&[k as u64], &row)?;
    }
    w.finish()?;
    let report = CompareReport {
        scenario: sc.name.clone(),
        steps: sc.steps,
        trials: sc.trials,
        taubar: sc.delays.taubar(),
        max_delay: sc.delays.max_delay(),
        gains_method: gains.record.method.clone(),
        nonlinear_sigma_d: sigma_d,
        info_limit: limit.as_ref().map(|l| l.mse),
        info_limit_per_sensor: limit.as_ref().map(|l| l.per_sensor.clone()),
        optimal_weights: joint
            .as_ref()
            .map(|j| (0..sc.n()).map(|i| (0..sc.n()).map(|c| j.W[(i, c)]).collect::<Vec<f64>>()).collect::<Vec<_>>()),
        optimal_weights_stop: joint.as_ref().map(|j| j.stop.as_str().to_string()),
        optimal_design_seconds: opt_info.get("design_seconds").and_then(|v| v.as_f64()),
        optimal_stopped_by: opt_info.get("stopped_by").and_then(|v| v.as_str()).map(String::from),
        methods,
        // link models on the same trials: MSE against the drop probability and the delay
        // variation, for hold and on-arrival (links.json, links.csv and two figures in `out`)
        links: Some(crate::link_report::links(sc, &crate::link_report::DROPS, out, ui)?),
        elapsed_s: t0.elapsed().as_secs_f64(),
    };
    output::write_json(&out.join("compare.json"), &report)?;
    Ok(report)
}
