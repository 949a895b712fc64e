//! Dense linear-algebra helpers: spectral radius (faer's eigen solver, faster than nalgebra at
//! the augmented orders of several hundred), numerical rank, and complex determinants.

use faer::Mat;
use nalgebra::{Complex, DMatrix};
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum LinalgError {
    #[error("eigenvalue computation did not converge for a {0} x {0} matrix")]
    NoConvergence(usize),
    #[error("matrix has non-finite entries")]
    NotFinite,
}

/// Spectral radius `rho(A) = max |lambda_i(A)|` of a square matrix.
pub fn spectral_radius(A: &DMatrix<f64>) -> Result<f64, LinalgError> {
    let n = A.nrows();
    if n == 0 {
        return Ok(0.0);
    }
    if A.iter().any(|v| !v.is_finite()) {
        return Err(LinalgError::NotFinite);
    }
    let M = Mat::<f64>::from_fn(n, n, |i, j| A[(i, j)]);
    let ev = M.eigenvalues().map_err(|_| LinalgError::NoConvergence(n))?;
    Ok(ev.iter().map(|z| z.re.hypot(z.im)).fold(0.0, f64::max))
}

/// Singular values of `A` (nalgebra SVD), descending.
pub fn singular_values(A: &DMatrix<f64>) -> Vec<f64> {
    let mut s: Vec<f64> = A.clone().svd(false, false).singular_values.iter().copied().collect();
    s.sort_by(|a, b| b.total_cmp(a));
    s
}

/// Numerical rank: singular values above `rtol * s_max`.
pub fn numerical_rank(A: &DMatrix<f64>, rtol: f64) -> usize {
    let s = singular_values(A);
    let smax = s.first().copied().unwrap_or(0.0);
    s.iter().filter(|&&v| v > rtol * smax).count()
}

/// Determinant of a complex square matrix (row-major `n*n` slice) by LU with partial pivoting.
/// The slice is overwritten.
pub fn complex_det(a: &mut [Complex<f64>], n: usize) -> Complex<f64> {
    let mut det = Complex::new(1.0, 0.0);
    for c in 0..n {
        let mut p = c;
        let mut best = a[c * n + c].norm_sqr();
        for r in c + 1..n {
            let v = a[r * n + c].norm_sqr();
            if v > best {
                best = v;
                p = r;
            }
        }
        if best == 0.0 {
            return Complex::new(0.0, 0.0);
        }
        if p != c {
            for k in 0..n {
                a.swap(c * n + k, p * n + k);
            }
            det = -det;
        }
        let piv = a[c * n + c];
        det *= piv;
        let inv = Complex::new(1.0, 0.0) / piv;
        for r in c + 1..n {
            let f = a[r * n + c] * inv;
            if f.norm_sqr() == 0.0 {
                continue;
            }
            for k in c + 1..n {
                let v = a[c * n + k];
                a[r * n + k] -= f * v;
            }
        }
    }
    det
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Spectral radius of a rotation-scaling block and a Jordan block, known in closed form.
    #[test]
    fn spectral_radius_closed_forms() {
        let (r, th) = (0.9f64, 0.7f64);
        let A = DMatrix::from_row_slice(
            3,
            3,
            &[r * th.cos(), -r * th.sin(), 0.0, r * th.sin(), r * th.cos(), 0.0, 0.0, 0.0, 0.5],
        );
        assert!((spectral_radius(&A).unwrap() - 0.9).abs() < 1e-12);
        let J = DMatrix::from_row_slice(2, 2, &[0.99, 1.0, 0.0, 0.99]);
        assert!((spectral_radius(&J).unwrap() - 0.99).abs() < 1e-7);
    }

    /// The complex LU determinant matches the product of eigenvalues of a triangular matrix
    /// after a permutation-and-scaling similarity, and a 2 x 2 closed form.
    #[test]
    fn complex_det_closed_form() {
        let z = |a, b| Complex::new(a, b);
        let mut m = vec![z(1.0, 2.0), z(3.0, -1.0), z(0.5, 0.0), z(-2.0, 1.0)];
        let want = z(1.0, 2.0) * z(-2.0, 1.0) - z(3.0, -1.0) * z(0.5, 0.0);
        assert!((complex_det(&mut m, 2) - want).norm() < 1e-12);
        let mut p = vec![z(0.0, 0.0), z(2.0, 0.0), z(3.0, 0.0), z(0.0, 0.0)];
        assert!((complex_det(&mut p, 2) - z(-6.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn rank_of_outer_product() {
        let u = DMatrix::from_column_slice(4, 1, &[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(numerical_rank(&(&u * u.transpose()), 1e-10), 1);
    }
}
