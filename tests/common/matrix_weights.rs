//! Non-scalar matrix consensus weights shared by the matrix-weight tests.
#![allow(non_snake_case, dead_code)]

use delaytrack::math::prediction::{MatrixWeights, MsePredictor};
use nalgebra::Matrix6;

/// The predictor's scalar weights `w_ij I` with `s` times a velocity-to-position entry
/// (0.03 to 0.09), a cross-axis entry (-0.02 l) and a velocity entry (0.05) added to every
/// neighbour block, each row still summing to `I` through `W_ii = I - sum_j W_ij`.
pub fn perturbed(p: &MsePredictor, s: f64) -> MatrixWeights {
    let mut W = p.scalar_weights_as_matrices();
    for (i, row) in W.iter_mut().enumerate() {
        let mut sum = Matrix6::zeros();
        for (l, Wl) in row.iter_mut().enumerate().skip(1) {
            Wl[(0, 3)] += s * 0.03 * (1 + (i + l) % 3) as f64;
            Wl[(1, 0)] -= s * 0.02 * l as f64;
            Wl[(4, 4)] += s * 0.05;
            sum += *Wl;
        }
        row[0] = Matrix6::identity() - sum;
    }
    W
}
