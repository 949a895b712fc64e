//! Stability and observability analysis (docs/design.md §4, paper section III).
//!
//! - distributed observability of `(W (x) F, Dbar_H)` by the PBH rank test;
//! - the delay-free closed loop `Fhat = (I - K Dbar_H)(W (x) F)`;
//! - the augmented closed loop of eq. (16)-(17) for given delays, whose first block row is
//!   `(I - K Dbar_H)(W_r (x) F^(r+1))`, `r = 0..=max delay`, with identities below;
//! - Theorem 1's left-hand side `rho((I - K Dbar_H)(W (x) F^(tau+1)))` (eq. 18), which is *not* a
//!   certificate: the verdict comes from the augmented spectral radius;
//! - the largest uniform delay kept stable, by an argument-principle (Nyquist) count of the
//!   roots of `det(I - sum_r w^(r+1) A_r)` inside the unit disk, which scales to delays of
//!   hundreds of steps where a dense eigen-solve of the augmented matrix would not.

pub mod scalable;

use nalgebra::{Complex, DMatrix, Matrix6};
use rayon::prelude::*;
use serde::Serialize;
use thiserror::Error;

use crate::math::linalg::{complex_det, singular_values, spectral_radius, LinalgError};
use crate::math::model::{mat_pow, transition_powers};
use crate::math::network::Delays;
use scalable::{pbh_by_eigenspaces, StepOperator};

#[derive(Debug, Error, PartialEq)]
pub enum AnalysisError {
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    #[error("the stability count by the argument principle did not settle (winding {0}); the closed loop has a root on or extremely near the circle")]
    WindingUnresolved(f64),
    #[error("shape mismatch: {0}")]
    Shape(String),
    #[error(transparent)]
    Krylov(#[from] crate::math::krylov::KrylovError),
}

/// Largest `6N` for which [`ClosedLoop::rho_augmented`] brackets the radius by the root count
/// above the dense order limit.
pub const COUNT_MAX_DIM: usize = 60;
/// Relative width of that bracket.
pub const COUNT_RTOL: f64 = 1e-11;

/// The closed loop of one design: `W`, `F`, `Dbar_H = blockdiag(H_i^T H_i)`, `K = blockdiag(K_i)`.
#[derive(Debug, Clone)]
pub struct ClosedLoop {
    pub W: DMatrix<f64>,
    pub F: Matrix6<f64>,
    pub Dbar: Vec<Matrix6<f64>>,
    pub K: Vec<Matrix6<f64>>,
    /// `I - K_i H_i^T H_i` per sensor.
    IKD: Vec<Matrix6<f64>>,
}

impl ClosedLoop {
    pub fn new(
        W: DMatrix<f64>,
        F: Matrix6<f64>,
        Dbar: Vec<Matrix6<f64>>,
        K: Vec<Matrix6<f64>>,
    ) -> Result<Self, AnalysisError> {
        let n = W.nrows();
        if W.ncols() != n || Dbar.len() != n || K.len() != n {
            return Err(AnalysisError::Shape(format!(
                "W is {}x{}, {} Dbar blocks, {} gains",
                W.nrows(),
                W.ncols(),
                Dbar.len(),
                K.len()
            )));
        }
        let IKD = K.iter().zip(&Dbar).map(|(K, D)| Matrix6::identity() - K * D).collect();
        Ok(ClosedLoop { W, F, Dbar, K, IKD })
    }

    /// Number of sensors `N`.
    pub fn n(&self) -> usize {
        self.W.nrows()
    }

    /// `I - K_i H_i^T H_i` per sensor.
    pub fn ikd(&self) -> &[Matrix6<f64>] {
        &self.IKD
    }

    /// Order of the minimal realisation of the delayed closed loop (see
    /// [`ClosedLoop::augmented_minimal`]).
    pub fn minimal_order(&self, delays: &Delays) -> usize {
        let n = self.n();
        (0..n)
            .map(|j| {
                6 * (1
                    + (0..n).filter(|&i| i != j && self.W[(i, j)] != 0.0).map(|i| delays.tau(i, j)).max().unwrap_or(0))
            })
            .sum()
    }

    /// Whether the radii of this loop are computed densely (order up to
    /// [`scalable::DENSE_MAX_ORDER`]) or by the sparse step operator.
    pub fn dense_for(&self, delays: &Delays) -> bool {
        self.minimal_order(delays) <= scalable::DENSE_MAX_ORDER
    }

    /// `(I - K Dbar_H)(Wr (x) Phi)` as a dense `6N x 6N` matrix.
    fn block(&self, Wr: &DMatrix<f64>, Phi: &Matrix6<f64>) -> DMatrix<f64> {
        let n = self.n();
        let mut M = DMatrix::zeros(6 * n, 6 * n);
        for i in 0..n {
            for j in 0..n {
                let w = Wr[(i, j)];
                if w != 0.0 {
                    let B = (self.IKD[i] * Phi) * w;
                    M.view_mut((6 * i, 6 * j), (6, 6)).copy_from(&B);
                }
            }
        }
        M
    }

