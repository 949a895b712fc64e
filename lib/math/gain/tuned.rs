//! The `tuned` gain: a two-parameter block-diagonal family certified by the exact augmented
//! spectral radius (docs/design.md §4: a certificate must come from the augmented closed loop).
//!
//! `K_i(a, b) = [[a I3, 0], [b I3, 0]] / lambda_max(H_i^T H_i)`: a position gain `a` and a velocity
//! gain `b` per sensor, normalised by the strongest direction of the sensor's own geometry. The
//! pair minimising `rho` of the augmented closed loop for the scenario's delays is found by a
//! log-grid scan followed by a compass search.

use nalgebra::{DMatrix, Matrix6, SymmetricEigen};

use crate::math::analysis::{AnalysisError, ClosedLoop};
use crate::math::network::Delays;

/// The tuned gains with the radius that certifies them.
#[derive(Debug, Clone)]
pub struct TunedDesign {
    pub K: Vec<Matrix6<f64>>,
    pub a: f64,
    pub b: f64,
    /// Spectral radius of the augmented closed loop for the delays designed for.
    pub rho: f64,
    pub evaluations: usize,
}

/// The family member `K_i(a, b)`.
pub fn family(Dbar: &[Matrix6<f64>], a: f64, b: f64) -> Vec<Matrix6<f64>> {
    Dbar.iter()
        .map(|D| {
            let M = D.fixed_view::<3, 3>(0, 0).into_owned();
            let lmax = SymmetricEigen::new(M).eigenvalues.max().max(f64::MIN_POSITIVE);
            let mut K = Matrix6::zeros();
            for c in 0..3 {
                K[(c, c)] = a / lmax;
                K[(c + 3, c)] = b / lmax;
            }
            K
        })
        .collect()
}

/// Chooses `(a, b)` minimising the worst augmented spectral radius over `delay_sets`.
pub fn design(
    W: &DMatrix<f64>,
    F: &Matrix6<f64>,
    Dbar: &[Matrix6<f64>],
    delay_sets: &[&Delays],
    mut progress: impl FnMut(usize),
) -> Result<TunedDesign, AnalysisError> {
    let mut evaluations = 0;
    let mut eval = |la: f64, lb: f64| -> Result<f64, AnalysisError> {
        let K = family(Dbar, la.exp(), lb.exp());
        let cl = ClosedLoop::new(W.clone(), *F, Dbar.to_vec(), K)?;
        let mut worst: f64 = 0.0;
        for d in delay_sets {
            worst = worst.max(cl.rho_augmented(d)?);
        }
        evaluations += 1;
        progress(evaluations);
        Ok(worst)
    };
    // coarse log grid: a in [0.02, 1.5], b in [0.005, 2]
    let grid_a: Vec<f64> = (0..6).map(|s| (0.02f64).ln() + s as f64 * ((1.5f64).ln() - (0.02f64).ln()) / 5.0).collect();
    let grid_b: Vec<f64> =
        (0..6).map(|s| (0.005f64).ln() + s as f64 * ((2.0f64).ln() - (0.005f64).ln()) / 5.0).collect();
    let mut best = (f64::INFINITY, 0.0, 0.0);
    for &la in &grid_a {
        for &lb in &grid_b {
            let r = eval(la, lb)?;
            if r < best.0 {
                best = (r, la, lb);
            }
        }
    }
    // compass search in log space
    let mut step = 0.5 * ((1.5f64).ln() - (0.02f64).ln()) / 5.0;
    while step > 0.01 {
        let (r0, la, lb) = best;
        let mut improved = false;
        for (da, db) in [(step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step)] {
            let r = eval(la + da, lb + db)?;
            if r < best.0 {
                best = (r, la + da, lb + db);
                improved = true;
            }
        }
        if !improved || best.0 >= r0 {
            step *= 0.5;
        }
    }
    let (rho, la, lb) = best;
    Ok(TunedDesign { K: family(Dbar, la.exp(), lb.exp()), a: la.exp(), b: lb.exp(), rho, evaluations })
}
