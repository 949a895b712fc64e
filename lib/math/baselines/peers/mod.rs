//! The distributed filters of the literature, run as peers of the delay-aware consensus filter
//! on the same network, delays and measurements:
//!
//! - [`kcf`]: the Kalman-consensus filter (Olfati-Saber, *Kalman-Consensus Filter: Optimality,
//!   Stability, and Performance*, IEEE CDC 2009);
//! - [`icf`]: the information-weighted consensus filter (Kamal, Farrell and Roy-Chowdhury,
//!   *Information Weighted Consensus Filters and Their Application in Distributed Camera
//!   Networks*, IEEE TAC 2013);
//! - [`hcmci`]: hybrid consensus on measurements and on information (Battistelli, Chisci,
//!   Mugnai, Farina and Graziano, *Consensus-Based Linear and Nonlinear Filtering*, IEEE TAC
//!   2015).
//!
//! **This project's model.** Sensor `i` measures `y_i = H_i x + v_i`, `R_i = sigma_r^2 I` (the
//! `tdoa` noise model; its rows are the linear TDOA rows against its neighbours), so its
//! measurement information is `u_i = H_i^T R_i^-1 y_i`, `U_i = H_i^T R_i^-1 H_i = Dbar_i / sigma_r^2`.
//!
//! **Timing.** Every peer exchanges per step and link one message per consensus round (`L`
//! rounds a step; KCF has one). What sensor `j` sends in round `l` of step `m` is the paper's
//! round-`l` message (its iterate after round `l - 1`; KCF: `(u_j, U_j, xbar_j)`), stamped `m`.
//! Over the link `j -> i` it is used by `i` in round `l` of step `m + lat_ij`:
//!
//! - [`Timing::Delayed`] (what `compare` runs): `lat_ij = 1 + tau_ij`, the project's protocol
//!   (docs/design.md §3: `xhat_j(k-1-tau_ij)` at step `k`), so a peer gets exactly the
//!   information timing of the consensus filter and of the information limit;
//! - [`Timing::Instant`]: `lat_ij = tau_ij`: the papers' own setting, where the `L` rounds run
//!   between two samples and take no time (with zero delays); the tests use it for the limits
//!   the papers prove (a complete graph or many rounds give the centralised KF).
//!
//! A message stamped `m <= 0` is the sensor's initial pair (`xhat_0`, `P_0` of
//! [`super::initial_covariance`], no measurement), stamped 0.
//!
//! **Delay compensation** (the counterpart of `F^(tau+1)`): a message stamped `m` is brought to
//! step `k` over `d = k - max(m, 0)` steps of the model before it is used ([`Transport`]):
//!
//! - an estimate `x` (KCF's `xbar_j`): `F^d x`, as the consensus filter does;
//! - an estimate/information pair `(q, Omega)` (ICF's `(v, V)`, HCMCI's `(q, Omega)`): the pair
//!   is the estimate `x = Omega^-1 q` with covariance `P = Omega^-1` (ICF: `V` is `1/N` of an
//!   information, so `P = (N V)^-1`), and it is predicted as the Kalman filter predicts:
//!   `x <- F^d x`, `P <- F^d P F^dT + Q_d`, `Q_d = sum_{s<d} F^s G Q G^T F^sT`, then returned to
//!   information form;
//! - a measurement-information pair `(u, U)` about `x_m` (KCF's, HCMCI's `(dq, dOmega)`): `x_m =
//!   F^-d x_k` when no process noise acts over the delay, so the information about `x_m` is
//!   information about `x_k` with `H F^-d`: `u <- F^-dT u`, `U <- F^-dT U F^-d`. The process
//!   noise over the delay is neglected there (exact with `sigma_q = 0`), as the consensus filter
//!   neglects it in `F^(tau+1) xhat_j`.
//!
//! **Network size.** ICF's `1/N` and HCMCI's `omega_i = N` use `N_i`, the number of sensors in
//! `i`'s connected part of the communication links (the network's `N` when it is connected; 1
//! for a sensor without links).

pub mod hcmci;
pub mod icf;
pub mod kcf;
pub mod kind;
pub mod node;

pub use kind::{PeerKind, PeerRun};
pub use node::PeerStep;

