//! The nonlinear range-difference TDOA of the paper's eq. (3)-(4) (Ennasr & Tan), kept as a
//! baseline (docs/design.md §1): for each neighbour `j` of sensor `i`,
//! `h_ij(p) = ||p - p_i|| - ||p - p_j|| + n_ij`, linearised at the estimate each step:
//! `H_ij(xhat) = ((p - p_i)/||p - p_i|| - (p - p_j)/||p - p_j||, 0, 0, 0)`.
//!
//! The measurements are generated from the same truth as the linear TDOA (the same
//! [`crate::run::simulation::TrialInputs::truth`]) with their own seeded noise stream (purpose
//! [`PURPOSE_NONLINEAR_NOISE`]). The noise level is chosen comparable to the linear model's:
//! `1/2(d_i^2 - d_j^2) = (d_i - d_j)(d_i + d_j)/2`, so a squared-range noise `sigma_r` corresponds
//! to a range-difference noise `sigma_d = sigma_r / dbar` with `dbar` the mean distance from the
//! sensors' centroid to the sensors (a geometry-only constant, documented in `compare.json`).
//!
//! - [`ekf`]: a centralised EKF over all sensors' range differences, `R = sigma_d^2 I` (the
//!   update in information form above [`super::DENSE_UPDATE_MAX_ROWS`] rows, [`ekf_with`]);
//! - [`run_consensus`]: the delay-aware consensus filter of eq. (12)-(13) with the gain
//!   redesigned every step as the paper describes: the tuned family's
//!   `K_i(k) = [[a I3, 0], [b I3, 0]] / lambda_max(H_i(k)^T H_i(k))` recomputed from the current
//!   Jacobian `H_i(k)` at the sensor's own prior, and the innovation `y_i - h_i(prior)`.

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::{initial_covariance, BaselineError, Kalman, UpdateForm, GQG};
use crate::math::gain::tuned;
use crate::math::seeds::{derive_seed, PURPOSE_NONLINEAR_NOISE};
use crate::math::system::System;

/// `||p - p_i||` for the position `p` of the state `x`.
fn dist(x: &Vector6<f64>, p_i: &[f64; 3]) -> f64 {
    crate::math::network::distance(&[x[0], x[1], x[2]], p_i)
}

/// `sigma_d = sigma_r / dbar` (module docs).
pub fn comparable_sigma(sys: &System) -> f64 {
    let n = sys.n() as f64;
    let c: [f64; 3] = std::array::from_fn(|a| sys.positions.iter().map(|p| p[a]).sum::<f64>() / n);
    let cx = Vector6::new(c[0], c[1], c[2], 0.0, 0.0, 0.0);
    let dbar = sys.positions.iter().map(|p| dist(&cx, p)).sum::<f64>() / n;
    sys.sigma_r / dbar.max(1e-9)
}

/// Eq. (3): `h_ij(x) = ||p - p_i|| - ||p - p_j||`.
pub fn h(x: &Vector6<f64>, p_i: &[f64; 3], p_j: &[f64; 3]) -> f64 {
    dist(x, p_i) - dist(x, p_j)
}

/// Eq. (4): the Jacobian row of `h_ij` at `x`.
pub fn H_row(x: &Vector6<f64>, p_i: &[f64; 3], p_j: &[f64; 3]) -> [f64; 6] {
    let (di, dj) = (dist(x, p_i).max(1e-9), dist(x, p_j).max(1e-9));
    let mut r = [0.0; 6];
    for a in 0..3 {
        r[a] = (x[a] - p_i[a]) / di - (x[a] - p_j[a]) / dj;
    }
    r
}

