//! The information-weighted consensus filter (ICF) of Kamal, Farrell and Roy-Chowdhury,
//! *Information Weighted Consensus Filters and Their Application in Distributed Camera
//! Networks*, IEEE Transactions on Automatic Control 58(12), 2013 (Algorithm 1), in the paper's
//! letters: at every time step sensor `i`, with prior `xhat_i^-` and prior information `J_i^-`,
//!
//! ```text
//! V_i[0] = J_i^- / N + U_i,            v_i[0] = J_i^- xhat_i^- / N + u_i
//! V_i[l] = sum_j pi_ij V_j[l-1],       v_i[l] = sum_j pi_ij v_j[l-1]        (l = 1..L, j in {i} u N_i)
//! xhat_i^+ = V_i[L]^-1 v_i[L],         J_i^+ = N V_i[L]
//! J_i^- <- (F (J_i^+)^-1 F^T + G Q G^T)^-1,   xhat_i^- <- F xhat_i^+
//! ```
//!
//! with `U_i = H_i^T R_i^-1 H_i`, `u_i = H_i^T R_i^-1 y_i`. The paper's averaging step is
//! `V_i + eps sum_j (V_j - V_i)`; here the averaging weights `pi_ij` are the scenario's
//! consensus weights `W` (doubly stochastic, Metropolis by default), of which the paper's is the
//! case `pi_ij = eps`. The prior is divided by `N` because after consensus every sensor holds the
//! average of the proposals: `N` times the average is the centralised information when the
//! priors agree.
//!
//! Delays ([`super`]): the round-`l` message of `j` is `(v_j[l-1], V_j[l-1])` stamped with its
//! step; `V` is `1/N` of an information, so it is brought over `d` steps as the estimate
//! `V^-1 v` with covariance `(N V)^-1`: `V <- (F^d V^-1 F^dT + N Q_d)^-1`, `v <- V F^d V_old^-1 v`.
//! Messages: one per link and round, each `v` (6 numbers) and the symmetric `V` (21).

use nalgebra::{Matrix6, Vector6};

use super::node::{run_nodes, PeerStep};
use super::{finite, InfoPair, PeerInputs, PeerLink, PeerNet, Transport};
use crate::math::baselines::BaselineError;

/// Scalars in one ICF message: `v` (6) and the symmetric `V` (21).
pub const SCALARS_PER_MESSAGE: usize = 27;

/// One sensor's ICF: its prior, its `N`, and its iterate `(v_i[l], V_i[l])` of the step.
#[derive(Debug, Clone)]
pub struct IcfNode {
    links: Vec<PeerLink>,
    w_self: f64,
    /// `N` of this sensor and of each link's sender.
    N: f64,
    N_from: Vec<f64>,
    U: Matrix6<f64>,
    initial: InfoPair,
    prior: (Vector6<f64>, Matrix6<f64>),
    cur: InfoPair,
}

fn err(k: usize) -> BaselineError {
    BaselineError::Singular { what: "ICF", step: k }
}

impl IcfNode {
    /// Every sensor of `net`, at step 0.
    pub fn network(net: &PeerNet, inp: &PeerInputs) -> Result<Vec<IcfNode>, BaselineError> {
        let N: Vec<f64> = net.component_sizes().iter().map(|&c| c as f64).collect();
        let J0 = InfoPair::of_estimate(&inp.xhat_0, &inp.P0).ok_or(err(0))?;
        Ok((0..net.n())
            .map(|i| IcfNode {
                links: net.links[i].clone(),
                w_self: net.w_self[i],
                N: N[i],
                N_from: net.links[i].iter().map(|l| N[l.from]).collect(),
                U: inp.U[i],
                initial: J0.scaled(1.0 / N[i]),
                prior: inp.transport.predict(&inp.xhat_0, &inp.P0),
                cur: InfoPair::zero(),
            })
            .collect())
    }
}

impl PeerStep for IcfNode {
    type Msg = InfoPair;
    const WIRE_LEN: usize = 42;

    fn encode(m: &InfoPair, out: &mut [f64]) {
        m.encode(out);
    }

    fn decode(v: &[f64]) -> InfoPair {
        InfoPair::decode(v)
    }

    fn initial(&self) -> InfoPair {
        self.initial
    }

    fn links(&self) -> &[PeerLink] {
        &self.links
    }

    fn open(&mut self, _: &Transport, k: usize, u: &Vector6<f64>) -> Result<(), BaselineError> {
        let (x, P) = &self.prior;
        let mut p = InfoPair::of_estimate(x, P).ok_or(err(k))?.scaled(1.0 / self.N);
        p.add_scaled(1.0, &InfoPair { q: *u, Om: self.U });
        self.cur = p;
        Ok(())
    }

    fn message(&self) -> InfoPair {
        self.cur
    }

    fn round(&mut self, tr: &Transport, k: usize, incoming: &[(&InfoPair, usize)]) -> Result<(), BaselineError> {
        let mut acc = InfoPair::zero();
        acc.add_scaled(self.w_self, &self.cur);
        for ((m, d), (link, N)) in incoming.iter().zip(self.links.iter().zip(&self.N_from)) {
            acc.add_scaled(link.w, &tr.info_pair(&m.q, &m.Om, *N, *d).ok_or(err(k))?);
        }
        self.cur = acc;
        Ok(())
    }

    fn close(&mut self, tr: &Transport, k: usize) -> Result<Vector6<f64>, BaselineError> {
        // xhat^+ = V^-1 v, (J^+)^-1 = (N V)^-1
        let (x, Vinv) = self.cur.estimate().ok_or(err(k))?;
        let P = Vinv / self.N;
        finite(&x, "ICF", k)?;
        self.prior = tr.predict(&x, &P);
        Ok(x)
    }
}

/// Every sensor's ICF over one trial (`rounds` = `L >= 1`); returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_icf(net: &PeerNet, inp: &PeerInputs, rounds: usize) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    run_nodes(net, inp, &mut IcfNode::network(net, inp)?, rounds)
}
