//! The in-process Monte Carlo simulator: truth, measurements, and N sensor filters stepping in
//! lock-step with the delays applied by time stamp.
//!
//! Random streams (docs/design.md §6): trial `t` draws its process noise from a generator seeded
//! by `derive_seed(seed, TRUTH, t)` and its measurement noise from `derive_seed(seed, NOISE, t)`.
//! The deployment's supervisor uses the same [`TrialInputs::generate`], so both faces of
//! delaytrack see the same truth and measurements, faults ([`crate::fault`]) included; and the
//! sensor-nodes build their filters with the same [`make_filters`], so they run the same fault
//! detection and isolation ([`crate::fdi`]).
#![allow(non_snake_case)]

use nalgebra::{Matrix6, Vector3, Vector6};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::fault::{self, FaultSpec};
use crate::fdi::{Detector, FdiSetup, FdiStatus};
use crate::filter::{DelayCompensation, FilterError, SensorFilter, SensorSpec};
use crate::model::MotionModel;
use crate::scenario::{derive_seed, Scenario};

/// Seed purpose of the target path.
pub const PURPOSE_TRUTH: u64 = 10;
/// Seed purpose of the measurement noise.
pub const PURPOSE_NOISE: u64 = 11;

/// One trial's truth and measurements.
#[derive(Debug, Clone)]
pub struct TrialInputs {
    /// `x_k` for `k = 0..=steps`.
    pub truth: Vec<Vector6<f64>>,
    /// `y[k-1][i]`: sensor `i`'s measurement vector at step `k = 1..=steps` (neighbour order).
    pub y: Vec<Vec<Vec<f64>>>,
}

impl TrialInputs {
    /// Generates the target path (eq. 1) and the measurements (eq. 5-7) of trial `trial`, with
    /// the scenario's faults.
    pub fn generate(sc: &Scenario, trial: u64) -> Self {
        Self::generate_with_faults(sc, trial, &sc.faults)
    }

    /// [`TrialInputs::generate`] with other faults (none: the fault-free run of the same trial).
    pub fn generate_with_faults(sc: &Scenario, trial: u64, faults: &[FaultSpec]) -> Self {
        let model = sc.model();
        let mut truth_rng = ChaCha8Rng::seed_from_u64(derive_seed(sc.seed, PURPOSE_TRUTH, trial));
        let mut noise_rng = ChaCha8Rng::seed_from_u64(derive_seed(sc.seed, PURPOSE_NOISE, trial));
        let meas = sc.measurement();
        let mut truth = Vec::with_capacity(sc.steps as usize + 1);
        truth.push(sc.x_0);
        let mut y = Vec::with_capacity(sc.steps as usize);
        let mut x = sc.x_0;
        let mut frozen = vec![None; faults.len()];
        for k in 1..=sc.steps {
            let q = Vector3::from_fn(|_, _| {
                let e: f64 = StandardNormal.sample(&mut truth_rng);
                sc.sigma_q * e
            });
            x = model.propagate(&x, &q);
            truth.push(x);
            let mut yk = meas.measure(&x, &mut noise_rng);
            fault::apply(faults, &sc.graph, &sc.H, k, &x, &mut yk, &mut frozen);
            y.push(yk);
        }
        TrialInputs { truth, y }
    }
}

/// The filter of every sensor for the scenario and gains, with fault detection and isolation
/// when the scenario enables it (`[fdi] enabled`, `--fdi on`). Should its set-up fail (gains not
/// stable, so no steady state), the error is logged and the filters run without it;
/// [`FdiSetup::new`] reports the error itself.
pub fn make_filters(sc: &Scenario, K: &[Matrix6<f64>], compensation: DelayCompensation) -> Vec<SensorFilter> {
    let setup = if sc.fdi.enabled {
        FdiSetup::new(sc, K).map_err(|e| tracing::error!("{e}; running without FDI")).ok()
    } else {
        None
    };
    make_filters_with(sc, K, compensation, setup.as_ref())
}

