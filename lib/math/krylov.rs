//! Spectral radius of a large real linear operator known only through its action `x -> A x`,
//! by a Krylov-Schur (thick-restart Arnoldi) iteration.
//!
//! After `m` steps of Arnoldi from `v_0`, `A V_m = V_m G_m + v_m g^T` with `V_m` orthonormal; the
//! eigenvalues `theta` of the small `m x m` matrix `G_m` (Ritz values) approximate the eigenvalues
//! of `A` of largest modulus first, and the residual of the Ritz pair `(theta, V_m y)` is
//! `||A V_m y - theta V_m y|| = |g^T y|` for `||y|| = 1`. To restart, the Ritz vectors of the
//! `p` largest Ritz values are kept: with `Q` an orthonormal basis of their real span (an invariant
//! subspace of `G_m`), `A (V_m Q) = (V_m Q)(Q^T G_m Q) + v_m (g^T Q)`, again a Krylov decomposition,
//! which is extended by further Arnoldi steps. The iteration stops when the `nev` largest Ritz
//! values have relative residual below `tol`; their largest modulus is the spectral radius.
//! A breakdown (`A` maps the Krylov space into itself) makes the Ritz values exact.

use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum KrylovError {
    #[error("Krylov-Schur did not converge in {restarts} restarts (order {n}, best residual {residual:.3e})")]
    NotConverged { n: usize, restarts: usize, residual: f64 },
    #[error("the operator produced a non-finite vector")]
    NotFinite,
    #[error("small eigenvalue problem of order {0} did not converge")]
    SmallEigen(usize),
}

/// Settings of [`spectral_radius_op`].
#[derive(Debug, Clone, Copy)]
pub struct KrylovOptions {
    /// Krylov subspace dimension before a restart.
    pub m: usize,
    /// Ritz values kept at a restart.
    pub keep: usize,
    /// Number of leading Ritz values that must converge.
    pub nev: usize,
    /// Relative residual tolerance `|g^T y| <= tol * |theta|`.
    pub tol: f64,
    pub max_restarts: usize,
    /// Seed of the start vector.
    pub seed: u64,
    /// Run the iteration on `A^power` and return `rho(A^power)^(1/power)`: the moduli of the
    /// eigenvalues are raised to that power, which spreads a cluster near the spectral radius
    /// (`|lambda_2 / lambda_1|^power`) at the cost of `power` cheap applications per Krylov
    /// vector, while the orthogonalisation (the dominant cost for sparse operators) stays the same.
    pub power: usize,
}

impl Default for KrylovOptions {
    fn default() -> Self {
        KrylovOptions { m: 60, keep: 30, nev: 4, tol: 1e-10, max_restarts: 2000, seed: 0x5eed, power: 1 }
    }
}

/// The result: the spectral radius and the work done.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KrylovRadius {
    pub rho: f64,
    pub matvecs: usize,
    pub restarts: usize,
    /// Largest relative residual of the accepted leading Ritz values.
    pub residual: f64,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

/// Orthogonalises `w` against `V` twice (classical Gram-Schmidt with re-orthogonalisation) and
/// returns the coefficients.
fn orthogonalise(V: &[Vec<f64>], w: &mut [f64]) -> Vec<f64> {
    let mut h = vec![0.0; V.len()];
    for _ in 0..2 {
        let c: Vec<f64> = V.iter().map(|v| dot(v, w)).collect();
        for (v, &ci) in V.iter().zip(&c) {
            for (x, y) in w.iter_mut().zip(v) {
                *x -= ci * y;
            }
        }
        for (hi, ci) in h.iter_mut().zip(c) {
            *hi += ci;
        }
    }
    h
}

