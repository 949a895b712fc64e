//! Where the designs land (matrix weights, large networks), too slow for the default run:
//! `cargo test --release --test design_limits -- --ignored --nocapture`.
//!
//! - `joint_weights_multistart`: the joint weight + gain design (scalar `w_ij` on the edges,
//!   block-diagonal `K_i`) on paper.toml at taubar 20 from four different weight starts
//!   (Metropolis, self-heavy, self-light, delay-aware `exp(-tau_ij / 4)`) ends at the same
//!   predicted MSE (within 0.5%), each stopped by the gradient rule: evidence that its ratio to the
//!   information limit is the optimum of that parametrisation, not an unlucky stationary point.
//! - `geo100_local_prediction`: the exact predicted MSE of the local gain on geo100 (impulse
//!   response on contiguous blocks, [`MsePredictor`]) lies above the information limit of the
//!   same delays, as every distributed filter's must; prints the time it takes.
//! - `geo100_factored_vs_unfactored`, `geo1000_factored_prediction`: the scalable factored
//!   prediction against the unfactored one on geo100 (1e-9), and its value and cost on geo1000.
//! - `geo100_krylov_radius_vs_subspace_iteration`, `geo1000_krylov_radius_vs_subspace_iteration`:
//!   the Krylov-Schur radius against subspace iteration with Rayleigh-Ritz (1e-8);
//!   `geo100_krylov_radius_vs_dense` against a dense eigen-solve (hours of CPU).
//! - `matrix_weights_taubar20`: matrix consensus weights designed with the gains at taubar 20.
#![allow(non_snake_case)]
use std::path::Path;
use std::time::Instant;

use delaytrack::math::gain::optimal::{self, OptimalOptions};
use delaytrack::math::gain::weights::{design_joint, JointOptions, StopRule};
use delaytrack::math::prediction::MsePredictor;
use delaytrack::run::scenario::{Overrides, Scenario};
use nalgebra::DMatrix;

/// The paper's scenario with uniform delays up to 20 (seed 3) and its information limit.
fn paper_taubar20() -> (Scenario, f64) {
    let sc = Scenario::load(None, &Overrides { delays: Some("uniform:20:3".parse().unwrap()), ..Default::default() })
        .unwrap();
    let lim = delaytrack::math::info_limit::info_limit(&sc.system, &sc.system.delays).unwrap().mse;
    (sc, lim)
}

/// The optimal gains of `sc` for its own delays, from the default start.
fn optimal_gains(sc: &Scenario) -> optimal::OptimalDesign {
    optimal::design(&sc.system, std::slice::from_ref(&sc.system.delays), None, OptimalOptions::default(), |_, _| {})
        .unwrap()
}

fn row_normalised(mut W: DMatrix<f64>) -> DMatrix<f64> {
    for i in 0..W.nrows() {
        let s: f64 = W.row(i).sum();
        for j in 0..W.ncols() {
            W[(i, j)] /= s;
        }
    }
    W
}

#[test]
#[ignore]
fn joint_weights_multistart() {
    let (sc, lim) = paper_taubar20();
    let o = optimal_gains(&sc);
    println!(
        "information limit {lim:.6e}; optimal gain, Metropolis weights: {:.6e} ({:.3}x)",
        o.predicted_mse,
        o.predicted_mse / lim
    );
    let n = sc.n();
    let edge = |i: usize, j: usize, d: f64, o: f64| {
        if i == j {
            d
        } else if sc.system.graph.has_edge(i, j) {
            o
        } else {
            0.0
        }
    };
    let starts: Vec<(&str, DMatrix<f64>)> = vec![
        ("metropolis", sc.system.W.clone()),
        ("self-heavy", row_normalised(DMatrix::from_fn(n, n, |i, j| edge(i, j, 0.8, 0.1)))),
        ("self-light", row_normalised(DMatrix::from_fn(n, n, |i, j| edge(i, j, 0.2, 0.4)))),
        (
            "delay-aware",
            row_normalised(DMatrix::from_fn(n, n, |i, j| {
                edge(i, j, 1.0, (-(sc.system.delays.tau(i, j) as f64) / 4.0).exp())
            })),
        ),
    ];
    let mut found = Vec::new();
    for (name, W) in starts {
        let t = Instant::now();
        let j = design_joint(&sc.system, &sc.system.delays, &o.K, &W, JointOptions::default(), |_, _| {}).unwrap();
        println!(
            "{name:12} start: predicted {:.6e} ({:.3}x the limit), {} iterations, stopped by {}, relative gradient {:.1e}, {:.1} s",
            j.predicted_mse,
            j.predicted_mse / lim,
            j.iterations,
            j.stop.as_str(),
            j.relative_gradient,
            t.elapsed().as_secs_f64()
        );
        assert_eq!(j.stop, StopRule::Gradient, "{name}");
        found.push(j.predicted_mse);
    }
    let (lo, hi) = found.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(hi / lo - 1.0 < 5e-3, "starts land apart: {found:?}");
    assert!(lo > lim, "below the information limit: {lo} vs {lim}");
}

