//! The peers against the limits their papers prove and against a straightforward
//! implementation written here.

use nalgebra::{Matrix6, Vector6};

use super::hcmci::run_hcmci;
use super::icf::run_icf;
use super::kcf::run_kcf;
use super::*;
use crate::math::baselines::centralized_kf::CentralizedKf;
use crate::math::baselines::local::run_local;
use crate::run::scenario::{Overrides, Scenario, Source};
use crate::run::simulation::TrialInputs;

const PAPER: &str = include_str!("../../../../ipc_config/paper.toml");

/// The paper's scenario with `topology` and `delays`, `steps` steps, the tuned gains (no file).
fn scenario(topology: &str, delays: &str, steps: u64) -> Scenario {
    let text = PAPER.replace("kind = \"cycle\"", &format!("kind = \"{topology}\"")).replace(
        "method = \"file\"             # lmi | tuned | file | optimal | robust-optimal\npath = \"paper-gains.json\"",
        "method = \"tuned\"",
    );
    let ov = Overrides { delays: Some(delays.parse().unwrap()), steps: Some(steps), ..Default::default() };
    Scenario::from_toml_str(&text, Source::BuiltIn, &ov).unwrap()
}

/// Trial `trial` of [`scenario`] and the peers' network and inputs with `timing`.
fn setup(
    topology: &str,
    delays: &str,
    steps: u64,
    trial: u64,
    timing: Timing,
) -> (Scenario, TrialInputs, PeerNet, PeerInputs) {
    let sc = scenario(topology, delays, steps);
    let inp = TrialInputs::generate(&sc, trial);
    let net = PeerNet::of(&sc.system, timing);
    let pin = PeerInputs::new(&sc.system, &net, &inp.y);
    (sc, inp, net, pin)
}

/// The largest `|a - b| / (1 + |b|)` over every step, sensor and state.
fn rel_gap(a: &[Vec<Vector6<f64>>], b: &[Vec<Vector6<f64>>]) -> f64 {
    let mut g: f64 = 0.0;
    for (ak, bk) in a.iter().zip(b) {
        for (x, y) in ak.iter().zip(bk) {
            for r in 0..6 {
                g = g.max((x[r] - y[r]).abs() / (1.0 + y[r].abs()));
            }
        }
    }
    g
}

/// The centralised KF's estimate given to every sensor.
fn centralized(sc: &Scenario, y: &[Vec<Vec<f64>>]) -> Vec<Vec<Vector6<f64>>> {
    CentralizedKf::new(&sc.system).run(y).unwrap().into_iter().map(|x| vec![x; sc.n()]).collect()
}

/// Both filters compute the same exact posterior (information form here, Joseph covariance form
/// in the centralised KF); what separates them is rounding in 6 x 6 inversions of matrices with
/// condition numbers below 1e8 over 200 steps, far below 1e-6 (the estimation error is ~1e-1).
const SAME_POSTERIOR: f64 = 1e-6;

/// ICF (Kamal et al., Theorem: with consensus to the average, ICF is the centralised KF) and
/// HCMCI with `omega = N` on a complete graph without delays, the rounds within the step: the
/// Metropolis weights are 1/N, one round reaches the exact average, and every sensor's
/// estimate is the centralised KF's at every step (also with 3 rounds).
#[test]
fn icf_and_hcmci_on_a_complete_graph_without_delays_equal_the_centralized_kf() {
    let (sc, inp, net, pin) = setup("complete", "zero", 200, 0, Timing::Instant);
    let ckf = centralized(&sc, &inp.y);
    for L in [1, 3] {
        let g = rel_gap(&run_icf(&net, &pin, L).unwrap(), &ckf);
        assert!(g < SAME_POSTERIOR, "ICF L = {L}: {g}");
        let g = rel_gap(&run_hcmci(&net, &pin, L).unwrap(), &ckf);
        assert!(g < SAME_POSTERIOR, "HCMCI L = {L}: {g}");
    }
}

/// On the paper's 6-cycle (Metropolis weights, second eigenvalue 2/3) 80 rounds within the step
/// average to within (2/3)^80 ~ 1e-14: ICF and HCMCI then equal the centralised KF; with one
/// round they do not (the limit is the rounds', not an accident of the graph).
#[test]
fn icf_and_hcmci_with_many_rounds_on_the_cycle_reach_the_centralized_kf() {
    let (sc, inp, net, pin) = setup("cycle", "zero", 200, 1, Timing::Instant);
    let ckf = centralized(&sc, &inp.y);
    assert!(rel_gap(&run_icf(&net, &pin, 80).unwrap(), &ckf) < SAME_POSTERIOR);
    assert!(rel_gap(&run_hcmci(&net, &pin, 80).unwrap(), &ckf) < SAME_POSTERIOR);
    assert!(rel_gap(&run_icf(&net, &pin, 1).unwrap(), &ckf) > 1e-3);
    assert!(rel_gap(&run_hcmci(&net, &pin, 1).unwrap(), &ckf) > 1e-3);
}

