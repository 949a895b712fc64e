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
use crate::filter::{DelayCompensation, FilterError};
use crate::gain::{tuned, GainError, GainsFile};
use crate::output::{self, OutputError, ResolvedScenarioJson, SeriesWriters};
use crate::scenario::{GainMethod, Overrides, ResolvedGains, Scenario, ScenarioError};
use crate::simulation::{self, run_trial, steady_state_start, tail_mean};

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
    #[error("{0}")]
    Input(String),
    #[error("{0}")]
    Failed(String),
}

impl CommandError {
    /// 2 for bad input (scenario, gains file, recorded data), 1 for failures at run time.
    pub fn exit_code(&self) -> i32 {
        match self {
            CommandError::Scenario(_) | CommandError::Input(_) => 2,
            CommandError::Gain(GainError::File { .. } | GainError::Shape { .. } | GainError::LmiUnavailable) => 2,
            CommandError::Output(OutputError::Parse { .. }) => 2,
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
    }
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
    pub taubar: usize,
    pub max_delay: usize,
    pub elapsed_s: f64,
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
    let rho_augmented = cl.rho_augmented(&sc.delays)?;
    let rho_delay_free = cl.rho_delay_free()?;
    let mut w = SeriesWriters::create(out)?;
    output::write_json(&out.join("scenario.json"), &ResolvedScenarioJson::new(sc, &gains.K))?;
    let pb = ui.bar(sc.trials, "Monte Carlo trials");
    let mut mse = vec![0.0; sc.steps as usize + 1];
    let ss = steady_state_start(sc.steps);
    let mut per_trial_ss = Vec::with_capacity(sc.trials as usize);
    let mut trial0 = None;
    for trial in 0..sc.trials {
        let r = run_trial(sc, &gains.K, trial, DelayCompensation::Exact)?;
        for (k, x) in r.inputs.truth.iter().enumerate() {
            w.truth.row(&[trial, k as u64], x.as_slice())?;
        }
        for (k0, yk) in r.inputs.y.iter().enumerate() {
            for (i, yi) in yk.iter().enumerate() {
                for (r_, &v) in yi.iter().enumerate() {
                    w.measurements.row(&[trial, k0 as u64 + 1, i as u64, sc.graph.neighbors(i)[r_] as u64], &[v])?;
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
    pb.finish_and_clear();
    w.finish()?;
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
        taubar: sc.delays.taubar(),
        max_delay: sc.delays.max_delay(),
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