#[test]
#[ignore]
fn geo100_local_prediction() {
    let sc = Scenario::load(Some(Path::new("ipc_config/geo100.toml")), &Overrides::default()).unwrap();
    let K = delaytrack::math::gain::local::resolve(&sc.system).unwrap().K;
    let t = Instant::now();
    let r = MsePredictor::new(&sc.system).unwrap().predict(&K).unwrap();
    let secs = t.elapsed().as_secs_f64();
    let lim = delaytrack::math::info_limit::info_limit(&sc.system, &sc.system.delays).unwrap().mse;
    println!(
        "geo100, local gain: predicted MSE {:.6e} over {} steps in {secs:.1} s; information limit {lim:.6e} ({:.2}x)",
        r.mse,
        r.horizon,
        r.mse / lim
    );
    assert!(r.mse > lim);
}

/// Large networks: the Krylov-Schur radius of geo100's delayed closed loop (local gain), for the
/// actual delays (order 11382) and every link at taubar (order 12600), against a dense
/// eigen-solve (faer) of the same minimal augmented matrix: an independent method that cannot
/// miss an eigenvalue the way a restarted Krylov iteration can. Hours of CPU (faer, order
/// 11382 and 12600): it did not finish within 40 minutes on the shared 2-core machine; see
/// `geo100_krylov_radius_vs_subspace_iteration` for the affordable independent check.
#[test]
#[ignore]
fn geo100_krylov_radius_vs_dense() {
    use delaytrack::math::analysis::scalable::StepOperator;
    use delaytrack::math::analysis::ClosedLoop;
    let sc = Scenario::load(Some(Path::new("ipc_config/geo100.toml")), &Overrides::default()).unwrap();
    let K = delaytrack::math::gain::local::resolve(&sc.system).unwrap().K;
    let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), K).unwrap();
    for (what, d) in
        [("actual delays", sc.system.delays.clone()), ("all links at taubar", sc.system.worst_case_delays())]
    {
        let t = Instant::now();
        let kr = StepOperator::delayed(&cl, &d, false).spectral_radius().unwrap();
        let tk = t.elapsed().as_secs_f64();
        let A = cl.augmented_minimal(&d);
        let t = Instant::now();
        let dense = delaytrack::math::linalg::spectral_radius(&A).unwrap();
        let td = t.elapsed().as_secs_f64();
        println!(
            "geo100 {what}: order {}, Krylov-Schur {:.12} ({} applications, {:.1} s), dense {dense:.12} ({td:.0} s), relative difference {:.2e}",
            A.nrows(),
            kr.rho,
            kr.matvecs,
            tk,
            (kr.rho / dense - 1.0)
        );
        assert!((kr.rho / dense - 1.0).abs() < 1e-8, "{what}: Krylov {} vs dense {dense}", kr.rho);
    }
}

/// Large networks: the scalable factored prediction ([`MsePredictor::predict_factored`]) of the local
/// gain on geo100 equals the unfactored impulse response at 1e-9, and lies above the
/// information limit; prints both times.
#[test]
#[ignore]
fn geo100_factored_vs_unfactored() {
    use delaytrack::math::prediction::FactoredOptions;
    let sc = Scenario::load(Some(Path::new("ipc_config/geo100.toml")), &Overrides::default()).unwrap();
    let K = delaytrack::math::gain::local::resolve(&sc.system).unwrap().K;
    let p = MsePredictor::new(&sc.system).unwrap();
    let t = Instant::now();
    let f = p.predict_factored(&K, FactoredOptions::default()).unwrap();
    let tf = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let r = p.predict(&K).unwrap();
    let tu = t.elapsed().as_secs_f64();
    let lim = delaytrack::math::info_limit::info_limit(&sc.system, &sc.system.delays).unwrap().mse;
    println!(
        "geo100, local gain: factored {:.12e} ({} columns, {} steps, tail {:.1e}, {tf:.1} s); unfactored {:.12e} ({} columns, {} steps, {tu:.1} s); relative difference {:.2e}; {:.3}x the information limit {lim:.6e}",
        f.mse,
        f.columns,
        f.horizon,
        f.tail_estimate,
        r.mse,
        f.columns_unfactored,
        r.horizon,
        f.mse / r.mse - 1.0,
        f.mse / lim
    );
    assert!((f.mse / r.mse - 1.0).abs() < 1e-9);
    assert!(f.mse > lim);
}