/// Without links (every sensor its own network of one, N_i = 1) KCF, ICF and HCMCI are each
/// sensor's local Kalman filter on its own H_i.
#[test]
fn every_peer_without_links_is_the_local_kf() {
    let sc = scenario("cycle", "uniform:20:3", 200);
    let inp = TrialInputs::generate(&sc, 0);
    let net = PeerNet::isolated(sc.n());
    let pin = PeerInputs::new(&sc.system, &net, &inp.y);
    let local = run_local(&sc.system, &inp.y).unwrap();
    assert!(rel_gap(&run_kcf(&net, &pin, 0.3).unwrap(), &local) < SAME_POSTERIOR);
    assert!(rel_gap(&run_icf(&net, &pin, 2).unwrap(), &local) < SAME_POSTERIOR);
    assert!(rel_gap(&run_hcmci(&net, &pin, 2).unwrap(), &local) < SAME_POSTERIOR);
}

/// KCF's special case (Olfati-Saber: without the consensus term each node is the Kalman filter
/// of its inclusive neighbourhood's measurements, its "micro-KF"): with eps = 0, messages in the
/// step, on a complete graph every node is the centralised KF, and on the 6-cycle node `i` is
/// the Kalman filter (covariance form, written here) of the stacked `H_j`, `j in {i} u N_i`.
#[test]
fn kcf_with_eps_zero_is_the_kalman_filter_of_the_neighbourhood() {
    use crate::math::baselines::{initial_covariance, Kalman, GQG};
    use nalgebra::{DMatrix, DVector};
    let (sc, inp, net, pin) = setup("complete", "zero", 200, 2, Timing::Instant);
    assert!(rel_gap(&run_kcf(&net, &pin, 0.0).unwrap(), &centralized(&sc, &inp.y)) < SAME_POSTERIOR);
    let sc = scenario("cycle", "zero", 200);
    let s = &sc.system;
    let inp = TrialInputs::generate(&sc, 3);
    let net = PeerNet::of(s, Timing::Instant);
    let kcf = run_kcf(&net, &PeerInputs::new(s, &net, &inp.y), 0.0).unwrap();
    let mut micro = vec![vec![s.xhat_0; s.n()]; inp.y.len() + 1];
    for i in 0..s.n() {
        let J: Vec<usize> = std::iter::once(i).chain(s.graph.neighbors(i).iter().copied()).collect();
        let rows: usize = J.iter().map(|&j| s.H[j].nrows()).sum();
        let mut H = DMatrix::zeros(rows, 6);
        let mut r = 0;
        for &j in &J {
            H.view_mut((r, 0), (s.H[j].nrows(), 6)).copy_from(&s.H[j]);
            r += s.H[j].nrows();
        }
        let R = DMatrix::identity(rows, rows) * (s.sigma_r * s.sigma_r);
        let mut kf = Kalman { x: s.xhat_0, P: initial_covariance(s) };
        for (k0, yk) in inp.y.iter().enumerate() {
            kf.predict(&s.F(), &GQG(s));
            let y: Vec<f64> = J.iter().flat_map(|&j| yk[j].iter().copied()).collect();
            let nu = DVector::from_vec(y) - &H * DVector::from_column_slice(kf.x.as_slice());
            kf.update(&H, &R, &nu).unwrap();
            micro[k0 + 1][i] = kf.x;
        }
    }
    assert!(rel_gap(&kcf, &micro) < SAME_POSTERIOR);
    // the consensus term is what moves it off the micro-KF
    let kcf_eps = run_kcf(&net, &PeerInputs::new(s, &net, &inp.y), 0.3).unwrap();
    assert!(rel_gap(&kcf_eps, &micro) > 1e-4);
}

/// The model over `d` steps one step at a time (no powers, no accumulated `Q_d`).
fn step_by_step(sc: &Scenario, x: &Vector6<f64>, P: &Matrix6<f64>, d: usize) -> (Vector6<f64>, Matrix6<f64>) {
    let F = sc.system.F();
    let gqg = crate::math::baselines::GQG(&sc.system);
    let (mut x, mut P) = (*x, *P);
    for _ in 0..d {
        x = F * x;
        P = F * P * F.transpose() + gqg;
    }
    (x, P)
}

