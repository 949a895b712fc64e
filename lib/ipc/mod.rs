//! The deployment: the same [`crate::filter::SensorFilter::step`] as the in-process simulator,
//! run in one process per role and connected through iceoryx2 0.10 zero-copy shared memory.
//!
//! - [`supervisor`]: owns the clock and the truth, publishes each step's beacon, collects every
//!   estimate and writes the same files as `simulate` (trial 0);
//! - [`sensor_node`]: one per sensor; waits for its beacon and the neighbour estimates due, steps
//!   its filter, publishes its estimate;
//! - [`link_emulator`]: a delay line per directed link, released by time stamp;
//! - [`launch`]: starts them all for a scenario, waits, reaps, cleans up.
//!
//! Payloads are in [`payload`], service names in [`services`]. Waiting is event-driven (a
//! WaitSet over the listeners paired with each service); every wait has a timeout.
#![allow(non_snake_case)]

pub mod launch;
pub mod link_emulator;
pub mod payload;
pub mod sensor_node;
pub mod services;
pub mod supervisor;

use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use nalgebra::Matrix6;
use serde::Serialize;
use thiserror::Error;

use crate::commands::CommandError;
use crate::filter::FilterError;
use crate::gain::{GainError, GainsFile};
use crate::output::OutputError;
use crate::scenario::{Overrides, Scenario, ScenarioError};

pub use payload::*;

/// Anything that stops a deployment process. Messages name the process and what it waited for.
#[derive(Debug, Error)]
pub enum IpcError {
    #[error("{role}: iceoryx2 failed while {what}: {msg}")]
    Iceoryx { role: String, what: String, msg: String },
    #[error("{role}: timed out after {secs} s waiting for {what}")]
    Timeout { role: String, secs: f64, what: String },
    #[error("{role}: stopped by a termination request (SIGTERM/SIGINT)")]
    Terminated { role: String },
    #[error("{role}: {msg}")]
    Protocol { role: String, msg: String },
    #[error("{role}: {lost} samples lost and {out_of_order} out of order ({detail})")]
    Lost { role: String, lost: u64, out_of_order: u64, detail: String },
    #[error("{0}")]
    Input(String),
    #[error("scenario does not fit the deployment's fixed payloads: {0}")]
    Limits(String),
    #[error("{path}: {msg}")]
    Io { path: String, msg: String },
    #[error("{0}")]
    Child(String),
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Gain(#[from] GainError),
    #[error(transparent)]
    Filter(#[from] FilterError),
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error(transparent)]
    Command(#[from] CommandError),
}

impl IpcError {
    /// 2 for bad input, 3 for a termination request, 1 otherwise.
    pub fn exit_code(&self) -> i32 {
        match self {
            IpcError::Scenario(_) | IpcError::Gain(_) | IpcError::Limits(_) | IpcError::Input(_) => 2,
            IpcError::Command(c) => c.exit_code(),
            IpcError::Terminated { .. } => 3,
            _ => 1,
        }
    }
}

/// Attaches the role and an action to an iceoryx2 result.
pub(crate) trait Ctx<T> {
    fn ctx(self, role: &str, what: &str) -> Result<T, IpcError>;
}

impl<T, E: std::fmt::Debug> Ctx<T> for Result<T, E> {
    fn ctx(self, role: &str, what: &str) -> Result<T, IpcError> {
        self.map_err(|e| IpcError::Iceoryx { role: role.to_string(), what: what.to_string(), msg: format!("{e:?}") })
    }
}

/// `CLOCK_MONOTONIC` in ns: system-wide on Linux, so comparable across processes.
pub fn mono_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime only writes the timespec we pass.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Deployment mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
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
    /// Scenario TOML file (default: the built-in paper scenario).
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Number of time steps (overrides the scenario).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Seed of the truth and measurement noise (overrides the scenario).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override every link's delay: constant:D, zero, uniform:TAUBAR[:SEED].
    #[arg(long, value_name = "SPEC")]
    pub delays: Option<String>,
    /// Inject a fault: KIND:SENSOR:START[:END]:MAGNITUDE (bias, stuck, noise); repeatable.
    #[arg(long = "fault", value_name = "SPEC")]
    pub faults: Vec<String>,
    /// Local fault detection and isolation: on or off (overrides the scenario).
    #[arg(long, value_name = "on|off")]
    pub fdi: Option<String>,
    /// Gains file (delaytrack::gain::GainsFile JSON) resolved once by the launcher.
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
}

impl RoleArgs {
    /// The command-line form of these arguments.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = Vec::new();
        if let Some(s) = &self.scenario {
            a.extend(["--scenario".into(), s.display().to_string()]);
        }
        if let Some(s) = self.steps {
            a.extend(["--steps".into(), s.to_string()]);
        }
        if let Some(s) = self.seed {
            a.extend(["--seed".into(), s.to_string()]);
        }
        if let Some(d) = &self.delays {
            a.extend(["--delays".into(), d.clone()]);
        }
        for f in &self.faults {
            a.extend(["--fault".into(), f.clone()]);
        }
        if let Some(f) = &self.fdi {
            a.extend(["--fdi".into(), f.clone()]);
        }
        a.extend(["--gains".into(), self.gains.display().to_string()]);
        a.extend(["--iox-config".into(), self.iox_config.display().to_string()]);
        a.extend(["--mode".into(), self.mode.as_str().into()]);
        a.extend(["--period-ms".into(), self.period_ms.to_string()]);
        a.extend(["--timeout-s".into(), self.timeout_s.to_string()]);
        a
    }

