//! The deployment: the same [`crate::math::filter::SensorFilter::step`] as the in-process simulator,
//! run in one process per role and connected through iceoryx2 0.10 zero-copy shared memory.
//!
//! Each role is a plain state machine with one method per event (a beacon, an estimate, a link
//! sample, a report, a tick), independent of iceoryx2, plus a short `run_*` loop that wires it to
//! its iceoryx2 ports and waits:
//! - [`supervisor`]: owns the clock and the truth, publishes each step's beacon, collects every
//!   estimate and writes the same files as `simulate` (trial 0);
//! - [`sensor_node`]: one per sensor; waits for its beacon and the neighbour estimates due, steps
//!   its filter, publishes its estimate;
//! - [`link_emulator`]: a delay line per directed link, released by time stamp;
//! - [`live`]: the live Foxglove view of a running launch (feature `foxglove`), an observer, and
//!   [`foxglove_addr`] its flag and address checks;
//! - [`launch`]: starts them all for a scenario, waits, reaps, stops them on a signal or a
//!   failure, cleans up ([`cleanup`]).
//!
//! Payloads are in [`payload`], the service table and the ports in [`services`], waiting and
//! signals in [`lifecycle`]. Waiting is event-driven (a WaitSet over the inboxes); every wait has
//! a timeout.

#[cfg(feature = "zenoh")]
pub mod bridge;
pub mod cleanup;
pub mod config;
pub mod domain;
pub mod external;
pub mod floor;
pub mod foxglove_addr;
pub mod histogram;
pub mod launch;
pub mod lifecycle;
pub mod link_emulator;
pub mod live;
pub mod multihost;
pub mod observer;
pub mod payload;
pub mod peer_node;
pub mod referee;
pub mod row_writer;
pub mod sched;
pub mod sensor_node;
pub mod services;
pub mod summary;
pub mod supervisor;
#[cfg(feature = "zenoh")]
pub mod zenoh_floor;

use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::prelude::*;
use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::error::IoError;
use crate::io::output::OutputError;
use crate::math::filter::FilterError;
use crate::math::gain::{GainError, GainsFile};
use crate::run::gains::ResolveError;
use crate::run::overrides::ScenarioArgs;
use crate::run::scenario::{DelaySpec, Scenario, ScenarioError};

pub use config::load_launch_config;
pub use histogram::{Histogram, Percentiles};
pub use lifecycle::mono_ns;
pub use payload::*;

