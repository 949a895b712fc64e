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
pub mod clean;
pub mod compare;
pub mod fdi_summary;
pub mod launch;
pub mod links;
#[cfg(feature = "plot")]
pub mod paper;
pub mod simulate;
pub mod smoke;

pub use crate::run::gains::{resolve_gains, LmiInfo, OptimalInfo, ResolveError, TunedInfo};
pub use crate::run::progress::Ui;
pub use crate::run::simulation::ci95;
pub use analyze::{analyze_scenario, design, design_matrix_weights, info_limit_mse, predicted_mse_scalable, replay};
pub use compare::{compare, CompareMethod, CompareReport};
pub use fdi_summary::{FaultSummary, FdiSummary};
pub use simulate::{simulate, simulate_with, simulate_with_trial0, LinksSummary, SimulationRun, SimulationSummary};

/// A command failed. [`CommandError::exit_code`] is 2 for bad input, 1 otherwise.
#[derive(Debug, Error)]
pub enum CommandError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Gain(#[from] GainError),
    #[error(transparent)]
    Filter(#[from] FilterError),
    /// A filter's estimate became non-finite: `gains` names the gains that ran and their radius.
    #[error("{source}: the filter diverged with {gains}")]
    Diverged { source: FilterError, gains: String },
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

impl From<ResolveError> for CommandError {
    fn from(e: ResolveError) -> Self {
        match e {
            ResolveError::Scenario(e) => CommandError::Scenario(e),
            ResolveError::Gain(e) => CommandError::Gain(e),
            ResolveError::Analysis(e) => CommandError::Analysis(e),
        }
    }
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
            CommandError::Gain(g) => g.exit_code(),
            CommandError::Output(o) => o.exit_code(),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::IoError;

    fn io_err() -> IoError {
        IoError::new("x", std::io::Error::new(std::io::ErrorKind::NotFound, "gone"))
    }

    /// Every variant of [`CommandError`] and [`ResolveError`] and its exit code; a deployment
    /// error keeps the deployment's code, through `anyhow` context too ([`exit_code_of`]).
    #[test]
    fn every_command_error_has_its_exit_code() {
        let design = || GainError::Design("diverged".into());
        let file = || GainError::File { path: "g.json".into(), msg: "bad".into() };
        #[allow(unused_mut)] // without the plot feature nothing is added below
        let mut cases: Vec<(CommandError, i32)> = vec![
            (CommandError::Scenario(ScenarioError::Read(io_err())), 2),
            (CommandError::Gain(file()), 2),
            (CommandError::Gain(GainError::Shape { path: "g".into(), n: 2, msg: "m".into() }), 2),
            (CommandError::Gain(GainError::LmiUnavailable), 2),
            (CommandError::Gain(GainError::Weights { path: "g".into(), field: "f".into(), msg: "m".into() }), 1),
            (CommandError::Gain(design()), 1),
            (CommandError::Filter(FilterError::UnknownNeighbor { sensor: 0, from: 3 }), 1),
            (
                CommandError::Diverged {
                    source: FilterError::NotFinite { sensor: 1, step: 9, what: "estimate" },
                    gains: "g".into(),
                },
                1,
            ),
            (CommandError::Analysis(AnalysisError::Shape("s".into())), 1),
            (CommandError::Output(OutputError::Parse { path: "m.csv".into(), line: 2, msg: "m".into() }), 2),
            (CommandError::Output(OutputError::Held { path: "out".into(), holder: "pid 1".into() }), 2),
            (CommandError::Output(OutputError::NotADirectory { path: "out".into() }), 2),
            (CommandError::Output(OutputError::Io(io_err())), 1),
            (CommandError::Fdi(FdiError::Singular { sensor: 1 }), 1),
            (CommandError::Baseline(BaselineError::RiccatiNotConverged(10)), 1),
            (CommandError::Input("bad".into()), 2),
            (CommandError::Failed("failed".into()), 1),
            (CommandError::Exit { code: 130, msg: "stopped".into() }, 130),
            (
                CommandError::from(IpcError::Different { prefix: "p".into(), files: "f".into() }),
                crate::deploy::EXIT_DIFFERENT,
            ),
            (CommandError::from(IpcError::Late { prefix: "p".into(), status: "s".into() }), crate::deploy::EXIT_LATE),
            (CommandError::from(IpcError::Timeout { role: "r".into(), secs: 1.0, what: "w".into() }), 124),
            (CommandError::from(IpcError::LauncherGone { role: "r".into(), pid: 1 }), 125),
            (CommandError::from(IpcError::Terminated { role: "r".into(), signal: "SIGINT".into() }), 130),
            (CommandError::from(IpcError::Gain(design())), 1),
            (CommandError::from(IpcError::Gain(file())), 2),
            (CommandError::from(ResolveError::Scenario(ScenarioError::Read(io_err()))), 2),
            (CommandError::from(ResolveError::Gain(file())), 2),
            (CommandError::from(ResolveError::Gain(design())), 1),
            (CommandError::from(ResolveError::Analysis(AnalysisError::Shape("s".into()))), 1),
        ];
        #[cfg(feature = "plot")]
        cases.push((CommandError::Plot(PlotError::Draw("d".into())), 2));
        for (e, code) in cases {
            assert_eq!(e.exit_code(), code, "{e:?}");
            let msg = e.to_string();
            let wrapped = anyhow::Error::new(e).context("context");
            assert_eq!(exit_code_of(wrapped.as_ref()), code, "{msg}");
        }
        // a resolution error has the same code however it surfaces
        for r in [
            ResolveError::Gain(file()),
            ResolveError::Gain(design()),
            ResolveError::Scenario(ScenarioError::Read(io_err())),
        ] {
            let code = r.exit_code();
            assert_eq!(IpcError::Resolve(r).exit_code(), code);
        }
        // the in-process run of a launch's comparison fails with its own code and message
        let v = CommandError::Input("bad scenario".into());
        let e = CommandError::from(IpcError::Verify { code: v.exit_code(), source: Box::new(v) });
        assert_eq!((e.exit_code(), e.to_string().as_str()), (2, "bad scenario"));
        assert_eq!(exit_code_of(&std::io::Error::other("not ours")), 1);
    }
}