use nalgebra::{Matrix6, Vector6};

use super::{initial_covariance, BaselineError, GQG};
use crate::math::model::transition_powers;
use crate::math::system::System;

/// When a message is used ([module docs](self)).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Timing {
    /// `1 + tau_ij` steps after it was sent: the project's protocol.
    Delayed,
    /// `tau_ij` steps after it was sent (0: within the same step): the papers' setting.
    Instant,
}

/// One incoming link `j -> i` of a peer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeerLink {
    pub from: usize,
    /// Consensus weight `w_ij` (ICF's and HCMCI's averaging weights `pi_ij`).
    pub w: f64,
    /// Steps from sending to use ([`Timing`]).
    pub latency: usize,
}

/// The network the peers run on: per sensor its self weight and incoming links.
#[derive(Debug, Clone)]
pub struct PeerNet {
    pub w_self: Vec<f64>,
    pub links: Vec<Vec<PeerLink>>,
}

impl PeerNet {
    /// The scenario's network: the links of the graph with the weights `W` and the delays
    /// `tau_ij`, their latency per `timing`.
    pub fn of(sys: &System, timing: Timing) -> Self {
        let extra = usize::from(timing == Timing::Delayed);
        let links = (0..sys.n())
            .map(|i| {
                sys.graph
                    .neighbors(i)
                    .iter()
                    .map(|&j| PeerLink { from: j, w: sys.W[(i, j)], latency: sys.delays.tau(i, j) + extra })
                    .collect()
            })
            .collect();
        PeerNet { w_self: (0..sys.n()).map(|i| sys.W[(i, i)]).collect(), links }
    }

    /// Every sensor alone: no links, self weight 1.
    pub fn isolated(n: usize) -> Self {
        PeerNet { w_self: vec![1.0; n], links: vec![Vec::new(); n] }
    }

    pub fn n(&self) -> usize {
        self.links.len()
    }

    /// The largest latency of a link (0 without links).
    pub fn max_latency(&self) -> usize {
        self.links.iter().flatten().map(|l| l.latency).max().unwrap_or(0)
    }

    /// `N_i`: the size of `i`'s connected part of the links (both directions).
    pub fn component_sizes(&self) -> Vec<usize> {
        let n = self.n();
        let mut adj = vec![Vec::new(); n];
        for (i, ls) in self.links.iter().enumerate() {
            for l in ls {
                adj[i].push(l.from);
                adj[l.from].push(i);
            }
        }
        let mut comp = vec![usize::MAX; n];
        let mut sizes = Vec::new();
        for s in 0..n {
            if comp[s] != usize::MAX {
                continue;
            }
            let c = sizes.len();
            let (mut stack, mut size) = (vec![s], 0);
            comp[s] = c;
            while let Some(v) = stack.pop() {
                size += 1;
                for &u in &adj[v] {
                    if comp[u] == usize::MAX {
                        comp[u] = c;
                        stack.push(u);
                    }
                }
            }
            sizes.push(size);
        }
        comp.iter().map(|&c| sizes[c]).collect()
    }

    /// Messages per step: one per link and round.
    pub fn messages_per_step(&self, rounds: usize) -> usize {
        self.links.iter().map(Vec::len).sum::<usize>() * rounds
    }
}

/// The model over `d = 0 ..= max` steps: `F^d`, `F^-d` and `Q_d` ([module docs](self)).
#[derive(Debug, Clone)]
pub struct Transport {
    pub F: Matrix6<f64>,
    pub GQG: Matrix6<f64>,
    pow: Vec<Matrix6<f64>>,
    inv_pow: Vec<Matrix6<f64>>,
    Qd: Vec<Matrix6<f64>>,
}

impl Transport {
    pub fn new(sys: &System, max: usize) -> Self {
        let F = sys.F();
        let gqg = GQG(sys);
        let pow = transition_powers(&F, max);
        let Finv = F.try_inverse().expect("F of the NCV model is invertible");
        let inv_pow = transition_powers(&Finv, max);
        let mut Qd = vec![Matrix6::zeros(); max + 1];
        for d in 1..=max {
            // Q_d = F Q_{d-1} F^T + GQG^T: the noise of the first d-1 steps carried one more
            Qd[d] = F * Qd[d - 1] * F.transpose() + gqg;
        }
        Transport { F, GQG: gqg, pow, inv_pow, Qd }
    }

