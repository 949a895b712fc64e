//! What `compare` and `links` print: every method's steady-state MSE against the centralized KF
//! and the information limit; the link-model sweep.

use std::fmt::Write;
use std::path::Path;

use super::{fixed, or_dash, sci, text};
use crate::commands::links::LinksReport;
use crate::commands::CompareReport;

/// `compare`'s table (a scenario of `n_sensors` sensors, files in `out`).
pub fn compare(r: &CompareReport, n_sensors: usize, out: &Path) -> String {
    text(|o| {
        writeln!(
            o,
            "scenario {} ({} sensors, taubar {}, max delay {}, gains {}, {} trials x {} steps)",
            r.scenario, n_sensors, r.taubar, r.max_delay, r.gains_method, r.trials, r.steps
        )?;
        writeln!(o, "information limit {} (best estimator on the delayed network)", sci(r.info_limit, 4))?;
        writeln!(
            o,
            "{:<26} {:>12} {:>10} {:>9} {:>9} {:>12} {:>10} {:>7} {:>9} {:>8} {:>9}",
            "method",
            "ss MSE",
            "+/- 95%",
            "x KF",
            "x limit",
            "predicted",
            "rho aug",
            "stable",
            "msg/step",
            "num/msg",
            "design s"
        )?;
        for m in &r.methods {
            if let Some(why) = &m.skipped {
                writeln!(o, "{:<26} skipped: {why}", m.method)?;
                continue;
            }
            let st = match m.stable {
                Some(true) => "yes",
                Some(false) => "NO",
                None => "-",
            };
            writeln!(
                o,
                "{:<26} {:>12.4e} {:>10} {:>9.3} {:>9} {:>12} {:>10} {:>7} {:>9} {:>8} {:>9}",
                m.method,
                m.steady_state_mse,
                ci_cell(m.steady_state_mse_ci95),
                m.ratio_to_centralized_kf,
                fixed(m.ratio_to_info_limit, 3),
                sci(m.predicted_mse, 4),
                fixed(m.rho_augmented, 6),
                st,
                or_dash(m.messages_per_step),
                or_dash(numbers_per_message(m)),
                fixed(m.design_seconds, 2)
            )?;
        }
        if r.trials < 2 {
            writeln!(o, "(one trial gives no 95% interval: `-` in the +/- column)")?;
        }
        writeln!(
            o,
            "num/msg: numbers a message carries; design s: offline design time (`-`: none; kcf, icf, hcmci: their set-up, no optimisation); icf and hcmci run {} consensus round(s) a step",
            r.peer_rounds
        )?;
        if let Some(t) = r.optimal_design_seconds {
            writeln!(
                o,
                "optimal gain design time {t:.2} s (stopped by the {} rule)",
                r.optimal_stopped_by.as_deref().unwrap_or("?")
            )?;
        }
        if let Some(stop) = &r.optimal_weights_stop {
            writeln!(o, "optimal weights: stopped by the {stop} rule (see compare.json: optimal_weights)")?;
        }
        if let Some(q) = &r.quick {
            writeln!(o, "--quick: {q}")?;
        }
        if let Some(q) = &r.skipped_designs {
            writeln!(o, "--skip-designs: {q}")?;
        }
        writeln!(o, "elapsed {:.2} s; files in {}", r.elapsed_s, out.display())?;
        Ok(())
    })
}

/// `links`' table (a scenario of `n_sensors` sensors and delay bound `taubar`, files in `out`).
pub fn links(r: &LinksReport, n_sensors: usize, taubar: usize, out: &Path) -> String {
    text(|o| {
        writeln!(
            o,
            "scenario {} ({} sensors, taubar {}, gains {}, {} trials x {} steps, tau_min {})",
            r.scenario, n_sensors, taubar, r.gains_method, r.trials, r.steps, r.tau_min
        )?;
        writeln!(o, "fixed delays, no loss: steady-state MSE {:.4e}", r.fixed_mse)?;
        writeln!(o, "hold certificate      rho_augmented with taubar_ij {:.6}", r.rho_hold)?;
        writeln!(o,
            "on-arrival (frozen)   rho at tau_min {:.6}, at taubar {:.6}, max of {} random patterns {:.6} (necessary only, not a certificate)",
            r.on_arrival.at_tau_min, r.on_arrival.at_taubar, r.on_arrival.random_patterns, r.on_arrival.random_max
        )?;
        writeln!(
            o,
            "{:>10} {:>11} {:>9} {:>6} {:>14} {:>11} {:>9}",
            "sweep", "processing", "variation", "drop", "steady MSE", "ci95", "x fixed"
        )?;
        for x in &r.rows {
            writeln!(
                o,
                "{:>10} {:>11} {:>9} {:>6.2} {:>14.4e} {:>11} {:>9.3}",
                x.sweep,
                x.processing,
                x.variation,
                x.drop,
                x.steady_state_mse,
                ci_cell(x.steady_state_mse_ci95),
                x.ratio_to_fixed
            )?;
        }
        if r.trials < 2 {
            writeln!(o, "(one trial gives no 95% interval: `-` in the ci95 column)")?;
        }
        writeln!(o, "files in         {}", out.display())?;
        Ok(())
    })
}

/// The numbers one message of `m` carries (its scalars over its messages per step).
fn numbers_per_message(m: &crate::commands::compare::CompareMethod) -> Option<usize> {
    match (m.messages_per_step, m.scalars_per_step) {
        (Some(n), Some(s)) if n > 0 => Some(s / n),
        _ => None,
    }
}

/// A table cell of a 95% interval's half-width: `-` where there is none (one trial).
fn ci_cell(ci: f64) -> String {
    sci(ci.is_finite().then_some(ci), 2)
}
