//! Delay-aware gain design: block-diagonal `K = blockdiag(K_i)` minimising the exact predicted
//! steady-state MSE of the consensus filter ([`crate::math::prediction`]) for the scenario's delays
//! (`optimal`), or the worst predicted MSE over a set of delay assignments (`robust-optimal`).
//!
//! - Parameters: the first 3 columns of each `K_i` (`H_i^T` has zero velocity rows, so the
//!   last 3 never act), scaled by `lambda_max(H_i^T H_i)` so that they are O(1).
//! - Start: the given gain (e.g. an LMI gain) if it is certified stable on every assignment,
//!   else the member of the tuned family `K_i(a, b)` with the lowest predicted MSE on a log grid
//!   that is certified stable.
//! - Method: BFGS with the exact reverse-mode gradient of the truncated sum and Armijo
//!   backtracking. An iterate is accepted only if it lowers the objective and the augmented
//!   closed loop (eq. 16-17) is certified stable on every assignment: the spectral radius of the
//!   minimal realisation for small orders, the argument-principle count of roots outside the unit
//!   circle (zero means `rho < 1`) for large ones. Never Theorem 1.

use std::time::Instant;

use nalgebra::{DMatrix, DVector, Matrix6};

use crate::math::analysis::{AnalysisError, ClosedLoop};
use crate::math::gain::tuned;
use crate::math::network::Delays;
use crate::math::prediction::{MsePredictor, PredictionError, Trajectory};
use crate::math::system::System;

use super::bfgs::StopRule;
use super::bfgs::{minimise, BfgsOptions, CertifiedObjective};
use super::params::GainParams;
use super::GainError;

/// Certificates by dense eigen-solve up to this order; the argument-principle count above.
pub const DENSE_ORDER_LIMIT: usize = 300;
/// The final radius is reported (dense eigen-solve) up to this order.
pub const REPORT_ORDER_LIMIT: usize = 800;

/// Options of the optimiser.
#[derive(Debug, Clone, Copy)]
pub struct OptimalOptions {
    pub max_iterations: usize,
    /// Stop when the relative decrease of an iteration is below this (3 in a row).
    pub rel_tol: f64,
    /// Stop when `||grad||_inf / J` is below this (the parameters are O(1)).
    pub grad_tol: f64,
}

impl Default for OptimalOptions {
    fn default() -> Self {
        OptimalOptions { max_iterations: 60, rel_tol: 1e-6, grad_tol: 1e-3 }
    }
}

/// The designed gains with the facts of the design.
#[derive(Debug, Clone)]
pub struct OptimalDesign {
    pub K: Vec<Matrix6<f64>>,
    /// Worst predicted MSE over the assignments, at the optimum and at the start.
    pub predicted_mse: f64,
    pub start_mse: f64,
    /// Predicted MSE per assignment at the optimum.
    pub predicted_per_set: Vec<f64>,
    /// `given` or `tuned-family(a, b)`.
    pub start: String,
    pub start_ab: Option<(f64, f64)>,
    /// Augmented spectral radius per assignment (None where only the count certified it).
    pub rho: Vec<Option<f64>>,
    pub iterations: usize,
    pub evaluations: usize,
    /// The rule that stopped the optimiser, and `||grad||_inf / J` at the end.
    pub stop: StopRule,
    pub relative_gradient: f64,
    pub seconds: f64,
}

/// Order of the minimal augmented realisation.
pub(crate) fn order(sys: &System, d: &Delays) -> usize {
    let n = sys.n();
    6 * (0..n).map(|j| 1 + sys.graph.neighbors(j).iter().map(|&i| d.tau(i, j)).max().unwrap_or(0)).sum::<usize>()
}

/// Certifies the augmented closed loop of `K` stable for `d`; returns the radius when computed.
pub fn certify(sys: &System, K: &[Matrix6<f64>], d: &Delays) -> Result<(bool, Option<f64>), GainError> {
    certify_weights(sys, &sys.W, K, d)
}

