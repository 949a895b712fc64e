//! The Kalman-consensus filter (KCF) of Olfati-Saber, *Kalman-Consensus Filter: Optimality,
//! Stability, and Performance*, IEEE CDC 2009 (Algorithm 1), in the paper's letters: node `i`
//! with prior `xbar_i`, `P_i` computes `u_i = H_i^T R_i^-1 z_i`, `U_i = H_i^T R_i^-1 H_i`, sends
//! `m_i = (u_i, U_i, xbar_i)` to its neighbours and, with `J_i = N_i u {i}`,
//!
//! ```text
//! y_i = sum_{j in J_i} u_j,   S_i = sum_{j in J_i} U_j
//! M_i = (P_i^-1 + S_i)^-1
//! xhat_i = xbar_i + M_i (y_i - S_i xbar_i) + gamma M_i sum_{j in N_i} (xbar_j - xbar_i),   gamma = eps / (1 + ||M_i||)
//! P_i <- F M_i F^T + G Q G^T,   xbar_i <- F xhat_i
//! ```
//!
//! (`||.||` the Frobenius norm). Delays ([`super`]): the message of `j` stamped `m` reaches `i`
//! `d` steps later and is brought to the step: `xbar_j` by `F^d`, `(u_j, U_j)` by `F^-d` (a
//! measurement of `x_m` as one of `x_k`). One message per link and step, `u_j` (6), the
//! symmetric `U_j` (21) and `xbar_j` (6): 33 numbers (`U_j` is constant in this model, so it
//! could be sent once; the count follows the paper's message).
//!
//! With `eps = 0` KCF is the Kalman filter of the measurements of `J_i` (the paper's
//! "distributed Kalman filter with embedded consensus" reduced to its micro-KF); without links it
//! is the local Kalman filter.

use nalgebra::{Matrix6, Vector6};

use super::node::{run_nodes, PeerStep};
use super::{finite, sym_inverse, PeerInputs, PeerLink, PeerNet, Transport};
use crate::math::baselines::BaselineError;

/// Scalars in one KCF message: `u` (6), the symmetric `U` (21), `xbar` (6).
pub const SCALARS_PER_MESSAGE: usize = 33;

/// The default consensus gain `eps = 1 / (1 + max degree)`: with `gamma M_i <= eps I` in the
/// directions `M_i` dominates, the consensus term moves at most the Metropolis weight of each
/// neighbour.
pub fn default_epsilon(net: &PeerNet) -> f64 {
    1.0 / (1.0 + net.links.iter().map(Vec::len).max().unwrap_or(0) as f64)
}

/// The message of a node: `(u, U, xbar)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Message {
    pub u: Vector6<f64>,
    pub U: Matrix6<f64>,
    pub xbar: Vector6<f64>,
}

/// One node's KCF: its prior `(xbar_i, P_i)`, its step's message and posterior.
#[derive(Debug, Clone)]
pub struct KcfNode {
    links: Vec<PeerLink>,
    eps: f64,
    U: Matrix6<f64>,
    xhat_0: Vector6<f64>,
    prior: (Vector6<f64>, Matrix6<f64>),
    cur: Message,
    post: Option<(Vector6<f64>, Matrix6<f64>)>,
}

impl KcfNode {
    /// Every node of `net` with consensus gain `eps`, at step 0.
    pub fn network(net: &PeerNet, inp: &PeerInputs, eps: f64) -> Vec<KcfNode> {
        (0..net.n())
            .map(|i| {
                let prior = inp.transport.predict(&inp.xhat_0, &inp.P0);
                let cur = Message { u: Vector6::zeros(), U: Matrix6::zeros(), xbar: inp.xhat_0 };
                KcfNode { links: net.links[i].clone(), eps, U: inp.U[i], xhat_0: inp.xhat_0, prior, cur, post: None }
            })
            .collect()
    }
}

fn err(k: usize) -> BaselineError {
    BaselineError::Singular { what: "KCF", step: k }
}

impl PeerStep for KcfNode {
    type Msg = Message;
    const WIRE_LEN: usize = 48;

    fn encode(m: &Message, out: &mut [f64]) {
        out[..6].copy_from_slice(m.u.as_slice());
        out[6..42].copy_from_slice(m.U.as_slice());
        out[42..48].copy_from_slice(m.xbar.as_slice());
    }

    fn decode(v: &[f64]) -> Message {
        Message {
            u: Vector6::from_column_slice(&v[..6]),
            U: Matrix6::from_column_slice(&v[6..42]),
            xbar: Vector6::from_column_slice(&v[42..48]),
        }
    }

    fn initial(&self) -> Message {
        Message { u: Vector6::zeros(), U: Matrix6::zeros(), xbar: self.xhat_0 }
    }

    fn links(&self) -> &[PeerLink] {
        &self.links
    }

    fn open(&mut self, _: &Transport, _: usize, u: &Vector6<f64>) -> Result<(), BaselineError> {
        self.cur = Message { u: *u, U: self.U, xbar: self.prior.0 };
        self.post = None;
        Ok(())
    }

    fn message(&self) -> Message {
        self.cur
    }

    fn round(&mut self, tr: &Transport, k: usize, incoming: &[(&Message, usize)]) -> Result<(), BaselineError> {
        let (xbar, P) = &self.prior;
        let (mut y, mut S) = (self.cur.u, self.cur.U);
        let mut cons = Vector6::zeros();
        for (msg, d) in incoming {
            let meas = tr.measurement(&msg.u, &msg.U, *d);
            y += meas.q;
            S += meas.Om;
            cons += tr.estimate(&msg.xbar, *d) - xbar;
        }
        let M = sym_inverse(&(sym_inverse(P).ok_or(err(k))? + S)).ok_or(err(k))?;
        let gamma = self.eps / (1.0 + M.norm());
        let x = xbar + M * (y - S * xbar) + M * cons * gamma;
        finite(&x, "KCF", k)?;
        self.post = Some((x, M));
        Ok(())
    }

    fn close(&mut self, tr: &Transport, k: usize) -> Result<Vector6<f64>, BaselineError> {
        let (x, M) = self.post.take().ok_or(err(k))?;
        self.prior = tr.predict(&x, &M);
        Ok(x)
    }
}

/// Every node's KCF over one trial with consensus gain `eps`; returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_kcf(net: &PeerNet, inp: &PeerInputs, eps: f64) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    run_nodes(net, inp, &mut KcfNode::network(net, inp, eps), 1)
}
