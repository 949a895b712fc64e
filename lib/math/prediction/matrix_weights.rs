//! The predicted MSE with matrix consensus weights: each link carries a
//! `6 x 6` weight `W_ij` instead of `w_ij I`, rows summing to the identity, `sum_j W_ij = I`.
//!
//! With `prior_i(k) = W_ii F xhat_i(k-1) + sum_j W_ij F^(tau_ij+1) xhat_j(k-1-tau_ij)` the
//! error recursion of the module docs of [`crate::math::prediction`] keeps its form (the row sum
//! `I` removes `x_k` exactly as `sum_j w_ij = 1` does):
//!
//! ```text
//! e_i(k) = (I - K_i D_i) [ sum_j W_ij F^(tau_ij+1) e_j(k-1-tau_ij) + sum_s M_i(s) q_{k-1-s} ] - K_i H_i^T nu_i(k)
//! M_i(s) = W_ii G [s = 0] + sum_{j : tau_ij >= s} W_ij F^s G
//! ```
//!
//! so the same impulse response evaluates it, with `A_ij = (I - K_i D_i) W_ij F^(tau_ij+1)`.
//! [`MsePredictor::mse_and_gradients_matrix`] gives `dJ/dK_i` and `dJ/dW_ij` (every block a free
//! variable; the row constraint is the caller's) by the reverse pass through the recursion:
//!
//! ```text
//! dJ/dW_ij = (I - K_i D_i)^T [ dJ/dA_ij (F^(tau_ij+1))^T + sigma_q sum_{s <= tau_ij} dJ/dBq_i(s) (F^s G)^T ]
//! dJ/dK_i  = -[ sum_j dJ/dA_ij (W_ij F^(tau_ij+1))^T + sigma_q sum_s dJ/dBq_i(s) M_i(s)^T ] D_i - sigma_r dJ/dBnu_i H_i
//! ```
#![allow(non_snake_case)]

use nalgebra::{Matrix6, Matrix6x3};

use super::{Compiled, MsePredictor, Prediction, PredictionError};

use crate::math::system::MatrixWeights;

/// `(J, dJ/dK_i, dJ/dW_ij)` of [`MsePredictor::mse_and_gradients_matrix`].
pub type MatrixGradients = (f64, Vec<Matrix6<f64>>, MatrixWeights);

impl MsePredictor {
    /// Sensor `i`'s incoming links `(j, tau_ij)`, itself first with `tau = 0`.
    pub fn links_of(&self, i: usize) -> Vec<(usize, usize)> {
        self.links[i].iter().map(|l| (l.j, l.tau)).collect()
    }

    /// The predictor's scalar weights as matrix weights `w_ij I`.
    pub fn scalar_weights_as_matrices(&self) -> MatrixWeights {
        self.links.iter().map(|l| l.iter().map(|x| Matrix6::identity() * x.w).collect()).collect()
    }

    /// `M_i(s)` of the module docs for matrix weights.
    fn m_matrix(&self, i: usize, W: &[Matrix6<f64>], s: usize) -> Matrix6x3<f64> {
        let mut acc = Matrix6x3::zeros();
        for (idx, (x, Wl)) in self.links[i].iter().zip(W).enumerate() {
            if (idx == 0 && s == 0) || (idx > 0 && x.tau >= s) {
                acc += Wl * self.pows[s] * self.G;
            }
        }
        acc
    }

    pub(super) fn compile_matrix(&self, K: &[Matrix6<f64>], W: &MatrixWeights) -> Result<Compiled, PredictionError> {
        if K.len() != self.n || W.len() != self.n {
            return Err(PredictionError::Shape { expected: self.n, got: K.len().min(W.len()) });
        }
        let mut c = self.compile(K)?;
        for i in 0..self.n {
            if W[i].len() != self.links[i].len() {
                return Err(PredictionError::Shape { expected: self.links[i].len(), got: W[i].len() });
            }
            let IKD = Matrix6::identity() - K[i] * self.D[i];
            c.A[i] = self.links[i].iter().zip(&W[i]).map(|(l, Wl)| IKD * Wl * self.pows[l.tau + 1]).collect();
            c.Bq[i] = (0..self.Mq[i].len()).map(|s| IKD * self.m_matrix(i, &W[i], s) * self.sigma_q).collect();
        }
        Ok(c)
    }

    /// The steady-state prediction with matrix weights (truncated as [`MsePredictor::predict`]).
    pub fn predict_matrix(&self, K: &[Matrix6<f64>], W: &MatrixWeights) -> Result<Prediction, PredictionError> {
        let c = self.compile_matrix(K, W)?;
        let (mse, horizon) = self.forward(&c, None)?;
        Ok(Prediction { mse, horizon })
    }

