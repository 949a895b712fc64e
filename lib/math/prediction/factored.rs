//! The predicted steady-state MSE for large networks: the impulse response of
//! [`MsePredictor`] on a factored noise input, in column batches that stay in cache.
//!
//! The MSE is `sum_t ||Psi(t)||_F^2 / (6N)` with `Psi(t) = C A^t B Cov(w)^(1/2)` (module docs of
//! [`crate::math::prediction`]), so it depends on the input only through `B Cov(w) B^T`. Sensor `i`'s
//! measurement noise enters as `-sigma_r K_i H_i^T nu_i(k)`, `nu_i ~ N(0, I_{m_i})`, with one
//! column per TDOA pair (`m_i` = the sensor's degree, `3 + 2|E|` columns in all); its covariance
//! `sigma_r^2 K_i H_i^T H_i K_i^T = sigma_r^2 K_i D_i K_i^T` has the same effect with the
//! `rank(D_i) <= 3` columns `-sigma_r K_i sqrt(lambda_r) v_r` of the eigen-decomposition
//! `D_i = sum_r lambda_r v_r v_r^T` (eigenvalues below `1e-13 lambda_max` dropped). The process
//! noise keeps its 3 columns `sigma_q (I - K_i D_i) M_i(s)`. That is at most `3 + 3N` columns instead of
//! `3 + 2|E|` (295 instead of 873 on geo100); a sensor with fewer pairs than `rank(D_i)` keeps
//! its `m_i` columns.
//!
//! Each column's impulse response is independent, so the columns are run in batches of
//! [`FactoredOptions::batch`] (the ring of the last `taumax + 2` steps of a batch is
//! `(taumax + 2) N 6 b` numbers: a few MB, in cache), in parallel (rayon), and summed in batch
//! order (the result does not depend on the number of threads). Within a step the recursion of
//! eq. (12)-(13),
//!
//! ```text
//! Psi_i(t) = (I - K_i D_i) sum_j w_ij F^(tau_ij+1) Psi_j(t-1-tau_ij) + inputs_i(t),
//! ```
//!
//! uses `F^p = I + p (F - I)` when `(F - I)^2 = 0` (the constant-velocity `F` of eq. 2): the
//! links only accumulate `S0 = sum_j w_ij Psi_j` and `S1 = sum_j w_ij (tau_ij+1) Psi_j` (two
//! vector updates each) and the sensor applies `(I - K_i D_i)(S0 + (F - I) S1)` once; any other
//! `F` takes the general `6 x 6` product per link.
//!
//! Accuracy: a batch stops when the geometric estimate of its remaining tail, `c r / (1 - r)`
//! from the ratio `r` of the last two block sums `c`, is at most [`FactoredOptions::tol`] of
//! its sum (the rule of [`MsePredictor::predict`]); the reported MSE then underestimates the
//! infinite sum by about `tol` relative (the summed estimates are reported as
//! [`FactoredPrediction::tail_estimate`]). Tested against the dense Lyapunov fixed point and
//! against [`MsePredictor::predict`] at 1e-9.

use nalgebra::{Matrix6, SymmetricEigen, Vector6};
use rayon::prelude::*;

use super::{acc_mul, Compiled, MsePredictor, Prediction, PredictionError};
use crate::math::system::MatrixWeights;

/// Settings of [`MsePredictor::predict_factored`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FactoredOptions {
    /// Relative tolerance of each batch's estimated tail.
    pub tol: f64,
    /// Input columns per batch.
    pub batch: usize,
    /// Give up after this many steps.
    pub max_steps: usize,
    /// Keep the measurement-noise columns of every `sensor_stride`-th sensor only (`1`: all),
    /// each scaled by `sqrt(sensor_stride)`: a systematic-sample estimate of the MSE at
    /// `1 / sensor_stride` of the cost, for searches on large networks (the process-noise
    /// columns are always kept). Not the prediction: report only `sensor_stride = 1`.
    pub sensor_stride: usize,
}

impl Default for FactoredOptions {
    fn default() -> Self {
        FactoredOptions { tol: 1e-11, batch: 24, max_steps: 400_000, sensor_stride: 1 }
    }
}

/// A prediction by [`MsePredictor::predict_factored`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FactoredPrediction {
    /// Steady-state MSE averaged over sensors and the 6 states.
    pub mse: f64,
    /// Longest batch horizon (impulse-response steps).
    pub horizon: usize,
    /// Input columns after factoring the measurement noise (`3 + sum_i min(rank(D_i), m_i)`).
    pub columns: usize,
    /// Input columns of the unfactored system (`3 + sum_i m_i`).
    pub columns_unfactored: usize,
    /// Sum of the batches' estimated remaining tails, relative to the MSE.
    pub tail_estimate: f64,
}

