//! Baselines for the delay-aware consensus filter, each run on the same recorded truth
//! and measurements ([`crate::run::simulation::TrialInputs`]) as the distributed filter:
//!
//! - [`centralized_kf`]: one fusion centre with every sensor's measurements and no delay, the
//!   MSE lower bound, with its steady-state Riccati prediction;
//! - [`flooding`]: raw time-stamped measurements relayed hop by hop and a delayed-measurement
//!   KF at every sensor, which reaches the information limit ([`crate::math::info_limit`]);
//! - [`local`]: every sensor alone with its own `H_i` (a local Kalman filter, no consensus): with
//!   two neighbours `H_i` has position rank 2, so one position direction is unobservable and the
//!   local error grows without bound;
//! - [`nonlinear_tdoa`]: the range-difference TDOA of the paper's eq. (3)-(4) (Ennasr & Tan),
//!   linearised at the estimate each step: an EKF at a fusion centre, and the consensus filter
//!   with the gain re-normalised to the current `H_i(k)`.
//!
//! - [`peers`]: the distributed filters of the literature (the Kalman-consensus filter, the
//!   information-weighted consensus filter, hybrid consensus on measurements and information)
//!   with the project's delays and their compensation.
//!
//! The naive delay handling is the consensus filter itself with
//! [`crate::math::filter::DelayCompensation::Naive`].

pub mod centralized_kf;
pub mod flooding;
pub mod local;
pub mod nonlinear_tdoa;
pub mod peers;

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};
use thiserror::Error;

use crate::math::system::System;

#[derive(Debug, Error, PartialEq)]
pub enum BaselineError {
    #[error("the Riccati recursion did not converge within {0} iterations")]
    RiccatiNotConverged(usize),
    #[error("{what}: innovation covariance is singular at step {step}")]
    Singular { what: &'static str, step: usize },
    #[error("{what}: non-finite estimate at step {step}")]
    NotFinite { what: &'static str, step: usize },
}

/// The prior covariance `P_0` every Kalman baseline starts from: position standard deviation
/// half the largest extent of the sensors' bounding box (the target is somewhere among the
/// sensors; the scenario's `xhat_0` is their centroid), velocity standard deviation 1 m/s. It uses
/// only what a sensor network knows, never the truth.
pub fn initial_covariance(sys: &System) -> Matrix6<f64> {
    let ext = (0..3)
        .map(|a| {
            let lo = sys.positions.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min);
            let hi = sys.positions.iter().map(|p| p[a]).fold(f64::NEG_INFINITY, f64::max);
            hi - lo
        })
        .fold(0.0, f64::max);
    let sp = (0.5 * ext).max(1.0);
    Matrix6::from_diagonal(&Vector6::new(sp * sp, sp * sp, sp * sp, 1.0, 1.0, 1.0))
}

/// A Kalman filter state: estimate and covariance.
#[derive(Debug, Clone)]
pub struct Kalman {
    pub x: Vector6<f64>,
    pub P: Matrix6<f64>,
}

impl Kalman {
    /// Time update `x <- F x`, `P <- F P F^T + G Q G^T` (eq. 1).
    pub fn predict(&mut self, F: &Matrix6<f64>, GQG: &Matrix6<f64>) {
        self.x = F * self.x;
        self.P = F * self.P * F.transpose() + GQG;
    }

    /// Measurement update with innovation `nu`, Jacobian `H` and noise covariance `R`
    /// (Joseph form, so `P` stays symmetric positive semi-definite).
    pub fn update(&mut self, H: &DMatrix<f64>, R: &DMatrix<f64>, nu: &DVector<f64>) -> Option<()> {
        let P = DMatrix::from_fn(6, 6, |r, c| self.P[(r, c)]);
        let S = H * &P * H.transpose() + R;
        let Sinv = S.cholesky()?.inverse();
        let K = &P * H.transpose() * Sinv;
        let dx = &K * nu;
        let IKH = DMatrix::identity(6, 6) - &K * H;
        let Pn = &IKH * &P * IKH.transpose() + &K * R * K.transpose();
        self.x += Vector6::from_fn(|r, _| dx[r]);
        self.P = Matrix6::from_fn(|r, c| 0.5 * (Pn[(r, c)] + Pn[(c, r)]));
        Some(())
    }

    /// Measurement update for white noise `R = s2 I` in information form, from `HtH = H^T H`
    /// and `Htnu = H^T nu`: `P_post = (P^-1 + H^T H / s2)^-1`, `x <- x + P_post H^T nu / s2`.
    /// Order 6 whatever the number `m` of measurement rows (the caller's `H^T H`, `H^T nu` are
    /// `O(m)`), where [`Kalman::update`] factors an `m x m` matrix. The same posterior in exact
    /// arithmetic; other rounding.
    pub fn update_white(&mut self, HtH: &Matrix6<f64>, Htnu: &Vector6<f64>, s2: f64) -> Option<()> {
        let Pinv = sym(&self.P).cholesky()?.inverse();
        let post = sym(&(Pinv + HtH / s2)).cholesky()?.inverse();
        self.P = sym(&post);
        self.x += self.P * Htnu / s2;
        Some(())
    }
}

/// `(A + A^T) / 2`.
fn sym(A: &Matrix6<f64>) -> Matrix6<f64> {
    (A + A.transpose()) * 0.5
}

/// Measurement rows above which the Kalman baselines with white noise (`R = s2 I`: the
/// centralized KF with `tdoa` noise, the nonlinear EKF) update in information form
/// ([`Kalman::update_white`], linear in the rows) instead of the covariance form
/// ([`Kalman::update`], a Cholesky factor of order `m`, `O(m^3)` a step). At or below it the
/// covariance form keeps the bits of the small networks' fixtures (paper.toml: 12 rows;
/// ring20: 80). geo100 has 870 rows, geo1000 about 14 000.
pub const DENSE_UPDATE_MAX_ROWS: usize = 100;

/// How a Kalman baseline does its measurement update.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpdateForm {
    /// [`Kalman::update`]: `S = H P H^T + R` of order `m` (any `R`).
    Covariance,
    /// [`Kalman::update_white`]: order 6 (`R = s2 I` only).
    Information,
}

impl UpdateForm {
    /// The form for `rows` measurement rows of white noise ([`DENSE_UPDATE_MAX_ROWS`]).
    pub fn for_rows(rows: usize) -> Self {
        match rows > DENSE_UPDATE_MAX_ROWS {
            true => UpdateForm::Information,
            false => UpdateForm::Covariance,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            UpdateForm::Covariance => "covariance form",
            UpdateForm::Information => "information form",
        }
    }
}

/// `G Q G^T` of the scenario's motion model.
pub fn GQG(sys: &System) -> Matrix6<f64> {
    use crate::math::model::MotionModel;
    let m = sys.model;
    m.G() * m.Q() * m.G().transpose()
}

/// Squared error over the 6 states, averaged, per step, for a single estimate per step.
pub fn mse_single(truth: &[Vector6<f64>], xhat: &[Vector6<f64>]) -> Vec<f64> {
    truth.iter().zip(xhat).map(|(x, e)| (x - e).norm_squared() / 6.0).collect()
}
