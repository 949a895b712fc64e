//! The supervisor's referee of an external sensor-node ([`super::external`]).
//!
//! For every step `k` of external sensor `i` it recomputes that sensor's step with the
//! reference filter ([`SensorFilter`], the in-process computation) from the same inputs the
//! node had: its own previous estimate `xhat_i(k-1)` and its neighbours' delayed estimates
//! `xhat_j(k-1-tau_ij)` as they were published in this run, and its measurement `y_i(k)`. So
//! each step's deviation is measured on its own and does not accumulate, and a node that
//! uses the wrong neighbour estimate is caught at the first step where that estimate differs.
//! It keeps the estimates of the last `max tau_ij + 2` steps only: its memory does not grow
//! with the run's length.

use std::collections::VecDeque;

use nalgebra::{Matrix6, Vector6};

use super::histogram::Histogram;
use super::summary::ExternalScore;
use super::IpcError;
use crate::math::filter::{DelayCompensation, SensorFilter};
use crate::run::scenario::Scenario;
use crate::run::simulation::make_filters;

/// The running score of one external sensor.
pub struct Referee {
    sensor: usize,
    filter: SensorFilter,
    /// `(j, tau_ij)` in link order.
    nbrs: Vec<(usize, usize)>,
    xhat_0: Vector6<f64>,
    /// `(step, [xhat_i, xhat_j for the links in order])` of the last steps, oldest first.
    history: VecDeque<(u64, Vec<Vector6<f64>>)>,
    keep: usize,
    tolerance: f64,
    steps: u64,
    max_dev: f64,
    max_dev_step: u64,
    first_difference: Option<u64>,
    first_deviating: Option<u64>,
    sq_err: f64,
    sq_err_ref: f64,
    /// Beacon of step k to the receipt of the node's estimate of step k, ns.
    pub latency: Histogram,
}

impl Referee {
    /// The referee of sensor `i` (a scenario [`super::external::check_external`] accepted).
    pub fn new(sc: &Scenario, K: &[Matrix6<f64>], i: usize, tolerance: f64) -> Self {
        let filter = make_filters(sc, K, DelayCompensation::Exact).swap_remove(i);
        let nbrs: Vec<(usize, usize)> =
            sc.system.graph.neighbors(i).iter().map(|&j| (j, sc.system.delays.tau(i, j))).collect();
        let keep = nbrs.iter().map(|&(_, t)| t).max().unwrap_or(0) + 2;
        Referee {
            sensor: i,
            filter,
            nbrs,
            xhat_0: sc.system.xhat_0,
            history: VecDeque::with_capacity(keep + 1),
            keep,
            tolerance,
            steps: 0,
            max_dev: 0.0,
            max_dev_step: 0,
            first_difference: None,
            first_deviating: None,
            sq_err: 0.0,
            sq_err_ref: 0.0,
            latency: Histogram::default(),
        }
    }

    pub fn sensor(&self) -> usize {
        self.sensor
    }

    /// The published estimate of sensor `j` stamped `s` (`xhat_0` for `s <= 0`), from the
    /// history.
    fn published(&self, s: i64, slot: usize) -> Option<Vector6<f64>> {
        if s <= 0 {
            return Some(self.xhat_0);
        }
        self.history.iter().rev().find(|(k, _)| *k as i64 == s).map(|(_, v)| v[slot])
    }

    /// Step `k` is complete: `xs` holds every sensor's estimate of step `k`, `y` this sensor's
    /// measurement `y_i(k)`, `truth` the state `x(k)`. Scores the node's estimate of step `k`.
    pub fn on_step(&mut self, k: u64, xs: &[Vector6<f64>], y: &[f64], truth: &Vector6<f64>) -> Result<(), IpcError> {
        let missing = || IpcError::Protocol {
            role: "supervisor".into(),
            msg: format!("referee of sensor {}: the inputs of step {k} are no longer kept", self.sensor),
        };
        // a non-finite input cannot be delivered: the step is scored as infinitely off
        let mut finite = true;
        let mut clean = |x: Vector6<f64>| {
            let ok = x.iter().all(|v| v.is_finite());
            finite &= ok;
            if ok {
                x
            } else {
                Vector6::zeros()
            }
        };
        let prev = clean(self.published(k as i64 - 1, 0).ok_or_else(missing)?);
        let mut inputs = Vec::with_capacity(self.nbrs.len());
        for (l, &(j, tau)) in self.nbrs.iter().enumerate() {
            let s = k as i64 - 1 - tau as i64;
            inputs.push((j, s, clean(self.published(s, l + 1).ok_or_else(missing)?)));
        }
        self.filter.set_estimate(prev);
        for (j, s, x) in inputs {
            self.filter.deliver(j, s, x)?;
        }
        let reference = self.filter.step(y)?;
        let got = xs[self.sensor];
        let dev = if finite { (got - reference).amax() } else { f64::INFINITY };
        let dev = if dev.is_nan() { f64::INFINITY } else { dev };
        self.record(k, dev, got.iter().zip(&reference).all(|(a, b)| a.to_bits() == b.to_bits()));
        self.sq_err += (truth - got).norm_squared() / 6.0;
        self.sq_err_ref += (truth - reference).norm_squared() / 6.0;
        let mut row = Vec::with_capacity(self.nbrs.len() + 1);
        row.push(got);
        row.extend(self.nbrs.iter().map(|&(j, _)| xs[j]));
        self.history.push_back((k, row));
        while self.history.len() > self.keep {
            self.history.pop_front();
        }
        Ok(())
    }

