//! Matrix consensus weights through the real filter: [`SensorFilter`] with a
//! `6 x 6` block `W_ij` per link (eq. 12 with `W_ij` for `w_ij`, rows summing to `I`), built by
//! [`make_filters`] from a scenario that carries them, against
//!
//! - the scalar path: `W_ij = w_ij I` gives the scalar filter's estimates bit for bit, under the
//!   fixed-delay protocol and under a link model;
//! - the prediction: the Monte Carlo MSE of the simulation path (`TrialInputs`,
//!   `run_trial_filters`) lies within its interval of [`MsePredictor::predict_matrix`];
//! - the gains file: matrix weights survive the JSON round trip bit for bit, and malformed ones
//!   (wrong size, rows not summing to `I`, a block off the graph, NaN, twice) are refused with
//!   an error naming the field.
#![allow(non_snake_case)]

use delaytrack::math::filter::DelayCompensation;
use delaytrack::math::gain::{tuned, GainError, GainsFile, ResolvedGains};
use delaytrack::math::prediction::{MatrixWeights, MsePredictor};
use delaytrack::run::scenario::{Overrides, Scenario};
use delaytrack::run::simulation::{make_filters, run_trial_filters, TrialInputs};
use nalgebra::Matrix6;

#[path = "common/matrix_weights.rs"]
mod common;
use common::perturbed;

fn paper(ov: Overrides) -> Scenario {
    Scenario::load(None, &ov).unwrap()
}

fn with_delays(delays: &str) -> Overrides {
    Overrides { delays: Some(delays.parse().unwrap()), ..Default::default() }
}

/// The estimates of trial `trial` with the scenario's weights (scalar or matrix).
fn estimates(sc: &Scenario, K: &[Matrix6<f64>], trial: u64) -> Vec<Vec<nalgebra::Vector6<f64>>> {
    let inputs = TrialInputs::generate(sc, trial);
    let mut f = make_filters(sc, K, DelayCompensation::Exact);
    run_trial_filters(sc, trial, &mut f, &inputs.y).unwrap().0
}

fn assert_bits(a: &[Vec<nalgebra::Vector6<f64>>], b: &[Vec<nalgebra::Vector6<f64>>], what: &str) {
    assert_eq!(a.len(), b.len());
    for (k, (ra, rb)) in a.iter().zip(b).enumerate() {
        for (i, (x, y)) in ra.iter().zip(rb).enumerate() {
            let same = x.iter().zip(y.iter()).all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same, "{what}: step {k} sensor {i}: {x} vs {y}");
        }
    }
}

/// Matrix weights `w_ij I` (the scenario's Metropolis weights as blocks) give the scalar
/// filter's estimates bit for bit: under random delays (uniform:4:5) with the fixed-delay
/// protocol, and under a link model (uniform delay variation, hold, 10% drops).
#[test]
fn scalar_matrix_weights_give_the_scalar_estimates_bit_for_bit() {
    for (what, ov) in [
        ("fixed delays", Overrides { steps: Some(400), ..with_delays("uniform:4:5") }),
        (
            "link model",
            Overrides {
                steps: Some(400),
                variation: Some("uniform".parse().unwrap()),
                processing: Some("hold".parse().unwrap()),
                drop: Some(0.1),
                ..with_delays("uniform:4:5")
            },
        ),
    ] {
        let sc = paper(ov);
        let K = sc.read_gains_file().unwrap().K;
        let mut scm = sc.clone();
        scm.system.matrix_weights = Some(MsePredictor::new(&sc.system).unwrap().scalar_weights_as_matrices());
        for trial in 0..2 {
            assert_bits(&estimates(&sc, &K, trial), &estimates(&scm, &K, trial), what);
        }
    }
}

/// The structured step (`F^(tau+1) x` by its constant-velocity structure) and the reference step
/// (full products) give the same estimates bit for bit with non-scalar matrix weights.
#[test]
fn matrix_weight_step_matches_the_reference_step_bit_for_bit() {
    let mut sc = paper(Overrides { steps: Some(300), ..with_delays("uniform:3:9") });
    let K = tuned::family(&sc.system.Dbar, 0.3, 0.2);
    sc.system.matrix_weights = Some(perturbed(&MsePredictor::new(&sc.system).unwrap(), 1.0));
    let inputs = TrialInputs::generate(&sc, 0);
    let a = delaytrack::run::simulation::run_filters(
        &mut make_filters(&sc, &K, DelayCompensation::Exact),
        &inputs.y,
        sc.system.xhat_0,
    )
    .unwrap();
    let b = delaytrack::run::simulation::run_filters_reference(
        &mut make_filters(&sc, &K, DelayCompensation::Exact),
        &inputs.y,
        sc.system.xhat_0,
    )
    .unwrap()
    .0;
    assert_bits(&a, &b, "structured vs reference");
    // and the weights matter: the scalar run differs
    let c = estimates(&paper(Overrides { steps: Some(300), ..with_delays("uniform:3:9") }), &K, 0);
    assert!(a[300][0] != c[300][0]);
}

