//! Convex (LMI) design of the block-diagonal consensus gains `K_i`
//! (docs/design.md §4).
//!
//! The delay-free closed loop of the distributed filter is
//! `Fhat = (I - K Dbar)(W ⊗ F)` with `K = blockdiag(K_i)` and
//! `Dbar = blockdiag(D_i)`, `D_i = H_i^T H_i`.  With a block-diagonal
//! `P = diag(P_i) > 0` and `Y = diag(Y_i)` the condition (docs/design.md §4)
//!
//! ```text
//! [ P                 ((P - Y Dbar) A)^T ]
//! [ (P - Y Dbar) A    P                  ]  >= 0,     A = (W ⊗ F) / alpha,
//! ```
//!
//! is linear in `(P, Y)`; by a Schur complement it is equivalent to
//! `P - (Fhat/alpha)^T P (Fhat/alpha) >= 0` for `K_i = P_i^{-1} Y_i`, hence
//! `rho(Fhat) <= alpha`.  The LMI is homogeneous, so the scale is fixed by
//! maximising a margin `t` subject to `LMI - t I >= 0`, `P_i - t I >= 0`
//! and `sum_i trace(P_i) = 6N`; a margin `t* > 1e-7` certifies strict
//! feasibility.  The semidefinite programme is solved with Clarabel.
//!
//! Only `Y_i D_i` enters the LMI, so `Y_i` is parametrised on the range of
//! `D_i`: with `D_i = U_i Λ_i U_i^T` (kept eigenpairs), `Y_i = Z_i Λ_i^{-1} U_i^T`
//! gives `Y_i D_i = Z_i U_i^T` exactly, and the free variable is the `6 × r_i`
//! matrix `Z_i` (`r_i = rank D_i`).  This removes the directions of `Y_i`
//! that the LMI cannot see (they would make the SDP solution non-unique) and
//! yields the minimum-norm gain `K_i = P_i^{-1} Y_i` whose columns act only
//! on the range of `D_i`.

use std::collections::BTreeMap;
use std::f64::consts::SQRT_2;
use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::{DMatrix, Matrix6, SymmetricEigen, Vector6};

/// Per-sensor state dimension (NCV model, position and velocity in 3-D).
const NX: usize = 6;
/// Length of the scaled upper-triangular vectorisation of a 6 × 6 matrix.
const TRI_NX: usize = NX * (NX + 1) / 2;
/// Smallest margin `t*` accepted as strict feasibility (docs/design.md §4).
pub const MARGIN_TOL: f64 = 1e-7;
/// Relative threshold below which an eigenvalue of `D_i` counts as zero.
const RANK_TOL: f64 = 1e-9;
/// Relative tolerance for the symmetry / PSD checks on `D_i`.
const INPUT_TOL: f64 = 1e-8;

/// Result of the LMI gain design (docs/design.md §4).
#[derive(Debug, Clone)]
pub struct LmiDesign {
    /// Per-sensor gains `K_i = P_i^{-1} Y_i`.
    pub gains: Vec<Matrix6<f64>>,
    /// The decay bound used: `rho(Fhat) <= alpha`.
    pub alpha: f64,
    /// The optimal margin `t*` of the scaled LMI.
    pub margin: f64,
    /// Solver status, e.g. `"Solved"`.
    pub status: String,
    /// Interior-point iterations of the solve.
    pub iterations: u32,
    /// Wall-clock seconds of the solve (set-up plus iterations).
    pub solve_seconds: f64,
}

/// Failure of the LMI gain design (docs/design.md §4).
#[derive(Debug, thiserror::Error)]
pub enum LmiError {
    /// No strictly feasible `(P, Y)` was found for this `alpha`.
    #[error("LMI infeasible at alpha = {alpha}: margin t* = {margin:e}, solver status {status}")]
    Infeasible {
        /// The decay bound tried.
        alpha: f64,
        /// The margin reached (`NaN` if the solver gave none).
        margin: f64,
        /// Solver status, e.g. `"Solved"` or `"MaxIterations"`.
        status: String,
    },
    /// The solver could not be set up or failed outright.
    #[error("LMI solver failure: {0}")]
    Solver(String),
    /// The inputs are inconsistent or not finite.
    #[error("bad input to LMI design: {0}")]
    BadInput(String),
}

