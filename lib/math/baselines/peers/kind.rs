//! Which peer runs: the literature's filters by name ([`PeerKind`]) and with their consensus
//! rounds a step ([`PeerRun`]), the one dispatch from a name to [`super::kcf`], [`super::icf`]
//! or [`super::hcmci`].

use nalgebra::Vector6;

use super::hcmci::HcmciNode;
use super::icf::IcfNode;
use super::kcf::{default_epsilon, KcfNode};
use super::node::PeerStep;
use super::{PeerInputs, PeerNet};
use crate::math::baselines::BaselineError;

/// The consensus rounds a step without `--peer-rounds`: one exchange per link and step, as the
/// consensus filter.
pub const DEFAULT_ROUNDS: usize = 1;

/// The peers of the literature.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PeerKind {
    /// The Kalman-consensus filter (Olfati-Saber 2009), [`super::kcf`].
    Kcf,
    /// The information-weighted consensus filter (Kamal et al. 2013), [`super::icf`].
    Icf,
    /// Hybrid consensus on measurements and information (Battistelli et al. 2015), [`super::hcmci`].
    Hcmci,
}

impl PeerKind {
    pub const ALL: [PeerKind; 3] = [PeerKind::Kcf, PeerKind::Icf, PeerKind::Hcmci];

    /// The name on the command line and in `compare.json`.
    pub fn as_str(self) -> &'static str {
        match self {
            PeerKind::Kcf => "kcf",
            PeerKind::Icf => "icf",
            PeerKind::Hcmci => "hcmci",
        }
    }

    /// Scalars of the paper's message (symmetric matrices counted once).
    pub fn scalars_per_message(self) -> usize {
        match self {
            PeerKind::Kcf => super::kcf::SCALARS_PER_MESSAGE,
            PeerKind::Icf => super::icf::SCALARS_PER_MESSAGE,
            PeerKind::Hcmci => super::hcmci::SCALARS_PER_MESSAGE,
        }
    }

    /// Numbers of one round's message on the wire (every matrix in full, [`PeerStep::WIRE_LEN`]).
    pub fn wire_len(self) -> usize {
        match self {
            PeerKind::Kcf => KcfNode::WIRE_LEN,
            PeerKind::Icf => IcfNode::WIRE_LEN,
            PeerKind::Hcmci => HcmciNode::WIRE_LEN,
        }
    }

    /// Consensus rounds a step with `rounds` asked for: KCF has one.
    pub fn rounds(self, rounds: usize) -> usize {
        match self {
            PeerKind::Kcf => 1,
            _ => rounds,
        }
    }
}

impl std::fmt::Display for PeerKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for PeerKind {
    type Err = String;
    /// A peer by its name ([`PeerKind::as_str`]); the error lists the names.
    fn from_str(s: &str) -> Result<Self, String> {
        PeerKind::ALL.into_iter().find(|k| k.as_str() == s).ok_or_else(|| {
            let names: Vec<&str> = PeerKind::ALL.iter().map(|k| k.as_str()).collect();
            format!("unknown peer `{s}` (the literature's distributed filters: {})", names.join(", "))
        })
    }
}

/// A peer and its consensus rounds a step (`L >= 1`; KCF: 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PeerRun {
    pub kind: PeerKind,
    pub rounds: usize,
}

impl PeerRun {
    /// `kind` with `rounds` rounds asked for (KCF runs 1).
    pub fn new(kind: PeerKind, rounds: usize) -> Self {
        PeerRun { kind, rounds: kind.rounds(rounds) }
    }

    /// Messages per step on `net`: one per link and round.
    pub fn messages_per_step(&self, net: &PeerNet) -> usize {
        net.messages_per_step(self.rounds)
    }

    /// Every sensor of `net` over the trial of `inp` (KCF with [`default_epsilon`]).
    pub fn run(&self, net: &PeerNet, inp: &PeerInputs) -> Result<Vec<Vec<Vector6<f64>>>, BaselineError> {
        match self.kind {
            PeerKind::Kcf => super::kcf::run_kcf(net, inp, default_epsilon(net)),
            PeerKind::Icf => super::icf::run_icf(net, inp, self.rounds),
            PeerKind::Hcmci => super::hcmci::run_hcmci(net, inp, self.rounds),
        }
    }
}
