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

use nalgebra::Vector6;

use super::{consensus_rounds, finite, start, InfoPair, PeerInputs, PeerNet};
use crate::math::baselines::BaselineError;

/// Scalars in one HCMCI message: `q`, `dq` (6 each) and the symmetric `Omega`, `dOmega` (21 each).
pub const SCALARS_PER_MESSAGE: usize = 54;

/// One sensor's HCMCI iterate: the information pair and the measurement pair.
#[derive(Debug, Clone, Copy)]
struct Iterate {
    info: InfoPair,
    meas: InfoPair,
}

/// Every sensor's HCMCI over one trial (`rounds` = `L >= 1`); returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_hcmci(net: &PeerNet, inp: &PeerInputs, rounds: usize) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    let n = net.n();
    let tr = &inp.transport;
    let omega: Vec<f64> = net.component_sizes().iter().map(|&c| c as f64).collect();
    let err = |k| BaselineError::Singular { what: "HCMCI", step: k };
    let info0 = InfoPair::of_estimate(&inp.xhat_0, &inp.P0).ok_or(err(0))?;
    let initial = vec![Iterate { info: info0, meas: InfoPair::zero() }; n];
    let (mut hist, mut prior, mut out) = start(net, inp, initial, rounds);
    let zero = Iterate { info: InfoPair::zero(), meas: InfoPair::zero() };
    for k in 1..=inp.steps() {
        let mut own = Vec::with_capacity(n);
        for (i, (x, P)) in prior.iter().enumerate() {
            let info = InfoPair::of_estimate(x, P).ok_or(err(k))?;
            own.push(Iterate { info, meas: InfoPair { q: inp.u[k - 1][i], Om: inp.U[i] } });
        }
        let bring = |m: &Iterate, d: usize, _from: usize| {
            Some(Iterate {
                info: tr.info_pair(&m.info.q, &m.info.Om, 1.0, d)?,
                meas: tr.measurement(&m.meas.q, &m.meas.Om, d),
            })
        };
        let add = |acc: &mut Iterate, w: f64, m: &Iterate| {
            acc.info.add_scaled(w, &m.info);
            acc.meas.add_scaled(w, &m.meas);
        };
        let fin = consensus_rounds(net, k, own, &mut hist, &zero, bring, add).ok_or(err(k))?;
        let mut xs = Vec::with_capacity(n);
        for (i, it) in fin.iter().enumerate() {
            let mut post = it.info;
            post.add_scaled(omega[i], &it.meas);
            let (x, P) = post.estimate().ok_or(err(k))?;
            finite(&x, "HCMCI", k)?;
            prior[i] = tr.predict(&x, &P);
            xs.push(x);
        }
        out.push(xs);
    }
    Ok(out)
}
