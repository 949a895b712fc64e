//! Exact predicted steady-state MSE of the delay-aware consensus filter (eq. 12-13) for a given
//! gain and delay assignment, from the error recursion of the augmented error system.
//!
//! With `e_i(k) = x_k - xhat_i(k)` and exact compensation `F^(tau_ij+1)` (eq. 12), since
//! `sum_j w_ij = 1` and `x_k - F^(tau+1) x_{k-1-tau} = sum_{s=0}^{tau} F^s G q_{k-1-s}` (eq. 1),
//!
//! ```text
//! e_i(k) = (I - K_i H_i^T H_i) [ w_ii F e_i(k-1) + sum_j w_ij F^(tau_ij+1) e_j(k-1-tau_ij)
//!                                + sum_{s=0}^{taumax} M_i(s) q_{k-1-s} ]  -  K_i H_i^T nu_i(k)
//! M_i(s) = w_ii G [s = 0] + sum_{j : tau_ij >= s} w_ij F^s G
//! ```
//!
//! so the process noise enters over `tau+1` steps on a delayed link. The augmented state
//! `z(k) = (e_j(k-s), s = 0..=hist_j; q_{k-1-s}, s = 0..taumax-1)` obeys
//! `z(k) = A z(k-1) + B w(k)` with the white input `w(k) = (q_{k-1}, nu(k))`, and the steady-state
//! covariance is `Sigma = sum_t A^t B Cov(w) B^T (A^t)^T`, the limit of the fixed-point iteration
//! `Sigma <- A Sigma A^T + B Cov(w) B^T`. We evaluate it in square-root form: the impulse response
//! `Psi(t) = [A^t B Cov(w)^(1/2)]` restricted to the current-error rows, propagated by the sparse
//! block recursion above (each step costs `O(nnz(A) * dim w)`, not a dense `O(n^3)` product), and
//! `MSE = sum_t ||Psi(t)||_F^2 / (6N)`: the average of the diagonal of the current-error block of
//! `Sigma` over the sensors and the 6 states, what the simulator's `mse_per_step` measures.
//! [`MsePredictor::augmented_system`] builds the dense `(A, B)` for cross-checks.
//! [`MsePredictor::predict_factored`] computes the same MSE for large networks (one factor
//! column per rank of `K_i D_i K_i^T` instead of one per TDOA pair, column batches in cache).
//!
//! The prediction holds for the `tdoa` noise model (`nu_i ~ N(0, sigma_r^2 I)`, independent of the
//! state). For the `range` model the measurement noise depends on the target's position; it is
//! refused with [`PredictionError::StateDependentNoise`]. The naive compensation (`F` instead of
//! `F^(tau+1)`) leaves the velocity-driven term `(F^(tau+1) - F) x_{k-1-tau}` in the error, which is
//! not a stationary zero-mean input: no steady-state prediction exists for it.

use nalgebra::{DMatrix, Matrix6, Matrix6x3, Matrix6xX, SymmetricEigen, Vector6};
use thiserror::Error;

use crate::math::measurement::NoiseModel;
use crate::math::model::MotionModel;
use crate::math::network::Delays;
use crate::math::system::System;

mod columns;
mod factored;
mod matrix_weights;
pub use crate::math::system::MatrixWeights;
pub use factored::{FactoredOptions, FactoredPrediction};
pub use matrix_weights::MatrixGradients;

#[derive(Debug, Error, PartialEq)]
pub enum PredictionError {
    #[error("the predicted MSE needs the `tdoa` noise model (state-independent noise); the scenario's noise.model = \"range\" makes the noise depend on the target's position")]
    StateDependentNoise,
    #[error("the error covariance diverges (impulse response growing after {steps} steps): the closed loop is not stable for these delays")]
    Diverged { steps: usize },
    #[error("the error covariance did not converge within {steps} steps (closed loop at or extremely near the stability limit)")]
    NotConverged { steps: usize },
    #[error("expected {expected} gains, got {got}")]
    Shape { expected: usize, got: usize },
}

/// `(A, B, row offsets of the current errors e_i(k))` of [`MsePredictor::augmented_system`].
pub type AugmentedNoiseSystem = (DMatrix<f64>, DMatrix<f64>, Vec<usize>);

/// `(J, dJ/dK_i, dJ/dW)` of [`MsePredictor::mse_and_gradients`].
pub type MseGradients = (f64, Vec<Matrix6<f64>>, DMatrix<f64>);

/// The impulse response `Psi(t)`, `t < horizon`, kept by [`MsePredictor::predict_keep`].
#[derive(Debug, Clone)]
pub struct Trajectory {
    psi: Vec<f64>,
    horizon: usize,
}

impl Trajectory {
    /// The impulse-response store, to be refilled by [`MsePredictor::predict_keep_in`].
    pub fn into_store(self) -> Vec<f64> {
        self.psi
    }
}

/// A steady-state prediction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    /// Steady-state MSE averaged over sensors and the 6 states.
    pub mse: f64,
    /// Number of impulse-response steps summed.
    pub horizon: usize,
}

/// One incoming link (self first, with `tau = 0`).
#[derive(Debug, Clone)]
struct InLink {
    j: usize,
    w: f64,
    tau: usize,
}