/// Index of entry `(r, c)`, `r <= c`, in Clarabel's `PSDTriangleConeT`
/// vectorisation (upper triangle, column by column, off-diagonal entries
/// scaled by `sqrt(2)`).
#[inline]
fn tri(r: usize, c: usize) -> usize {
    debug_assert!(r <= c);
    c * (c + 1) / 2 + r
}

/// Range of `D_i`: its kept eigenpairs `(λ_m, u_m)` with `λ_m > 0`.
struct RangeBasis {
    pairs: Vec<(f64, Vector6<f64>)>,
}

fn range_basis(i: usize, d: &Matrix6<f64>) -> Result<RangeBasis, LmiError> {
    let scale = d.amax().max(f64::MIN_POSITIVE);
    let asym = (d - d.transpose()).amax();
    if asym > INPUT_TOL * scale {
        return Err(LmiError::BadInput(format!("D_{i} is not symmetric (max |D - D^T| = {asym:e})")));
    }
    let sym = (d + d.transpose()) * 0.5;
    let eig = SymmetricEigen::new(sym);
    let lmax = eig.eigenvalues.max();
    let lmin = eig.eigenvalues.min();
    if lmin < -INPUT_TOL * scale {
        return Err(LmiError::BadInput(format!("D_{i} is not positive semidefinite (eigenvalue {lmin:e})")));
    }
    let pairs = if lmax > 0.0 {
        (0..NX)
            .filter(|&m| eig.eigenvalues[m] > RANK_TOL * lmax)
            .map(|m| (eig.eigenvalues[m], eig.eigenvectors.column(m).into_owned()))
            .collect()
    } else {
        Vec::new()
    };
    Ok(RangeBasis { pairs })
}

fn validate(
    w: &DMatrix<f64>,
    f: &Matrix6<f64>,
    dbar: &[Matrix6<f64>],
    alpha: f64,
) -> Result<Vec<RangeBasis>, LmiError> {
    let ns = w.nrows();
    if ns == 0 {
        return Err(LmiError::BadInput("no sensors (W is empty)".into()));
    }
    if w.ncols() != ns {
        return Err(LmiError::BadInput(format!("W must be square, got {} x {}", w.nrows(), w.ncols())));
    }
    if dbar.len() != ns {
        return Err(LmiError::BadInput(format!("W is {ns} x {ns} but {} blocks D_i were given", dbar.len())));
    }
    if !(alpha.is_finite() && alpha > 0.0) {
        return Err(LmiError::BadInput(format!("alpha must be finite and > 0, got {alpha}")));
    }
    if w.iter().any(|v| !v.is_finite()) {
        return Err(LmiError::BadInput("W has non-finite entries".into()));
    }
    if f.iter().any(|v| !v.is_finite()) {
        return Err(LmiError::BadInput("F has non-finite entries".into()));
    }
    if let Some(i) = dbar.iter().position(|d| d.iter().any(|v| !v.is_finite())) {
        return Err(LmiError::BadInput(format!("D_{i} has non-finite entries")));
    }
    dbar.iter().enumerate().map(|(i, d)| range_basis(i, d)).collect()
}

/// Column indices of the SDP variables
/// `x = [t, svec-free upper triangles of P_i, Z_i]`.
struct Layout {
    /// First column of each `Z_i` (row-major, `6 × r_i`).
    z_off: Vec<usize>,
    ranks: Vec<usize>,
    n_var: usize,
}

