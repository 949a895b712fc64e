//! Gain designs are certified by independent computations.
#![allow(non_snake_case)]

use delaytrack::math::analysis::ClosedLoop;
use delaytrack::run::scenario::{Overrides, Scenario};

/// The shipped `paper-gains.json` has the paper scenario's shape and, for the delays of
/// `paper.toml`, a stable augmented closed loop; its delay-free radius is within the decay bound
/// it records.
#[test]
fn shipped_paper_gains_are_certified() {
    let sc = Scenario::load(None, &Overrides::default()).unwrap();
    let g = sc.read_gains_file().unwrap();
    assert_eq!(g.record.method, "lmi");
    let alpha = g.record.info["alpha"].as_f64().unwrap();
    let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), g.K.clone()).unwrap();
    let rho0 = cl.rho_delay_free().unwrap();
    assert!(rho0 <= alpha + 1e-6, "rho(Fhat) = {rho0} > alpha = {alpha}");
    assert!(cl.rho_augmented(&sc.system.delays).unwrap() < 1.0);
    assert_eq!(g.record.positions, sc.system.positions);
}

/// Under the `lmi` feature: the LMI gain makes rho(Fhat) <= alpha, and re-running the design of
/// `paper.toml` reproduces the shipped file (it is current).
#[cfg(feature = "lmi")]
#[test]
fn lmi_design_is_current_and_bounded() {
    let sc = Scenario::load(None, &Overrides { gain: Some("lmi".parse().unwrap()), ..Default::default() }).unwrap();
    let fresh = delaytrack::commands::resolve_gains(&sc, delaytrack::commands::Ui { quiet: true }).unwrap();
    let alpha = sc.gains.alpha.unwrap();
    let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), fresh.K.clone()).unwrap();
    assert!(cl.rho_delay_free().unwrap() <= alpha + 1e-6);
    let shipped = sc.read_gains_file().unwrap();
    for (a, b) in fresh.K.iter().zip(&shipped.K) {
        let scale = b.abs().max().max(1.0);
        assert!((a - b).abs().max() <= 1e-6 * scale, "ipc_config/paper-gains.json is stale: run `delaytrack design --method lmi --out ipc_config/paper-gains.json`");
    }
}
