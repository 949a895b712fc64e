//! The work behind each `delaytrack` subcommand, as library functions that tests call, one
//! module a command: [`simulate`](mod@simulate) (with its FDI summary in [`fdi_summary`]),
//! [`analyze`](mod@analyze) (also `design` and `filter`), [`compare`](mod@compare), and the gain
//! resolution they share in [`gains`]. `bins/delaytrack.rs` parses arguments, calls these and
//! prints the text [`crate::ui`] renders of their reports; [`CommandError::exit_code`] is the one
//! place errors become exit codes (reached through [`exit_code_of`]).

use std::path::Path;

use thiserror::Error;

use crate::deploy::IpcError;
use crate::io::output::OutputError;
#[cfg(feature = "plot")]
use crate::io::plot::PlotError;
use crate::math::analysis::AnalysisError;
use crate::math::baselines::BaselineError;
use crate::math::fdi::FdiError;
use crate::math::filter::FilterError;
use crate::math::gain::GainError;
use crate::run::scenario::{Overrides, Scenario, ScenarioError};

pub mod analyze;
pub mod bench;
pub mod compare;
pub mod fdi_summary;
pub mod gains;
pub mod links;
#[cfg(feature = "plot")]
pub mod paper;
pub mod simulate;
pub mod smoke;

pub use crate::run::progress::Ui;
pub use crate::run::simulation::ci95;
pub use analyze::{analyze_scenario, design, design_matrix_weights, info_limit_mse, predicted_mse_scalable, replay};
pub use compare::{compare, CompareMethod, CompareReport};
pub use fdi_summary::{FaultSummary, FdiSummary};
pub use gains::{resolve_gains, LmiInfo, OptimalInfo, TunedInfo};
pub use simulate::{simulate, simulate_with, LinksSummary, SimulationRun, SimulationSummary};

/// A command failed. [`CommandError::exit_code`] is 2 for bad input, 1 otherwise.
#[derive(Debug, Error)]
pub enum CommandError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Gain(#[from] GainError),
    #[error(transparent)]
    Filter(#[from] FilterError),
    #[error(transparent)]
    Analysis(#[from] AnalysisError),
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error(transparent)]
    Fdi(#[from] FdiError),
    #[error(transparent)]
    Baseline(#[from] BaselineError),
    /// `plot` could not read its folder or draw a figure (bad input: exit code 2).
    #[cfg(feature = "plot")]
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error("{0}")]
    Input(String),
    #[error("{0}")]
    Failed(String),
    /// The deployment failed; its exit code is the deployment's ([`IpcError::exit_code`]: 2 for
    /// bad input, 128 + signal, timeouts).
    #[error(transparent)]
    Deployment(Box<IpcError>),
    /// A failure that carries its own exit code (`watch` stopped by a signal: 128 + signal).
    #[error("{msg}")]
    Exit { code: i32, msg: String },
}

impl From<IpcError> for CommandError {
    fn from(e: IpcError) -> Self {
        CommandError::Deployment(Box::new(e))
    }
}

impl CommandError {
    /// The exit code of every command (the one place errors become exit codes): 2 for bad input
    /// (scenario, gains file, recorded data), 1 for failures at run time, the deployment's own
    /// codes for the deployment.
    pub fn exit_code(&self) -> i32 {
        match self {
            CommandError::Scenario(_) | CommandError::Input(_) => 2,
            #[cfg(feature = "plot")]
            CommandError::Plot(_) => 2,
            CommandError::Gain(GainError::File { .. } | GainError::Shape { .. } | GainError::LmiUnavailable) => 2,
            CommandError::Output(
                OutputError::Parse { .. } | OutputError::Held { .. } | OutputError::NotADirectory { .. },
            ) => 2,
            CommandError::Deployment(e) => e.exit_code(),
            CommandError::Exit { code, .. } => *code,
            _ => 1,
        }
    }
}

/// The exit code of an error however it was wrapped (`anyhow` context in `bins/delaytrack.rs`):
/// the first [`CommandError`] or [`IpcError`] of its source chain decides
/// ([`CommandError::exit_code`], [`IpcError::exit_code`]); 1 for any other error.
pub fn exit_code_of(e: &(dyn std::error::Error + 'static)) -> i32 {
    let mut cur = Some(e);
    while let Some(c) = cur {
        if let Some(c) = c.downcast_ref::<CommandError>() {
            return c.exit_code();
        }
        if let Some(i) = c.downcast_ref::<IpcError>() {
            return i.exit_code();
        }
        cur = c.source();
    }
    1
}

/// What `paper` and `plot` say in a build without the `plot` feature.
pub fn no_plot() -> CommandError {
    CommandError::Input("this build has no figures (build with --features plot)".into())
}

/// Loads a scenario with overrides; a thin wrapper for the CLI.
pub fn load(path: Option<&Path>, ov: &Overrides) -> Result<Scenario, CommandError> {
    Ok(Scenario::load(path, ov)?)
}
