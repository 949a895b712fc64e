//! Target motion models (paper eq. 1-2).
//!
//! `x_{k+1} = F x_k + G q_k` with `q_k ~ N(0, Q)`. The state is
//! `x = (px, py, pz, vx, vy, vz)`. Models sit behind [`MotionModel`] so that NCA or Singer
//! models (paper footnote 1) can be added without touching the filter.

use nalgebra::{Matrix3, Matrix6, Matrix6x3, Vector3, Vector6};

/// State dimension `n` of the target model.
pub const STATE_DIM: usize = 6;

/// `F^p` by repeated multiplication (`F^0 = I`), the one place the delay compensation
/// `F^(tau+1)` of eq. (12) is formed.
pub fn mat_pow(F: &Matrix6<f64>, p: usize) -> Matrix6<f64> {
    let mut M = Matrix6::identity();
    for _ in 0..p {
        M = F * M;
    }
    M
}

/// `[F^0, F^1, ..., F^max]`, each entry equal to [`mat_pow`] bit for bit.
pub fn transition_powers(F: &Matrix6<f64>, max: usize) -> Vec<Matrix6<f64>> {
    let mut pows = vec![Matrix6::identity(); max + 1];
    for p in 1..=max {
        pows[p] = F * pows[p - 1];
    }
    pows
}

/// A linear Gaussian motion model `x_{k+1} = F x_k + G q_k`, `q_k ~ N(0, Q)` (eq. 1).
pub trait MotionModel {
    /// Transition matrix `F` (eq. 2).
    fn F(&self) -> Matrix6<f64>;
    /// Noise input matrix `G` (eq. 2).
    fn G(&self) -> Matrix6x3<f64>;
    /// Process noise covariance `Q`.
    fn Q(&self) -> Matrix3<f64>;

    /// `F^r` by repeated multiplication (`F^0 = I`); used for the delay compensation `F^(tau+1)`
    /// of eq. (12).
    fn F_pow(&self, r: usize) -> Matrix6<f64> {
        mat_pow(&self.F(), r)
    }

    /// One step of eq. (1): `F x + G q`.
    fn propagate(&self, x: &Vector6<f64>, q: &Vector3<f64>) -> Vector6<f64> {
        self.F() * x + self.G() * q
    }
}

/// Nearly-constant-velocity model (eq. 2) with `Q = sigma_q^2 I3`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ncv {
    /// Sampling period `T` in seconds.
    pub T: f64,
    /// Standard deviation of each acceleration component of `q_k`.
    pub sigma_q: f64,
}

impl MotionModel for Ncv {
    fn F(&self) -> Matrix6<f64> {
        let mut F = Matrix6::identity();
        for a in 0..3 {
            F[(a, a + 3)] = self.T;
        }
        F
    }

    fn G(&self) -> Matrix6x3<f64> {
        let mut G = Matrix6x3::zeros();
        for a in 0..3 {
            G[(a, a)] = self.T * self.T / 2.0;
            G[(a + 3, a)] = self.T;
        }
        G
    }

    fn Q(&self) -> Matrix3<f64> {
        Matrix3::identity() * (self.sigma_q * self.sigma_q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// F^r of the NCV model has the closed form [[I, rT I], [0, I]].
    #[test]
    fn ncv_power_matches_closed_form() {
        let m = Ncv { T: 0.1, sigma_q: 0.1 };
        for r in [0usize, 1, 2, 7, 21] {
            let P = m.F_pow(r);
            let mut C = Matrix6::identity();
            for a in 0..3 {
                C[(a, a + 3)] = r as f64 * 0.1;
            }
            assert!((P - C).abs().max() < 1e-12, "r = {r}");
        }
    }

    /// G q integrates a constant acceleration exactly over one period: dp = T^2/2 a, dv = T a.
    #[test]
    fn ncv_noise_input_is_constant_acceleration() {
        let m = Ncv { T: 0.5, sigma_q: 1.0 };
        let x = Vector6::new(1.0, 2.0, 3.0, 0.5, -0.5, 0.0);
        let a = Vector3::new(2.0, 0.0, -4.0);
        let y = m.propagate(&x, &a);
        assert!((y[0] - (1.0 + 0.25 + 0.25)).abs() < 1e-12);
        assert!((y[2] - (3.0 - 0.5)).abs() < 1e-12);
        assert!((y[3] - 1.5).abs() < 1e-12);
        assert!((y[5] + 2.0).abs() < 1e-12);
    }
}
