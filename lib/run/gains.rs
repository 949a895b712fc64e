//! Gain resolution shared by every command and the deployment's launcher: read the scenario's gains file, tune, solve the LMI,
//! or optimise the predicted MSE ([`crate::math::gain`]).

use serde::{Deserialize, Serialize};

use thiserror::Error;

use super::progress::Ui;
use crate::math::analysis::AnalysisError;
use crate::math::gain::{optimal, tuned, GainError, GainsFile, ResolvedGains};
use crate::run::scenario::{GainMethod, Scenario, ScenarioError};

/// Gain resolution failed: the scenario's gains file, a design, or the analysis of a designed
/// loop. The messages are the wrapped errors' own.
#[derive(Debug, Error)]
pub enum ResolveError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Gain(#[from] GainError),
    #[error(transparent)]
    Analysis(#[from] AnalysisError),
}

impl ResolveError {
    /// 2 for bad input (the scenario, a gains file, a build without the LMI), 1 for a failed
    /// design ([`GainError::exit_code`]).
    pub fn exit_code(&self) -> i32 {
        match self {
            ResolveError::Scenario(_) => 2,
            ResolveError::Gain(g) => g.exit_code(),
            ResolveError::Analysis(_) => 1,
        }
    }
}

/// `info` of a `tuned` gains file: the tuned family's `(a, b)` and its certificate.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TunedInfo {
    pub a: f64,
    pub b: f64,
    pub rho_augmented: f64,
    pub evaluations: usize,
    pub delays: Vec<Vec<usize>>,
}

/// The tuned family's `(a, b)` of any gains record that has them ([`TunedInfo`]).
#[derive(Debug, Clone, Copy, Deserialize)]
pub struct FamilyAb {
    pub a: f64,
    pub b: f64,
}

/// `info` of an `optimal` / `robust-optimal` gains file ([`optimal::OptimalDesign`]).
#[derive(Debug, Clone, Serialize)]
pub struct OptimalInfo {
    pub predicted_mse: f64,
    pub predicted_mse_per_set: Vec<f64>,
    pub start: String,
    pub start_predicted_mse: f64,
    pub rho_augmented: Vec<Option<f64>>,
    pub certified_stable: bool,
    pub iterations: usize,
    pub stopped_by: String,
    pub relative_gradient: f64,
    pub evaluations: usize,
    pub design_seconds: f64,
    pub delays: Vec<Vec<usize>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub delay_sets: Option<Vec<Vec<Vec<usize>>>>,
}

/// `info` of an `lmi` gains file.
#[derive(Debug, Clone, Serialize)]
pub struct LmiInfo {
    pub alpha: f64,
    pub margin: f64,
    pub status: String,
    pub iterations: u32,
    pub solve_seconds: f64,
    pub rho_delay_free: f64,
}

/// `info` of a `matrix-weights` gains file ([`matrix_weight_gains`]): the matrix consensus
/// weights designed jointly with the gains from the joint scalar optimum.
#[derive(Debug, Clone, Serialize)]
pub struct MatrixWeightInfo {
    pub predicted_mse: f64,
    /// The start: the joint scalar weights and gains (`consensus_optimal_weights`).
    pub start_predicted_mse: f64,
    /// Dense spectral radius of the homogeneous matrix-weight error recursion.
    pub rho_augmented: f64,
    pub certified_stable: bool,
    pub iterations: usize,
    pub max_iterations: usize,
    pub stopped_by: String,
    pub relative_gradient: f64,
    pub evaluations: usize,
    /// The matrix-weight design alone (after the optimal gain and the joint scalar design).
    pub design_seconds: f64,
    pub delays: Vec<Vec<usize>>,
}

/// Default iteration cap of the matrix-weight design (`design --weights matrix`, `compare`).
pub const MATRIX_ITERATIONS: usize = 100;

/// A typed `info` as the gains file's JSON object.
fn info_map<T: Serialize>(info: &T) -> serde_json::Map<String, serde_json::Value> {
    match serde_json::to_value(info) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => serde_json::Map::new(),
    }
}

