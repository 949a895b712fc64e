//! Stability and observability analysis (DESIGN section 4, paper section III).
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
#![allow(non_snake_case)]

use nalgebra::{Complex, DMatrix, Matrix6};
use serde::Serialize;
use thiserror::Error;

use crate::linalg::{complex_det, singular_values, spectral_radius, LinalgError};
use crate::network::Delays;

#[derive(Debug, Error, PartialEq)]
pub enum AnalysisError {
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    #[error("the stability count by the argument principle did not settle (winding {0}); the closed loop has a root on or extremely near the circle")]
    WindingUnresolved(f64),
    #[error("shape mismatch: {0}")]
    Shape(String),
}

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

fn mat_pow(F: &Matrix6<f64>, p: usize) -> Matrix6<f64> {
    let mut M = Matrix6::identity();
    for _ in 0..p {
        M = F * M;
    }
    M
}

impl ClosedLoop {
    pub fn new(W: DMatrix<f64>, F: Matrix6<f64>, Dbar: Vec<Matrix6<f64>>, K: Vec<Matrix6<f64>>) -> Result<Self, AnalysisError> {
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

    /// `rho(Fhat)`.
    pub fn rho_delay_free(&self) -> Result<f64, AnalysisError> {
        Ok(spectral_radius(&self.fhat())?)
    }

    /// Theorem 1's left-hand side (eq. 18): `rho(W (x) F^(tau+1) - K Dbar_H (W (x) F^(tau+1)))`.
    pub fn theorem1_lhs(&self, tau: usize) -> Result<f64, AnalysisError> {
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

    /// Spectral radius of the augmented closed loop for the given delays.
    pub fn rho_augmented(&self, delays: &Delays) -> Result<f64, AnalysisError> {
        Ok(spectral_radius(&self.augmented(delays))?)
    }

    /// Number of eigenvalues `z` of the augmented closed loop with `|z| > radius`, counted by
    /// the argument principle: they are the zeros `w = 1/z` of
    /// `f(w) = det(I - sum_r w^(r+1) A_r)` inside `|w| < 1/radius`.
    pub fn count_roots_outside(&self, blocks: &[(usize, DMatrix<f64>)], radius: f64) -> Result<usize, AnalysisError> {
        let m = 6 * self.n();
        let rmax = blocks.iter().map(|(r, _)| *r).max().unwrap_or(0);
        let degree = m * (rmax + 1);
        let R = 1.0 / radius;
        let mut buf = vec![Complex::new(0.0, 0.0); m * m];
        let mut f = |theta: f64| -> Complex<f64> {
            let w = Complex::from_polar(R, theta);
            for (idx, v) in buf.iter_mut().enumerate() {
                *v = if idx / m == idx % m { Complex::new(1.0, 0.0) } else { Complex::new(0.0, 0.0) };
            }
            for (r, A) in blocks {
                let c = w.powu(*r as u32 + 1);
                for i in 0..m {
                    for j in 0..m {
                        let a = A[(i, j)];
                        if a != 0.0 {
                            buf[i * m + j] -= c * a;
                        }
                    }
                }
            }
            complex_det(&mut buf, m)
        };
        let samples = (4 * degree).max(256);
        let h = std::f64::consts::TAU / samples as f64;
        let mut total = 0.0;
        let mut prev = f(0.0);
        let mut prev_t = 0.0;
        for s in 1..=samples {
            let t = if s == samples { std::f64::consts::TAU } else { s as f64 * h };
            let cur = f(t);
            total += arg_change(&mut f, prev_t, prev, t, cur, 0)?;
            prev = cur;
            prev_t = t;
        }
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

/// Distributed observability of `(W (x) F, Dbar_H)` by the PBH test: for every eigenvalue
/// `lambda` of `W (x) F` (those of the symmetric `W`, as `F` has only the eigenvalue 1),
/// `rank [W (x) F - lambda I; Dbar_H] = 6N`. Returns `(observable, margin)` where the margin is
/// the smallest relative singular value over the eigenvalues.
pub fn distributed_observability(W: &DMatrix<f64>, F: &Matrix6<f64>, Dbar: &[Matrix6<f64>]) -> (bool, f64) {
    let n = W.nrows();
    let m = 6 * n;
    let eig = W.clone().symmetric_eigen().eigenvalues;
    let mut lambdas: Vec<f64> = eig.iter().copied().collect();
    lambdas.sort_by(|a, b| a.total_cmp(b));
    lambdas.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    let mut margin = f64::INFINITY;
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
    }
    (margin > 1e-9, margin)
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
    pub observability_margin: f64,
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
    let (observable, observability_margin) = distributed_observability(&cl.W, &cl.F, &cl.Dbar);
    let rho_delay_free = cl.rho_delay_free()?;
    progress("delay-free closed loop");
    let rho_augmented = cl.rho_augmented(delays)?;
    progress("augmented closed loop (actual delays)");
    let rho_augmented_worst = cl.rho_augmented(worst)?;
    progress("augmented closed loop (all links at taubar)");
    let taubar = delays.taubar();
    let theorem1 = (0..=taubar)
        .map(|tau| Ok(Theorem1Point { tau, lhs: cl.theorem1_lhs(tau)? }))
        .collect::<Result<Vec<_>, AnalysisError>>()?;
    let theorem1_tau_star = theorem1.iter().filter(|p| p.lhs < 1.0).map(|p| p.tau).max();
    let theorem1_holds = rho_delay_free < 1.0 && theorem1.last().is_some_and(|p| p.lhs < 1.0);
    let mut first_unstable = None;
    for d in 0..=scan_limit {
        if cl.uniform_delay_unstable_roots(d)? > 0 {
            first_unstable = Some(d);
            break;
        }
        progress("uniform delay scan");
    }
    let max_uniform_delay = match first_unstable {
        Some(0) => None,
        Some(d) => Some(d - 1),
        None => Some(scan_limit),
    };
    let stable = rho_augmented < 1.0;
    let stable_worst_case = rho_augmented_worst < 1.0;
    let agree = theorem1_holds == stable_worst_case;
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
            ". DISAGREEMENT: Theorem 1's test holds at taubar = {taubar} (lhs {:.6} < 1) but the augmented closed loop is unstable there; Theorem 1 is not a certificate.",
            theorem1.last().map(|p| p.lhs).unwrap_or(f64::NAN)
        ),
        (false, true) => format!(
            ". DISAGREEMENT: Theorem 1's test fails at taubar = {taubar} (lhs {:.6} >= 1) although the augmented closed loop is stable; the test is only sufficient.",
            theorem1.last().map(|p| p.lhs).unwrap_or(f64::NAN)
        ),
    };
    if !observable {
        verdict += " (W (x) F, Dbar_H) is NOT observable.";
    }
    Ok(AnalysisReport {
        observable,
        observability_margin,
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
    })
}