    fn record(&mut self, k: u64, dev: f64, identical: bool) {
        self.steps += 1;
        if dev > self.max_dev || self.max_dev_step == 0 {
            (self.max_dev, self.max_dev_step) = (dev, k);
        }
        if !identical && self.first_difference.is_none() {
            self.first_difference = Some(k);
        }
        if dev > self.tolerance && self.first_deviating.is_none() {
            self.first_deviating = Some(k);
        }
    }

    /// The largest deviation so far.
    pub fn max_deviation(&self) -> f64 {
        self.max_dev
    }

    /// Every estimate so far bit for bit the reference's.
    pub fn bit_identical(&self) -> bool {
        self.first_difference.is_none()
    }

    /// The first step past the tolerance, if any.
    pub fn first_deviating_step(&self) -> Option<u64> {
        self.first_deviating
    }

    /// How many estimates the referee keeps (constant in the run's length).
    pub fn kept(&self) -> usize {
        self.history.len()
    }

    /// The score so far, beside the Rust nodes' mean squared error and step latency.
    pub fn score(&self, rust_nodes_mse: f64, rust_latency: &Histogram) -> ExternalScore {
        let n = self.steps.max(1) as f64;
        ExternalScore {
            sensor: self.sensor,
            steps: self.steps,
            max_deviation: self.max_dev,
            max_deviation_step: self.max_dev_step,
            bit_identical: self.first_difference.is_none(),
            first_difference_step: self.first_difference,
            tolerance: self.tolerance,
            first_deviating_step: self.first_deviating,
            within_tolerance: self.first_deviating.is_none(),
            mse: self.sq_err / n,
            reference_mse: self.sq_err_ref / n,
            rust_nodes_mse,
            step_latency_us: self.latency.summary_us(),
            rust_step_latency_us: rust_latency.summary_us(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::scenario::Overrides;
    use crate::run::simulation::{run_filters, TrialInputs};

    fn paper(steps: u64) -> (Scenario, Vec<Matrix6<f64>>) {
        let sc = Scenario::load(None, &Overrides { steps: Some(steps), ..Default::default() }).unwrap();
        let g = crate::math::gain::ResolvedGains::parse(
            include_str!("../../ipc_config/paper-gains.json"),
            "paper-gains.json",
            &sc.system.graph,
        )
        .unwrap();
        (sc, g.K)
    }

    /// On the in-process run's own estimates (what a correct node publishes) every step is bit
    /// for bit the reference's and the MSE is the run's; a node that ignores the delays (uses
    /// its neighbours' estimates of step k-1) is caught at step 2, the first step where a
    /// delayed estimate (stamp 1 - tau <= 0: xhat_0) differs from the newest (stamp 1), and
    /// the referee keeps max tau + 2 steps whatever the run's length.
    #[test]
    fn referee_passes_the_simulator_and_catches_a_node_that_ignores_the_delays() {
        let (sc, K) = paper(120);
        let inputs = TrialInputs::generate(&sc, 0);
        let mut filters = make_filters(&sc, &K, DelayCompensation::Exact);
        let xs = run_filters(&mut filters, &inputs.y, sc.system.xhat_0).unwrap();
        let i = 3;
        let mut good = Referee::new(&sc, &K, i, 1e-9);
        let mut naive = Referee::new(&sc, &K, i, 1e-9);
        // the delay-ignoring node: F x_j(k-1) for every neighbour
        let F = sc.system.F();
        let nbrs = sc.system.graph.neighbors(i).to_vec();
        let H = &sc.system.H[i];
        let mut bad = xs.clone();
        for k in 1..xs.len() {
            let mut prior = F * bad[k - 1][i] * sc.system.W[(i, i)];
            for &j in &nbrs {
                prior += F * xs[k - 1][j] * sc.system.W[(i, j)];
            }
            let y = nalgebra::DVector::from_column_slice(&inputs.y[k - 1][i]);
            bad[k][i] = prior + K[i] * H.transpose() * (y - H * prior);
        }
        let mut sq = 0.0;
        for k in 1..xs.len() {
            let (y, x) = (&inputs.y[k - 1][i], &inputs.truth[k]);
            good.on_step(k as u64, &xs[k], y, x).unwrap();
            naive.on_step(k as u64, &bad[k], y, x).unwrap();
            sq += (x - xs[k][i]).norm_squared() / 6.0;
        }
        let s = good.score(0.0, &Histogram::default());
        assert!(s.bit_identical && s.within_tolerance && s.max_deviation == 0.0, "{s:?}");
        assert_eq!(s.steps, 120);
        assert!((s.mse - sq / 120.0).abs() <= 1e-15 * s.mse && s.mse == s.reference_mse, "{s:?}");
        let max_tau = nbrs.iter().map(|&j| sc.system.delays.tau(i, j)).max().unwrap();
        assert!(max_tau > 0, "the test needs a delayed link");
        assert_eq!(good.kept(), max_tau + 2);
        let b = naive.score(0.0, &Histogram::default());
        assert_eq!((b.first_deviating_step, b.bit_identical), (Some(2), false), "{b:?}");
        assert!(b.max_deviation > 1e-3, "{b:?}");
    }
}