/// Anything that stops a deployment process. Messages name the process and what it waited for.
#[derive(Debug, Error)]
pub enum IpcError {
    /// An iceoryx2 call failed: `msg` is its error's debug form (the variant iceoryx2 names),
    /// `source` the error itself.
    #[error("{role}: iceoryx2 failed while {what}: {msg}")]
    Iceoryx {
        role: String,
        what: String,
        msg: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("{role}: timed out after {secs} s waiting for {what}")]
    Timeout { role: String, secs: f64, what: String },
    #[error("{role}: stopped by {signal}")]
    Terminated { role: String, signal: String },
    #[error("{role}: the launcher (pid {pid}) is gone; stopping")]
    LauncherGone { role: String, pid: u32 },
    /// The launcher itself was asked to stop (SIGINT, SIGTERM or SIGHUP).
    #[error("{0}")]
    Stopped(String, i32),
    #[error("{role}: {msg}")]
    Protocol { role: String, msg: String },
    #[error("{role}: {source}")]
    Decode {
        role: String,
        #[source]
        source: DecodeError,
    },
    #[error("{role}: {lost} samples lost and {out_of_order} out of order ({detail})")]
    Lost { role: String, lost: u64, out_of_order: u64, detail: String },
    #[error("{0}")]
    Input(String),
    #[error("scenario does not fit the deployment's fixed payloads: {0}")]
    Limits(String),
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("{0}")]
    Child(String),
    /// The run completed but its files differ from the in-process run's.
    #[error("launch {prefix}: the deployment's files differ from the in-process run: {files}")]
    Different { prefix: String, files: String },
    /// A real-time run completed with more late ticks than its budget.
    #[error("launch {prefix}: {status}")]
    Late { prefix: String, status: String },
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Gain(#[from] GainError),
    #[error(transparent)]
    Filter(#[from] FilterError),
    /// A sensor-node's peer of the literature (`--peer`) failed (a singular matrix, a
    /// non-finite estimate).
    #[error("{role}: {source}")]
    Peer {
        role: String,
        #[source]
        source: crate::math::baselines::BaselineError,
    },
    #[error(transparent)]
    Output(#[from] OutputError),
    /// The in-process run of a launch's comparison failed ([`launch::Verifier`]); `code` is
    /// its own exit code.
    #[error("{source}")]
    Verify {
        code: i32,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The launcher could not resolve the scenario's gains.
    #[error(transparent)]
    Resolve(#[from] ResolveError),
}

/// Exit code of a role that timed out (as `timeout(1)`): the launcher then looks for the
/// process that stopped making progress.
pub const EXIT_TIMEOUT: i32 = 124;
/// Exit code of a role whose launcher is gone.
pub const EXIT_LAUNCHER_GONE: i32 = 125;
/// Exit code of a launch whose files differ from the in-process run's.
pub const EXIT_DIFFERENT: i32 = 3;
/// Exit code of a real-time launch with more late ticks than `--max-late-ticks` allows.
pub const EXIT_LATE: i32 = 4;

impl IpcError {
    /// 2 for bad input, 128 + signal for a stop request, [`EXIT_TIMEOUT`], [`EXIT_LAUNCHER_GONE`],
    /// 1 otherwise.
    pub fn exit_code(&self) -> i32 {
        match self {
            IpcError::Scenario(_) | IpcError::Limits(_) | IpcError::Input(_) => 2,
            IpcError::Gain(g) => g.exit_code(),
            IpcError::Output(o) => o.exit_code(),
            IpcError::Resolve(r) => r.exit_code(),
            IpcError::Verify { code, .. } => *code,
            IpcError::Terminated { signal, .. } => 128 + signal_number(signal),
            IpcError::Stopped(_, code) => *code,
            IpcError::Timeout { .. } => EXIT_TIMEOUT,
            IpcError::LauncherGone { .. } => EXIT_LAUNCHER_GONE,
            IpcError::Different { .. } => EXIT_DIFFERENT,
            IpcError::Late { .. } => EXIT_LATE,
            _ => 1,
        }
    }

    /// An iceoryx2 call of `role` failed while `what`: the message is `e`'s debug form, `e`
    /// the source.
    pub(crate) fn iceoryx<E: std::fmt::Debug + Send + Sync + 'static>(role: &str, what: String, e: E) -> IpcError {
        IpcError::Iceoryx { role: role.to_string(), what, msg: format!("{e:?}"), source: Box::new(IceoryxFailure(e)) }
    }

    /// What `what` (`--hosts`, `--deployment`, `bridge`) answers in a build without the
    /// `zenoh` feature (exit code 2).
    pub fn no_zenoh(what: &str) -> IpcError {
        IpcError::Input(format!("{what}: this build has no Zenoh transport (build with --features zenoh)"))
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> IpcError {
        IpcError::Io(IoError::new(path, source))
    }
}

fn signal_number(name: &str) -> i32 {
    match name {
        "SIGHUP" => libc::SIGHUP,
        "SIGINT" => libc::SIGINT,
        _ => libc::SIGTERM,
    }
}

/// Attaches the role and an action to an iceoryx2 result.
pub(crate) trait Ctx<T> {
    fn ctx(self, role: &str, what: &str) -> Result<T, IpcError>;
}

impl<T, E: std::fmt::Debug + Send + Sync + 'static> Ctx<T> for Result<T, E> {
    fn ctx(self, role: &str, what: &str) -> Result<T, IpcError> {
        self.map_err(|e| IpcError::iceoryx(role, what.to_string(), e))
    }
}

/// An iceoryx2 error as the `source` of [`IpcError::Iceoryx`]: iceoryx2's error enums (and the
/// few `String` errors of its builders) are `Debug` but not all `std::error::Error`; this keeps
/// the value itself (downcast to `IceoryxFailure<E>`), shown as its debug form.
pub struct IceoryxFailure<E>(pub E);

impl<E: std::fmt::Debug> std::fmt::Debug for IceoryxFailure<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl<E: std::fmt::Debug> std::fmt::Display for IceoryxFailure<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.0)
    }
}

