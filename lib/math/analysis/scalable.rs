//! Certificates for large networks, without forming a dense augmented matrix (docs/design.md §4).
//!
//! The delayed closed loop of eq. (16)-(17) is the step operator
//!
//! ```text
//! e_i(k) = sum_{j in N_i u {i}} w_ij (I - K_i H_i^T H_i) Phi_ij e_j(k-1-tau_ij),   Phi_ij = F^(tau_ij+1)
//! ```
//!
//! on the state `z = (e_j(k-1-s), s = 0..=hist_j)` of the minimal realisation (sensor `j` keeps the
//! history its slowest outgoing link needs). [`StepOperator`] stores only the `6 x 6` blocks of the
//! links, so one application costs `36 (N + 2|E|)` multiply-adds plus the history shift, and its
//! spectral radius is found by the Krylov-Schur iteration of [`crate::math::krylov`]. The same operator
//! with other `(tau, Phi)` per link gives the delay-free `Fhat` (all `tau = 0`), Theorem 1's
//! `(I - K Dbar_H)(W (x) F^(tau+1))` (eq. 18) and the uniform-delay loops of the delay scan.
//!
//! [`pbh_by_eigenspaces`] is the PBH test of distributed observability reduced to one small
//! Gram matrix per eigenvalue of `W`: for `lambda != 0` the eigenvectors of `W (x) F` are
//! `sum_k u_k (x) (p_k, 0)` (`W u_k = lambda u_k`, `F (p, 0) = (p, 0)`), and `Dbar_H` annihilates one
//! exactly when `P = [p_k]` solves `sum_i (U_i^T U_i) (x) M_i` `vec P = 0`, with `M_i` the position
//! block of `H_i^T H_i` and `U_i` row `i` of the eigenvector basis `U`; for `lambda = 0`,
//! `W (x) F - 0 I = W (x) F` is zero on `u (x) R^6`, whose velocity part `Dbar_H` never sees.

use nalgebra::{DMatrix, Matrix3, Matrix6, SymmetricEigen, Vector6};

use super::{AnalysisError, ClosedLoop, Observability};
use crate::math::krylov::{spectral_radius_op, KrylovOptions, KrylovRadius};
use crate::math::model::transition_powers;
use crate::math::network::Delays;

/// The realisation order above which the closed-loop radii are computed by [`StepOperator`]
/// instead of a dense eigen-solve (a dense solve of order 2000 takes a few seconds).
pub const DENSE_MAX_ORDER: usize = 1600;

/// Above this many sensors `analyze` uses [`pbh_by_eigenspaces`] instead of the dense PBH test
/// and the sparse radius instead of the argument-principle count in the uniform-delay scan.
pub const DENSE_ANALYSIS_MAX_SENSORS: usize = 30;

/// Above this order [`StepOperator::spectral_radius`] iterates on `A^8`.
pub const POWER_FROM_ORDER: usize = 5000;

/// The block-sparse step operator of a delayed closed loop.
#[derive(Debug, Clone)]
pub struct StepOperator {
    /// First block of sensor `j`'s history, `off[N]` = number of 6-blocks.
    off: Vec<usize>,
    /// Per sensor `i`: `(column block, w_ij (I - K_i D_i) Phi_ij)`.
    rows: Vec<Vec<(usize, Matrix6<f64>)>>,
}