impl Layout {
    fn new(bases: &[RangeBasis]) -> Self {
        let ns = bases.len();
        let mut next = 1 + TRI_NX * ns;
        let mut z_off = Vec::with_capacity(ns);
        let mut ranks = Vec::with_capacity(ns);
        for b in bases {
            z_off.push(next);
            ranks.push(b.pairs.len());
            next += NX * b.pairs.len();
        }
        Self { z_off, ranks, n_var: next }
    }

    /// Variable of the symmetric entry `P_i[r, c] = P_i[c, r]`.
    #[inline]
    fn p(&self, i: usize, r: usize, c: usize) -> usize {
        1 + TRI_NX * i + tri(r.min(c), r.max(c))
    }

    /// Variable of `Z_i[a, m]`.
    #[inline]
    fn z(&self, i: usize, a: usize, m: usize) -> usize {
        self.z_off[i] + a * self.ranks[i] + m
    }
}

/// Sparse constraint matrix accumulated by `(column, row)`; exact zeros
/// are never stored.
#[derive(Default)]
struct Triplets(BTreeMap<(usize, usize), f64>);

impl Triplets {
    fn add(&mut self, row: usize, col: usize, v: f64) {
        if v != 0.0 {
            *self.0.entry((col, row)).or_insert(0.0) += v;
        }
    }

    fn into_csc(self, m: usize, n: usize) -> CscMatrix<f64> {
        let mut colptr = vec![0usize; n + 1];
        let mut rowval = Vec::with_capacity(self.0.len());
        let mut nzval = Vec::with_capacity(self.0.len());
        for ((col, row), v) in self.0 {
            if v != 0.0 {
                colptr[col + 1] += 1;
                rowval.push(row);
                nzval.push(v);
            }
        }
        for c in 0..n {
            colptr[c + 1] += colptr[c];
        }
        CscMatrix::new(m, n, colptr, rowval, nzval)
    }
}

/// One SDP solve at a fixed decay bound `alpha` (docs/design.md §4).
///
/// `w` is the `N × N` consensus weight matrix, `f` the NCV transition
/// matrix and `dbar` the `N` blocks `D_i = H_i^T H_i` (symmetric PSD).
/// Returns the gains `K_i = P_i^{-1} Y_i`, which satisfy
/// `rho((I - K Dbar)(W ⊗ F)) <= alpha`, or `Err(Infeasible)` when the
/// optimal margin `t*` is not above `1e-7` (or the solver did not reach a
/// solution).
pub fn design_lmi(
    w: &DMatrix<f64>,
    f: &Matrix6<f64>,
    dbar: &[Matrix6<f64>],
    alpha: f64,
) -> Result<LmiDesign, LmiError> {
    let bases = validate(w, f, dbar, alpha)?;
    let lay = Layout::new(&bases);
    let (a, b, cones) = constraints(w, f, &bases, &lay, alpha);
    let start = Instant::now();
    let solver = solve(&a, &b, &cones, lay.n_var)?;
    let solve_seconds = start.elapsed().as_secs_f64();

    let sol = &solver.solution;
    let status = format!("{:?}", sol.status);
    let solved = matches!(sol.status, SolverStatus::Solved | SolverStatus::AlmostSolved);
    let margin = sol.x.first().copied().unwrap_or(f64::NAN);
    let infeasible = |margin: f64, status: String| LmiError::Infeasible { alpha, margin, status };
    if !solved || sol.x.len() != lay.n_var || margin.is_nan() || margin <= MARGIN_TOL {
        return Err(infeasible(margin, status));
    }
    let (p_blocks, gains) =
        recover_gains(&bases, &lay, &sol.x, |i| infeasible(margin, format!("{status} (P_{i} not positive definite)")))?;

    // Independent a-posteriori check of the certificate with the gains
    // actually returned: [[P, (P(I-KD)A)^T], [P(I-KD)A, P]] > 0.
    let min_eig = certificate_min_eig(w, f, dbar, alpha, &p_blocks, &gains);
    if min_eig.is_nan() || min_eig <= 0.0 {
        return Err(infeasible(margin, format!("{status} (certificate check failed: min eigenvalue {min_eig:e})")));
    }

    Ok(LmiDesign { gains, alpha, margin, status, iterations: sol.iterations, solve_seconds })
}