/// The filter of every sensor, with the FDI tests of `fdi` when given.
pub fn make_filters_with(
    sc: &Scenario,
    K: &[Matrix6<f64>],
    compensation: DelayCompensation,
    fdi: Option<&FdiSetup>,
) -> Vec<SensorFilter> {
    let F = sc.F();
    (0..sc.n())
        .map(|i| {
            let links = sc.graph.neighbors(i).iter().map(|&j| (j, sc.W[(i, j)], sc.delays.tau(i, j))).collect();
            let f = SensorFilter::new(SensorSpec {
                id: i,
                F,
                w_ii: sc.W[(i, i)],
                links,
                H: sc.H[i].clone(),
                K: K[i],
                xhat_0: sc.xhat_0,
                compensation,
            });
            match fdi {
                Some(s) => f.with_detector(Detector::new(s.tests[i].clone())).with_downweight(s.spec.downweight),
                None => f,
            }
        })
        .collect()
}

/// Runs all sensor filters over the measurements `y` (indexed as in [`TrialInputs::y`]).
/// Returns `xhat[k][i]` for `k = 0..=steps`. Each new estimate is delivered to the neighbours
/// right away, with the sender's degraded mark of the same step; the filter's buffer holds both
/// until they are due (`tau_ij` steps later).
pub fn run_filters(
    filters: &mut [SensorFilter],
    y: &[Vec<Vec<f64>>],
    xhat_0: Vector6<f64>,
) -> Result<Vec<Vec<Vector6<f64>>>, FilterError> {
    Ok(run_filters_fdi(filters, y, xhat_0)?.0)
}

/// `xhat[k][i]` for `k = 0..=steps`.
pub type Estimates = Vec<Vec<Vector6<f64>>>;
/// Every sensor's FDI test per step, `status[k-1][i]`.
pub type FdiTrace = Vec<Vec<Option<FdiStatus>>>;

/// [`run_filters`], also returning every sensor's FDI test per step (`status[k-1][i]`, `None`
/// for a filter without FDI).
pub fn run_filters_fdi(
    filters: &mut [SensorFilter],
    y: &[Vec<Vec<f64>>],
    xhat_0: Vector6<f64>,
) -> Result<(Estimates, FdiTrace), FilterError> {
    let n = filters.len();
    let mut out = Vec::with_capacity(y.len() + 1);
    let mut status = Vec::with_capacity(y.len());
    out.push(vec![xhat_0; n]);
    let neighbors: Vec<Vec<usize>> = filters.iter().map(|f| f.neighbors().collect()).collect();
    for (k0, yk) in y.iter().enumerate() {
        let k = k0 as i64 + 1;
        let mut xk = Vec::with_capacity(n);
        let mut sk = Vec::with_capacity(n);
        let mut marks = Vec::with_capacity(n);
        for (f, yi) in filters.iter_mut().zip(yk) {
            xk.push(f.step(yi)?);
            sk.push(f.fdi_status());
            marks.push(f.degraded());
        }
        // xhat_j(k) travels with j's degraded mark of step k
        for (j, nb) in neighbors.iter().enumerate() {
            for &i in nb {
                filters[i].deliver_marked(j, k, xk[j], marks[j])?;
            }
        }
        out.push(xk);
        status.push(sk);
    }
    Ok((out, status))
}

/// Squared error averaged over sensors and the 6 states, per step.
pub fn mse_per_step(truth: &[Vector6<f64>], xhat: &[Vec<Vector6<f64>>]) -> Vec<f64> {
    truth
        .iter()
        .zip(xhat)
        .map(|(x, xs)| xs.iter().map(|e| (x - e).norm_squared()).sum::<f64>() / (6.0 * xs.len() as f64))
        .collect()
}

/// The results of one trial.
#[derive(Debug, Clone)]
pub struct TrialResult {
    pub inputs: TrialInputs,
    pub xhat: Vec<Vec<Vector6<f64>>>,
    pub mse: Vec<f64>,
}

/// Runs one trial of the distributed filter.
pub fn run_trial(
    sc: &Scenario,
    K: &[Matrix6<f64>],
    trial: u64,
    compensation: DelayCompensation,
) -> Result<TrialResult, FilterError> {
    let inputs = TrialInputs::generate(sc, trial);
    let mut filters = make_filters(sc, K, compensation);
    let xhat = run_filters(&mut filters, &inputs.y, sc.xhat_0)?;
    let mse = mse_per_step(&inputs.truth, &xhat);
    Ok(TrialResult { inputs, xhat, mse })
}

