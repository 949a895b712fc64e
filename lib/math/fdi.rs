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
//! error recursion ([`crate::math::prediction::MsePredictor::innovation_covariances`]): exact for the
//! `tdoa` noise model, known before the run, and not pulled towards a fault as a running
//! estimate would be. The consensus gain is not the Kalman gain, so the innovations are not
//! white and `t_i` is not chi-square with `L m_i` dof. Its mean is `L m_i` and, for Gaussian
//! innovations,
//!
//! ```text
//! var t_i = 2 sum_{a,b=0}^{L-1} tr(S_i^-1 C_i(|a-b|) S_i^-1 C_i(|a-b|)^T)
//! ```
//!
//! `g = var / (2 mean)` and `h = 2 mean^2 / var` (Satterthwaite) are reported; the thresholds
//! themselves come from the exact tails (docs/fdi.md, Calibration): the whitened test's from the
//! probability of an upcrossing of a window of white `chi2_(m_i)` terms, the raw windowed NIS's
//! (the level test, or the test itself with `whiten = 0`) from the saddlepoint tail of its
//! weights ([`crate::math::quadratic_forms`]). A neighbour's isolation raises the bar for a new
//! flag ([`crate::math::filter::detector::NEIGHBOUR_MARKED_FACTOR`] while the prior holds its
//! marked estimate, [`crate::math::filter::detector::NEIGHBOUR_ALARM_FACTOR`] for `p + window`
//! steps after).
//!
//! Whitening ([`FdiSpec::whiten`] `= p`, default 40). The slowly varying prior error can mask a
//! bias's onset in `t_i`, so by default the windowed NIS runs on the prediction error of the best
//! linear predictor of order `p` (multivariate Yule-Walker on the same `C_i(d)`,
//! [`whitening_predictor`]),
//!
//! ```text
//! e_i(k)  = iota_i(k) - sum_{l=1}^p A_l iota_i(k-l),     sum_l A_l C_i(j-l) = C_i(j)  (j = 1..p)
//! C_e(d)  = sum_{a,b=0}^p B_a C_i(d+b-a) B_b^T,          B_0 = I, B_a = -A_a
//! ```
//!
//! ([`whitened_covariances`]), with `S_i = C_e(0)` and the threshold from `C_e(d)` as above.
//! The predictor learns a persistent offset away after about `p` steps, so the windowed NIS of
//! the raw innovations runs beside it ([`LevelTest`]; the tests share `p_fa`): the whitened test
//! finds the onset, the level test holds the flag. While flagged the whitened test rests and its
//! predictor takes no innovation; after the flag clears it starts afresh and re-arms once it has
//! had its `p` past innovations for a whole window.
//!
//! Isolation: while flagged, sensor `i` skips the correction (`xhat_i(k) = prior_i(k)`, its
//! whole measurement dropped) and marks the estimate it shares as degraded; it keeps testing the
//! innovations of the prior, and recovers when the test clears. The test is armed after
//! `warmup` steps: before that the error of the common initial estimate `xhat_0` dominates and
//! the steady-state `S_i` does not describe it.
//!
//! Down-weighting ([`FdiSpec::downweight`] `= d`): a neighbour `i` of a flagged sensor `s` moves
//! the fraction `d` of `w_is` to `w_ii` while `s`'s estimate carries the mark. The loop is then
//! switched. While one sensor `s` stays isolated, it is the linear loop with
//!
//! ```text
//! K_s = 0,   w_is -> (1-d) w_is,   w_ii -> w_ii + d w_is   (every i with s in N_i)
//! ```
//!
//! whose augmented spectral radius ([`isolated_radii`]) certifies that configuration. A radius
//! below 1 for every single-sensor-isolated configuration does not cover arbitrary switching
//! between them (that needs a joint spectral radius or a common Lyapunov function).

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{DMatrix, Matrix6};
use serde::{Deserialize, Serialize};
use statrs::distribution::{ChiSquared, ContinuousCDF};
use thiserror::Error;

use crate::math::analysis::{AnalysisError, ClosedLoop};
pub use crate::math::filter::detector::{Detector, FdiStatus, LevelTest, LinearTest, SensorTest};
use crate::math::prediction::{MsePredictor, PredictionError};
use crate::math::quadratic_forms::{window_upcrossing_threshold, Weighted};
use crate::math::system::System;

/// The FDI could not be set up.
#[derive(Debug, Error)]
pub enum FdiError {
    #[error("fdi: the innovation covariance needs the predicted steady state: {0}")]
    Prediction(#[from] PredictionError),
    #[error(
        "fdi: sensor {sensor}: the innovation covariance S_i is singular (sigma_r = 0?); the test needs sigma_r > 0"
    )]
    Singular { sensor: usize },
    #[error("fdi: the isolated configuration's spectral radius: {0}")]
    Analysis(#[from] AnalysisError),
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
    /// Fraction `d` of the weight `w_ij` of a neighbour estimate marked degraded that sensor `i`
    /// moves to its own weight while the mark is set (`w_ij -> (1-d) w_ij`, `w_ii -> w_ii +
    /// d w_ij`; rows stay stochastic); 0: the mark is carried but ignored.
    #[serde(default)]
    pub downweight: f64,
    /// Window `M` of the bias test on the summed innovation (0: off).
    #[serde(default)]
    pub mean_window: usize,
    /// Window `J` of the jump test: the last `J` innovations summed minus the `J` before (0: off).
    /// The tests that are on share the false-alarm budget `p_fa` equally.
    #[serde(default)]
    pub jump_window: usize,
    /// Order `p` of the whitening predictor the tests run behind (0: the tests see the raw
    /// innovations). See the module docs.
    #[serde(default = "default_whiten")]
    pub whiten: usize,
}

fn default_window() -> usize {
    5
}
fn default_p_fa() -> f64 {
    2e-4
}
fn default_whiten() -> usize {
    40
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
            downweight: 0.0,
            mean_window: 0,
            jump_window: 0,
            whiten: default_whiten(),
        }
    }
}

/// The tests of every sensor of a scenario for its gains.
#[derive(Debug, Clone)]
pub struct FdiSetup {
    pub spec: FdiSpec,
    pub tests: Vec<SensorTest>,
}