/// With non-scalar matrix weights on paper.toml at uniform:3:9 (tuned gains), the Monte Carlo
/// MSE of the real filter (simulation path: `TrialInputs`, `make_filters`, `run_trial_filters`)
/// over 160 trials of 6000 steps (the first 1000 dropped) lies within 3.5 standard errors of
/// the trial means of `predict_matrix`, and within 5% of it.
#[test]
fn real_filter_monte_carlo_matches_the_matrix_weight_prediction() {
    use rayon::prelude::*;
    let (steps, burn, trials) = (6000usize, 1000usize, 160u64);
    let mut sc = paper(Overrides { steps: Some(steps as u64), ..with_delays("uniform:3:9") });
    let K = tuned::family(&sc.system.Dbar, 0.3, 0.2);
    let p = MsePredictor::new(&sc.system).unwrap();
    let W = perturbed(&p, 1.0);
    let pred = p.predict_matrix(&K, &W).unwrap().mse;
    sc.system.matrix_weights = Some(W);
    let n = sc.n() as f64;
    let means: Vec<f64> = (0..trials)
        .into_par_iter()
        .map(|t| {
            let inputs = TrialInputs::generate(&sc, t);
            let xh = estimates(&sc, &K, t);
            let sum: f64 = (burn + 1..=steps)
                .map(|k| xh[k].iter().map(|e| (inputs.truth[k] - e).norm_squared()).sum::<f64>() / (6.0 * n))
                .sum();
            sum / (steps - burn) as f64
        })
        .collect();
    let m = means.iter().sum::<f64>() / trials as f64;
    let se = (means.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (trials as f64 - 1.0) / trials as f64).sqrt();
    println!("real filter, matrix weights: Monte Carlo {m:.6e} +- {se:.1e}, predicted {pred:.6e}");
    assert!((m - pred).abs() <= 3.5 * se, "Monte Carlo {m} +- {se} vs predicted {pred}");
    assert!((m / pred - 1.0).abs() < 0.05);
}

/// A gains file with the perturbed matrix weights of paper.toml.
fn weights_file(sc: &Scenario) -> (GainsFile, MatrixWeights) {
    let K = tuned::family(&sc.system.Dbar, 0.3, 0.2);
    let W = perturbed(&MsePredictor::new(&sc.system).unwrap(), 1.0);
    (
        GainsFile::new("matrix-weights", Default::default(), &sc.system.positions, &K)
            .with_matrix_weights(&sc.system.graph, &W),
        W,
    )
}

/// Matrix weights written into a gains file read back bit for bit, in filter order.
#[test]
fn matrix_weights_survive_the_gains_file_round_trip_bit_for_bit() {
    let sc = paper(Overrides::default());
    let (g, W) = weights_file(&sc);
    let text = serde_json::to_string_pretty(&g).unwrap();
    let back = ResolvedGains::parse(&text, "mem", &sc.system.graph).unwrap();
    let Wb = back.W.expect("the file carries weights");
    for (a, b) in W.iter().flatten().zip(Wb.iter().flatten()) {
        assert!(a.iter().zip(b.iter()).all(|(x, y)| x.to_bits() == y.to_bits()));
    }
    // a file without weights reads as scalar weights
    let plain = GainsFile::new("tuned", Default::default(), &sc.system.positions, &back.K);
    assert!(!serde_json::to_string(&plain).unwrap().contains("weights"));
    assert!(ResolvedGains::parse(&serde_json::to_string(&plain).unwrap(), "mem", &sc.system.graph)
        .unwrap()
        .W
        .is_none());
}