    pub fn overrides(&self) -> Overrides {
        Overrides {
            steps: self.steps,
            trials: None,
            seed: self.seed,
            delays: self.delays.clone(),
            gain: None,
            faults: self.faults.clone(),
            fdi: self.fdi.clone(),
        }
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
}

impl RoleContext {
    pub fn load(role: &str, a: &RoleArgs) -> Result<Self, IpcError> {
        let mut sc = Scenario::load(a.scenario.as_deref(), &a.overrides())?;
        sc.trials = 1;
        check_limits(&sc)?;
        let text = std::fs::read_to_string(&a.gains)
            .map_err(|e| IpcError::Io { path: a.gains.display().to_string(), msg: e.to_string() })?;
        let (gains, K) = GainsFile::parse(&text, &a.gains.display().to_string(), sc.n())?;
        let cfg = load_launch_config(role, &a.iox_config)?;
        if !(a.timeout_s.is_finite() && a.timeout_s > 0.0) {
            return Err(IpcError::Input(format!("{role}: --timeout-s must be a number > 0, got {}", a.timeout_s)));
        }
        if a.mode == Mode::Realtime && !(a.period_ms.is_finite() && a.period_ms > 0.0) {
            return Err(IpcError::Input(format!("{role}: --period-ms must be a number > 0, got {}", a.period_ms)));
        }
        Ok(RoleContext {
            role: role.to_string(),
            sc,
            K,
            gains,
            cfg,
            mode: a.mode,
            period_ns: (a.period_ms * 1e6).round() as u64,
            timeout: Duration::from_secs_f64(a.timeout_s),
        })
    }

    pub fn node(&self, name: &str) -> Result<Node<ipc::Service>, IpcError> {
        let nn = NodeName::new(name).ctx(&self.role, "naming the node")?;
        NodeBuilder::new().name(&nn).config(&self.cfg).create::<ipc::Service>().ctx(&self.role, "creating the node")
    }

    pub fn timeout_err(&self, what: String) -> IpcError {
        IpcError::Timeout { role: self.role.clone(), secs: self.timeout.as_secs_f64(), what }
    }

    pub fn protocol(&self, msg: String) -> IpcError {
        IpcError::Protocol { role: self.role.clone(), msg }
    }
}

/// Checks that the scenario fits the fixed payloads.
pub fn check_limits(sc: &Scenario) -> Result<(), IpcError> {
    let n = sc.n();
    if n > MAX_SENSORS {
        return Err(IpcError::Limits(format!("{n} sensors, the deployment supports at most {MAX_SENSORS}")));
    }
    let values: usize = (0..n).map(|i| sc.graph.degree(i)).sum();
    if values > MAX_VALUES {
        return Err(IpcError::Limits(format!(
            "{values} measurement values per step, the beacon holds at most {MAX_VALUES}"
        )));
    }
    Ok(())
}

/// Loads the launch's effective config file and makes it the process-wide iceoryx2 config too
/// (internal fall-backs such as dead-node clean-up then use the same prefix).
pub fn load_launch_config(role: &str, path: &Path) -> Result<Config, IpcError> {
    let fp = FilePath::new(path.display().to_string().as_bytes())
        .ctx(role, &format!("naming the config file {}", path.display()))?;
    let g = Config::setup_global_config_from_file(&fp)
        .ctx(role, &format!("loading the iceoryx2 config {}", path.display()))?;
    Ok(g.clone())
}

/// Outcome of one wait on a WaitSet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Woke {
    Events,
    Timeout,
}