/// Mean of `v[from..]`.
pub fn tail_mean(v: &[f64], from: usize) -> f64 {
    let t = &v[from.min(v.len())..];
    if t.is_empty() {
        f64::NAN
    } else {
        t.iter().sum::<f64>() / t.len() as f64
    }
}

/// Index of the first step of the steady-state window: the last half of the steps `1..=steps`.
pub fn steady_state_start(steps: u64) -> usize {
    (steps as usize).div_ceil(2) + 1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::ClosedLoop;
    use crate::gain::tuned;
    use crate::scenario::{Overrides, Scenario};

    fn noise_free(delays: &str) -> Scenario {
        let mut sc = Scenario::load(None, &Overrides { delays: Some(delays.into()), ..Default::default() }).unwrap();
        sc.sigma_q = 0.0;
        sc.sigma_r = 0.0;
        sc
    }

    /// The empirical decay rate of the noise-free error over a window where the slowest mode
    /// dominates and the error is still far above the rounding floor.
    fn decay_rate(mse: &[f64]) -> f64 {
        let e: Vec<f64> = mse.iter().map(|m| m.sqrt()).collect();
        let a = e.iter().position(|&v| v < 1e-3 * e[1]).unwrap();
        let b = e.iter().position(|&v| v < 1e-9 * e[1]).unwrap();
        assert!(b > a + 20, "window {a}..{b}");
        (e[b] / e[a]).powf(1.0 / (b - a) as f64)
    }

    /// The paper's LMI gains (the shipped file) on the default heterogeneous delays: the
    /// noise-free error decays to zero at the augmented spectral radius.
    #[test]
    fn noise_free_error_decays_with_paper_gains() {
        let mut sc = noise_free("uniform:20:3");
        sc.steps = 6000;
        let g = sc.read_gains_file().unwrap();
        let cl = ClosedLoop::new(sc.W.clone(), sc.F(), sc.Dbar.clone(), g.K.clone()).unwrap();
        let rho = cl.rho_augmented(&sc.delays).unwrap();
        let r = run_trial(&sc, &g.K, 0, DelayCompensation::Exact).unwrap();
        assert!(r.mse[6000] < 1e-20 * r.mse[1], "{} -> {}", r.mse[1], r.mse[6000]);
        let rate = decay_rate(&r.mse);
        assert!((rate - rho).abs() < 2e-3, "rate {rate} vs rho {rho}");
    }

    /// With zero noise and a stabilising gain the error decays to zero, and the decay rate seen
    /// equals the augmented spectral radius.
    #[test]
    fn noise_free_error_decays_at_augmented_rate() {
        for delays in ["zero", "constant:3", "uniform:5:9"] {
            let mut sc = noise_free(delays);
            sc.steps = 6000;
            let ws = [&sc.delays];
            let t = tuned::design(&sc.W, &sc.F(), &sc.Dbar, &ws, |_| {}).unwrap();
            let cl = ClosedLoop::new(sc.W.clone(), sc.F(), sc.Dbar.clone(), t.K.clone()).unwrap();
            let rho = cl.rho_augmented(&sc.delays).unwrap();
            assert!((rho - t.rho).abs() < 1e-12);
            assert!(rho < 1.0, "{delays}: rho {rho}");
            let r = run_trial(&sc, &t.K, 0, DelayCompensation::Exact).unwrap();
            let e: Vec<f64> = r.mse.iter().map(|m| m.sqrt()).collect();
            // error decays towards 0
            assert!(e[6000] < 1e-6 * e[1].max(1e-300) || e[6000] < 1e-12, "{delays}: {} -> {}", e[1], e[6000]);
            // empirical rate over a window where the slowest mode dominates and the error is still
            // far above the rounding floor
            let a = e.iter().position(|&v| v < 1e-3 * e[1]).unwrap();
            let b = e.iter().position(|&v| v < 1e-9 * e[1]).unwrap();
            assert!(b > a + 20, "{delays}: window {a}..{b}");
            let rate = (e[b] / e[a]).powf(1.0 / (b - a) as f64);
            assert!((rate - rho).abs() < 2e-3, "{delays}: rate {rate} vs rho {rho}");
        }
    }
}