impl<E: std::fmt::Debug> std::error::Error for IceoryxFailure<E> {}

/// What a role does after an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    /// The supervisor's exit beacon arrived after this role finished: leave the loop.
    Exit,
}

/// Deployment mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// As fast as the machine allows; each step starts when its inputs are there.
    Lockstep,
    /// The supervisor ticks every `--period-ms` of wall-clock time; links release by wall clock.
    Realtime,
}

impl Mode {
    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Lockstep => "lockstep",
            Mode::Realtime => "realtime",
        }
    }
}

/// The command line every role process shares (written by [`launch`]).
#[derive(Debug, Clone, clap::Args)]
pub struct RoleArgs {
    // the scenario and its overrides, as the launcher was given them (no `--trials` or
    // `--gain`: a role runs trial 0 on the launcher's gains)
    #[command(flatten)]
    pub sc: ScenarioArgs,
    /// Gains file (delaytrack::math::gain::GainsFile JSON) resolved once by the launcher.
    #[arg(long, value_name = "FILE")]
    pub gains: PathBuf,
    /// The launch's effective iceoryx2 config (prefix set), written by the launcher.
    #[arg(long, value_name = "FILE")]
    pub iox_config: PathBuf,
    #[arg(long, value_enum, default_value = "lockstep")]
    pub mode: Mode,
    /// Real-time mode: the step period in wall-clock milliseconds.
    #[arg(long, default_value_t = 1.0)]
    pub period_ms: f64,
    /// Every wait gives up after this many seconds.
    #[arg(long, default_value_t = 10.0)]
    pub timeout_s: f64,
    /// Stop when this process (the launcher) is gone.
    #[arg(long, value_name = "PID")]
    pub launcher_pid: Option<u32>,
    /// Real time: the emulator sleeps until this many microseconds before a release is due,
    /// then spins (0: no spin).
    #[arg(long, default_value_t = DEFAULT_SPIN_US)]
    pub spin_us: u64,
    /// Multi-host: the deployment file (with --host, this process's domain).
    #[arg(long, value_name = "FILE", requires = "host")]
    pub deployment: Option<PathBuf>,
    /// Multi-host: the host (domain) of this process in the deployment file.
    #[arg(long, value_name = "NAME", requires = "deployment")]
    pub host: Option<String>,
    /// The sensor-nodes served by external programs (`launch --external-node`): the supervisor
    /// scores their estimates.
    #[arg(long, value_name = "I[,J...]", value_delimiter = ',')]
    pub external_node: Vec<usize>,
    /// The deviation from the reference filter an external node's estimate may have.
    #[arg(long, value_name = "X", default_value_t = DEFAULT_EXTERNAL_TOLERANCE)]
    pub external_tolerance: f64,
    /// The sensor-nodes run a peer of the literature (`launch --peer`).
    #[command(flatten)]
    pub peer: crate::run::overrides::PeerArgs,
}

/// Default of `--external-tolerance`: the largest deviation of an external node's estimate from
/// the reference filter's (per state, absolute) that still passes.
pub const DEFAULT_EXTERNAL_TOLERANCE: f64 = 1e-9;

/// Default spin window of the emulator's real-time release, us.
pub const DEFAULT_SPIN_US: u64 = 100;

