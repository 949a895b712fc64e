//! Gain resolution shared by every command: read the scenario's gains file, tune, solve the LMI,
//! or optimise the predicted MSE ([`crate::gain`]).

use super::{CommandError, Ui};
use crate::gain::{optimal, tuned, GainError, GainsFile};
use crate::scenario::{GainMethod, ResolvedGains, Scenario};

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
pub(super) fn optimal_gains(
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
    let cl = sc.closed_loop(d.gains.clone())?;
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
