//! The information limit of a delayed network: the smallest steady-state MSE that any filter at
//! sensor `i` can reach with the data that the network can have brought to it.
//!
//! Information pattern. The protocol (eq. 12 with the erratum) delivers `xhat_j(k-1-tau_ij)` to
//! sensor `i` at step `k`, and that estimate holds `y_j` up to step `k-1-tau_ij`. Relayed hop by
//! hop, sensor `l`'s measurement of step `m` can be known at `i` at step `k` only if
//!
//! ```text
//! m <= k - d(l, i),   d(l, i) = min over paths l -> ... -> i of sum_hops (1 + tau_hop),   d(i, i) = 0
//! ```
//!
//! (the lag; [`lags`]). The best estimate of `x_k` from exactly that information is the Kalman
//! filter of the lag-augmented state `(x_k, x_{k-1}, ..., x_{k-L})`, `L = max_l d(l, i)`, with
//! `y_l = H_l x_{k-d(l,i)} + nu_l` entering at its lag. Its error covariance is a lower bound on the
//! error covariance of every (linear or not) estimator at `i` on that network, consensus or not.
//!
//! Exact evaluation that scales. Conditioning on the data is order-free, so sort it by the step
//! it measures: steps `t <= k - L` carry every sensor's measurement, and step `t = k - s`,
//! `0 <= s < L`, carries those of the sensors with `d(l, i) <= s`. Hence the steady-state posterior
//! at `i` is the centralised DARE posterior `P_c` (eq. 7, all sensors, no delay) carried forward over
//! `L` steps with the shrinking sensor sets:
//!
//! ```text
//! P <- P_c;  for s = L-1, ..., 0:  P <- F P F^T + G Q G^T;  P <- (P^-1 + sum_{l: d(l,i) <= s} H_l^T R_l^-1 H_l)^-1
//! ```
//!
//! `O(L)` 6x6 steps per sensor instead of a `6(L+1)`-dimensional Riccati equation; the tests check
//! it against that augmented Riccati equation and against the brute-force conditional covariance
//! of the joint Gaussian history over a long window. The reported limit is
//! `sum_i trace(P_i) / (6 N)`, the average over sensors and states that the simulator's MSE measures.
//! With every lag 0 it is the centralised KF's `trace(P_c)/6`.
//!
//! The limit needs the `tdoa` noise model (`R_l = sigma_r^2 I`, state independent).

use nalgebra::{Matrix6, SymmetricEigen};
use thiserror::Error;

use crate::math::baselines::GQG;
use crate::math::measurement::NoiseModel;
use crate::math::network::{Delays, Graph};
use crate::math::system::System;

#[derive(Debug, Error, PartialEq)]
pub enum InfoLimitError {
    #[error("the information limit needs the `tdoa` noise model (state-independent noise); the scenario's noise.model = \"range\" makes the noise depend on the target's position")]
    StateDependentNoise,
    #[error("the centralised Riccati recursion (all sensors, no delay) did not converge within {0} iterations: the target is not detectable from all the sensors together")]
    NotConverged(usize),
    #[error("a covariance became singular in the information update")]
    Singular,
}

/// The information limit of a scenario for one delay assignment.
#[derive(Debug, Clone)]
pub struct InfoLimit {
    /// `lags[i][l] = d(l, i)`: the lag at which sensor `l`'s measurements can reach sensor `i`.
    pub lags: Vec<Vec<usize>>,
    /// Steady-state posterior covariance of `x_k` at each sensor.
    pub P: Vec<Matrix6<f64>>,
    /// `trace(P_i) / 6` per sensor.
    pub per_sensor: Vec<f64>,
    /// `sum_i trace(P_i) / (6 N)`: the bound on the MSE averaged over sensors and states.
    pub mse: f64,
    /// The centralised KF's `trace(P_c) / 6` (every lag 0).
    pub centralized_mse: f64,
}