    /// `F^d x`.
    pub fn estimate(&self, x: &Vector6<f64>, d: usize) -> Vector6<f64> {
        if d == 0 {
            return *x;
        }
        self.pow[d] * x
    }

    /// An estimate/information pair `(q, Omega)` whose covariance is `(scale Omega)^-1`,
    /// predicted over `d` steps and returned in the same form (`scale` 1: an information pair;
    /// ICF's `V`: `scale = N`).
    pub fn info_pair(&self, q: &Vector6<f64>, Om: &Matrix6<f64>, scale: f64, d: usize) -> Option<InfoPair> {
        if d == 0 {
            return Some(InfoPair { q: *q, Om: *Om });
        }
        let Pq = sym_inverse(Om)?; // (scale Omega)^-1 = Pq / scale
        let x = Pq * q;
        let Fd = &self.pow[d];
        // (scale Omega')^-1 = F^d Pq F^dT / scale + Q_d
        let Pn = Fd * Pq * Fd.transpose() + self.Qd[d] * scale;
        let Om2 = sym_inverse(&Pn)?;
        Some(InfoPair { q: Om2 * (Fd * x), Om: Om2 })
    }

    /// A measurement-information pair `(u, U)` about `x_{k-d}` as information about `x_k`:
    /// `(F^-dT u, F^-dT U F^-d)`.
    pub fn measurement(&self, u: &Vector6<f64>, U: &Matrix6<f64>, d: usize) -> InfoPair {
        if d == 0 {
            return InfoPair { q: *u, Om: *U };
        }
        let Fi = &self.inv_pow[d];
        InfoPair { q: Fi.transpose() * u, Om: Fi.transpose() * U * Fi }
    }

    /// The Kalman prediction of a posterior `(x, P)`: `(F x, F P F^T + G Q G^T)`.
    pub fn predict(&self, x: &Vector6<f64>, P: &Matrix6<f64>) -> (Vector6<f64>, Matrix6<f64>) {
        (self.F * x, self.F * P * self.F.transpose() + self.GQG)
    }
}

/// An information vector and matrix (or a scaled one, ICF's `(v, V)`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InfoPair {
    pub q: Vector6<f64>,
    pub Om: Matrix6<f64>,
}

impl InfoPair {
    pub fn zero() -> Self {
        InfoPair { q: Vector6::zeros(), Om: Matrix6::zeros() }
    }

    /// `self += w other`.
    pub fn add_scaled(&mut self, w: f64, o: &InfoPair) {
        self.q += o.q * w;
        self.Om += o.Om * w;
    }

    /// `w self`.
    pub fn scaled(&self, w: f64) -> Self {
        InfoPair { q: self.q * w, Om: self.Om * w }
    }

    /// The estimate `Omega^-1 q` and `Omega^-1`.
    pub fn estimate(&self) -> Option<(Vector6<f64>, Matrix6<f64>)> {
        let P = sym_inverse(&self.Om)?;
        Some((P * self.q, P))
    }

    /// Writes `(q, Omega)` into `out[..42]` (`Omega` in full, column by column), exact `f64`s.
    pub fn encode(&self, out: &mut [f64]) {
        out[..6].copy_from_slice(self.q.as_slice());
        out[6..42].copy_from_slice(self.Om.as_slice());
    }

    /// The pair [`InfoPair::encode`] wrote into `v[..42]`.
    pub fn decode(v: &[f64]) -> Self {
        InfoPair { q: Vector6::from_column_slice(&v[..6]), Om: Matrix6::from_column_slice(&v[6..42]) }
    }

    /// The information pair of the estimate `x` with covariance `P`.
    pub fn of_estimate(x: &Vector6<f64>, P: &Matrix6<f64>) -> Option<Self> {
        let Om = sym_inverse(P)?;
        Some(InfoPair { q: Om * x, Om })
    }
}

