//! Information-weighted matrix weights and gains for networks of any size: the steady state of
//! a delayed covariance-intersection Kalman filter, tuned on the exact predicted MSE.
//!
//! Sensor `i` fuses its own estimate and its neighbours' delayed ones as a covariance
//! intersection of their predicted covariances, then corrects with its measurement:
//!
//! ```text
//! Pi_ij  = F^(tau_ij+1) P_j F^(tau_ij+1)^T + Q_tau_ij,      Q_tau = sum_{s=0}^{tau} F^s G Q G^T F^s^T
//! Y_i    = kappa sum_{j in {i} u N_i} w_ij Pi_ij^-1                        (tau_ii = 0)
//! P_i    = (Y_i + gamma Dbar_i / sigma_r^2)^-1
//! W_ij   = (sum_l w_il Pi_il^-1)^-1 w_ij Pi_ij^-1,       K_i = gamma P_i / sigma_r^2
//! ```
//!
//! `w_ij` are the scenario's scalar weights, so `sum_j W_ij = I` (the filter's unbiasedness) for
//! every `P`. Iterated to its fixed point `P_i`, this is the filter of eq. (12)-(13) with matrix
//! weights `W_ij` and gains `K_i`: a stale link's estimate carries `Q_tau` more uncertainty
//! and weighs less, each direction is weighted by what each estimate knows of it.
//!
//! Plain covariance intersection (`kappa = gamma = 1`) is consistent but discards the
//! information the neighbours add; hybrid consensus (Battistelli et al., TAC 2015) scales the
//! measurement information by `N`. Neither is right for a sparse delayed network, so the two
//! confidences `(kappa, gamma)` are chosen to minimise the exact predicted steady-state MSE of
//! the resulting filter ([`crate::math::prediction::MsePredictor::predict_factored_matrix`]),
//! by a coordinate search on their logarithms. The fixed point costs `O(N deg)` `6 x 6`
//! products an iteration; the prediction is the design's cost.
#![allow(non_snake_case)]

use nalgebra::{Cholesky, Matrix6};

use crate::math::prediction::FactoredOptions;

use crate::math::network::Delays;
use crate::math::system::{MatrixWeights, System};

use super::matrix_weights::{design_matrix_weights_from, Evaluation};
use super::weights::JointOptions;
use super::{GainError, GainsFile, ResolvedGains};

/// The fixed point of the delayed covariance-intersection recursion (module docs).
#[derive(Debug, Clone)]
pub struct FixedPoint {
    /// The posterior covariances `P_i` the recursion believes (not the filter's true ones).
    pub P: Vec<Matrix6<f64>>,
    pub K: Vec<Matrix6<f64>>,
    /// Per sensor: `W_ii`, then the neighbours in graph order.
    pub W: MatrixWeights,
    pub iterations: usize,
    /// Largest relative change of a `P_i` in the last iteration.
    pub residual: f64,
}

/// The confidences of the fusion (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Confidence {
    /// Scale of the fused prior information (`1`: covariance intersection).
    pub kappa: f64,
    /// Scale of the measurement information (`1`: the true measurement noise).
    pub gamma: f64,
}

/// The links of a sensor in filter order: `(j, tau_ij, w_ij)`, itself first, then its
/// neighbours in graph order (a link of weight 0 brings no information and weighs 0).
fn links_of(sys: &System, delays: &Delays, i: usize) -> Vec<(usize, usize, f64)> {
    std::iter::once((i, 0, sys.W[(i, i)]))
        .chain(sys.graph.neighbors(i).iter().map(|&j| (j, delays.tau(i, j), sys.W[(i, j)])))
        .collect()
}

fn sym_inverse(M: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    let S = (M + M.transpose()) * 0.5;
    Cholesky::new(S).map(|c| c.inverse())
}

