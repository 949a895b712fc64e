//! `--foxglove [ADDR]` of `launch` and `watch`: the flag, its address and the checks a launch
//! makes before it starts any process (the view itself is [`super::live`]).

use super::IpcError;

/// `--foxglove [ADDR]` (on `launch` and `watch`).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct FoxgloveArgs {
    /// Serve the run live over the Foxglove WebSocket protocol on ADDR (default
    /// 127.0.0.1:8765): open Foxglove, connect to ws://ADDR and import
    /// docs/foxglove-layout.json (needs the `foxglove` feature). An observer: it never slows or
    /// changes the run.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_ADDR)]
    pub foxglove: Option<String>,
}

/// Where `--foxglove` serves when no address is given.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";

/// `--foxglove ADDR` can be served here: the build has the feature, the address parses and
/// its port is free right now (a clear error before a launch starts).
pub fn check_addr(addr: &str) -> Result<(), IpcError> {
    let (host, port) = parse_addr(addr)?;
    if !cfg!(feature = "foxglove") {
        return Err(no_foxglove());
    }
    std::net::TcpListener::bind((host.as_str(), port))
        .map(drop)
        .map_err(|e| IpcError::Input(format!("--foxglove {addr}: cannot listen there: {e}")))
}

/// `HOST:PORT` of `--foxglove`.
pub fn parse_addr(addr: &str) -> Result<(String, u16), IpcError> {
    let bad =
        |why: &str| IpcError::Input(format!("--foxglove {addr}: {why} (expected HOST:PORT, e.g. 127.0.0.1:8765)"));
    let (host, port) = addr.rsplit_once(':').ok_or_else(|| bad("no port"))?;
    let port = port.parse::<u16>().map_err(|_| bad("the port is not a number 0-65535"))?;
    if host.is_empty() {
        return Err(bad("no host"));
    }
    Ok((host.trim_start_matches('[').trim_end_matches(']').to_string(), port))
}

/// The error of `--foxglove` in a build without the feature.
pub fn no_foxglove() -> IpcError {
    IpcError::Input(
        "--foxglove: this build has no live Foxglove view; build with `cargo build --release --features foxglove`"
            .into(),
    )
}