/// [`certify`] with other consensus weights `W` (e.g. designed ones).
pub fn certify_weights(
    sys: &System,
    W: &DMatrix<f64>,
    K: &[Matrix6<f64>],
    d: &Delays,
) -> Result<(bool, Option<f64>), GainError> {
    let cl = ClosedLoop::new(W.clone(), sys.F(), sys.Dbar.clone(), K.to_vec())?;
    if order(sys, d) <= DENSE_ORDER_LIMIT {
        let rho = cl.rho_augmented(d)?;
        return Ok((rho < 1.0, Some(rho)));
    }
    match cl.count_roots_outside(&cl.delay_blocks(d), 1.0) {
        Ok(c) => Ok((c == 0, None)),
        Err(AnalysisError::WindingUnresolved(_)) => Ok((false, None)),
        Err(e) => Err(e.into()),
    }
}

/// [`certify`], plus the dense radius up to [`REPORT_ORDER_LIMIT`] when the certificate was the
/// root count.
pub fn certify_with_radius(sys: &System, K: &[Matrix6<f64>], d: &Delays) -> Result<(bool, Option<f64>), GainError> {
    let (ok, r) = certify(sys, K, d)?;
    match r {
        None if order(sys, d) <= REPORT_ORDER_LIMIT => {
            let rho = rho_augmented(sys, K, d)?;
            Ok((ok && rho < 1.0, Some(rho)))
        }
        r => Ok((ok, r)),
    }
}

/// The spectral radius of the augmented closed loop (dense, any order: slow above ~1500).
pub fn rho_augmented(sys: &System, K: &[Matrix6<f64>], d: &Delays) -> Result<f64, GainError> {
    let cl = ClosedLoop::new(sys.W.clone(), sys.F(), sys.Dbar.clone(), K.to_vec())?;
    Ok(cl.rho_augmented(d)?)
}

struct Problem<'a> {
    sys: &'a System,
    sets: &'a [Delays],
    preds: Vec<MsePredictor>,
    params: GainParams,
    evaluations: usize,
    /// Horizons of the last evaluation per set (the store size of the next).
    horizons: Vec<usize>,
    /// Impulse-response stores of points the optimiser is done with, refilled by the next
    /// evaluations ([`MsePredictor::predict_keep_in`]), and the adjoint pass's buffer.
    spare: Vec<Vec<f64>>,
    lam: Vec<f64>,
}

/// Stores kept for reuse (a trial point and the iterate are alive at once).
const SPARE_STORES: usize = 2;

impl Problem<'_> {
    fn to_K(&self, th: &DVector<f64>) -> Vec<Matrix6<f64>> {
        self.params.unpack(th.as_slice())
    }

    fn to_theta(&self, K: &[Matrix6<f64>]) -> DVector<f64> {
        let mut th = DVector::zeros(self.params.len());
        self.params.pack_into(K, th.as_mut_slice());
        th
    }

    /// The gradient with respect to the parameters from the one with respect to the gains.
    fn to_gradient(&self, gK: &[Matrix6<f64>]) -> DVector<f64> {
        let mut g = DVector::zeros(self.params.len());
        self.params.gradient_into(gK, g.as_mut_slice());
        g
    }

    /// Worst predicted MSE, per-set values and per-set horizons; Err if any diverges.
    fn eval(&mut self, K: &[Matrix6<f64>]) -> Result<(f64, Vec<f64>, Vec<usize>), PredictionError> {
        self.evaluations += 1;
        let mut v = Vec::with_capacity(self.preds.len());
        let mut h = Vec::with_capacity(self.preds.len());
        for p in &self.preds {
            let r = p.predict(K)?;
            v.push(r.mse);
            h.push(r.horizon);
        }
        Ok((v.iter().copied().fold(f64::NEG_INFINITY, f64::max), v, h))
    }

    fn gradient(&self, K: &[Matrix6<f64>], vals: &[f64], horizons: &[usize]) -> Result<DVector<f64>, PredictionError> {
        let worst = (0..vals.len()).max_by(|&a, &b| vals[a].total_cmp(&vals[b])).unwrap_or(0);
        let (_, gK) = self.preds[worst].mse_and_gradient(K, horizons[worst])?;
        Ok(self.to_gradient(&gK))
    }

    fn certified(&self, K: &[Matrix6<f64>]) -> Result<bool, GainError> {
        for d in self.sets {
            if !certify(self.sys, K, d)?.0 {
                return Ok(false);
            }
        }
        Ok(true)
    }
}