/// The fixed point for the confidences `c`, iterated from `P_i = p0 I` until the largest
/// relative change of a `P_i` is below `tol` (at most `max_iterations`).
pub fn fixed_point(
    sys: &System,
    delays: &Delays,
    c: Confidence,
    tol: f64,
    max_iterations: usize,
) -> Result<FixedPoint, GainError> {
    let n = sys.n();
    let F = sys.F();
    let G = crate::math::model::MotionModel::G(&sys.model);
    let GQG = G * G.transpose() * (sys.model.sigma_q * sys.model.sigma_q);
    let tmax = delays.max_delay();
    let pows = crate::math::model::transition_powers(&F, tmax + 1);
    // Q_tau = sum_{s=0}^{tau} F^s GQG F^s^T
    let mut Qt = Vec::with_capacity(tmax + 1);
    let mut acc = Matrix6::zeros();
    for s in 0..=tmax {
        acc += pows[s] * GQG * pows[s].transpose();
        Qt.push(acc);
    }
    let links: Vec<Vec<(usize, usize, f64)>> = (0..n).map(|i| links_of(sys, delays, i)).collect();
    let r2 = sys.sigma_r * sys.sigma_r;
    let bad = |i: usize, what: &str| GainError::Design(format!("information weights: sensor {i}: {what}"));
    let mut P = vec![Matrix6::identity() * 10.0; n];
    let mut residual = f64::INFINITY;
    let mut iterations = 0;
    while iterations < max_iterations && residual > tol {
        iterations += 1;
        let mut next = Vec::with_capacity(n);
        residual = 0.0;
        for (i, li) in links.iter().enumerate() {
            let mut Y = Matrix6::zeros();
            for &(j, tau, w) in li {
                let Phi = &pows[tau + 1];
                let Pi = Phi * P[j] * Phi.transpose() + Qt[tau];
                Y += sym_inverse(&Pi).ok_or_else(|| bad(i, "a predicted covariance is not positive definite"))? * w;
            }
            let Pn = sym_inverse(&(Y * c.kappa + sys.Dbar[i] * (c.gamma / r2)))
                .ok_or_else(|| bad(i, "the posterior information is not positive definite"))?;
            residual = residual.max((Pn - P[i]).amax() / Pn.amax());
            next.push(Pn);
        }
        P = next;
        if !residual.is_finite() {
            return Err(GainError::Design("information weights: the covariance recursion diverged".into()));
        }
    }
    // the weights and gains of the fixed point
    let mut W = Vec::with_capacity(n);
    let mut K = Vec::with_capacity(n);
    for (i, li) in links.iter().enumerate() {
        let infos: Vec<Matrix6<f64>> = li
            .iter()
            .map(|&(j, tau, w)| {
                let Phi = &pows[tau + 1];
                sym_inverse(&(Phi * P[j] * Phi.transpose() + Qt[tau])).map(|m| m * w)
            })
            .collect::<Option<_>>()
            .ok_or_else(|| bad(i, "a predicted covariance is not positive definite"))?;
        let Yinv = sym_inverse(&infos.iter().sum()).ok_or_else(|| bad(i, "the fused information is singular"))?;
        let mut row: Vec<Matrix6<f64>> = infos.iter().map(|info| Yinv * info).collect();
        row[0] = Matrix6::identity() - row[1..].iter().sum::<Matrix6<f64>>();
        W.push(row);
        K.push(P[i] * (c.gamma / r2));
    }
    Ok(FixedPoint { P, K, W, iterations, residual })
}

/// Settings of [`design`].
#[derive(Debug, Clone, Copy)]
pub struct InformationOptions {
    /// Relative change of the fixed point's covariances at which it stops.
    pub fixed_point_tol: f64,
    pub fixed_point_iterations: usize,
    /// Tolerance of the predicted MSE while searching (the final one is computed at the
    /// predictor's default).
    pub search_tol: f64,
    /// Largest number of predictions of the search.
    pub max_evaluations: usize,
    /// The search stops when the simplex's MSE values agree to this relative spread.
    pub mse_rel_tol: f64,
    /// The search's predictions keep the measurement noise of every `search_stride`-th sensor
    /// ([`FactoredOptions::sensor_stride`]); the final prediction keeps all.
    pub search_stride: usize,
}

impl InformationOptions {
    /// The defaults for `n` sensors: above 300, the search samples about 100 sensors'
    /// measurement noise (`search_stride = n / 100`).
    pub fn for_network(n: usize) -> Self {
        InformationOptions { search_stride: if n > 300 { n / 100 } else { 1 }, ..Default::default() }
    }
}

impl Default for InformationOptions {
    fn default() -> Self {
        InformationOptions {
            fixed_point_tol: 1e-10,
            fixed_point_iterations: 20_000,
            search_tol: 1e-8,
            max_evaluations: 40,
            mse_rel_tol: 2e-3,
            search_stride: 1,
        }
    }
}

