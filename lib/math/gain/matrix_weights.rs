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
//! certified stable. For small networks (the dense radius).
#![allow(non_snake_case)]

use std::time::Instant;

use nalgebra::{DMatrix, DVector, Matrix6};

use crate::math::network::Delays;
use crate::math::prediction::MsePredictor;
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
    /// Dense spectral radius of the final homogeneous error recursion.
    pub rho: f64,
    pub iterations: usize,
    pub evaluations: usize,
    pub stop: StopRule,
    pub relative_gradient: f64,
    pub seconds: f64,
}

struct Problem {
    p: MsePredictor,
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
        Ok(self.p.predict_matrix(&K, &W).ok().map(|r| (r.mse, (K, W, r.horizon))))
    }

    fn certified(&mut self, pt: &Self::Point) -> Result<bool, GainError> {
        let A = self.p.augmented_matrix_weights(&pt.0, &pt.1)?;
        Ok(crate::math::linalg::spectral_radius(&A)? < 1.0)
    }

    fn gradient(&mut self, pt: &Self::Point) -> Result<DVector<f64>, GainError> {
        let (_, gK, gW) = self.p.mse_and_gradients_matrix(&pt.0, &pt.1, pt.2)?;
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
    mut progress: impl FnMut(usize, f64),
) -> Result<MatrixWeightDesign, GainError> {
    let t0 = Instant::now();
    let p = MsePredictor::with_weights(sys, d, W0)?;
    let links = (0..sys.n()).map(|i| p.links_of(i).len()).collect();
    let Wm = p.scalar_weights_as_matrices();
    let mut pb = Problem { p, params: GainParams::new(&sys.Dbar), links, evaluations: 0 };
    let th = pb.pack(K0, &Wm);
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
    };
    let r = minimise(&mut pb, th, J, pt, bfgs, &mut progress)?;
    let (K, W, _) = r.point;
    let A = pb.p.augmented_matrix_weights(&K, &W)?;
    let rho = crate::math::linalg::spectral_radius(&A)?;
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