impl RoleArgs {
    /// The command-line form of these arguments.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = self.sc.to_args();
        a.extend(["--gains".into(), self.gains.display().to_string()]);
        a.extend(["--iox-config".into(), self.iox_config.display().to_string()]);
        a.extend(["--mode".into(), self.mode.as_str().into()]);
        a.extend(["--period-ms".into(), self.period_ms.to_string()]);
        a.extend(["--timeout-s".into(), self.timeout_s.to_string()]);
        if let Some(p) = self.launcher_pid {
            a.extend(["--launcher-pid".into(), p.to_string()]);
        }
        a.extend(["--spin-us".into(), self.spin_us.to_string()]);
        if let (Some(d), Some(h)) = (&self.deployment, &self.host) {
            a.extend(["--deployment".into(), d.display().to_string(), "--host".into(), h.clone()]);
        }
        if !self.external_node.is_empty() {
            let list: Vec<String> = self.external_node.iter().map(|i| i.to_string()).collect();
            a.extend(["--external-node".into(), list.join(",")]);
            a.extend(["--external-tolerance".into(), self.external_tolerance.to_string()]);
        }
        a.extend(self.peer.to_args());
        a
    }

    /// Called when the role's process is about to exit: if its launcher is gone (SIGKILLed),
    /// the last role removes the launch's shared memory ([`cleanup::after_orphaned_role`]).
    pub fn after_exit(&self, failed: bool) {
        if let Some(p) = self.launcher_pid {
            // SAFETY: getppid cannot fail.
            if failed && unsafe { libc::getppid() } as u32 != p {
                cleanup::after_orphaned_role(&self.iox_config, p);
            }
        }
    }
}

/// The `--delays` argument that hands the launcher's delay override to the roles (`None`: no
/// override). An override with no `--delays` form ([`DelaySpec::to_override`]: an explicit list,
/// a constant with its own bound) is refused rather than left out, which would run the roles on
/// the scenario file's delays.
pub fn delays_arg(d: Option<&DelaySpec>) -> Result<Option<String>, IpcError> {
    match d {
        None => Ok(None),
        Some(d) => d.to_override().map(Some).ok_or_else(|| {
            IpcError::Input(format!(
                "the delay override {d:?} has no --delays form to hand to the roles; put it in the scenario file"
            ))
        }),
    }
}

/// What every role process loads at start.
pub struct RoleContext {
    pub role: String,
    pub sc: Scenario,
    pub K: Vec<Matrix6<f64>>,
    pub gains: GainsFile,
    pub cfg: Config,
    pub mode: Mode,
    pub period_ns: u64,
    pub timeout: Duration,
    pub launcher_pid: Option<u32>,
    pub spin_ns: u64,
    /// Multi-host: this process's domain (`None`: a one-host launch).
    pub domain: Option<domain::Domain>,
    /// The sensor-nodes served by external programs (`--external-node`).
    pub external: Vec<usize>,
    /// The peer of the literature every sensor-node runs (`--peer`), `None`: the consensus filter.
    pub peer: Option<crate::math::baselines::peers::PeerRun>,
}

impl RoleContext {
    pub fn load(role: &str, a: &RoleArgs) -> Result<Self, IpcError> {
        let mut sc = Scenario::load(a.sc.scenario.as_deref(), &a.sc.overrides())?;
        sc.trials = 1;
        check_limits(&sc)?;
        lifecycle::install_stop_handler();
        let text = std::fs::read_to_string(&a.gains).map_err(|e| IpcError::io(&a.gains, e))?;
        // matrix consensus weights, when the gains file carries them, are what the filters run
        let resolved =
            crate::math::gain::ResolvedGains::parse(&text, &a.gains.display().to_string(), &sc.system.graph)?;
        sc.system.matrix_weights = resolved.W;
        let (gains, K) = (resolved.record, resolved.K);
        let cfg = load_launch_config(role, &a.iox_config)?;
        if !(a.timeout_s.is_finite() && a.timeout_s > 0.0) {
            return Err(IpcError::Input(format!("{role}: --timeout-s must be a number > 0, got {}", a.timeout_s)));
        }
        if a.mode == Mode::Realtime && !(a.period_ms.is_finite() && a.period_ms > 0.0) {
            return Err(IpcError::Input(format!("{role}: --period-ms must be a number > 0, got {}", a.period_ms)));
        }
        let domain = match (&a.deployment, &a.host) {
            (Some(f), Some(h)) => Some(domain::DeploymentFile::load(f, sc.n())?.domain(h)?),
            _ => None,
        };
        Ok(RoleContext {
            peer: a.peer.run(),
            external: a.external_node.clone(),
            domain,
            role: role.to_string(),
            sc,
            K,
            gains,
            cfg,
            mode: a.mode,
            period_ns: (a.period_ms * 1e6).round() as u64,
            timeout: Duration::from_secs_f64(a.timeout_s),
            launcher_pid: a.launcher_pid,
            spin_ns: a.spin_us.saturating_mul(1000),
        })
    }

