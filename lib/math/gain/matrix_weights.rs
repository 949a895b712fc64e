//! Matrix consensus weights designed jointly with the gains (the filter runs
//! them from a gains file that carries them, [`crate::math::filter`] and
//! [`crate::math::gain::GainsFile::matrix_weights`]; `design --weights matrix`, `compare`'s
//! `consensus_matrix_weights`).
//!
//! Each link carries a `6 x 6` block `W_ij` (rows summing to the identity:
//! `W_ii = I - sum_{j != i} W_ij`), the predicted MSE is that of
//! [`crate::math::prediction::MsePredictor::predict_matrix`], and BFGS
//! ([`super::bfgs::minimise`]) moves the free blocks `W_ij`, `j != i`, and the first 3 columns
//! of every `K_i` (scaled as in [`super::optimal`]) with the exact reverse-mode gradient. An
//! iterate is accepted only if it lowers the objective and the dense spectral radius of the
//! homogeneous error recursion (its minimal realisation,
//! [`crate::math::prediction::MsePredictor::augmented_matrix_weights`]) is below 1: every iterate is
//! certified stable. For small networks ([`Evaluation::Dense`]: the dense radius and a dense
//! quasi-Newton matrix); for large ones [`Evaluation::Sparse`] evaluates the factored prediction,
//! sums the exact gradient over column batches
//! ([`MsePredictor::mse_and_gradients_matrix_batched`]), certifies every iterate by the
//! Krylov-Schur radius of the block-sparse step operator and runs L-BFGS
//! ([`design_matrix_weights_from`]).
#![allow(non_snake_case)]

use std::time::Instant;

use nalgebra::{DMatrix, DVector, Matrix6};

use crate::math::network::Delays;
use crate::math::prediction::{FactoredOptions, MsePredictor};
use crate::math::system::{MatrixWeights, System};

use super::bfgs::{minimise, BfgsOptions, CertifiedObjective, StopRule};
use super::params::GainParams;
use super::weights::JointOptions;
use super::GainError;

/// The designed matrix weights and gains with the facts of the design.
#[derive(Debug, Clone)]
pub struct MatrixWeightDesign {
    pub K: Vec<Matrix6<f64>>,
    /// Per sensor, its links in [`MsePredictor::links_of`] order (self first).
    pub W: MatrixWeights,
    pub predicted_mse: f64,
    pub start_mse: f64,
    /// Spectral radius of the final homogeneous error recursion (dense or Krylov-Schur, as the
    /// evaluation).
    pub rho: f64,
    pub iterations: usize,
    pub evaluations: usize,
    pub stop: StopRule,
    pub relative_gradient: f64,
    pub seconds: f64,
}

/// How the design evaluates, differentiates and certifies its iterates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Evaluation {
    /// The impulse response in one store, the dense radius of the minimal realisation, BFGS.
    Dense,
    /// The factored prediction, the gradient by column batches of at most `max_store_bytes`,
    /// the sparse (Krylov-Schur) radius, L-BFGS with `memory` pairs.
    Sparse { max_store_bytes: usize, memory: usize },
}

/// The sparse evaluation gives up on a trial point whose impulse response needs more than this
/// many times the horizon of the best point so far (such a point lies much nearer the unit
/// circle and is rejected as not finite, so the line search backs off): without it one trial
/// step of L-BFGS on geo100 ran the impulse response towards its 400,000-step cap for minutes.
pub const HORIZON_FACTOR: usize = 4;

impl Evaluation {
    /// The sparse evaluation with batches of at most 256 MiB and 12 L-BFGS pairs.
    pub const SPARSE: Evaluation = Evaluation::Sparse { max_store_bytes: 256 << 20, memory: 12 };
}

struct Problem {
    p: MsePredictor,
    /// The predictor with whitened measurement factors, for the batched gradient.
    reduced: MsePredictor,
    /// The factored prediction's step cap ([`HORIZON_FACTOR`] x the best point's horizon).
    horizon_cap: usize,
    /// The lowest predicted MSE evaluated so far.
    best_mse: f64,
    mode: Evaluation,
    /// The gains' part of the parameters, first.
    params: GainParams,
    links: Vec<usize>,
    evaluations: usize,
}

impl Problem {
    fn nk(&self) -> usize {
        self.params.len()
    }

    fn pack(&self, K: &[Matrix6<f64>], W: &MatrixWeights) -> DVector<f64> {
        let mut th = vec![0.0; self.nk()];
        th.reserve(36 * self.links.iter().map(|l| l - 1).sum::<usize>());
        self.params.pack_into(K, &mut th);
        for row in W {
            for Wl in &row[1..] {
                th.extend_from_slice(Wl.as_slice());
            }
        }
        DVector::from_vec(th)
    }

    fn unpack(&self, th: &DVector<f64>) -> (Vec<Matrix6<f64>>, MatrixWeights) {
        let n = self.params.n();
        let K = self.params.unpack(th.as_slice());
        let mut at = self.nk();
        let mut W = Vec::with_capacity(n);
        for &len in &self.links {
            let mut row = vec![Matrix6::identity()];
            for _ in 1..len {
                let Wl = Matrix6::from_column_slice(&th.as_slice()[at..at + 36]);
                at += 36;
                row[0] -= Wl;
                row.push(Wl);
            }
            W.push(row);
        }
        (K, W)
    }
}

impl CertifiedObjective for Problem {
    type Point = (Vec<Matrix6<f64>>, MatrixWeights, usize);