/// The conic program `A x + s = b`, `s` in the cones, of the LMI for decay bound `alpha`:
/// rows `[trace equality | LMI - tI (big PSD cone) | P_i - tI (N cones)]`. For the PSD rows
/// `s = svec(M(x) - t I)`, so `A` holds minus the svec coefficients.
fn constraints(
    w: &DMatrix<f64>,
    f: &Matrix6<f64>,
    bases: &[RangeBasis],
    lay: &Layout,
    alpha: f64,
) -> (CscMatrix<f64>, Vec<f64>, Vec<SupportedConeT<f64>>) {
    let ns = bases.len();
    let n = NX * ns; // size of P
    let big = 2 * n; // size of the LMI matrix
    let row_big = 1;
    let row_small = row_big + big * (big + 1) / 2;
    let n_rows = row_small + TRI_NX * ns;

    let mut a = Triplets::default();
    let mut b = vec![0.0; n_rows];

    // sum_i trace(P_i) = 6N (zero cone).
    for i in 0..ns {
        for d in 0..NX {
            a.add(0, lay.p(i, d, d), 1.0);
        }
    }
    b[0] = n as f64;

    lmi_diagonal(&mut a, lay, ns, row_big);
    lmi_off_diagonal(&mut a, w, f, bases, lay, alpha, row_big);

    // P_i - t I >= 0.
    for i in 0..ns {
        for c in 0..NX {
            for r in 0..=c {
                let row = row_small + TRI_NX * i + tri(r, c);
                let s = if r == c { 1.0 } else { SQRT_2 };
                a.add(row, lay.p(i, r, c), -s);
                if r == c {
                    a.add(row, 0, 1.0);
                }
            }
        }
    }

    let mut cones = Vec::with_capacity(2 + ns);
    cones.push(SupportedConeT::ZeroConeT(1));
    cones.push(SupportedConeT::PSDTriangleConeT(big));
    cones.extend((0..ns).map(|_| SupportedConeT::PSDTriangleConeT(NX)));
    (a.into_csc(n_rows, lay.n_var), b, cones)
}

/// The LMI's diagonal blocks `P` (top-left and bottom-right) and its `-t I`, from row `row_big`.
fn lmi_diagonal(a: &mut Triplets, lay: &Layout, ns: usize, row_big: usize) {
    let n = NX * ns;
    for i in 0..ns {
        for c in 0..NX {
            for r in 0..=c {
                let s = if r == c { 1.0 } else { SQRT_2 };
                for off in [0, n] {
                    let row = row_big + tri(off + NX * i + r, off + NX * i + c);
                    a.add(row, lay.p(i, r, c), -s);
                }
            }
        }
    }
    // -t I on the LMI diagonal.
    for d in 0..2 * n {
        a.add(row_big + tri(d, d), 0, 1.0);
    }
}