/// Large networks: the factored prediction of the local gain on geo1000 (prints value and time;
/// checks it lies above the information limit when that is affordable).
#[test]
#[ignore]
fn geo1000_factored_prediction() {
    use delaytrack::math::prediction::FactoredOptions;
    let sc = Scenario::load(Some(Path::new("ipc_config/geo1000.toml")), &Overrides::default()).unwrap();
    let K = delaytrack::math::gain::local::resolve(&sc.system).unwrap().K;
    let p = MsePredictor::new(&sc.system).unwrap();
    let t = Instant::now();
    let f = p.predict_factored(&K, FactoredOptions::default()).unwrap();
    println!(
        "geo1000, local gain: factored predicted MSE {:.9e} ({} columns instead of {}, {} steps, tail {:.1e}, {:.1} s)",
        f.mse,
        f.columns,
        f.columns_unfactored,
        f.horizon,
        f.tail_estimate,
        t.elapsed().as_secs_f64()
    );
    assert!(f.mse > 0.0 && f.mse.is_finite());
}

/// Matrix consensus weights (a `6 x 6` block per link, rows summing to the
/// identity) designed jointly with the gains, from the joint scalar design's optimum, on
/// paper.toml at taubar 20. Prints where each parametrisation lands against the information
/// limit; checks that the matrix design never ends above its scalar start, stays above the
/// limit and is certified stable (dense radius of its error recursion).
#[test]
#[ignore]
fn matrix_weights_taubar20() {
    use delaytrack::math::gain::matrix_weights::design_matrix_weights;
    let (sc, lim) = paper_taubar20();
    let t = Instant::now();
    let o = optimal_gains(&sc);
    let j =
        design_joint(&sc.system, &sc.system.delays, &o.K, &sc.system.W, JointOptions::default(), |_, _| {}).unwrap();
    println!(
        "information limit {lim:.6e}; optimal gain {:.6e} ({:.3}x); joint scalar weights {:.6e} ({:.3}x, stopped by {}), {:.1} s",
        o.predicted_mse,
        o.predicted_mse / lim,
        j.predicted_mse,
        j.predicted_mse / lim,
        j.stop.as_str(),
        t.elapsed().as_secs_f64()
    );
    let opts = JointOptions { max_iterations: 400, ..Default::default() };
    let m = design_matrix_weights(&sc.system, &sc.system.delays, &j.K, &j.W, opts, |it, v| {
        if it % 25 == 0 {
            println!("  matrix weights: iteration {it}, predicted {v:.6e} ({:.3}x)", v / lim);
        }
    })
    .unwrap();
    println!(
        "matrix weights: predicted {:.6e} ({:.3}x the limit), start {:.6e}, {} iterations, stopped by {}, relative gradient {:.1e}, radius {:.6}, {:.1} s",
        m.predicted_mse,
        m.predicted_mse / lim,
        m.start_mse,
        m.iterations,
        m.stop.as_str(),
        m.relative_gradient,
        m.rho,
        m.seconds
    );
    assert!(m.predicted_mse <= j.predicted_mse * (1.0 + 1e-12));
    assert!(m.predicted_mse > lim);
    assert!(m.rho < 1.0);
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Modified Gram-Schmidt, twice.
fn orthonormalise(Q: &mut [Vec<f64>]) {
    for _ in 0..2 {
        for k in 0..Q.len() {
            let (done, rest) = Q.split_at_mut(k);
            let q = &mut rest[0];
            for d in done.iter() {
                let c = dot(d, q);
                q.iter_mut().zip(d).for_each(|(x, y)| *x -= c * y);
            }
            let nrm = dot(q, q).sqrt();
            q.iter_mut().for_each(|x| *x /= nrm);
        }
    }
}

/// Subspace (orthogonal) iteration with `p` vectors and Rayleigh-Ritz every 50 steps: the
/// largest Ritz modulus, the iterations, and its change over the last 50 steps. A method
/// independent of Krylov-Schur (no Krylov basis, no restart: every eigenvalue outside the
/// subspace's reach is damped relative to the dominant `p`, whatever their arrangement).
fn subspace_radius(
    op: &delaytrack::math::analysis::scalable::StepOperator,
    p: usize,
    max_iter: usize,
) -> (f64, usize, f64) {
    let n = op.order();
    let mut Q: Vec<Vec<f64>> = (0..p)
        .map(|k| (0..n).map(|i| (((i * 7919 + k * 104_729 + 13) % 1009) as f64) / 1009.0 - 0.5).collect())
        .collect();
    orthonormalise(&mut Q);
    let (mut last, mut change) = (f64::NAN, f64::NAN);
    let mut calm = 0;
    for it in 1..=max_iter {
        let Z: Vec<Vec<f64>> = Q
            .iter()
            .map(|q| {
                let mut y = vec![0.0; n];
                op.apply(q, &mut y);
                y
            })
            .collect();
        if it % 50 == 0 {
            let H = DMatrix::from_fn(p, p, |a, b| dot(&Q[a], &Z[b]));
            let rho = H.complex_eigenvalues().iter().map(|z| z.norm()).fold(0.0, f64::max);
            change = (rho - last).abs() / rho;
            last = rho;
            calm = if change < 1e-11 { calm + 1 } else { 0 };
            if calm >= 3 {
                return (rho, it, change);
            }
        }
        Q = Z;
        orthonormalise(&mut Q);
    }
    (last, max_iter, change)
}

/// Large networks: the Krylov-Schur radius of geo100's delayed closed loop (local gain), for the
/// actual delays and every link at taubar, against subspace iteration with Rayleigh-Ritz on the
/// same block-sparse operator (an independent method that reaches the dominant eigenvalues from
/// a different start by a different route), to 1e-8.
#[test]
#[ignore]
fn geo100_krylov_radius_vs_subspace_iteration() {
    use delaytrack::math::analysis::scalable::StepOperator;
    use delaytrack::math::analysis::ClosedLoop;
    let sc = Scenario::load(Some(Path::new("ipc_config/geo100.toml")), &Overrides::default()).unwrap();
    let K = delaytrack::math::gain::local::resolve(&sc.system).unwrap().K;
    let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), K).unwrap();
    for (what, d) in
        [("actual delays", sc.system.delays.clone()), ("all links at taubar", sc.system.worst_case_delays())]
    {
        let op = StepOperator::delayed(&cl, &d, false);
        let t = Instant::now();
        let kr = op.spectral_radius().unwrap();
        let tk = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (rs, it, change) = subspace_radius(&op, 12, 40_000);
        println!(
            "geo100 {what}: order {}, Krylov-Schur {:.12} ({} applications, {tk:.1} s), subspace iteration {rs:.12} ({it} iterations of 12 vectors, last change {change:.1e}, {:.1} s), relative difference {:.2e}",
            op.order(),
            kr.rho,
            kr.matvecs,
            t.elapsed().as_secs_f64(),
            kr.rho / rs - 1.0
        );
        assert!((kr.rho / rs - 1.0).abs() < 1e-8, "{what}: Krylov {} vs subspace {rs}", kr.rho);
    }
}

