//! Local fault detection and isolation (FDI): each sensor tests its own innovations and drops
//! its measurement while the test fails, so that a biased TDOA value does not spread through
//! the consensus (paper, end of section III).
//!
//! Sensor `i` forms the innovation of eq. (13), `iota_i(k) = y_i(k) - H_i prior_i(k)`, and its
//! normalised innovation squared over a sliding window of `L` steps,
//!
//! ```text
//! nis_i(k)  = iota_i(k)^T S_i^-1 iota_i(k)                  (chi-square with m_i = |N_i| dof)
//! t_i(k)    = sum_{a=0}^{L-1} nis_i(k-a)
//! flag_i(k) = t_i(k) > gamma_i       (raised at once; cleared after `hold` steps below gamma_i)
//! ```
//!
//! `S_i = C_i(0)` and the lagged covariances `C_i(d)` come from the predicted steady state of the
//! error recursion ([`crate::prediction::MsePredictor::innovation_covariances`]): exact for the
//! `tdoa` noise model, known before the run, and not pulled towards a fault as a running
//! estimate would be. The consensus gain is not the Kalman gain, so the innovations are not
//! white and `t_i` is not chi-square with `L m_i` dof. Its mean is `L m_i` and, for Gaussian
//! innovations,
//!
//! ```text
//! var t_i = 2 sum_{a,b=0}^{L-1} tr(S_i^-1 C_i(|a-b|) S_i^-1 C_i(|a-b|)^T)
//! ```
//!
//! The threshold is that of the scaled chi-square with the same mean and variance
//! (Satterthwaite): `t_i ~ g chi2(h)`, `g = var / (2 mean)`, `h = 2 mean^2 / var`,
//! `gamma_i = g chi2_inv(1 - p_fa, h)`; with white innovations `g = 1`, `h = L m_i`.
//!
//! Isolation: while flagged, sensor `i` skips the correction (`xhat_i(k) = prior_i(k)`, its
//! whole measurement dropped) and marks the estimate it shares as degraded; it keeps testing the
//! innovations of the prior, and recovers when the test clears. The test is armed after
//! `warmup` steps: before that the error of the common initial estimate `xhat_0` dominates and
//! the steady-state `S_i` does not describe it.
#![allow(non_snake_case)]

use std::collections::VecDeque;

use nalgebra::{DMatrix, Matrix6};
use serde::{Deserialize, Serialize};
use statrs::distribution::{ChiSquared, ContinuousCDF};
use thiserror::Error;

use crate::prediction::{MsePredictor, PredictionError};
use crate::scenario::Scenario;

/// The FDI could not be set up.
#[derive(Debug, Error)]
pub enum FdiError {
    #[error("fdi: the innovation covariance needs the predicted steady state: {0}")]
    Prediction(#[from] PredictionError),
    #[error("fdi: sensor {sensor}: the innovation covariance S_i is singular (sigma_r = 0?); the test needs sigma_r > 0")]
    Singular { sensor: usize },
    #[error("fdi: chi-square quantile for {dof} dof failed: {msg}")]
    Quantile { dof: f64, msg: String },
}

/// `[fdi]` of a scenario (`--fdi on|off` sets `enabled`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FdiSpec {
    #[serde(default)]
    pub enabled: bool,
    /// Window `L` of the windowed NIS, in steps.
    #[serde(default = "default_window")]
    pub window: usize,
    /// False-alarm probability of one test (one sensor, one step) in steady state.
    #[serde(default = "default_p_fa")]
    pub p_fa: f64,
    /// Steps before the test is armed (the transient of `xhat_0`).
    #[serde(default = "default_warmup")]
    pub warmup: u64,
    /// Steps the statistic must stay below the threshold before a flag clears.
    #[serde(default = "default_hold")]
    pub hold: u64,
}

fn default_window() -> usize {
    5
}
fn default_p_fa() -> f64 {
    1e-4
}
fn default_warmup() -> u64 {
    300
}
fn default_hold() -> u64 {
    5
}

impl Default for FdiSpec {
    fn default() -> Self {
        FdiSpec {
            enabled: false,
            window: default_window(),
            p_fa: default_p_fa(),
            warmup: default_warmup(),
            hold: default_hold(),
        }
    }
}

/// One sensor's test: `S_i^-1` and the threshold `gamma_i`.
#[derive(Debug, Clone)]
pub struct SensorTest {
    pub S_inv: DMatrix<f64>,
    /// `gamma_i`.
    pub threshold: f64,
    /// Satterthwaite scale `g` and dof `h` of the windowed statistic.
    pub scale: f64,
    pub dof: f64,
    pub window: usize,
    pub warmup: u64,
    pub hold: u64,
}

/// The tests of every sensor of a scenario for its gains.
#[derive(Debug, Clone)]
pub struct FdiSetup {
    pub spec: FdiSpec,
    pub tests: Vec<SensorTest>,
}

/// `g chi2_inv(1 - p, h)`.
pub fn scaled_chi2_threshold(scale: f64, dof: f64, p_fa: f64) -> Result<f64, FdiError> {
    let d = ChiSquared::new(dof).map_err(|e| FdiError::Quantile { dof, msg: e.to_string() })?;
    Ok(scale * d.inverse_cdf(1.0 - p_fa))
}