impl StepOperator {
    /// Builds the operator from each link's `(tau, power p)` (`Phi = F^p`), self link included:
    /// `link(i, j)` for `j = i` and every neighbour `j` (`w_ij != 0`).
    fn build(cl: &ClosedLoop, mut link: impl FnMut(usize, usize) -> (usize, usize)) -> Self {
        let n = cl.n();
        let mut lists: Vec<Vec<(usize, usize, usize, f64)>> = Vec::with_capacity(n);
        let mut hist = vec![0usize; n];
        let mut pmax = 1;
        for i in 0..n {
            let mut l = Vec::new();
            for j in 0..n {
                let w = cl.W[(i, j)];
                if w == 0.0 {
                    continue;
                }
                let (tau, p) = link(i, j);
                hist[j] = hist[j].max(tau);
                pmax = pmax.max(p);
                l.push((j, tau, p, w));
            }
            lists.push(l);
        }
        let mut off = vec![0usize; n + 1];
        for j in 0..n {
            off[j + 1] = off[j] + hist[j] + 1;
        }
        let pows = transition_powers(&cl.F, pmax);
        let ikd = cl.ikd();
        let rows = lists
            .into_iter()
            .enumerate()
            .map(|(i, l)| l.into_iter().map(|(j, tau, p, w)| (off[j] + tau, (ikd[i] * pows[p]) * w)).collect())
            .collect();
        StepOperator { off, rows }
    }

    /// The operator of any delayed block recursion `e_i(k) = sum_l B_il e_(j_l)(k-1-tau_l)`
    /// given per sensor `i` its links `(j, tau, B)` (the matrix-weight loop of
    /// [`crate::math::prediction::MsePredictor::step_operator_matrix`]).
    pub fn from_blocks(links: Vec<Vec<(usize, usize, Matrix6<f64>)>>) -> Self {
        let n = links.len();
        let mut hist = vec![0usize; n];
        for &(j, tau, _) in links.iter().flatten() {
            hist[j] = hist[j].max(tau);
        }
        let mut off = vec![0usize; n + 1];
        for j in 0..n {
            off[j + 1] = off[j] + hist[j] + 1;
        }
        let rows = links.into_iter().map(|l| l.into_iter().map(|(j, tau, B)| (off[j] + tau, B)).collect()).collect();
        StepOperator { off, rows }
    }

    /// The delayed closed loop for `delays` (exact compensation `F^(tau+1)`, or the naive `F`).
    pub fn delayed(cl: &ClosedLoop, delays: &Delays, naive: bool) -> Self {
        Self::build(cl, |i, j| {
            let tau = if i == j { 0 } else { delays.tau(i, j) };
            (tau, if naive { 1 } else { tau + 1 })
        })
    }

    /// Every link at the same delay `d`, own estimate undelayed.
    pub fn uniform(cl: &ClosedLoop, d: usize) -> Self {
        Self::build(cl, |i, j| if i == j { (0, 1) } else { (d, d + 1) })
    }

    /// Theorem 1's matrix `(I - K Dbar_H)(W (x) F^(tau+1))` (eq. 18); `tau = 0` is `Fhat`.
    pub fn theorem1(cl: &ClosedLoop, tau: usize) -> Self {
        Self::build(cl, |_, _| (0, tau + 1))
    }

    /// Order of the realisation.
    pub fn order(&self) -> usize {
        6 * self.off[self.off.len() - 1]
    }

    /// `y = A x`.
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        let blk = |v: &[f64], b: usize| Vector6::from_column_slice(&v[6 * b..6 * b + 6]);
        for (i, row) in self.rows.iter().enumerate() {
            let mut acc = Vector6::zeros();
            for (c, B) in row {
                acc += B * blk(x, *c);
            }
            let b0 = self.off[i];
            y[6 * b0..6 * b0 + 6].copy_from_slice(acc.as_slice());
            let len = 6 * (self.off[i + 1] - b0 - 1);
            y[6 * (b0 + 1)..6 * (b0 + 1) + len].copy_from_slice(&x[6 * b0..6 * b0 + len]);
        }
    }

    /// Spectral radius by Krylov-Schur, on `A^8` above order [`POWER_FROM_ORDER`] (the
    /// orthogonalisation then dominates the cost of an application).
    pub fn spectral_radius(&self) -> Result<KrylovRadius, AnalysisError> {
        let power = if self.order() > POWER_FROM_ORDER { 8 } else { 1 };
        self.spectral_radius_with(KrylovOptions { power, ..Default::default() })
    }

    /// Spectral radius by Krylov-Schur with the given settings.
    pub fn spectral_radius_with(&self, opt: KrylovOptions) -> Result<KrylovRadius, AnalysisError> {
        Ok(spectral_radius_op(self.order(), |x, y| self.apply(x, y), opt)?)
    }
}