/// The gain-independent part of the error system of a scenario.
#[derive(Debug, Clone)]
pub struct MsePredictor {
    n: usize,
    G: Matrix6x3<f64>,
    /// Input columns: 3 process-noise components, then every sensor's measurement noise.
    m: usize,
    links: Vec<Vec<InLink>>,
    /// `F^p`, `p = 0..=taumax+1`.
    pows: Vec<Matrix6<f64>>,
    /// `M_i(s)`, `s = 0..=max_j tau_ij`.
    Mq: Vec<Vec<Matrix6x3<f64>>>,
    D: Vec<Matrix6<f64>>,
    H: Vec<DMatrix<f64>>,
    nu_off: Vec<usize>,
    sigma_q: f64,
    sigma_r: f64,
    tau_max: usize,
    /// Relative tolerance of the truncated sum.
    pub tol: f64,
    /// Give up after this many steps.
    pub max_steps: usize,
}

/// Per-gain coefficient matrices of the recursion.
struct Compiled {
    /// `w_ij (I - K_i D_i) F^(tau_ij+1)` per incoming link.
    A: Vec<Vec<Matrix6<f64>>>,
    /// `sigma_q (I - K_i D_i) M_i(s)`.
    Bq: Vec<Vec<Matrix6x3<f64>>>,
    /// `-sigma_r K_i H_i^T`.
    Bnu: Vec<Matrix6xX<f64>>,
}

impl MsePredictor {
    /// The predictor of a scenario (its weights, delays, `H_i`, noise levels).
    pub fn new(sys: &System) -> Result<Self, PredictionError> {
        Self::with_delays(sys, &sys.delays)
    }

    /// The predictor of a scenario with other delays.
    pub fn with_delays(sys: &System, delays: &Delays) -> Result<Self, PredictionError> {
        Self::with_weights(sys, delays, &sys.W)
    }

    /// The predictor with other delays and other consensus weights `W` (rows summing to 1 on
    /// the graph's edges and the diagonal: the error recursion of the module docs needs
    /// `sum_j w_ij = 1`; symmetry is not needed).
    pub fn with_weights(sys: &System, delays: &Delays, W: &DMatrix<f64>) -> Result<Self, PredictionError> {
        if sys.noise_model != NoiseModel::Tdoa {
            return Err(PredictionError::StateDependentNoise);
        }
        let model = sys.model;
        let n = sys.n();
        let tau_max = delays.max_delay();
        let pows = crate::math::model::transition_powers(&model.F(), tau_max + 1);
        let G = model.G();
        let mut links = Vec::with_capacity(n);
        let mut Mq = Vec::with_capacity(n);
        let mut nu_off = Vec::with_capacity(n);
        let mut m = 3;
        for i in 0..n {
            let mut l = vec![InLink { j: i, w: W[(i, i)], tau: 0 }];
            for &j in sys.graph.neighbors(i) {
                l.push(InLink { j, w: W[(i, j)], tau: delays.tau(i, j) });
            }
            let smax = l.iter().map(|x| x.tau).max().unwrap_or(0);
            let M: Vec<Matrix6x3<f64>> = (0..=smax)
                .map(|s| {
                    let mut acc = Matrix6x3::zeros();
                    for (idx, x) in l.iter().enumerate() {
                        let own = idx == 0;
                        if (own && s == 0) || (!own && x.tau >= s) {
                            acc += pows[s] * G * x.w;
                        }
                    }
                    acc
                })
                .collect();
            links.push(l);
            Mq.push(M);
            nu_off.push(m);
            m += sys.H[i].nrows();
        }
        Ok(MsePredictor {
            n,
            m,
            G,
            links,
            pows,
            Mq,
            D: sys.Dbar.clone(),
            H: sys.H.clone(),
            nu_off,
            sigma_q: sys.model.sigma_q,
            sigma_r: sys.sigma_r,
            tau_max,
            tol: 1e-11,
            max_steps: 400_000,
        })
    }

    /// Number of sensors.
    pub fn n(&self) -> usize {
        self.n
    }

    fn compile(&self, K: &[Matrix6<f64>]) -> Result<Compiled, PredictionError> {
        if K.len() != self.n {
            return Err(PredictionError::Shape { expected: self.n, got: K.len() });
        }
        let mut A = Vec::with_capacity(self.n);
        let mut Bq = Vec::with_capacity(self.n);
        let mut Bnu = Vec::with_capacity(self.n);
        for i in 0..self.n {
            let IKD = Matrix6::identity() - K[i] * self.D[i];
            A.push(self.links[i].iter().map(|l| IKD * self.pows[l.tau + 1] * l.w).collect());
            Bq.push(self.Mq[i].iter().map(|M| IKD * M * self.sigma_q).collect());
            let H = &self.H[i];
            Bnu.push(Matrix6xX::from_fn(H.nrows(), |r, c| {
                -self.sigma_r * (0..6).map(|a| K[i][(r, a)] * H[(c, a)]).sum::<f64>()
            }));
        }
        Ok(Compiled { A, Bq, Bnu })
    }

