//! Local filtering without consensus: every sensor runs its own Kalman filter on its own
//! measurement `y_i = H_i x + nu_i` (eq. 7) and never hears from its neighbours. We chose the
//! local Kalman filter (the best a lone sensor can do with its data) over the consensus filter
//! with `W = I`. With two neighbours `H_i` has position rank 2: the position along
//! `(p_{j1} - p_i) x (p_{j2} - p_i)` is never measured, `(F, H_i)` is not detectable (PBH at
//! `lambda = 1`), and that direction's error grows without bound with the random-walk velocity.
//! That is the point of the baseline: consensus is what makes the target observable.

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};

use super::{initial_covariance, BaselineError, Kalman, GQG};
use crate::math::linalg::numerical_rank;
use crate::math::system::System;

/// Whether `(F, H_i)` is detectable: PBH rank of `[F - I; H_i]` (`F`'s only eigenvalue is 1).
pub fn locally_detectable(F: &Matrix6<f64>, H: &DMatrix<f64>) -> bool {
    let mut S = DMatrix::zeros(6 + H.nrows(), 6);
    for r in 0..6 {
        for c in 0..6 {
            S[(r, c)] = F[(r, c)] - if r == c { 1.0 } else { 0.0 };
        }
    }
    S.view_mut((6, 0), (H.nrows(), 6)).copy_from(H);
    numerical_rank(&S, 1e-9) == 6
}

/// Every sensor's local KF over one trial; returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_local(sys: &System, y: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    let F = sys.F();
    let gqg = GQG(sys);
    let n = sys.n();
    let P0 = initial_covariance(sys);
    let R: Vec<DMatrix<f64>> =
        sys.H.iter().map(|H| DMatrix::identity(H.nrows(), H.nrows()) * (sys.sigma_r * sys.sigma_r)).collect();
    let mut kf: Vec<Kalman> = (0..n).map(|_| Kalman { x: sys.xhat_0, P: P0 }).collect();
    let mut out = Vec::with_capacity(y.len() + 1);
    out.push(vec![sys.xhat_0; n]);
    for (k0, yk) in y.iter().enumerate() {
        let mut xs = Vec::with_capacity(n);
        for i in 0..n {
            let f = &mut kf[i];
            f.predict(&F, &gqg);
            let nu = DVector::from_column_slice(&yk[i]) - &sys.H[i] * DVector::from_column_slice(f.x.as_slice());
            f.update(&sys.H[i], &R[i], &nu).ok_or(BaselineError::Singular { what: "local KF", step: k0 + 1 })?;
            if f.x.iter().any(|v| !v.is_finite()) {
                return Err(BaselineError::NotFinite { what: "local KF", step: k0 + 1 });
            }
            xs.push(f.x);
        }
        out.push(xs);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::scenario::Overrides;
    use crate::run::scenario::Scenario;

    /// On the paper's 6-cycle every sensor has two neighbours: H_i has position rank 2 and no
    /// sensor can track the target alone.
    #[test]
    fn two_neighbour_sensor_is_not_detectable_alone() {
        let sc = Scenario::load(None, &Overrides::default()).unwrap();
        for H in &sc.system.H {
            assert_eq!(numerical_rank(H, 1e-9), 2);
            assert!(!locally_detectable(&sc.system.F(), H));
        }
        let all = crate::math::baselines::centralized_kf::CentralizedKf::new(&sc.system);
        assert!(locally_detectable(&sc.system.F(), all.H()));
    }
}