impl From<FactoredPrediction> for Prediction {
    fn from(p: FactoredPrediction) -> Self {
        Prediction { mse: p.mse, horizon: p.horizon }
    }
}

/// One input column: a process-noise component, or a factor column of sensor `i`'s
/// measurement noise (entering at `t = 0` at sensor `i` only).
#[derive(Debug, Clone, Copy)]
enum Column {
    Q(usize),
    Nu(usize, Vector6<f64>),
}

/// `(summed ||Psi||^2, horizon, estimated tail)` of one batch.
type BatchSum = (f64, usize, f64);

/// `(I - K_i D_i)` per sensor and the non-zeros `(row, column, value)` of `F - I`.
type FastPath<'a> = (&'a [Matrix6<f64>], &'a [(usize, usize, f64)]);

impl MsePredictor {
    /// The steady-state prediction for the gains `K` (the same quantity as
    /// [`MsePredictor::predict`]) on the factored input, in batches (module docs).
    pub fn predict_factored(
        &self,
        K: &[Matrix6<f64>],
        o: FactoredOptions,
    ) -> Result<FactoredPrediction, PredictionError> {
        let c = self.compile(K)?;
        self.factored(&c, K, true, o)
    }

    /// The steady-state prediction with matrix weights (the quantity of
    /// [`MsePredictor::predict_matrix`]) on the factored input, in batches; the links take the
    /// general `6 x 6` product.
    pub fn predict_factored_matrix(
        &self,
        K: &[Matrix6<f64>],
        W: &MatrixWeights,
        o: FactoredOptions,
    ) -> Result<FactoredPrediction, PredictionError> {
        let c = self.compile_matrix(K, W)?;
        self.factored(&c, K, false, o)
    }

    /// The factored, batched impulse response of the compiled recursion `c` (module docs);
    /// `scalar`: `c` has scalar weights, so the `F^p = I + p (F - I)` path may serve.
    fn factored(
        &self,
        c: &Compiled,
        K: &[Matrix6<f64>],
        scalar: bool,
        o: FactoredOptions,
    ) -> Result<FactoredPrediction, PredictionError> {
        let mut cols: Vec<Column> = (0..3).map(Column::Q).collect();
        let stride = o.sensor_stride.max(1);
        let scale = (stride as f64).sqrt();
        for i in (0..self.n).step_by(stride) {
            let e = SymmetricEigen::new(self.D[i]);
            let lmax = e.eigenvalues.max().max(0.0);
            let factor: Vec<Vector6<f64>> = (0..6)
                .filter(|&r| e.eigenvalues[r] > 1e-13 * lmax && e.eigenvalues[r] > 0.0)
                .map(|r| K[i] * e.eigenvectors.column(r) * (-self.sigma_r * e.eigenvalues[r].sqrt() * scale))
                .collect();
            // a sensor with fewer TDOA pairs than rank(D_i) keeps its own columns
            if factor.len() < c.Bnu[i].ncols() {
                cols.extend(factor.into_iter().map(|v| Column::Nu(i, v)));
            } else {
                cols.extend(c.Bnu[i].column_iter().map(|v| Column::Nu(i, v.into_owned() * scale)));
            }
        }
        // F^p = I + p (F - I) for every power the links use?
        let N = self.pows[1] - Matrix6::identity();
        let scale = self.pows[1].abs().max().max(1.0);
        let nilpotent = scalar
            && (N * N).abs().max() <= 1e-14 * scale * scale
            && self.pows.iter().enumerate().all(|(p, Fp)| {
                (Fp - (Matrix6::identity() + N * p as f64)).abs().max() <= 1e-12 * scale * (p as f64 + 1.0)
            });
        let nz: Vec<(usize, usize, f64)> = (0..6)
            .flat_map(|r| (0..6).map(move |cc| (r, cc)))
            .filter(|&(r, cc)| N[(r, cc)] != 0.0)
            .map(|(r, cc)| (r, cc, N[(r, cc)]))
            .collect();
        let ikd: Vec<Matrix6<f64>> = (0..self.n).map(|i| Matrix6::identity() - K[i] * self.D[i]).collect();
        let batch = o.batch.max(1);
        let chunks: Vec<&[Column]> = cols.chunks(batch).collect();
        let sums: Vec<Result<BatchSum, PredictionError>> =
            chunks.par_iter().map(|ch| self.run_batch(c, ch, nilpotent.then_some((&ikd[..], &nz[..])), o)).collect();
        let (mut total, mut horizon, mut tail) = (0.0, 0usize, 0.0);
        for s in sums {
            let (t, h, r) = s?;
            total += t;
            tail += r;
            horizon = horizon.max(h);
        }
        let norm = 1.0 / (6.0 * self.n as f64);
        Ok(FactoredPrediction {
            mse: total * norm,
            horizon,
            columns: cols.len(),
            columns_unfactored: self.m,
            tail_estimate: if total > 0.0 { tail / total } else { 0.0 },
        })
    }