    /// The delay-free closed loop `Fhat = (I - K Dbar_H)(W (x) F)`.
    pub fn fhat(&self) -> DMatrix<f64> {
        self.block(&self.W, &self.F)
    }

    /// `rho(Fhat)` (dense up to order [`scalable::DENSE_MAX_ORDER`], else by the sparse operator).
    pub fn rho_delay_free(&self) -> Result<f64, AnalysisError> {
        self.theorem1_lhs(0)
    }

    /// Theorem 1's left-hand side (eq. 18): `rho(W (x) F^(tau+1) - K Dbar_H (W (x) F^(tau+1)))`
    /// (dense up to order [`scalable::DENSE_MAX_ORDER`], else by the sparse operator).
    pub fn theorem1_lhs(&self, tau: usize) -> Result<f64, AnalysisError> {
        if 6 * self.n() <= scalable::DENSE_MAX_ORDER {
            self.theorem1_lhs_dense(tau)
        } else {
            Ok(StepOperator::theorem1(self, tau).spectral_radius()?.rho)
        }
    }

    /// [`ClosedLoop::theorem1_lhs`] by a dense eigen-solve.
    pub fn theorem1_lhs_dense(&self, tau: usize) -> Result<f64, AnalysisError> {
        Ok(spectral_radius(&self.block(&self.W, &mat_pow(&self.F, tau + 1)))?)
    }

    /// The coefficient blocks `A_r = (I - K Dbar_H)(W_r (x) F^(r+1))` that are non-zero.
    pub fn delay_blocks(&self, delays: &Delays) -> Vec<(usize, DMatrix<f64>)> {
        (0..=delays.max_delay())
            .filter_map(|r| {
                let Wr = delays.split_weights(&self.W, r);
                (Wr.iter().any(|&w| w != 0.0)).then(|| (r, self.block(&Wr, &mat_pow(&self.F, r + 1))))
            })
            .collect()
    }

    /// The augmented closed-loop matrix of eq. (16)-(17) over `max delay + 1` blocks (blocks
    /// beyond the largest delay present only add zero eigenvalues).
    pub fn augmented(&self, delays: &Delays) -> DMatrix<f64> {
        let m = 6 * self.n();
        let L = delays.max_delay() + 1;
        let mut A = DMatrix::zeros(m * L, m * L);
        for (r, B) in self.delay_blocks(delays) {
            A.view_mut((0, r * m), (m, m)).copy_from(&B);
        }
        for b in 1..L {
            A.view_mut((b * m, (b - 1) * m), (m, m)).fill_with_identity();
        }
        A
    }

    /// A minimal realisation of the augmented closed loop: sensor `j` keeps only the history its
    /// slowest outgoing link needs, `x_j(k-1-s)` for `s = 0..=max_i tau_ij`. It has the same
    /// non-zero eigenvalues as [`ClosedLoop::augmented`] (the blocks it drops are pure delays
    /// that nobody reads) and is several times cheaper to solve.
    pub fn augmented_minimal(&self, delays: &Delays) -> DMatrix<f64> {
        self.augmented_minimal_with(delays, false)
    }

    /// The minimal augmented closed loop of the naive delay handling (`F` instead of
    /// `F^(tau+1)` on every link): the homogeneous part of its error recursion.
    pub fn augmented_minimal_naive(&self, delays: &Delays) -> DMatrix<f64> {
        self.augmented_minimal_with(delays, true)
    }

    /// Spectral radius of [`ClosedLoop::augmented_minimal_naive`] (sparse above
    /// [`scalable::DENSE_MAX_ORDER`]).
    pub fn rho_augmented_naive(&self, delays: &Delays) -> Result<f64, AnalysisError> {
        if self.dense_for(delays) {
            Ok(spectral_radius(&self.augmented_minimal_naive(delays))?)
        } else {
            Ok(StepOperator::delayed(self, delays, true).spectral_radius()?.rho)
        }
    }

    /// Order of [`ClosedLoop::augmented_minimal`]: `6 sum_j (max_i tau_ij + 1)`.
    pub fn augmented_minimal_order(&self, delays: &Delays) -> usize {
        6 * self.history(delays).iter().map(|h| h + 1).sum::<usize>()
    }

    /// Per sensor `j`, the history its slowest outgoing link needs: `max_i tau_ij`.
    fn history(&self, delays: &Delays) -> Vec<usize> {
        let n = self.n();
        (0..n)
            .map(|j| (0..n).filter(|&i| i != j && self.W[(i, j)] != 0.0).map(|i| delays.tau(i, j)).max().unwrap_or(0))
            .collect()
    }

