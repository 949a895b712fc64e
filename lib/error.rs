//! The one shape of "I/O at a path failed" that every error enum of the library carries
//! ([`crate::io::output::OutputError::Io`], [`crate::deploy::IpcError::Io`],
//! [`crate::io::plot::PlotError::Io`], [`crate::run::scenario::ScenarioError::Read`]).

use std::path::PathBuf;

use thiserror::Error;

/// Reading, writing or creating `path` failed. The message is `PATH: CAUSE`, as every message
/// of the library names its cause; [`source`](std::error::Error::source) is the `io::Error`.
/// `path` may also name a non-file (`stdout`, `the terminal`, `the current executable`).
#[derive(Debug, Error)]
#[error("{}: {source}", path.display())]
pub struct IoError {
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}

impl IoError {
    /// `source` happened on `path`.
    pub fn new(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        IoError { path: path.into(), source }
    }
}
