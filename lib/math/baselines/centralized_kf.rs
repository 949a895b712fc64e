//! The centralised Kalman filter: one fusion centre receives every sensor's measurement
//! without delay, `y = [y_0; ...; y_{N-1}] = H x + nu` with `H = [H_0; ...; H_{N-1}]` (eq. 7) and,
//! for the `tdoa` noise model, `R = sigma_r^2 I`. It is the MSE lower bound of the distributed
//! filters. Its steady state solves the DARE, found by iterating the Riccati recursion to
//! convergence; the predicted MSE is `trace(P_posterior) / 6`, comparable with the per-state
//! averaged MSE of the simulator.
//!
//! For the `range` noise model (`y_ij = 1/2(r_i^2 - r_j^2)`, `r_i = d_i + n_i`) the noise is
//! correlated and state dependent; the filter uses its first-order covariance
//! `R(p) = sigma_r^2 J J^T` (`J_{ij,i} = d_i`, `J_{ij,j} = -d_j`, ranges at the prior estimate)
//! plus a small ridge, and no Riccati prediction is offered.
//!
//! The update: with `tdoa` noise above [`super::DENSE_UPDATE_MAX_ROWS`] rows, information form
//! (`P_post^-1 = P_prior^-1 + H^T H / sigma_r^2`, order 6, `H^T H` computed once; linear in the
//! rows `m = sum_i |N_i|`); otherwise the covariance (Joseph) form of [`Kalman::update`], whose
//! innovation covariance has order `m` (`O(m^3)` a step; the `range` model's `R` is not diagonal,
//! so it always takes this form). The Riccati recursion takes the same form as the filter.

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};

use super::{initial_covariance, BaselineError, Kalman, UpdateForm, GQG};
use crate::math::measurement::NoiseModel;
use crate::math::system::System;

/// The steady-state solution of the Riccati recursion.
#[derive(Debug, Clone)]
pub struct RiccatiSolution {
    pub P_prior: Matrix6<f64>,
    pub P_posterior: Matrix6<f64>,
    /// `trace(P_posterior) / 6`.
    pub mse: f64,
    pub iterations: usize,
}

/// The centralised KF of a scenario.
#[derive(Debug, Clone)]
pub struct CentralizedKf {
    F: Matrix6<f64>,
    GQG: Matrix6<f64>,
    H: DMatrix<f64>,
    /// `(sensor, neighbour)` of each row of `H`.
    rows: Vec<(usize, usize)>,
    positions: Vec<[f64; 3]>,
    sigma_r: f64,
    noise: NoiseModel,
    P0: Matrix6<f64>,
    xhat_0: Vector6<f64>,
    form: UpdateForm,
    /// `H^T H` (the information form's measurement information times `sigma_r^2`).
    HtH: Matrix6<f64>,
}

impl CentralizedKf {
    /// The filter with the form of [`UpdateForm::for_rows`] (`tdoa` noise), the covariance form
    /// for the `range` model.
    pub fn new(sys: &System) -> Self {
        let m: usize = sys.H.iter().map(|H| H.nrows()).sum();
        Self::with_form(sys, UpdateForm::for_rows(m))
    }

    /// The filter with the update `form`; the `range` model's correlated `R` always takes the
    /// covariance form.
    pub fn with_form(sys: &System, form: UpdateForm) -> Self {
        let form = match sys.noise_model {
            NoiseModel::Tdoa => form,
            NoiseModel::Range => UpdateForm::Covariance,
        };
        let rows: Vec<(usize, usize)> =
            (0..sys.n()).flat_map(|i| sys.graph.neighbors(i).iter().map(move |&j| (i, j))).collect();
        let mut H = DMatrix::zeros(rows.len(), 6);
        let mut r = 0;
        for Hi in &sys.H {
            for a in 0..Hi.nrows() {
                H.row_mut(r).copy_from(&Hi.row(a));
                r += 1;
            }
        }
        CentralizedKf {
            F: sys.F(),
            GQG: GQG(sys),
            rows,
            positions: sys.positions.clone(),
            sigma_r: sys.sigma_r,
            noise: sys.noise_model,
            P0: initial_covariance(sys),
            xhat_0: sys.xhat_0,
            form,
            HtH: Matrix6::from_fn(|r, c| H.column(r).dot(&H.column(c))),
            H,
        }
    }

    /// The measurement update's form.
    pub fn form(&self) -> UpdateForm {
        self.form
    }

