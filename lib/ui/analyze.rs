//! What `analyze` and `design` print: the analysis as text or one JSON object, and the gains
//! file written.

use std::fmt::Write;
use std::path::Path;

use super::text;
use crate::commands::analyze::{AnalyzeOutcome, PREDICT_MAX_SENSORS};
use crate::math::gain::GainsFile;

/// `analyze --json`: the [`crate::math::analysis::AnalysisReport`] with the information limit and the
/// predicted MSE added (`info_limit_mse`, `predicted_mse*`), pretty-printed, with a newline.
pub fn analyze_json(a: &AnalyzeOutcome) -> Result<String, serde_json::Error> {
    let (limit, pred) = (a.info_limit_mse, a.predicted);
    let mut v = serde_json::to_value(&a.report)?;
    if let Some(o) = v.as_object_mut() {
        o.insert("info_limit_mse".into(), limit.into());
        o.insert("predicted_mse".into(), pred.map(|(p, _)| p.mse).into());
        o.insert("predicted_mse_ratio_to_info_limit".into(), pred.zip(limit).map(|((p, _), l)| p.mse / l).into());
        o.insert("predicted_mse_horizon".into(), pred.map(|(p, _)| p.horizon).into());
        o.insert("predicted_mse_tail_estimate".into(), pred.map(|(p, _)| p.tail_estimate).into());
        o.insert("predicted_mse_seconds".into(), pred.map(|(_, t)| t).into());
    }
    super::pretty_json(&v)
}

/// `analyze`'s text: observability, the radii, Theorem 1, the largest stable uniform delay, the
/// information limit, the predicted MSE and the verdict.
pub fn analyze(a: &AnalyzeOutcome) -> String {
    let (r, limit, pred) = (&a.report, a.info_limit_mse, a.predicted);
    text(|o| {
        writeln!(o, "gains                      {}", a.gains_method)?;
        writeln!(
            o,
            "observable (W(x)F, Dbar_H)  {} (detectable {}, PBH margin {:.3e}, unobservable eigenvalues {:?})",
            r.observable, r.detectable, r.observability.margin, r.observability.unobservable_eigenvalues
        )?;
        writeln!(o, "rho(Fhat) delay-free       {:.6}", r.rho_delay_free)?;
        writeln!(o, "rho augmented (actual)     {:.6}  (max delay {})", r.rho_augmented, r.max_delay)?;
        writeln!(o, "rho augmented (all taubar) {:.6}  (taubar {})", r.rho_augmented_worst, r.taubar)?;
        let lhs: Vec<String> = r.theorem1.iter().map(|p| format!("{}:{:.4}", p.tau, p.lhs)).collect();
        writeln!(o, "Theorem 1 lhs (tau:lhs)    {}", lhs.join(" "))?;
        match (r.max_uniform_delay, r.first_unstable_uniform_delay) {
            (Some(d), None) => {
                writeln!(o, "max uniform delay          >= {d} (stable at every uniform delay 0..={d} scanned)")?
            }
            (Some(d), Some(u)) => writeln!(o, "max uniform delay          {d} (unstable at {u})")?,
            _ => writeln!(o, "max uniform delay          none (unstable even without delay)")?,
        }
        match limit {
            Some(l) => writeln!(o, "information limit MSE      {l:.6e} (best estimator on the delayed network)")?,
            None => writeln!(o, "information limit MSE      - (needs the tdoa noise model)")?,
        }
        match (pred, limit) {
            (Some((p, t)), l) => writeln!(o,
                "predicted MSE              {:.6e}{} (factored impulse response, {} steps, {}, tail estimate {:.1e} relative, {t:.1} s)",
                p.mse,
                l.map(|l| format!(", {:.3}x the information limit", p.mse / l)).unwrap_or_default(),
                p.horizon,
                noise_columns(p.columns, p.columns_unfactored),
                p.tail_estimate
            )?,
            (None, _) => writeln!(o,
                "predicted MSE              - (needs the tdoa noise model, a stable loop and N <= {PREDICT_MAX_SENSORS})"
            )?,
        }
        writeln!(o, "verdict: {}", r.verdict)?;
        for note in &r.notes {
            writeln!(o, "note: {note}")?;
        }
        Ok(())
    })
}

/// `design`'s lines: the gains file written and the facts of the design (all but `delays`).
pub fn design(g: &GainsFile, out: &Path) -> String {
    text(|o| {
        writeln!(o, "wrote {} gains for {} sensors to {}", g.method, g.gains.len(), out.display())?;
        for (k, v) in &g.info {
            if k != "delays" {
                writeln!(o, "  {k:<16} {v}")?;
            }
        }
        Ok(())
    })
}

/// The size of the predictor's noise input matrix: `columns` after the measurement noise is
/// factored (each sensor's TDOA noise through at most `rank(H_i^T H_i) <= 3` columns), against
/// the `unfactored` columns of the model (3 process-noise columns and one per TDOA pair).
fn noise_columns(columns: usize, unfactored: usize) -> String {
    if columns < unfactored {
        format!(
            "{columns} noise input columns: 3 process noise and the TDOA noise factored to at most 3 per sensor, instead of {unfactored}: 3 and one per TDOA pair"
        )
    } else {
        format!("{columns} noise input columns: 3 process noise and one per TDOA pair; factoring the TDOA noise saves none here")
    }
}
