//! The predicted MSE and its gradients for large networks, by input columns.
//!
//! `J = sum_t ||Psi(t)||_F^2 / (6N)` is a sum over the input columns of the impulse response,
//! and each column's forward and adjoint passes are independent, so the exact gradient of
//! [`MsePredictor::mse_and_gradients_matrix`] is the sum of those of predictors that each carry
//! a subset of the columns ([`MsePredictor::column_batches`]): the memory of the stored impulse
//! response is that of one batch, and the batches run in parallel.
//!
//! The measurement noise enters only through `sigma_r^2 K_i H_i^T H_i K_i^T = sigma_r^2 K_i D_i
//! K_i^T`, so [`MsePredictor::reduced`] replaces `H_i` (one row per TDOA pair) by the whitened
//! factor `Lambda^(1/2) U^T` of `D_i = U Lambda U^T` (`rank(D_i) <= 3` rows): the same `D_i`, the
//! same MSE and the same gradients with respect to `K_i` and `W_ij`, with `3 + 3N` columns
//! instead of `3 + 2|E|` (the factoring of [`MsePredictor::predict_factored`], which depends on
//! `K`; this one does not).
#![allow(non_snake_case)]

use nalgebra::{DMatrix, Matrix6, SymmetricEigen};
use rayon::prelude::*;

use super::{MatrixGradients, MsePredictor, PredictionError};
use crate::math::system::MatrixWeights;

impl MsePredictor {
    /// The same error system with each `H_i` replaced by the whitened factor of `D_i` (module
    /// docs): equal MSE and gradients, fewer input columns.
    pub fn reduced(&self) -> Self {
        let mut p = self.clone();
        p.H = self
            .D
            .iter()
            .map(|D| {
                let e = SymmetricEigen::new((D + D.transpose()) * 0.5);
                let scale = e.eigenvalues.amax().max(f64::MIN_POSITIVE);
                let keep: Vec<usize> = (0..6).filter(|&k| e.eigenvalues[k] > 1e-12 * scale).collect();
                DMatrix::from_fn(keep.len(), 6, |r, c| e.eigenvalues[keep[r]].sqrt() * e.eigenvectors[(c, keep[r])])
            })
            .collect();
        p.renumber();
        p
    }

    /// Recomputes the measurement columns' offsets from `H`.
    fn renumber(&mut self) {
        let mut m = 3;
        for (off, H) in self.nu_off.iter_mut().zip(&self.H) {
            *off = m;
            m += H.nrows();
        }
        self.m = m;
    }

    /// Predictors carrying disjoint subsets of the input columns whose MSEs (over a fixed
    /// horizon) and gradients sum to this one's: the first the process noise and the
    /// measurements of the first `sensors_per_batch` sensors, each further one the measurements
    /// of the next sensors (its process-noise columns are zero, `sigma_q = 0`).
    pub fn column_batches(&self, sensors_per_batch: usize) -> Vec<Self> {
        let per = sensors_per_batch.max(1);
        (0..self.n.div_ceil(per))
            .map(|b| {
                let mut p = self.clone();
                let own = b * per..((b + 1) * per).min(self.n);
                for (i, H) in p.H.iter_mut().enumerate() {
                    if !own.contains(&i) {
                        *H = DMatrix::zeros(0, 6);
                    }
                }
                if b > 0 {
                    p.sigma_q = 0.0;
                }
                p.renumber();
                p
            })
            .collect()
    }

    /// Number of input columns (3 process-noise components and every measurement row).
    pub fn columns(&self) -> usize {
        self.m
    }

    /// Bytes of the impulse response a gradient over `horizon` steps stores.
    pub fn gradient_store_bytes(&self, horizon: usize) -> usize {
        horizon * self.n * 6 * self.m * std::mem::size_of::<f64>()
    }