    /// `Psi_i(t)` from the history (`hist(s, j)` = `Psi_j(t - s)` for `s >= 1`), each `6 x m`
    /// block stored column-major in a slice.
    fn step_into<'a>(
        &self,
        c: &Compiled,
        t: usize,
        i: usize,
        out: &mut [f64],
        hist: impl Fn(usize, usize) -> Option<&'a [f64]>,
    ) {
        out.fill(0.0);
        for (l, A) in self.links[i].iter().zip(&c.A[i]) {
            if let Some(prev) = hist(l.tau + 1, l.j) {
                acc_mul(out, A, prev);
            }
        }
        if t < c.Bq[i].len() {
            for (o, b) in out[..18].iter_mut().zip(c.Bq[i][t].as_slice()) {
                *o += b;
            }
        }
        if t == 0 {
            let off = 6 * self.nu_off[i];
            for (o, b) in out[off..].iter_mut().zip(c.Bnu[i].as_slice()) {
                *o += b;
            }
        }
    }

    /// The steady-state prediction for the gains `K` (sum truncated when the estimated tail is
    /// below `tol` of the total).
    pub fn predict(&self, K: &[Matrix6<f64>]) -> Result<Prediction, PredictionError> {
        let c = self.compile(K)?;
        let (mse, horizon) = self.forward(&c, None)?;
        Ok(Prediction { mse, horizon })
    }

    /// The MSE summed over exactly `horizon` impulse-response steps (a smooth function of `K`).
    pub fn mse_with_horizon(&self, K: &[Matrix6<f64>], horizon: usize) -> Result<f64, PredictionError> {
        let c = self.compile(K)?;
        Ok(self.forward(&c, Some(horizon))?.0)
    }

    /// The impulse response over a ring of the last `taumax + 2` steps (each step: `n` blocks of
    /// `6 x m`, contiguous), summing `||Psi(t)||_F^2`.
    fn forward(&self, c: &Compiled, fixed: Option<usize>) -> Result<(f64, usize), PredictionError> {
        self.forward_store(c, fixed, None)
    }

    /// [`MsePredictor::forward`], appending every step's blocks to `store` when given (the same
    /// arithmetic: the stored `Psi` are those the adjoint pass of
    /// [`MsePredictor::gradients_from`] needs).
    fn forward_store(
        &self,
        c: &Compiled,
        fixed: Option<usize>,
        mut store: Option<&mut Vec<f64>>,
    ) -> Result<(f64, usize), PredictionError> {
        let n = self.n;
        let bs = 6 * self.m;
        let L = self.tau_max + 2;
        let mut ring: Vec<Vec<f64>> = (0..L).map(|_| vec![0.0; n * bs]).collect();
        let block = (self.tau_max + 1).max(20);
        let (mut total, mut cur, mut prev_block) = (0.0f64, 0.0f64, f64::NAN);
        let mut growing = 0usize;
        let norm = 1.0 / (6.0 * n as f64);
        let limit = fixed.unwrap_or(self.max_steps);
        for t in 0..limit {
            let slot = t % L;
            let mut now = std::mem::take(&mut ring[slot]);
            let mut term = 0.0;
            for (i, out) in now.chunks_exact_mut(bs).enumerate() {
                self.step_into(c, t, i, out, |s, j| (s <= t).then(|| &ring[(t - s) % L][j * bs..(j + 1) * bs]));
                term += out.iter().map(|v| v * v).sum::<f64>();
            }
            if let Some(st) = store.as_deref_mut() {
                st.extend_from_slice(&now);
            }
            ring[slot] = now;
            total += term * norm;
            cur += term * norm;
            if !total.is_finite() || total > 1e300 {
                return Err(PredictionError::Diverged { steps: t + 1 });
            }
            if fixed.is_none() && (t + 1) % block == 0 {
                if prev_block.is_finite() && prev_block > 0.0 {
                    let r = cur / prev_block;
                    if r < 1.0 && cur * r / (1.0 - r) <= self.tol * total {
                        return Ok((total, t + 1));
                    }
                    growing = if r > 1.0 { growing + 1 } else { 0 };
                    if growing >= 25 && t > 50 * block {
                        return Err(PredictionError::Diverged { steps: t + 1 });
                    }
                } else if cur == 0.0 && t + 1 >= 2 * block {
                    return Ok((total, t + 1));
                }
                prev_block = cur;
                cur = 0.0;
            }
        }
        match fixed {
            Some(h) => Ok((total, h)),
            None => Err(PredictionError::NotConverged { steps: limit }),
        }
    }

    /// The MSE over `horizon` steps and its gradient with respect to every `K_i` (reverse mode
    /// through the recursion).
    pub fn mse_and_gradient(
        &self,
        K: &[Matrix6<f64>],
        horizon: usize,
    ) -> Result<(f64, Vec<Matrix6<f64>>), PredictionError> {
        self.mse_and_gradients(K, horizon).map(|(j, gK, _)| (j, gK))
    }

    /// The MSE over `horizon` steps with its gradients with respect to every `K_i` and every
    /// consensus weight `w_ij` (the `n x n` matrix `dJ/dW`, zero off the edges and the diagonal):
    /// `w_ij` enters `A_ij = w_ij (I - K_i D_i) F^(tau_ij+1)` and `M_i(s)` for `s <= tau_ij`
    /// (module docs), each weight taken as a free variable (a row-sum constraint is the caller's).
    pub fn mse_and_gradients(&self, K: &[Matrix6<f64>], horizon: usize) -> Result<MseGradients, PredictionError> {
        let c = self.compile(K)?;
        let n = self.n;
        let T = horizon;
        let bs = 6 * self.m;
        let sb = n * bs;
        // psi[(t n + i) bs ..] = Psi_i(t), column-major 6 x m
        let mut psi = vec![0.0f64; T * sb];
        let mut total = 0.0;
        for t in 0..T {
            let (past, now) = psi.split_at_mut(t * sb);
            for (i, out) in now[..sb].chunks_exact_mut(bs).enumerate() {
                let past = &*past;
                self.step_into(&c, t, i, out, |s, j| {
                    (s <= t).then(|| &past[(t - s) * sb + j * bs..(t - s) * sb + (j + 1) * bs])
                });
                total += out.iter().map(|v| v * v).sum::<f64>();
            }
            if !total.is_finite() {
                return Err(PredictionError::Diverged { steps: t + 1 });
            }
        }
        let (gK, gW) = self.backward(&c, K, &psi, T, &mut Vec::new());
        Ok((total * (1.0 / (6.0 * n as f64)), gK, gW))
    }

    /// The steady-state prediction (as [`MsePredictor::predict`], the same value and horizon)
    /// with the impulse response it summed, for [`MsePredictor::gradients_from`].
    pub fn predict_keep(&self, K: &[Matrix6<f64>]) -> Result<(Prediction, Trajectory), PredictionError> {
        self.predict_keep_hint(K, 0)
    }

    /// [`MsePredictor::predict_keep`] with room reserved for `steps` impulse-response steps
    /// (e.g. the previous evaluation's horizon: no reallocation and copy as the store grows).
    pub fn predict_keep_hint(
        &self,
        K: &[Matrix6<f64>],
        steps: usize,
    ) -> Result<(Prediction, Trajectory), PredictionError> {
        self.predict_keep_in(K, Vec::with_capacity(self.store_len(steps)))
    }

    /// The length of an impulse-response store of `steps` steps (at most the step limit).
    pub fn store_len(&self, steps: usize) -> usize {
        steps.min(self.max_steps) * self.n * 6 * self.m
    }

    /// [`MsePredictor::predict_keep`] into the store of an earlier evaluation
    /// ([`Trajectory::into_store`]): cleared and refilled, its capacity reused. A store of a long
    /// horizon is tens of megabytes (every link at delay 100 on the 6-cycle: about 40 MB), and a
    /// fresh one per evaluation costs its page faults and zeroing (about 15 % of a design's time,
    /// as system time).
    pub fn predict_keep_in(
        &self,
        K: &[Matrix6<f64>],
        mut psi: Vec<f64>,
    ) -> Result<(Prediction, Trajectory), PredictionError> {
        let c = self.compile(K)?;
        psi.clear();
        let (mse, horizon) = self.forward_store(&c, None, Some(&mut psi))?;
        Ok((Prediction { mse, horizon }, Trajectory { psi, horizon }))
    }

    /// The gradients of [`MsePredictor::mse_and_gradients`] over the trajectory's horizon, from
    /// the impulse response kept by [`MsePredictor::predict_keep`] for the same `K` (the forward
    /// pass is not repeated; the gradients are identical).
    pub fn gradients_from(
        &self,
        K: &[Matrix6<f64>],
        tr: &Trajectory,
    ) -> Result<(Vec<Matrix6<f64>>, DMatrix<f64>), PredictionError> {
        self.gradients_from_in(K, tr, &mut Vec::new())
    }

    /// [`MsePredictor::gradients_from`] with the adjoint pass's buffer `lam` kept by the caller
    /// across calls (as large as the trajectory's store; the same gradients).
    pub fn gradients_from_in(
        &self,
        K: &[Matrix6<f64>],
        tr: &Trajectory,
        lam: &mut Vec<f64>,
    ) -> Result<(Vec<Matrix6<f64>>, DMatrix<f64>), PredictionError> {
        let c = self.compile(K)?;
        if tr.psi.len() != tr.horizon * self.n * 6 * self.m {
            return Err(PredictionError::Shape { expected: tr.horizon * self.n * 6 * self.m, got: tr.psi.len() });
        }
        Ok(self.backward(&c, K, &tr.psi, tr.horizon, lam))
    }

    /// The adjoint pass: `dJ/dK_i` and `dJ/dW` from the stored impulse response `psi` of `T` steps
    /// (`lam` is the adjoints' buffer, overwritten).
    fn backward(
        &self,
        c: &Compiled,
        K: &[Matrix6<f64>],
        psi: &[f64],
        T: usize,
        lam: &mut Vec<f64>,
    ) -> (Vec<Matrix6<f64>>, DMatrix<f64>) {
        let n = self.n;
        let mut gW = DMatrix::<f64>::zeros(n, n);
        let IKD: Vec<Matrix6<f64>> = (0..n).map(|i| Matrix6::identity() - K[i] * self.D[i]).collect();
        let (gA, mut gK) = self.reverse_sweep(c, psi, T, lam, |i, t, gB, gKi| {
            *gKi -= (gB * self.Mq[i][t].transpose()) * self.D[i] * self.sigma_q;
            // dJ/dM_i(t) = sigma_q IKD_i^T gB; M_i(t) holds w_x F^t G for the links it sums
            let gM = IKD[i].transpose() * gB * self.sigma_q;
            let v = (gM.component_mul(&(self.pows[t] * self.G))).sum();
            for (idx, x) in self.links[i].iter().enumerate() {
                if (idx == 0 && t == 0) || (idx > 0 && x.tau >= t) {
                    gW[(i, x.j)] += v;
                }
            }
        });
        for i in 0..n {
            for (l, g) in self.links[i].iter().zip(&gA[i]) {
                gK[i] -= (g * self.pows[l.tau + 1].transpose()) * self.D[i] * l.w;
                gW[(i, l.j)] += g.component_mul(&(IKD[i] * self.pows[l.tau + 1])).sum();
            }
        }
        (gK, gW)
    }

    /// The reverse sweep through the recursion `Psi_i(t) = sum_j A_ij Psi_j(t-1-tau_ij) + ...`
    /// of the compiled loop `c` (scalar or matrix weights alike), from the stored impulse
    /// response `psi` of `T` steps; `lam` is the adjoints' buffer `dJ/dPsi_i(t)`, overwritten.
    /// Returns `dJ/dA_ij` per link and the measurement-noise part of `dJ/dK_i`; the
    /// process-noise input's adjoint `dJ/dBq_i(t)` (`6 x 3`) is handed to
    /// `on_bq(i, t, dJ/dBq_i(t), dJ/dK_i)` as the sweep reaches it, for the caller's chain rule.
    fn reverse_sweep(
        &self,
        c: &Compiled,
        psi: &[f64],
        T: usize,
        lam: &mut Vec<f64>,
        mut on_bq: impl FnMut(usize, usize, nalgebra::Matrix6x3<f64>, &mut Matrix6<f64>),
    ) -> (Vec<Vec<Matrix6<f64>>>, Vec<Matrix6<f64>>) {
        let n = self.n;
        let bs = 6 * self.m;
        let sb = n * bs;
        let norm = 1.0 / (6.0 * n as f64);
        // adjoints lam = dJ/dPsi_i(t), same layout, accumulated from later steps
        lam.clear();
        lam.resize(T * sb, 0.0);
        let At: Vec<Vec<Matrix6<f64>>> = c.A.iter().map(|r| r.iter().map(|A| A.transpose()).collect()).collect();
        let mut gA: Vec<Vec<Matrix6<f64>>> = self.links.iter().map(|l| vec![Matrix6::zeros(); l.len()]).collect();
        let mut gK = vec![Matrix6::<f64>::zeros(); n];
        let mut Li = vec![0.0f64; bs];
        for t in (0..T).rev() {
            let (lam_past, lam_now) = lam.split_at_mut(t * sb);
            for i in 0..n {
                let at = i * bs;
                for ((l, lv), p) in Li.iter_mut().zip(&lam_now[at..at + bs]).zip(&psi[t * sb + at..t * sb + at + bs]) {
                    *l = lv + p * (2.0 * norm);
                }
                for (li, l) in self.links[i].iter().enumerate() {
                    let s = l.tau + 1;
                    if s <= t {
                        let o = (t - s) * sb + l.j * bs;
                        acc_outer(&mut gA[i][li], &Li, &psi[o..o + bs]);
                        acc_mul(&mut lam_past[o..o + bs], &At[i][li], &Li);
                    }
                }
                if t < self.Mq[i].len() {
                    // the first 3 of the 6 x m block's columns are the process-noise inputs
                    on_bq(i, t, nalgebra::Matrix6x3::from_column_slice(&Li[..6 * 3]), &mut gK[i]);
                }
                if t == 0 {
                    let mi = self.H[i].nrows();
                    let o = 6 * self.nu_off[i];
                    let gB = Matrix6xX::from_column_slice(&Li[o..o + 6 * mi]);
                    let g = gB * &self.H[i];
                    gK[i] -= Matrix6::from_fn(|r, cc| g[(r, cc)]) * self.sigma_r;
                }
            }
        }
        (gA, gK)
    }

    /// The steady-state error covariance of every sensor, `P_i = E[e_i(k) e_i(k)^T] =
    /// sum_t Psi_i(t) Psi_i(t)^T` (6 x 6), over the horizon that [`MsePredictor::predict`] finds
    /// (so `sum_i tr P_i / (6N)` is its MSE). The position block `P_i[0..3, 0..3]` is sensor
    /// `i`'s predicted position error covariance (the error ellipsoids of a recording).
    pub fn error_covariances(&self, K: &[Matrix6<f64>]) -> Result<Vec<Matrix6<f64>>, PredictionError> {
        let c = self.compile(K)?;
        let (_, horizon) = self.forward(&c, None)?;
        let bs = 6 * self.m;
        let L = self.tau_max + 2;
        let mut ring: Vec<Vec<f64>> = (0..L).map(|_| vec![0.0; self.n * bs]).collect();
        let mut P = vec![Matrix6::zeros(); self.n];
        for t in 0..horizon {
            let slot = t % L;
            let mut now = std::mem::take(&mut ring[slot]);
            for (i, out) in now.chunks_exact_mut(bs).enumerate() {
                self.step_into(&c, t, i, out, |s, j| (s <= t).then(|| &ring[(t - s) % L][j * bs..(j + 1) * bs]));
                acc_outer(&mut P[i], out, out);
            }
            ring[slot] = now;
        }
        Ok(P)
    }

    /// The innovation covariances of every sensor in steady state, for the lags `d = 0..=max_lag`:
    /// `C_i(d) = E[iota_i(k) iota_i(k-d)^T]` with the innovation of eq. (13)
    ///
    /// ```text
    /// iota_i(k) = y_i(k) - H_i prior_i(k) = H_i eps_i(k) + nu_i(k)
    /// eps_i(k)  = x_k - prior_i(k) = sum_j w_ij F^(tau_ij+1) e_j(k-1-tau_ij) + sum_s M_i(s) q_{k-1-s}
    /// ```
    ///
    /// from its impulse response `Phi_i(t) = H_i [sum_j w_ij F^(tau_ij+1) Psi_j(t-1-tau_ij) +
    /// sigma_q M_i(t)] + sigma_r [t = 0] E_i` (the prior's error before the correction, driven by
    /// the same white inputs as the posterior errors `Psi_j`), summed over the horizon that
    /// [`MsePredictor::predict`] finds: `C_i(d) = sum_t Phi_i(t+d) Phi_i(t)^T`. `C_i(0)` is the
    /// innovation covariance `S_i`; the lags measure how far the innovations of this
    /// (non-Kalman) gain are from white.
    pub fn innovation_covariances(
        &self,
        K: &[Matrix6<f64>],
        max_lag: usize,
    ) -> Result<Vec<Vec<DMatrix<f64>>>, PredictionError> {
        let c = self.compile(K)?;
        let (_, horizon) = self.forward(&c, None)?;
        let n = self.n;
        let L = self.tau_max + 2;
        let T = horizon + max_lag;
        let bs = 6 * self.m;
        let mut ring: Vec<Vec<f64>> = (0..L).map(|_| vec![0.0; n * bs]).collect();
        let mut phi: Vec<Vec<DMatrix<f64>>> = vec![Vec::with_capacity(T); n];
        let mut pre = Matrix6xX::<f64>::zeros(self.m);
        for t in 0..T {
            let slot = t % L;
            for i in 0..n {
                pre.fill(0.0);
                for l in &self.links[i] {
                    if l.tau < t {
                        let o = l.j * bs;
                        let prev = &ring[(t - l.tau - 1) % L][o..o + bs];
                        acc_mul(pre.as_mut_slice(), &(self.pows[l.tau + 1] * l.w), prev);
                    }
                }
                if t < self.Mq[i].len() {
                    let mut v = pre.fixed_columns_mut::<3>(0);
                    v += self.Mq[i][t] * self.sigma_q;
                }
                let mut p = &self.H[i] * &pre;
                if t == 0 {
                    for r in 0..self.H[i].nrows() {
                        p[(r, self.nu_off[i] + r)] += self.sigma_r;
                    }
                }
                phi[i].push(p);
            }
            let mut now = std::mem::take(&mut ring[slot]);
            for (i, out) in now.chunks_exact_mut(bs).enumerate() {
                self.step_into(&c, t, i, out, |s, j| (s <= t).then(|| &ring[(t - s) % L][j * bs..(j + 1) * bs]));
            }
            ring[slot] = now;
        }
        Ok(phi
            .iter()
            .map(|ph| {
                (0..=max_lag)
                    .map(|d| {
                        let mi = ph[0].nrows();
                        let mut C = DMatrix::zeros(mi, mi);
                        for t in 0..horizon {
                            C.gemm(1.0, &ph[t + d], &ph[t].transpose(), 1.0);
                        }
                        C
                    })
                    .collect()
            })
            .collect())
    }

    /// The dense augmented noise system `z(k) = A z(k-1) + B w(k)` of the module docs, with
    /// `w ~ N(0, I)` (the noise levels are folded into `B`), and the row offsets of the current
    /// errors `e_i(k)` in `z`. For cross-checks on small cases.
    pub fn augmented_system(&self, K: &[Matrix6<f64>]) -> Result<AugmentedNoiseSystem, PredictionError> {
        let c = self.compile(K)?;
        let n = self.n;
        let hist: Vec<usize> = (0..n)
            .map(|j| self.links.iter().flat_map(|l| l.iter().filter(|x| x.j == j).map(|x| x.tau)).max().unwrap_or(0))
            .collect();
        let mut off = vec![0usize; n + 1];
        for j in 0..n {
            off[j + 1] = off[j] + hist[j] + 1;
        }
        let ne = 6 * off[n];
        let nq = 3 * self.tau_max;
        let dim = ne + nq;
        let mut A = DMatrix::zeros(dim, dim);
        let mut B = DMatrix::zeros(dim, self.m);
        for i in 0..n {
            let r0 = 6 * off[i];
            for (l, Al) in self.links[i].iter().zip(&c.A[i]) {
                let col = 6 * (off[l.j] + l.tau);
                let mut v = A.view_mut((r0, col), (6, 6));
                v += Al;
            }
            for (s, Bq) in c.Bq[i].iter().enumerate() {
                if s == 0 {
                    B.view_mut((r0, 0), (6, 3)).copy_from(Bq);
                } else {
                    A.view_mut((r0, ne + 3 * (s - 1)), (6, 3)).copy_from(Bq);
                }
            }
            B.view_mut((r0, self.nu_off[i]), (6, c.Bnu[i].ncols())).copy_from(&c.Bnu[i]);
            for s in 1..=hist[i] {
                A.view_mut((6 * (off[i] + s), 6 * (off[i] + s - 1)), (6, 6)).fill_with_identity();
            }
        }
        if self.tau_max > 0 {
            B.view_mut((ne, 0), (3, 3)).fill_with_identity();
            for s in 1..self.tau_max {
                A.view_mut((ne + 3 * s, ne + 3 * (s - 1)), (3, 3)).fill_with_identity();
            }
        }
        Ok((A, B, (0..n).map(|i| 6 * off[i]).collect()))
    }
}

