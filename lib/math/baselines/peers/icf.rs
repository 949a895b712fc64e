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

use nalgebra::Vector6;

use super::{consensus_rounds, finite, start, InfoPair, PeerInputs, PeerNet};
use crate::math::baselines::BaselineError;

/// Scalars in one ICF message: `v` (6) and the symmetric `V` (21).
pub const SCALARS_PER_MESSAGE: usize = 27;

/// Every sensor's ICF over one trial (`rounds` = `L >= 1`); returns `xhat[k][i]`, `k = 0..=steps`.
pub fn run_icf(net: &PeerNet, inp: &PeerInputs, rounds: usize) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
    let n = net.n();
    let tr = &inp.transport;
    let N: Vec<f64> = net.component_sizes().iter().map(|&c| c as f64).collect();
    let err = |k| BaselineError::Singular { what: "ICF", step: k };
    let J0 = InfoPair::of_estimate(&inp.xhat_0, &inp.P0).ok_or(err(0))?;
    let initial: Vec<InfoPair> = (0..n).map(|i| J0.scaled(1.0 / N[i])).collect();
    let (mut hist, mut prior, mut out) = start(net, inp, initial, rounds);
    for k in 1..=inp.steps() {
        let mut own = Vec::with_capacity(n);
        for (i, (x, P)) in prior.iter().enumerate() {
            let mut p = InfoPair::of_estimate(x, P).ok_or(err(k))?.scaled(1.0 / N[i]);
            p.add_scaled(1.0, &InfoPair { q: inp.u[k - 1][i], Om: inp.U[i] });
            own.push(p);
        }
        let bring = |m: &InfoPair, d: usize, from: usize| tr.info_pair(&m.q, &m.Om, N[from], d);
        let add = |acc: &mut InfoPair, w: f64, m: &InfoPair| acc.add_scaled(w, m);
        let fin = consensus_rounds(net, k, own, &mut hist, &InfoPair::zero(), bring, add).ok_or(err(k))?;
        let mut xs = Vec::with_capacity(n);
        for (i, V) in fin.iter().enumerate() {
            // xhat^+ = V^-1 v, (J^+)^-1 = (N V)^-1
            let (x, Vinv) = V.estimate().ok_or(err(k))?;
            let P = Vinv / N[i];
            finite(&x, "ICF", k)?;
            prior[i] = tr.predict(&x, &P);
            xs.push(x);
        }
        out.push(xs);
    }
    Ok(out)
}