/// `S^-1` and the Satterthwaite scale `g` and dof `h` of the windowed NIS over `L` steps of a
/// sequence with lagged covariances `C(0..L)` (module docs).
fn windowed_nis(C: &[DMatrix<f64>], L: usize, sensor: usize) -> Result<(DMatrix<f64>, f64, f64), FdiError> {
    let S_inv =
        C[0].clone().try_inverse().filter(|m| m.iter().all(|v| v.is_finite())).ok_or(FdiError::Singular { sensor })?;
    let mean = L as f64 * C[0].nrows() as f64;
    let mut var = 0.0;
    for a in 0..L {
        for b in 0..L {
            let Cd = &C[a.abs_diff(b)];
            var += 2.0 * (&S_inv * Cd * &S_inv * Cd.transpose()).trace();
        }
    }
    Ok((S_inv, var / (2.0 * mean), 2.0 * mean * mean / var))
}

/// The windowed NIS `sum_{a<L} iota(k-a)^T S^-1 iota(k-a)` as a Gaussian quadratic form: the
/// stacked window has the block-Toeplitz covariance `[C(b - a)]_{a,b}` and the form
/// `I_L (x) S^-1`; its weights give the exact tail ([`Weighted`]).
fn windowed_form(C: &[DMatrix<f64>], L: usize, S_inv: &DMatrix<f64>, sensor: usize) -> Result<Weighted, FdiError> {
    let m = C[0].nrows();
    let mut Sigma = DMatrix::zeros(L * m, L * m);
    let mut A = DMatrix::zeros(L * m, L * m);
    for a in 0..L {
        for b in 0..L {
            Sigma.view_mut((a * m, b * m), (m, m)).copy_from(&lagged(C, b as isize - a as isize));
        }
        A.view_mut((a * m, a * m), (m, m)).copy_from(S_inv);
    }
    Weighted::of_form(&Sigma, &A).ok_or(FdiError::Singular { sensor })
}

/// `C_i(d)` for any integer lag: `C_i(-d) = C_i(d)^T`.
fn lagged(C: &[DMatrix<f64>], d: isize) -> DMatrix<f64> {
    if d >= 0 {
        C[d as usize].clone()
    } else {
        C[(-d) as usize].transpose()
    }
}

/// The best linear predictor of order `p` of a stationary vector sequence from its lagged
/// covariances `C(0..=p)` (multivariate Yule-Walker): `A_1 .. A_p` with
/// `sum_l A_l C(j-l) = C(j)` for `j = 1..=p`, solved as one block-Toeplitz system by Cholesky.
/// `None` when the block-Toeplitz matrix is not positive definite.
pub fn whitening_predictor(C: &[DMatrix<f64>], p: usize) -> Option<Vec<DMatrix<f64>>> {
    if p == 0 {
        return Some(Vec::new());
    }
    let m = C[0].nrows();
    let mut R = DMatrix::zeros(p * m, p * m);
    let mut rhs = DMatrix::zeros(p * m, m);
    for l in 0..p {
        for j in 0..p {
            R.view_mut((l * m, j * m), (m, m)).copy_from(&lagged(C, j as isize - l as isize));
        }
        // row block l of R A^T = [C(1) .. C(p)]^T
        rhs.view_mut((l * m, 0), (m, m)).copy_from(&C[l + 1].transpose());
    }
    let At = R.cholesky()?.solve(&rhs);
    let A: Vec<DMatrix<f64>> = (0..p).map(|l| At.view((l * m, 0), (m, m)).transpose()).collect();
    A.iter().all(|a| a.iter().all(|v| v.is_finite())).then_some(A)
}

/// The lagged covariances `C_e(0..=max_lag)` of the prediction error
/// `e(k) = iota(k) - sum_l A_l iota(k-l) = sum_{a=0}^p B_a iota(k-a)` (`B_0 = I`, `B_a = -A_a`):
/// `C_e(d) = sum_{a,b} B_a C(d + b - a) B_b^T`. `C` must hold lags up to `max_lag + p`.
pub fn whitened_covariances(C: &[DMatrix<f64>], A: &[DMatrix<f64>], max_lag: usize) -> Vec<DMatrix<f64>> {
    let m = C[0].nrows();
    let B: Vec<DMatrix<f64>> = std::iter::once(DMatrix::identity(m, m)).chain(A.iter().map(|a| -a)).collect();
    (0..=max_lag)
        .map(|d| {
            let mut Ce = DMatrix::zeros(m, m);
            for (a, Ba) in B.iter().enumerate() {
                for (b, Bb) in B.iter().enumerate() {
                    Ce += Ba * lagged(C, d as isize + b as isize - a as isize) * Bb.transpose();
                }
            }
            Ce
        })
        .collect()
}

/// `g chi2_inv(1 - p, h)`.
pub fn scaled_chi2_threshold(scale: f64, dof: f64, p_fa: f64) -> Result<f64, FdiError> {
    let d = ChiSquared::new(dof).map_err(|e| FdiError::Quantile { dof, msg: e.to_string() })?;
    Ok(scale * d.inverse_cdf(1.0 - p_fa))
}

impl FdiSetup {
    /// Computes `S_i`, the lagged covariances and the thresholds of the tests `spec` for the
    /// gains `K` of the system `sys`.
    pub fn new(sys: &System, spec: &FdiSpec, K: &[Matrix6<f64>]) -> Result<Self, FdiError> {
        let spec = spec.clone();
        let L = spec.window.max(1);
        let mut combos: Vec<Vec<f64>> = Vec::new();
        if spec.mean_window > 0 {
            combos.push(vec![1.0; spec.mean_window]);
        }
        if spec.jump_window > 0 {
            combos.push([vec![1.0; spec.jump_window], vec![-1.0; spec.jump_window]].concat());
        }
        let lags = combos.iter().map(Vec::len).max().unwrap_or(0).max(L);
        let order = spec.whiten;
        let raw = MsePredictor::new(sys)?.innovation_covariances(K, lags - 1 + order)?;
        // with whitening, the tests see e_i(k) and the covariances below are those of e_i
        let mut predictors = Vec::with_capacity(raw.len());
        let mut C = Vec::with_capacity(raw.len());
        for (i, Ci) in raw.iter().enumerate() {
            let A = whitening_predictor(Ci, order).ok_or(FdiError::Singular { sensor: i })?;
            C.push(whitened_covariances(Ci, &A, lags - 1));
            predictors.push(A);
        }
        // the tests that can raise a flag share the false-alarm budget (Bonferroni); the level
        // test only holds a flag, so it takes none of it
        let p = spec.p_fa / (1 + combos.len()) as f64;
        // the whitened test's threshold depends only on the window and |N_i|: once per degree
        let degrees: BTreeSet<usize> = C.iter().map(|c| c[0].nrows()).collect();
        let white: BTreeMap<usize, f64> =
            degrees.into_iter().map(|m| (m, window_upcrossing_threshold(p, L, m))).collect();
        let tests = (0..C.len())
            .map(|i| sensor_test(&spec, i, &C[i], &raw[i], predictors[i].clone(), &combos, (p, &white)))
            .collect::<Result<Vec<_>, FdiError>>()?;
        Ok(FdiSetup { spec, tests })
    }
}

