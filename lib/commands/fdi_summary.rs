//! `summary.json`'s `fdi` object of `simulate`: each trial's counterfactual runs (with and
//! without the faults and FDI, on the same truth and noise), detection and false alarms.

use std::path::Path;

use serde::Serialize;

use super::CommandError;
use crate::io::output;
use crate::math::fdi::{FdiSetup, FdiStatus};
use crate::math::filter::DelayCompensation;
use crate::run::scenario::Scenario;
use crate::run::simulation::{self, steady_state_start, tail_mean};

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
    /// The median and the 90th percentile (nearest rank) of the delays, and the trials detected
    /// within 10 steps of `start`.
    pub detection_delay_median: Option<u64>,
    pub detection_delay_p90: Option<u64>,
    pub detection_delay_max: Option<u64>,
    pub detected_within_10: u64,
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
    /// Fraction of a degraded neighbour's weight moved to `w_ii` ([`crate::math::fdi::FdiSpec::downweight`]).
    pub downweight: f64,
    /// Augmented spectral radius while sensor `s` alone is isolated (`K_s = 0`) and its
    /// neighbours down-weight it by `downweight`, per `s` ([`crate::math::fdi::isolated_radii`]); and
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
    /// Flag onsets per sensor in the fault-free runs with FDI (armed steps), and in the runs with
    /// the faults at sensor-steps without an active fault (false isolations, sensor by sensor).
    pub false_alarm_onsets_per_sensor: Vec<u64>,
    pub false_alarm_onsets_per_sensor_with_faults: Vec<u64>,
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
pub(super) struct FdiAcc {
    setup: FdiSetup,
    ss: usize,
    /// Mean MSE series: with FDI, without, fault-free, fault-free with FDI.
    mse: [Vec<f64>; 4],
    sensor: [Vec<f64>; 3],
    detection: Vec<Vec<Option<u64>>>,
    fa_clean: (u64, u64, u64),
    fa_fault: (u64, u64),
    /// Flag onsets per sensor: fault-free with FDI, and with the faults at healthy sensor-steps.
    onsets: [Vec<u64>; 2],
}

/// The nearest-rank `q` quantile of sorted values.
fn nearest_rank(sorted: &[u64], q: f64) -> Option<u64> {
    let r = (q * sorted.len() as f64).ceil() as usize;
    sorted.get(r.clamp(1, sorted.len().max(1)) - 1).copied()
}

/// Flag onsets and flagged steps among the armed steps (`k > warmup`) where `counted(k, i)`;
/// each sensor's onsets are also added to `per_sensor[i]`.
fn count_alarms(
    status: &[Vec<Option<FdiStatus>>],
    warmup: u64,
    counted: impl Fn(u64, usize) -> bool,
    per_sensor: &mut [u64],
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
            per_sensor[i] += (now && !before) as u64;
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
    pub(super) fn new(sc: &Scenario, setup: FdiSetup) -> Self {
        let len = sc.steps as usize + 1;
        FdiAcc {
            setup,
            ss: steady_state_start(sc.steps),
            mse: std::array::from_fn(|_| vec![0.0; len]),
            sensor: std::array::from_fn(|_| vec![0.0; sc.n()]),
            detection: vec![Vec::new(); sc.faults.len()],
            fa_clean: (0, 0, 0),
            fa_fault: (0, 0),
            onsets: [vec![0; sc.n()], vec![0; sc.n()]],
        }
    }

    /// Runs the counterfactuals of one trial; `main` is the configured run (its estimates and
    /// FDI statuses), reused where it is one of the four.
    pub(super) fn add_trial(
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
        let [clean_onsets, fault_onsets] = &mut self.onsets;
        let c = count_alarms(&free_fdi.1, w, |_, _| true, clean_onsets);
        self.fa_clean = (self.fa_clean.0 + c.0, self.fa_clean.1 + c.1, self.fa_clean.2 + c.2);
        let healthy = |k: u64, i: usize| !sc.faults.iter().any(|f| f.sensor == i && f.active(k));
        let c = count_alarms(&with.1, w, healthy, fault_onsets);
        self.fa_fault = (self.fa_fault.0 + c.0, self.fa_fault.1 + c.2);
        Ok(())
    }

    pub(super) fn finish(
        mut self,
        sc: &Scenario,
        K: &[nalgebra::Matrix6<f64>],
        out: &Path,
    ) -> Result<FdiSummary, CommandError> {
        let t = sc.trials as f64;
        for m in self.mse.iter_mut().chain(self.sensor.iter_mut()) {
            m.iter_mut().for_each(|v| *v /= t);
        }
        let mut w = output::CsvWriter::for_rows::<output::FdiMseRow>(&out.join("fdi_mse.csv"))?;
        for k in 0..=sc.steps as usize {
            let m = |r: usize| output::Real(self.mse[r][k]);
            w.write(&output::FdiMseRow {
                step: k as u64,
                with_fdi: m(0),
                without_fdi: m(1),
                fault_free: m(2),
                fault_free_fdi: m(3),
            })?;
        }
        w.finish()?;
        let ss = self.ss;
        let m: Vec<f64> = self.mse.iter().map(|v| tail_mean(v, ss)).collect();
        let faults = sc
            .faults
            .iter()
            .zip(&self.detection)
            .map(|(f, d)| {
                let mut delays: Vec<u64> = d.iter().flatten().map(|k| k - f.start).collect();
                delays.sort_unstable();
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
                    detection_delay_median: nearest_rank(&delays, 0.5),
                    detection_delay_p90: nearest_rank(&delays, 0.9),
                    detection_delay_max: delays.iter().max().copied(),
                    detected_within_10: delays.iter().filter(|&&d| d <= 10).count() as u64,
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
            rho_isolated: crate::math::fdi::isolated_radii(&sc.system, K, self.setup.spec.downweight)?,
            rho_isolated_no_downweight: crate::math::fdi::isolated_radii(&sc.system, K, 0.0)?,
            covariance: "predicted steady state of the error recursion (prediction::innovation_covariances)".into(),
            threshold: tests.iter().map(|t| t.threshold).collect(),
            scale: tests.iter().map(|t| t.scale).collect(),
            dof: tests.iter().map(|t| t.dof).collect(),
            faults,
            false_alarms_per_1000: per_1000(self.fa_clean.0, self.fa_clean.2),
            flagged_fraction_fault_free: self.fa_clean.1 as f64 / self.fa_clean.2.max(1) as f64,
            false_alarms_per_1000_with_faults: per_1000(self.fa_fault.0, self.fa_fault.1),
            false_alarm_onsets_per_sensor: std::mem::take(&mut self.onsets[0]),
            false_alarm_onsets_per_sensor_with_faults: std::mem::take(&mut self.onsets[1]),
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
