//! What `bench` prints: the scaling table, the in-process figures, one line per case.

use std::fmt::Write;

use super::{fixed, sci, text};
use crate::commands::bench::{Figure, ScalingRow};
use crate::run::scenario::Scenario;

/// `bench --scaling`: one row per network size.
pub fn scaling(rows: &[ScalingRow]) -> String {
    text(|o| {
        writeln!(
            o,
            "{:>6} {:>7} {:>8} {:>10} {:>10} {:>8} {:>10} {:>9} {:>10} {:>12} {:>10} {:>12} {:>12}",
            "N",
            "links",
            "order",
            "design s",
            "cert s",
            "matvecs",
            "dense s",
            "|diff|",
            "rho",
            "pred. MSE",
            "predict s",
            "sim ms/step",
            "gen ms/step"
        )?;
        for r in rows {
            writeln!(
                o,
                "{:>6} {:>7} {:>8} {:>10.3} {:>10.3} {:>8} {:>10} {:>9} {:>10.6} {:>12} {:>10} {:>12.3} {:>12.3}",
                r.n_sensors,
                r.links,
                r.order,
                r.design_local_s,
                r.certificate_sparse_s,
                r.certificate_matvecs,
                fixed(r.certificate_dense_s, 3),
                sci(r.certificate_difference, 1),
                r.rho_augmented,
                sci(r.predicted_mse, 4),
                fixed(r.predict_s, 2),
                r.simulate_step_ms,
                r.generate_step_ms
            )?;
        }
        Ok(())
    })
}

/// `bench --case figures` (or `--deployment`): the figures of scenario `s`, medians of `reps`.
pub fn figures(s: &Scenario, figs: &[Figure], reps: usize) -> String {
    text(|o| {
        writeln!(
            o,
            "scenario {} ({} sensors, {} steps, max delay {}), median of {reps}",
            s.name,
            s.n(),
            s.steps,
            s.system.delays.max_delay()
        )?;
        for f in figs {
            writeln!(o, "  {:<62} {:>14.3} {}", f.name, f.value, f.unit)?;
        }
        Ok(())
    })
}

/// `bench --case ...`: one case's result, a table row or (`--json`) one JSON line.
pub fn case(v: &serde_json::Value, json: bool) -> String {
    if json {
        format!("{v}\n")
    } else {
        format!("{}\n", crate::commands::bench::case_row(v))
    }
}