/// Sensor `i`'s tests. `C` are the lagged covariances of what the windowed test sees (`e_i`
/// with whitening, else `iota_i`), `raw` those of `iota_i`, `p` each raising test's share of
/// `p_fa` and `white` the whitened test's threshold for each degree `|N_i|`. Thresholds (module docs): the whitened test's from the upcrossing probability of a
/// window of white terms (`p` is then the probability of a flag onset per step); without
/// whitening, the exact exceedance quantile of the windowed quadratic form; the level test's,
/// which only holds a flag, its exceedance quantile at `p_fa`.
fn sensor_test(
    spec: &FdiSpec,
    i: usize,
    C: &[DMatrix<f64>],
    raw: &[DMatrix<f64>],
    predictor: Vec<DMatrix<f64>>,
    combos: &[Vec<f64>],
    (p, white): (f64, &BTreeMap<usize, f64>),
) -> Result<SensorTest, FdiError> {
    let L = spec.window.max(1);
    let m = C[0].nrows();
    let (S_inv, scale, dof) = windowed_nis(C, L, i)?;
    let (threshold, level) = if predictor.is_empty() {
        (windowed_form(C, L, &S_inv, i)?.quantile(p), None)
    } else {
        let (S_inv_raw, _, _) = windowed_nis(raw, L, i)?;
        let threshold = windowed_form(raw, L, &S_inv_raw, i)?.quantile(spec.p_fa);
        (white[&m], Some(LevelTest { S_inv: S_inv_raw, threshold }))
    };
    let linear = combos
        .iter()
        .map(|c| {
            let mut V = DMatrix::zeros(m, m);
            for (a, ca) in c.iter().enumerate() {
                for (b, cb) in c.iter().enumerate() {
                    V += lagged(C, b as isize - a as isize) * (ca * cb);
                }
            }
            let V_inv =
                V.try_inverse().filter(|m| m.iter().all(|v| v.is_finite())).ok_or(FdiError::Singular { sensor: i })?;
            Ok(LinearTest { coeffs: c.clone(), V_inv, threshold: scaled_chi2_threshold(1.0, m as f64, p)? })
        })
        .collect::<Result<Vec<_>, FdiError>>()?;
    Ok(SensorTest {
        predictor,
        level,
        S_inv,
        threshold,
        scale,
        dof,
        window: L,
        warmup: spec.warmup,
        hold: spec.hold,
        linear,
    })
}

/// The closed loop while sensor `s` is isolated (`K_s = 0`) and its neighbours move the fraction
/// `d` of `w_is` to `w_ii` (module docs).
pub fn isolated_loop(sys: &System, K: &[Matrix6<f64>], s: usize, d: f64) -> Result<ClosedLoop, FdiError> {
    let mut W = sys.W.clone();
    for i in 0..sys.n() {
        if i != s && sys.graph.neighbors(i).contains(&s) {
            let w = W[(i, s)];
            W[(i, s)] = (1.0 - d) * w;
            W[(i, i)] += d * w;
        }
    }
    let mut K = K.to_vec();
    K[s] = Matrix6::zeros();
    Ok(ClosedLoop::new(W, sys.F(), sys.Dbar.clone(), K)?)
}