    fn augmented_minimal_with(&self, delays: &Delays, naive: bool) -> DMatrix<f64> {
        let n = self.n();
        let hist = self.history(delays);
        let mut off = vec![0usize; n + 1];
        for j in 0..n {
            off[j + 1] = off[j] + hist[j] + 1;
        }
        let m = 6 * off[n];
        let mut A = DMatrix::zeros(m, m);
        let pows = transition_powers(&self.F, delays.max_delay() + 1);
        for i in 0..n {
            for j in 0..n {
                let w = self.W[(i, j)];
                if w == 0.0 {
                    continue;
                }
                let tau = if i == j { 0 } else { delays.tau(i, j) };
                let B = (self.IKD[i] * pows[if naive { 1 } else { tau + 1 }]) * w;
                A.view_mut((6 * off[i], 6 * (off[j] + tau)), (6, 6)).copy_from(&B);
            }
            for s in 1..=hist[i] {
                A.view_mut((6 * (off[i] + s), 6 * (off[i] + s - 1)), (6, 6)).fill_with_identity();
            }
        }
        A
    }

    /// Spectral radius of the augmented closed loop for the given delays (computed on the
    /// minimal realisation: a dense eigen-solve up to order [`scalable::DENSE_MAX_ORDER`], above
    /// it Krylov-Schur on the block-sparse [`StepOperator`]).
    ///
    /// Few sensors with long delays (order above the dense limit, `6N <= COUNT_MAX_DIM`): the
    /// eigenvalues cluster near the radius and Krylov-Schur converges slowly or not at all, so
    /// the radius is bracketed by the argument-principle count instead
    /// ([`ClosedLoop::rho_augmented_by_count`]), Krylov-Schur being the fallback.
    pub fn rho_augmented(&self, delays: &Delays) -> Result<f64, AnalysisError> {
        if self.dense_for(delays) {
            self.rho_augmented_dense(delays)
        } else {
            if 6 * self.n() <= COUNT_MAX_DIM {
                if let Ok(r) = self.rho_augmented_by_count(delays, COUNT_RTOL) {
                    return Ok(r);
                }
            }
            Ok(StepOperator::delayed(self, delays, false).spectral_radius()?.rho)
        }
    }