/// `d(l, i)` for every pair (shortest paths with cost `1 + tau_ij` on the link `j -> i`,
/// Floyd-Warshall): `lags[i][l]`.
pub fn lags(graph: &Graph, delays: &Delays) -> Vec<Vec<usize>> {
    let n = graph.n();
    let inf = usize::MAX / 4;
    let mut d = vec![vec![inf; n]; n];
    for i in 0..n {
        d[i][i] = 0;
        for &j in graph.neighbors(i) {
            d[i][j] = 1 + delays.tau(i, j);
        }
    }
    for m in 0..n {
        for i in 0..n {
            for l in 0..n {
                let c = d[i][m] + d[m][l];
                if c < d[i][l] {
                    d[i][l] = c;
                }
            }
        }
    }
    d
}

fn sym(P: &Matrix6<f64>) -> Matrix6<f64> {
    (P + P.transpose()) * 0.5
}

/// Information update `P <- (P^-1 + J)^-1` (`J = sum H^T R^-1 H`), by Cholesky factors.
fn info_update(P: &Matrix6<f64>, J: &Matrix6<f64>) -> Result<Matrix6<f64>, InfoLimitError> {
    if J.iter().all(|&v| v == 0.0) {
        return Ok(*P);
    }
    let Pinv = P.cholesky().ok_or(InfoLimitError::Singular)?.inverse();
    let post = sym(&(Pinv + J)).cholesky().ok_or(InfoLimitError::Singular)?.inverse();
    Ok(sym(&post))
}

/// The steady-state posterior of the Riccati recursion with information `J` per step
/// (`P <- F P F^T + GQG^T`, then the information update), iterated from `P0` until the relative
/// change is below `1e-14`.
pub fn steady_posterior(
    F: &Matrix6<f64>,
    GQG: &Matrix6<f64>,
    J: &Matrix6<f64>,
    P0: &Matrix6<f64>,
) -> Result<Matrix6<f64>, InfoLimitError> {
    let max = 1_000_000;
    let mut P = *P0;
    for _ in 0..max {
        let prior = sym(&(F * P * F.transpose() + GQG));
        let next = info_update(&prior, J)?;
        let done = (next - P).norm() <= 1e-14 * next.norm();
        P = next;
        if done {
            return Ok(P);
        }
        if !P.norm().is_finite() || P.norm() > 1e12 {
            return Err(InfoLimitError::NotConverged(max));
        }
    }
    Err(InfoLimitError::NotConverged(max))
}

/// The posterior covariance of `x_k` at a sensor whose data from sensor `l` has lag `lag[l]`,
/// given the all-sensor steady-state posterior `P_all` (module docs): `P_all` carried over
/// `max lag` steps, the step at lag `s` informed by `sum_{l: lag_l <= s} J_l`.
pub fn limit_covariance(
    F: &Matrix6<f64>,
    GQG: &Matrix6<f64>,
    J: &[Matrix6<f64>],
    P_all: &Matrix6<f64>,
    lag: &[usize],
) -> Result<Matrix6<f64>, InfoLimitError> {
    let L = lag.iter().copied().max().unwrap_or(0);
    let mut P = *P_all;
    for s in (0..L).rev() {
        P = sym(&(F * P * F.transpose() + GQG));
        let mut Js = Matrix6::zeros();
        for (Jl, &d) in J.iter().zip(lag) {
            if d <= s {
                Js += Jl;
            }
        }
        P = info_update(&P, &Js)?;
    }
    Ok(P)
}

/// The per-sensor information `H_l^T R^-1 H_l = Dbar_l / sigma_r^2` (eq. 7, `tdoa` noise).
pub fn sensor_information(sys: &System) -> Vec<Matrix6<f64>> {
    let s2 = sys.sigma_r * sys.sigma_r;
    sys.Dbar.iter().map(|D| D / s2).collect()
}

