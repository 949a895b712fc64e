//! Delay-aware consensus weights designed jointly with the gains.
//!
//! The filter (eq. 12-13) is unbiased for any weights whose rows sum to one on the graph's edges
//! and the diagonal (`sum_j w_ij = 1`, the identity behind the error recursion of
//! [`crate::math::prediction`]); symmetry is not needed. Metropolis weights ignore the delays: a link
//! whose estimate is `tau` steps old carries process noise accumulated over `tau + 1` steps. Here
//! the weights are chosen with the gains to minimise the exact predicted steady-state MSE.
//!
//! - Parameters: the gain parameters of [`super::optimal`] (first 3 columns of each `K_i`,
//!   scaled by `lambda_max(H_i^T H_i)`) and, per row `i`, logits `a_ij` over `{i} u N_i` with
//!   `w_ij = exp(a_ij) / sum_{l in {i} u N_i} exp(a_il)`: every iterate is row-stochastic,
//!   non-negative and zero off the edges by construction.
//! - Gradient: `dJ/dw_ij` from [`MsePredictor::mse_and_gradients`], through the softmax
//!   `dJ/da_ij = w_ij (dJ/dw_ij - sum_l w_il dJ/dw_il)`.
//! - Method: BFGS with Armijo backtracking; an iterate is accepted only if it lowers the predicted
//!   MSE and the augmented closed loop with the new `W` and `K` is certified stable
//!   ([`super::optimal::certify_weights`]). It stops on the first of: the relative gradient
//!   `||grad||_inf / J` below `grad_tol` (the parameters are O(1)), `small_steps` successive
//!   relative decreases below `rel_tol`, no certified decrease along the search direction, the
//!   iteration cap; [`StopRule`] says which.

use std::time::Instant;

use nalgebra::{DMatrix, DVector, Matrix6};

pub use super::bfgs::StopRule;
use super::bfgs::{minimise, BfgsOptions, CertifiedObjective};
use super::optimal::certify_weights;
use super::params::GainParams;
use super::GainError;
use crate::math::network::Delays;
use crate::math::prediction::{MsePredictor, Trajectory};
use crate::math::system::System;

/// Options of the joint design.
#[derive(Debug, Clone, Copy)]
pub struct JointOptions {
    pub max_iterations: usize,
    pub grad_tol: f64,
    pub rel_tol: f64,
    pub small_steps: usize,
}

impl Default for JointOptions {
    fn default() -> Self {
        JointOptions { max_iterations: 600, grad_tol: 1e-3, rel_tol: 1e-7, small_steps: 5 }
    }
}

/// Designed weights and gains with the facts of the design.
#[derive(Debug, Clone)]
pub struct JointDesign {
    pub K: Vec<Matrix6<f64>>,
    pub W: DMatrix<f64>,
    pub predicted_mse: f64,
    pub start_mse: f64,
    /// Augmented spectral radius (None where only the root count certified it).
    pub rho: Option<f64>,
    pub iterations: usize,
    pub evaluations: usize,
    pub stop: StopRule,
    /// `||grad||_inf / J` at the end.
    pub relative_gradient: f64,
    pub seconds: f64,
}

struct Problem<'a> {
    sys: &'a System,
    d: &'a Delays,
    /// The gains' part of the parameters, first.
    params: GainParams,
    /// `{i} u N_i` per row, self first.
    rows: Vec<Vec<usize>>,
    evaluations: usize,
}