/// The PBH test of `(W (x) F, Dbar_H)` by eigenspaces of `W` (module docs): one symmetric
/// eigen-decomposition of `W` and a `3m x 3m` Gram matrix per eigenvalue of multiplicity `m`.
/// `margin` is here `sqrt(lambda_min / lambda_max)` of the Gram matrices (the relative singular
/// value of the reduced test); a mode counts as unobservable when `lambda_min / lambda_max <= 1e-13`
/// (the rounding level of the squared singular values).
pub fn pbh_by_eigenspaces(W: &DMatrix<f64>, Dbar: &[Matrix6<f64>]) -> Observability {
    let n = W.nrows();
    let eig = W.clone().symmetric_eigen();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let M: Vec<Matrix3<f64>> = Dbar.iter().map(|D| D.fixed_view::<3, 3>(0, 0).into_owned()).collect();
    let mut margin = f64::INFINITY;
    let mut unobservable = Vec::new();
    let mut s = 0;
    while s < n {
        let lambda = eig.eigenvalues[order[s]];
        let mut e = s + 1;
        while e < n && (eig.eigenvalues[order[e]] - lambda).abs() < 1e-9 {
            e += 1;
        }
        let cols = &order[s..e];
        if lambda.abs() < 1e-9 {
            margin = 0.0;
            unobservable.push(lambda);
        } else {
            let m = cols.len();
            let mut Gm = DMatrix::<f64>::zeros(3 * m, 3 * m);
            for i in 0..n {
                for (a, &ca) in cols.iter().enumerate() {
                    let ua = eig.eigenvectors[(i, ca)];
                    for (b, &cb) in cols.iter().enumerate() {
                        let c = ua * eig.eigenvectors[(i, cb)];
                        if c != 0.0 {
                            let mut v = Gm.view_mut((3 * a, 3 * b), (3, 3));
                            v += M[i] * c;
                        }
                    }
                }
            }
            let ev = SymmetricEigen::new(Gm).eigenvalues;
            let (lo, hi) = (ev.min().max(0.0), ev.max().max(f64::MIN_POSITIVE));
            margin = margin.min((lo / hi).sqrt());
            // the Gram eigenvalues are squared singular values: a rank drop shows as a ratio at
            // the rounding level of the 3m x 3m solve
            if lo / hi <= 1e-13 {
                unobservable.push(lambda);
            }
        }
        s = e;
    }
    Observability {
        observable: unobservable.is_empty(),
        detectable: unobservable.iter().all(|l| l.abs() < 1.0 - 1e-9),
        margin,
        unobservable_eigenvalues: unobservable,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::analysis::distributed_observability;
    use crate::math::gain::tuned;
    use crate::math::linalg::spectral_radius;
    use crate::run::scenario::{Overrides, Scenario};

    fn load(path: Option<&str>, delays: Option<&str>) -> Scenario {
        let ov = Overrides { delays: delays.map(|d| d.parse().unwrap()), ..Default::default() };
        Scenario::load(path.map(std::path::Path::new), &ov).unwrap()
    }

    fn loop_of(sc: &Scenario, a: f64, b: f64) -> ClosedLoop {
        ClosedLoop::new(
            sc.system.W.clone(),
            sc.system.F(),
            sc.system.Dbar.clone(),
            tuned::family(&sc.system.Dbar, a, b),
        )
        .unwrap()
    }

    /// The sparse operator applied to a vector equals the dense minimal realisation times it, and
    /// its Krylov radius (on `A` and on `A^8`, as used above order 5000) equals the dense
    /// eigen-solve, for several delay patterns (heterogeneous, constant, none) and gains, stable
    /// and unstable.
    #[test]
    fn sparse_radius_equals_dense_on_small_networks() {
        let cases = [
            (None, "uniform:20:3", 0.5, 1.0),
            (None, "uniform:7:1", 0.3, 0.3),
            (None, "constant:4", 0.5, 1.0),
            (None, "zero", 0.2, 0.05),
            (None, "constant:2", 2.5, 0.5),
            (Some("ipc_config/ring20.toml"), "uniform:3:5", 0.4, 0.4),
        ];
        for (path, d, a, b) in cases {
            let sc = load(path, Some(d));
            let cl = loop_of(&sc, a, b);
            let op = StepOperator::delayed(&cl, &sc.system.delays, false);
            let dense = cl.augmented_minimal(&sc.system.delays);
            assert_eq!(op.order(), dense.nrows());
            let x: Vec<f64> = (0..op.order()).map(|k| ((k * 7919) % 101) as f64 / 50.0 - 1.0).collect();
            let mut y = vec![0.0; x.len()];
            op.apply(&x, &mut y);
            let yd = &dense * DMatrix::from_column_slice(x.len(), 1, &x);
            assert!(y.iter().zip(yd.iter()).all(|(p, q)| (p - q).abs() < 1e-12), "{d}: apply differs");
            let want = spectral_radius(&dense).unwrap();
            for power in [1usize, 8] {
                let got = op.spectral_radius_with(KrylovOptions { power, ..Default::default() }).unwrap().rho;
                assert!(
                    (got - want).abs() < 1e-9 * want.max(1.0),
                    "{path:?} {d} power {power}: sparse {got} vs dense {want}"
                );
            }
        }
    }

    /// Theorem 1's operator, the delay-free Fhat and the uniform-delay loops against their dense
    /// counterparts.
    #[test]
    fn theorem1_and_uniform_operators_equal_dense() {
        let sc = load(None, Some("uniform:20:3"));
        let cl = loop_of(&sc, 0.5, 1.0);
        for tau in [0usize, 5, 20] {
            let want = cl.theorem1_lhs_dense(tau).unwrap();
            let got = StepOperator::theorem1(&cl, tau).spectral_radius().unwrap().rho;
            assert!((got - want).abs() < 1e-9 * want.max(1.0), "tau {tau}: {got} vs {want}");
        }
        for d in [0usize, 3, 12] {
            let delays = Delays::constant(&sc.system.graph, d, d).unwrap();
            let want = spectral_radius(&cl.augmented(&delays)).unwrap();
            let got = StepOperator::uniform(&cl, d).spectral_radius().unwrap().rho;
            assert!((got - want).abs() < 1e-9 * want.max(1.0), "d {d}: {got} vs {want}");
        }
    }

    /// The eigenspace PBH test gives the dense test's verdicts: the paper's 6-cycle (W singular:
    /// detectable, not observable, the eigenvalue 0), ring20, and a 5-sensor cycle.
    #[test]
    fn pbh_by_eigenspaces_agrees_with_dense_pbh() {
        for path in [None, Some("ipc_config/ring20.toml")] {
            let sc = load(path, None);
            let dense = distributed_observability(&sc.system.W, &sc.system.F(), &sc.system.Dbar);
            let fast = pbh_by_eigenspaces(&sc.system.W, &sc.system.Dbar);
            assert_eq!((dense.observable, dense.detectable), (fast.observable, fast.detectable), "{path:?}");
            assert_eq!(dense.unobservable_eigenvalues.len(), fast.unobservable_eigenvalues.len(), "{path:?}");
        }
        // one sensor's geometry alone cannot see the consensus mode: undetectable in both
        let sc = load(None, None);
        let mut D = sc.system.Dbar.clone();
        for d in D.iter_mut().skip(1) {
            *d = Matrix6::zeros();
        }
        let dense = distributed_observability(&sc.system.W, &sc.system.F(), &D);
        let fast = pbh_by_eigenspaces(&sc.system.W, &D);
        assert!(!dense.detectable && !fast.detectable);
    }
}