    fn value(&mut self, th: &DVector<f64>) -> Result<Option<(f64, Self::Point)>, GainError> {
        let (K, W) = self.unpack(th);
        self.evaluations += 1;
        let r = match self.mode {
            Evaluation::Dense => self.p.predict_matrix(&K, &W).ok().map(|r| (r.mse, r.horizon)),
            Evaluation::Sparse { .. } => self
                .p
                .predict_factored_matrix(
                    &K,
                    &W,
                    FactoredOptions { tol: 1e-9, max_steps: self.horizon_cap, ..Default::default() },
                )
                .ok()
                .map(|r| (r.mse, r.horizon)),
        };
        if let Some((mse, h)) = r {
            if mse < self.best_mse {
                let cap = if self.best_mse.is_finite() { self.horizon_cap } else { 0 };
                self.horizon_cap = cap.max(HORIZON_FACTOR * h).min(FactoredOptions::default().max_steps);
                self.best_mse = mse;
            }
        }
        Ok(r.map(|(mse, h)| (mse, (K, W, h))))
    }

    fn certified(&mut self, pt: &Self::Point) -> Result<bool, GainError> {
        match self.mode {
            Evaluation::Dense => {
                let A = self.p.augmented_matrix_weights(&pt.0, &pt.1)?;
                Ok(crate::math::linalg::spectral_radius(&A)? < 1.0)
            }
            Evaluation::Sparse { .. } => Ok(self.p.step_operator_matrix(&pt.0, &pt.1)?.spectral_radius()?.rho < 1.0),
        }
    }

    fn gradient(&mut self, pt: &Self::Point) -> Result<DVector<f64>, GainError> {
        let (_, gK, gW) = match self.mode {
            Evaluation::Dense => self.p.mse_and_gradients_matrix(&pt.0, &pt.1, pt.2)?,
            Evaluation::Sparse { max_store_bytes, .. } => {
                self.reduced.mse_and_gradients_matrix_batched(&pt.0, &pt.1, pt.2, max_store_bytes)?
            }
        };
        let mut g = vec![0.0; self.nk()];
        self.params.gradient_into(&gK, &mut g);
        for row in &gW {
            for Gl in &row[1..] {
                g.extend_from_slice((Gl - row[0]).as_slice());
            }
        }
        Ok(DVector::from_vec(g))
    }
}

/// Designs matrix weights and gains for the delays `d` from the scalar weights `W0` (`w_ij I`)
/// and the gains `K0` (e.g. the joint scalar design's optimum).
pub fn design_matrix_weights(
    sys: &System,
    d: &Delays,
    K0: &[Matrix6<f64>],
    W0: &DMatrix<f64>,
    opts: JointOptions,
    progress: impl FnMut(usize, f64),
) -> Result<MatrixWeightDesign, GainError> {
    let p = MsePredictor::with_weights(sys, d, W0)?;
    let Wm = p.scalar_weights_as_matrices();
    design_matrix_weights_from(sys, d, K0, &Wm, opts, Evaluation::Dense, progress)
}

/// [`design_matrix_weights`] from matrix weights `W0` (rows summing to `I`, in
/// [`MsePredictor::links_of`] order), evaluated as `mode` says.
pub fn design_matrix_weights_from(
    sys: &System,
    d: &Delays,
    K0: &[Matrix6<f64>],
    W0: &MatrixWeights,
    opts: JointOptions,
    mode: Evaluation,
    mut progress: impl FnMut(usize, f64),
) -> Result<MatrixWeightDesign, GainError> {
    let t0 = Instant::now();
    let p = MsePredictor::with_delays(sys, d)?;
    let links = (0..sys.n()).map(|i| p.links_of(i).len()).collect();
    let reduced = p.reduced();
    let mut pb = Problem {
        p,
        reduced,
        mode,
        params: GainParams::new(&sys.Dbar),
        links,
        evaluations: 0,
        horizon_cap: 400_000,
        best_mse: f64::INFINITY,
    };
    let th = pb.pack(K0, W0);
    let Some((J, pt)) = pb.value(&th)? else {
        return Err(GainError::Design("the matrix-weight design's start has no finite predicted MSE".into()));
    };
    if !pb.certified(&pt)? {
        return Err(GainError::Design("the matrix-weight design's start is not certified stable".into()));
    }
    let bfgs = BfgsOptions {
        max_iterations: opts.max_iterations,
        grad_tol: opts.grad_tol,
        rel_tol: opts.rel_tol,
        small_steps: opts.small_steps,
        restart_on_failure: true,
        memory: match mode {
            Evaluation::Dense => None,
            Evaluation::Sparse { memory, .. } => Some(memory),
        },
    };
    let r = minimise(&mut pb, th, J, pt, bfgs, &mut progress)?;
    let (K, W, _) = r.point;
    let rho = match mode {
        Evaluation::Dense => crate::math::linalg::spectral_radius(&pb.p.augmented_matrix_weights(&K, &W)?)?,
        Evaluation::Sparse { .. } => pb.p.step_operator_matrix(&K, &W)?.spectral_radius()?.rho,
    };
    Ok(MatrixWeightDesign {
        K,
        W,
        predicted_mse: r.J,
        start_mse: J,
        rho,
        iterations: r.iterations,
        evaluations: pb.evaluations,
        stop: r.stop,
        relative_gradient: r.g.amax() / r.J,
        seconds: t0.elapsed().as_secs_f64(),
    })
}