/// Eigenvalues `(re, im)` and unit eigenvectors (complex, as `(re, im)` column pairs) of a small
/// dense real matrix, sorted by decreasing modulus.
#[allow(clippy::type_complexity)]
fn small_eigen(G: &Mat<f64>) -> Result<Vec<((f64, f64), Vec<(f64, f64)>)>, KrylovError> {
    let k = G.nrows();
    let e = G.eigen().map_err(|_| KrylovError::SmallEigen(k))?;
    let (U, S) = (e.U(), e.S());
    let mut out: Vec<((f64, f64), Vec<(f64, f64)>)> = (0..k)
        .map(|c| {
            let z = S.column_vector()[c];
            let mut y: Vec<(f64, f64)> = (0..k).map(|r| (U[(r, c)].re, U[(r, c)].im)).collect();
            let nrm = y.iter().map(|(a, b)| a * a + b * b).sum::<f64>().sqrt().max(f64::MIN_POSITIVE);
            for v in &mut y {
                v.0 /= nrm;
                v.1 /= nrm;
            }
            ((z.re, z.im), y)
        })
        .collect();
    out.sort_by(|a, b| b.0 .0.hypot(b.0 .1).total_cmp(&a.0 .0.hypot(a.0 .1)));
    if out.iter().any(|((a, b), _)| !a.is_finite() || !b.is_finite()) {
        return Err(KrylovError::SmallEigen(k));
    }
    Ok(out)
}

/// Spectral radius of the operator `apply(x, y): y = A x` on `R^n`.
pub fn spectral_radius_op(
    n: usize,
    mut apply: impl FnMut(&[f64], &mut [f64]),
    opt: KrylovOptions,
) -> Result<KrylovRadius, KrylovError> {
    let power = opt.power.max(1);
    if power == 1 {
        return radius_inner(n, apply, opt);
    }
    let mut tmp = vec![0.0; n];
    let r = radius_inner(
        n,
        |x, y| {
            apply(x, y);
            for _ in 1..power {
                tmp.copy_from_slice(y);
                apply(&tmp, y);
            }
        },
        opt,
    )?;
    Ok(KrylovRadius { rho: r.rho.powf(1.0 / power as f64), matvecs: r.matvecs * power, ..r })
}

fn radius_inner(
    n: usize,
    mut apply: impl FnMut(&[f64], &mut [f64]),
    opt: KrylovOptions,
) -> Result<KrylovRadius, KrylovError> {
    if n == 0 {
        return Ok(KrylovRadius { rho: 0.0, matvecs: 0, restarts: 0, residual: 0.0 });
    }
    let m = opt.m.min(n).max(1);
    let keep = opt.keep.min(m.saturating_sub(2)).max(1);
    let nev = opt.nev.min(keep).max(1);
    // V holds v_0..v_j; G is (m+1) x m, column-major as G[row][col] via a dense matrix
    let mut V: Vec<Vec<f64>> = vec![start_vector(n, opt.seed)];
    let mut G = vec![vec![0.0; m]; m + 1];
    let mut p = 0usize;
    let mut matvecs = 0usize;
    let mut best_res = f64::INFINITY;
    let mut w = vec![0.0; n];
    for restart in 0..=opt.max_restarts {
        let size = extend(&mut apply, &mut V, &mut G, p, m, &mut w, &mut matvecs)?;
        let Gm = Mat::<f64>::from_fn(size, size, |r, c| G[r][c]);
        let ritz = small_eigen(&Gm)?;
        let rho = ritz[0].0 .0.hypot(ritz[0].0 .1);
        if size < m || size == n {
            return Ok(KrylovRadius { rho, matvecs, restarts: restart, residual: 0.0 });
        }
        // residuals of the leading Ritz pairs: |g^T y| with g = G[m][..]
        let g = &G[m];
        let res = |y: &[(f64, f64)]| {
            let (a, b) = y.iter().zip(g).fold((0.0, 0.0), |(a, b), ((yr, yi), gv)| (a + gv * yr, b + gv * yi));
            a.hypot(b)
        };
        let scale = rho.max(f64::MIN_POSITIVE);
        let worst = ritz.iter().take(nev).map(|(_, y)| res(y) / scale).fold(0.0, f64::max);
        best_res = best_res.min(worst);
        if worst <= opt.tol {
            return Ok(KrylovRadius { rho, matvecs, restarts: restart, residual: worst });
        }
        let Q = kept_basis(&ritz, keep, m, scale);
        let (Vn, Gn) = restarted(&mut V, &G, &Q, m, n);
        V = Vn;
        G = Gn;
        p = Q.len();
    }
    Err(KrylovError::NotConverged { n, restarts: opt.max_restarts, residual: best_res })
}