/// A straightforward HCMCI with the project's delays: every iterate of every step kept, each
/// message found by its stamp, brought over its delay one model step at a time (the pair as
/// estimate and covariance, the measurement pair through `F^-1` `d` times).
fn naive_hcmci(sc: &Scenario, y: &[Vec<Vec<f64>>], L: usize) -> Vec<Vec<Vector6<f64>>> {
    let s = &sc.system;
    let n = s.n();
    let s2 = s.sigma_r * s.sigma_r;
    let Fi = s.F().try_inverse().unwrap();
    let P0 = crate::math::baselines::initial_covariance(s);
    let inv = |M: &Matrix6<f64>| M.try_inverse().unwrap();
    // it[k][l][i] = (q, Omega, dq, dOmega): sensor i's iterate after round l of step k (k = 0: initial)
    type It = (Vector6<f64>, Matrix6<f64>, Vector6<f64>, Matrix6<f64>);
    let init: It = (inv(&P0) * s.xhat_0, inv(&P0), Vector6::zeros(), Matrix6::zeros());
    let mut it: Vec<Vec<Vec<It>>> = vec![vec![vec![init; n]; L + 1]];
    let mut post: Vec<(Vector6<f64>, Matrix6<f64>)> = vec![(s.xhat_0, P0); n];
    let mut out = vec![vec![s.xhat_0; n]];
    for (k0, yk) in y.iter().enumerate() {
        let k = k0 + 1;
        let mut rounds = vec![Vec::new(); L + 1];
        for i in 0..n {
            let (x, P) = step_by_step(sc, &post[i].0, &post[i].1, 1);
            let u = s.H[i].transpose() * nalgebra::DVector::from_column_slice(&yk[i]) / s2;
            rounds[0].push((inv(&P) * x, inv(&P), Vector6::from_fn(|r, _| u[r]), s.Dbar[i] / s2));
        }
        for l in 1..=L {
            for i in 0..n {
                let w = s.W[(i, i)];
                let c = rounds[l - 1][i];
                let mut a: It = (c.0 * w, c.1 * w, c.2 * w, c.3 * w);
                for &j in s.graph.neighbors(i) {
                    let m = k as i64 - 1 - s.delays.tau(i, j) as i64;
                    let src = if m <= 0 { init } else { it[m as usize][l - 1][j] };
                    let d = k - m.max(0) as usize;
                    let (x, P) = step_by_step(sc, &(inv(&src.1) * src.0), &inv(&src.1), d);
                    let (mut dq, mut dO) = (src.2, src.3);
                    for _ in 0..d {
                        dq = Fi.transpose() * dq;
                        dO = Fi.transpose() * dO * Fi;
                    }
                    let wj = s.W[(i, j)];
                    a = (a.0 + inv(&P) * x * wj, a.1 + inv(&P) * wj, a.2 + dq * wj, a.3 + dO * wj);
                }
                rounds[l].push(a);
            }
        }
        let xs: Vec<Vector6<f64>> = (0..n)
            .map(|i| {
                let f = rounds[L][i];
                let Om = f.1 + f.3 * n as f64;
                let P = inv(&Om);
                post[i] = (P * (f.0 + f.2 * n as f64), P);
                post[i].0
            })
            .collect();
        it.push(rounds);
        out.push(xs);
    }
    out
}

/// HCMCI with the paper's heterogeneous delays (taubar 20) and 2 rounds equals the
/// straightforward implementation above (full history, messages by stamp, the model step by
/// step): the ring of messages, the stamps, the latency 1 + tau and the transport are right.
#[test]
fn hcmci_with_delays_equals_a_straightforward_full_history_implementation() {
    let (sc, inp, net, pin) = setup("cycle", "uniform:20:3", 120, 0, Timing::Delayed);
    let g = rel_gap(&run_hcmci(&net, &pin, 2).unwrap(), &naive_hcmci(&sc, &inp.y, 2));
    assert!(g < SAME_POSTERIOR, "{g}");
}

/// With the project's timing (1 + tau per hop) no peer can know more than the delayed network
/// delivers: over 3 trials of 1000 steps on paper.toml (taubar 20) each peer's steady-state MSE
/// lies above the information limit (less its 95% interval), and is finite (stable).
#[test]
fn peers_with_the_projects_delays_stay_above_the_information_limit() {
    use crate::run::simulation::{ci95, mse_per_step, steady_state_start, tail_mean};
    let sc = scenario("cycle", "uniform:20:3", 1000);
    let lim = crate::math::info_limit::info_limit(&sc.system, &sc.system.delays).unwrap();
    let net = PeerNet::of(&sc.system, Timing::Delayed);
    let ss = steady_state_start(sc.steps);
    let mut per = vec![Vec::new(); 3];
    for t in 0..3 {
        let inp = TrialInputs::generate(&sc, t);
        let pin = PeerInputs::new(&sc.system, &net, &inp.y);
        let eps = super::kcf::default_epsilon(&net);
        let runs =
            [run_kcf(&net, &pin, eps).unwrap(), run_icf(&net, &pin, 1).unwrap(), run_hcmci(&net, &pin, 1).unwrap()];
        for (p, xh) in per.iter_mut().zip(&runs) {
            p.push(tail_mean(&mse_per_step(&inp.truth, xh), ss));
        }
    }
    for (name, p) in ["kcf", "icf", "hcmci"].iter().zip(&per) {
        let m = p.iter().sum::<f64>() / p.len() as f64;
        assert!(m.is_finite() && m >= lim.mse - ci95(p), "{name}: {m} +- {} vs limit {}", ci95(p), lim.mse);
    }
}
