//! Where the designs land (issue 14 item 3, issue 15), too slow for the default run:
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
#![allow(non_snake_case)]
use std::path::Path;
use std::time::Instant;

use delaytrack::gain::optimal::{self, OptimalOptions};
use delaytrack::gain::weights::{design_joint, JointOptions, StopRule};
use delaytrack::prediction::MsePredictor;
use delaytrack::scenario::{Overrides, Scenario};
use nalgebra::DMatrix;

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
    let sc = Scenario::load(None, &Overrides { delays: Some("uniform:20:3".into()), ..Default::default() }).unwrap();
    let lim = delaytrack::info_limit::info_limit(&sc, &sc.delays).unwrap().mse;
    let o = optimal::design(&sc, std::slice::from_ref(&sc.delays), None, OptimalOptions::default(), |_, _| {}).unwrap();
    println!(
        "information limit {lim:.6e}; optimal gain, Metropolis weights: {:.6e} ({:.3}x)",
        o.predicted_mse,
        o.predicted_mse / lim
    );
    let n = sc.n();
    let edge = |i: usize, j: usize, d: f64, o: f64| {
        if i == j {
            d
        } else if sc.graph.has_edge(i, j) {
            o
        } else {
            0.0
        }
    };
    let starts: Vec<(&str, DMatrix<f64>)> = vec![
        ("metropolis", sc.W.clone()),
        ("self-heavy", row_normalised(DMatrix::from_fn(n, n, |i, j| edge(i, j, 0.8, 0.1)))),
        ("self-light", row_normalised(DMatrix::from_fn(n, n, |i, j| edge(i, j, 0.2, 0.4)))),
        (
            "delay-aware",
            row_normalised(DMatrix::from_fn(n, n, |i, j| edge(i, j, 1.0, (-(sc.delays.tau(i, j) as f64) / 4.0).exp()))),
        ),
    ];
    let mut found = Vec::new();
    for (name, W) in starts {
        let t = Instant::now();
        let j = design_joint(&sc, &sc.delays, &o.K, &W, JointOptions::default(), |_, _| {}).unwrap();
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
    let K = delaytrack::gain::local::resolve(&sc).unwrap().K;
    let t = Instant::now();
    let r = MsePredictor::from_scenario(&sc).unwrap().predict(&K).unwrap();
    let secs = t.elapsed().as_secs_f64();
    let lim = delaytrack::info_limit::info_limit(&sc, &sc.delays).unwrap().mse;
    println!(
        "geo100, local gain: predicted MSE {:.6e} over {} steps in {secs:.1} s; information limit {lim:.6e} ({:.2}x)",
        r.mse,
        r.horizon,
        r.mse / lim
    );
    assert!(r.mse > lim);
}