    /// The MSE over exactly `horizon` steps with matrix weights.
    pub fn mse_with_horizon_matrix(
        &self,
        K: &[Matrix6<f64>],
        W: &MatrixWeights,
        horizon: usize,
    ) -> Result<f64, PredictionError> {
        let c = self.compile_matrix(K, W)?;
        Ok(self.forward(&c, Some(horizon))?.0)
    }

    /// The MSE over `horizon` steps with its gradients with respect to every `K_i` and every
    /// `W_ij` (module docs), each weight block a free variable.
    pub fn mse_and_gradients_matrix(
        &self,
        K: &[Matrix6<f64>],
        W: &MatrixWeights,
        horizon: usize,
    ) -> Result<MatrixGradients, PredictionError> {
        let c = self.compile_matrix(K, W)?;
        let mut psi = Vec::new();
        let (J, T) = self.forward_store(&c, Some(horizon), Some(&mut psi))?;
        let n = self.n;
        // the reverse pass of MsePredictor::backward, keeping dJ/dA, dJ/dBq and the dJ/dBnu part
        // of dJ/dK
        let mut gBq: Vec<Vec<Matrix6x3<f64>>> = self.Mq.iter().map(|m| vec![Matrix6x3::zeros(); m.len()]).collect();
        let (gA, mut gK) = self.reverse_sweep(&c, &psi, T, &mut Vec::new(), |i, t, gB, _| gBq[i][t] += gB);
        let mut gW: MatrixWeights = Vec::with_capacity(n);
        for i in 0..n {
            let IKD = Matrix6::identity() - K[i] * self.D[i];
            let mut gIKD = Matrix6::zeros();
            let mut row = Vec::with_capacity(self.links[i].len());
            for (idx, ((l, Wl), g)) in self.links[i].iter().zip(&W[i]).zip(&gA[i]).enumerate() {
                let P = self.pows[l.tau + 1];
                gIKD += g * (Wl * P).transpose();
                let mut gw = g * P.transpose();
                for (s, gb) in gBq[i].iter().enumerate() {
                    if (idx == 0 && s == 0) || (idx > 0 && l.tau >= s) {
                        gw += gb * (self.pows[s] * self.G).transpose() * self.sigma_q;
                    }
                }
                row.push(IKD.transpose() * gw);
            }
            for (s, gb) in gBq[i].iter().enumerate() {
                gIKD += gb * self.m_matrix(i, &W[i], s).transpose() * self.sigma_q;
            }
            gK[i] -= gIKD * self.D[i];
            gW.push(row);
        }
        Ok((J, gK, gW))
    }

    /// The homogeneous part of the matrix-weight error recursion as the block-sparse step
    /// operator of [`crate::math::analysis::scalable`] (only the links' `6 x 6` blocks), for
    /// the sparse radius of a large network.
    pub fn step_operator_matrix(
        &self,
        K: &[Matrix6<f64>],
        W: &MatrixWeights,
    ) -> Result<crate::math::analysis::scalable::StepOperator, PredictionError> {
        let c = self.compile_matrix(K, W)?;
        let rows = self
            .links
            .iter()
            .zip(c.A)
            .map(|(l, A)| l.iter().zip(A).map(|(x, Al)| (x.j, x.tau, Al)).collect())
            .collect();
        Ok(crate::math::analysis::scalable::StepOperator::from_blocks(rows))
    }