impl FamilyAb {
    /// `(a, b)` from a gains record's `info`, when it has both as numbers.
    pub fn of(g: &GainsFile) -> Option<(f64, f64)> {
        serde_json::from_value::<FamilyAb>(serde_json::Value::Object(g.info.clone())).ok().map(|f| (f.a, f.b))
    }
}

/// Resolves the scenario's gains: read the file, tune, or solve the LMI.
pub fn resolve_gains(sc: &Scenario, ui: Ui) -> Result<ResolvedGains, ResolveError> {
    match sc.gains.method {
        GainMethod::File => {
            let g = sc.read_gains_file()?;
            check_stable(sc, &g)?;
            Ok(g)
        }
        GainMethod::Tuned => {
            let pb = ui.spinner("tuning gains (augmented rho)");
            let t = tuned::design(&sc.system.W, &sc.system.F(), &sc.system.Dbar, &[&sc.system.delays], |n| {
                pb.set_message(format!("tuning gains: {n} evaluations"))
            })?;
            pb.finish_and_clear();
            let info = info_map(&TunedInfo {
                a: t.a,
                b: t.b,
                rho_augmented: t.rho,
                evaluations: t.evaluations,
                delays: sc.system.delays.matrix().to_vec(),
            });
            Ok(ResolvedGains::scalar(GainsFile::new(GainMethod::Tuned.as_str(), info, &sc.system.positions, &t.K), t.K))
        }
        GainMethod::Lmi => lmi_gains(sc, ui),
        GainMethod::Optimal => {
            Ok(optimal_gains(sc, ui, std::slice::from_ref(&sc.system.delays), GainMethod::Optimal)?.0)
        }
        GainMethod::RobustOptimal => {
            Ok(optimal_gains(sc, ui, &optimal::robust_sets(&sc.system), GainMethod::RobustOptimal)?.0)
        }
        GainMethod::Local => {
            let pb = ui.spinner("local gains (per sensor) and their certificate");
            let g = crate::math::gain::local::resolve(&sc.system)?;
            pb.finish_and_clear();
            Ok(g)
        }
        GainMethod::Information => {
            let pb = ui.spinner("information weights: tuning the fusion on the predicted MSE");
            let refine = sc.gains.refine_iterations;
            let g = crate::math::gain::information::resolve(&sc.system, refine, |stage, n, j| {
                pb.set_message(format!("information weights: {stage} {n}, predicted MSE {j:.4e}"))
            })?;
            pb.finish_and_clear();
            Ok(g)
        }
    }
}

