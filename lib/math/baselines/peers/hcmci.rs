//! Hybrid consensus on measurements and consensus on information (HCMCI) of Battistelli, Chisci,
//! Mugnai, Farina and Graziano, *Consensus-Based Linear and Nonlinear Filtering*, IEEE
//! Transactions on Automatic Control 60(5), 2015, in the paper's letters: at every time `t`
//! sensor `i`, with prior information pair `(q_i(t|t-1), Omega_i(t|t-1))`,
//!
//! ```text
//! dq_i(0) = H_i^T R_i^-1 y_i(t),        dOmega_i(0) = H_i^T R_i^-1 H_i
//! q_i(0)  = q_i(t|t-1),                 Omega_i(0)  = Omega_i(t|t-1)
//! for l = 0..L-1, over j in {i} u N_i:
//!   dq_i(l+1) = sum_j pi_ij dq_j(l),    dOmega_i(l+1) = sum_j pi_ij dOmega_j(l)    (consensus on measurements)
//!   q_i(l+1)  = sum_j pi_ij q_j(l),     Omega_i(l+1)  = sum_j pi_ij Omega_j(l)     (consensus on information)
//! q_i(t|t) = q_i(L) + omega_i dq_i(L),  Omega_i(t|t) = Omega_i(L) + omega_i dOmega_i(L)
//! Omega_i(t+1|t) = (F Omega_i(t|t)^-1 F^T + Q)^-1,   q_i(t+1|t) = Omega_i(t+1|t) F Omega_i(t|t)^-1 q_i(t|t)
//! ```
//!
//! with `omega_i = N` (the choice for which `L -> infinity` gives the centralised KF; `N` the
//! size of `i`'s connected part, [`super`]) and `pi_ij` the scenario's consensus weights `W`.
//!
//! Delays ([`super`]): the round-`l` message of `j` is its four iterates after round `l - 1`,
//! stamped with their step; the information pair `(q, Omega)` is brought over `d` steps by the
//! Kalman prediction, the measurement pair `(dq, dOmega)` by `F^-d`. Messages: one per link and
//! round, each two 6-vectors and two symmetric 6 x 6 matrices (54 numbers).

use nalgebra::{Matrix6, Vector6};

use super::node::{run_nodes, PeerStep};
use super::{finite, InfoPair, PeerInputs, PeerLink, PeerNet, Transport};
use crate::math::baselines::BaselineError;

/// Scalars in one HCMCI message: `q`, `dq` (6 each) and the symmetric `Omega`, `dOmega` (21 each).
pub const SCALARS_PER_MESSAGE: usize = 54;

/// One sensor's HCMCI iterate: the information pair and the measurement pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Iterate {
    pub info: InfoPair,
    pub meas: InfoPair,
}

/// One sensor's HCMCI: its prior, `omega_i` and its iterate of the step.
#[derive(Debug, Clone)]
pub struct HcmciNode {
    links: Vec<PeerLink>,
    w_self: f64,
    omega: f64,
    U: Matrix6<f64>,
    initial: Iterate,
    prior: (Vector6<f64>, Matrix6<f64>),
    cur: Iterate,
}

fn err(k: usize) -> BaselineError {
    BaselineError::Singular { what: "HCMCI", step: k }
}

impl HcmciNode {
    /// Every sensor of `net`, at step 0.
    pub fn network(net: &PeerNet, inp: &PeerInputs) -> Result<Vec<HcmciNode>, BaselineError> {
        let omega: Vec<f64> = net.component_sizes().iter().map(|&c| c as f64).collect();
        let info0 = InfoPair::of_estimate(&inp.xhat_0, &inp.P0).ok_or(err(0))?;
        let initial = Iterate { info: info0, meas: InfoPair::zero() };
        Ok((0..net.n())
            .map(|i| HcmciNode {
                links: net.links[i].clone(),
                w_self: net.w_self[i],
                omega: omega[i],
                U: inp.U[i],
                initial,
                prior: inp.transport.predict(&inp.xhat_0, &inp.P0),
                cur: initial,
            })
            .collect())
    }
}

impl PeerStep for HcmciNode {
    type Msg = Iterate;
    const WIRE_LEN: usize = 84;

    fn encode(m: &Iterate, out: &mut [f64]) {
        m.info.encode(&mut out[..42]);
        m.meas.encode(&mut out[42..84]);
    }

    fn decode(v: &[f64]) -> Iterate {
        Iterate { info: InfoPair::decode(&v[..42]), meas: InfoPair::decode(&v[42..84]) }
    }

    fn initial(&self) -> Iterate {
        self.initial
    }

    fn links(&self) -> &[PeerLink] {
        &self.links
    }

    fn open(&mut self, _: &Transport, k: usize, u: &Vector6<f64>) -> Result<(), BaselineError> {
        let (x, P) = &self.prior;
        let info = InfoPair::of_estimate(x, P).ok_or(err(k))?;
        self.cur = Iterate { info, meas: InfoPair { q: *u, Om: self.U } };
        Ok(())
    }

    fn message(&self) -> Iterate {
        self.cur
    }

    fn round(&mut self, tr: &Transport, k: usize, incoming: &[(&Iterate, usize)]) -> Result<(), BaselineError> {
        let mut acc = Iterate { info: InfoPair::zero(), meas: InfoPair::zero() };
        acc.info.add_scaled(self.w_self, &self.cur.info);
        acc.meas.add_scaled(self.w_self, &self.cur.meas);
        for ((m, d), link) in incoming.iter().zip(&self.links) {
            let info = tr.info_pair(&m.info.q, &m.info.Om, 1.0, *d).ok_or(err(k))?;
            let meas = tr.measurement(&m.meas.q, &m.meas.Om, *d);
            acc.info.add_scaled(link.w, &info);
            acc.meas.add_scaled(link.w, &meas);
        }
        self.cur = acc;
        Ok(())
    }

    fn close(&mut self, tr: &Transport, k: usize) -> Result<Vector6<f64>, BaselineError> {
        let mut post = self.cur.info;
        post.add_scaled(self.omega, &self.cur.meas);
        let (x, P) = post.estimate().ok_or(err(k))?;
        finite(&x, "HCMCI", k)?;
        self.prior = tr.predict(&x, &P);
        Ok(x)
    }
}

/// Every sensor's HCMCI over one trial (`rounds` = `L >= 1`); returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_hcmci(net: &PeerNet, inp: &PeerInputs, rounds: usize) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    run_nodes(net, inp, &mut HcmciNode::network(net, inp)?, rounds)
}