/// The gains as the parameter vector; a point is `(K, per-set MSE, per-set horizons, the worst
/// set's impulse response)`: the gradient's adjoint pass reuses the impulse response of the
/// evaluation instead of repeating it.
impl CertifiedObjective for Problem<'_> {
    type Point = (Vec<Matrix6<f64>>, Vec<f64>, Vec<usize>, Option<(usize, Trajectory)>);

    fn value(&mut self, th: &DVector<f64>) -> Result<Option<(f64, Self::Point)>, GainError> {
        let K = self.to_K(th);
        self.evaluations += 1;
        let mut v = Vec::with_capacity(self.preds.len());
        let mut h = Vec::with_capacity(self.preds.len());
        let mut worst: Option<(usize, Trajectory)> = None;
        for (s, p) in self.preds.iter().enumerate() {
            // room for 10% more steps than the last evaluation of this set
            let hint = self.horizons.get(s).map_or(0, |&h| h + h / 10);
            let store = self.spare.pop().unwrap_or_else(|| Vec::with_capacity(p.store_len(hint)));
            let Ok((r, tr)) = p.predict_keep_in(&K, store) else {
                return Ok(None);
            };
            // the worst set as Problem::gradient picks it (the last of equal maxima)
            let dropped =
                if v.iter().all(|&x: &f64| r.mse >= x) { worst.replace((s, tr)).map(|w| w.1) } else { Some(tr) };
            if let Some(tr) = dropped {
                keep_spare(&mut self.spare, tr);
            }
            v.push(r.mse);
            h.push(r.horizon);
        }
        self.horizons.clone_from(&h);
        let J = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Ok(Some((J, (K, v, h, worst))))
    }

    fn certified(&mut self, p: &Self::Point) -> Result<bool, GainError> {
        Problem::certified(self, &p.0)
    }

    fn gradient(&mut self, p: &Self::Point) -> Result<DVector<f64>, GainError> {
        let Some((w, tr)) = &p.3 else {
            return Ok(Problem::gradient(self, &p.0, &p.1, &p.2)?);
        };
        let (gK, _) = self.preds[*w].gradients_from_in(&p.0, tr, &mut self.lam)?;
        Ok(self.to_gradient(&gK))
    }

    fn recycle(&mut self, p: Self::Point) {
        if let Some((_, tr)) = p.3 {
            keep_spare(&mut self.spare, tr);
        }
    }
}

fn keep_spare(spare: &mut Vec<Vec<f64>>, tr: Trajectory) {
    if spare.len() < SPARE_STORES {
        spare.push(tr.into_store());
    }
}

/// A certified start: the gain, its evaluation, its name and its tuned-family `(a, b)`.
type Start = (Vec<Matrix6<f64>>, (f64, Vec<f64>, Vec<usize>), String, Option<(f64, f64)>);

impl<'a> Problem<'a> {
    fn new(sys: &'a System, sets: &'a [Delays]) -> Result<Self, GainError> {
        if sets.is_empty() {
            return Err(GainError::Design("no delay assignment to design for".into()));
        }
        let preds = sets.iter().map(|d| MsePredictor::with_delays(sys, d)).collect::<Result<Vec<_>, _>>()?;
        Ok(Problem {
            sys,
            sets,
            preds,
            params: GainParams::new(&sys.Dbar),
            evaluations: 0,
            horizons: Vec::new(),
            spare: Vec::new(),
            lam: Vec::new(),
        })
    }

    /// `K` as the start, if it is certified stable on every assignment with a finite MSE.
    fn given_start(&mut self, K: &[Matrix6<f64>]) -> Result<Option<Start>, GainError> {
        if Problem::certified(self, K)? {
            if let Ok(v) = self.eval(K) {
                return Ok(Some((K.to_vec(), v, "given".to_string(), None)));
            }
        }
        Ok(None)
    }

