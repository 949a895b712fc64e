//! Large networks: the shipped 100-sensor scenario with the `local` gain design.
//! The 1000-sensor certificate takes about 20 s of CPU in release and is checked by
//! `scripts/certify_geo1000.sh` instead.
#![allow(non_snake_case)]

use delaytrack::commands::{resolve_gains, Ui};
use delaytrack::math::analysis::ClosedLoop;
use delaytrack::math::filter::DelayCompensation;
use delaytrack::run::scenario::{Overrides, Scenario};
use delaytrack::run::simulation::run_trial;

fn geo100() -> Scenario {
    let p = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/geo100.toml"));
    Scenario::load(Some(p), &Overrides::default()).unwrap()
}

/// The local gain of geo100 is certified stable by the sparse augmented radius (the loop's order,
/// about 11 400, is far above the dense limit), and the certificate is confirmed by a second,
/// independent method: with the noise switched off the simulated error decays to zero at the
/// certified rate.
#[test]
fn local_gain_is_certified_stable_on_geo100() {
    let mut sc = geo100();
    let g = resolve_gains(&sc, Ui { quiet: true }).unwrap();
    assert_eq!(g.record.method, "local");
    let info = &g.record.info;
    assert_eq!(info["certified_stable"], true, "{info:?}");
    let rho = info["rho_augmented"].as_f64().unwrap();
    assert!(rho < 1.0, "rho {rho}");
    let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), g.K.clone()).unwrap();
    assert!(!cl.dense_for(&sc.system.delays), "geo100 should be above the dense limit");
    // noise-free error decay at the certified rate
    sc.system.model.sigma_q = 0.0;
    sc.system.sigma_r = 0.0;
    sc.steps = 5000;
    let r = run_trial(&sc, &g.K, 0, DelayCompensation::Exact).unwrap();
    let e: Vec<f64> = r.mse.iter().map(|m| m.sqrt()).collect();
    let a = e.iter().position(|&v| v < 1e-3 * e[1]).unwrap();
    let b = e.iter().position(|&v| v < 1e-9 * e[1]).unwrap();
    assert!(b > a + 20, "window {a}..{b}");
    let rate = (e[b] / e[a]).powf(1.0 / (b - a) as f64);
    assert!((rate - rho).abs() < 2e-3, "empirical decay {rate} vs certified rho {rho}");
}

/// `--gain local` selects the method on any scenario, and the unknown-method error lists it.
#[test]
fn local_is_a_gain_method_override() {
    let sc = Scenario::load(None, &Overrides { gain: Some("local".parse().unwrap()), ..Default::default() }).unwrap();
    let g = resolve_gains(&sc, Ui { quiet: true }).unwrap();
    assert_eq!(g.record.method, "local");
    assert_eq!(g.K.len(), 6);
    let err = "nope".parse::<delaytrack::run::scenario::GainMethod>().unwrap_err();
    assert!(err.contains("local"), "{err}");
}