/// The designed information weights and gains with the facts of the design.
#[derive(Debug, Clone)]
pub struct InformationDesign {
    pub K: Vec<Matrix6<f64>>,
    pub W: MatrixWeights,
    pub confidence: Confidence,
    /// Predicted steady-state MSE of the filter (factored impulse response, all columns, tail
    /// below 1e-9 relative).
    pub predicted_mse: f64,
    pub predicted_mse_horizon: usize,
    /// The fixed point with `kappa = gamma = 1` (plain covariance intersection), for reference
    /// (`None` for a sampled search, [`InformationOptions::search_stride`]).
    pub ci_mse: Option<f64>,
    pub evaluations: usize,
    pub fixed_point_iterations: usize,
    pub search_seconds: f64,
}

/// The confidences minimising the predicted MSE of the fixed point's filter (module docs): a
/// Nelder-Mead search on `(ln kappa, ln gamma)` from `(0, ln 2)`; a point whose recursion or
/// prediction diverges counts as infinite. `progress(evaluations, best MSE)`.
pub fn design(
    sys: &System,
    delays: &Delays,
    o: InformationOptions,
    mut progress: impl FnMut(usize, f64),
) -> Result<InformationDesign, GainError> {
    use crate::math::prediction::MsePredictor;
    let t0 = std::time::Instant::now();
    let p = MsePredictor::with_delays(sys, delays)?;
    let search = FactoredOptions { tol: o.search_tol, sensor_stride: o.search_stride, ..Default::default() };
    let evaluations = std::cell::Cell::new(0usize);
    let fp_iterations = std::cell::Cell::new(0usize);
    let eval = |u: [f64; 2]| -> f64 {
        evaluations.set(evaluations.get() + 1);
        let c = Confidence { kappa: u[0].exp(), gamma: u[1].exp() };
        let Ok(fp) = fixed_point(sys, delays, c, o.fixed_point_tol, o.fixed_point_iterations) else {
            return f64::INFINITY;
        };
        fp_iterations.set(fp_iterations.get() + fp.iterations);
        p.predict_factored_matrix(&fp.K, &fp.W, search).map_or(f64::INFINITY, |m| m.mse)
    };
    // a sampled search's value is an estimate, not a prediction: reported only unsampled
    let ci_mse = Some(eval([0.0, 0.0])).filter(|v| v.is_finite() && o.search_stride <= 1);
    // Nelder-Mead on two coordinates
    let start = [0.0, 2f64.ln()];
    let mut simplex: Vec<([f64; 2], f64)> =
        [start, [start[0] + 0.7, start[1]], [start[0], start[1] + 0.7]].into_iter().map(|u| (u, eval(u))).collect();
    while evaluations.get() < o.max_evaluations {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        progress(evaluations.get(), simplex[0].1);
        let (best, worst) = (simplex[0].1, simplex[2].1);
        if best.is_finite() && (worst - best) <= o.mse_rel_tol * best {
            break;
        }
        let c = [(simplex[0].0[0] + simplex[1].0[0]) / 2.0, (simplex[0].0[1] + simplex[1].0[1]) / 2.0];
        let at = |t: f64| [c[0] + t * (simplex[2].0[0] - c[0]), c[1] + t * (simplex[2].0[1] - c[1])];
        let r = at(-1.0);
        let fr = eval(r);
        if fr < simplex[0].1 {
            let e = at(-2.0);
            let fe = eval(e);
            simplex[2] = if fe < fr { (e, fe) } else { (r, fr) };
        } else if fr < simplex[1].1 {
            simplex[2] = (r, fr);
        } else {
            let k = if fr < simplex[2].1 { at(-0.5) } else { at(0.5) };
            let fk = eval(k);
            if fk < simplex[2].1.min(fr) {
                simplex[2] = (k, fk);
            } else {
                // shrink towards the best
                let b = simplex[0].0;
                for idx in 1..3 {
                    let u = [(simplex[idx].0[0] + b[0]) / 2.0, (simplex[idx].0[1] + b[1]) / 2.0];
                    simplex[idx] = (u, eval(u));
                }
            }
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    let (u, best) = simplex[0];
    if !best.is_finite() {
        return Err(GainError::Design(
            "information weights: no confidences gave a filter whose predicted MSE converges".into(),
        ));
    }
    let confidence = Confidence { kappa: u[0].exp(), gamma: u[1].exp() };
    let fp = fixed_point(sys, delays, confidence, o.fixed_point_tol, o.fixed_point_iterations)?;
    let m = p.predict_factored_matrix(&fp.K, &fp.W, FactoredOptions { tol: 1e-9, ..Default::default() })?;
    Ok(InformationDesign {
        K: fp.K,
        W: fp.W,
        confidence,
        predicted_mse: m.mse,
        predicted_mse_horizon: m.horizon,
        ci_mse,
        evaluations: evaluations.get(),
        fixed_point_iterations: fp_iterations.get(),
        search_seconds: t0.elapsed().as_secs_f64(),
    })
}

/// The `method` of an information-weights gains file.
pub const METHOD: &str = "information";

/// Orders up to which the certificate is a dense eigen-solve: [`DENSE_MAX_ORDER`] of the
/// scalar loops, and for few sensors with long delays (where Krylov-Schur meets clustered
/// spectra) up to this.
///
/// [`DENSE_MAX_ORDER`]: crate::math::analysis::scalable::DENSE_MAX_ORDER
pub const DENSE_FEW_SENSORS_MAX_ORDER: usize = 4000;

/// The certificate of matrix weights and gains: the spectral radius of the homogeneous error
/// recursion on its minimal realisation, dense up to [`DENSE_MAX_ORDER`] (or
/// [`DENSE_FEW_SENSORS_MAX_ORDER`] for at most 10 sensors), else Krylov-Schur on its
/// block-sparse step operator. Returns `(rho, how)`.
///
/// [`DENSE_MAX_ORDER`]: crate::math::analysis::scalable::DENSE_MAX_ORDER
pub fn certify(
    sys: &System,
    delays: &Delays,
    K: &[Matrix6<f64>],
    W: &MatrixWeights,
) -> Result<(f64, String), GainError> {
    let p = crate::math::prediction::MsePredictor::with_delays(sys, delays)?;
    let op = p.step_operator_matrix(K, W)?;
    let order = op.order();
    let dense_max =
        if sys.n() <= 10 { DENSE_FEW_SENSORS_MAX_ORDER } else { crate::math::analysis::scalable::DENSE_MAX_ORDER };
    if order <= dense_max {
        let rho = crate::math::linalg::spectral_radius(&p.augmented_matrix_weights(K, W)?)?;
        Ok((rho, format!("dense eigen-solve of the minimal realisation (order {order})")))
    } else {
        let r = op.spectral_radius()?;
        Ok((r.rho, format!("Krylov-Schur on the block-sparse step operator (order {order}, {} products)", r.matvecs)))
    }
}

/// Iterations of the matrix-weight refinement [`resolve`] runs without `refine_iterations`:
/// 60 up to 10 sensors (dense evaluation, about 0.5 s an iteration on paper.toml), none above,
/// where one L-BFGS iteration on the factored prediction costs tens of seconds (about 40 s on
/// geo100 on a loaded 2-core machine): a scenario asks for them with `[gains]
/// refine_iterations`.
pub fn default_refine_iterations(n: usize) -> usize {
    if n <= 10 {
        60
    } else {
        0
    }
}

/// The refinement's evaluation: dense (one impulse-response store, the dense radius) up to 10
/// sensors, sparse (factored prediction, batched gradient, Krylov-Schur radius, L-BFGS) above.
pub fn refine_evaluation(n: usize) -> Evaluation {
    if n <= 10 {
        Evaluation::Dense
    } else {
        Evaluation::SPARSE
    }
}

/// The scenario's information weights and gains ([`design`]), refined by
/// `refine_iterations` (default [`default_refine_iterations`]) iterations of the matrix-weight
/// design from them ([`design_matrix_weights_from`], every iterate certified), with their
/// certificate, as a gains record carrying the matrix weights; a design that is not certified
/// stable is an error. `progress(stage, count, MSE)`.
pub fn resolve(
    sys: &System,
    refine_iterations: Option<usize>,
    mut progress: impl FnMut(&str, usize, f64),
) -> Result<ResolvedGains, GainError> {
    let d = design(sys, &sys.delays, InformationOptions::for_network(sys.n()), |n, j| progress("predictions", n, j))?;
    let refine = refine_iterations.unwrap_or_else(|| default_refine_iterations(sys.n()));
    let mut info = serde_json::Map::new();
    info.insert("information_predicted_mse".into(), d.predicted_mse.into());
    info.insert("predicted_mse_horizon".into(), d.predicted_mse_horizon.into());
    info.insert("covariance_intersection_mse".into(), d.ci_mse.into());
    info.insert("kappa".into(), d.confidence.kappa.into());
    info.insert("gamma".into(), d.confidence.gamma.into());
    info.insert("evaluations".into(), d.evaluations.into());
    info.insert("fixed_point_iterations".into(), d.fixed_point_iterations.into());
    info.insert("search_seconds".into(), d.search_seconds.into());
    info.insert("refine_iterations_max".into(), refine.into());
    let (K, W, mse, seconds) = if refine > 0 {
        let mode = refine_evaluation(sys.n());
        let opts = JointOptions { max_iterations: refine, ..Default::default() };
        let r = design_matrix_weights_from(sys, &sys.delays, &d.K, &d.W, opts, mode, |k, j| {
            progress("refinement iterations", k, j)
        })?;
        info.insert("refine_iterations".into(), r.iterations.into());
        info.insert("refine_stopped_by".into(), r.stop.as_str().into());
        info.insert("refine_relative_gradient".into(), r.relative_gradient.into());
        info.insert("refine_seconds".into(), r.seconds.into());
        info.insert(
            "refine_evaluation".into(),
            match mode {
                Evaluation::Dense => "dense",
                Evaluation::Sparse { .. } => "sparse",
            }
            .into(),
        );
        (r.K, r.W, r.predicted_mse, d.search_seconds + r.seconds)
    } else {
        (d.K, d.W, d.predicted_mse, d.search_seconds)
    };
    let t1 = std::time::Instant::now();
    let (rho, how) = certify(sys, &sys.delays, &K, &W)?;
    let certificate_seconds = t1.elapsed().as_secs_f64();
    if rho >= 1.0 {
        return Err(GainError::Design(format!(
            "information weights: the designed loop is not stable (spectral radius {rho} >= 1, {how})"
        )));
    }
    info.insert("predicted_mse".into(), mse.into());
    info.insert("rho_augmented".into(), rho.into());
    info.insert("certified_stable".into(), true.into());
    info.insert("certificate".into(), how.into());
    info.insert("design_seconds".into(), seconds.into());
    info.insert("certificate_seconds".into(), certificate_seconds.into());
    let record = GainsFile::new(METHOD, info, &sys.positions, &K).with_matrix_weights(&sys.graph, &W);
    Ok(ResolvedGains { K, record, W: Some(W) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::prediction::MsePredictor;
    use crate::run::scenario::{Overrides, Scenario};

    fn paper(delays: &str) -> Scenario {
        Scenario::load(None, &Overrides { delays: Some(delays.parse().unwrap()), ..Default::default() }).unwrap()
    }

    /// On paper.toml at taubar 20 with `kappa = 1.5, gamma = 3`, the fixed point solves its
    /// defining equation (module docs), recomputed here term by term in covariance form (the
    /// fused prior `(kappa sum_j w_ij Pi_ij^-1)^-1`, then the Kalman update with
    /// `H^T H = gamma D_i / sigma_r^2` by the Joseph-free form `P = (I - K D) Pr`): to 1e-9
    /// relative; the matrix weights of every sensor sum to `I`; `K_i = gamma P_i / sigma_r^2`.
    #[test]
    fn fixed_point_solves_its_equation_and_its_weights_sum_to_identity() {
        let sc = paper("uniform:20:3");
        let sys = &sc.system;
        let c = Confidence { kappa: 1.5, gamma: 3.0 };
        let fp = fixed_point(sys, &sys.delays, c, 1e-13, 50_000).unwrap();
        assert!(fp.residual <= 1e-13, "residual {}", fp.residual);
        let F = sys.F();
        let G = crate::math::model::MotionModel::G(&sys.model);
        let GQG = G * G.transpose() * (sys.model.sigma_q * sys.model.sigma_q);
        let r2 = sys.sigma_r * sys.sigma_r;
        for i in 0..sys.n() {
            // Pi_ij by its recursion Pi(tau) = F Pi(tau-1) F^T + GQG from F P_j F^T + GQG
            let mut fused = Matrix6::zeros();
            for (j, tau, w) in links_of(sys, &sys.delays, i) {
                let mut Pi = F * fp.P[j] * F.transpose() + GQG;
                for _ in 0..tau {
                    Pi = F * Pi * F.transpose() + GQG;
                }
                fused += Pi.try_inverse().unwrap() * w;
            }
            let prior = (fused * c.kappa).try_inverse().unwrap();
            // covariance-form update: gain Kc = Pr (I + gamma D Pr / r2)^-1 gamma / r2, P = Pr - Kc D Pr
            let S = Matrix6::identity() + sys.Dbar[i] * prior * (c.gamma / r2);
            let Kc = prior * S.try_inverse().unwrap() * (c.gamma / r2);
            let P = prior - Kc * sys.Dbar[i] * prior;
            let rel = (P - fp.P[i]).amax() / P.amax();
            assert!(rel < 1e-9, "sensor {i}: P differs by {rel:e}");
            let rk = (Kc - fp.K[i]).amax() / Kc.amax();
            assert!(rk < 1e-9, "sensor {i}: K differs by {rk:e}");
            let sum: Matrix6<f64> = fp.W[i].iter().sum();
            assert!((sum - Matrix6::identity()).amax() < 1e-12, "sensor {i}: weights sum to {sum}");
        }
    }

    /// The information weights through the two predictions and the two certificates: on
    /// paper.toml at uniform:4:5 the factored matrix-weight prediction equals the dense
    /// one-store impulse response (`predict_matrix`) at 1e-9, and the Krylov-Schur radius of the
    /// block-sparse step operator equals the dense eigen-solve of the minimal realisation at 1e-8.
    #[test]
    fn information_weights_agree_across_predictions_and_certificates() {
        let sc = paper("uniform:4:5");
        let sys = &sc.system;
        let fp = fixed_point(sys, &sys.delays, Confidence { kappa: 1.2, gamma: 4.0 }, 1e-12, 20_000).unwrap();
        let p = MsePredictor::new(sys).unwrap();
        let dense = p.predict_matrix(&fp.K, &fp.W).unwrap().mse;
        let f = p.predict_factored_matrix(&fp.K, &fp.W, FactoredOptions::default()).unwrap().mse;
        assert!((f / dense - 1.0).abs() < 1e-9, "factored {f} vs dense {dense}");
        let rho_dense =
            crate::math::linalg::spectral_radius(&p.augmented_matrix_weights(&fp.K, &fp.W).unwrap()).unwrap();
        let rho_sparse = p.step_operator_matrix(&fp.K, &fp.W).unwrap().spectral_radius().unwrap().rho;
        assert!(rho_dense < 1.0);
        assert!((rho_sparse - rho_dense).abs() < 1e-8, "Krylov-Schur {rho_sparse} vs dense {rho_dense}");
    }

    /// On paper.toml at taubar 20 (limit 3.364e-3, computed independently by
    /// [`crate::math::info_limit`]): the searched confidences beat plain covariance
    /// intersection and lie within 1.6x of the limit (1.535x measured); refined by 60 dense
    /// matrix-weight iterations ([`resolve`]) the certified design gains at least 15% and lies
    /// within 1.3x of the limit (1.252x measured; 200 iterations reach 1.164x), above it, and its
    /// record carries the weights the filter runs.
    #[test]
    fn information_design_and_refinement_approach_the_limit_on_the_paper_network() {
        let sc = paper("uniform:20:3");
        let sys = &sc.system;
        let lim = crate::math::info_limit::info_limit(sys, &sys.delays).unwrap().mse;
        let d = design(sys, &sys.delays, InformationOptions::default(), |_, _| {}).unwrap();
        assert!(d.predicted_mse < d.ci_mse.unwrap(), "{} vs covariance intersection {:?}", d.predicted_mse, d.ci_mse);
        assert!(
            d.predicted_mse > lim && d.predicted_mse < 1.6 * lim,
            "{} = {}x the limit",
            d.predicted_mse,
            d.predicted_mse / lim
        );
        let g = resolve(sys, Some(60), |_, _, _| {}).unwrap();
        let mse = g.record.info["predicted_mse"].as_f64().unwrap();
        assert!(
            mse > lim && mse < 1.3 * lim && mse < 0.85 * d.predicted_mse,
            "refined {mse} = {}x the limit",
            mse / lim
        );
        assert!(g.record.info["rho_augmented"].as_f64().unwrap() < 1.0);
        let W = g.record.matrix_weights("information", &sys.graph).unwrap().unwrap();
        assert_eq!(W, g.W.unwrap());
    }
}