    /// The service `kind` as this process's domain has it ([`ServiceSpec::of`] on one host).
    pub fn spec(&self, kind: services::ServiceKind) -> services::ServiceSpec {
        match &self.domain {
            Some(d) => domain::domain_spec(kind, self.sc.n(), d),
            None => services::ServiceSpec::of(kind, self.sc.n()),
        }
        .with_values(beacon_values(&self.sc))
    }

    /// Every service of this process's domain.
    pub fn specs(&self) -> Vec<services::ServiceSpec> {
        match &self.domain {
            Some(d) => domain::domain_specs(self.sc.n(), beacon_values(&self.sc), d),
            None => services::ServiceSpec::all(self.sc.n(), beacon_values(&self.sc)),
        }
    }

    pub fn node(&self, name: &str) -> Result<Node<ipc::Service>, IpcError> {
        let nn = NodeName::new(name).ctx(&self.role, "naming the node")?;
        NodeBuilder::new().name(&nn).config(&self.cfg).create::<ipc::Service>().ctx(&self.role, "creating the node")
    }

    /// A [`lifecycle::Waiter`] with this role's timeout that also watches the launcher.
    pub fn waiter(&self) -> lifecycle::Waiter {
        let w = lifecycle::Waiter::new(&self.role, self.timeout).with_parent(self.launcher_pid);
        // with an external node the supervisor's timeouts name it: the others wait longer
        match self.external.is_empty() || self.role == "supervisor" {
            true => w,
            false => w.with_grace(self.timeout + Duration::from_secs(1)),
        }
    }

    pub fn protocol(&self, msg: String) -> IpcError {
        IpcError::Protocol { role: self.role.clone(), msg }
    }
}

/// Measurement values of one step over all sensors, `sum_i |N_i|`: the beacon's slice length.
pub fn beacon_values(sc: &Scenario) -> usize {
    (0..sc.n()).map(|i| sc.system.graph.degree(i)).sum()
}

/// Checks that the scenario fits the wire format: the beacon and the monitor are sized from the
/// scenario, but their headers count sensors and values in `u32`.
pub fn check_limits(sc: &Scenario) -> Result<(), IpcError> {
    let values = beacon_values(sc);
    if u32::try_from(values).is_err() {
        return Err(IpcError::Limits(format!("{values} measurement values per step, more than a beacon counts (u32)")));
    }
    Ok(())
}

/// A gap or a reordering in a sequence of stamps or sequence numbers.
pub(crate) fn lost(role: &str, what: &str, got: u64, expected: u64) -> IpcError {
    let (lost, ooo) = if got > expected { (got - expected, 0) } else { (0, 1) };
    IpcError::Lost {
        role: role.to_string(),
        lost,
        out_of_order: ooo,
        detail: format!("{what}: got {got}, expected {expected}"),
    }
}