/// The nonlinear TDOA measurements of one trial, `y[k-1][i]` in neighbour order, from the
/// trial's truth (`truth[k]`, `k = 0..=steps`) and the stream `derive_seed(seed, PURPOSE_NONLINEAR_NOISE, trial)` (`seed`: the
/// run's seed).
pub fn measure(sys: &System, seed: u64, truth: &[Vector6<f64>], trial: u64, sigma_d: f64) -> Vec<Vec<Vec<f64>>> {
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, PURPOSE_NONLINEAR_NOISE, trial));
    truth[1..]
        .iter()
        .map(|x| {
            (0..sys.n())
                .map(|i| {
                    sys.graph
                        .neighbors(i)
                        .iter()
                        .map(|&j| {
                            let e: f64 = StandardNormal.sample(&mut rng);
                            h(x, &sys.positions[i], &sys.positions[j]) + sigma_d * e
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// Sensor `i`'s Jacobian `H_i(x)` (one row per neighbour).
fn H_i(sys: &System, i: usize, x: &Vector6<f64>) -> DMatrix<f64> {
    let nb = sys.graph.neighbors(i);
    DMatrix::from_fn(nb.len(), 6, |r, c| H_row(x, &sys.positions[i], &sys.positions[nb[r]])[c])
}

/// The centralised EKF on every sensor's range differences; `xhat_k`, `k = 0..=steps`. The
/// update's form: [`UpdateForm::for_rows`].
pub fn ekf(sys: &System, y: &[Vec<Vec<f64>>], sigma_d: f64) -> Result<Vec<Vector6<f64>>, BaselineError> {
    let m: usize = sys.H.iter().map(|H| H.nrows()).sum();
    ekf_with(sys, y, sigma_d, UpdateForm::for_rows(m))
}

/// [`ekf`] with the update `form` (the information form from `H(xhat)^T H(xhat)`, `O(m)` a step).
pub fn ekf_with(
    sys: &System,
    y: &[Vec<Vec<f64>>],
    sigma_d: f64,
    form: UpdateForm,
) -> Result<Vec<Vector6<f64>>, BaselineError> {
    let F = sys.F();
    let gqg = GQG(sys);
    let mut kf = Kalman { x: sys.xhat_0, P: initial_covariance(sys) };
    let mut out = Vec::with_capacity(y.len() + 1);
    out.push(kf.x);
    let m: usize = sys.H.iter().map(|H| H.nrows()).sum();
    let s2 = sigma_d * sigma_d;
    let R = (form == UpdateForm::Covariance).then(|| DMatrix::identity(m, m) * s2);
    for (k0, yk) in y.iter().enumerate() {
        kf.predict(&F, &gqg);
        let mut H = DMatrix::zeros(m, 6);
        let mut nu = DVector::zeros(m);
        let mut r = 0;
        for i in 0..sys.n() {
            for (a, &j) in sys.graph.neighbors(i).iter().enumerate() {
                H.row_mut(r).copy_from_slice(&H_row(&kf.x, &sys.positions[i], &sys.positions[j]));
                nu[r] = yk[i][a] - h(&kf.x, &sys.positions[i], &sys.positions[j]);
                r += 1;
            }
        }
        let done = match &R {
            Some(R) => kf.update(&H, R, &nu),
            None => {
                let (HtH, Htnu) = (H.tr_mul(&H), H.tr_mul(&nu));
                kf.update_white(&Matrix6::from_fn(|r, c| HtH[(r, c)]), &Vector6::from_fn(|r, _| Htnu[r]), s2)
            }
        };
        done.ok_or(BaselineError::Singular { what: "nonlinear EKF", step: k0 + 1 })?;
        if kf.x.iter().any(|v| !v.is_finite()) {
            return Err(BaselineError::NotFinite { what: "nonlinear EKF", step: k0 + 1 });
        }
        out.push(kf.x);
    }
    Ok(out)
}

/// The delay-aware consensus filter (eq. 12-13, exact compensation `F^(tau+1)`, estimates
/// stamped `<= 0` are `xhat_0`) on the nonlinear measurements, with the per-step gain of the
/// module docs. Returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_consensus(
    sys: &System,
    y: &[Vec<Vec<f64>>],
    a: f64,
    b: f64,
) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    let n = sys.n();
    let F = sys.F();
    let tmax = sys.delays.max_delay();
    let pows = crate::math::model::transition_powers(&F, tmax + 1);
    let mut out: Vec<Vec<Vector6<f64>>> = Vec::with_capacity(y.len() + 1);
    out.push(vec![sys.xhat_0; n]);
    for (k0, yk) in y.iter().enumerate() {
        let k = k0 + 1;
        let mut xs = Vec::with_capacity(n);
        for i in 0..n {
            let mut prior = F * out[k - 1][i] * sys.W[(i, i)];
            for &j in sys.graph.neighbors(i) {
                let tau = sys.delays.tau(i, j);
                let xj = if k > tau + 1 { out[k - 1 - tau][j] } else { sys.xhat_0 };
                prior += pows[tau + 1] * xj * sys.W[(i, j)];
            }
            let H = H_i(sys, i, &prior);
            let D = H.transpose() * &H;
            let K = tuned::family(&[Matrix6::from_fn(|r, c| D[(r, c)])], a, b)[0];
            let nb = sys.graph.neighbors(i);
            let nu = DVector::from_fn(nb.len(), |r, _| yk[i][r] - h(&prior, &sys.positions[i], &sys.positions[nb[r]]));
            let Htnu = H.transpose() * nu;
            let x = prior + K * Vector6::from_fn(|r, _| Htnu[r]);
            if x.iter().any(|v| !v.is_finite()) {
                return Err(BaselineError::NotFinite { what: "nonlinear consensus", step: k });
            }
            xs.push(x);
        }
        out.push(xs);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::scenario::Overrides;
    use crate::run::scenario::Scenario;
    use crate::run::simulation::TrialInputs;

    /// The Jacobian row of eq. (4) matches central differences of eq. (3).
    #[test]
    fn jacobian_matches_finite_differences() {
        let (pi, pj) = ([1.0, 2.0, 0.5], [7.0, 1.0, 3.0]);
        let x = Vector6::new(4.0, 5.0, 6.0, 0.0, 0.0, 0.0);
        let r = H_row(&x, &pi, &pj);
        for a in 0..3 {
            let mut xp = x;
            xp[a] += 1e-6;
            let mut xm = x;
            xm[a] -= 1e-6;
            let fd = (h(&xp, &pi, &pj) - h(&xm, &pi, &pj)) / 2e-6;
            assert!((fd - r[a]).abs() < 1e-7);
        }
    }

    /// The nonlinear EKF's information-form update gives the estimates of its covariance form
    /// to 1e-9 relative at every step of a 300-step trial on paper.toml (taubar 20): the same
    /// linearisation, two independent computations of its posterior.
    #[test]
    fn ekf_information_form_equals_covariance_form() {
        let ov = Overrides { steps: Some(300), delays: Some("uniform:20:3".parse().unwrap()), ..Default::default() };
        let sc = Scenario::load(None, &ov).unwrap();
        let inp = TrialInputs::generate(&sc, 0);
        let sd = comparable_sigma(&sc.system);
        let y = measure(&sc.system, sc.seed, &inp.truth, 0, sd);
        let a = ekf_with(&sc.system, &y, sd, UpdateForm::Covariance).unwrap();
        let b = ekf_with(&sc.system, &y, sd, UpdateForm::Information).unwrap();
        for (k, (xa, xb)) in a.iter().zip(&b).enumerate() {
            let r = (xa - xb).norm() / xa.norm().max(1.0);
            assert!(r < 1e-9, "step {k}: relative difference {r:e}");
        }
    }

    /// With zero noise, the measurements are exactly eq. (3) at the truth.
    #[test]
    fn noise_free_measurements_are_range_differences() {
        let sc = Scenario::load(None, &Overrides { steps: Some(5), ..Default::default() }).unwrap();
        let inp = TrialInputs::generate(&sc, 0);
        let y = measure(&sc.system, sc.seed, &inp.truth, 0, 0.0);
        let x = inp.truth[3];
        let j = sc.system.graph.neighbors(1)[0];
        assert!((y[2][1][0] - h(&x, &sc.system.positions[1], &sc.system.positions[j])).abs() < 1e-12);
    }
}