impl Problem<'_> {
    fn nk(&self) -> usize {
        self.params.len()
    }

    fn unpack(&self, th: &DVector<f64>) -> (Vec<Matrix6<f64>>, DMatrix<f64>) {
        let n = self.sys.n();
        let K = self.params.unpack(th.as_slice());
        let mut W = DMatrix::zeros(n, n);
        let mut off = self.nk();
        for (i, row) in self.rows.iter().enumerate() {
            let a = th.rows(off, row.len());
            let amax = a.max();
            let e: Vec<f64> = a.iter().map(|v| (v - amax).exp()).collect();
            let z: f64 = e.iter().sum();
            for (&j, ej) in row.iter().zip(&e) {
                W[(i, j)] = ej / z;
            }
            off += row.len();
        }
        (K, W)
    }

    fn pack(&self, K: &[Matrix6<f64>], W: &DMatrix<f64>) -> DVector<f64> {
        let nw: usize = self.rows.iter().map(|r| r.len()).sum();
        let mut th = DVector::zeros(self.nk() + nw);
        self.params.pack_into(K, th.as_mut_slice());
        let mut off = self.nk();
        for (i, row) in self.rows.iter().enumerate() {
            for &j in row {
                th[off] = W[(i, j)].max(1e-12).ln();
                off += 1;
            }
        }
        th
    }

    /// Predicted MSE and horizon; None if it diverges.
    fn eval(&mut self, K: &[Matrix6<f64>], W: &DMatrix<f64>) -> Result<Option<(f64, usize)>, GainError> {
        self.evaluations += 1;
        let p = MsePredictor::with_weights(self.sys, self.d, W)?;
        Ok(p.predict(K).ok().map(|r| (r.mse, r.horizon)))
    }

    fn gradient(
        &self,
        K: &[Matrix6<f64>],
        W: &DMatrix<f64>,
        horizon: usize,
        kept: Option<&Trajectory>,
    ) -> Result<DVector<f64>, GainError> {
        let p = MsePredictor::with_weights(self.sys, self.d, W)?;
        let (gK, gW) = match kept {
            Some(tr) => p.gradients_from(K, tr),
            None => p.mse_and_gradients(K, horizon).map(|(_, gK, gW)| (gK, gW)),
        }?;
        let nw: usize = self.rows.iter().map(|r| r.len()).sum();
        let mut g = DVector::zeros(self.nk() + nw);
        self.params.gradient_into(&gK, g.as_mut_slice());
        let mut off = self.nk();
        for (i, row) in self.rows.iter().enumerate() {
            let mean: f64 = row.iter().map(|&j| W[(i, j)] * gW[(i, j)]).sum();
            for &j in row {
                g[off] = W[(i, j)] * (gW[(i, j)] - mean);
                off += 1;
            }
        }
        Ok(g)
    }
}

/// Gains and weights as one parameter vector; a point is `(K, W, horizon, impulse response)`
/// (the gradient's adjoint pass reuses the evaluation's impulse response).
impl CertifiedObjective for Problem<'_> {
    type Point = (Vec<Matrix6<f64>>, DMatrix<f64>, usize, Option<Trajectory>);

    fn value(&mut self, th: &DVector<f64>) -> Result<Option<(f64, Self::Point)>, GainError> {
        let (K, W) = self.unpack(th);
        self.evaluations += 1;
        let p = MsePredictor::with_weights(self.sys, self.d, &W)?;
        Ok(p.predict_keep(&K).ok().map(|(r, tr)| (r.mse, (K, W, r.horizon, Some(tr)))))
    }

    fn certified(&mut self, p: &Self::Point) -> Result<bool, GainError> {
        Ok(certify_weights(self.sys, &p.1, &p.0, self.d)?.0)
    }

    fn gradient(&mut self, p: &Self::Point) -> Result<DVector<f64>, GainError> {
        Problem::gradient(self, &p.0, &p.1, p.2, p.3.as_ref())
    }
}