    /// The augmented spectral radius by bisection on the argument-principle count
    /// ([`ClosedLoop::count_roots_outside`]): `count(hi) = 0` and `count(lo) >= 1` bracket it,
    /// halved until `hi - lo <= rtol hi`; the midpoint is returned (within `rtol / 2` relative).
    /// A circle through a root (winding unresolved) is moved outwards by 1e-9 relative.
    /// Each count costs `4 N_s (6N)^3 / 3` with `N_s = 6N (max delay + 1)` samples per turn: for
    /// few sensors, not for large networks.
    pub fn rho_augmented_by_count(&self, delays: &Delays, rtol: f64) -> Result<f64, AnalysisError> {
        let blocks = self.delay_blocks(delays);
        let degree = (6 * self.n() * (delays.max_delay() + 1)) as f64;
        let count = |r: f64| -> Result<usize, AnalysisError> {
            let mut r = r;
            for _ in 0..3 {
                match self.count_roots_outside(&blocks, r) {
                    Err(AnalysisError::WindingUnresolved(_)) => r *= 1.0 + 1e-9,
                    x => return x,
                }
            }
            self.count_roots_outside(&blocks, r)
        };
        let mut hi = 1.0f64;
        while count(hi)? > 0 {
            hi *= 1.1;
            if degree * hi.ln() > 600.0 {
                return Err(AnalysisError::WindingUnresolved(f64::NAN));
            }
        }
        let mut lo = 0.95 * hi;
        while count(lo)? == 0 {
            hi = lo;
            lo *= 0.95;
            // |w|^degree = lo^-degree must stay representable in the determinant
            if -degree * lo.ln() > 600.0 {
                return Err(AnalysisError::WindingUnresolved(f64::NAN));
            }
        }
        while hi - lo > rtol * hi {
            let mid = 0.5 * (lo + hi);
            if count(mid)? == 0 {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        Ok(0.5 * (lo + hi))
    }

    /// [`ClosedLoop::rho_augmented`] by a dense eigen-solve of the minimal realisation.
    pub fn rho_augmented_dense(&self, delays: &Delays) -> Result<f64, AnalysisError> {
        Ok(spectral_radius(&self.augmented_minimal(delays))?)
    }

    /// Number of eigenvalues `z` of the augmented closed loop with `|z| > radius`, counted by
    /// the argument principle: they are the zeros `w = 1/z` of
    /// `f(w) = det(I - sum_r w^(r+1) A_r)` inside `|w| < 1/radius`.
    pub fn count_roots_outside(&self, blocks: &[(usize, DMatrix<f64>)], radius: f64) -> Result<usize, AnalysisError> {
        let m = 6 * self.n();
        let rmax = blocks.iter().map(|(r, _)| *r).max().unwrap_or(0);
        let degree = m * (rmax + 1);
        let R = 1.0 / radius;
        // the non-zero entries of every block, row-major index: the blocks are sparse (one
        // 6 x 6 block per link of that delay), so each sample assembles only these
        let nz: Vec<(u32, Vec<(usize, f64)>)> = blocks
            .iter()
            .map(|(r, A)| {
                let e = (0..m * m).map(|idx| (idx, A[(idx / m, idx % m)])).filter(|&(_, a)| a != 0.0).collect();
                (*r as u32 + 1, e)
            })
            .collect();
        let f = |theta: f64, buf: &mut Vec<Complex<f64>>| -> Complex<f64> {
            let w = Complex::from_polar(R, theta);
            buf.fill(Complex::new(0.0, 0.0));
            for i in 0..m {
                buf[i * m + i] = Complex::new(1.0, 0.0);
            }
            for (p, e) in &nz {
                let c = w.powu(*p);
                for &(idx, a) in e {
                    buf[idx] -= c * a;
                }
            }
            complex_det(buf, m)
        };
        // The coefficients are real, so f(conj w) = conj f(w): the change of arg f over the lower
        // half circle equals the change over the upper half, and only [0, pi] is sampled (at the
        // same spacing as the whole circle would be: (4 degree).max(256) samples per turn).
        let half = (4 * degree).max(256).div_ceil(2);
        let h = std::f64::consts::PI / half as f64;
        let t: Vec<f64> = (0..=half).map(|s| if s == half { std::f64::consts::PI } else { s as f64 * h }).collect();
        // the samples are independent (a determinant each): in parallel, each value the same
        // bits as one after the other; the arg changes are summed in order below
        let samples: Vec<Complex<f64>> =
            t.par_iter().map_init(|| vec![Complex::new(0.0, 0.0); m * m], |buf, &theta| f(theta, buf)).collect();
        let mut buf = vec![Complex::new(0.0, 0.0); m * m];
        let mut refine = |theta: f64| f(theta, &mut buf);
        let mut total = 0.0;
        for s in 1..=half {
            total += arg_change(&mut refine, t[s - 1], samples[s - 1], t[s], samples[s], 0)?;
        }
        total *= 2.0;
        let winding = total / std::f64::consts::TAU;
        let rounded = winding.round();
        if (winding - rounded).abs() > 0.05 || rounded < 0.0 {
            return Err(AnalysisError::WindingUnresolved(winding));
        }
        Ok(rounded as usize)
    }

    /// Whether every link at the same delay `d` keeps the closed loop stable, and the count of
    /// unstable roots.
    pub fn uniform_delay_unstable_roots(&self, d: usize) -> Result<usize, AnalysisError> {
        let blocks = self.uniform_blocks(d);
        self.count_roots_outside(&blocks, 1.0)
    }

    fn uniform_blocks(&self, d: usize) -> Vec<(usize, DMatrix<f64>)> {
        let n = self.n();
        let diag = DMatrix::from_fn(n, n, |i, j| if i == j { self.W[(i, i)] } else { 0.0 });
        let off = DMatrix::from_fn(n, n, |i, j| if i != j { self.W[(i, j)] } else { 0.0 });
        let A0 = self.block(&diag, &self.F);
        let Ad = self.block(&off, &mat_pow(&self.F, d + 1));
        if d == 0 {
            vec![(0, A0 + Ad)]
        } else {
            vec![(0, A0), (d, Ad)]
        }
    }
}

/// Change of `arg f` from `t0` to `t1`, bisecting where the change looks too large to be
/// resolved (more than 0.5 rad between samples).
fn arg_change<F: FnMut(f64) -> Complex<f64>>(
    f: &mut F,
    t0: f64,
    f0: Complex<f64>,
    t1: f64,
    f1: Complex<f64>,
    depth: u32,
) -> Result<f64, AnalysisError> {
    if f0.norm() == 0.0 || f1.norm() == 0.0 {
        return Err(AnalysisError::WindingUnresolved(f64::NAN));
    }
    let d = (f1 / f0).arg();
    if d.abs() <= 0.5 || depth >= 40 {
        return Ok(d);
    }
    let tm = 0.5 * (t0 + t1);
    let fm = f(tm);
    Ok(arg_change(f, t0, f0, tm, fm, depth + 1)? + arg_change(f, tm, fm, t1, f1, depth + 1)?)
}

/// The PBH test of distributed observability.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Observability {
    /// `rank [W (x) F - lambda I; Dbar_H] = 6N` for every eigenvalue `lambda`.
    pub observable: bool,
    /// The rank holds for every eigenvalue with `|lambda| >= 1` (enough for a stabilising gain).
    pub detectable: bool,
    /// Smallest relative singular value of the PBH matrix over the eigenvalues.
    pub margin: f64,
    /// Eigenvalues of `W (x) F` whose modes are unobservable.
    pub unobservable_eigenvalues: Vec<f64>,
}

/// Distributed observability of `(W (x) F, Dbar_H)` by the PBH test: for every eigenvalue
/// `lambda` of `W (x) F` (those of the symmetric `W`, as `F` has only the eigenvalue 1),
/// `rank [W (x) F - lambda I; Dbar_H] = 6N`. A singular `W` (e.g. Metropolis weights on a 6-cycle
/// have the eigenvalue 0 twice) leaves the velocity modes at `lambda = 0` unobservable: the pair
/// is then only detectable, which is all the stability of the error needs.
pub fn distributed_observability(W: &DMatrix<f64>, F: &Matrix6<f64>, Dbar: &[Matrix6<f64>]) -> Observability {
    let n = W.nrows();
    let m = 6 * n;
    let eig = W.clone().symmetric_eigen().eigenvalues;
    let mut lambdas: Vec<f64> = eig.iter().copied().collect();
    lambdas.sort_by(|a, b| a.total_cmp(b));
    lambdas.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    let mut margin = f64::INFINITY;
    let mut unobservable = Vec::new();
    for lambda in lambdas {
        let mut S = DMatrix::zeros(2 * m, m);
        for i in 0..n {
            for j in 0..n {
                let B = F * W[(i, j)];
                S.view_mut((6 * i, 6 * j), (6, 6)).copy_from(&B);
            }
            S.view_mut((m + 6 * i, 6 * i), (6, 6)).copy_from(&Dbar[i]);
        }
        for a in 0..m {
            S[(a, a)] -= lambda;
        }
        let s = singular_values(&S);
        let rel = s[m - 1] / s[0].max(f64::MIN_POSITIVE);
        margin = margin.min(rel);
        if rel <= 1e-9 {
            unobservable.push(lambda);
        }
    }
    Observability {
        observable: unobservable.is_empty(),
        detectable: unobservable.iter().all(|l| l.abs() < 1.0 - 1e-9),
        margin,
        unobservable_eigenvalues: unobservable,
    }
}

/// One point of Theorem 1's test.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Theorem1Point {
    pub tau: usize,
    pub lhs: f64,
}

/// Everything `delaytrack analyze` reports.
#[derive(Debug, Clone, Serialize)]
pub struct AnalysisReport {
    pub observable: bool,
    pub detectable: bool,
    pub observability: Observability,
    pub rho_delay_free: f64,
    pub rho_augmented: f64,
    pub rho_augmented_worst: f64,
    pub taubar: usize,
    pub max_delay: usize,
    pub theorem1: Vec<Theorem1Point>,
    /// Largest `tau` in `0..=taubar` with Theorem 1's left-hand side below 1 (None if none).
    pub theorem1_tau_star: Option<usize>,
    pub theorem1_holds: bool,
    /// Largest `D` such that every uniform delay `0..=D` on all links is stable; None if even
    /// delay 0 is unstable.
    pub max_uniform_delay: Option<usize>,
    /// The scan stopped at the first unstable uniform delay, or at this bound.
    pub uniform_scan_limit: usize,
    pub first_unstable_uniform_delay: Option<usize>,
    pub stable: bool,
    pub stable_worst_case: bool,
    pub agree: bool,
    pub verdict: String,
    /// Which computations were replaced by scalable ones (or limited) for this network's size.
    pub notes: Vec<String>,
}

/// Runs the full analysis of a closed loop for its delays (and the worst case with every link at
/// `taubar`), scanning uniform delays up to `scan_limit`. `progress` is called after each step.
pub fn analyze(
    cl: &ClosedLoop,
    delays: &Delays,
    worst: &Delays,
    scan_limit: usize,
    mut progress: impl FnMut(&str),
) -> Result<AnalysisReport, AnalysisError> {
    let n = cl.n();
    let mut notes = Vec::new();
    let large = n > scalable::DENSE_ANALYSIS_MAX_SENSORS;
    let observability = observability_of(cl, large, &mut notes);
    size_notes(cl, delays, worst, &mut notes);
    let rho_delay_free = cl.rho_delay_free()?;
    progress("delay-free closed loop");
    let rho_augmented = cl.rho_augmented(delays)?;
    progress("augmented closed loop (actual delays)");
    let rho_augmented_worst = if worst == delays { rho_augmented } else { cl.rho_augmented(worst)? };
    progress("augmented closed loop (all links at taubar)");
    let taubar = delays.taubar();
    let theorem1 = (0..=taubar)
        .map(|tau| Ok(Theorem1Point { tau, lhs: cl.theorem1_lhs(tau)? }))
        .collect::<Result<Vec<_>, AnalysisError>>()?;
    let theorem1_tau_star = theorem1.iter().filter(|p| p.lhs < 1.0).map(|p| p.tau).max();
    let theorem1_holds = rho_delay_free < 1.0 && theorem1.last().is_some_and(|p| p.lhs < 1.0);
    let scan_limit = if large && scan_limit > taubar {
        notes.push(format!(
            "N = {n}: uniform-delay scan by the sparse radius of each uniform loop, up to taubar = {taubar} (not {scan_limit})"
        ));
        taubar
    } else {
        if large {
            notes.push(format!("N = {n}: uniform-delay scan by the sparse radius of each uniform loop"));
        }
        scan_limit
    };
    let first_unstable = first_unstable_uniform_delay(cl, large, scan_limit, &mut progress)?;
    let max_uniform_delay = match first_unstable {
        Some(0) => None,
        Some(d) => Some(d - 1),
        None => Some(scan_limit),
    };
    let stable = rho_augmented < 1.0;
    let stable_worst_case = rho_augmented_worst < 1.0;
    let agree = theorem1_holds == stable_worst_case;
    let verdict = verdict(
        rho_augmented,
        rho_augmented_worst,
        taubar,
        theorem1_holds,
        theorem1.last().map(|p| p.lhs).unwrap_or(f64::NAN),
        &observability,
    );
    Ok(AnalysisReport {
        observable: observability.observable,
        detectable: observability.detectable,
        observability,
        rho_delay_free,
        rho_augmented,
        rho_augmented_worst,
        taubar,
        max_delay: delays.max_delay(),
        theorem1,
        theorem1_tau_star,
        theorem1_holds,
        max_uniform_delay,
        uniform_scan_limit: scan_limit,
        first_unstable_uniform_delay: first_unstable,
        stable,
        stable_worst_case,
        agree,
        verdict,
        notes,
    })
}

/// The PBH test of `cl` (by eigenspaces of `W` for a `large` network, noted in `notes`).
fn observability_of(cl: &ClosedLoop, large: bool, notes: &mut Vec<String>) -> Observability {
    if large {
        notes.push(format!(
            "N = {} > {}: PBH test by eigenspaces of W (one 3m x 3m Gram matrix per eigenvalue) instead of the dense 12N x 6N SVDs",
            cl.n(),
            scalable::DENSE_ANALYSIS_MAX_SENSORS
        ));
        pbh_by_eigenspaces(&cl.W, &cl.Dbar)
    } else {
        distributed_observability(&cl.W, &cl.F, &cl.Dbar)
    }
}

/// Notes of the radii computed by the sparse operator instead of densely, for this size.
fn size_notes(cl: &ClosedLoop, delays: &Delays, worst: &Delays, notes: &mut Vec<String>) {
    let n = cl.n();
    if 6 * n > scalable::DENSE_MAX_ORDER {
        notes.push(format!(
            "order 6N = {} > {}: rho(Fhat) and Theorem 1 by Krylov-Schur on the sparse operator",
            6 * n,
            scalable::DENSE_MAX_ORDER
        ));
    }
    for (what, d) in [("actual delays", delays), ("all links at taubar", worst)] {
        if !cl.dense_for(d) {
            notes.push(format!(
                "augmented loop ({what}) of order {} > {}: radius by Krylov-Schur on the block-sparse step operator",
                cl.minimal_order(d),
                scalable::DENSE_MAX_ORDER
            ));
        }
    }
}

/// The first uniform delay `0..=scan_limit` (every link at it) whose closed loop is not
/// asymptotically stable: by the root count, or for a `large` network the sparse radius.
fn first_unstable_uniform_delay(
    cl: &ClosedLoop,
    large: bool,
    scan_limit: usize,
    progress: &mut impl FnMut(&str),
) -> Result<Option<usize>, AnalysisError> {
    for d in 0..=scan_limit {
        // a root on (or numerically at) the unit circle is not asymptotic stability either
        let unstable = if large {
            StepOperator::uniform(cl, d).spectral_radius()?.rho >= 1.0
        } else {
            match cl.uniform_delay_unstable_roots(d) {
                Ok(count) => count > 0,
                Err(AnalysisError::WindingUnresolved(_)) => true,
                Err(e) => return Err(e),
            }
        };
        if unstable {
            return Ok(Some(d));
        }
        progress("uniform delay scan");
    }
    Ok(None)
}

/// The analysis' verdict: stability for the actual delays and with every link at `taubar`,
/// whether Theorem 1's test (its left-hand side at `taubar`: `lhs_at_taubar`) agrees, and
/// what observability allows.
fn verdict(
    rho_augmented: f64,
    rho_augmented_worst: f64,
    taubar: usize,
    theorem1_holds: bool,
    lhs_at_taubar: f64,
    observability: &Observability,
) -> String {
    let stable = rho_augmented < 1.0;
    let stable_worst_case = rho_augmented_worst < 1.0;
    let mut verdict = if stable {
        format!("STABLE for the actual delays: augmented spectral radius {rho_augmented:.6} < 1")
    } else {
        format!("UNSTABLE for the actual delays: augmented spectral radius {rho_augmented:.6} >= 1")
    };
    verdict += &if stable_worst_case {
        format!("; stable with every link at taubar = {taubar} (radius {rho_augmented_worst:.6})")
    } else {
        format!("; NOT stable with every link at taubar = {taubar} (radius {rho_augmented_worst:.6} >= 1)")
    };
    verdict += &match (theorem1_holds, stable_worst_case) {
        (true, true) => ". Theorem 1's test agrees.".to_string(),
        (false, false) => ". Theorem 1's test also fails.".to_string(),
        (true, false) => format!(
            ". DISAGREEMENT: Theorem 1's test holds at taubar = {taubar} (lhs {lhs_at_taubar:.6} < 1) but the augmented closed loop is unstable there; Theorem 1 is not a certificate."
        ),
        (false, true) => format!(
            ". DISAGREEMENT: Theorem 1's test fails at taubar = {taubar} (lhs {lhs_at_taubar:.6} >= 1) although the augmented closed loop is stable; the test is only sufficient."
        ),
    };
    if !observability.detectable {
        verdict += " (W (x) F, Dbar_H) is NOT detectable: no gain can stabilise it.";
    } else if !observability.observable {
        verdict += &format!(
            " (W (x) F, Dbar_H) is detectable but not observable (unobservable eigenvalues {:?} of W (x) F, all inside the unit circle).",
            observability.unobservable_eigenvalues
        );
    }
    verdict
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::gain::tuned;
    use crate::run::scenario::{Overrides, Scenario};

    fn paper(delays: &str) -> (Scenario, ClosedLoop) {
        let sc =
            Scenario::load(None, &Overrides { delays: Some(delays.parse().unwrap()), ..Default::default() }).unwrap();
        let K = tuned::family(&sc.system.Dbar, 0.5, 1.0);
        let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), K).unwrap();
        (sc, cl)
    }

    /// The minimal realisation has the spectral radius of the paper's augmented matrix (16).
    #[test]
    fn minimal_realisation_has_same_radius() {
        for d in ["uniform:6:1", "uniform:9:2", "constant:4", "zero"] {
            let (sc, cl) = paper(d);
            let full = spectral_radius(&cl.augmented(&sc.system.delays)).unwrap();
            let min = cl.rho_augmented(&sc.system.delays).unwrap();
            assert!((full - min).abs() < 1e-9, "{d}: {full} vs {min}");
        }
    }

    /// The radius bracketed by the argument-principle count equals the dense eigen-solve of the
    /// minimal realisation (1e-9 relative) for heterogeneous and uniform delays, stable or not.
    #[test]
    fn radius_by_count_equals_dense() {
        for d in ["uniform:9:2", "constant:12", "uniform:20:3"] {
            let (sc, cl) = paper(d);
            let dense = cl.rho_augmented_dense(&sc.system.delays).unwrap();
            let count = cl.rho_augmented_by_count(&sc.system.delays, COUNT_RTOL).unwrap();
            assert!((count / dense - 1.0).abs() < 1e-9, "{d}: count {count} vs dense {dense}");
        }
        let sc = Scenario::load(None, &Overrides { delays: Some("constant:3".parse().unwrap()), ..Default::default() })
            .unwrap();
        let cl = ClosedLoop::new(
            sc.system.W.clone(),
            sc.system.F(),
            sc.system.Dbar.clone(),
            tuned::family(&sc.system.Dbar, 2.5, 0.5),
        )
        .unwrap();
        let dense = cl.rho_augmented_dense(&sc.system.delays).unwrap();
        assert!(dense > 1.0);
        let count = cl.rho_augmented_by_count(&sc.system.delays, COUNT_RTOL).unwrap();
        assert!((count / dense - 1.0).abs() < 1e-9, "unstable: count {count} vs dense {dense}");
    }

    /// With no delay the augmented loop is the delay-free Fhat, and Theorem 1's lhs at tau = 0
    /// is rho(Fhat).
    #[test]
    fn zero_delay_limits() {
        let (sc, cl) = paper("zero");
        let r0 = cl.rho_delay_free().unwrap();
        assert!((cl.rho_augmented(&sc.system.delays).unwrap() - r0).abs() < 1e-12);
        assert!((cl.theorem1_lhs(0).unwrap() - r0).abs() < 1e-12);
    }

    /// The argument-principle count equals the number of augmented eigenvalues outside a circle,
    /// counted from a dense eigen-solve, for several radii and uniform delays.
    #[test]
    fn nyquist_count_matches_dense_eigenvalues() {
        let (sc, cl) = paper("zero");
        for d in [0usize, 1, 3, 8] {
            let delays = Delays::constant(&sc.system.graph, d, d).unwrap();
            let A = cl.augmented(&delays);
            let n = A.nrows();
            let ev = faer::Mat::<f64>::from_fn(n, n, |i, j| A[(i, j)]).eigenvalues().unwrap();
            let mut mods: Vec<f64> = ev.iter().map(|z| z.re.hypot(z.im)).collect();
            mods.sort_by(|a, b| b.total_cmp(a));
            // radii between distinct moduli, well away from any eigenvalue
            for q in [0usize, 3, 10] {
                let r = 0.5 * (mods[q] + mods[q + 1]);
                if (mods[q] - mods[q + 1]) < 1e-3 {
                    continue;
                }
                let want = mods.iter().filter(|&&m| m > r).count();
                let got = cl.count_roots_outside(&cl.uniform_blocks(d), r).unwrap();
                assert_eq!(got, want, "d = {d}, r = {r}");
            }
            let stable = mods[0] < 1.0;
            assert_eq!(cl.uniform_delay_unstable_roots(d).unwrap() == 0, stable, "d = {d}");
        }
    }

    /// A gain that destabilises: the PBH test does not depend on K, the verdict reports
    /// instability and no stable uniform delay.
    #[test]
    fn unstable_gain_is_reported() {
        let sc = Scenario::load(None, &Overrides { delays: Some("constant:2".parse().unwrap()), ..Default::default() })
            .unwrap();
        let K = tuned::family(&sc.system.Dbar, 2.5, 0.5);
        let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), K).unwrap();
        let rep = analyze(&cl, &sc.system.delays, &sc.system.worst_case_delays(), 3, |_| {}).unwrap();
        assert!(rep.detectable);
        assert!(!rep.stable && rep.rho_augmented > 1.0);
        assert!(rep.verdict.starts_with("UNSTABLE"));
        assert_eq!(rep.max_uniform_delay, None);
    }
}