    /// The dense homogeneous part of the matrix-weight error recursion on its minimal
    /// realisation (sensor `j` keeps `e_j(k-1-s)`, `s = 0..=max_i tau_ij`), for a dense radius.
    pub fn augmented_matrix_weights(
        &self,
        K: &[Matrix6<f64>],
        W: &MatrixWeights,
    ) -> Result<nalgebra::DMatrix<f64>, PredictionError> {
        let c = self.compile_matrix(K, W)?;
        let n = self.n;
        let mut hist = vec![0usize; n];
        for l in self.links.iter().flatten() {
            hist[l.j] = hist[l.j].max(l.tau);
        }
        let mut off = vec![0usize; n + 1];
        for j in 0..n {
            off[j + 1] = off[j] + hist[j] + 1;
        }
        let dim = 6 * off[n];
        let mut A = nalgebra::DMatrix::zeros(dim, dim);
        for i in 0..n {
            for (l, Al) in self.links[i].iter().zip(&c.A[i]) {
                let mut v = A.view_mut((6 * off[i], 6 * (off[l.j] + l.tau)), (6, 6));
                v += Al;
            }
            for s in 1..=hist[i] {
                A.view_mut((6 * (off[i] + s), 6 * (off[i] + s - 1)), (6, 6)).fill_with_identity();
            }
        }
        Ok(A)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::gain::tuned;
    use crate::run::scenario::{Overrides, Scenario};

    fn paper(delays: &str) -> Scenario {
        Scenario::load(None, &Overrides { delays: Some(delays.parse().unwrap()), ..Default::default() }).unwrap()
    }

    /// Matrix weights `w_ij I` give the scalar prediction, and their dense homogeneous loop has
    /// the scalar loop's augmented radius.
    #[test]
    fn scalar_matrix_weights_reproduce_the_scalar_prediction() {
        let sc = paper("uniform:4:5");
        let K = tuned::family(&sc.system.Dbar, 0.3, 0.2);
        let p = MsePredictor::new(&sc.system).unwrap();
        let W = p.scalar_weights_as_matrices();
        let a = p.predict(&K).unwrap();
        let b = p.predict_matrix(&K, &W).unwrap();
        assert_eq!(a.horizon, b.horizon);
        assert!((a.mse / b.mse - 1.0).abs() < 1e-12, "{} vs {}", a.mse, b.mse);
        let cl = crate::math::analysis::ClosedLoop::new(
            sc.system.W.clone(),
            sc.system.F(),
            sc.system.Dbar.clone(),
            K.clone(),
        )
        .unwrap();
        let dense = crate::math::linalg::spectral_radius(&p.augmented_matrix_weights(&K, &W).unwrap()).unwrap();
        let r = cl.rho_augmented(&sc.system.delays).unwrap();
        assert!((dense - r).abs() < 1e-10, "{dense} vs {r}");
        // and the scalar gradients are the matrix ones contracted with I
        let h = a.horizon;
        let (_, gK, gWs) = p.mse_and_gradients(&K, h).unwrap();
        let (_, gKm, gWm) = p.mse_and_gradients_matrix(&K, &W, h).unwrap();
        for i in 0..sc.n() {
            assert!((gK[i] - gKm[i]).abs().max() <= 1e-9 * gK[i].abs().max(), "gK {i}");
            for (l, (j, _)) in p.links_of(i).into_iter().enumerate() {
                let tr = gWm[i][l].trace();
                assert!(
                    (tr - gWs[(i, j)]).abs() <= 1e-9 * gWs[(i, j)].abs().max(1e-12),
                    "w{i}{j}: {tr} vs {}",
                    gWs[(i, j)]
                );
            }
        }
    }

    /// The matrix-weight gradient matches central finite differences at a non-scalar point.
    #[test]
    fn matrix_weight_gradient_matches_finite_differences() {
        let sc = paper("uniform:3:9");
        let K = tuned::family(&sc.system.Dbar, 0.3, 0.2);
        let p = MsePredictor::new(&sc.system).unwrap();
        let mut W = p.scalar_weights_as_matrices();
        for (i, row) in W.iter_mut().enumerate() {
            for (l, Wl) in row.iter_mut().enumerate() {
                Wl[(0, 3)] += 0.01 * (i + l) as f64;
                Wl[(4, 1)] -= 0.02 * l as f64;
            }
        }
        let h = p.predict_matrix(&K, &W).unwrap().horizon;
        let (j0, gK, gW) = p.mse_and_gradients_matrix(&K, &W, h).unwrap();
        assert!((j0 / p.mse_with_horizon_matrix(&K, &W, h).unwrap() - 1.0).abs() < 1e-12);
        for (i, l, r, c) in [(0, 0, 0, 0), (0, 1, 0, 3), (2, 2, 4, 1), (5, 1, 3, 3), (3, 0, 2, 5)] {
            let eps = 1e-6;
            let f = |d: f64| {
                let mut Wp = W.clone();
                Wp[i][l][(r, c)] += d;
                p.mse_with_horizon_matrix(&K, &Wp, h).unwrap()
            };
            let fd = (f(eps) - f(-eps)) / (2.0 * eps);
            let g = gW[i][l][(r, c)];
            assert!((fd - g).abs() <= 1e-5 * fd.abs().max(j0), "W{i},{l}[{r},{c}]: fd {fd} vs {g}");
        }
        for (i, r, c) in [(1, 0, 0), (4, 5, 2)] {
            let eps = 1e-6 / crate::math::prediction::geometry_scale(&sc.system.Dbar[i]);
            let f = |d: f64| {
                let mut Kp = K.clone();
                Kp[i][(r, c)] += d;
                p.mse_with_horizon_matrix(&Kp, &W, h).unwrap()
            };
            let fd = (f(eps) - f(-eps)) / (2.0 * eps);
            assert!(
                (fd - gK[i][(r, c)]).abs() <= 1e-5 * fd.abs().max(1e-3 * j0 / eps * 1e-6),
                "K{i}[{r},{c}]: fd {fd} vs {}",
                gK[i][(r, c)]
            );
        }
    }
}
