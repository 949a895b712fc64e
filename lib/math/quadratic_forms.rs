//! Tails of Gaussian quadratic forms, for the thresholds of the fault detector
//! ([`crate::math::fdi`]).
//!
//! A windowed NIS `t = z^T A z` of a zero-mean Gaussian vector `z ~ N(0, Sigma)` is distributed as
//! `Q = sum_j lambda_j chi2_1`, the `lambda_j` the eigenvalues of `A^(1/2) Sigma A^(1/2)`. Its
//! upper tail has no closed form; matching two moments with a scaled chi-square (Satterthwaite)
//! gets the tail wrong by a factor of several when the `lambda_j` are spread, as they are for
//! time-correlated innovations: the tail is ruled by the largest `lambda_j`.
//!
//! - [`Weighted::tail`]: `P(Q > x)` by the saddlepoint approximation of Lugannani and Rice
//!   (1980), as set out for quadratic forms by Kuonen (Biometrika 86, 1999): with the cumulant
//!   generating function `K(s) = -1/2 sum ln(1 - 2 lambda_j s)` and `K'(s_hat) = x`,
//!
//!   ```text
//!   w = sign(s_hat) sqrt(2 (s_hat x - K(s_hat))),   v = s_hat sqrt(K''(s_hat)),
//!   P(Q > x) ~= 1 - Phi(w) + phi(w) (1/v - 1/w).
//!   ```
//!
//!   Its relative error in the far tail is a few per cent or less, whatever the weights.
//! - [`window_upcrossing`]: for a window of `L` white terms, `t_k = sum_{a<L} n_{k-a}`, `n`
//!   independent `chi2_m`, the probability of an upcrossing `t_{k-1} <= g < t_k` (the onset of a
//!   run above `g`). The two sums share `U ~ chi2_((L-1) m)`, so
//!
//!   ```text
//!   P(t_{k-1} <= g < t_k) = E[ F_m(g - U) (1 - F_m(g - U)) ],   F_m the chi2_m CDF (0 below 0),
//!   ```
//!
//!   a one-dimensional integral over `[0, g]`.

use nalgebra::{DMatrix, SymmetricEigen};
use statrs::distribution::{ChiSquared, Continuous, ContinuousCDF, Normal};

/// `Q = sum_j lambda_j chi2_1` with positive weights.
#[derive(Debug, Clone, PartialEq)]
pub struct Weighted {
    pub lambda: Vec<f64>,
}

impl Weighted {
    /// The weights of `z^T A z` for `z ~ N(0, Sigma)`: the eigenvalues of `G^T Sigma G`,
    /// `A = G G^T` (Cholesky). `None` when `A` is not positive definite; weights below
    /// `1e-12` of the largest are dropped.
    pub fn of_form(Sigma: &DMatrix<f64>, A: &DMatrix<f64>) -> Option<Self> {
        let G = A.clone().cholesky()?.l();
        let M = G.transpose() * Sigma * &G;
        let M = (&M + M.transpose()) * 0.5;
        let ev = SymmetricEigen::new(M).eigenvalues;
        let top = ev.iter().cloned().fold(0.0, f64::max);
        let lambda: Vec<f64> = ev.iter().cloned().filter(|&l| l > 1e-12 * top).collect();
        (top > 0.0 && top.is_finite()).then_some(Weighted { lambda })
    }

    fn top(&self) -> f64 {
        self.lambda.iter().cloned().fold(0.0, f64::max)
    }

    /// `K(s)`, `K'(s)` and `K''(s)` for `s < 1 / (2 lambda_max)`.
    fn cgf(&self, s: f64) -> (f64, f64, f64) {
        self.lambda.iter().fold((0.0, 0.0, 0.0), |(k, k1, k2), &l| {
            let d = 1.0 - 2.0 * l * s;
            (k - 0.5 * d.ln(), k1 + l / d, k2 + 2.0 * l * l / (d * d))
        })
    }

