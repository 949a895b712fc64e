//! What `simulate` and `filter` print: the run's summary (the numbers of `summary.json`).

use std::fmt::Write;
use std::path::Path;

use super::{or_dash, text};
use crate::commands::SimulationSummary;

/// `simulate`'s summary of `r` (a scenario of `n_sensors` sensors, files in `out`).
pub fn simulate(r: &SimulationSummary, n_sensors: usize, out: &Path) -> String {
    text(|o| {
        writeln!(
            o,
            "scenario         {} ({} sensors, taubar {}, max delay {}, gains {})",
            r.scenario, n_sensors, r.taubar, r.max_delay, r.gains_method
        )?;
        writeln!(o, "trials x steps   {} x {}", r.trials, r.steps)?;
        if r.steady_state_mse_ci95.is_finite() {
            writeln!(
                o,
                "steady-state MSE {:.6e} (+/- {:.2e}, 95%, last half of the steps)",
                r.steady_state_mse, r.steady_state_mse_ci95
            )?;
        } else {
            writeln!(
                o,
                "steady-state MSE {:.6e} (last half of the steps; one trial gives no 95% interval)",
                r.steady_state_mse
            )?;
        }
        writeln!(o, "final MSE        {:.6e}", r.final_mse)?;
        writeln!(o, "rho delay-free   {:.6}", r.rho_delay_free)?;
        writeln!(
            o,
            "rho augmented    {:.6} ({}; {})",
            r.rho_augmented,
            if r.stable { "stable" } else { "UNSTABLE" },
            r.rho_method
        )?;
        if let Some(l) = &r.links {
            writeln!(
                o,
                "links            {} delays, drop {} ({}), {}: {}",
                l.model.variation.as_str(),
                l.model.drop,
                l.model.drop_model.as_str(),
                l.model.processing.as_str(),
                l.note
            )?;
        }
        if let Some(f) = &r.fdi {
            writeln!(
                o,
                "FDI              {} (window {}, p_fa {:e}, warm-up {} steps)",
                if f.enabled { "on" } else { "off (compared)" },
                f.window,
                f.p_fa,
                f.warmup
            )?;
            for x in &f.faults {
                writeln!(o,
                    "fault            {} on sensor {} from step {} ({}): detected in {}/{} trials ({} within 10 steps), delay mean {:.2}, median {}, p90 {}, max {}",
                    x.kind,
                    x.sensor,
                    x.start,
                    x.magnitude,
                    x.detected_trials,
                    x.trials,
                    x.detected_within_10,
                    x.detection_delay_mean,
                    or_dash(x.detection_delay_median),
                    or_dash(x.detection_delay_p90),
                    or_dash(x.detection_delay_max)
                )?;
            }
            writeln!(
                o,
                "false alarms     {:.3} per 1000 sensor-steps without faults ({} sensor-steps), {:.3} with the faults",
                f.false_alarms_per_1000, f.sensor_steps_fault_free, f.false_alarms_per_1000_with_faults
            )?;
            writeln!(
                o,
                "flag onsets      per sensor without faults {:?}, with the faults (healthy sensors) {:?}",
                f.false_alarm_onsets_per_sensor, f.false_alarm_onsets_per_sensor_with_faults
            )?;
            writeln!(
                o,
                "steady MSE       with FDI {:.4e}, without {:.4e}, fault-free {:.4e} (ratios {:.3}, {:.3})",
                f.mse_with_fdi,
                f.mse_without_fdi,
                f.mse_fault_free,
                f.ratio_with_fdi_to_fault_free,
                f.ratio_without_fdi_to_fault_free
            )?;
        }
        writeln!(o, "elapsed          {:.2} s; files in {}", r.elapsed_s, out.display())?;
        Ok(())
    })
}

/// `filter`'s line: the estimates file written.
pub fn filter(estimates: &Path) -> String {
    format!("wrote {}\n", estimates.display())
}