/// `out += A x` for every 6-row column of the column-major slices `out` and `x` (a `6 x m`
/// block product by fixed-size kernels: the blocks are too small for a general gemm).
#[inline]
fn acc_mul(out: &mut [f64], A: &Matrix6<f64>, x: &[f64]) {
    for (o, xc) in out.chunks_exact_mut(6).zip(x.chunks_exact(6)) {
        let v = A * Vector6::from_column_slice(xc);
        for (a, b) in o.iter_mut().zip(v.iter()) {
            *a += b;
        }
    }
}

/// `G += L P^T` for `6 x m` column-major slices `L`, `P`.
#[inline]
fn acc_outer(G: &mut Matrix6<f64>, L: &[f64], P: &[f64]) {
    for (lc, pc) in L.chunks_exact(6).zip(P.chunks_exact(6)) {
        *G += Vector6::from_column_slice(lc) * Vector6::from_column_slice(pc).transpose();
    }
}

/// `lambda_max` of the position block of `H_i^T H_i`: the scale of sensor `i`'s geometry (the
/// normalisation of the tuned family and of the optimiser's parameters).
pub fn geometry_scale(D: &Matrix6<f64>) -> f64 {
    let M = D.fixed_view::<3, 3>(0, 0).into_owned();
    SymmetricEigen::new(M).eigenvalues.max().max(f64::MIN_POSITIVE)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::gain::tuned;
    use crate::run::scenario::Overrides;
    use crate::run::scenario::Scenario;

    fn paper(delays: &str) -> Scenario {
        Scenario::load(None, &Overrides { delays: Some(delays.parse().unwrap()), ..Default::default() }).unwrap()
    }

    /// The impulse-response sum equals the fixed point of Sigma <- A Sigma A^T + B B^T on the
    /// dense augmented system (q history carried in the state), for heterogeneous delays.
    #[test]
    fn impulse_sum_equals_dense_lyapunov_fixed_point() {
        for (d, a, b) in [("uniform:3:5", 0.3, 0.3), ("constant:6", 0.5, 0.2)] {
            let sc = paper(d);
            let K = tuned::family(&sc.system.Dbar, a, b);
            let p = MsePredictor::new(&sc.system).unwrap();
            let pred = p.predict(&K).unwrap();
            let (A, B, rows) = p.augmented_system(&K).unwrap();
            let Q = &B * B.transpose();
            // doubling: S <- S + Ak S Ak^T, Ak <- Ak^2
            let (mut S, mut Ak) = (Q.clone(), A.clone());
            for _ in 0..40 {
                S = &S + &Ak * &S * Ak.transpose();
                Ak = &Ak * &Ak;
            }
            let dense: f64 = rows.iter().map(|&r| (0..6).map(|a| S[(r + a, r + a)]).sum::<f64>()).sum::<f64>()
                / (6.0 * sc.n() as f64);
            assert!((dense / pred.mse - 1.0).abs() < 1e-9, "{d}: dense {dense} vs impulse {}", pred.mse);
        }
    }

    /// Each sensor's error covariance from the impulse response equals its 6 x 6 block of the
    /// dense Lyapunov fixed point (doubling on the augmented system), and their traces average
    /// to the predicted MSE.
    #[test]
    fn error_covariances_equal_the_dense_lyapunov_blocks() {
        let sc = paper("uniform:3:5");
        let K = tuned::family(&sc.system.Dbar, 0.3, 0.3);
        let p = MsePredictor::new(&sc.system).unwrap();
        let P = p.error_covariances(&K).unwrap();
        let (A, B, rows) = p.augmented_system(&K).unwrap();
        let (mut S, mut Ak) = (&B * B.transpose(), A.clone());
        for _ in 0..40 {
            S = &S + &Ak * &S * Ak.transpose();
            Ak = &Ak * &Ak;
        }
        for (i, &r) in rows.iter().enumerate() {
            let block = Matrix6::from_fn(|a, b| S[(r + a, r + b)]);
            let scale = block.norm();
            assert!((P[i] - block).norm() <= 1e-9 * scale, "sensor {i}: {} vs {block}", P[i]);
            assert!((P[i] - P[i].transpose()).norm() <= 1e-14 * scale);
        }
        let mse = P.iter().map(|Pi| Pi.trace()).sum::<f64>() / (6.0 * sc.n() as f64);
        assert!((mse / p.predict(&K).unwrap().mse - 1.0).abs() < 1e-12);
    }

    /// A reused impulse-response store and adjoint buffer (left over from another gain, with
    /// another horizon) give the same prediction and gradients, bit for bit, as fresh ones.
    #[test]
    fn reused_buffers_give_the_same_bits() {
        let sc = paper("uniform:3:5");
        let p = MsePredictor::new(&sc.system).unwrap();
        let (Ka, Kb) = (tuned::family(&sc.system.Dbar, 0.5, 0.2), tuned::family(&sc.system.Dbar, 0.3, 0.3));
        let (pa, ta) = p.predict_keep(&Ka).unwrap();
        let mut lam = Vec::new();
        let ga = p.gradients_from_in(&Ka, &ta, &mut lam).unwrap();
        let (pb, tb) = p.predict_keep_in(&Kb, ta.into_store()).unwrap();
        let gb = p.gradients_from_in(&Kb, &tb, &mut lam).unwrap();
        let (pf, tf) = p.predict_keep(&Kb).unwrap();
        assert_ne!(pa.horizon, pb.horizon, "the two gains should need different horizons");
        assert_eq!(pb, pf);
        assert_eq!(gb, p.gradients_from(&Kb, &tf).unwrap());
        assert_ne!(ga.0, gb.0);
    }

    /// The reverse-mode gradient matches central finite differences.
    #[test]
    fn gradient_matches_finite_differences() {
        let sc = paper("uniform:2:9");
        let K = tuned::family(&sc.system.Dbar, 0.3, 0.2);
        let p = MsePredictor::new(&sc.system).unwrap();
        let h = p.predict(&K).unwrap().horizon;
        let (j0, g) = p.mse_and_gradient(&K, h).unwrap();
        assert!((j0 - p.mse_with_horizon(&K, h).unwrap()).abs() < 1e-12 * j0);
        for (i, r, c) in [(0, 0, 0), (2, 4, 1), (5, 1, 2), (3, 5, 0)] {
            let eps = 1e-6 / geometry_scale(&sc.system.Dbar[i]);
            let mut Kp = K.clone();
            Kp[i][(r, c)] += eps;
            let mut Km = K.clone();
            Km[i][(r, c)] -= eps;
            let fd = (p.mse_with_horizon(&Kp, h).unwrap() - p.mse_with_horizon(&Km, h).unwrap()) / (2.0 * eps);
            assert!(
                (fd - g[i][(r, c)]).abs() <= 1e-5 * fd.abs().max(1e-3 * j0 / eps * 1e-6),
                "K{i}[{r},{c}]: fd {fd} vs {}",
                g[i][(r, c)]
            );
        }
    }

    /// The weight gradient matches central finite differences of the predictor rebuilt with the
    /// perturbed weights (each weight a free variable; rows need not sum to 1 for this check).
    #[test]
    fn weight_gradient_matches_finite_differences() {
        let sc = paper("uniform:3:9");
        let K = tuned::family(&sc.system.Dbar, 0.3, 0.2);
        let p = MsePredictor::new(&sc.system).unwrap();
        let h = p.predict(&K).unwrap().horizon;
        let (j0, _, gW) = p.mse_and_gradients(&K, h).unwrap();
        for (i, j) in [(0, 0), (0, 1), (2, 3), (4, 3), (5, 0)] {
            let eps = 1e-6;
            let f = |d: f64| {
                let mut W = sc.system.W.clone();
                W[(i, j)] += d;
                MsePredictor::with_weights(&sc.system, &sc.system.delays, &W).unwrap().mse_with_horizon(&K, h).unwrap()
            };
            let fd = (f(eps) - f(-eps)) / (2.0 * eps);
            assert!((fd - gW[(i, j)]).abs() <= 1e-5 * fd.abs().max(j0), "w{i}{j}: fd {fd} vs {}", gW[(i, j)]);
        }
        assert_eq!(gW[(0, 3)], 0.0, "no weight off the edges");
    }

    /// An unstable gain is reported as diverging, and the range noise model is refused.
    #[test]
    fn unstable_gain_and_range_noise_are_refused() {
        let sc = paper("constant:2");
        let p = MsePredictor::new(&sc.system).unwrap();
        assert!(matches!(p.predict(&tuned::family(&sc.system.Dbar, 2.5, 0.5)), Err(PredictionError::Diverged { .. })));
        let mut sc = sc;
        sc.system.noise_model = NoiseModel::Range;
        assert_eq!(MsePredictor::new(&sc.system).unwrap_err(), PredictionError::StateDependentNoise);
    }
}