    /// The saddlepoint `s_hat` with `K'(s_hat) = x` (K' increases from 0 at `s -> -inf` to
    /// infinity at `1 / (2 lambda_max)`), by bisection.
    fn saddlepoint(&self, x: f64) -> f64 {
        let hi0 = 0.5 / self.top();
        let (mut lo, mut hi) = (-1.0, hi0);
        while self.cgf(lo).1 > x {
            lo *= 2.0;
        }
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if mid == lo || mid == hi {
                break;
            }
            if self.cgf(mid).1 > x {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        0.5 * (lo + hi)
    }

    /// `P(Q > x)` (Lugannani-Rice; module docs). Near the mean, where `w` and `v` vanish and the
    /// formula is 0/0, the normal approximation of `Q` is used instead.
    pub fn tail(&self, x: f64) -> f64 {
        let mean: f64 = self.lambda.iter().sum();
        let var: f64 = self.lambda.iter().map(|l| 2.0 * l * l).sum();
        let normal = Normal::standard();
        if x <= 0.0 {
            return 1.0;
        }
        let s = self.saddlepoint(x);
        let (k, _, k2) = self.cgf(s);
        let w = s.signum() * (2.0 * (s * x - k)).max(0.0).sqrt();
        let v = s * k2.sqrt();
        if w.abs() < 1e-4 || v.abs() < 1e-8 {
            return normal.sf((x - mean) / var.sqrt());
        }
        normal.sf(w) + normal.pdf(w) * (1.0 / v - 1.0 / w)
    }

    /// The `x` with `P(Q > x) = p`, for `0 < p < 0.5`, by bisection on the tail.
    pub fn quantile(&self, p: f64) -> f64 {
        let mean: f64 = self.lambda.iter().sum();
        let (mut lo, mut hi) = (mean, mean + self.top());
        while self.tail(hi) > p {
            lo = hi;
            hi = mean + 2.0 * (hi - mean);
        }
        bisect(lo, hi, |x| self.tail(x) > p)
    }
}

/// Bisection of a predicate true below the root and false above it, to the last bits.
fn bisect(mut lo: f64, mut hi: f64, below: impl Fn(f64) -> bool) -> f64 {
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if below(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Panels of the composite Simpson rule of [`window_upcrossing`].
const PANELS: usize = 2048;

/// `P(t_{k-1} <= g < t_k)` for the windowed sum of `L` independent `chi2_m` terms (module docs).
pub fn window_upcrossing(g: f64, L: usize, m: usize) -> f64 {
    let F = ChiSquared::new(m as f64).expect("m >= 1");
    let band = |x: f64| {
        if x <= 0.0 {
            0.0
        } else {
            let c = F.cdf(x);
            c * (1.0 - c)
        }
    };
    if L <= 1 {
        return band(g);
    }
    let U = ChiSquared::new(((L - 1) * m) as f64).expect("(L-1) m >= 1");
    // composite Simpson over [0, g] of f_U(s) band(g - s)
    let h = g / PANELS as f64;
    let f = |s: f64| U.pdf(s) * band(g - s);
    let mut sum = f(0.0) + f(g);
    for j in 1..PANELS {
        sum += f(j as f64 * h) * if j % 2 == 1 { 4.0 } else { 2.0 };
    }
    sum * h / 3.0
}

/// The `g` above the mean `L m` with `window_upcrossing(g, L, m) = p` (the upcrossing
/// probability falls with `g` there), for `p` below its value at the mean.
pub fn window_upcrossing_threshold(p: f64, L: usize, m: usize) -> f64 {
    let mean = (L * m) as f64;
    let (mut lo, mut hi) = (mean, 2.0 * mean + 10.0);
    while window_upcrossing(hi, L, m) > p {
        lo = hi;
        hi *= 2.0;
    }
    bisect(lo, hi, |g| window_upcrossing(g, L, m) > p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// Equal weights make `Q` a chi-square: the saddlepoint tail is within 3 % of the exact one
    /// and its quantile within 0.3 %, over the tails the detector uses.
    #[test]
    fn equal_weights_reproduce_the_chi_square_tail() {
        for n in [2usize, 5, 10, 30] {
            let q = Weighted { lambda: vec![1.0; n] };
            let chi = ChiSquared::new(n as f64).unwrap();
            for p in [1e-2, 1e-4, 1e-6] {
                let x = chi.inverse_cdf(1.0 - p);
                assert!((q.tail(x) / p - 1.0).abs() < 0.03, "n {n}, p {p}: {}", q.tail(x));
                assert!((q.quantile(p) / x - 1.0).abs() < 3e-3, "n {n}, p {p}: {} vs {x}", q.quantile(p));
            }
        }
    }

    /// Spread weights against a Monte Carlo of 2 x 10^6 draws of `sum lambda_j z_j^2`: the tail at
    /// the saddlepoint's 1e-3 quantile is 1e-3 within the sampling error (3 sigma), where the
    /// two-moment Satterthwaite quantile is off by far more.
    #[test]
    fn spread_weights_match_monte_carlo_where_two_moments_do_not() {
        let q = Weighted { lambda: vec![4.0, 1.0, 0.5, 0.3, 0.2, 0.1, 0.05, 0.05] };
        let p = 1e-3;
        let x = q.quantile(p);
        let (mean, var): (f64, f64) = (q.lambda.iter().sum(), q.lambda.iter().map(|l| 2.0 * l * l).sum());
        let (g, h) = (var / (2.0 * mean), 2.0 * mean * mean / var);
        let x_sat = g * ChiSquared::new(h).unwrap().inverse_cdf(1.0 - p);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 2_000_000;
        let (mut over, mut over_sat) = (0u64, 0u64);
        for _ in 0..n {
            let v: f64 = q
                .lambda
                .iter()
                .map(|l| {
                    l * {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        z * z
                    }
                })
                .sum();
            over += (v > x) as u64;
            over_sat += (v > x_sat) as u64;
        }
        let (f, f_sat) = (over as f64 / n as f64, over_sat as f64 / n as f64);
        let sigma = (p / n as f64).sqrt();
        assert!((f - p).abs() < 3.0 * sigma + 0.02 * p, "saddlepoint: {f} at its 1e-3 quantile {x}");
        assert!((f_sat - p).abs() > 10.0 * sigma, "Satterthwaite fits too: {f_sat} at {x_sat}");
    }

    /// A window of one term: the upcrossing probability is `F (1 - F)` in closed form; for
    /// `m = 2`, `F(g) = 1 - exp(-g/2)`.
    #[test]
    fn one_term_window_upcrossing_is_closed_form() {
        for g in [1.0, 5.0, 15.0] {
            let e = (-g / 2.0f64).exp();
            assert!((window_upcrossing(g, 1, 2) / ((1.0 - e) * e) - 1.0).abs() < 1e-12);
        }
        // two terms, m = 2: U is exponential (mean 2) and the integral is closed form,
        // int_0^g e^{-s/2}/2 (1 - e^{-(g-s)/2}) e^{-(g-s)/2} ds = e^{-g/2} (g/2 - 1 + e^{-g/2})
        for g in [2.0, 8.0, 20.0] {
            let e = (-g / 2.0f64).exp();
            let exact = e * (g / 2.0 - 1.0 + e);
            assert!((window_upcrossing(g, 2, 2) / exact - 1.0).abs() < 1e-8, "g {g}");
        }
    }

    /// The upcrossing probability of a window of 5 white `chi2_2` terms against 4 x 10^6 steps of
    /// such a sequence, at a threshold with probability 2e-3 per step: within the sampling error.
    #[test]
    fn window_upcrossing_matches_monte_carlo() {
        let (L, m, p) = (5usize, 2usize, 2e-3);
        let g = window_upcrossing_threshold(p, L, m);
        assert!((window_upcrossing(g, L, m) / p - 1.0).abs() < 1e-6);
        let chi = rand_distr::ChiSquared::new(m as f64).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut win = std::collections::VecDeque::from(vec![0.0; L]);
        let (mut prev, mut up, n) = (f64::INFINITY, 0u64, 4_000_000u64);
        for _ in 0..n {
            win.pop_front();
            win.push_back(chi.sample(&mut rng));
            let t: f64 = win.iter().sum();
            up += (prev <= g && t > g) as u64;
            prev = t;
        }
        let f = up as f64 / n as f64;
        assert!((f / p - 1.0).abs() < 3.0 / (p * n as f64).sqrt(), "{f} vs {p}");
        // an upcrossing is rarer than an exceedance: the runs above g last more than one step
        let over = 1.0 - ChiSquared::new((L * m) as f64).unwrap().cdf(g);
        assert!(over > 1.5 * p, "exceedance {over} vs upcrossing {p}");
    }
}
