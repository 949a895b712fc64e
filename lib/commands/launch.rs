//! `delaytrack launch`: the deployment of [`crate::deploy::launch`] with what lives above it, the
//! in-process run its files are compared with ([`verifier`], which wraps
//! [`simulate_with`](super::simulate_with)).

use std::sync::Arc;

use crate::deploy::launch::{LaunchArgs, LaunchOptions, ObserverHook, Verifier};
use crate::deploy::IpcError;
use crate::math::baselines::peers::PeerRun;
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

/// The in-process run of a `--peer` launch's comparison: trial 0 of the same peer with the same
/// rounds ([`super::simulate::simulate_peer`]).
pub fn peer_verifier(run: PeerRun) -> Verifier {
    Verifier(Arc::new(move |sc, gains, dir| {
        super::simulate::simulate_peer(sc, &gains, run, dir)
            .map_err(|e| IpcError::Verify { code: e.exit_code(), source: Box::new(e) })
    }))
}

/// The launch `delaytrack launch` runs for `args`: compared with the in-process run unless
/// `--no-verify`, with `observer` beside the children (`--watch`).
pub fn options(args: LaunchArgs, quiet: bool, observer: Option<ObserverHook>) -> LaunchOptions {
    let verify = match args.peer.run() {
        _ if args.no_verify => None,
        Some(run) => Some(peer_verifier(run)),
        None => Some(verifier()),
    };
    LaunchOptions { verify, observer, ..LaunchOptions::new(args, quiet) }
}