/// An end-of-run report of one histogram.
pub(crate) fn report(step: u64, sender: u32, kind: ReportKind, h: &Histogram, waiter: (u64, u64)) -> Report {
    let mut hist = [0u64; HIST_BUCKETS];
    h.fill(&mut hist);
    Report {
        step,
        sender,
        kind: kind as u32,
        seq: kind as u64,
        send_time_ns: mono_ns(),
        lost: 0,
        out_of_order: 0,
        recovered: waiter.0,
        interrupted: waiter.1,
        count: h.count,
        max_ns: h.max_ns,
        hist,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every `--delays` form reaches the roles as text that parses back to the same spec, and
    /// an override with no such form is an error naming it, never a silently dropped argument.
    #[test]
    fn delay_overrides_round_trip_to_the_roles_or_are_refused() {
        for text in ["zero", "constant:3", "constant:-1", "uniform:4", "uniform:20:7", "uniform:2:18446744073709551615"]
        {
            let d: DelaySpec = text.parse().unwrap();
            let arg = delays_arg(Some(&d)).unwrap().unwrap();
            let back: DelaySpec = arg.parse().unwrap();
            assert_eq!(format!("{back:?}"), format!("{d:?}"), "{text} -> {arg}");
        }
        assert!(delays_arg(None).unwrap().is_none());
        let own_bound = DelaySpec::Constant { value: 2, taubar: Some(5) };
        let e = delays_arg(Some(&own_bound)).unwrap_err().to_string();
        assert!(e.contains("no --delays form") && e.contains("taubar: Some(5)"), "{e}");
    }

    fn io_err() -> IoError {
        IoError::new("x", std::io::Error::new(std::io::ErrorKind::NotFound, "gone"))
    }

    /// Every variant of [`IpcError`] and its exit code (the gain, output and resolution errors
    /// by their own `exit_code`, shared with the commands).
    #[test]
    fn every_ipc_error_has_its_exit_code() {
        let r = || "launch".to_string();
        let gain_file = || GainError::File { path: "g.json".into(), msg: "bad".into() };
        let held = OutputError::Held { path: "out".into(), holder: "pid 1".into() };
        let iceoryx = IpcError::iceoryx("launch", "opening".into(), "NoSuchService".to_string());
        assert_eq!(iceoryx.to_string(), "launch: iceoryx2 failed while opening: \"NoSuchService\"");
        let src = std::error::Error::source(&iceoryx).expect("the iceoryx2 error is the source");
        assert_eq!(src.downcast_ref::<IceoryxFailure<String>>().map(|f| f.0.as_str()), Some("NoSuchService"));
        let cases: Vec<(IpcError, i32)> = vec![
            (iceoryx, 1),
            (IpcError::Timeout { role: r(), secs: 1.0, what: "a beacon".into() }, EXIT_TIMEOUT),
            (IpcError::Terminated { role: r(), signal: "SIGINT".into() }, 128 + libc::SIGINT),
            (IpcError::Terminated { role: r(), signal: "SIGHUP".into() }, 128 + libc::SIGHUP),
            (IpcError::Terminated { role: r(), signal: "SIGTERM".into() }, 128 + libc::SIGTERM),
            (IpcError::LauncherGone { role: r(), pid: 1 }, EXIT_LAUNCHER_GONE),
            (IpcError::Stopped("stopped by SIGTERM".into(), 128 + libc::SIGTERM), 128 + libc::SIGTERM),
            (IpcError::Protocol { role: r(), msg: "m".into() }, 1),
            (IpcError::Decode { role: r(), source: DecodeError::BeaconKind(9) }, 1),
            (IpcError::Lost { role: r(), lost: 1, out_of_order: 0, detail: "d".into() }, 1),
            (IpcError::Input("bad".into()), 2),
            (IpcError::no_zenoh("--hosts"), 2),
            (IpcError::Limits("too big".into()), 2),
            (IpcError::Io(io_err()), 1),
            (IpcError::Child("died".into()), 1),
            (IpcError::Different { prefix: "p".into(), files: "mse.csv".into() }, EXIT_DIFFERENT),
            (IpcError::Late { prefix: "p".into(), status: "late".into() }, EXIT_LATE),
            (IpcError::Scenario(ScenarioError::Read(io_err())), 2),
            (IpcError::Gain(gain_file()), 2),
            (IpcError::Gain(GainError::Shape { path: "g".into(), n: 3, msg: "m".into() }), 2),
            (IpcError::Gain(GainError::LmiUnavailable), 2),
            (IpcError::Gain(GainError::Design("diverged".into())), 1),
            (IpcError::Filter(FilterError::UnknownNeighbor { sensor: 0, from: 3 }), 1),
            (IpcError::Output(held), 2),
            (IpcError::Output(OutputError::io(Path::new("a.csv"), std::io::Error::other("full"))), 1),
            (IpcError::Resolve(ResolveError::Scenario(ScenarioError::Read(io_err()))), 2),
            (IpcError::Resolve(ResolveError::Gain(gain_file())), 2),
            (IpcError::Resolve(ResolveError::Gain(GainError::Design("d".into()))), 1),
            (IpcError::Resolve(ResolveError::Analysis(crate::math::analysis::AnalysisError::Shape("s".into()))), 1),
            (IpcError::Verify { code: 2, source: Box::new(IpcError::Input("bad".into())) }, 2),
            (IpcError::Verify { code: 1, source: Box::new(IpcError::Child("c".into())) }, 1),
        ];
        for (e, code) in cases {
            assert_eq!(e.exit_code(), code, "{e:?}");
        }
        assert_eq!(
            IpcError::no_zenoh("bridge").to_string(),
            "bridge: this build has no Zenoh transport (build with --features zenoh)"
        );
    }

    /// A role's command line survives `to_args` and parsing again, with every scenario flag
    /// (written by [`ScenarioArgs::to_args`]) set and unset.
    #[test]
    fn role_args_round_trip_through_to_args() {
        use clap::Parser;
        #[derive(Parser)]
        struct P {
            #[command(flatten)]
            role: RoleArgs,
        }
        let parse =
            |a: &[String]| P::try_parse_from(std::iter::once("r".to_string()).chain(a.iter().cloned())).unwrap().role;
        let base = ["--gains", "g.json", "--iox-config", "c.toml"];
        let extra: [&[&str]; 6] = [
            &[],
            &["--steps", "5", "--seed", "3", "--delays", "constant:2", "--fault", "noise:1:2:3"],
            &["--fdi", "on", "--variation", "uniform", "--processing", "hold", "--drop", "0.25"],
            &["--scenario", "/abs/s.toml", "--mode", "realtime", "--period-ms", "0.5", "--timeout-s", "3"],
            &["--launcher-pid", "42", "--spin-us", "0"],
            &["--deployment", "d.toml", "--host", "h1"],
        ];
        for x in extra {
            let args: Vec<String> = base.iter().chain(x).map(|s| s.to_string()).collect();
            let a = parse(&args);
            assert_eq!(format!("{:?}", parse(&a.to_args())), format!("{a:?}"), "{args:?}");
        }
    }

    /// The launcher hands the gains to the children as a JSON gains file: the bit-identity of
    /// the deployment needs every f64 to survive the round trip exactly.
    #[test]
    fn gains_survive_the_json_round_trip_bit_for_bit() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let K: Vec<Matrix6<f64>> = (0..2000)
            .map(|_| Matrix6::from_fn(|_, _| rng.random_range(-1.0..1.0) * 10f64.powi(rng.random_range(-12..4))))
            .collect();
        let f = GainsFile::new("tuned", Default::default(), &[], &K);
        let text = serde_json::to_string_pretty(&f).unwrap();
        let (_, back) = GainsFile::parse(&text, "mem", K.len()).unwrap();
        for (a, b) in K.iter().zip(&back) {
            for (x, y) in a.iter().zip(b.iter()) {
                assert_eq!(x.to_bits(), y.to_bits(), "{x:?} read back as {y:?}");
            }
        }
    }
}