/// A gains file given by the user (`--gains FILE`, a scenario file's `gains.path`; not the
/// built-in paper scenario's) is run only when the project's certificate
/// ([`optimal::certify`]) finds its closed loop stable for the scenario's delays, or with
/// `--allow-unstable`. Gains with matrix consensus weights are not checked here.
fn check_stable(sc: &Scenario, g: &ResolvedGains) -> Result<(), GainError> {
    let built_in = matches!(sc.source, crate::run::scenario::Source::BuiltIn) && !sc.gains.from_flag;
    if sc.gains.allow_unstable || built_in || g.W.is_some() {
        return Ok(());
    }
    let (stable, rho) = optimal::certify(&sc.system, &g.K, &sc.system.delays)?;
    if stable {
        return Ok(());
    }
    let path = match &sc.source {
        _ if sc.gains.from_flag => format!("--gains {}", sc.gains.path.as_deref().unwrap_or_default()),
        crate::run::scenario::Source::File(f) => format!(
            "{} (gains.path of {})",
            f.parent().unwrap_or(std::path::Path::new("")).join(sc.gains.path.as_deref().unwrap_or_default()).display(),
            f.display()
        ),
        crate::run::scenario::Source::BuiltIn => sc.gains.path.clone().unwrap_or_default(),
    };
    let rho = rho.map_or(String::new(), |r| format!(", augmented spectral radius {r:.6} >= 1"));
    Err(GainError::File {
        path,
        msg: format!(
            "the closed loop of these gains is unstable for the scenario's delays (taubar {}{rho}); the estimates would diverge. Design stable gains (`delaytrack design`) or run them anyway with --allow-unstable",
            sc.system.delays.taubar()
        ),
    })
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
pub(crate) fn optimal_gains(
    sc: &Scenario,
    ui: Ui,
    sets: &[crate::math::network::Delays],
    method: GainMethod,
) -> Result<(ResolvedGains, OptimalInfo), ResolveError> {
    // The predicted MSE is not convex in K: start from the LMI gain (when it is at hand and
    // stable) and from the best tuned-family gain, and keep the better optimum.
    let start = lmi_start(sc, ui);
    // The two starts are independent: run them on two threads (rayon::join; the same results
    // as one after the other, half the wall time on two idle cores). An LMI gain that is not
    // stable for these delays is no start: that thread stops after its certificate instead of
    // repeating the tuned-family design.
    let pb = ui.spinner("optimising gains (predicted MSE)");
    let progress = |from: &'static str| {
        let pb = &pb;
        move |it: usize, j: f64| {
            pb.set_message(format!("optimising gains from the {from} start: iteration {it}, predicted MSE {j:.4e}"))
        }
    };
    let (from_tuned, from_lmi) = rayon::join(
        || optimal::design(&sc.system, sets, None, optimal::OptimalOptions::default(), progress("tuned")),
        || {
            start.as_deref().map(|k| {
                optimal::design_from_given(&sc.system, sets, k, optimal::OptimalOptions::default(), progress("LMI"))
            })
        },
    );
    let d = match from_lmi {
        Some(Ok(Some(from_lmi))) => match from_tuned {
            Ok(t) if t.predicted_mse < from_lmi.predicted_mse => t,
            _ => from_lmi,
        },
        _ => from_tuned?,
    };
    pb.finish_and_clear();
    let info = OptimalInfo {
        predicted_mse: d.predicted_mse,
        predicted_mse_per_set: d.predicted_per_set.clone(),
        start: d.start.clone(),
        start_predicted_mse: d.start_mse,
        rho_augmented: d.rho.clone(),
        certified_stable: true,
        iterations: d.iterations,
        stopped_by: d.stop.as_str().to_string(),
        relative_gradient: d.relative_gradient,
        evaluations: d.evaluations,
        design_seconds: d.seconds,
        delays: sc.system.delays.matrix().to_vec(),
        delay_sets: (sets.len() > 1).then(|| sets.iter().map(|s| s.matrix().to_vec()).collect()),
    };
    let record = GainsFile::new(method.as_str(), info_map(&info), &sc.system.positions, &d.K);
    Ok((ResolvedGains::scalar(record, d.K), info))
}

#[cfg(feature = "lmi")]
fn lmi_gains(sc: &Scenario, ui: Ui) -> Result<ResolvedGains, ResolveError> {
    use crate::math::gain::lmi;
    let pb = ui.spinner("solving the LMI (clarabel)");
    let d = match sc.gains.alpha {
        Some(a) => lmi::design_lmi(&sc.system.W, &sc.system.F(), &sc.system.Dbar, a),
        None => lmi::design_lmi_best_alpha(&sc.system.W, &sc.system.F(), &sc.system.Dbar, 0.5, 1.0, 1e-4),
    }
    .map_err(GainError::from)?;
    pb.finish_and_clear();
    let cl = sc.system.closed_loop(d.gains.clone())?;
    let info = info_map(&LmiInfo {
        alpha: d.alpha,
        margin: d.margin,
        status: d.status.clone(),
        iterations: d.iterations,
        solve_seconds: d.solve_seconds,
        rho_delay_free: cl.rho_delay_free()?,
    });
    Ok(ResolvedGains::scalar(GainsFile::new(GainMethod::Lmi.as_str(), info, &sc.system.positions, &d.gains), d.gains))
}

