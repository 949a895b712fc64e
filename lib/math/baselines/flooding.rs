//! Flooding: the method that reaches the information limit ([`crate::math::info_limit`]).
//!
//! Protocol. At step `m` sensor `l` sends its time-stamped raw measurement `(l, m, y_l(m))` to
//! every neighbour. A sensor that receives a packet for the first time uses it and forwards it
//! to every neighbour except the one it came from; later copies are dropped. A packet sent over
//! the link `j -> i` at step `s` is usable at `i` at step `s + 1 + tau_ij`, as the consensus
//! protocol's `xhat_j(k-1-tau_ij)` (eq. 12, erratum). So `y_l(m)` first reaches `i` at step
//! `m + d(l, i)`, `d` the shortest path with cost `1 + tau` per hop ([`relay`] simulates the
//! packets and counts them; the tests check `d` against [`crate::math::info_limit::lags`]).
//!
//! Filter. Sensor `i` at step `k` holds every `y_l(t)` with `t <= k - d(l, i)`: all sensors up
//! to `k - L_i`, `L_i = max_l d(l, i)`, and the sensors with `d(l, i) <= k - t` at later `t`.
//! It runs the delayed-measurement Kalman filter: a centralised KF (eq. 1, 7) kept `L_i` steps
//! behind, fed with every sensor's measurement of step `k - L_i` as soon as the last one arrives,
//! and at each step a re-run from that filter over the `L_i` newer steps with the measurements
//! held so far, in information form
//! `P <- (P^-1 + sum_l H_l^T R^-1 H_l)^-1`, `x <- x + P sum_l H_l^T R^-1 (y_l - H_l x)`.
//! This is the exact conditional mean given the sensor's information, so its steady-state MSE is
//! the information limit. Cost: `L_i + 1` Kalman steps per sensor and step.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::{Matrix6, Vector6};

use super::{initial_covariance, BaselineError, GQG};
use crate::math::network::{Delays, Graph};
use crate::math::system::System;

/// What the relay protocol does, per origin and in total.
#[derive(Debug, Clone, PartialEq)]
pub struct Relay {
    /// `lags[i][l]`: steps after which `y_l(m)` is first usable at `i`.
    pub lags: Vec<Vec<usize>>,
    /// Packet transmissions (one packet = one origin's measurement over one link) per step.
    pub packets_per_step: usize,
    /// Scalars carried per step (`|N_l|` measurement values per packet of origin `l`, stamps and
    /// origin ids not counted).
    pub scalars_per_step: usize,
}

/// Simulates the flooding of one measurement from every origin (the pattern repeats every
/// step: the links are time-invariant) and counts the packets sent.
pub fn relay(graph: &Graph, delays: &Delays) -> Relay {
    let n = graph.n();
    let mut lags = vec![vec![usize::MAX; n]; n];
    let (mut packets, mut scalars) = (0, 0);
    for l in 0..n {
        // (arrival step, receiver, sender); the origin holds its own packet at step 0
        let mut q = BinaryHeap::new();
        q.push(Reverse((0usize, l, usize::MAX)));
        while let Some(Reverse((s, i, from))) = q.pop() {
            if lags[i][l] != usize::MAX {
                continue; // a later copy: dropped
            }
            lags[i][l] = s;
            for &j in graph.neighbors(i) {
                if j != from {
                    packets += 1;
                    scalars += graph.degree(l);
                    q.push(Reverse((s + 1 + delays.tau(j, i), j, i)));
                }
            }
        }
    }
    Relay { lags, packets_per_step: packets, scalars_per_step: scalars }
}

/// Messages and scalars per step of the consensus filter (eq. 12): one 6-vector estimate over
/// every directed link.
pub fn consensus_messages(graph: &Graph) -> (usize, usize) {
    let m = 2 * graph.edges().len();
    (m, 6 * m)
}

/// One information-form Kalman step: predict, then fuse the measurements `(J_l, b_l)`,
/// `J_l = H_l^T R^-1 H_l`, `b_l = H_l^T R^-1 y_l`.
fn kf_step(
    x: &mut Vector6<f64>,
    P: &mut Matrix6<f64>,
    F: &Matrix6<f64>,
    gqg: &Matrix6<f64>,
    meas: impl Iterator<Item = (Matrix6<f64>, Vector6<f64>)>,
) -> Option<()> {
    *x = F * *x;
    *P = F * *P * F.transpose() + gqg;
    let (mut Js, mut g) = (Matrix6::zeros(), Vector6::zeros());
    let mut any = false;
    for (J, b) in meas {
        Js += J;
        g += b - J * *x;
        any = true;
    }
    if any {
        let Pinv = P.cholesky()?.inverse();
        let M = Pinv + Js;
        let post = ((M + M.transpose()) * 0.5).cholesky()?.inverse();
        *P = (post + post.transpose()) * 0.5;
        *x += *P * g;
    }
    Some(())
}

