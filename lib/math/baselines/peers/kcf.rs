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

use super::{due, finite, sym_inverse, History, PeerInputs, PeerNet};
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
#[derive(Debug, Clone, Copy)]
struct Message {
    u: Vector6<f64>,
    U: Matrix6<f64>,
    xbar: Vector6<f64>,
}

/// Every node's KCF over one trial with consensus gain `eps`; returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_kcf(net: &PeerNet, inp: &PeerInputs, eps: f64) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    let n = net.n();
    let tr = &inp.transport;
    let err = |k| BaselineError::Singular { what: "KCF", step: k };
    let initial = vec![Message { u: Vector6::zeros(), U: Matrix6::zeros(), xbar: inp.xhat_0 }; n];
    let mut hist = History::new(initial, net.max_latency());
    let mut prior: Vec<_> = (0..n).map(|_| tr.predict(&inp.xhat_0, &inp.P0)).collect();
    let mut out = Vec::with_capacity(inp.steps() + 1);
    out.push(vec![inp.xhat_0; n]);
    for k in 1..=inp.steps() {
        // every message of step k first: a latency-0 link reads it in the same step
        for (i, (xbar, _)) in prior.iter().enumerate() {
            hist.set(k, i, Message { u: inp.u[k - 1][i], U: inp.U[i], xbar: *xbar });
        }
        let mut xs = Vec::with_capacity(n);
        let mut next = Vec::with_capacity(n);
        for (i, (xbar, P)) in prior.iter().enumerate() {
            let (mut y, mut S) = (inp.u[k - 1][i], inp.U[i]);
            let mut cons = Vector6::zeros();
            for link in &net.links[i] {
                let (m, d) = due(k, link);
                let msg = &hist.at(m)[link.from];
                let meas = tr.measurement(&msg.u, &msg.U, d);
                y += meas.q;
                S += meas.Om;
                cons += tr.estimate(&msg.xbar, d) - xbar;
            }
            let M = sym_inverse(&(sym_inverse(P).ok_or(err(k))? + S)).ok_or(err(k))?;
            let gamma = eps / (1.0 + M.norm());
            let x = xbar + M * (y - S * xbar) + M * cons * gamma;
            finite(&x, "KCF", k)?;
            next.push(tr.predict(&x, &M));
            xs.push(x);
        }
        prior = next;
        out.push(xs);
    }
    Ok(out)
}