/// The unit start vector `v_0`: standard normal entries from `seed`, normalised.
fn start_vector(n: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v0: Vec<f64> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
    let s = norm(&v0);
    v0.iter_mut().for_each(|x| *x /= s);
    v0
}

/// Extends the Krylov decomposition `A V_p = V_p G_p + ...` from `p` to `m` columns by Arnoldi
/// steps (`w` is a work vector); returns the size reached: `m`, or fewer where `A` maps the
/// Krylov space into itself (then its Ritz values are exact).
fn extend(
    apply: &mut impl FnMut(&[f64], &mut [f64]),
    V: &mut Vec<Vec<f64>>,
    G: &mut [Vec<f64>],
    p: usize,
    m: usize,
    w: &mut [f64],
    matvecs: &mut usize,
) -> Result<usize, KrylovError> {
    for j in p..m {
        apply(&V[j], w);
        *matvecs += 1;
        if w.iter().any(|x| !x.is_finite()) {
            return Err(KrylovError::NotFinite);
        }
        let wn0 = norm(w);
        let h = orthogonalise(V, w);
        for (r, hr) in h.iter().enumerate() {
            G[r][j] = *hr;
        }
        let beta = norm(w);
        if beta <= 1e-13 * wn0.max(f64::MIN_POSITIVE) || wn0 == 0.0 {
            // invariant subspace: the Ritz values of the first j+1 columns are exact
            G[j + 1][j] = 0.0;
            return Ok(j + 1);
        }
        G[j + 1][j] = beta;
        V.push(w.iter().map(|x| x / beta).collect());
    }
    Ok(m)
}

/// An orthonormal real basis `Q` (columns of the small problem) of the span of the leading
/// `keep` Ritz vectors, never splitting a conjugate pair, at most `m - 1` vectors.
#[allow(clippy::type_complexity)]
fn kept_basis(ritz: &[((f64, f64), Vec<(f64, f64)>)], keep: usize, m: usize, scale: f64) -> Vec<Vec<f64>> {
    // keep the leading Ritz vectors, never splitting a conjugate pair
    let mut kp = keep;
    if kp < ritz.len() {
        let (a, b) = (ritz[kp - 1].0, ritz[kp].0);
        if a.1 != 0.0 && (a.0 - b.0).abs() <= 1e-12 * scale && (a.1 + b.1).abs() <= 1e-12 * scale {
            kp += 1;
        }
    }
    let kp = kp.min(m - 1);
    // real basis of their span: Re y and Im y, orthonormalised (modified Gram-Schmidt)
    let mut Q: Vec<Vec<f64>> = Vec::with_capacity(kp + 1);
    for (z, y) in ritz.iter().take(kp) {
        let mut cands = vec![y.iter().map(|v| v.0).collect::<Vec<f64>>()];
        if z.1 > 0.0 {
            cands.push(y.iter().map(|v| v.1).collect());
        } else if z.1 < 0.0 {
            continue; // the partner with positive imaginary part brings both parts
        }
        for mut q in cands {
            let n0 = norm(&q);
            for _ in 0..2 {
                for u in &Q {
                    let c = dot(u, &q);
                    q.iter_mut().zip(u).for_each(|(x, y)| *x -= c * y);
                }
            }
            let nq = norm(&q);
            if nq > 1e-8 * n0.max(f64::MIN_POSITIVE) {
                Q.push(q.into_iter().map(|x| x / nq).collect());
            }
        }
    }
    // a conjugate pair whose partner with positive imaginary part fell outside kp
    Q.truncate(Q.len().min(m - 1));
    Q
}

