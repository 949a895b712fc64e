//! The limits of a scenario and the one error every part of a scenario reports: shared by
//! [`crate::run::scenario`], [`crate::run::fault`] and [`crate::run::link_model`], so the faults
//! and the link models need not import the scenario that holds them.

use thiserror::Error;

use crate::math::gain::GainError;
use crate::math::network::NetworkError;

/// Anything wrong with a scenario. Every message names the field.
#[derive(Debug, Error)]
pub enum ScenarioError {
    #[error("cannot read scenario {0}")]
    Read(#[source] crate::error::IoError),
    #[error("scenario {path}: {msg}")]
    Parse { path: String, msg: String },
    #[error("scenario field `{field}`: {msg}")]
    Field { field: String, msg: String },
    #[error("scenario: {0}")]
    Network(#[from] NetworkError),
    /// A network rule broken by the named field (`topology`, `weights.matrix`, `delays.links`, ...).
    #[error("scenario field `{field}`: {source}")]
    NetworkField {
        field: String,
        #[source]
        source: NetworkError,
    },
    #[error("scenario gains: {0}")]
    Gains(#[from] GainError),
    /// A command-line flag's value is refused; `flag` names it with its value (`--steps 0`).
    #[error("{flag}: {msg}")]
    Flag { flag: String, msg: String },
}

/// A [`ScenarioError::Field`] naming the field `f`.
pub(crate) fn field(f: &str, msg: impl Into<String>) -> ScenarioError {
    ScenarioError::Field { field: f.to_string(), msg: msg.into() }
}

/// Most sensors a scenario may have (`sensors.count`, `sensors.positions`). The resolved scenario
/// holds several `N x N` matrices (`W`, the delays), so this keeps a scenario within a few
/// hundred MB; 1000 sensors and more stay legal.
pub const MAX_SENSORS: usize = 4096;
/// Most steps of a run (`steps`, `--steps`). `simulate` keeps one trial's truth and
/// measurements in memory, about 300 bytes per step for the paper's 6 sensors.
pub const MAX_STEPS: u64 = 100_000_000;
/// Most Monte Carlo trials (`trials`, `--trials`).
pub const MAX_TRIALS: u64 = 1_000_000;
/// Largest delay bound `taubar` in steps (`delays.taubar`, `delays.value`, `--delays`).
pub const MAX_TAUBAR: usize = 10_000;
/// Largest magnitude of any real number of a scenario (positions, velocities, `T`, noise
/// levels, `alpha`, `steps_per_unit`): squares of positions (eq. 5) stay far from overflow.
pub const MAX_ABS: f64 = 1e9;