/// The augmented spectral radius of every single-sensor-isolated configuration
/// ([`isolated_loop`]), for the scenario's delays: entry `s` is the radius while sensor `s` is
/// isolated and down-weighted by `d`.
pub fn isolated_radii(sys: &System, K: &[Matrix6<f64>], d: f64) -> Result<Vec<f64>, FdiError> {
    (0..sys.n()).map(|s| Ok(isolated_loop(sys, K, s, d)?.rho_augmented(&sys.delays)?)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;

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
        SensorTest {
            predictor: Vec::new(),
            level: None,
            S_inv: DMatrix::identity(1, 1),
            threshold,
            scale: 1.0,
            dof: window as f64,
            window,
            warmup,
            hold,
            linear: Vec::new(),
        }
    }

    /// The statistic is the windowed sum of nis; the flag waits for the warm-up and the full
    /// window, rises at once, and clears after `hold` steps below the threshold.
    #[test]
    fn detector_window_warmup_and_hold() {
        let mut d = Detector::new(test_of(10.0, 3, 2, 2));
        let v = |x: f64| DMatrix::from_element(1, 1, x);
        let s1 = d.update(1, &v(4.0), false); // nis 16, not armed
        assert_eq!((s1.statistic, s1.flagged), (16.0, false));
        let s2 = d.update(2, &v(0.0), false); // warm-up: k = 2 not > 2
        assert!(!s2.flagged);
        let s3 = d.update(3, &v(1.0), false); // window 16 + 0 + 1 = 17 > 10
        assert_eq!((s3.statistic, s3.flagged), (17.0, true));
        let s4 = d.update(4, &v(0.0), false); // 0 + 1 + 0 = 1: below once, still flagged
        assert_eq!((s4.statistic, s4.flagged), (1.0, true));
        let s5 = d.update(5, &v(0.0), false); // below twice: cleared
        assert!(!s5.flagged);
    }

    /// A neighbour's isolation raises the bar of a new flag: while the prior holds a marked
    /// estimate a statistic of 1.6 gamma does not raise one and 2.5 gamma does; for
    /// `p + window` steps after the last marked estimate 1.3 gamma does not, and once that time
    /// is over the same window does.
    #[test]
    fn neighbour_isolation_raises_the_bar_while_marked_and_after() {
        let v = |x: f64| DMatrix::from_element(1, 1, x);
        let mut d = Detector::new(test_of(10.0, 1, 0, 1));
        assert!(!d.update(1, &v(4.0), true).flagged, "16 < 2 x 10 while marked");
        assert!(d.update(2, &v(5.0), true).flagged, "25 > 2 x 10 while marked");
        assert!(!d.update(3, &v(0.0), false).flagged, "cleared after hold 1");
        assert!(d.update(4, &v(4.0), false).flagged, "16 > 10 once p + window = 1 step has passed");
        let mut d = Detector::new(test_of(10.0, 2, 0, 1));
        assert!(!d.update(1, &v(0.0), true).flagged);
        let s = d.update(2, &v(13f64.sqrt()), false); // window 0 + 13, 1 step after the mark
        assert!(!s.flagged && (s.statistic - 13.0).abs() < 1e-9, "13 < 1.5 x 10 within p + window");
        assert!(d.update(3, &v(0.0), false).flagged, "13 + 0 > 10 after p + window = 2 steps");
    }

    /// A 2-dimensional VAR(1) `x(k) = Phi x(k-1) + w(k)` has the closed-form lagged covariances
    /// `C(d) = Phi^d G` (`G = Phi G Phi^T + Q`): its order-3 predictor is `A_1 = Phi`,
    /// `A_2 = A_3 = 0`, and the prediction error is `w`, white with covariance `Q`.
    #[test]
    fn whitening_predictor_recovers_a_known_var1() {
        let Phi = DMatrix::from_row_slice(2, 2, &[0.9, 0.2, -0.1, 0.7]);
        let Q = DMatrix::from_row_slice(2, 2, &[1.0, 0.3, 0.3, 0.5]);
        let mut G = Q.clone();
        for _ in 0..2000 {
            G = &Phi * &G * Phi.transpose() + &Q;
        }
        let mut C = vec![G.clone()];
        for d in 1..=8 {
            C.push(&Phi * &C[d - 1]);
        }
        let A = whitening_predictor(&C, 3).unwrap();
        assert!((&A[0] - &Phi).norm() < 1e-10, "A_1 = {}", A[0]);
        assert!(A[1].norm() < 1e-10 && A[2].norm() < 1e-10, "A_2 = {}, A_3 = {}", A[1], A[2]);
        let Ce = whitened_covariances(&C, &A, 5);
        assert!((&Ce[0] - &Q).norm() < 1e-9, "C_e(0) = {}", Ce[0]);
        for (d, c) in Ce.iter().enumerate().skip(1) {
            assert!(c.norm() < 1e-9, "C_e({d}) = {c}");
        }
        // order 0 leaves the sequence as it is
        assert!(whitening_predictor(&C, 0).unwrap().is_empty());
        assert_eq!(whitened_covariances(&C, &[], 2), C[..3].to_vec());
    }

    /// The whitened innovations `e_i` of one long fault-free run: their sample covariance at lag 0
    /// is the predicted `C_e(0)` (the `S_inv` of the test), and at lags 1 and 5 it is near zero
    /// where the raw innovations' is not: the predictor from the predicted `C_i(d)` whitens.
    #[test]
    fn whitened_innovations_are_white_in_monte_carlo() {
        let (sc, K) = paper(60_000, &[]);
        let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
        let raw = MsePredictor::new(&sc.system).unwrap().innovation_covariances(&K, 1).unwrap();
        let inputs = TrialInputs::generate(&sc, 2);
        let iota = innovations_after_warmup(&sc, &K, &inputs);
        for (i, t) in setup.tests.iter().enumerate() {
            let p = t.predictor.len();
            assert_eq!(p, sc.fdi.whiten);
            let v = &iota[i];
            let e: Vec<DMatrix<f64>> = (p..v.len())
                .map(|k| {
                    let mut e = v[k].clone();
                    for (l, A) in t.predictor.iter().enumerate() {
                        e -= A * &v[k - 1 - l];
                    }
                    e
                })
                .collect();
            let cov = |x: &[DMatrix<f64>], d: usize| {
                let mut S = DMatrix::zeros(x[0].nrows(), x[0].nrows());
                for k in d..x.len() {
                    S += &x[k] * x[k - d].transpose();
                }
                S / (x.len() - d) as f64
            };
            let Se = t.S_inv.clone().try_inverse().unwrap();
            let scale = Se.norm();
            assert!((cov(&e, 0) - &Se).norm() / scale < 0.05, "sensor {i}: {} vs {Se}", cov(&e, 0));
            for d in [1, 5] {
                assert!(cov(&e, d).norm() / scale < 0.03, "sensor {i}, lag {d}: {}", cov(&e, d));
            }
            assert!(raw[i][1].norm() / raw[i][0].norm() > 0.05, "sensor {i}: the raw innovations are white already");
        }
    }

    /// The same 20 biased trials with and without the whitening predictor, at the same false-alarm
    /// budget: the whitened test detects sooner on average (the raw NIS lets the slowly varying
    /// prior error mask the onset).
    #[test]
    fn whitening_shortens_the_detection_delay() {
        let (sc, K) = paper(700, &["bias:2:400:2.5"]);
        let mut raw_sc = sc.clone();
        raw_sc.fdi.whiten = 0;
        let mean_delay = |sc: &Scenario| {
            let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
            let mut sum = 0.0;
            for trial in 0..20 {
                let inputs = TrialInputs::generate(sc, trial);
                let mut f = make_filters_with(sc, &K, DelayCompensation::Exact, Some(&setup));
                let (_, st) = run_filters_fdi(&mut f, &inputs.y, sc.system.xhat_0).unwrap();
                let k = (400..=700).find(|&k| st[k - 1][2].unwrap().flagged).unwrap_or(700);
                sum += (k - 400) as f64;
            }
            sum / 20.0
        };
        let (white, plain) = (mean_delay(&sc), mean_delay(&raw_sc));
        eprintln!("mean detection delay: whitened {white}, raw {plain}");
        assert!(white < 0.8 * plain, "whitened {white} vs raw {plain}");
    }

    use crate::math::analysis::ClosedLoop;
    use crate::math::filter::DelayCompensation;
    use crate::run::fault::{parse_fault_override, FaultKind, FaultSpec};
    use crate::run::scenario::{Overrides, Scenario};
    use crate::run::simulation::{make_filters_with, mse_per_step, run_filters_fdi, TrialInputs};

    fn paper(steps: u64, faults: &[&str]) -> (Scenario, Vec<Matrix6<f64>>) {
        let ov = Overrides {
            steps: Some(steps),
            faults: faults.iter().map(|f| f.to_string()).collect(),
            fdi: Some(true),
            ..Default::default()
        };
        let sc = Scenario::load(None, &ov).unwrap();
        let K = sc.read_gains_file().unwrap().K;
        (sc, K)
    }

    /// The predicted innovation covariances (lags 0, 1, 4) against the sample covariances of
    /// one long fault-free run: the prior's error is modelled right, and so are the innovations'
    /// time correlations that set the threshold.
    /// Every sensor's innovation per step of a run without FDI, after the first 1000 steps.
    fn innovations_after_warmup(sc: &Scenario, K: &[Matrix6<f64>], inputs: &TrialInputs) -> Vec<Vec<DMatrix<f64>>> {
        let mut f = make_filters_with(sc, K, DelayCompensation::Exact, None);
        let neighbors: Vec<Vec<usize>> = f.iter().map(|x| x.neighbors().collect()).collect();
        let mut iota: Vec<Vec<DMatrix<f64>>> = vec![Vec::new(); sc.n()];
        for (k0, yk) in inputs.y.iter().enumerate() {
            let xk: Vec<_> = f.iter_mut().zip(yk).map(|(s, y)| s.step(y).unwrap()).collect();
            for (j, nb) in neighbors.iter().enumerate() {
                for &i in nb {
                    f[i].deliver(j, k0 as i64 + 1, xk[j]).unwrap();
                }
            }
            if k0 >= 1000 {
                for (i, s) in f.iter().enumerate() {
                    iota[i].push(s.innovation().clone());
                }
            }
        }
        iota
    }

    #[test]
    fn innovation_covariances_match_monte_carlo() {
        let (sc, K) = paper(100_000, &[]);
        let C = MsePredictor::new(&sc.system).unwrap().innovation_covariances(&K, 4).unwrap();
        let inputs = TrialInputs::generate(&sc, 0);
        let iota = innovations_after_warmup(&sc, &K, &inputs);
        for i in 0..sc.n() {
            let scale = C[i][0].norm();
            for d in [0usize, 1, 4] {
                let v = &iota[i];
                let mut S = DMatrix::zeros(v[0].nrows(), v[0].nrows());
                for t in d..v.len() {
                    S += &v[t] * v[t - d].transpose();
                }
                S /= (v.len() - d) as f64;
                let err = (&S - &C[i][d]).norm() / scale;
                assert!(err < 0.06, "sensor {i}, lag {d}: sample {S} vs predicted {} (rel. {err:.3})", C[i][d]);
            }
            // the lag-1 correlation is real: not white
            assert!(C[i][1].norm() > 0.05 * scale, "sensor {i}: {}", C[i][1]);
        }
    }

    /// In process with `downweight = 0.5`: the estimates are those of `downweight = 0` bit for bit
    /// until a neighbour uses a marked estimate, that is until the first flag of a neighbour
    /// `j` of `i` plus `tau_ij` + 1, and differ after it.
    #[test]
    fn marks_change_the_estimates_only_once_a_marked_estimate_is_due() {
        let (sc, K) = paper(1000, &["bias:2:400:2.5"]);
        let mut sd = sc.clone();
        sd.fdi.downweight = 0.5;
        let inputs = TrialInputs::generate(&sc, 0);
        let run = |s: &Scenario| {
            let setup = FdiSetup::new(&s.system, &s.fdi, &K).unwrap();
            let mut f = make_filters_with(s, &K, DelayCompensation::Exact, Some(&setup));
            run_filters_fdi(&mut f, &inputs.y, s.system.xhat_0).unwrap()
        };
        let ((x0, st0), (xd, _)) = (run(&sc), run(&sd));
        // the first step at which some sensor i uses a marked estimate of a neighbour j
        let first_use = (0..sc.n())
            .flat_map(|i| sc.system.graph.neighbors(i).iter().map(move |&j| (i, j)))
            .filter_map(|(i, j)| {
                let m = (1..=1000).find(|&m| st0[m - 1][j].unwrap().flagged)?;
                Some(m + sc.system.delays.tau(i, j) + 1)
            })
            .min()
            .unwrap();
        assert!((400..1000).contains(&first_use), "{first_use}");
        for k in 0..first_use {
            for i in 0..sc.n() {
                assert_eq!(x0[k][i], xd[k][i], "step {k}, sensor {i}");
            }
        }
        assert!((0..sc.n()).any(|i| x0[first_use][i] != xd[first_use][i]), "no change at step {first_use}");
    }

    /// The linear tests' `V_i` against one long fault-free run: `z = s^T V^-1 s` has mean `m_i`
    /// (the dof of its chi-square) and exceeds the 1 % quantile about 1 % of the time, for the
    /// bias test over 10 steps and the jump test over 2 x 5; with `V = M S` (innovations taken
    /// as white) the bias test's mean would be far off.
    #[test]
    fn linear_tests_are_chi_square_under_no_fault() {
        let (mut sc, K) = paper(60_000, &[]);
        // on the raw innovations (with whitening they run on e_i, whose covariances are checked in
        // whitened_innovations_are_white_in_monte_carlo)
        (sc.fdi.mean_window, sc.fdi.jump_window, sc.fdi.whiten) = (10, 5, 0);
        let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
        let inputs = TrialInputs::generate(&sc, 1);
        let iota = innovations_after_warmup(&sc, &K, &inputs);
        for (i, t) in setup.tests.iter().enumerate() {
            assert_eq!(t.linear.len(), 2);
            let m = t.S_inv.nrows() as f64;
            for lt in &t.linear {
                let q = scaled_chi2_threshold(1.0, m, 0.01).unwrap();
                let n = lt.coeffs.len();
                let z: Vec<f64> = (n..iota[i].len())
                    .map(|k| {
                        let s: DMatrix<f64> = lt.coeffs.iter().enumerate().map(|(a, c)| &iota[i][k - a] * *c).sum();
                        (s.transpose() * &lt.V_inv * &s)[0]
                    })
                    .collect();
                let mean = z.iter().sum::<f64>() / z.len() as f64;
                let over = z.iter().filter(|&&v| v > q).count() as f64 / z.len() as f64;
                assert!((mean / m - 1.0).abs() < 0.05, "sensor {i}, {n} coefficients: mean {mean} vs {m}");
                assert!((0.005..0.02).contains(&over), "sensor {i}, {n} coefficients: {over} over the 1 % quantile");
                if lt.coeffs.iter().all(|&c| c == 1.0) {
                    let white = (t.S_inv.clone() / 10.0).clone();
                    let zw = (n..iota[i].len())
                        .map(|k| {
                            let s: DMatrix<f64> = (0..n).map(|a| iota[i][k - a].clone()).sum();
                            (s.transpose() * &white * &s)[0]
                        })
                        .sum::<f64>()
                        / z.len() as f64;
                    assert!(zw / m > 1.1, "sensor {i}: the white model would fit too ({zw})");
                }
            }
        }
    }

    /// Faults change only the faulty sensor's values, only in their window, exactly as defined.
    #[test]
    fn fault_injection_changes_only_the_faulty_sensor() {
        let (sc, _) = paper(300, &[]);
        let clean = TrialInputs::generate_with_faults(&sc, 3, &[]);
        let nb = sc.system.graph.neighbors(4)[1];
        let faults = vec![
            parse_fault_override("bias:2:100:200:2.5").unwrap(),
            FaultSpec { neighbor: Some(nb), ..parse_fault_override("stuck:4:50:1").unwrap() },
            parse_fault_override("noise:0:250:9").unwrap(),
        ];
        let bad = TrialInputs::generate_with_faults(&sc, 3, &faults);
        assert_eq!(clean.truth, bad.truth);
        for k in 1..=300u64 {
            let (c, b) = (&clean.y[k as usize - 1], &bad.y[k as usize - 1]);
            for i in 0..sc.n() {
                for r in 0..c[i].len() {
                    let (cv, bv) = (c[i][r], b[i][r]);
                    let hx = (sc.system.H[i].row(r) * clean.truth[k as usize])[0];
                    match (i, r) {
                        (2, _) if (100..=200).contains(&k) => assert_eq!(bv, cv + 2.5),
                        (4, 1) if k >= 50 => assert_eq!(bv, clean.y[49][4][1]),
                        (0, _) if k >= 250 => assert!((bv - hx - 3.0 * (cv - hx)).abs() < 1e-9),
                        _ => assert_eq!(bv.to_bits(), cv.to_bits(), "step {k}, sensor {i}, row {r}"),
                    }
                }
            }
        }
        assert_eq!(faults[1].kind, FaultKind::Stuck);
    }

    /// Fault-free, 20 trials of 1000 steps: fewer than 1 flag onset per 1000 armed sensor-steps
    /// (the issue's target) and the statistic above its threshold at about the nominal rate.
    #[test]
    fn false_alarms_without_faults_over_20_trials() {
        let (sc, K) = paper(1000, &[]);
        let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
        let (mut onsets, mut over, mut steps) = (0u64, 0u64, 0u64);
        for trial in 0..20 {
            let inputs = TrialInputs::generate(&sc, trial);
            let mut f = make_filters_with(&sc, &K, DelayCompensation::Exact, Some(&setup));
            let (_, st) = run_filters_fdi(&mut f, &inputs.y, sc.system.xhat_0).unwrap();
            for k in sc.fdi.warmup as usize..st.len() {
                for i in 0..sc.n() {
                    let s = st[k][i].unwrap();
                    steps += 1;
                    over += (s.statistic > s.threshold) as u64;
                    onsets += (s.flagged && !st[k - 1][i].unwrap().flagged) as u64;
                }
            }
        }
        let rate = 1000.0 * onsets as f64 / steps as f64;
        let frac = over as f64 / steps as f64;
        eprintln!(
            "false alarms: {onsets} onsets in {steps} sensor-steps ({rate:.3} per 1000); over threshold {frac:.2e}"
        );
        assert!(rate < 1.0, "{rate} per 1000");
        // onsets per test against the nominal p_fa of one test (the Satterthwaite tail is light:
        // 3.1e-4 measured for 1e-4 nominal); the fraction over the threshold is larger, since an
        // isolated sensor's prior error grows while it is flagged
        assert!((onsets as f64) < 5.0 * sc.fdi.p_fa * steps as f64, "{onsets} onsets in {steps}");
        assert!(frac < 0.01, "over threshold {frac:.2e}");
    }

    /// A bias of 5 sigma_r on every TDOA value of sensor 2 from step 400, 20 trials: detected in
    /// every trial, within 10 steps in at least 18 of them, and isolation keeps the steady-state
    /// MSE within 1.5x of the fault-free run, where without it the MSE of every sensor rises.
    #[test]
    fn bias_is_detected_and_isolated_over_20_trials() {
        let (sc, K) = paper(1000, &["bias:2:400:2.5"]);
        assert_eq!(sc.faults[0].magnitude, 5.0 * sc.system.sigma_r);
        let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
        let ss = crate::run::simulation::steady_state_start(sc.steps);
        let mut delays = Vec::new();
        let (mut with, mut without, mut free) = (0.0, 0.0, 0.0);
        let mut spread = vec![(0.0, 0.0); sc.n()];
        for trial in 0..20 {
            let inputs = TrialInputs::generate(&sc, trial);
            let clean = TrialInputs::generate_with_faults(&sc, trial, &[]);
            let run = |y: &[Vec<Vec<f64>>], fdi: bool| {
                let mut f = make_filters_with(&sc, &K, DelayCompensation::Exact, fdi.then_some(&setup));
                run_filters_fdi(&mut f, y, sc.system.xhat_0).unwrap()
            };
            let (xw, st) = run(&inputs.y, true);
            let k = (400..=1000).find(|&k| st[k - 1][2].unwrap().flagged);
            delays.push(k.map(|k| k - 400));
            let (xo, _) = run(&inputs.y, false);
            let (xf, _) = run(&clean.y, false);
            let tail = |x: &[Vec<Vector6<f64>>]| crate::run::simulation::tail_mean(&mse_per_step(&inputs.truth, x), ss);
            with += tail(&xw);
            without += tail(&xo);
            free += tail(&xf);
            for i in 0..sc.n() {
                let e = |x: &[Vec<Vector6<f64>>]| {
                    (ss..x.len()).map(|k| (inputs.truth[k] - x[k][i]).norm_squared()).sum::<f64>()
                };
                spread[i].0 += e(&xo);
                spread[i].1 += e(&xf);
            }
        }
        eprintln!("detection delays {delays:?}; MSE with {with:.4} without {without:.4} fault-free {free:.4} (sums)");
        assert!(delays.iter().all(Option::is_some), "{delays:?}");
        assert!(delays.iter().flatten().filter(|&&d| d <= 10).count() >= 18, "{delays:?}");
        assert!(with < 1.5 * free, "with FDI {with} vs fault-free {free}");
        assert!(without > 1.5 * free, "without FDI {without} vs fault-free {free}");
        assert!(spread.iter().all(|&(o, f)| o > f), "the fault reaches every sensor without FDI: {spread:?}");
    }

    /// A bias on sensor 2 for steps 400..=600, 20 trials: flagged for most of the fault, and the flag
    /// clears within `window + hold + 10` steps of its end in every trial (recovery).
    #[test]
    fn flag_clears_after_the_fault_ends() {
        let (sc, K) = paper(800, &["bias:2:400:600:2.5"]);
        let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
        let limit = 600 + sc.fdi.window as u64 + sc.fdi.hold + 10;
        for trial in 0..20 {
            let inputs = TrialInputs::generate(&sc, trial);
            let mut f = make_filters_with(&sc, &K, DelayCompensation::Exact, Some(&setup));
            let (_, st) = run_filters_fdi(&mut f, &inputs.y, sc.system.xhat_0).unwrap();
            let flagged = |k: u64| st[k as usize - 1][2].unwrap().flagged;
            let on = (400..=600).filter(|&k| flagged(k)).count();
            // not every step: the statistic of an isolated sensor dips below the threshold at
            // times (worst of these trials: 149 of 201)
            assert!(on > 120, "trial {trial}: flagged {on} of 201 faulty steps");
            let cleared = (601..=800).find(|&k| !flagged(k)).unwrap();
            assert!(cleared <= limit, "trial {trial}: cleared at {cleared}");
        }
    }

    /// Noise-free (sigma_q = sigma_r = 0), a bias on sensor 2: the FDI isolates it for good and the
    /// error still decays to zero, at the augmented spectral radius of the loop with K_2 = 0;
    /// without FDI the bias leaves a lasting error.
    #[test]
    fn noise_free_run_with_isolated_fault_converges() {
        let (mut sc, K) = paper(6000, &["bias:2:1000:10"]);
        let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
        sc.system.model.sigma_q = 0.0;
        sc.system.sigma_r = 0.0;
        let inputs = TrialInputs::generate(&sc, 0);
        let mut f = make_filters_with(&sc, &K, DelayCompensation::Exact, Some(&setup));
        let (x, st) = run_filters_fdi(&mut f, &inputs.y, sc.system.xhat_0).unwrap();
        assert!((1000..=6000).all(|k| st[k - 1][2].unwrap().flagged), "not isolated for good");
        let mse = mse_per_step(&inputs.truth, &x);
        let mut K0 = K.clone();
        K0[2] = Matrix6::zeros();
        let rho = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), K0)
            .unwrap()
            .rho_augmented(&sc.system.delays)
            .unwrap();
        assert!(rho < 1.0, "rho with K_2 = 0: {rho}");
        let peak = mse[1000..1300].iter().cloned().fold(0.0, f64::max);
        assert!(mse[6000] < 1e-12 * peak, "{peak} -> {}", mse[6000]);
        let e: Vec<f64> = mse.iter().map(|m| m.sqrt()).collect();
        let a = 1300 + e[1300..].iter().position(|&v| v < 1e-3 * peak.sqrt()).unwrap();
        let b = 1300 + e[1300..].iter().position(|&v| v < 1e-6 * peak.sqrt()).unwrap();
        assert!(b > a + 100, "window {a}..{b}");
        let rate = (e[b] / e[a]).powf(1.0 / (b - a) as f64);
        assert!((rate - rho).abs() < 2e-3, "rate {rate} vs rho {rho}");
        let mut f = make_filters_with(&sc, &K, DelayCompensation::Exact, None);
        let x = crate::run::simulation::run_filters(&mut f, &inputs.y, sc.system.xhat_0).unwrap();
        assert!(mse_per_step(&inputs.truth, &x)[6000] > 1e-3, "the bias must leave an error without FDI");
    }

    /// Noise-free, sensor 2 isolated for good and down-weighted by its neighbours (d = 1: they drop its estimate): the
    /// error decays at [`isolated_radii`]'s radius for that configuration (the filter's switched
    /// weights against the closed loop built from W); it differs from the radius without
    /// down-weighting, so the marks are used.
    #[test]
    fn downweighted_isolation_decays_at_its_certified_radius() {
        let (mut sc, K) = paper(6000, &["bias:2:1000:10"]);
        sc.fdi.downweight = 1.0;
        let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
        sc.system.model.sigma_q = 0.0;
        sc.system.sigma_r = 0.0;
        let inputs = TrialInputs::generate(&sc, 0);
        let mut f = make_filters_with(&sc, &K, DelayCompensation::Exact, Some(&setup));
        let (x, st) = run_filters_fdi(&mut f, &inputs.y, sc.system.xhat_0).unwrap();
        assert!((1000..=6000).all(|k| st[k - 1][2].unwrap().flagged), "not isolated for good");
        assert!((1..=6000).all(|k| (0..sc.n()).all(|i| i == 2 || !st[k - 1][i].unwrap().flagged)));
        let rho = isolated_radii(&sc.system, &K, 1.0).unwrap()[2];
        let rho0 = isolated_radii(&sc.system, &K, 0.0).unwrap()[2];
        assert!(rho < 1.0 && (rho - rho0).abs() > 3e-3, "rho {rho} vs without down-weighting {rho0}");
        let e: Vec<f64> = mse_per_step(&inputs.truth, &x).iter().map(|m| m.sqrt()).collect();
        let peak = e[1000..1300].iter().cloned().fold(0.0, f64::max);
        let a = 1300 + e[1300..].iter().position(|&v| v < 1e-3 * peak).unwrap();
        let b = 1300 + e[1300..].iter().position(|&v| v < 1e-6 * peak).unwrap();
        assert!(b > a + 100, "window {a}..{b}");
        let rate = (e[b] / e[a]).powf(1.0 / (b - a) as f64);
        assert!((rate - rho).abs() < (rho - rho0).abs() / 2.0, "rate {rate} vs rho {rho} (d = 0: {rho0})");
    }

    /// Flag onsets (per armed step, by sensor) of fault-free runs with isolation on, over
    /// `trials` trials of `steps` steps (the trials on rayon's pool).
    fn onsets_by_sensor(sc: &Scenario, K: &[Matrix6<f64>], trials: u64) -> (Vec<u64>, u64) {
        use rayon::prelude::*;
        let setup = FdiSetup::new(&sc.system, &sc.fdi, K).unwrap();
        let per_trial: Vec<(Vec<u64>, u64)> = (0..trials)
            .into_par_iter()
            .map(|trial| {
                let inputs = TrialInputs::generate(sc, trial);
                let mut f = make_filters_with(sc, K, DelayCompensation::Exact, Some(&setup));
                let (_, st) = run_filters_fdi(&mut f, &inputs.y, sc.system.xhat_0).unwrap();
                let mut onsets = vec![0u64; sc.n()];
                let mut armed = 0u64;
                for k in sc.fdi.warmup as usize..st.len() {
                    armed += 1;
                    for (i, o) in onsets.iter_mut().enumerate() {
                        *o += (st[k][i].unwrap().flagged && !st[k - 1][i].unwrap().flagged) as u64;
                    }
                }
                (onsets, armed)
            })
            .collect();
        let mut onsets = vec![0u64; sc.n()];
        for (o, _) in &per_trial {
            onsets.iter_mut().zip(o).for_each(|(a, b)| *a += b);
        }
        (onsets, per_trial.iter().map(|t| t.1).sum())
    }

    /// The false-alarm budget holds sensor by sensor: fault-free, with isolation on (so a false
    /// alarm's isolation acts on the neighbours as it would), each sensor's flag onsets per armed
    /// step are within 0.67x-1.5x of the default `p_fa = 2e-4`, over the full Monte Carlo of the
    /// issue (100 trials of 5000 steps, about 94 onsets budgeted per sensor; paper.toml's seed).
    /// The band is not widened: at this size a count's binomial standard deviation is about 10 %
    /// of the budget (more with clustered alarms), so a sensor at 1.0x lies outside the band with
    /// negligible probability, while sensor 3's alarms set off by sensor 4's isolation (1.45x at
    /// seed 99 with the neighbour bar 1.5 alone, 2.2x with the two-moment thresholds) would bring it
    /// to the edge. With a neighbour's marked estimate in the prior the bar is 2
    /// (`detector::NEIGHBOUR_MARKED_FACTOR`).
    #[test]
    fn every_sensor_meets_its_false_alarm_budget() {
        let (sc, K) = paper(5000, &[]);
        assert_eq!(sc.fdi.p_fa, 2e-4);
        let (onsets, armed) = onsets_by_sensor(&sc, &K, 100);
        let ratios: Vec<f64> = onsets.iter().map(|&o| o as f64 / armed as f64 / sc.fdi.p_fa).collect();
        eprintln!("onsets {onsets:?} in {armed} armed steps: {ratios:.2?} x p_fa");
        for (i, r) in ratios.iter().enumerate() {
            assert!((0.67..=1.5).contains(r), "sensor {i}: {r:.2} x p_fa ({onsets:?})");
        }
    }

    /// What [`two_faults`] checks (it prints the mean delays and the healthy sensors' onsets
    /// too): per faulty sensor the trials flagged and flagged within 10 steps; per sensor the
    /// share of the fault's steps flagged.
    struct TwoFaults {
        found: [usize; 2],
        quick: [usize; 2],
        flagged: Vec<f64>,
    }

    /// Two biases of 5 sigma_r at once on two sensors that are not neighbours, 20 trials of 1000
    /// steps: each sensor's first flag in the fault, the flagged fraction of the fault steps of
    /// every sensor and the healthy sensors' flag onsets (false isolations).
    fn two_faults(pair: [usize; 2]) -> TwoFaults {
        let faults: Vec<String> = pair.iter().map(|s| format!("bias:{s}:400:2.5")).collect();
        let (sc, K) = paper(1000, &faults.iter().map(String::as_str).collect::<Vec<_>>());
        let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
        let (mut quick, mut found, mut delay) = ([0usize; 2], [0usize; 2], [0.0; 2]);
        let (mut flagged, mut onsets) = (vec![0.0; sc.n()], vec![0u64; sc.n()]);
        for trial in 0..20 {
            let inputs = TrialInputs::generate(&sc, trial);
            let mut f = make_filters_with(&sc, &K, DelayCompensation::Exact, Some(&setup));
            let (_, st) = run_filters_fdi(&mut f, &inputs.y, sc.system.xhat_0).unwrap();
            let fl = |k: usize, s: usize| st[k - 1][s].unwrap().flagged;
            for (n, &s) in pair.iter().enumerate() {
                if let Some(k) = (400..=1000).find(|&k| fl(k, s)) {
                    found[n] += 1;
                    quick[n] += (k <= 410) as usize;
                    delay[n] += (k - 400) as f64;
                }
            }
            for i in 0..sc.n() {
                flagged[i] += (400..=1000).filter(|&k| fl(k, i)).count() as f64 / (601.0 * 20.0);
                if !pair.contains(&i) {
                    onsets[i] += (400..=1000).filter(|&k| fl(k, i) && !fl(k - 1, i)).count() as u64;
                }
            }
        }
        for n in 0..2 {
            delay[n] /= found[n].max(1) as f64;
        }
        eprintln!(
            "faults on {pair:?}: flagged {found:?}, within 10 steps {quick:?} of 20, mean delay {delay:.2?}; \
             fraction of the fault steps flagged per sensor {flagged:.3?}; healthy sensors' onsets {onsets:?}"
        );
        TwoFaults { found, quick, flagged }
    }

    /// Two simultaneous biases, on sensors 2 and 4 and on sensors 1 and 4 (not neighbours): both
    /// faulty sensors are flagged in every trial, the one on 1 or 2 within 10 steps in at least 18
    /// of 20 (a bias on sensor 4 shows less in its innovations: alone it is flagged within 10
    /// steps in 30 of 100 trials, docs/fdi.md), and the isolation is the right one: each faulty
    /// sensor is flagged for a larger share of the fault's steps than any healthy sensor. The
    /// healthy sensors' flag onsets during the faults (false isolations; sensor 3, between the two
    /// faulty sensors 2 and 4, and a neighbour of the slowly found sensor 4, has most) are printed
    /// and reported in docs/fdi.md.
    #[test]
    fn two_simultaneous_faults_are_detected_and_isolated() {
        for pair in [[2, 4], [1, 4]] {
            let TwoFaults { found, quick, flagged } = two_faults(pair);
            assert_eq!(found, [20, 20], "{pair:?}: flagged in every trial");
            assert!(quick[0] >= 18, "{pair:?}: {quick:?}");
            let healthy = (0..flagged.len()).filter(|i| !pair.contains(i)).map(|i| flagged[i]).fold(0.0, f64::max);
            for s in pair {
                assert!(
                    flagged[s] > healthy,
                    "{pair:?}: sensor {s} flagged {} of the fault steps, a healthy one {healthy}",
                    flagged[s]
                );
            }
        }
    }

    /// Isolating both biases of sensors 2 and 4 keeps the steady-state MSE within 1.5x of the
    /// fault-free run, where without FDI it is 1.5x above (20 trials).
    #[test]
    fn two_simultaneous_faults_isolated_keep_the_mse() {
        let (sc, K) = paper(1000, &["bias:2:400:2.5", "bias:4:400:2.5"]);
        let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
        let ss = crate::run::simulation::steady_state_start(sc.steps);
        let (mut with, mut without, mut free) = (0.0, 0.0, 0.0);
        for trial in 0..20 {
            let inputs = TrialInputs::generate(&sc, trial);
            let clean = TrialInputs::generate_with_faults(&sc, trial, &[]);
            let run = |y: &[Vec<Vec<f64>>], fdi: bool| {
                let mut f = make_filters_with(&sc, &K, DelayCompensation::Exact, fdi.then_some(&setup));
                run_filters_fdi(&mut f, y, sc.system.xhat_0).unwrap()
            };
            let (xw, _) = run(&inputs.y, true);
            let tail = |x: &[Vec<Vector6<f64>>]| crate::run::simulation::tail_mean(&mse_per_step(&inputs.truth, x), ss);
            with += tail(&xw);
            without += tail(&run(&inputs.y, false).0);
            free += tail(&run(&clean.y, false).0);
        }
        eprintln!("MSE with {with:.4} without {without:.4} fault-free {free:.4}");
        assert!(with < 1.5 * free, "with FDI {with} vs fault-free {free}");
        assert!(without > 1.5 * free, "without FDI {without} vs fault-free {free}");
    }
}