    /// The measurement update of `kf` with innovation `nu`, in the filter's form; the covariance
    /// form takes `R` (or the noise covariance at `kf.x` when `None`).
    fn update(&self, kf: &mut Kalman, nu: &DVector<f64>, R: Option<&DMatrix<f64>>) -> Option<()> {
        match self.form {
            UpdateForm::Covariance => match R {
                Some(R) => kf.update(&self.H, R, nu),
                None => kf.update(&self.H, &self.R(&kf.x), nu),
            },
            UpdateForm::Information => {
                let Htnu = self.H.tr_mul(nu);
                kf.update_white(&self.HtH, &Vector6::from_fn(|r, _| Htnu[r]), self.sigma_r * self.sigma_r)
            }
        }
    }

    /// The stacked `H`.
    pub fn H(&self) -> &DMatrix<f64> {
        &self.H
    }

    fn R(&self, x: &Vector6<f64>) -> DMatrix<f64> {
        let m = self.rows.len();
        let s2 = self.sigma_r * self.sigma_r;
        match self.noise {
            NoiseModel::Tdoa => DMatrix::identity(m, m) * s2,
            NoiseModel::Range => {
                let n = self.positions.len();
                let d: Vec<f64> =
                    self.positions.iter().map(|p| crate::math::network::distance(&[x[0], x[1], x[2]], p)).collect();
                let mut J = DMatrix::zeros(m, n);
                for (r, &(i, j)) in self.rows.iter().enumerate() {
                    J[(r, i)] = d[i];
                    J[(r, j)] = -d[j];
                }
                let mut R = &J * J.transpose() * s2;
                let ridge = 1e-6 * s2 * (1.0 + R.diagonal().max());
                for a in 0..m {
                    R[(a, a)] += ridge;
                }
                R
            }
        }
    }

    /// Runs the filter over one trial's measurements `y[k-1][i]`; returns `xhat_k`, `k = 0..=steps`.
    pub fn run(&self, y: &[Vec<Vec<f64>>]) -> Result<Vec<Vector6<f64>>, BaselineError> {
        let mut kf = Kalman { x: self.xhat_0, P: self.P0 };
        let mut out = Vec::with_capacity(y.len() + 1);
        out.push(kf.x);
        for (k0, yk) in y.iter().enumerate() {
            kf.predict(&self.F, &self.GQG);
            let flat: Vec<f64> = yk.iter().flatten().copied().collect();
            let nu = DVector::from_vec(flat) - &self.H * DVector::from_column_slice(kf.x.as_slice());
            self.update(&mut kf, &nu, None).ok_or(BaselineError::Singular { what: "centralized KF", step: k0 + 1 })?;
            if kf.x.iter().any(|v| !v.is_finite()) {
                return Err(BaselineError::NotFinite { what: "centralized KF", step: k0 + 1 });
            }
            out.push(kf.x);
        }
        Ok(out)
    }