/// The information limit of a scenario for the delays `delays`.
pub fn info_limit(sys: &System, delays: &Delays) -> Result<InfoLimit, InfoLimitError> {
    info_limit_with_lags(sys, lags(&sys.graph, delays))
}

/// The information limit for given lags `lags[i][l]` (e.g. all 0: the centralised KF).
pub fn info_limit_with_lags(sys: &System, lags: Vec<Vec<usize>>) -> Result<InfoLimit, InfoLimitError> {
    if sys.noise_model != NoiseModel::Tdoa {
        return Err(InfoLimitError::StateDependentNoise);
    }
    let F = sys.F();
    let gqg = GQG(sys);
    let J = sensor_information(sys);
    let Jall: Matrix6<f64> = J.iter().sum();
    let P_all = steady_posterior(&F, &gqg, &Jall, &crate::math::baselines::initial_covariance(sys))?;
    let P = lags.iter().map(|lag| limit_covariance(&F, &gqg, &J, &P_all, lag)).collect::<Result<Vec<_>, _>>()?;
    let per_sensor: Vec<f64> = P.iter().map(|P| P.trace() / 6.0).collect();
    let mse = per_sensor.iter().sum::<f64>() / per_sensor.len() as f64;
    Ok(InfoLimit { lags, P, per_sensor, mse, centralized_mse: P_all.trace() / 6.0 })
}