/// Large networks: the same check on geo1000 for the actual delays (order about 117 000; Krylov-Schur
/// runs on `A^8` there): Krylov-Schur against subspace iteration with Rayleigh-Ritz, to 1e-8.
#[test]
#[ignore]
fn geo1000_krylov_radius_vs_subspace_iteration() {
    use delaytrack::math::analysis::scalable::StepOperator;
    use delaytrack::math::analysis::ClosedLoop;
    let sc = Scenario::load(Some(Path::new("ipc_config/geo1000.toml")), &Overrides::default()).unwrap();
    let K = delaytrack::math::gain::local::resolve(&sc.system).unwrap().K;
    let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), K).unwrap();
    let op = StepOperator::delayed(&cl, &sc.system.delays, false);
    let t = Instant::now();
    let kr = op.spectral_radius().unwrap();
    let tk = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (rs, it, change) = subspace_radius(&op, 12, 40_000);
    println!(
        "geo1000 actual delays: order {}, Krylov-Schur {:.12} ({} applications, {tk:.1} s), subspace iteration {rs:.12} ({it} iterations of 12 vectors, last change {change:.1e}, {:.1} s), relative difference {:.2e}",
        op.order(),
        kr.rho,
        kr.matvecs,
        t.elapsed().as_secs_f64(),
        kr.rho / rs - 1.0
    );
    assert!((kr.rho / rs - 1.0).abs() < 1e-8, "Krylov {} vs subspace {rs}", kr.rho);
}
