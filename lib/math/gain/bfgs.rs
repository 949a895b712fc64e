//! The quasi-Newton minimiser shared by the `optimal` gain and the joint weight design: BFGS on
//! the inverse Hessian with an Armijo backtracking line search (40 halvings) in which a step is
//! accepted only when its point is certified (stable), so every iterate of the design is. With
//! [`BfgsOptions::memory`] the inverse Hessian is the limited-memory one of the last pairs
//! (L-BFGS, the two-loop recursion of Nocedal and Wright, *Numerical Optimization*, Alg. 7.4), for
//! parameter vectors too long for a dense matrix (tens of thousands on 100 sensors).

use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use super::GainError;

/// Which stopping rule ended an optimisation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopRule {
    /// `||grad||_inf / J <= grad_tol`.
    Gradient,
    /// Successive relative decreases below `rel_tol`.
    RelativeDecrease,
    /// No certified decrease along the search direction (40 halvings).
    LineSearch,
    /// `max_iterations` reached.
    IterationCap,
}

impl StopRule {
    pub fn as_str(&self) -> &'static str {
        match self {
            StopRule::Gradient => "gradient",
            StopRule::RelativeDecrease => "relative-decrease",
            StopRule::LineSearch => "line-search",
            StopRule::IterationCap => "iteration-cap",
        }
    }
}

/// A smooth objective `J(theta)` whose accepted points must pass a certificate.
pub(crate) trait CertifiedObjective {
    /// What an evaluation yields besides `J` (the decoded parameters, horizons, ...).
    type Point;
    /// `J(theta)` with its point, or `None` where `J` is not finite.
    fn value(&mut self, th: &DVector<f64>) -> Result<Option<(f64, Self::Point)>, GainError>;
    /// Whether the point is certified stable.
    fn certified(&mut self, p: &Self::Point) -> Result<bool, GainError>;
    /// `dJ/dtheta` at the point.
    fn gradient(&mut self, p: &Self::Point) -> Result<DVector<f64>, GainError>;
    /// Takes back a point the minimiser is done with (a rejected trial, a replaced iterate), so
    /// that its buffers can serve the next evaluation.
    fn recycle(&mut self, _p: Self::Point) {}
}

/// When to stop.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BfgsOptions {
    pub max_iterations: usize,
    /// Stop when `||grad||_inf / J` is at most this.
    pub grad_tol: f64,
    /// Stop after `small_steps` relative decreases in a row below this.
    pub rel_tol: f64,
    pub small_steps: usize,
    /// When the line search fails along a quasi-Newton direction, retry once along the gradient.
    pub restart_on_failure: bool,
    /// `Some(m)`: L-BFGS with the last `m` pairs instead of the dense inverse Hessian.
    pub memory: Option<usize>,
}

/// The inverse-Hessian approximation: dense, or the last pairs `(s, y, 1 / s^T y)`.
enum InverseHessian {
    Dense(DMatrix<f64>),
    Limited { m: usize, pairs: std::collections::VecDeque<(DVector<f64>, DVector<f64>, f64)> },
}

impl InverseHessian {
    fn new(dim: usize, memory: Option<usize>) -> Self {
        match memory {
            None => InverseHessian::Dense(DMatrix::identity(dim, dim)),
            Some(m) => InverseHessian::Limited { m: m.max(1), pairs: Default::default() },
        }
    }

    fn is_identity(&self) -> bool {
        match self {
            InverseHessian::Dense(H) => H.is_identity(0.0),
            InverseHessian::Limited { pairs, .. } => pairs.is_empty(),
        }
    }

    fn reset(&mut self) {
        match self {
            InverseHessian::Dense(H) => H.fill_with_identity(),
            InverseHessian::Limited { pairs, .. } => pairs.clear(),
        }
    }