#[cfg(not(feature = "lmi"))]
fn lmi_gains(_sc: &Scenario, _ui: Ui) -> Result<ResolvedGains, ResolveError> {
    Err(GainError::LmiUnavailable.into())
}

/// Delay-aware scalar weights jointly with the gains ([`crate::math::gain::weights::design_joint`])
/// from the gains `K` and the scenario's weights, at most `cap` iterations (`None`: the
/// default cap); `None` when the optimiser fails.
pub(crate) fn joint_weights(
    sc: &Scenario,
    ui: Ui,
    K: &[nalgebra::Matrix6<f64>],
    cap: Option<usize>,
) -> Option<crate::math::gain::weights::JointDesign> {
    let pb = ui.spinner("optimising weights and gains (predicted MSE)");
    let mut opts = crate::math::gain::weights::JointOptions::default();
    opts.max_iterations = cap.unwrap_or(opts.max_iterations);
    let r = crate::math::gain::weights::design_joint(&sc.system, &sc.system.delays, K, &sc.system.W, opts, |it, j| {
        pb.set_message(format!("weights and gains: iteration {it}, predicted MSE {j:.4e}"))
    });
    pb.finish_and_clear();
    r.ok()
}

/// Matrix consensus weights `W_ij` and gains `K_i` minimising the predicted MSE
/// ([`crate::math::gain::matrix_weights::design_matrix_weights`], at most `iterations` BFGS
/// iterations) from the joint scalar design `joint`, as gains carrying their weights.
pub fn matrix_weight_gains(
    sc: &Scenario,
    ui: Ui,
    joint: &crate::math::gain::weights::JointDesign,
    iterations: usize,
) -> Result<(ResolvedGains, MatrixWeightInfo), ResolveError> {
    let pb = ui.spinner("optimising matrix weights and gains (predicted MSE)");
    let opts = crate::math::gain::weights::JointOptions { max_iterations: iterations, ..Default::default() };
    let m = crate::math::gain::matrix_weights::design_matrix_weights(
        &sc.system,
        &sc.system.delays,
        &joint.K,
        &joint.W,
        opts,
        |it, j| pb.set_message(format!("matrix weights and gains: iteration {it}, predicted MSE {j:.4e}")),
    )?;
    pb.finish_and_clear();
    let info = MatrixWeightInfo {
        predicted_mse: m.predicted_mse,
        start_predicted_mse: m.start_mse,
        rho_augmented: m.rho,
        certified_stable: m.rho < 1.0,
        iterations: m.iterations,
        max_iterations: iterations,
        stopped_by: m.stop.as_str().to_string(),
        relative_gradient: m.relative_gradient,
        evaluations: m.evaluations,
        design_seconds: m.seconds,
        delays: sc.system.delays.matrix().to_vec(),
    };
    let record = GainsFile::new(MATRIX_WEIGHTS_METHOD, info_map(&info), &sc.system.positions, &m.K)
        .with_matrix_weights(&sc.system.graph, &m.W);
    Ok((ResolvedGains { K: m.K, record, W: Some(m.W) }, info))
}

/// The `method` of a gains file with matrix weights.
pub const MATRIX_WEIGHTS_METHOD: &str = "matrix-weights";

/// `delaytrack design --weights matrix`: the optimal gain, the joint scalar weights from it and
/// the matrix weights from those ([`matrix_weight_gains`]).
pub fn design_matrix_weight_gains(sc: &Scenario, ui: Ui, iterations: usize) -> Result<ResolvedGains, ResolveError> {
    let (opt, _) = optimal_gains(sc, ui, std::slice::from_ref(&sc.system.delays), GainMethod::Optimal)?;
    let joint = joint_weights(sc, ui, &opt.K, None)
        .ok_or_else(|| GainError::Design("the joint scalar weight design (the matrix design's start) failed".into()))?;
    Ok(matrix_weight_gains(sc, ui, &joint, iterations)?.0)
}