/// The LMI's off-diagonal block: `LMI[r, n + c] = G[c, r]` with `G = (P - Y Dbar) A`,
/// `G_ij[p, q] = (w_ij/alpha) (sum_k P_i[p,k] F[k,q] - sum_m Z_i[p,m] C_i[m,q])`, `C_i = U_i^T F`.
fn lmi_off_diagonal(
    a: &mut Triplets,
    w: &DMatrix<f64>,
    f: &Matrix6<f64>,
    bases: &[RangeBasis],
    lay: &Layout,
    alpha: f64,
    row_big: usize,
) {
    let ns = bases.len();
    let n = NX * ns;
    let c_rows: Vec<Vec<[f64; NX]>> = bases
        .iter()
        .map(|bs| {
            bs.pairs
                .iter()
                .map(|(_, u)| {
                    let row = u.transpose() * f;
                    std::array::from_fn(|q| row[q])
                })
                .collect()
        })
        .collect();
    for i in 0..ns {
        for j in 0..ns {
            let wij = w[(i, j)];
            if wij == 0.0 {
                continue;
            }
            let coef = SQRT_2 * wij / alpha;
            for p in 0..NX {
                for q in 0..NX {
                    let row = row_big + tri(NX * j + q, n + NX * i + p);
                    for k in 0..NX {
                        a.add(row, lay.p(i, p, k), -coef * f[(k, q)]);
                    }
                    for (m, cm) in c_rows[i].iter().enumerate() {
                        a.add(row, lay.z(i, p, m), coef * cm[q]);
                    }
                }
            }
        }
    }
}

/// Maximises the margin `t` (variable 0) subject to the constraints, by clarabel.
fn solve(
    a: &CscMatrix<f64>,
    b: &[f64],
    cones: &[SupportedConeT<f64>],
    n_var: usize,
) -> Result<DefaultSolver<f64>, LmiError> {
    let p_obj = CscMatrix::<f64>::zeros((n_var, n_var));
    let mut q = vec![0.0; n_var];
    q[0] = -1.0; // maximise t
    let settings = DefaultSettings::<f64> {
        verbose: false,
        direct_solve_method: "faer".to_string(),
        chordal_decomposition_enable: true,
        ..DefaultSettings::default()
    };
    let mut solver =
        DefaultSolver::new(&p_obj, &q, a, b, cones, settings).map_err(|e| LmiError::Solver(e.to_string()))?;
    solver.solve();
    Ok(solver)
}

/// One 6 x 6 block per sensor.
type Blocks = Vec<Matrix6<f64>>;

/// Recovers `P_i`, `Y_i = Z_i Λ_i^{-1} U_i^T` and `K_i = P_i^{-1} Y_i` from the solution `x`;
/// `not_pd(i)` is the error of a `P_i` that is not positive definite.
fn recover_gains(
    bases: &[RangeBasis],
    lay: &Layout,
    x: &[f64],
    not_pd: impl Fn(usize) -> LmiError,
) -> Result<(Blocks, Blocks), LmiError> {
    let mut p_blocks = Vec::with_capacity(bases.len());
    let mut gains = Vec::with_capacity(bases.len());
    for (i, bs) in bases.iter().enumerate() {
        let pi = Matrix6::from_fn(|r, c| x[lay.p(i, r, c)]);
        let mut yi = Matrix6::<f64>::zeros();
        for (m, (lambda, u)) in bs.pairs.iter().enumerate() {
            let zcol = Vector6::from_fn(|p, _| x[lay.z(i, p, m)]);
            yi += zcol * u.transpose() / *lambda;
        }
        let chol = pi.cholesky().ok_or_else(|| not_pd(i))?;
        let ki = chol.solve(&yi);
        if ki.iter().any(|v| !v.is_finite()) {
            return Err(LmiError::Solver(format!("non-finite gain K_{i}")));
        }
        p_blocks.push(pi);
        gains.push(ki);
    }
    Ok((p_blocks, gains))
}

/// Smallest eigenvalue of the LMI matrix of docs/design.md §4 evaluated at
/// `P_i` and `Y_i = P_i K_i`.
fn certificate_min_eig(
    w: &DMatrix<f64>,
    f: &Matrix6<f64>,
    dbar: &[Matrix6<f64>],
    alpha: f64,
    p_blocks: &[Matrix6<f64>],
    gains: &[Matrix6<f64>],
) -> f64 {
    let ns = p_blocks.len();
    let n = NX * ns;
    let mut m = DMatrix::<f64>::zeros(2 * n, 2 * n);
    for i in 0..ns {
        let pi = (p_blocks[i] + p_blocks[i].transpose()) * 0.5;
        m.fixed_view_mut::<NX, NX>(NX * i, NX * i).copy_from(&pi);
        m.fixed_view_mut::<NX, NX>(n + NX * i, n + NX * i).copy_from(&pi);
        let left = pi * (Matrix6::identity() - gains[i] * dbar[i]) * f / alpha;
        for j in 0..ns {
            let wij = w[(i, j)];
            if wij == 0.0 {
                continue;
            }
            let g = left * wij;
            m.fixed_view_mut::<NX, NX>(n + NX * i, NX * j).copy_from(&g);
            m.fixed_view_mut::<NX, NX>(NX * j, n + NX * i).copy_from(&g.transpose());
        }
    }
    SymmetricEigen::new(m).eigenvalues.min()
}