impl FdiSetup {
    /// Computes `S_i`, the lagged covariances and the thresholds for the gains `K`.
    pub fn new(sc: &Scenario, K: &[Matrix6<f64>]) -> Result<Self, FdiError> {
        let spec = sc.fdi.clone();
        let L = spec.window.max(1);
        let C = MsePredictor::from_scenario(sc)?.innovation_covariances(K, L - 1)?;
        let tests = C
            .iter()
            .enumerate()
            .map(|(i, Ci)| {
                let S = Ci[0].clone();
                let S_inv = S.clone().try_inverse().filter(|m| m.iter().all(|v| v.is_finite())).ok_or(FdiError::Singular { sensor: i })?;
                let m = S.nrows() as f64;
                let mean = L as f64 * m;
                let mut var = 0.0;
                for a in 0..L {
                    for b in 0..L {
                        let Cd = &Ci[a.abs_diff(b)];
                        var += 2.0 * (&S_inv * Cd * &S_inv * Cd.transpose()).trace();
                    }
                }
                let (scale, dof) = (var / (2.0 * mean), 2.0 * mean * mean / var);
                Ok(SensorTest {
                    S_inv,
                    threshold: scaled_chi2_threshold(scale, dof, spec.p_fa)?,
                    scale,
                    dof,
                    window: L,
                    warmup: spec.warmup,
                    hold: spec.hold,
                })
            })
            .collect::<Result<Vec<_>, FdiError>>()?;
        Ok(FdiSetup { spec, tests })
    }
}

/// The result of one step's test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FdiStatus {
    /// `t_i(k)`.
    pub statistic: f64,
    /// `gamma_i`.
    pub threshold: f64,
    /// Flagged (and so isolated) at this step.
    pub flagged: bool,
}

/// One sensor's running test (state carried from step to step).
#[derive(Debug, Clone)]
pub struct Detector {
    test: SensorTest,
    window: VecDeque<f64>,
    sum: f64,
    flagged: bool,
    below: u64,
}

impl Detector {
    pub fn new(test: SensorTest) -> Self {
        Detector { window: VecDeque::with_capacity(test.window), test, sum: 0.0, flagged: false, below: 0 }
    }

    pub fn flagged(&self) -> bool {
        self.flagged
    }

    /// Tests the innovation `iota_i(k)` of step `k`.
    pub fn update(&mut self, k: u64, iota: &DMatrix<f64>) -> FdiStatus {
        let nis = (iota.transpose() * &self.test.S_inv * iota)[0];
        self.window.push_back(nis);
        if self.window.len() > self.test.window {
            self.window.pop_front();
        }
        // summed afresh: no drift of a running sum, and the same bits in every process
        self.sum = self.window.iter().sum();
        let armed = k > self.test.warmup && self.window.len() == self.test.window;
        let over = armed && self.sum > self.test.threshold;
        if over {
            self.flagged = true;
            self.below = 0;
        } else if self.flagged {
            self.below += 1;
            if self.below >= self.test.hold.max(1) {
                self.flagged = false;
                self.below = 0;
            }
        }
        FdiStatus { statistic: self.sum, threshold: self.test.threshold, flagged: self.flagged }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With 2 dof the chi-square quantile has the closed form -2 ln p.
    #[test]
    fn threshold_matches_closed_form_for_two_dof() {
        for p in [1e-2, 1e-4, 1e-6] {
            let t = scaled_chi2_threshold(1.0, 2.0, p).unwrap();
            assert!((t / (-2.0 * f64::ln(p)) - 1.0).abs() < 1e-8, "{p}: {t}");
        }
        assert!((scaled_chi2_threshold(3.0, 2.0, 1e-3).unwrap() / (-6.0 * f64::ln(1e-3)) - 1.0).abs() < 1e-8);
    }

    fn test_of(threshold: f64, window: usize, warmup: u64, hold: u64) -> SensorTest {
        SensorTest { S_inv: DMatrix::identity(1, 1), threshold, scale: 1.0, dof: window as f64, window, warmup, hold }
    }

    /// The statistic is the windowed sum of nis; the flag waits for the warm-up and the full
    /// window, rises at once, and clears after `hold` steps below the threshold.
    #[test]
    fn detector_window_warmup_and_hold() {
        let mut d = Detector::new(test_of(10.0, 3, 2, 2));
        let v = |x: f64| DMatrix::from_element(1, 1, x);
        let s1 = d.update(1, &v(4.0)); // nis 16, not armed
        assert_eq!((s1.statistic, s1.flagged), (16.0, false));
        let s2 = d.update(2, &v(0.0)); // warm-up: k = 2 not > 2
        assert!(!s2.flagged);
        let s3 = d.update(3, &v(1.0)); // window 16 + 0 + 1 = 17 > 10
        assert_eq!((s3.statistic, s3.flagged), (17.0, true));
        let s4 = d.update(4, &v(0.0)); // 0 + 1 + 0 = 1: below once, still flagged
        assert_eq!((s4.statistic, s4.flagged), (1.0, true));
        let s5 = d.update(5, &v(0.0)); // below twice: cleared
        assert!(!s5.flagged);
    }
}