    /// `-H g`.
    fn direction(&self, g: &DVector<f64>) -> DVector<f64> {
        match self {
            InverseHessian::Dense(H) => -(H * g),
            InverseHessian::Limited { pairs, .. } => {
                // two-loop recursion, initial matrix (s^T y / y^T y) I of the newest pair
                let mut q = g.clone();
                let mut a = Vec::with_capacity(pairs.len());
                for (s, y, rho) in pairs.iter().rev() {
                    let ai = rho * s.dot(&q);
                    q.axpy(-ai, y, 1.0);
                    a.push(ai);
                }
                if let Some((s, y, _)) = pairs.back() {
                    q *= s.dot(y) / y.dot(y);
                }
                for ((s, y, rho), ai) in pairs.iter().zip(a.iter().rev()) {
                    let b = rho * y.dot(&q);
                    q.axpy(ai - b, s, 1.0);
                }
                -q
            }
        }
    }

    /// The update with the step `s` and the gradient change `y` (skipped unless `s^T y > 0`).
    fn update(&mut self, s: DVector<f64>, y: DVector<f64>) {
        let sy = s.dot(&y);
        if sy <= 1e-300 {
            return;
        }
        let rho = 1.0 / sy;
        match self {
            InverseHessian::Dense(H) => {
                let dim = s.len();
                let I = DMatrix::<f64>::identity(dim, dim);
                let A = &I - &s * y.transpose() * rho;
                *H = &A * &*H * A.transpose() + &s * s.transpose() * rho;
            }
            InverseHessian::Limited { m, pairs } => {
                if pairs.len() == *m {
                    pairs.pop_front();
                }
                pairs.push_back((s, y, rho));
            }
        }
    }
}

/// The last accepted iterate.
pub(crate) struct BfgsResult<P> {
    pub point: P,
    pub J: f64,
    pub g: DVector<f64>,
    pub iterations: usize,
    pub stop: StopRule,
}

/// Minimises `obj` from the certified start `(th, J, point)`; `progress(iteration, J)` after
/// every accepted step.
pub(crate) fn minimise<O: CertifiedObjective>(
    obj: &mut O,
    mut th: DVector<f64>,
    mut J: f64,
    mut point: O::Point,
    opts: BfgsOptions,
    mut progress: impl FnMut(usize, f64),
) -> Result<BfgsResult<O::Point>, GainError> {
    let mut g = obj.gradient(&point)?;
    let mut Hinv = InverseHessian::new(th.len(), opts.memory);
    let (mut iterations, mut small, mut first) = (0, 0, true);
    let stop = loop {
        if g.amax() / J <= opts.grad_tol {
            break StopRule::Gradient;
        }
        if iterations >= opts.max_iterations {
            break StopRule::IterationCap;
        }
        let mut dir = Hinv.direction(&g);
        if dir.dot(&g) >= 0.0 {
            Hinv.reset();
            dir = -g.clone();
        }
        let mut alpha = if first { 0.05 * th.norm().max(1e-3) / dir.norm().max(1e-300) } else { 1.0 };
        let slope = dir.dot(&g);
        let mut accepted = None;
        for _ in 0..40 {
            let thn = &th + &dir * alpha;
            if let Some((Jn, pn)) = obj.value(&thn)? {
                if Jn <= J + 1e-4 * alpha * slope && obj.certified(&pn)? {
                    accepted = Some((thn, Jn, pn));
                    break;
                }
                obj.recycle(pn);
            }
            alpha *= 0.5;
        }
        let Some((thn, Jn, pn)) = accepted else {
            // a stale quasi-Newton direction: retry once along the gradient before giving up
            if opts.restart_on_failure && !Hinv.is_identity() {
                Hinv.reset();
                first = true;
                continue;
            }
            break StopRule::LineSearch;
        };
        iterations += 1;
        first = false;
        let gn = obj.gradient(&pn)?;
        Hinv.update(&thn - &th, &gn - &g);
        let rel = (J - Jn) / J;
        obj.recycle(std::mem::replace(&mut point, pn));
        (th, J, g) = (thn, Jn, gn);
        progress(iterations, J);
        small = if rel < opts.rel_tol { small + 1 } else { 0 };
        if small >= opts.small_steps {
            break StopRule::RelativeDecrease;
        }
    };
    Ok(BfgsResult { point, J, g, iterations, stop })
}