/// Each malformed matrix weight is refused with an error naming its field: a 6 x 5 block, a
/// row not summing to `I`, a block on a pair that is not an edge, a NaN entry, a block given
/// twice, a sensor out of range; and an unknown key is refused by the parser.
#[test]
fn malformed_matrix_weights_are_refused_naming_the_field() {
    let sc = paper(Overrides::default());
    let (g, _) = weights_file(&sc);
    let non_edge = (1..sc.n()).find(|&j| !sc.system.graph.has_edge(0, j)).unwrap();
    let last = g.weights.as_ref().unwrap().len() - 1;
    type Edit = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "wrong size",
            Box::new(|v| v["weights"][1]["matrix"][2] = serde_json::json!([1, 2, 3, 4, 5])),
            "weights[1] (to 0, from",
        ),
        (
            "rows not summing to I",
            Box::new(|v| v["weights"][1]["matrix"][0][3] = serde_json::json!(0.5)),
            "weights (to 0)",
        ),
        (
            "not an edge",
            Box::new(move |v| v["weights"][1]["from"] = serde_json::json!(non_edge)),
            "is not an edge of the graph",
        ),
        ("twice", Box::new(|v| v["weights"][1]["from"] = v["weights"][2]["from"].clone()), "appears twice"),
        ("out of range", Box::new(move |v| v["weights"][last]["to"] = serde_json::json!(99)), "sensors 0..6"),
        ("unknown key", Box::new(|v| v["weights"][0]["W"] = serde_json::json!(1)), "unknown field"),
    ];
    for (what, edit, want) in cases {
        let mut v = serde_json::to_value(&g).unwrap();
        edit(&mut v);
        let text = serde_json::to_string(&v).unwrap();
        match ResolvedGains::parse(&text, "bad.json", &sc.system.graph) {
            Err(e @ (GainError::Weights { .. } | GainError::File { .. })) => {
                let msg = e.to_string();
                assert!(msg.contains("bad.json") && msg.contains(want), "{what}: {msg}");
            }
            Err(e) => panic!("{what}: unexpected error {e}"),
            Ok(_) => panic!("{what}: accepted"),
        }
    }
    // JSON has no NaN; a record built in code can carry one
    let mut bad = g.clone();
    bad.weights.as_mut().unwrap()[0].matrix[0][0] = f64::NAN;
    let e = bad.matrix_weights("bad.json", &sc.system.graph).unwrap_err();
    assert!(matches!(e, GainError::Weights { .. }));
    let msg = e.to_string();
    assert!(msg.contains("weights[0] (to 0, from 0).matrix") && msg.contains("non-finite"), "NaN: {msg}");
}

fn delaytrack(args: &[&str], dir: &std::path::Path) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_delaytrack")).arg("-q").args(args).current_dir(dir).output().unwrap()
}

/// `design --method optimal --weights matrix` writes a gains file with weights (a design that
/// lowered the predicted MSE from its joint scalar start) that `simulate` runs from a scenario's
/// `[gains]`: its summary names the method and reports the matrix-weight radius the design
/// certified. `--weights matrix` with another method, and an unknown `--weights`, are refused
/// (exit code 2).
#[test]
fn designed_matrix_weights_file_runs_in_simulate() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let d = ["--delays", "constant:1"];
    let o = delaytrack(
        &[
            &["design", "--method", "optimal", "--weights", "matrix", "--matrix-iterations", "5"][..],
            &d,
            &["--out", "mw.json"],
        ]
        .concat(),
        dir,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let g: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("mw.json")).unwrap()).unwrap();
    assert_eq!(g["method"], "matrix-weights");
    let sc = paper(with_delays("constant:1"));
    assert_eq!(g["weights"].as_array().unwrap().len(), sc.n() + 2 * sc.system.graph.edges().len());
    assert!(g["info"]["predicted_mse"].as_f64().unwrap() < g["info"]["start_predicted_mse"].as_f64().unwrap());
    let toml = include_str!("../ipc_config/paper.toml").replace("\"paper-gains.json\"", "\"mw.json\"");
    std::fs::write(dir.join("mw.toml"), toml).unwrap();
    let o = delaytrack(
        &[&["simulate", "--scenario", "mw.toml", "--trials", "2", "--steps", "200"][..], &d, &["--out", "sim"]]
            .concat(),
        dir,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("sim/summary.json")).unwrap()).unwrap();
    assert_eq!(s["gains_method"], "matrix-weights");
    let (a, b) = (s["rho_augmented"].as_f64().unwrap(), g["info"]["rho_augmented"].as_f64().unwrap());
    assert!((a - b).abs() <= 1e-12, "simulate's radius {a} vs the design's {b}");
    for bad in [&["--method", "tuned", "--weights", "matrix"][..], &["--method", "optimal", "--weights", "diagonal"]] {
        let o = delaytrack(&[&["design"][..], bad, &["--out", "x.json"]].concat(), dir);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stderr).contains("--weights"), "{bad:?}");
    }
}