/// Designs the weights and gains minimising the predicted MSE for the delays `d`, from the
/// certified start `(K0, W0)` (e.g. the `optimal` gain with Metropolis weights).
pub fn design_joint(
    sys: &System,
    d: &Delays,
    K0: &[Matrix6<f64>],
    W0: &DMatrix<f64>,
    opts: JointOptions,
    mut progress: impl FnMut(usize, f64),
) -> Result<JointDesign, GainError> {
    let t0 = Instant::now();
    let rows: Vec<Vec<usize>> =
        (0..sys.n()).map(|i| std::iter::once(i).chain(sys.graph.neighbors(i).iter().copied()).collect()).collect();
    let mut pb = Problem { sys, d, params: GainParams::new(&sys.Dbar), rows, evaluations: 0 };
    let th = pb.pack(K0, W0);
    let (K, W) = pb.unpack(&th);
    if !certify_weights(sys, &W, &K, d)?.0 {
        return Err(GainError::Design("the joint design's start is not certified stable".into()));
    }
    let Some((J, hz)) = pb.eval(&K, &W)? else {
        return Err(GainError::Design("the joint design's start has no finite predicted MSE".into()));
    };
    let start_mse = J;
    let bfgs = BfgsOptions {
        max_iterations: opts.max_iterations,
        grad_tol: opts.grad_tol,
        rel_tol: opts.rel_tol,
        small_steps: opts.small_steps,
        restart_on_failure: true,
        memory: None,
    };
    let r = minimise(&mut pb, th, J, (K, W, hz, None), bfgs, &mut progress)?;
    let (iterations, stop, J, g) = (r.iterations, r.stop, r.J, r.g);
    let (K, W, _, _) = r.point;
    let (ok, rho) = certify_weights(sys, &W, &K, d)?;
    if !ok {
        return Err(GainError::Design("the final weights and gains failed their stability certificate".into()));
    }
    let rho = match rho {
        None if super::optimal::order(sys, d) <= super::optimal::REPORT_ORDER_LIMIT => {
            let cl = crate::math::analysis::ClosedLoop::new(W.clone(), sys.F(), sys.Dbar.clone(), K.clone())?;
            Some(cl.rho_augmented(d)?)
        }
        r => r,
    };
    Ok(JointDesign {
        relative_gradient: g.amax() / J,
        K,
        W,
        predicted_mse: J,
        start_mse,
        rho,
        iterations,
        evaluations: pb.evaluations,
        stop,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::gain::optimal::{self, OptimalOptions};
    use crate::run::scenario::Overrides;
    use crate::run::scenario::Scenario;

    /// From the optimal gain with Metropolis weights at heterogeneous delays (taubar 6), the
    /// joint design ends row-stochastic on the edges (non-negative, zero off the graph, rows sum
    /// to 1), certified stable by the augmented radius, and not above its start; the predicted
    /// MSE of the designed pair is reproduced by a fresh predictor.
    #[test]
    fn joint_weights_are_row_stochastic_on_edges_and_certified() {
        let sc =
            Scenario::load(None, &Overrides { delays: Some("uniform:6:3".parse().unwrap()), ..Default::default() })
                .unwrap();
        let o = optimal::design(
            &sc.system,
            std::slice::from_ref(&sc.system.delays),
            None,
            OptimalOptions { max_iterations: 20, ..Default::default() },
            |_, _| {},
        )
        .unwrap();
        let opts = JointOptions { max_iterations: 25, ..Default::default() };
        let j = design_joint(&sc.system, &sc.system.delays, &o.K, &sc.system.W, opts, |_, _| {}).unwrap();
        for i in 0..sc.n() {
            let sum: f64 = (0..sc.n()).map(|c| j.W[(i, c)]).sum();
            assert!((sum - 1.0).abs() < 1e-12, "row {i} sums to {sum}");
            for c in 0..sc.n() {
                assert!(j.W[(i, c)] >= 0.0);
                if c != i && !sc.system.graph.has_edge(i, c) {
                    assert_eq!(j.W[(i, c)], 0.0, "w[{i}][{c}] off the edges");
                }
            }
        }
        let rho = j.rho.expect("radius computed at this order");
        assert!(rho < 1.0, "rho {rho}");
        let cl =
            crate::math::analysis::ClosedLoop::new(j.W.clone(), sc.system.F(), sc.system.Dbar.clone(), j.K.clone())
                .unwrap();
        assert_eq!(cl.rho_augmented(&sc.system.delays).unwrap(), rho);
        assert!(j.predicted_mse < j.start_mse, "{} vs {}", j.predicted_mse, j.start_mse);
        let again = MsePredictor::with_weights(&sc.system, &sc.system.delays, &j.W).unwrap().predict(&j.K).unwrap().mse;
        assert!((again / j.predicted_mse - 1.0).abs() < 1e-12);
        assert!(j.iterations <= 25 && (j.stop != StopRule::IterationCap || j.iterations == 25));
    }
}
