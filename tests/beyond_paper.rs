//! Beyond the paper: baselines, the exact predicted MSE and delay-aware certified gains, checked against
//! Monte Carlo on the paper's scenario.
#![allow(non_snake_case)]

use delaytrack::commands::ci95;
use delaytrack::math::baselines::centralized_kf::CentralizedKf;
use delaytrack::math::baselines::mse_single;
use delaytrack::math::filter::DelayCompensation;
use delaytrack::math::gain::{optimal, tuned};
use delaytrack::math::prediction::MsePredictor;
use delaytrack::run::scenario::{Overrides, Scenario};
use delaytrack::run::simulation::{run_trial, steady_state_start, tail_mean, TrialInputs};
use nalgebra::Matrix6;

fn paper(delays: &str, steps: u64, trials: u64) -> Scenario {
    Scenario::load(
        None,
        &Overrides {
            delays: Some(delays.parse().unwrap()),
            steps: Some(steps),
            trials: Some(trials),
            ..Default::default()
        },
    )
    .unwrap()
}

/// Per-trial steady-state means of the distributed filter: (mean, 95% half-width).
fn monte_carlo(sc: &Scenario, K: &[Matrix6<f64>]) -> (f64, f64) {
    let ss = steady_state_start(sc.steps);
    let v: Vec<f64> =
        (0..sc.trials).map(|t| tail_mean(&run_trial(sc, K, t, DelayCompensation::Exact).unwrap().mse, ss)).collect();
    (v.iter().sum::<f64>() / v.len() as f64, ci95(&v))
}

/// The centralised KF's Monte Carlo steady-state MSE lies within its own 95% confidence
/// interval of the DARE's trace(P_posterior)/6, in either form of its update (the covariance
/// form paper.toml takes by default, and the information form of large networks).
#[test]
fn centralized_kf_matches_its_riccati_prediction() {
    use delaytrack::math::baselines::UpdateForm;
    let sc = paper("zero", 1000, 40);
    for form in [UpdateForm::Covariance, UpdateForm::Information] {
        let kf = CentralizedKf::with_form(&sc.system, form);
        let pred = kf.riccati().unwrap().unwrap();
        let ss = steady_state_start(sc.steps);
        let v: Vec<f64> = (0..sc.trials)
            .map(|t| {
                let inp = TrialInputs::generate(&sc, t);
                tail_mean(&mse_single(&inp.truth, &kf.run(&inp.y).unwrap()), ss)
            })
            .collect();
        let (m, ci) = (v.iter().sum::<f64>() / v.len() as f64, ci95(&v));
        let f = form.as_str();
        assert!((m - pred.mse).abs() <= ci, "{f}: MC {m} +/- {ci} vs Riccati {}", pred.mse);
        assert!(ci < 0.1 * m, "{f}: the interval is too wide to mean anything: {ci} vs {m}");
    }
}

/// The exact predicted MSE of the consensus filter agrees with Monte Carlo (within the Monte
/// Carlo's 95% interval) for no delay, every link at 3, and random heterogeneous delays. The
/// runs are long (3000 steps, tail from 1500) so that the initial transient (rho ~ 0.995) has
/// died out in the steady-state window.
#[test]
fn predicted_distributed_mse_matches_monte_carlo() {
    for delays in ["zero", "constant:3", "uniform:6:5"] {
        let sc = paper(delays, 3000, 40);
        let K = tuned::family(&sc.system.Dbar, 0.3, 0.3);
        let (stable, _) = optimal::certify(&sc.system, &K, &sc.system.delays).unwrap();
        assert!(stable, "{delays}");
        let pred = MsePredictor::new(&sc.system).unwrap().predict(&K).unwrap();
        let (m, ci) = monte_carlo(&sc, &K);
        assert!((m - pred.mse).abs() <= ci, "{delays}: MC {m} +/- {ci} vs predicted {}", pred.mse);
        assert!(ci < 0.15 * m, "{delays}: interval too wide: {ci} vs {m}");
    }
}

/// With every link at delay 20, and at 50, the delay-aware optimal gain is certified stable on
/// the augmented system (radius < 1 at 20; no root outside the unit circle at 50), beats its
/// start, and its Monte Carlo MSE stays bounded and near its prediction.
#[test]
fn optimal_gain_is_stable_at_uniform_delays_20_and_50() {
    for d in [20usize, 50] {
        let sc = paper(&format!("constant:{d}"), 1500, 6);
        let opts = optimal::OptimalOptions { max_iterations: 6, ..Default::default() };
        let g = optimal::design(&sc.system, std::slice::from_ref(&sc.system.delays), None, opts, |_, _| {}).unwrap();
        assert!(g.predicted_mse <= g.start_mse);
        let (stable, rho) = optimal::certify(&sc.system, &g.K, &sc.system.delays).unwrap();
        assert!(stable, "delay {d}");
        if let Some(r) = g.rho[0] {
            assert!(r < 1.0);
        }
        if d == 20 {
            assert!(rho.is_some() || g.rho[0].is_some());
        }
        let ss = steady_state_start(sc.steps);
        for t in 0..sc.trials {
            let r = run_trial(&sc, &g.K, t, DelayCompensation::Exact).unwrap();
            let tail = &r.mse[ss..];
            assert!(tail.iter().all(|v| v.is_finite()));
            // bounded: the last quarter is no larger than the third quarter by more than noise
            let q = tail.len() / 2;
            let (a, b) = (tail_mean(&tail[..q], 0), tail_mean(&tail[q..], 0));
            assert!(b < 5.0 * a + 10.0 * g.predicted_mse, "delay {d} trial {t}: {a} -> {b}");
        }
        let (m, _) = monte_carlo(&sc, &g.K);
        assert!(
            m < 3.0 * g.predicted_mse && m > g.predicted_mse / 3.0,
            "delay {d}: MC {m} vs predicted {}",
            g.predicted_mse
        );
    }
}