    /// The DARE's solution by iterating the Riccati recursion from `P_0` until the relative
    /// change is below `1e-13` (`tdoa` noise: `R = sigma_r^2 I`). `None` for the `range` model.
    pub fn riccati(&self) -> Option<Result<RiccatiSolution, BaselineError>> {
        if self.noise != NoiseModel::Tdoa {
            return None;
        }
        // the `tdoa` noise covariance does not depend on the state: formed once
        let R = (self.form == UpdateForm::Covariance).then(|| self.R(&self.xhat_0));
        let mut kf = Kalman { x: Vector6::zeros(), P: self.P0 };
        let nu = DVector::zeros(self.rows.len());
        let max = 1_000_000;
        for it in 1..=max {
            let before = kf.P;
            kf.predict(&self.F, &self.GQG);
            let prior = kf.P;
            if self.update(&mut kf, &nu, R.as_ref()).is_none() {
                return Some(Err(BaselineError::Singular { what: "Riccati recursion", step: it }));
            }
            if (kf.P - before).norm() <= 1e-13 * kf.P.norm() {
                return Some(Ok(RiccatiSolution {
                    P_prior: prior,
                    P_posterior: kf.P,
                    mse: kf.P.trace() / 6.0,
                    iterations: it,
                }));
            }
        }
        Some(Err(BaselineError::RiccatiNotConverged(max)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::baselines::DENSE_UPDATE_MAX_ROWS;
    use crate::run::scenario::{Overrides, Scenario};
    use crate::run::simulation::TrialInputs;

    fn paper(delays: &str, steps: u64, trials: u64) -> Scenario {
        let ov = Overrides {
            delays: Some(delays.parse().unwrap()),
            steps: Some(steps),
            trials: Some(trials),
            ..Default::default()
        };
        Scenario::load(None, &ov).unwrap()
    }

    fn geo100() -> Scenario {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("ipc_config/geo100.toml");
        Scenario::load(Some(&p), &Overrides { steps: Some(60), ..Default::default() }).unwrap()
    }

    /// `||a - b|| / ||b||` (Frobenius).
    fn rel(a: &Matrix6<f64>, b: &Matrix6<f64>) -> f64 {
        (a - b).norm() / b.norm().max(1e-300)
    }

    /// The information-form update (`P^-1 + H^T H / sigma_r^2`, order 6) gives the same
    /// estimates as the covariance (Joseph) form (`S` of order `m`) to 1e-9 relative, step by
    /// step over a 300-step trial of paper.toml (12 rows) and a 60-step trial of geo100 (870
    /// rows), and the same Riccati posterior: two independent computations of one posterior.
    #[test]
    fn information_form_equals_covariance_form() {
        for sc in [paper("uniform:20:3", 300, 1), geo100()] {
            let cov = CentralizedKf::with_form(&sc.system, UpdateForm::Covariance);
            let inf = CentralizedKf::with_form(&sc.system, UpdateForm::Information);
            let inp = TrialInputs::generate(&sc, 0);
            let (a, b) = (cov.run(&inp.y).unwrap(), inf.run(&inp.y).unwrap());
            for (k, (xa, xb)) in a.iter().zip(&b).enumerate() {
                let r = (xa - xb).norm() / xa.norm().max(1.0);
                assert!(r < 1e-9, "{}: step {k}: relative difference {r:e}", sc.name);
            }
            let (ra, rb) = (cov.riccati().unwrap().unwrap(), inf.riccati().unwrap().unwrap());
            assert!(rel(&rb.P_posterior, &ra.P_posterior) < 1e-9, "{}: Riccati posteriors differ", sc.name);
            assert!(rel(&rb.P_prior, &ra.P_prior) < 1e-9, "{}: Riccati priors differ", sc.name);
        }
    }

    /// The form follows the documented size: the covariance form (the fixtures' bits) at or
    /// below [`DENSE_UPDATE_MAX_ROWS`] rows (paper.toml: 12), the information form above
    /// (geo100: 870).
    #[test]
    fn update_form_follows_the_row_count() {
        let (p, g) = (paper("zero", 10, 1), geo100());
        assert!(CentralizedKf::new(&p.system).H().nrows() <= DENSE_UPDATE_MAX_ROWS);
        assert_eq!(CentralizedKf::new(&p.system).form(), UpdateForm::Covariance);
        assert!(CentralizedKf::new(&g.system).H().nrows() > DENSE_UPDATE_MAX_ROWS);
        assert_eq!(CentralizedKf::new(&g.system).form(), UpdateForm::Information);
    }

    /// The information form's Riccati steady state solves the DARE written in covariance form,
    /// `P = F (P - P H^T (H P H^T + R)^-1 H P) F^T + G Q G^T` (residual below 1e-9 relative, on
    /// geo100's 870 rows). (Its filter's Monte Carlo MSE against this prediction is checked in
    /// `tests/beyond_paper.rs`, `centralized_kf_matches_its_riccati_prediction`, in both forms.)
    #[test]
    fn information_form_steady_state_equals_the_riccati_prediction() {
        let g = geo100();
        let kf = CentralizedKf::with_form(&g.system, UpdateForm::Information);
        let sol = kf.riccati().unwrap().unwrap();
        let P = DMatrix::from_fn(6, 6, |r, c| sol.P_prior[(r, c)]);
        let H = kf.H();
        let s2 = g.system.sigma_r * g.system.sigma_r;
        let S = H * &P * H.transpose() + DMatrix::identity(H.nrows(), H.nrows()) * s2;
        let post = &P - &P * H.transpose() * S.cholesky().unwrap().inverse() * H * &P;
        let post = Matrix6::from_fn(|r, c| post[(r, c)]);
        let next = kf.F * post * kf.F.transpose() + kf.GQG;
        assert!(rel(&next, &sol.P_prior) < 1e-9, "DARE residual {:e}", rel(&next, &sol.P_prior));
        assert!(rel(&post, &sol.P_posterior) < 1e-9);
    }
}