/// Waits once for any attachment; a termination request becomes [`IpcError::Terminated`].
pub(crate) fn wait_once(role: &str, ws: &WaitSet<ipc::Service>, timeout: Duration) -> Result<Woke, IpcError> {
    let mut fired = false;
    let r = ws
        .wait_and_process_once_with_timeout(
            |_| {
                fired = true;
                CallbackProgression::Continue
            },
            timeout,
        )
        .ctx(role, "waiting on the WaitSet")?;
    match r {
        WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt => {
            Err(IpcError::Terminated { role: role.to_string() })
        }
        _ => Ok(if fired { Woke::Events } else { Woke::Timeout }),
    }
}

/// Longest single sleep of a [`Waiter`]: after it the role re-checks its subscribers even without
/// a notification, so that a wake-up lost under load costs at most this much instead of a
/// timeout. Such recoveries are counted and logged.
pub(crate) const POLL_SLICE: Duration = Duration::from_millis(50);

/// Event-driven waiting with an overall timeout, in slices of [`POLL_SLICE`].
#[derive(Debug)]
pub(crate) struct Waiter {
    timeout: Duration,
    idle_since: std::time::Instant,
    after_slice: bool,
    /// Data found after a slice ran out without a notification.
    pub recovered: u64,
}

impl Waiter {
    pub(crate) fn new(timeout: Duration) -> Self {
        Waiter { timeout, idle_since: std::time::Instant::now(), after_slice: false, recovered: 0 }
    }

    /// Waits for the WaitSet at most one slice. `Ok(true)`: look at the subscribers again;
    /// `Ok(false)`: nothing arrived for the whole timeout.
    pub(crate) fn wait(&mut self, role: &str, ws: &WaitSet<ipc::Service>) -> Result<bool, IpcError> {
        let left = self.timeout.saturating_sub(self.idle_since.elapsed());
        if left.is_zero() {
            return Ok(false);
        }
        match wait_once(role, ws, left.min(POLL_SLICE))? {
            Woke::Events => {
                self.after_slice = false;
                Ok(true)
            }
            Woke::Timeout => {
                self.after_slice = true;
                Ok(self.idle_since.elapsed() < self.timeout)
            }
        }
    }

    /// The role received something: the timeout starts again.
    pub(crate) fn progressed(&mut self, role: &str) {
        if self.after_slice {
            self.recovered += 1;
            eprintln!(
                "warning: {role}: data found without a notification after {POLL_SLICE:?} (recovered wake-up #{})",
                self.recovered
            );
            self.after_slice = false;
        }
        self.idle_since = std::time::Instant::now();
    }
}

/// Consumes every pending event of a listener (its fd is level-triggered).
pub(crate) fn drain(role: &str, l: &Listener<ipc::Service>) -> Result<(), IpcError> {
    l.try_wait(|_| {}).ctx(role, "draining a listener").map(|_| ())
}

/// A one-shot `CLOCK_MONOTONIC` timerfd that a WaitSet can wait on next to the listeners, with
/// nanosecond precision (WaitSet timeouts are whole milliseconds: epoll).
#[derive(Debug)]
pub(crate) struct Timer {
    fd: iceoryx2_bb_posix::file_descriptor::FileDescriptor,
}

impl Timer {
    pub(crate) fn new(role: &str) -> Result<Self, IpcError> {
        // SAFETY: plain syscall; the fd is owned by the FileDescriptor below.
        let raw = unsafe { libc::timerfd_create(libc::CLOCK_MONOTONIC, libc::TFD_NONBLOCK | libc::TFD_CLOEXEC) };
        let fd = iceoryx2_bb_posix::file_descriptor::FileDescriptor::new(raw).ok_or_else(|| IpcError::Iceoryx {
            role: role.into(),
            what: "creating a timerfd".into(),
            msg: std::io::Error::last_os_error().to_string(),
        })?;
        Ok(Timer { fd })
    }

    fn raw(&self) -> i32 {
        // SAFETY: the fd stays open as long as self.
        unsafe { self.fd.native_handle() }
    }

    /// Fires once at `CLOCK_MONOTONIC` time `t_ns` (at once if it has passed).
    pub(crate) fn arm_at(&self, t_ns: u64) {
        self.clear();
        let t = t_ns.max(1);
        let spec = libc::itimerspec {
            it_interval: libc::timespec { tv_sec: 0, tv_nsec: 0 },
            it_value: libc::timespec {
                tv_sec: (t / 1_000_000_000) as libc::time_t,
                tv_nsec: (t % 1_000_000_000) as libc::c_long,
            },
        };
        // SAFETY: valid fd and itimerspec.
        unsafe { libc::timerfd_settime(self.raw(), libc::TFD_TIMER_ABSTIME, &spec, std::ptr::null_mut()) };
    }

