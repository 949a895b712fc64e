//! One sensor's peer filter as a step function, shared by the in-process run ([`run_nodes`],
//! what `compare` and the launch's comparison run) and the deployment's sensor-node
//! (`lib/deploy/peer_node.rs`): a step `k` of sensor `i` is
//!
//! ```text
//! open(k, u_i(k))                        the round-0 iterate from the prior and the measurement
//! for l = 0..L-1:
//!     send message()                     the round-l message (the iterate after round l - 1)
//!     round(k, incoming)                 the round-l messages of the links, each brought over its d steps
//! xhat_i(k) = close(k)                   the posterior; the prior of step k + 1
//! ```
//!
//! The in-process run does every sensor's round `l` before any sensor's round `l + 1` (a link
//! of latency 0, [`super::Timing::Instant`], reads the round's messages of the same step);
//! with the project's timing ([`super::Timing::Delayed`], latency `1 + tau >= 1`) every message a
//! step uses is from an earlier step, so a sensor-node runs its `L` rounds alone and sends the
//! step's `L` messages together, and the bits are the same.

use nalgebra::Vector6;

use super::{due, History, PeerInputs, PeerLink, PeerNet, Transport};
use crate::math::baselines::BaselineError;

/// One sensor's peer filter, step by step ([module docs](self)).
pub trait PeerStep: Clone + Send {
    /// One round's message.
    type Msg: Clone + Send + Sync;
    /// Numbers of a message on the wire ([`PeerStep::encode`]): every matrix in full, so
    /// that the receiver gets the sender's bits.
    const WIRE_LEN: usize;
    /// Writes `m` into `out[..WIRE_LEN]`, exact `f64`s.
    fn encode(m: &Self::Msg, out: &mut [f64]);
    /// The message [`PeerStep::encode`] wrote into `v[..WIRE_LEN]`.
    fn decode(v: &[f64]) -> Self::Msg;
    /// This sensor's message of a stamp `<= 0` (its initial pair; it never travels).
    fn initial(&self) -> Self::Msg;
    /// The sensor's incoming links, in the order of `round`'s `incoming`.
    fn links(&self) -> &[PeerLink];
    /// Starts step `k` with the measurement information `u = H_i^T R_i^-1 y_i(k)`.
    fn open(&mut self, tr: &Transport, k: usize, u: &Vector6<f64>) -> Result<(), BaselineError>;
    /// The current round's message.
    fn message(&self) -> Self::Msg;
    /// One round with each link's message of this round and the steps `d` it is brought over.
    fn round(&mut self, tr: &Transport, k: usize, incoming: &[(&Self::Msg, usize)]) -> Result<(), BaselineError>;
    /// Ends step `k`: the posterior estimate `xhat_i(k)`.
    fn close(&mut self, tr: &Transport, k: usize) -> Result<Vector6<f64>, BaselineError>;
}

/// Every node of `nodes` (node `i` is sensor `i` of `net`) over the trial of `inp`, `rounds`
/// rounds a step; returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_nodes<P: PeerStep>(
    net: &PeerNet,
    inp: &PeerInputs,
    nodes: &mut [P],
    rounds: usize,
) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    let tr = &inp.transport;
    let initial: Vec<P::Msg> = nodes.iter().map(P::initial).collect();
    let mut hist: Vec<History<P::Msg>> =
        (0..rounds.max(1)).map(|_| History::new(initial.clone(), net.max_latency())).collect();
    let mut out = Vec::with_capacity(inp.steps() + 1);
    out.push(vec![inp.xhat_0; net.n()]);
    for k in 1..=inp.steps() {
        for (i, nd) in nodes.iter_mut().enumerate() {
            nd.open(tr, k, &inp.u[k - 1][i])?;
        }
        for h in hist.iter_mut() {
            // every message of the round first: a latency-0 link reads it in the same step
            for (i, nd) in nodes.iter().enumerate() {
                h.set(k, i, nd.message());
            }
            for (i, nd) in nodes.iter_mut().enumerate() {
                let incoming: Vec<(&P::Msg, usize)> = net.links[i]
                    .iter()
                    .map(|l| {
                        let (m, d) = due(k, l);
                        (&h.at(m)[l.from], d)
                    })
                    .collect();
                nd.round(tr, k, &incoming)?;
            }
        }
        out.push(nodes.iter_mut().map(|nd| nd.close(tr, k)).collect::<Result<_, _>>()?);
    }
    Ok(out)
}
