//! The `tuned` gain: a two-parameter block-diagonal family certified by the exact augmented
//! spectral radius (docs/design.md §4: a certificate must come from the augmented closed loop).
//!
//! `K_i(a, b) = [[a I3, 0], [b I3, 0]] / lambda_max(H_i^T H_i)`: a position gain `a` and a velocity
//! gain `b` per sensor, normalised by the strongest direction of the sensor's own geometry. The
//! pair minimising `rho` of the augmented closed loop for the scenario's delays is found by a
//! log-grid scan followed by a compass search.
//!
//! Only a candidate that beats the best radius so far matters, so on a large augmented loop
//! (order above [`PRUNE_ORDER`], few sensors) a candidate is first tested by one
//! argument-principle count at just above that radius: roots outside mean the candidate is
//! worse and it is dropped without its dense eigen-solve (one count costs a few percent of the
//! solve). The kept candidates get the same dense radius as before, so the search takes the
//! same steps and returns the same gains.

use std::collections::HashMap;

use nalgebra::{DMatrix, Matrix6, SymmetricEigen};

use crate::math::analysis::{AnalysisError, ClosedLoop, COUNT_MAX_DIM};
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

/// Above this minimal augmented order a candidate is first tested by a root count
/// ([`beyond`]); below it the dense radius is cheap enough on its own.
pub const PRUNE_ORDER: usize = 300;

/// The count is taken this much (relative) above the radius to beat, so that a candidate whose
/// radius ties with it is not decided by a root on the counting circle.
const PRUNE_MARGIN: f64 = 1e-6;

/// Whether the augmented radius of `cl` for `d` is certainly above `radius`: some root lies
/// outside the circle of radius `radius (1 + PRUNE_MARGIN)`. `false` when that is not known (a
/// small or many-sensor loop, where the count is not the cheaper test, or an unresolved count).
fn beyond(cl: &ClosedLoop, d: &Delays, radius: f64) -> bool {
    if !radius.is_finite() || 6 * cl.n() > COUNT_MAX_DIM || cl.minimal_order(d) <= PRUNE_ORDER {
        return false;
    }
    matches!(cl.count_roots_outside(&cl.delay_blocks(d), radius * (1.0 + PRUNE_MARGIN)), Ok(c) if c > 0)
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
    // radii already solved, by the bits of (ln a, ln b): the compass search comes back to points
    let mut solved: HashMap<(u64, u64), f64> = HashMap::new();
    // The worst radius of the candidate `(ln a, ln b)`, or infinity when it is certainly above
    // `to_beat` (a candidate the search would not take).
    let mut eval = |la: f64, lb: f64, to_beat: f64| -> Result<f64, AnalysisError> {
        evaluations += 1;
        progress(evaluations);
        let key = (la.to_bits(), lb.to_bits());
        if let Some(&r) = solved.get(&key) {
            return Ok(r);
        }
        let K = family(Dbar, la.exp(), lb.exp());
        let cl = ClosedLoop::new(W.clone(), *F, Dbar.to_vec(), K)?;
        if delay_sets.iter().any(|d| beyond(&cl, d, to_beat)) {
            return Ok(f64::INFINITY);
        }
        let mut worst: f64 = 0.0;
        for d in delay_sets {
            worst = worst.max(cl.rho_augmented(d)?);
        }
        solved.insert(key, worst);
        Ok(worst)
    };
    // coarse log grid: a in [0.02, 1.5], b in [0.005, 2]
    let grid_a: Vec<f64> = (0..6).map(|s| (0.02f64).ln() + s as f64 * ((1.5f64).ln() - (0.02f64).ln()) / 5.0).collect();
    let grid_b: Vec<f64> =
        (0..6).map(|s| (0.005f64).ln() + s as f64 * ((2.0f64).ln() - (0.005f64).ln()) / 5.0).collect();
    let mut best = (f64::INFINITY, 0.0, 0.0);
    for &la in &grid_a {
        for &lb in &grid_b {
            let r = eval(la, lb, best.0)?;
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
            let r = eval(la + da, lb + db, best.0)?;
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