    /// Disarms the timer and consumes an expiry.
    pub(crate) fn disarm(&self) {
        let spec = libc::itimerspec {
            it_interval: libc::timespec { tv_sec: 0, tv_nsec: 0 },
            it_value: libc::timespec { tv_sec: 0, tv_nsec: 0 },
        };
        // SAFETY: valid fd and itimerspec.
        unsafe { libc::timerfd_settime(self.raw(), 0, &spec, std::ptr::null_mut()) };
        self.clear();
    }

    /// Consumes a pending expiry (the fd is level-triggered).
    pub(crate) fn clear(&self) {
        let mut buf = [0u8; 8];
        // SAFETY: non-blocking read of 8 bytes into a local buffer.
        unsafe { libc::read(self.raw(), buf.as_mut_ptr().cast(), 8) };
    }
}

impl iceoryx2_bb_posix::file_descriptor::FileDescriptorBased for Timer {
    fn file_descriptor(&self) -> &iceoryx2_bb_posix::file_descriptor::FileDescriptor {
        &self.fd
    }
}

impl iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing for Timer {}

/// Log-linear latency histogram in ns: exact below 64 ns, then 32 buckets per power of two
/// (about 3 % resolution), up to 2^40 ns.
#[derive(Debug, Clone)]
pub struct Histogram {
    pub counts: Vec<u64>,
    pub count: u64,
    pub max_ns: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram { counts: vec![0; HIST_BUCKETS], count: 0, max_ns: 0 }
    }
}

impl Histogram {
    pub fn bucket(v: u64) -> usize {
        if v < 64 {
            return v as usize;
        }
        let e = 63 - v.leading_zeros() as usize;
        let sub = ((v >> (e - 5)) & 31) as usize;
        (64 + (e - 6) * 32 + sub).min(HIST_BUCKETS - 1)
    }

    /// The middle of bucket `b`, ns.
    pub fn bucket_mid(b: usize) -> f64 {
        if b < 64 {
            return b as f64;
        }
        let e = (b - 64) / 32 + 6;
        let sub = ((b - 64) % 32) as u64;
        let w = 1u64 << (e - 5);
        ((32 + sub) * w) as f64 + w as f64 / 2.0
    }

    pub fn record(&mut self, ns: u64) {
        self.counts[Self::bucket(ns)] += 1;
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
    }

    pub fn merge(&mut self, o: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&o.counts) {
            *a += b;
        }
        self.count += o.count;
        self.max_ns = self.max_ns.max(o.max_ns);
    }

    pub fn from_report(r: &Report) -> Self {
        Histogram { counts: r.hist.to_vec(), count: r.count, max_ns: r.max_ns }
    }

    pub fn fill(&self, hist: &mut [u64; HIST_BUCKETS]) {
        hist.copy_from_slice(&self.counts);
    }

    /// The `p`-quantile (0..=1) in ns (bucket middle, never above the maximum).
    pub fn quantile_ns(&self, p: f64) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        let rank = ((p * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut c = 0;
        for (b, &n) in self.counts.iter().enumerate() {
            c += n;
            if c >= rank {
                return Self::bucket_mid(b).min(self.max_ns as f64);
            }
        }
        self.max_ns as f64
    }

    /// p50/p99/max in microseconds.
    pub fn summary_us(&self) -> Percentiles {
        Percentiles {
            count: self.count,
            p50_us: self.quantile_ns(0.5) / 1e3,
            p99_us: self.quantile_ns(0.99) / 1e3,
            max_us: if self.count == 0 { f64::NAN } else { self.max_ns as f64 / 1e3 },
        }
    }
}

/// Percentiles of a [`Histogram`] for summary.json.
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn histogram_buckets_are_monotone_and_quantiles_close() {
        let mut last = 0;
        for v in [0u64, 1, 63, 64, 65, 127, 128, 1000, 10_000, 1 << 30, 1 << 39] {
            let b = Histogram::bucket(v);
            assert!(b >= last, "{v}");
            last = b;
            let mid = Histogram::bucket_mid(b);
            assert!((mid - v as f64).abs() <= 0.04 * v as f64 + 1.0, "{v} -> {mid}");
        }
        let mut h = Histogram::default();
        for v in 1..=1000u64 {
            h.record(v * 1000);
        }
        let p50 = h.quantile_ns(0.5);
        assert!((p50 - 500_000.0).abs() < 0.04 * 500_000.0, "{p50}");
        assert_eq!(h.quantile_ns(1.0), 1_000_000.0);
    }
}
