//! `delaytrack launch`: the deployment of [`crate::deploy::launch`] with what lives above it, the
//! in-process run its files are compared with ([`verifier`], which wraps
//! [`simulate_with`](super::simulate_with)).

use std::sync::Arc;

use crate::deploy::launch::{LaunchArgs, LaunchOptions, ObserverHook, Verifier};
use crate::deploy::IpcError;
use crate::run::progress::Ui;

/// The in-process run of a launch's comparison: `simulate` of trial 0 with the launch's gains,
/// quietly, into the folder the launcher gives it. A failure keeps its message and exit code
/// ([`IpcError::Verify`]).
pub fn verifier() -> Verifier {
    Verifier(Arc::new(|sc, gains, dir| {
        super::simulate_with(sc, gains, dir, Ui { quiet: true })
            .map(|_| ())
            .map_err(|e| IpcError::Verify { code: e.exit_code(), source: Box::new(e) })
    }))
}

/// The launch `delaytrack launch` runs for `args`: compared with the in-process run unless
/// `--no-verify`, with `observer` beside the children (`--watch`).
pub fn options(args: LaunchArgs, quiet: bool, observer: Option<ObserverHook>) -> LaunchOptions {
    let verify = (!args.no_verify).then(verifier);
    LaunchOptions { verify, observer, ..LaunchOptions::new(args, quiet) }
}
