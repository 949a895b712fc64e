//! The live view in Foxglove (`launch --foxglove [ADDR]`, `watch --foxglove [ADDR]`): an
//! observer of a running launch ([`super::observer`]) whose monitor samples become the channels
//! of a recording ([`crate::io::record`]), served over the Foxglove WebSocket protocol by the
//! SDK's server (feature `foxglove`; it brings tokio and tokio-tungstenite, no TLS).
//!
//! Like every observer it reads the lossy monitor service, so it never slows or changes the run;
//! a viewer slower than the run sees only some steps (a recording, `--record`, has all of them).
//! The network is drawn from the launch's `scenario.json` when its output folder is known.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use nalgebra::Vector6;

use super::foxglove_addr::{no_foxglove, parse_addr};
use super::observer::{Observer, Target};
use super::payload::{MonitorKind, MonitorSample, FDI_CLEAR, FDI_ISOLATED, MONITOR_REALTIME};
use super::IpcError;
use crate::io::record::{step_time_ns, wall_clock_ns, FdiState, Frame, Network, Recorder};

/// How a live view ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LiveEnd {
    /// The run's `End` sample came.
    Ended,
    /// The launcher is gone without an `End` sample.
    LaunchGone,
    /// Asked to stop (the launch's children all ended, or a signal).
    Stopped,
}

/// What a live view served.
#[derive(Debug, Clone, Copy)]
pub struct LiveReport {
    pub end: LiveEnd,
    /// Monitor samples received and served (steps).
    pub served: u64,
}

/// The network of the launch writing `out` (its `scenario.json`) and its sampling period;
/// none when it cannot be read (the view then shows the target and the estimates only).
fn network_of(out: Option<&Path>) -> (Network, Option<f64>) {
    let empty = Network { positions: Vec::new(), links: Vec::new(), covariances: Vec::new() };
    match out.map(|o| Network::from_scenario_json(&o.join("scenario.json"))) {
        Some(Ok((n, T))) => (n, Some(T)),
        Some(Err(e)) => {
            tracing::warn!("live view: {e}; no network drawn");
            (empty, None)
        }
        None => (empty, None),
    }
}

/// Serves `target` on `addr` until its run ends, its launcher is gone, `stop` turns true, or no
/// sample comes for `idle`; prints where it serves on stderr.
pub fn serve(target: Target, addr: &str, stop: &AtomicBool, idle: Duration) -> Result<LiveReport, IpcError> {
    let (host, port) = parse_addr(addr)?;
    if !cfg!(feature = "foxglove") {
        return Err(no_foxglove());
    }
    let name = format!("foxglove-{}", std::process::id());
    let observer = Observer::attach(target, &name)?;
    let (network, T) = network_of(observer.target.out.as_deref());
    let rec = Recorder::new(network)?;
    let title = format!("delaytrack {}", observer.target.prefix);
    let (server, port) =
        start_server(&rec, &host, port, title).map_err(|e| IpcError::Input(format!("--foxglove {addr}: {e}")))?;
    eprintln!("foxglove         ws://{host}:{port} (open Foxglove, connect to it)");
    let r = pump(&observer, &rec, T, stop, idle);
    stop_server(server);
    r
}

#[cfg(feature = "foxglove")]
type Server = foxglove::WebSocketServerHandle;
#[cfg(not(feature = "foxglove"))]
type Server = ();

/// The SDK's WebSocket server on `host:port` for the channels of `rec`, and its port.
#[cfg(feature = "foxglove")]
fn start_server(rec: &Recorder, host: &str, port: u16, title: String) -> Result<(Server, u16), IpcError> {
    let server = foxglove::WebSocketServer::new()
        .name(title)
        .bind(host, port)
        .context(rec.context())
        .start_blocking()
        .map_err(|e| IpcError::Input(format!("cannot serve: {e}")))?;
    let port = server.port();
    Ok((server, port))
}

#[cfg(not(feature = "foxglove"))]
fn start_server(_: &Recorder, _: &str, _: u16, _: String) -> Result<(Server, u16), IpcError> {
    Err(no_foxglove())
}

#[cfg(feature = "foxglove")]
fn stop_server(s: Server) {
    s.stop().wait_blocking();
}

#[cfg(not(feature = "foxglove"))]
fn stop_server(_: Server) {}

/// Monitor samples in, frames out, until the run ends.
fn pump(
    observer: &Observer,
    rec: &Recorder,
    T: Option<f64>,
    stop: &AtomicBool,
    idle: Duration,
) -> Result<LiveReport, IpcError> {
    let mut served = 0;
    let mut last = Instant::now();
    loop {
        if stop.load(Ordering::SeqCst) || super::lifecycle::stop_signal().is_some() {
            return Ok(LiveReport { end: LiveEnd::Stopped, served });
        }
        let samples = observer.next(Duration::from_millis(100))?;
        if samples.is_empty() {
            if !observer.target.alive() {
                return Ok(LiveReport { end: LiveEnd::LaunchGone, served });
            }
            if last.elapsed() > idle {
                return Err(IpcError::Input(format!(
                    "live view: no monitor sample of launch {} for {:.0} s",
                    observer.target.prefix,
                    idle.as_secs_f64()
                )));
            }
            continue;
        }
        last = Instant::now();
        for s in &samples {
            if MonitorKind::try_from(s.head.kind) == Ok(MonitorKind::End) {
                return Ok(LiveReport { end: LiveEnd::Ended, served });
            }
            if let Err(e) = rec.record(&frame_data(s, T).frame()) {
                tracing::warn!("live view: {e}");
            }
            served += 1;
        }
    }
}

/// A monitor sample as the data of a [`Frame`].
struct FrameData {
    step: u64,
    time_ns: u64,
    truth: Vector6<f64>,
    xhat: Vec<Vector6<f64>>,
    fdi: Vec<FdiState>,
    mse: f64,
}

impl FrameData {
    fn frame(&self) -> Frame<'_> {
        Frame {
            step: self.step,
            time_ns: self.time_ns,
            truth: &self.truth,
            xhat: &self.xhat,
            fdi: &self.fdi,
            mse: self.mse,
        }
    }
}

/// The frame of sample `s`: log time the step time (lock-step, `T` known) or the real clock.
fn frame_data(s: &MonitorSample, T: Option<f64>) -> FrameData {
    let m = &s.head;
    let n = (m.n_sensors as usize).min(s.sensors.len());
    let time_ns = match T {
        Some(T) if m.mode != MONITOR_REALTIME => step_time_ns(m.step, T),
        _ => wall_clock_ns(),
    };
    let fdi = s.sensors[..n]
        .iter()
        .map(|e| match e.fdi {
            FDI_ISOLATED => FdiState::Isolated,
            FDI_CLEAR => FdiState::Clear,
            _ => FdiState::Off,
        })
        .collect();
    FrameData {
        step: m.step,
        time_ns,
        truth: Vector6::from_column_slice(&m.truth),
        xhat: s.sensors[..n].iter().map(|e| Vector6::from_column_slice(&e.xhat)).collect(),
        fdi,
        mse: m.mse,
    }
}