/// Smallest eigenvalue of a symmetric matrix (for the ordering checks `A <= B`).
pub fn min_eigenvalue(M: &Matrix6<f64>) -> f64 {
    SymmetricEigen::new(sym(M)).eigenvalues.min()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::baselines::centralized_kf::CentralizedKf;
    use crate::math::model::{MotionModel, Ncv};
    use crate::run::scenario::Scenario;
    use crate::run::scenario::{Overrides, Source};
    use nalgebra::{DMatrix, Matrix3x6};

    fn paper(delays: &str) -> Scenario {
        Scenario::load(None, &Overrides { delays: Some(delays.parse().unwrap()), ..Default::default() }).unwrap()
    }

    /// The dense Riccati equation of the lag-augmented state `(x_k, ..., x_{k-L})` with
    /// `y_l = H_l x_{k - lag_l} + nu_l`: the posterior block of `x_k`.
    fn augmented_riccati(F: &Matrix6<f64>, GQG: &Matrix6<f64>, J: &[Matrix6<f64>], lag: &[usize]) -> Matrix6<f64> {
        let L = *lag.iter().max().unwrap();
        let dim = 6 * (L + 1);
        let mut A = DMatrix::<f64>::zeros(dim, dim);
        A.view_mut((0, 0), (6, 6)).copy_from(F);
        for s in 1..=L {
            A.view_mut((6 * s, 6 * (s - 1)), (6, 6)).fill_with_identity();
        }
        let mut Qa = DMatrix::<f64>::zeros(dim, dim);
        Qa.view_mut((0, 0), (6, 6)).copy_from(GQG);
        let mut Ja = DMatrix::<f64>::zeros(dim, dim);
        for (Jl, &d) in J.iter().zip(lag) {
            let mut v = Ja.view_mut((6 * d, 6 * d), (6, 6));
            v += Jl;
        }
        let mut P = DMatrix::<f64>::identity(dim, dim) * 100.0;
        for _ in 0..20000 {
            let prior = &A * &P * A.transpose() + &Qa;
            // information update in covariance form: P - P Ja (I + P Ja)^-1 P  (Ja may be singular)
            let M = DMatrix::<f64>::identity(dim, dim) + &prior * &Ja;
            let post = M.lu().solve(&prior).unwrap();
            let post = (&post + post.transpose()) * 0.5;
            let done = (&post - &P).norm() <= 1e-13 * post.norm();
            P = post;
            if done {
                break;
            }
        }
        Matrix6::from_fn(|r, c| P[(r, c)])
    }

    /// On the paper's network with small heterogeneous delays the O(L) carry-forward form equals
    /// the steady state of the dense Riccati equation of the lag-augmented system, per sensor.
    #[test]
    fn carry_forward_equals_lag_augmented_riccati() {
        let sc = paper("uniform:2:3");
        let lim = info_limit(&sc.system, &sc.system.delays).unwrap();
        let J = sensor_information(&sc.system);
        let (F, gqg) = (sc.system.F(), GQG(&sc.system));
        for i in [0, 3] {
            let dense = augmented_riccati(&F, &gqg, &J, &lim.lags[i]);
            let rel = (dense - lim.P[i]).norm() / lim.P[i].norm();
            assert!(rel < 1e-8, "sensor {i}: relative difference {rel}");
        }
    }

    /// Two sensors with generic 3-row position measurements, lags (0, 4) at sensor 0: the
    /// conditional covariance of x_k given the joint Gaussian history over a 400-step window
    /// (Sigma_xx - Sigma_xy Sigma_yy^-1 Sigma_yx, built from the noise sequence itself) equals the
    /// carry-forward Riccati form.
    #[test]
    fn two_sensor_limit_equals_brute_force_conditional_covariance() {
        let m = Ncv { T: 0.1, sigma_q: 0.3 };
        let (F, G) = (m.F(), m.G() * 0.3);
        let gqg = G * G.transpose();
        let sr = 0.7;
        let H: [Matrix3x6<f64>; 2] = [
            Matrix3x6::new(1.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0, 0.1, 0.0, 0.8, 0.0, 0.0, 0.0),
            Matrix3x6::new(0.5, -1.0, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0, 0.0, 0.9, 0.4, 0.2, 0.0, 0.0, 0.0),
        ];
        let J: Vec<Matrix6<f64>> = H.iter().map(|h| h.transpose() * h / (sr * sr)).collect();
        let lag = [0usize, 4];
        let P_all = steady_posterior(&F, &gqg, &(J[0] + J[1]), &(Matrix6::identity() * 4.0)).unwrap();
        let P = limit_covariance(&F, &gqg, &J, &P_all, &lag).unwrap();
        // brute force: x_t = F^t x_0 + sum_s F^(t-1-s) G q_s over t = 0..=W (x_0 ~ N(0, 4 I)),
        // every variable a linear map of the independent standard normals (x_0, q_0.., nu..)
        let W = 400usize;
        let nmeas: usize = (1..=W).map(|t| (0..2).filter(|&l| t + lag[l] <= W).count() * 3).sum();
        let nz = 6 + 3 * W + nmeas;
        let mut X = DMatrix::<f64>::zeros(6, nz);
        X.view_mut((0, 0), (6, 6)).copy_from(&(Matrix6::identity() * 2.0));
        let mut Y = DMatrix::<f64>::zeros(nmeas, nz);
        let mut row = 0;
        let mut nu = 6 + 3 * W;
        for t in 1..=W {
            let mut Xn = DMatrix::from_fn(6, 6, |r, c| F[(r, c)]) * &X;
            let Gd = DMatrix::from_fn(6, 3, |r, c| G[(r, c)]);
            Xn.view_mut((0, 6 + 3 * (t - 1)), (6, 3)).copy_from(&Gd);
            X = Xn;
            for l in 0..2 {
                if t + lag[l] <= W {
                    let h = DMatrix::from_fn(3, 6, |r, c| H[l][(r, c)]);
                    let mut yrows = &h * &X;
                    for a in 0..3 {
                        yrows[(a, nu + a)] = sr;
                    }
                    Y.view_mut((row, 0), (3, nz)).copy_from(&yrows);
                    row += 3;
                    nu += 3;
                }
            }
        }
        let Sxx = &X * X.transpose();
        let Sxy = &X * Y.transpose();
        let Syy = &Y * Y.transpose();
        let cond = &Sxx - &Sxy * Syy.cholesky().unwrap().solve(&Sxy.transpose());
        let brute = Matrix6::from_fn(|r, c| cond[(r, c)]);
        let rel = (brute - P).norm() / P.norm();
        assert!(rel < 1e-6, "brute force {brute} vs Riccati form {P}: relative difference {rel}");
        // and the lag matters: the delayed sensor's data is worth less than undelayed
        assert!(P.trace() > P_all.trace() * 1.01);
    }

    /// Lags from shortest paths with cost 1 + tau per hop: a hand-checked case on the 6-cycle.
    #[test]
    fn lags_are_shortest_delayed_paths() {
        let sc = paper("constant:2");
        let d = lags(&sc.system.graph, &sc.system.delays);
        for i in 0..6 {
            for l in 0..6 {
                let hops = ((i as i64 - l as i64).rem_euclid(6)).min((l as i64 - i as i64).rem_euclid(6)) as usize;
                assert_eq!(d[i][l], 3 * hops, "d({l}, {i})");
            }
        }
    }

    fn complete4() -> Scenario {
        let toml = r#"
name = "complete4"
T = 0.1
steps = 200
trials = 2
seed = 1
[noise]
sigma_q = 0.1
sigma_r = 0.5
[sensors]
kind = "explicit"
positions = [[0.0, 0.0, 0.0], [9.0, 1.0, 2.0], [2.0, 8.0, 1.0], [1.0, 2.0, 9.0]]
[topology]
kind = "complete"
[weights]
kind = "metropolis"
[delays]
kind = "uniform-random"
taubar = 6
seed = 2
[target]
kind = "explicit"
state = [5.0, 5.0, 5.0, 0.1, 0.0, -0.1]
[gains]
method = "tuned"
"#;
        let spec = crate::run::scenario::ScenarioSpec::parse(toml, "complete4.toml").unwrap();
        Scenario::resolve(spec, Source::BuiltIn).unwrap()
    }

    /// On a network where every sensor can track alone (complete graph of 4: H_i of position
    /// rank 3), each sensor's limit covariance lies between the centralised DARE posterior and
    /// its own local-KF posterior (in the PSD order), and forcing every lag to 0 gives the
    /// centralised KF of `baselines::centralized_kf` exactly.
    #[test]
    fn limit_between_centralized_and_local_and_zero_lags_give_centralized() {
        let sc = complete4();
        let lim = info_limit(&sc.system, &sc.system.delays).unwrap();
        let kf = CentralizedKf::new(&sc.system).riccati().unwrap().unwrap();
        let J = sensor_information(&sc.system);
        let (F, gqg) = (sc.system.F(), GQG(&sc.system));
        for i in 0..4 {
            let local =
                steady_posterior(&F, &gqg, &J[i], &crate::math::baselines::initial_covariance(&sc.system)).unwrap();
            let lo = min_eigenvalue(&(lim.P[i] - kf.P_posterior));
            let hi = min_eigenvalue(&(local - lim.P[i]));
            assert!(lo > -1e-10 && hi > -1e-10, "sensor {i}: eig(P_i - P_c) >= {lo}, eig(P_local - P_i) >= {hi}");
            assert!(lim.per_sensor[i] > kf.mse * 1.001 && lim.per_sensor[i] < local.trace() / 6.0 * 0.999);
        }
        let zero = info_limit_with_lags(&sc.system, vec![vec![0; 4]; 4]).unwrap();
        assert!((zero.mse / kf.mse - 1.0).abs() < 1e-9, "{} vs {}", zero.mse, kf.mse);
        // also on the paper's network, where no sensor can track alone
        let sc = paper("uniform:20:3");
        let kf = CentralizedKf::new(&sc.system).riccati().unwrap().unwrap();
        let zero = info_limit_with_lags(&sc.system, vec![vec![0; 6]; 6]).unwrap();
        assert!((zero.mse / kf.mse - 1.0).abs() < 1e-9);
        let lim = info_limit(&sc.system, &sc.system.delays).unwrap();
        assert!(lim.mse > kf.mse);
    }
}