    /// The member of the tuned family with the lowest predicted MSE on a log grid that is
    /// certified stable.
    fn tuned_start(&mut self) -> Result<Start, GainError> {
        let mut grid = Vec::new();
        for sa in 0..6 {
            for sb in 0..6 {
                let a = (0.02f64.ln() + sa as f64 * (1.5f64.ln() - 0.02f64.ln()) / 5.0).exp();
                let b = (0.005f64.ln() + sb as f64 * (2.0f64.ln() - 0.005f64.ln()) / 5.0).exp();
                let K = tuned::family(&self.sys.Dbar, a, b);
                if let Ok(v) = self.eval(&K) {
                    grid.push((v.0, a, b, K, v));
                }
            }
        }
        grid.sort_by(|x, y| x.0.total_cmp(&y.0));
        for (_, a, b, K, v) in grid {
            if Problem::certified(self, &K)? {
                return Ok((K, v, format!("tuned-family(a = {a:.4}, b = {b:.4})"), Some((a, b))));
            }
        }
        Err(GainError::Design("no certified stable starting gain found in the tuned family for these delays".into()))
    }
}

/// Designs the gains minimising the worst predicted MSE over `sets` (one set: `optimal`).
/// `given` is tried first as the start (e.g. the LMI gain); the tuned family where it is not
/// certified stable.
pub fn design(
    sys: &System,
    sets: &[Delays],
    given: Option<&[Matrix6<f64>]>,
    opts: OptimalOptions,
    progress: impl FnMut(usize, f64),
) -> Result<OptimalDesign, GainError> {
    let t0 = Instant::now();
    let mut pb = Problem::new(sys, sets)?;
    let start = match given {
        Some(K) => pb.given_start(K)?,
        None => None,
    };
    let start = match start {
        Some(s) => s,
        None => pb.tuned_start()?,
    };
    optimise(pb, start, opts, progress, t0)
}

/// [`design`] from `given` only: `None` when `given` is not certified stable on every
/// assignment (where [`design`] would fall back to the tuned family, the work of its other start).
pub fn design_from_given(
    sys: &System,
    sets: &[Delays],
    given: &[Matrix6<f64>],
    opts: OptimalOptions,
    progress: impl FnMut(usize, f64),
) -> Result<Option<OptimalDesign>, GainError> {
    let t0 = Instant::now();
    let mut pb = Problem::new(sys, sets)?;
    match pb.given_start(given)? {
        Some(start) => optimise(pb, start, opts, progress, t0).map(Some),
        None => Ok(None),
    }
}