#[cfg(test)]
mod observability_tests {
    use super::*;
    use crate::math::measurement::{Dbar_block, H_matrix};
    use crate::math::model::{MotionModel, Ncv};
    use crate::math::network::{metropolis_weights, Graph};

    fn setup(g: &Graph, pos: &[[f64; 3]]) -> (DMatrix<f64>, Matrix6<f64>, Vec<Matrix6<f64>>) {
        let D = (0..g.n()).map(|i| Dbar_block(&H_matrix(pos, g, i))).collect();
        (metropolis_weights(g), Ncv { T: 0.1, sigma_q: 0.0 }.F(), D)
    }

    const POS: [[f64; 3]; 6] =
        [[1.0, 2.0, 0.5], [7.0, 1.0, 3.0], [9.0, 6.0, 1.0], [5.0, 9.0, 8.0], [1.0, 7.0, 4.0], [3.0, 4.0, 9.5]];

    /// Metropolis weights on the 6-cycle have eigenvalue 0 (twice): at lambda = 0 the velocity
    /// modes of those eigenvectors are invisible, so the pair is detectable, not observable.
    /// A 5-cycle's W = (I + A)/3 is non-singular and the pair is observable.
    #[test]
    fn cycle_observability_follows_the_spectrum_of_w() {
        let (W, F, D) = setup(&Graph::cycle(6).unwrap(), &POS);
        let o = distributed_observability(&W, &F, &D);
        assert!(!o.observable && o.detectable);
        assert_eq!(o.unobservable_eigenvalues.len(), 1);
        assert!(o.unobservable_eigenvalues[0].abs() < 1e-9);
        let (W, F, D) = setup(&Graph::cycle(5).unwrap(), &POS[..5]);
        let o = distributed_observability(&W, &F, &D);
        assert!(o.observable && o.detectable, "{o:?}");
    }

    /// With all measurement blocks zero but one sensor's, detectability still fails only if a
    /// mode on or outside the unit circle is hidden: the consensus mode lambda = 1 is seen through
    /// sensor 0 only if its H has full position rank. Here sensor 0 alone (rank 2) cannot see it.
    #[test]
    fn undetectable_when_position_rank_is_missing() {
        let g = Graph::cycle(5).unwrap();
        let (W, F, mut D) = setup(&g, &POS[..5]);
        for d in D.iter_mut().skip(1) {
            *d = Matrix6::zeros();
        }
        let o = distributed_observability(&W, &F, &D);
        assert!(!o.detectable);
        assert!(o.unobservable_eigenvalues.iter().any(|l| (l - 1.0).abs() < 1e-9));
    }
}