/// The thick restart onto the basis `Q`: `V_new = [V_m Q, v_m]` and the new `G` with
/// `Q^T G_m Q` on top and `g^T Q` in row `|Q|` (`V` loses its last vector `v_m` to `V_new`).
fn restarted(
    V: &mut Vec<Vec<f64>>,
    G: &[Vec<f64>],
    Q: &[Vec<f64>],
    m: usize,
    n: usize,
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let p_new = Q.len();
    let g = &G[m];
    // S = Q^T G_m Q, b = g^T Q
    let GQ: Vec<Vec<f64>> =
        Q.iter().map(|q| (0..m).map(|r| (0..m).map(|c| G[r][c] * q[c]).sum::<f64>()).collect()).collect();
    let mut Gn = vec![vec![0.0; m]; m + 1];
    for (cj, gq) in GQ.iter().enumerate() {
        for (ri, q) in Q.iter().enumerate() {
            Gn[ri][cj] = dot(q, gq);
        }
        Gn[p_new][cj] = dot(g, &Q[cj]);
    }
    // V_new = V_m Q, then the old v_m
    let mut Vn: Vec<Vec<f64>> = Q
        .iter()
        .map(|q| {
            let mut u = vec![0.0; n];
            for (c, &qc) in q.iter().enumerate() {
                if qc != 0.0 {
                    u.iter_mut().zip(&V[c]).for_each(|(x, y)| *x += qc * y);
                }
            }
            u
        })
        .collect();
    Vn.push(V.pop().expect("v_m exists after m Arnoldi steps"));
    (Vn, Gn)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    fn dense_rho(A: &DMatrix<f64>) -> f64 {
        crate::math::linalg::spectral_radius(A).unwrap()
    }

    /// On random non-symmetric matrices (real and complex leading eigenvalues, orders above the
    /// subspace dimension so restarts happen) the Krylov radius equals the dense eigen-solve, on
    /// `A` and through `A^3`.
    #[test]
    fn matches_dense_eigenvalues() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for n in [5usize, 40, 150, 400] {
            let A = DMatrix::from_fn(n, n, |_, _| {
                let e: f64 = StandardNormal.sample(&mut rng);
                e / (n as f64).sqrt()
            });
            let want = dense_rho(&A);
            for power in [1usize, 3] {
                let opt = KrylovOptions { power, ..Default::default() };
                let got = spectral_radius_op(
                    n,
                    |x, y| y.copy_from_slice((&A * DMatrix::from_column_slice(n, 1, x)).as_slice()),
                    opt,
                )
                .unwrap();
                assert!((got.rho - want).abs() <= 1e-9 * want, "n = {n}, power {power}: {} vs {want}", got.rho);
            }
        }
    }

    /// Known spectra: 2 x 2 rotations scaled by r_k (complex pairs r_k e^(+-i theta_k), top
    /// r = 0.95) and a diagonal matrix with top eigenvalue 0.9, both of order 500.
    #[test]
    fn known_spectra() {
        let n = 500;
        let r: Vec<f64> = (0..n / 2).map(|k| 0.95 * (1.0 - k as f64 / n as f64)).collect();
        let got = spectral_radius_op(
            n,
            |x, y| {
                for k in 0..n / 2 {
                    let (c, s) = ((0.3 + k as f64).cos() * r[k], (0.3 + k as f64).sin() * r[k]);
                    y[2 * k] = c * x[2 * k] - s * x[2 * k + 1];
                    y[2 * k + 1] = s * x[2 * k] + c * x[2 * k + 1];
                }
            },
            KrylovOptions::default(),
        )
        .unwrap();
        assert!((got.rho - 0.95).abs() < 1e-10, "{}", got.rho);
        let d: Vec<f64> = (0..500).map(|i| 0.9 * (i as f64 / 499.0)).collect();
        let got = spectral_radius_op(
            500,
            |x, y| y.iter_mut().zip(x).zip(&d).for_each(|((y, x), d)| *y = d * x),
            KrylovOptions::default(),
        )
        .unwrap();
        assert!((got.rho - 0.9).abs() < 1e-10, "{}", got.rho);
    }
}