/// Bisection on the decay bound `alpha` in `[lo, hi]` to tolerance `tol`
/// (docs/design.md §4).  Returns the design at the smallest feasible `alpha`
/// found; `Err(Infeasible)` if even `hi` is infeasible.
pub fn design_lmi_best_alpha(
    w: &DMatrix<f64>,
    f: &Matrix6<f64>,
    dbar: &[Matrix6<f64>],
    lo: f64,
    hi: f64,
    tol: f64,
) -> Result<LmiDesign, LmiError> {
    if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo < hi) {
        return Err(LmiError::BadInput(format!("need 0 < lo < hi (finite), got lo = {lo}, hi = {hi}")));
    }
    if !(tol.is_finite() && tol > 0.0) {
        return Err(LmiError::BadInput(format!("tol must be finite and > 0, got {tol}")));
    }
    let mut best = design_lmi(w, f, dbar, hi)?;
    let (mut lo, mut hi) = (lo, hi);
    while hi - lo > tol {
        let mid = 0.5 * (lo + hi);
        match design_lmi(w, f, dbar, mid) {
            Ok(d) => {
                best = d;
                hi = mid;
            }
            Err(LmiError::Infeasible { .. }) => lo = mid,
            Err(e) => return Err(e),
        }
    }
    Ok(best)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    const T: f64 = 0.1;

    /// Six sensors on a cycle, Metropolis weights, fixed positions in [0,10]^3.
    fn cycle_case() -> (DMatrix<f64>, Matrix6<f64>, Vec<Matrix6<f64>>) {
        let pos = [
            Vector3::new(7.42, 1.93, 5.61),
            Vector3::new(2.08, 8.77, 3.29),
            Vector3::new(9.36, 6.02, 0.85),
            Vector3::new(4.51, 0.37, 9.28),
            Vector3::new(0.94, 5.46, 7.03),
            Vector3::new(6.19, 9.81, 2.47),
        ];
        let ns = pos.len();
        let nbrs = |i: usize| [(i + ns - 1) % ns, (i + 1) % ns];
        let mut w = DMatrix::zeros(ns, ns);
        for i in 0..ns {
            for j in nbrs(i) {
                w[(i, j)] = 1.0 / 3.0; // 1/(1 + max(d_i, d_j)), d = 2
            }
            w[(i, i)] = 1.0 - w.row(i).sum();
        }
        let mut f = Matrix6::identity();
        for k in 0..3 {
            f[(k, k + 3)] = T;
        }
        let dbar = (0..ns)
            .map(|i| {
                let mut d = Matrix6::zeros();
                for j in nbrs(i) {
                    let h = pos[j] - pos[i];
                    let mi = h * h.transpose();
                    let mut tl = d.fixed_view_mut::<3, 3>(0, 0);
                    tl += mi;
                }
                d
            })
            .collect();
        (w, f, dbar)
    }

    /// rho((I - K Dbar)(W ⊗ F)) by a general (non-symmetric) eigen solve.
    fn closed_loop_rho(w: &DMatrix<f64>, f: &Matrix6<f64>, dbar: &[Matrix6<f64>], gains: &[Matrix6<f64>]) -> f64 {
        let ns = w.nrows();
        let n = NX * ns;
        let mut fhat = DMatrix::<f64>::zeros(n, n);
        for i in 0..ns {
            let left = Matrix6::identity() - gains[i] * dbar[i];
            for j in 0..ns {
                let blk = left * f * w[(i, j)];
                fhat.fixed_view_mut::<NX, NX>(NX * i, NX * j).copy_from(&blk);
            }
        }
        fhat.complex_eigenvalues().iter().map(|z| z.norm()).fold(0.0, f64::max)
    }

    fn check_feasible(alpha: f64) -> LmiDesign {
        let (w, f, dbar) = cycle_case();
        let d = design_lmi(&w, &f, &dbar, alpha).expect("feasible");
        assert_eq!(d.status, "Solved");
        assert!(d.margin > MARGIN_TOL);
        assert_eq!(d.gains.len(), 6);
        let rho = closed_loop_rho(&w, &f, &dbar, &d.gains);
        assert!(rho <= alpha + 1e-6, "rho = {rho} > alpha = {alpha}");
        assert!(rho < 1.0);
        d
    }

    #[test]
    fn feasible_at_0_999() {
        check_feasible(0.999);
    }

    #[test]
    fn feasible_at_0_99() {
        check_feasible(0.99);
    }

    #[test]
    fn infeasible_at_0_5() {
        let (w, f, dbar) = cycle_case();
        match design_lmi(&w, &f, &dbar, 0.5) {
            Err(LmiError::Infeasible { alpha, margin, .. }) => {
                assert_eq!(alpha, 0.5);
                assert!(margin.is_nan() || margin <= MARGIN_TOL);
            }
            other => panic!("expected Infeasible, got {other:?}"),
        }
    }

    #[test]
    fn bisection_finds_best_alpha() {
        let (w, f, dbar) = cycle_case();
        let tol = 1e-2;
        let d = design_lmi_best_alpha(&w, &f, &dbar, 0.5, 0.999, tol).expect("feasible");
        let rho = closed_loop_rho(&w, &f, &dbar, &d.gains);
        assert!(rho <= d.alpha + 1e-6, "rho = {rho} > alpha = {}", d.alpha);
        assert!(rho < 1.0);
        assert!(d.alpha < 0.999);
        // Just below the bracket found, the LMI must be infeasible.
        assert!(matches!(design_lmi(&w, &f, &dbar, d.alpha - 2.0 * tol), Err(LmiError::Infeasible { .. })));
    }

    #[test]
    fn bad_inputs_are_errors() {
        let (w, f, dbar) = cycle_case();
        let bad = |r: Result<LmiDesign, LmiError>| matches!(r, Err(LmiError::BadInput(_)));
        assert!(bad(design_lmi(&w, &f, &dbar[..5], 0.99)));
        assert!(bad(design_lmi(&w, &f, &dbar, 0.0)));
        assert!(bad(design_lmi(&w, &f, &dbar, f64::NAN)));
        assert!(bad(design_lmi(&DMatrix::zeros(0, 0), &f, &[], 0.99)));
        assert!(bad(design_lmi(&DMatrix::zeros(6, 5), &f, &dbar, 0.99)));
        let mut wn = w.clone();
        wn[(0, 1)] = f64::INFINITY;
        assert!(bad(design_lmi(&wn, &f, &dbar, 0.99)));
        let mut dn = dbar.clone();
        dn[2][(0, 0)] = -1.0;
        assert!(bad(design_lmi(&w, &f, &dn, 0.99)));
        let mut da = dbar.clone();
        da[3][(0, 1)] += 1.0;
        assert!(bad(design_lmi(&w, &f, &da, 0.99)));
        assert!(bad(design_lmi_best_alpha(&w, &f, &dbar, 0.9, 0.8, 1e-3)));
        assert!(bad(design_lmi_best_alpha(&w, &f, &dbar, 0.5, 0.9, 0.0)));
    }
}