/// Every sensor's flooding filter over one trial's measurements `y[k-1][i]` (`tdoa` noise,
/// `R = sigma_r^2 I`); returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_flooding(sys: &System, y: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    let n = sys.n();
    let rel = relay(&sys.graph, &sys.delays);
    let F = sys.F();
    let gqg = GQG(sys);
    let s2 = sys.sigma_r * sys.sigma_r;
    let J: Vec<Matrix6<f64>> = sys.Dbar.iter().map(|D| D / s2).collect();
    // b[t-1][l] = H_l^T y_l(t) / sigma_r^2
    let b: Vec<Vec<Vector6<f64>>> = y
        .iter()
        .map(|yk| {
            (0..n)
                .map(|l| {
                    let v = sys.H[l].transpose() * nalgebra::DVector::from_column_slice(&yk[l]) / s2;
                    Vector6::from_fn(|r, _| v[r])
                })
                .collect()
        })
        .collect();
    let P0 = initial_covariance(sys);
    let steps = y.len();
    // the centralised filter L_i behind, per sensor: (time, x, P)
    let mut behind: Vec<(usize, Vector6<f64>, Matrix6<f64>)> = vec![(0, sys.xhat_0, P0); n];
    let mut out = Vec::with_capacity(steps + 1);
    out.push(vec![sys.xhat_0; n]);
    let err = |k: usize| BaselineError::Singular { what: "flooding KF", step: k };
    for k in 1..=steps {
        let mut xs = Vec::with_capacity(n);
        for i in 0..n {
            let lag = &rel.lags[i];
            let L = lag.iter().copied().max().unwrap_or(0);
            let (t0, x0, P0b) = &mut behind[i];
            // every measurement of step k - L has arrived: advance the centralised filter
            if k > L {
                let t = k - L;
                debug_assert_eq!(*t0 + 1, t);
                kf_step(x0, P0b, &F, &gqg, (0..n).map(|l| (J[l], b[t - 1][l]))).ok_or_else(|| err(k))?;
                *t0 = t;
            }
            let (mut x, mut P) = (*x0, *P0b);
            for t in *t0 + 1..=k {
                let s = k - t;
                kf_step(&mut x, &mut P, &F, &gqg, (0..n).filter(|&l| lag[l] <= s).map(|l| (J[l], b[t - 1][l])))
                    .ok_or_else(|| err(k))?;
            }
            if x.iter().any(|v| !v.is_finite()) {
                return Err(BaselineError::NotFinite { what: "flooding KF", step: k });
            }
            xs.push(x);
        }
        out.push(xs);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::info_limit::{info_limit, lags};
    use crate::run::scenario::Overrides;
    use crate::run::scenario::Scenario;
    use crate::run::simulation::{mse_per_step, steady_state_start, tail_mean, TrialInputs};

    fn paper(delays: &str) -> Scenario {
        Scenario::load(None, &Overrides { delays: Some(delays.parse().unwrap()), ..Default::default() }).unwrap()
    }

    /// The packet-level flood delivers every measurement along the shortest delayed path (the
    /// lags of the information limit), and on the 6-cycle each origin's packet crosses
    /// 2|E| - (N - 1) = 7 links (every sensor forwards the first copy to its other neighbours).
    #[test]
    fn relay_arrival_is_the_shortest_delayed_path() {
        for d in ["uniform:20:3", "uniform:8:3", "constant:5"] {
            let sc = paper(d);
            let r = relay(&sc.system.graph, &sc.system.delays);
            assert_eq!(r.lags, lags(&sc.system.graph, &sc.system.delays), "{d}");
            assert_eq!(r.packets_per_step, 6 * 7);
            assert_eq!(r.scalars_per_step, 6 * 7 * 2);
        }
        assert_eq!(consensus_messages(&paper("zero").system.graph), (12, 72));
    }

    /// The flooding filters' Monte Carlo steady-state MSE on paper.toml (taubar 20, the paper's
    /// delay seed) lies within the 95% interval of the computed information limit: 10 trials of
    /// 1000 steps, the per-trial tail means giving the interval. A wrong lag, a missed
    /// measurement or a wrong limit moves one of the two by far more than the interval.
    #[test]
    fn flooding_monte_carlo_matches_the_information_limit() {
        let sc = paper("uniform:20:3");
        let lim = info_limit(&sc.system, &sc.system.delays).unwrap();
        let ss = steady_state_start(sc.steps);
        let per: Vec<f64> = (0..sc.trials)
            .map(|t| {
                let inp = TrialInputs::generate(&sc, t);
                let xh = run_flooding(&sc.system, &inp.y).unwrap();
                tail_mean(&mse_per_step(&inp.truth, &xh), ss)
            })
            .collect();
        let m = per.iter().sum::<f64>() / per.len() as f64;
        let ci = crate::run::simulation::ci95(&per);
        assert!((m - lim.mse).abs() <= ci, "flooding {m} +- {ci} vs limit {}", lim.mse);
        assert!(lim.mse > lim.centralized_mse * 1.05, "the delays cost something here");
    }
}