    /// [`MsePredictor::mse_and_gradients_matrix`] summed over column batches (module docs) so
    /// that each batch stores at most about `max_store_bytes` (a batch holds at least one
    /// sensor), the batches in parallel: the same `J` and gradients up to rounding.
    pub fn mse_and_gradients_matrix_batched(
        &self,
        K: &[Matrix6<f64>],
        W: &MatrixWeights,
        horizon: usize,
        max_store_bytes: usize,
    ) -> Result<MatrixGradients, PredictionError> {
        let column_bytes = self.gradient_store_bytes(horizon) as f64 / self.m as f64;
        let columns_per_sensor = ((self.m - 3) as f64 / self.n as f64).max(1.0);
        let per = ((max_store_bytes as f64 / (column_bytes * columns_per_sensor)) as usize).clamp(1, self.n);
        let batches = self.column_batches(per);
        let parts: Vec<Result<MatrixGradients, PredictionError>> =
            batches.par_iter().map(|p| p.mse_and_gradients_matrix(K, W, horizon)).collect();
        let mut it = parts.into_iter();
        let (mut J, mut gK, mut gW) = it.next().expect("at least one batch")?;
        for part in it {
            let (j, k, w) = part?;
            J += j;
            for (a, b) in gK.iter_mut().zip(&k) {
                *a += b;
            }
            for (ra, rb) in gW.iter_mut().zip(&w) {
                for (a, b) in ra.iter_mut().zip(rb) {
                    *a += b;
                }
            }
        }
        Ok((J, gK, gW))
    }
}

#[cfg(test)]
mod tests {
    use crate::math::prediction::MsePredictor;
    use crate::run::scenario::{Overrides, Scenario};

    /// The reduced predictor (whitened factor of `D_i`) and the column batches give the MSE over
    /// a fixed horizon and every gradient block of the full predictor (one column per TDOA
    /// pair, one store) to rounding, on geo64 (64 sensors, taubar 20) with matrix weights
    /// that are not multiples of the identity.
    #[test]
    fn reduced_and_batched_gradients_equal_the_full_ones() {
        let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("ipc_config/geo64.toml");
        let sc = Scenario::load(Some(&file), &Overrides::default()).unwrap();
        let sys = &sc.system;
        let p = MsePredictor::new(sys).unwrap();
        // the information weights of a delayed covariance intersection: full 6 x 6 blocks
        let c = crate::math::gain::information::Confidence { kappa: 1.0, gamma: 2.0 };
        let fp = crate::math::gain::information::fixed_point(sys, &sys.delays, c, 1e-10, 20_000).unwrap();
        let (K, W) = (fp.K, fp.W);
        let h = 60;
        let (J, gK, gW) = p.mse_and_gradients_matrix(&K, &W, h).unwrap();
        let r = p.reduced();
        assert!(r.columns() < p.columns(), "{} columns reduced to {}", p.columns(), r.columns());
        for (what, (Jr, gKr, gWr)) in [
            ("reduced", r.mse_and_gradients_matrix(&K, &W, h).unwrap()),
            ("reduced, batches of 1 sensor", r.mse_and_gradients_matrix_batched(&K, &W, h, 1).unwrap()),
            ("full, batches of 1 sensor", p.mse_and_gradients_matrix_batched(&K, &W, h, 1).unwrap()),
        ] {
            assert!((Jr - J).abs() <= 1e-12 * J, "{what}: J {Jr} against {J}");
            let gscale = gK.iter().map(|g| g.amax()).fold(0.0, f64::max);
            for (a, b) in gK.iter().zip(&gKr) {
                assert!((a - b).amax() <= 1e-9 * gscale, "{what}: dJ/dK differs by {}", (a - b).amax());
            }
            let wscale = gW.iter().flatten().map(|g| g.amax()).fold(0.0, f64::max);
            for (a, b) in gW.iter().flatten().zip(gWr.iter().flatten()) {
                assert!((a - b).amax() <= 1e-9 * wscale, "{what}: dJ/dW differs by {}", (a - b).amax());
            }
        }
    }
}