/// The inverse of a symmetric positive definite matrix (Cholesky), symmetrised; `None` when it
/// is not positive definite.
pub fn sym_inverse(M: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    let S = (M + M.transpose()) * 0.5;
    let inv = S.cholesky()?.inverse();
    Some((inv + inv.transpose()) * 0.5)
}

/// What every peer needs: the measurement information per step and sensor, the model, the
/// initial pair.
pub struct PeerInputs {
    /// `u[k-1][i] = H_i^T y_i(k) / sigma_r^2`.
    pub u: Vec<Vec<Vector6<f64>>>,
    /// `U_i = Dbar_i / sigma_r^2`.
    pub U: Vec<Matrix6<f64>>,
    pub transport: Transport,
    pub xhat_0: Vector6<f64>,
    pub P0: Matrix6<f64>,
}

impl PeerInputs {
    /// The inputs of one trial's measurements `y[k-1][i]` on `net`.
    pub fn new(sys: &System, net: &PeerNet, y: &[Vec<Vec<f64>>]) -> Self {
        let s2 = sys.sigma_r * sys.sigma_r;
        let u = y.iter().map(|yk| (0..sys.n()).map(|i| measurement_information(sys, i, &yk[i])).collect()).collect();
        PeerInputs {
            u,
            U: sys.Dbar.iter().map(|D| D / s2).collect(),
            transport: Transport::new(sys, net.max_latency()),
            xhat_0: sys.xhat_0,
            P0: initial_covariance(sys),
        }
    }

    pub fn steps(&self) -> usize {
        self.u.len()
    }
}

/// Sensor `i`'s measurement information `u_i = H_i^T y_i / sigma_r^2` of its measurement `y`.
pub fn measurement_information(sys: &System, i: usize, y: &[f64]) -> Vector6<f64> {
    measurement_information_of(&sys.H[i], sys.sigma_r, y)
}

/// `H^T y / sigma_r^2` of a sensor with measurement rows `H` ([`measurement_information`]).
pub fn measurement_information_of(H: &nalgebra::DMatrix<f64>, sigma_r: f64, y: &[f64]) -> Vector6<f64> {
    let s2 = sigma_r * sigma_r;
    let v = H.transpose() * nalgebra::DVector::from_column_slice(y) / s2;
    Vector6::from_fn(|r, _| v[r])
}

/// The network's `PeerNet` with the project's timing, and every sensor's peer of `run` at step 0
/// (no measurements yet): what a sensor-node of the deployment builds to run its own
/// ([`node::PeerStep`]; a node takes the initial messages of its links' senders from theirs).
pub fn peer_inputs(sys: &System) -> (PeerNet, PeerInputs) {
    let net = PeerNet::of(sys, Timing::Delayed);
    let inp = PeerInputs::new(sys, &net, &[]);
    (net, inp)
}

/// Every sensor's messages by stamp, for the last `max latency + 1` steps (a ring); stamps
/// `<= 0` read the initial message.
struct History<T> {
    initial: Vec<T>,
    ring: Vec<Vec<T>>,
}

impl<T: Clone> History<T> {
    fn new(initial: Vec<T>, max_latency: usize) -> Self {
        History { ring: vec![initial.clone(); max_latency + 1], initial }
    }

    /// The messages of every sensor at stamp `m` (initial for `m <= 0`).
    fn at(&self, m: i64) -> &[T] {
        if m <= 0 {
            &self.initial
        } else {
            &self.ring[m as usize % self.ring.len()]
        }
    }

    /// Sets sensor `i`'s message of stamp `m >= 1`.
    fn set(&mut self, m: usize, i: usize, v: T) {
        let len = self.ring.len();
        self.ring[m % len][i] = v;
    }
}

/// The stamp of the message `link` delivers at step `k`, and the steps `d` it is brought over.
pub fn due(k: usize, link: &PeerLink) -> (i64, usize) {
    let m = k as i64 - link.latency as i64;
    (m, k - m.max(0) as usize)
}

/// Checks an estimate of `what` at step `k`.
fn finite(x: &Vector6<f64>, what: &'static str, k: usize) -> Result<(), BaselineError> {
    match x.iter().all(|v| v.is_finite()) {
        true => Ok(()),
        false => Err(BaselineError::NotFinite { what, step: k }),
    }
}

#[cfg(test)]
mod tests;