/// BFGS from a certified start, then the final certificates and radii.
fn optimise(
    mut pb: Problem<'_>,
    start: Start,
    opts: OptimalOptions,
    mut progress: impl FnMut(usize, f64),
    t0: Instant,
) -> Result<OptimalDesign, GainError> {
    let (sys, sets) = (pb.sys, pb.sets);
    let (K0, v0, start_name, start_ab) = start;
    let start_mse = v0.0;
    let th = pb.to_theta(&K0);
    let (J0, vals0, hz0) = v0;
    let bfgs = BfgsOptions {
        max_iterations: opts.max_iterations,
        grad_tol: opts.grad_tol,
        rel_tol: opts.rel_tol,
        small_steps: 3,
        restart_on_failure: false,
        memory: None,
    };
    let r = minimise(&mut pb, th, J0, (K0, vals0, hz0, None), bfgs, &mut progress)?;
    let (iterations, stop, J, g) = (r.iterations, r.stop, r.J, r.g);
    let (K, vals, _, _) = r.point;
    let mut rho = Vec::with_capacity(sets.len());
    for d in sets {
        let (ok, r) = certify(sys, &K, d)?;
        if !ok {
            return Err(GainError::Design("the final gain failed its stability certificate".into()));
        }
        let r = match r {
            None if order(sys, d) <= REPORT_ORDER_LIMIT => Some(rho_augmented(sys, &K, d)?),
            r => r,
        };
        if r.is_some_and(|r| r >= 1.0) {
            return Err(GainError::Design("the final gain's augmented spectral radius is not below 1".into()));
        }
        rho.push(r);
    }
    Ok(OptimalDesign {
        K,
        predicted_mse: J,
        start_mse,
        predicted_per_set: vals,
        start: start_name,
        start_ab,
        rho,
        iterations,
        evaluations: pb.evaluations,
        relative_gradient: g.amax() / J,
        stop,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// The delay sets of `robust-optimal`: the actual delays, every link at `taubar`, no delay.
pub fn robust_sets(sys: &System) -> Vec<Delays> {
    let mut v = vec![sys.delays.clone(), sys.worst_case_delays()];
    if let Ok(z) = Delays::constant(&sys.graph, 0, sys.delays.taubar()) {
        v.push(z);
    }
    v.dedup();
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::scenario::Overrides;
    use crate::run::scenario::Scenario;

    fn paper(delays: &str) -> Scenario {
        Scenario::load(None, &Overrides { delays: Some(delays.parse().unwrap()), ..Default::default() }).unwrap()
    }

    /// The optimiser never ends above its start, from the tuned-family start and from a given
    /// `design_from_given` designs nothing from a gain that is not stable for the delays (the
    /// other thread's tuned-family start covers that case) and, from a stable one, gives what
    /// `design` gives from it.
    #[test]
    fn design_from_given_skips_an_unstable_start() {
        let sc = paper("constant:2");
        let sets = std::slice::from_ref(&sc.system.delays);
        let opts = OptimalOptions { max_iterations: 3, ..Default::default() };
        let unstable = tuned::family(&sc.system.Dbar, 40.0, 40.0);
        assert!(!certify(&sc.system, &unstable, &sc.system.delays).unwrap().0);
        assert!(design_from_given(&sc.system, sets, &unstable, opts, |_, _| {}).unwrap().is_none());
        let stable = tuned::family(&sc.system.Dbar, 0.3, 0.2);
        let a = design_from_given(&sc.system, sets, &stable, opts, |_, _| {}).unwrap().unwrap();
        let b = design(&sc.system, sets, Some(&stable), opts, |_, _| {}).unwrap();
        assert_eq!(a.start, "given");
        assert_eq!((a.K, a.predicted_mse), (b.K, b.predicted_mse));
    }

    /// stable gain.
    #[test]
    fn optimal_never_worse_than_its_start() {
        let sc = paper("uniform:4:3");
        let opts = OptimalOptions { max_iterations: 15, ..Default::default() };
        let d = design(&sc.system, std::slice::from_ref(&sc.system.delays), None, opts, |_, _| {}).unwrap();
        assert!(d.predicted_mse <= d.start_mse, "{} > {}", d.predicted_mse, d.start_mse);
        assert!(d.rho[0].unwrap() < 1.0);
        let given = tuned::family(&sc.system.Dbar, 0.5, 1.0);
        let d2 = design(&sc.system, std::slice::from_ref(&sc.system.delays), Some(&given), opts, |_, _| {}).unwrap();
        assert_eq!(d2.start, "given");
        assert!(d2.predicted_mse <= d2.start_mse);
    }

    /// A robust gain is certified stable on every assignment of its set, and its worst predicted
    /// MSE is the max of the per-set values.
    #[test]
    fn robust_gain_is_stable_on_every_assignment() {
        let sc = paper("uniform:6:2");
        let sets = robust_sets(&sc.system);
        assert_eq!(sets.len(), 3);
        let d = design(&sc.system, &sets, None, OptimalOptions { max_iterations: 10, ..Default::default() }, |_, _| {})
            .unwrap();
        for (s, r) in sets.iter().zip(&d.rho) {
            assert!(r.unwrap() < 1.0);
            assert!(rho_augmented(&sc.system, &d.K, s).unwrap() < 1.0);
        }
        let worst = d.predicted_per_set.iter().copied().fold(0.0, f64::max);
        assert_eq!(worst, d.predicted_mse);
        assert!(d.predicted_mse <= d.start_mse);
    }
}