    /// The impulse response of the columns `cols` until their estimated tail is below `tol`
    /// of their sum. `fast` = `(I - K_i D_i, non-zeros of F - I)` for the `F^p = I + p (F - I)`
    /// path; otherwise the general per-link blocks of `c`.
    fn run_batch(
        &self,
        c: &Compiled,
        cols: &[Column],
        fast: Option<FastPath<'_>>,
        o: FactoredOptions,
    ) -> Result<BatchSum, PredictionError> {
        let n = self.n;
        let b = cols.len();
        let bs = 6 * b;
        let sb = n * bs;
        let L = self.tau_max + 2;
        let mut ring = vec![0.0f64; L * sb];
        let (mut s0, mut s1, mut out) = (vec![0.0f64; bs], vec![0.0f64; bs], vec![0.0f64; bs]);
        let q_cols: Vec<(usize, usize)> = cols
            .iter()
            .enumerate()
            .filter_map(|(k, col)| if let Column::Q(a) = col { Some((k, *a)) } else { None })
            .collect();
        let mut nu_of: Vec<Vec<(usize, Vector6<f64>)>> = vec![Vec::new(); n];
        for (k, col) in cols.iter().enumerate() {
            if let Column::Nu(i, v) = col {
                nu_of[*i].push((k, *v));
            }
        }
        let block = (self.tau_max + 1).max(20);
        let (mut total, mut cur, mut prev_block) = (0.0f64, 0.0f64, f64::NAN);
        let mut growing = 0usize;
        for t in 0..o.max_steps {
            let slot = t % L;
            let mut term = 0.0;
            for i in 0..n {
                match fast {
                    Some((ikd, nz)) => {
                        s0.fill(0.0);
                        s1.fill(0.0);
                        for l in &self.links[i] {
                            let s = l.tau + 1;
                            if s > t {
                                continue;
                            }
                            let src = ((t - s) % L) * sb + l.j * bs;
                            let (w, ws) = (l.w, l.w * s as f64);
                            for ((a, d), p) in s0.iter_mut().zip(s1.iter_mut()).zip(&ring[src..src + bs]) {
                                *a += w * p;
                                *d += ws * p;
                            }
                        }
                        for ((oc, a), d) in out.chunks_exact_mut(6).zip(s0.chunks_exact(6)).zip(s1.chunks_exact(6)) {
                            let mut p = Vector6::from_column_slice(a);
                            for &(r, cc, v) in nz {
                                p[r] += v * d[cc];
                            }
                            oc.copy_from_slice((ikd[i] * p).as_slice());
                        }
                    }
                    None => {
                        out.fill(0.0);
                        for (l, A) in self.links[i].iter().zip(&c.A[i]) {
                            let s = l.tau + 1;
                            if s <= t {
                                let src = ((t - s) % L) * sb + l.j * bs;
                                acc_mul(&mut out, A, &ring[src..src + bs]);
                            }
                        }
                    }
                }
                if t < c.Bq[i].len() {
                    for &(k, a) in &q_cols {
                        for (x, v) in out[6 * k..6 * k + 6].iter_mut().zip(c.Bq[i][t].column(a).iter()) {
                            *x += v;
                        }
                    }
                }
                if t == 0 {
                    for (k, v) in &nu_of[i] {
                        for (x, y) in out[6 * k..6 * k + 6].iter_mut().zip(v.iter()) {
                            *x += y;
                        }
                    }
                }
                term += out.iter().map(|v| v * v).sum::<f64>();
                let dst = slot * sb + i * bs;
                ring[dst..dst + bs].copy_from_slice(&out);
            }
            total += term;
            cur += term;
            if !total.is_finite() || total > 1e300 {
                return Err(PredictionError::Diverged { steps: t + 1 });
            }
            if (t + 1) % block == 0 {
                if prev_block.is_finite() && prev_block > 0.0 {
                    let r = cur / prev_block;
                    if r < 1.0 && cur * r / (1.0 - r) <= o.tol * total {
                        return Ok((total, t + 1, cur * r / (1.0 - r)));
                    }
                    growing = if r > 1.0 { growing + 1 } else { 0 };
                    if growing >= 25 && t > 50 * block {
                        return Err(PredictionError::Diverged { steps: t + 1 });
                    }
                } else if cur == 0.0 && t + 1 >= 2 * block {
                    return Ok((total, t + 1, 0.0));
                }
                prev_block = cur;
                cur = 0.0;
            }
        }
        Err(PredictionError::NotConverged { steps: o.max_steps })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::gain::tuned;
    use crate::math::network::Delays;
    use crate::run::scenario::{Overrides, Scenario};
    use nalgebra::DMatrix;

    /// A random-geometric network of `n` sensors at geo100's density (the `bench --scaling`
    /// family), its delays reduced modulo `modulo` (when given) to keep the dense system small.
    fn geo(n: usize, modulo: Option<usize>) -> (Scenario, Delays) {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("ipc_config");
        let sc = crate::commands::bench::scaling_scenario(&dir, n, 10).unwrap();
        let d = match modulo {
            Some(m) => {
                let tau: Vec<Vec<i64>> =
                    (0..n).map(|i| (0..n).map(|j| (sc.system.delays.tau(i, j) % m) as i64).collect()).collect();
                Delays::new(&sc.system.graph, &tau, sc.system.delays.taubar()).unwrap()
            }
            None => sc.system.delays.clone(),
        };
        (sc, d)
    }

    /// The dense steady-state MSE of the augmented system by doubling `S <- S + A^k S A^k^T`.
    fn dense_mse(p: &MsePredictor, K: &[Matrix6<f64>]) -> f64 {
        let (A, B, rows) = p.augmented_system(K).unwrap();
        let (mut S, mut Ak): (DMatrix<f64>, DMatrix<f64>) = (&B * B.transpose(), A);
        for _ in 0..40 {
            S = &S + &Ak * &S * Ak.transpose();
            Ak = &Ak * &Ak;
        }
        rows.iter().map(|&r| (0..6).map(|a| S[(r + a, r + a)]).sum::<f64>()).sum::<f64>() / (6.0 * p.n() as f64)
    }

    /// On a 12-sensor random-geometric network with delays 0..=3 (dense order ~300) the
    /// factored, batched impulse response equals the dense Lyapunov fixed point at 1e-9, for a
    /// batch size that splits sensors' factor columns across batches and for one batch.
    #[test]
    fn factored_equals_dense_lyapunov_on_random_geometric() {
        let (sc, d) = geo(12, Some(4));
        let K = tuned::family(&sc.system.Dbar, 0.3, 0.3);
        let p = MsePredictor::with_delays(&sc.system, &d).unwrap();
        let dense = dense_mse(&p, &K);
        for batch in [5, 1000] {
            let f = p.predict_factored(&K, FactoredOptions { batch, ..Default::default() }).unwrap();
            assert!((f.mse / dense - 1.0).abs() < 1e-9, "batch {batch}: factored {} vs dense {dense}", f.mse);
            assert!(f.columns < f.columns_unfactored, "{} vs {}", f.columns, f.columns_unfactored);
        }
    }

    /// On paper.toml (heterogeneous delays up to 20) and on a 20-sensor random-geometric network
    /// with its delays up to taubar 20 (too large for the dense check), the factored prediction
    /// equals the unfactored impulse response of [`MsePredictor::predict`] at 1e-9.
    #[test]
    fn factored_equals_unfactored_impulse_response() {
        let paper =
            Scenario::load(None, &Overrides { delays: Some("uniform:20:3".parse().unwrap()), ..Default::default() })
                .unwrap();
        let (g20, d20) = geo(20, None);
        for (name, sc, d) in [("paper", &paper, paper.system.delays.clone()), ("geo20", &g20, d20)] {
            let K = tuned::family(&sc.system.Dbar, 0.3, 0.2);
            let p = MsePredictor::with_delays(&sc.system, &d).unwrap();
            let a = p.predict(&K).unwrap().mse;
            let f = p.predict_factored(&K, FactoredOptions::default()).unwrap();
            assert!((f.mse / a - 1.0).abs() < 1e-9, "{name}: factored {} vs impulse {a}", f.mse);
            assert!(f.tail_estimate <= 1e-10, "{name}: tail {}", f.tail_estimate);
        }
    }

    /// An unstable gain is reported as diverging by the factored prediction too.
    #[test]
    fn factored_refuses_unstable_gain() {
        let sc = Scenario::load(None, &Overrides { delays: Some("constant:2".parse().unwrap()), ..Default::default() })
            .unwrap();
        let p = MsePredictor::new(&sc.system).unwrap();
        let r = p.predict_factored(&tuned::family(&sc.system.Dbar, 2.5, 0.5), FactoredOptions::default());
        assert!(matches!(r, Err(PredictionError::Diverged { .. })), "{r:?}");
    }
}
