//! `delaytrack analyze` (observability, spectral radii, Theorem 1, the information limit),
//! `design` (a gains file) and `filter` (the filter on recorded measurements).

use std::path::{Path, PathBuf};

use super::{resolve_gains, CommandError, Ui};
use crate::io::output::{self, OutputError, ResolvedScenarioJson};
use crate::math::analysis::{analyze, AnalysisReport};
use crate::math::filter::DelayCompensation;
use crate::math::gain::{GainsFile, ResolvedGains};
use crate::run::scenario::Scenario;
use crate::run::simulation;

/// `delaytrack analyze`.
pub fn analyze_scenario(
    sc: &Scenario,
    scan_limit: usize,
    ui: Ui,
) -> Result<(AnalysisReport, ResolvedGains), CommandError> {
    let gains = resolve_gains(sc, ui)?;
    if gains.W.is_some() {
        tracing::warn!(
            "the gains file carries matrix consensus weights; this analysis uses the scenario's scalar weights"
        );
    }
    let cl = sc.system.closed_loop(gains.K.clone())?;
    let pb = ui.bar(scan_limit as u64 + 4, "analysis");
    let rep = analyze(&cl, &sc.system.delays, &sc.system.worst_case_delays(), scan_limit, |m| {
        pb.set_message(m.to_string());
        pb.inc(1)
    })?;
    pb.finish_and_clear();
    Ok((rep, gains))
}

/// The information limit of the scenario's delays ([`crate::math::info_limit`]); `None` for the
/// `range` noise model (`analyze --json` reports it as `info_limit_mse`).
pub fn info_limit_mse(sc: &Scenario) -> Option<f64> {
    crate::math::info_limit::info_limit(&sc.system, &sc.system.delays).ok().map(|l| l.mse)
}

/// The predicted steady-state MSE of the gains `K` on the scenario's delays by the scalable
/// factored impulse response ([`crate::math::prediction::MsePredictor::predict_factored`], relative
/// truncation about 1e-11), with the seconds it took; `None` for the `range` noise model or a
/// loop that does not converge (`analyze` reports it as `predicted_mse`).
pub fn predicted_mse_scalable(
    sc: &Scenario,
    K: &[nalgebra::Matrix6<f64>],
) -> Option<(crate::math::prediction::FactoredPrediction, f64)> {
    let t = std::time::Instant::now();
    let p = crate::math::prediction::MsePredictor::new(&sc.system).ok()?;
    let r = p.predict_factored(K, crate::math::prediction::FactoredOptions::default()).ok()?;
    Some((r, t.elapsed().as_secs_f64()))
}

/// `delaytrack design`: designs gains and writes a gains file.
pub fn design(sc: &Scenario, out: &Path, ui: Ui) -> Result<GainsFile, CommandError> {
    let g = resolve_gains(sc, ui)?;
    output::write_json(out, &g.record)?;
    Ok(g.record)
}

/// `delaytrack design --weights matrix`: designs matrix consensus weights with the gains
/// ([`crate::run::gains::design_matrix_weight_gains`], at most `iterations` iterations) and writes
/// them into the gains file.
pub fn design_matrix_weights(sc: &Scenario, out: &Path, ui: Ui, iterations: usize) -> Result<GainsFile, CommandError> {
    let g = crate::run::gains::design_matrix_weight_gains(sc, ui, iterations)?;
    output::write_json(out, &g.record)?;
    Ok(g.record)
}

/// `delaytrack filter`: runs the filter on recorded measurements and writes `estimates.csv`.
pub fn replay(sc: &Scenario, measurements: &Path, out: &Path, ui: Ui) -> Result<PathBuf, CommandError> {
    let rec = output::read_measurements(measurements, &sc.system.graph).map_err(|e| match e {
        // a file that cannot be opened is bad input named by its flag
        OutputError::Io(io) => CommandError::Input(format!("--measurements {}: {}", measurements.display(), io.source)),
        e => e.into(),
    })?;
    // the trials are the recorded file's (scenario.json says how many were filtered)
    let sc = &Scenario { trials: rec.len() as u64, ..sc.clone() };
    let gains = resolve_gains(sc, ui)?;
    let sc = &*sc.with_weights_of(&gains);
    std::fs::create_dir_all(out).map_err(|e| OutputError::io(out, e))?;
    let path = out.join("estimates.csv");
    let mut w = output::CsvWriter::for_rows::<output::EstimateRow>(&path)?;
    for (t, y) in rec.iter().enumerate() {
        let mut filters = simulation::make_filters(sc, &gains.K, DelayCompensation::Exact);
        let xhat = simulation::run_filters(&mut filters, y, sc.system.xhat_0)?;
        output::write_estimates(&mut w, t as u64, &xhat)?;
    }
    w.finish()?;
    output::write_json(&out.join("scenario.json"), &ResolvedScenarioJson::new(sc, &gains.K))?;
    Ok(path)
}

/// Most sensors for which `analyze` predicts the MSE: the factored prediction costs about
/// N^2 x horizon, seconds at N = 100, many minutes at N = 1000 (tests/design_limits.rs
/// geo1000_factored_prediction).
pub const PREDICT_MAX_SENSORS: usize = 300;

/// Everything `delaytrack analyze` reports ([`analyze`], printed by [`crate::ui::analyze`]).
#[derive(Debug, Clone)]
pub struct AnalyzeOutcome {
    pub report: AnalysisReport,
    /// The method of the gains analysed (`lmi`, `file`, ...).
    pub gains_method: String,
    /// [`info_limit_mse`] of the scenario.
    pub info_limit_mse: Option<f64>,
    /// [`predicted_mse_scalable`] for a stable loop of at most [`PREDICT_MAX_SENSORS`] sensors.
    pub predicted: Option<(crate::math::prediction::FactoredPrediction, f64)>,
}

/// `delaytrack analyze`: [`analyze_scenario`], the information limit and, where affordable, the
/// predicted MSE of the gains.
pub fn analyze_all(sc: &Scenario, scan_limit: usize, ui: Ui) -> Result<AnalyzeOutcome, CommandError> {
    let (report, g) = analyze_scenario(sc, scan_limit, ui)?;
    let info_limit_mse = info_limit_mse(sc);
    let predicted =
        if report.stable && sc.n() <= PREDICT_MAX_SENSORS { predicted_mse_scalable(sc, &g.K) } else { None };
    Ok(AnalyzeOutcome { report, gains_method: g.record.method, info_limit_mse, predicted })
}
