//! `delaytrack launch`: starts the supervisor, the link emulator and one sensor-node per sensor
//! for a scenario, waits, reaps every child, and on a failure or a stop request stops the others
//! and names the process that failed (or stopped making progress) and why. Before and after, it
//! removes the shared memory of its own launch and of earlier launches that are no longer alive
//! ([`super::cleanup`]).
//!
//! Lifecycle:
//! - SIGINT, SIGTERM and SIGHUP make the launcher stop its children (SIGTERM and SIGCONT, then
//!   SIGKILL after [`GRACE`]), reap them, clean up, print one line and exit 128 + signal.
//! - Children die with the launcher even when it is SIGKILLed: each is started with
//!   `PR_SET_PDEATHSIG` = SIGTERM (checked against the launcher pid right after the fork) and
//!   watches its launcher in every wait.
//! - Ctrl-Z stops the whole process group and `fg` resumes it; the run then completes (waits
//!   interrupted by the stop are retried, and stopped time does not count as idle time).
//!
//! Isolation: every launch gets its own iceoryx2 prefix `dtl<launcher pid>x<nonce>_` and root
//! directory `<root-path>/<prefix>/`. The launcher writes into the output folder (after removing
//! the files of an earlier run there, so runs never mix):
//! - `gains.json`: the gains, resolved once (children read them, so `tuned` runs once);
//! - `config/iceoryx2.toml`: the effective iceoryx2 config of this launch (children and
//!   observers load it; `iox2` run in the output folder finds it there);
//! - `launch.json`: prefix, root path, launcher pid, every child's name and pid, the outcome and
//!   the byte-for-byte comparison with the in-process simulator;
//! - `logs/<child>.log`: each child's stderr;
//! - with `--record FILE`, `link-times/node-<i>.bin`: each sensor-node's link times, merged
//!   into the recording once every child is reaped (also after a failure) and then removed.

use std::collections::BTreeSet;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use super::cleanup::{self, check_root_safety, check_shm_space, cleanup_prefix, sweep_stale, PREFIX_TAG};
// the config items were defined here; they stay reachable under their old path
use super::config::base_root;
pub use super::config::{base_config, launch_config, CONFIG_FILE, ICEORYX2_TOML};
use super::lifecycle::{self, install_stop_handler, mono_ns, proc_state, signal_name, stop_signal};
use super::services::ServiceSpec;
use super::summary::DeploymentSummary;
use super::{check_limits, Ctx, IpcError, Mode, RoleArgs, EXIT_LAUNCHER_GONE, EXIT_TIMEOUT};
use crate::io::{link_times, output, record_merge};
use crate::math::gain::ResolvedGains;
use crate::run::gains::resolve_gains;
use crate::run::overrides::{GainArgs, ScenarioArgs};
use crate::run::progress::Ui;
use crate::run::scenario::Scenario;

/// How long stopped children get between SIGTERM and SIGKILL.
pub const GRACE: Duration = Duration::from_secs(3);

/// The files a launch writes into its output folder (removed first, so that runs never mix).
pub const OUTPUT_FILES: [&str; 11] = [
    "bridge.json",
    "summary.json",
    "launch.json",
    "gains.json",
    "config/iceoryx2.toml",
    "scenario.json",
    "truth.csv",
    "estimates.csv",
    "measurements.csv",
    "mse.csv",
    "fdi.csv",
];

/// The files a launch shares with `simulate --trials 1`, compared byte for byte.
pub const SHARED_FILES: [&str; 5] = ["estimates.csv", "truth.csv", "measurements.csv", "mse.csv", "scenario.json"];

/// Where `launch` (and `delaytrack` without a subcommand) writes, and where `watch` looks.
pub const DEFAULT_LAUNCH_OUT: &str = "out-launch";

/// The command line of `delaytrack launch` (clap; `#[command(flatten)]`ed into the CLI's
/// `launch`). [`Default`] is the command line with no flags: the bare `delaytrack`.
#[derive(Debug, Clone, clap::Args)]
pub struct LaunchArgs {
    #[command(flatten)]
    pub sc: ScenarioArgs,
    #[command(flatten)]
    pub gain: GainArgs,
    /// Refused: a launch runs one trial ([`refuse_trials`]); hidden, it is here for its message.
    #[arg(long, value_name = "N", hide = true, value_parser = refuse_trials)]
    pub trials: Option<u64>,
    /// lockstep: as fast as the machine allows; realtime: one step every --period-ms.
    #[arg(long, value_enum, default_value = "lockstep")]
    pub mode: Mode,
    /// Real-time mode: the step period in wall-clock milliseconds.
    #[arg(long, default_value_t = 1.0)]
    pub period_ms: f64,
    /// Output folder (the files of simulate for trial 0, plus the deployment's summary.json).
    #[arg(long, default_value = DEFAULT_LAUNCH_OUT)]
    pub out: PathBuf,
    /// Every wait of every process gives up after this many seconds.
    #[arg(long, default_value_t = 10.0)]
    pub timeout_s: f64,
    /// Real time: the run fails (exit 4) when more ticks than this are late (published more
    /// than one period after they were due): a count (200), a percentage (10%) or a fraction (0.1).
    #[arg(long, value_name = "N|P%", default_value = "10%")]
    pub max_late_ticks: LateBudget,
    /// Print one JSON summary on stdout (verdict, verification, steps/s, hop latency, late
    /// ticks, MSE, why it ended) instead of the text summary, also when the launch fails.
    #[arg(long)]
    pub json: bool,
    /// iceoryx2 settings (default: the built-in copy of ipc_config/iceoryx2.toml).
    #[arg(long, value_name = "FILE")]
    pub iox_config: Option<PathBuf>,
    /// Start the roles from the supervisor, sensor-node and link-emulator programs in this
    /// folder (default: this program, `delaytrack role ...`).
    #[arg(long, value_name = "DIR")]
    pub bin_dir: Option<PathBuf>,
    /// Skip the byte-for-byte comparison with the in-process simulator.
    #[arg(long)]
    pub no_verify: bool,
    /// Run every role in SCHED_FIFO at this priority (1-99) where permitted; a warning and
    /// SCHED_OTHER where not.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(i32).range(1..=99))]
    pub rt_priority: Option<i32>,
    /// CPU affinity: LIST (every role, e.g. 0-1) or ROLE=LIST with ROLE supervisor,
    /// link-emulator, sensor-node (every node) or sensor-node-I; repeatable, later wins.
    #[arg(long = "cpus", value_name = "[ROLE=]LIST")]
    pub cpus: Vec<String>,
    /// Real time: the emulator sleeps until this many us before a release is due, then spins (0: off).
    #[arg(long, default_value_t = super::DEFAULT_SPIN_US)]
    pub spin_us: u64,
    #[command(flatten)]
    pub record: crate::io::record::RecordArgs,
    #[command(flatten)]
    pub foxglove: super::foxglove_addr::FoxgloveArgs,
    /// Watch the run live in a terminal view (`delaytrack watch`); without a terminal, print
    /// a text frame of it every second. In the view, q closes it (the run goes on) and Ctrl-C
    /// stops the run.
    #[arg(long, conflicts_with = "foxglove")]
    pub watch: bool,
    /// Run K domains on this machine, connected only through Zenoh over 127.0.0.1 (each its
    /// own iceoryx2 prefix; needs the `zenoh` feature). Results in OUT, each domain in OUT/hD.
    #[arg(long, value_name = "K", conflicts_with_all = ["deployment", "watch", "foxglove", "record", "peer"])]
    pub hosts: Option<usize>,
    /// With --hosts: the domain of each sensor, e.g. 0,0,0,1,1,1 (default round-robin).
    #[arg(long, value_name = "LIST", requires = "hosts")]
    pub placement: Option<String>,
    /// With --hosts: domain d listens on 127.0.0.1:PORT+d (default: free ports).
    #[arg(long, value_name = "PORT", requires = "hosts")]
    pub zenoh_port: Option<u16>,
    /// One domain of a multi-machine run: the deployment file (TOML, see
    /// ipc_config/deployment.toml); with --host.
    #[arg(long, value_name = "FILE", requires = "host", conflicts_with_all = ["watch", "foxglove", "record", "peer"])]
    pub deployment: Option<PathBuf>,
    /// With --deployment: this machine's host name in the file.
    #[arg(long, value_name = "NAME", requires = "deployment")]
    pub host: Option<String>,
    /// Start every role but sensor-node I (and J, ...): a program of your own takes its ports,
    /// told everything through OUT/node-I.json (docs/write-a-node.md); the supervisor scores
    /// its estimates against the reference filter.
    #[arg(long, value_name = "I[,J...]", value_delimiter = ',', conflicts_with_all = ["hosts", "deployment", "peer"])]
    pub external_node: Vec<usize>,
    /// With --external-node: the largest deviation from the reference filter (per state,
    /// absolute) an external node's estimate, and the comparison with the in-process run, may have.
    #[arg(long, value_name = "X", default_value_t = super::DEFAULT_EXTERNAL_TOLERANCE)]
    pub external_tolerance: f64,
    /// `--peer KIND` and `--peer-rounds L`: every sensor-node runs a distributed filter of the
    /// literature instead of the consensus filter, compared with the same peer in process.
    #[command(flatten)]
    pub peer: crate::run::overrides::PeerArgs,
}

/// `launch --trials N`: a launch runs trial 0 of the run's seed only (what `simulate --trials 1`
/// computes), so the flag is refused with the way to run another trial.
fn refuse_trials(_: &str) -> Result<u64, String> {
    Err("a launch runs one trial, trial 0 of the run's seed (the deployment's files are compared with `simulate --trials 1`); a launch cannot run trial k > 0 of a seed: for another run pick another seed with --seed S, for several trials use `delaytrack simulate --trials N`".to_string())
}

impl LaunchArgs {
    /// The scenario flags the launcher hands to its roles and domain launchers: the scenario
    /// path made absolute (they may start elsewhere); the gain flags are not among them (they
    /// run the launcher's gains file); a `--delays` override with no text form is refused.
    pub fn children_sc(&self) -> Result<ScenarioArgs, IpcError> {
        super::delays_arg(self.sc.delays.as_ref())?;
        let scenario = match &self.sc.scenario {
            Some(p) => Some(p.canonicalize().map_err(|e| IpcError::io(p, e))?),
            None => None,
        };
        Ok(ScenarioArgs { scenario, ..self.sc.clone() })
    }
}

impl Default for LaunchArgs {
    /// The flags' defaults, as clap gives them to `delaytrack launch` with no flags.
    fn default() -> Self {
        #[derive(clap::Parser)]
        struct Bare {
            #[command(flatten)]
            args: LaunchArgs,
        }
        <Bare as clap::Parser>::parse_from(["launch"]).args
    }
}

/// What a launch is asked to do: its command line ([`LaunchArgs`]) and what the caller adds.
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    pub args: LaunchArgs,
    /// The whole run gives up after this long (default: derived from steps and mode).
    pub run_timeout_s: Option<f64>,
    /// No progress bars (the launcher's gain design).
    pub quiet: bool,
    /// Runs in a thread of the launcher while the children run (`launch --watch`): it gets the
    /// output folder and a flag that turns true once every child has ended.
    pub observer: Option<ObserverHook>,
    /// Runs the in-process simulation the deployment's files are compared with, byte for
    /// byte (`None`: no comparison; `args.no_verify` is the caller's to honour).
    pub verify: Option<Verifier>,
}

impl LaunchOptions {
    /// A launch of `args` with nothing added: no run timeout, no observer, no comparison.
    pub fn new(args: LaunchArgs, quiet: bool) -> Self {
        LaunchOptions { args, run_timeout_s: None, quiet, observer: None, verify: None }
    }
}

/// How many real-time ticks may be late (published more than one period after they were due)
/// before the run fails (`--max-late-ticks N`, `P%` or a fraction `0.F`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LateBudget {
    /// At most this many ticks.
    Count(u64),
    /// At most this fraction of the run's ticks (0..=1).
    Fraction(f64),
}

impl Default for LateBudget {
    /// 10% of the ticks: far above an idle machine's few late ticks, well below a run whose
    /// nodes cannot keep the period.
    fn default() -> Self {
        LateBudget::Fraction(0.10)
    }
}

impl LateBudget {
    /// The number of late ticks allowed in a run of `ticks` ticks.
    pub fn allowed(&self, ticks: u64) -> u64 {
        match *self {
            LateBudget::Count(n) => n,
            LateBudget::Fraction(f) => (f * ticks as f64).floor() as u64,
        }
    }
}

impl std::fmt::Display for LateBudget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LateBudget::Count(n) => write!(f, "{n}"),
            LateBudget::Fraction(x) => write!(f, "{}%", x * 100.0),
        }
    }
}

impl std::str::FromStr for LateBudget {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?}: a tick count (200), a percentage (10%) or a fraction (0.1)");
        let t = s.trim();
        if let Some(p) = t.strip_suffix('%') {
            let v: f64 = p.trim().parse().map_err(|_| bad())?;
            if !(0.0..=100.0).contains(&v) {
                return Err(format!("{s:?}: a percentage in 0..=100"));
            }
            return Ok(LateBudget::Fraction(v / 100.0));
        }
        if t.contains('.') {
            let v: f64 = t.parse().map_err(|_| bad())?;
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{s:?}: a fraction in 0..=1"));
            }
            return Ok(LateBudget::Fraction(v));
        }
        t.parse().map(LateBudget::Count).map_err(|_| bad())
    }
}

/// Whether a finished launch holds: its files equal the in-process run's, and in real time no
/// more ticks were late than its budget allows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "verdict", rename_all = "snake_case")]
pub enum Verdict {
    Ok,
    /// The files that differ from the in-process run.
    Different {
        files: Vec<String>,
    },
    /// More late ticks than allowed.
    Late {
        late: u64,
        ticks: u64,
        allowed: u64,
        budget: String,
    },
}

impl Verdict {
    /// The verdict of a run: `verification` (if compared) first, then the late ticks of a
    /// real-time `summary` against `budget`.
    pub fn of(verification: Option<&Verification>, summary: Option<&DeploymentSummary>, budget: LateBudget) -> Self {
        if let Some(v) = verification.filter(|v| !v.identical && v.within_tolerance != Some(true)) {
            let off = |f: &&FileCheck| match (v.tolerance, f.max_abs_difference) {
                (Some(t), Some(d)) => d > t,
                _ => !f.identical,
            };
            let files = v.files.iter().filter(off).map(|f| f.file.clone()).collect();
            return Verdict::Different { files };
        }
        if let Some(s) = summary.filter(|s| s.mode == Mode::Realtime) {
            let allowed = budget.allowed(s.steps);
            if s.ticks_late > allowed {
                return Verdict::Late { late: s.ticks_late, ticks: s.steps, allowed, budget: budget.to_string() };
            }
        }
        Verdict::Ok
    }

    /// `launch.json`'s status of a run that ended with this verdict.
    pub fn status(&self) -> String {
        match self {
            Verdict::Ok => "ok".into(),
            Verdict::Different { files } => format!("different: {}", files.join(", ")),
            Verdict::Late { late, ticks, allowed, budget } => {
                format!(
                    "late: {late} of {ticks} ticks late, more than the {allowed} allowed (--max-late-ticks {budget})"
                )
            }
        }
    }

    /// The exit code of a run with this verdict (0, [`super::EXIT_DIFFERENT`], [`super::EXIT_LATE`]).
    pub fn exit_code(&self) -> i32 {
        match self {
            Verdict::Ok => 0,
            Verdict::Different { .. } => super::EXIT_DIFFERENT,
            Verdict::Late { .. } => super::EXIT_LATE,
        }
    }

    /// The error a run with this verdict ends with (exit codes [`super::EXIT_DIFFERENT`], [`super::EXIT_LATE`]).
    pub fn into_result(self, prefix: &str) -> Result<(), IpcError> {
        match self {
            Verdict::Ok => Ok(()),
            Verdict::Different { files } => Err(IpcError::Different { prefix: prefix.into(), files: files.join(", ") }),
            v @ Verdict::Late { .. } => Err(IpcError::Late { prefix: prefix.into(), status: v.status() }),
        }
    }
}

/// An observer the launcher runs beside its children (for instance the terminal view); it
/// must return soon after its flag turns true. Its iceoryx2 node is gone before the launcher
/// removes the launch's shared memory (the launcher joins the thread first).
#[derive(Clone)]
pub struct ObserverHook(pub std::sync::Arc<dyn Fn(PathBuf, std::sync::Arc<AtomicBool>) + Send + Sync>);

impl std::fmt::Debug for ObserverHook {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ObserverHook")
    }
}

/// The in-process run a launch is compared with: it writes trial 0 of the scenario, with the
/// launch's gains, into the folder it is given (the launcher then compares the files byte for
/// byte). Built above the deployment (`crate::commands::launch::verifier`), which keeps the
/// simulator's command out of it.
#[derive(Clone)]
pub struct Verifier(pub Arc<VerifyFn>);

/// The function of a [`Verifier`]: the scenario, the launch's gains, the folder to write into.
pub type VerifyFn = dyn Fn(&Scenario, ResolvedGains, &Path) -> Result<(), IpcError> + Send + Sync;

impl std::fmt::Debug for Verifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Verifier")
    }
}

/// The CPUs of role `name` (`supervisor`, `link-emulator`, `sensor-node I`) under `rules`.
pub fn cpus_of(rules: &[String], name: &str) -> Result<Option<Vec<usize>>, IpcError> {
    let mut got = None;
    for r in rules {
        let (who, list) = match r.split_once('=') {
            Some((w, l)) => (Some(w.trim()), l),
            None => (None, r.as_str()),
        };
        let list = super::sched::parse_cpu_list(list).map_err(|e| IpcError::Input(format!("--cpus {r}: {e}")))?;
        let applies = match who {
            None => true,
            Some("supervisor") | Some("link-emulator") => who == Some(name),
            Some("sensor-node") => name.starts_with("sensor-node "),
            Some(w) if w.starts_with("sensor-node-") => name == w.replacen("sensor-node-", "sensor-node ", 1),
            Some(w) => {
                return Err(IpcError::Input(format!(
                    "--cpus {r}: unknown role {w:?} (supervisor, link-emulator, sensor-node, sensor-node-I)"
                )))
            }
        };
        if applies {
            got = Some(list);
        }
    }
    Ok(got)
}

/// One file compared with the in-process run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FileCheck {
    pub file: String,
    pub identical: bool,
    pub bytes: u64,
    /// Where the deployment's file first differs from the in-process run's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_difference: Option<output::FirstDifference>,
    /// With external sensor-nodes: the largest absolute difference of the file's numbers
    /// (infinite for a file of another shape).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_abs_difference: Option<f64>,
}

/// The deployment's files against `simulate --trials 1` with the same gains.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Verification {
    pub identical: bool,
    pub files: Vec<FileCheck>,
    /// With external sensor-nodes: the tolerance of the numeric comparison, and whether every
    /// file is within it (the run then passes without being byte-identical).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tolerance: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_tolerance: Option<bool>,
}

/// What a successful launch reports.
#[derive(Debug, Clone)]
pub struct LaunchReport {
    pub prefix: String,
    pub summary: DeploymentSummary,
    pub out: PathBuf,
    pub children: Vec<ChildInfo>,
    pub verification: Option<Verification>,
    pub verdict: Verdict,
    /// The real-time late-tick budget the verdict was judged by.
    pub max_late: LateBudget,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ChildInfo {
    pub name: String,
    pub pid: u32,
    /// User + system CPU time of the process, from wait4(2) when it was reaped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu_s: Option<f64>,
    /// The scheduling class the kernel reported right after the start (`SCHED_FIFO 50`), when
    /// `--rt-priority` was given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sched: Option<String>,
}

/// `launch.json`.
#[derive(Debug, Serialize, Deserialize)]
pub struct LaunchJson {
    pub prefix: String,
    pub launcher_pid: u32,
    /// The launcher's start time in clock ticks since boot ([`lifecycle::start_time`]): with
    /// `launcher_pid` and `boot_id` it tells the launcher from a later process with its pid.
    #[serde(default)]
    pub launcher_start: Option<u64>,
    #[serde(default)]
    pub boot_id: Option<String>,
    pub root_path: String,
    pub children: Vec<ChildInfo>,
    /// `running`, `ok`, `different: FILES`, `late: ...`, `failed: ...` or `stopped: ...`.
    pub status: String,
    pub verification: Option<Verification>,
    /// A launch stopped by a signal: seconds from the first stop signal to the writing of this
    /// status (every child reaped, or the comparison with the in-process run abandoned).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_latency_s: Option<f64>,
}

/// [`LaunchJson::stop_latency_s`] for a launch whose status is `status`.
fn stop_latency(status: &str) -> Option<f64> {
    status.starts_with("stopped").then(lifecycle::since_stop_signal_s).flatten()
}

/// What a reader of `launch.json` can tell about the launch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RunState {
    /// `running`, and its launcher runs.
    Live,
    /// `running`, but the launcher is gone (SIGKILL, a crash, a reboot): the run is dead.
    Dead,
    /// The run ended; its status.
    Ended(String),
}

impl LaunchJson {
    /// The launch's state: a `running` status is checked against the launcher's pid, start
    /// time and boot.
    pub fn state(&self) -> RunState {
        if self.status != "running" {
            return RunState::Ended(self.status.clone());
        }
        if lifecycle::recorded_alive(self.launcher_pid, self.launcher_start, self.boot_id.as_deref()) {
            RunState::Live
        } else {
            RunState::Dead
        }
    }
}

/// Removes the files of an earlier run from the output folder (never following links) and
/// creates it with its `logs/` folder.
fn prepare_out(out: &Path) -> Result<PathBuf, IpcError> {
    std::fs::create_dir_all(out).map_err(|e| IpcError::io(out, e))?;
    let out = out.canonicalize().map_err(|e| IpcError::io(out, e))?;
    for f in OUTPUT_FILES {
        let p = out.join(f);
        if std::fs::symlink_metadata(&p).is_ok() {
            std::fs::remove_file(&p).map_err(|e| IpcError::io(&p, e))?;
        }
    }
    // an earlier run's node files: an external node must never read them
    for e in std::fs::read_dir(&out).map_err(|e| IpcError::io(&out, e))?.flatten() {
        if e.file_name().to_str().is_some_and(super::external::is_node_file) {
            std::fs::remove_file(e.path()).map_err(|err| IpcError::io(&e.path(), err))?;
        }
    }
    // the logs, and the link times of an earlier recording launch that did not merge them
    for dir in ["logs", link_times::LINK_TIMES_DIR] {
        let d = out.join(dir);
        match std::fs::symlink_metadata(&d) {
            Ok(m) if m.is_dir() => std::fs::remove_dir_all(&d).map_err(|e| IpcError::io(&d, e))?,
            Ok(_) => std::fs::remove_file(&d).map_err(|e| IpcError::io(&d, e))?,
            Err(_) => {}
        }
    }
    let logs = out.join("logs");
    std::fs::create_dir(&logs).map_err(|e| IpcError::io(&logs, e))?;
    let config = out.join("config");
    std::fs::create_dir_all(&config).map_err(|e| IpcError::io(&config, e))?;
    Ok(out)
}

/// Runs a whole deployment. On failure, names the process that failed first and why.
pub fn launch(o: &LaunchOptions) -> Result<LaunchReport, IpcError> {
    let r = launch_any(o, None)?;
    let summary = r.summary.ok_or_else(|| IpcError::Child("a one-host launch wrote no summary.json".into()))?;
    Ok(LaunchReport {
        prefix: r.prefix,
        summary,
        out: r.out,
        children: r.children,
        verification: r.verification,
        verdict: r.verdict,
        max_late: r.max_late,
    })
}

/// One domain of a multi-host run: `launch --deployment FILE --host NAME`.
#[derive(Debug, Clone)]
pub struct DomainTarget {
    pub deployment: PathBuf,
    pub host: String,
}

/// What a domain's launch reports (the summary and the comparison only where the supervisor is).
#[derive(Debug, Clone)]
pub struct DomainReport {
    pub prefix: String,
    pub host: String,
    pub summary: Option<DeploymentSummary>,
    pub out: PathBuf,
    pub children: Vec<ChildInfo>,
    pub verification: Option<Verification>,
    pub verdict: Verdict,
    pub max_late: LateBudget,
}

/// Runs one domain of a multi-host run (module [`super::domain`]): its sensor-nodes, its link
/// emulator, its bridge and, on the supervisor's host, the supervisor; with its own prefix and
/// root path. The byte-for-byte comparison runs where the supervisor is.
pub fn launch_domain(o: &LaunchOptions, t: &DomainTarget) -> Result<DomainReport, IpcError> {
    if !cfg!(feature = "zenoh") {
        return Err(IpcError::no_zenoh("--deployment"));
    }
    launch_any(o, Some(t))
}

/// Every listen endpoint of this domain is free right now (a clear error before any process
/// starts; the bridge reports it too if it is taken in between).
fn check_listen_free(dom: &super::domain::Domain) -> Result<(), IpcError> {
    for e in &dom.listen {
        let addr = e.trim_start_matches("tcp/").split('#').next().unwrap_or_default();
        if let Err(err) = std::net::TcpListener::bind(addr) {
            return Err(IpcError::Input(format!(
                "--deployment: the Zenoh endpoint {e} of host {} cannot be listened on: {err}",
                dom.name()
            )));
        }
    }
    Ok(())
}

/// The launch's private iceoryx2 prefix and configuration (written to `out` too, where iceoryx2
/// clients started in `out` look for it: `iox2` reads ./config/iceoryx2.toml), its services,
/// and the check that /dev/shm holds them.
fn iceoryx2_setup(
    base: &Config,
    out: &Path,
    sc: &Scenario,
    domain: Option<&super::domain::Domain>,
) -> Result<(String, Config, PathBuf, Vec<ServiceSpec>), IpcError> {
    let prefix = format!("{PREFIX_TAG}{}x{:06x}_", std::process::id(), (mono_ns() / 1000) & 0xff_ffff);
    let cfg = launch_config(base, &prefix)?;
    let cfg_path = out.join(CONFIG_FILE);
    let text = toml::to_string(&cfg).map_err(|e| IpcError::Input(format!("iceoryx2 config: {e}")))?;
    std::fs::write(&cfg_path, text).map_err(|e| IpcError::io(&cfg_path, e))?;
    let specs = match domain {
        Some(d) => super::domain::domain_specs(sc.n(), super::beacon_values(sc), d),
        None => ServiceSpec::all(sc.n(), super::beacon_values(sc)),
    };
    let needed: u64 = specs.iter().map(ServiceSpec::shm_bytes).sum::<u64>() * 2 + (4 << 20);
    check_shm_space(needed)?;
    Ok((prefix, cfg, cfg_path, specs))
}

/// Removes the launch's shared memory; warns of files left alone (not ours); says what is left.
fn clean_up(cfg: &Config, prefix: &str) -> (cleanup::Cleanup, String) {
    let left = cleanup_prefix(cfg, prefix);
    for f in &left.foreign {
        eprintln!("warning: left alone (not ours to remove): {f}");
    }
    let shm = if left.left.is_empty() {
        "shared memory removed".to_string()
    } else {
        format!("shared-memory files left: {}", left.left.join(", "))
    };
    (left, shm)
}

/// The arguments every child role gets.
fn role_args(
    o: &LaunchOptions,
    gains: PathBuf,
    iox_config: PathBuf,
    target: Option<&DomainTarget>,
) -> Result<RoleArgs, IpcError> {
    Ok(RoleArgs {
        sc: o.args.children_sc()?,
        gains,
        iox_config,
        mode: o.args.mode,
        period_ms: o.args.period_ms,
        timeout_s: o.args.timeout_s,
        launcher_pid: Some(std::process::id()),
        spin_us: o.args.spin_us,
        deployment: match target {
            Some(t) => Some(t.deployment.canonicalize().map_err(|e| IpcError::io(&t.deployment, e))?),
            None => None,
        },
        host: target.map(|t| t.host.clone()),
        external_node: o.args.external_node.clone(),
        external_tolerance: o.args.external_tolerance,
        peer: o.args.peer,
    })
}

fn launch_any(o: &LaunchOptions, target: Option<&DomainTarget>) -> Result<DomainReport, IpcError> {
    install_stop_handler();
    let preparing = Preparing::watch();
    let base = base_config(o.args.iox_config.as_deref())?;
    check_root_safety(&base_root(&base))?;
    sweep_before(&base);
    let mut sc = Scenario::load(o.args.sc.scenario.as_deref(), &o.args.sc.overrides_with(&o.args.gain, None))?;
    sc.trials = 1;
    check_limits(&sc)?;
    check_peer(&o.args, &sc, target.is_some())?;
    let from_file = external_from_scenario(o, &sc, target)?;
    let o = from_file.as_ref().unwrap_or(o);
    let domain = match target {
        Some(t) => {
            let d = super::domain::DeploymentFile::load(&t.deployment, sc.n())?.domain(&t.host)?;
            check_listen_free(&d)?;
            Some(d)
        }
        None => None,
    };
    check_args(&o.args)?;
    let gains = launch_gains(o, &sc)?;
    super::external::check_external(&sc, &o.args.external_node, gains.W.is_some())?;
    let out = prepare_out(&o.args.out)?;
    let gains_path = out.join("gains.json");
    output::write_json(&gains_path, &gains.record)?;

    let (prefix, cfg, cfg_path, specs) = iceoryx2_setup(&base, &out, &sc, domain.as_ref())?;

    let role = role_args(o, gains_path, cfg_path, target)?;
    let plan = plan(o, &sc, &role, &out, domain.as_ref())?;
    let facts = super::external::LaunchFacts {
        mode: o.args.mode,
        period_ns: (o.args.period_ms * 1e6).round() as u64,
        timeout_s: o.args.timeout_s,
        prefix: &prefix,
        iox_config: &role.iox_config,
    };
    super::external::write_node_files(&out, &sc, &gains.K, &o.args.external_node, &facts, &specs)?;

    preparing.done();
    let result = (|| {
        // the launcher's own node creates the global management segment, which iceoryx2 makes
        // 0666: make it owner-only before any child exists
        let name = NodeName::new("launcher").ctx("launch", "naming the launcher node")?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&cfg)
            .create::<ipc::Service>()
            .ctx("launch", "creating the launcher node")?;
        cleanup::restrict_global_mgmt(&prefix)?;
        let r = run_children(o, &sc, &plan, &out, &prefix, &cfg);
        drop(node);
        r
    })();
    // the recording is whole again (with the link times) whether the run succeeded or not
    if let Some(r) = &o.args.record.record {
        merge_recording(r, &out, &sc, o.args.mode);
    }
    let (left, shm) = clean_up(&cfg, &prefix);
    let children = result.map_err(|e| match e {
        IpcError::Stopped(m, c) => IpcError::Stopped(format!("{m}, {shm}; partial output in {}", out.display()), c),
        IpcError::Child(m) => IpcError::Child(format!("{m}; {shm}")),
        e => e,
    })?;
    let status = |s: String, v: Option<Verification>| LaunchJson {
        prefix: prefix.clone(),
        launcher_pid: std::process::id(),
        launcher_start: lifecycle::start_time(std::process::id()),
        boot_id: lifecycle::boot_id(),
        root_path: cfg.global.root_path().to_string(),
        children: children.clone(),
        stop_latency_s: stop_latency(&s),
        status: s,
        verification: v,
    };
    if !left.left.is_empty() {
        let msg = format!("launch {prefix}: shared-memory files left after clean-up: {}", left.left.join(", "));
        output::write_json(&out.join("launch.json"), &status(format!("failed: {msg}"), None))?;
        return Err(IpcError::Child(msg));
    }
    let has_supervisor = domain.as_ref().is_none_or(|d| d.has_supervisor());
    let summary = if has_supervisor { Some(read_summary(&out)?) } else { None };
    let verification = match (&o.verify, has_supervisor) {
        (Some(v), true) => match verify(v, &sc, gains, &out, external_tolerance(&o.args)) {
            Ok(v) => Some(v),
            Err(IpcError::Stopped(what, code)) => {
                let s = signal_name(code - 128);
                output::write_json(&out.join("launch.json"), &status(format!("stopped: {s}"), None))?;
                let after = lifecycle::since_stop_signal_s()
                    .map(|t| format!(" ({t:.2} s after the signal)"))
                    .unwrap_or_default();
                let msg = format!(
                    "launch {prefix} stopped by {s} during {what}{after}: every process had ended, {shm}; the deployment's files are complete in {}, not verified",
                    out.display()
                );
                return Err(IpcError::Stopped(msg, code));
            }
            Err(e) => return Err(e),
        },
        _ => None,
    };
    let verdict = Verdict::of(verification.as_ref(), summary.as_ref(), o.args.max_late_ticks);
    output::write_json(&out.join("launch.json"), &status(verdict.status(), verification.clone()))?;
    let host = domain.map(|d| d.name().to_string()).unwrap_or_default();
    Ok(DomainReport { prefix, host, summary, out, children, verification, verdict, max_late: o.args.max_late_ticks })
}

/// After a recording launch (`--record FILE`), also a failed one: the sensor-nodes' link times
/// merged into the supervisor's recording as `/links` ([`record_merge`]), at the step time of
/// the step that uses each sample (lock-step) or its read time on the real clock (real time);
/// a recording cut short (a supervisor killed mid-run) is rewritten whole with what it holds.
/// The node files are removed once merged. A recording is an observer: what goes wrong here
/// is a warning, never the launch's outcome.
fn merge_recording(record: &Path, out: &Path, sc: &Scenario, mode: Mode) {
    let files: Vec<PathBuf> = (0..sc.n()).map(|i| link_times::node_file(out, i)).collect();
    let clock = match mode {
        Mode::Lockstep => record_merge::LinkClock::Step { T: sc.system.model.T },
        Mode::Realtime => {
            record_merge::LinkClock::Wall { offset_ns: crate::io::record::wall_clock_ns() as i128 - mono_ns() as i128 }
        }
    };
    match record_merge::merge_link_times(record, &files, clock) {
        Ok(m) => {
            if m.cut {
                eprintln!(
                    "warning: the recording {} was cut short; rewritten with its {} messages up to the cut",
                    record.display(),
                    m.messages
                );
            }
            if m.cut_link_files > 0 {
                eprintln!("warning: {} link-time file(s) ended in a partial record (dropped)", m.cut_link_files);
            }
            tracing::info!("{}: {} messages and {} link samples", record.display(), m.messages, m.links);
        }
        Err(e) => eprintln!("warning: the link times were not added to the recording: {e}"),
    }
    let dir = out.join(link_times::LINK_TIMES_DIR);
    if let Err(e) = std::fs::remove_dir_all(&dir) {
        if e.kind() != std::io::ErrorKind::NotFound {
            eprintln!("warning: {}: {e}", dir.display());
        }
    }
}

/// The launcher's preparation (the scenario, the gains' design, which can take seconds and
/// looks at no signal, the output folder), watched by a thread of its own until [`Self::done`]
/// or dropped: a stop signal then ends the launcher at once, exit 128 + signal, with one line,
/// since nothing needs cleaning up yet (no child, no shared memory of this launch). `done`
/// takes the watch's lock, so the launch goes on to create its shared memory only once the
/// watch can no longer end the process.
struct Preparing {
    done: Arc<std::sync::Mutex<bool>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Preparing {
    fn watch() -> Self {
        let done = Arc::new(std::sync::Mutex::new(false));
        let d = done.clone();
        let thread = std::thread::Builder::new()
            .name("launch-preparing".into())
            .spawn(move || loop {
                {
                    let finished = d.lock().unwrap_or_else(|e| e.into_inner());
                    if *finished {
                        return;
                    }
                    if let Some(s) = stop_signal() {
                        let after = lifecycle::since_stop_signal_s().unwrap_or(0.0);
                        eprintln!(
                            "launch stopped by {} while preparing (the scenario, the gains, the output folder), {after:.2} s after the signal: no process was started",
                            signal_name(s)
                        );
                        std::process::exit(128 + s);
                    }
                }
                std::thread::sleep(Duration::from_millis(10));
            })
            .ok();
        Preparing { done, thread }
    }

    fn done(mut self) {
        self.finish();
    }

    fn finish(&mut self) {
        *self.done.lock().unwrap_or_else(|e| e.into_inner()) = true;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Preparing {
    fn drop(&mut self) {
        self.finish();
    }
}

/// Removes the shared memory of earlier launches that are gone, before a launch.
fn sweep_before(base: &Config) {
    let sweep = sweep_stale(base, None);
    for p in &sweep.cleaned {
        tracing::info!("removed the stale resources of launch {p}");
    }
    for f in &sweep.foreign {
        eprintln!("warning: left alone (not ours to remove): {f}");
    }
    for f in &sweep.left {
        eprintln!("warning: could not remove a stale file: {f}");
    }
}

/// `--record FILE` can be created and `--foxglove ADDR` served, before any process starts.
fn check_observers(a: &LaunchArgs) -> Result<(), IpcError> {
    if let Some(addr) = &a.foxglove.foxglove {
        super::foxglove_addr::check_addr(addr)?;
    }
    if let Some(r) = &a.record.record {
        std::fs::File::create(r).map_err(|e| IpcError::Input(format!("--record {}: {e}", r.display())))?;
    }
    Ok(())
}

/// `--period-ms` (real time) and `--timeout-s` are numbers > 0.
fn check_times(a: &LaunchArgs) -> Result<(), IpcError> {
    if a.mode == Mode::Realtime && !(a.period_ms.is_finite() && a.period_ms > 0.0) {
        return Err(IpcError::Input(format!("--period-ms must be a number > 0, got {}", a.period_ms)));
    }
    if !(a.timeout_s.is_finite() && a.timeout_s > 0.0) {
        return Err(IpcError::Input(format!("--timeout-s must be a number > 0, got {}", a.timeout_s)));
    }
    Ok(())
}

/// The gains of a launch (`--gains FILE` is the scenario's `file` method), resolved once by the
/// launcher.
pub(crate) fn launch_gains(o: &LaunchOptions, sc: &Scenario) -> Result<ResolvedGains, IpcError> {
    Ok(resolve_gains(sc, Ui { quiet: o.quiet })?)
}

/// The supervisor's `summary.json` in `out`.
fn read_summary(out: &Path) -> Result<DeploymentSummary, IpcError> {
    let sp = out.join("summary.json");
    let text = std::fs::read_to_string(&sp).map_err(|e| IpcError::io(&sp, e))?;
    serde_json::from_str::<DeploymentSummary>(&text)
        .map_err(|e| IpcError::Child(format!("{}: not a deployment summary: {e}", sp.display())))
}

/// `--external-tolerance` is a number >= 0.
fn check_tolerance(t: f64) -> Result<(), IpcError> {
    if t.is_finite() && t >= 0.0 {
        Ok(())
    } else {
        Err(IpcError::Input(format!("--external-tolerance must be a number >= 0, got {t}")))
    }
}

/// `--peer` on a scenario its sensor-nodes can run as the in-process comparison does
/// ([`crate::math::baselines::peers`]): the `tdoa` noise model, fixed delays without drops (the
/// peers' timing is `1 + tau_ij` steps a message), no fault detection (the peers have none),
/// one host and no external sensor-node (also from the scenario file).
fn check_peer(a: &LaunchArgs, sc: &Scenario, across_hosts: bool) -> Result<(), IpcError> {
    let Some(p) = a.peer.run() else { return Ok(()) };
    let refuse = |why: &str| Err(IpcError::Input(format!("--peer {}: {why}", p.kind)));
    if sc.system.noise_model != crate::math::measurement::NoiseModel::Tdoa {
        return refuse("the peers run on the `tdoa` noise model (linear TDOA rows with R_i = sigma_r^2 I); the scenario's noise model is another");
    }
    if !sc.links.is_fixed() {
        return refuse("the peers run on fixed delays without drops (a message is used 1 + tau_ij steps after it was sent); the scenario sets a link model");
    }
    if sc.fdi.enabled {
        return refuse("the peers have no fault detection; turn it off (--fdi off)");
    }
    if across_hosts {
        return refuse("the peers run on one host (not with --hosts or --deployment)");
    }
    if !sc.external_nodes.is_empty() && a.external_node.is_empty() {
        return refuse("the scenario's [deployment] external_nodes run the consensus filter; a peer launch has no external sensor-node");
    }
    Ok(())
}

/// The checks of the flags alone: times, tolerance, observers.
fn check_args(a: &LaunchArgs) -> Result<(), IpcError> {
    check_times(a)?;
    check_tolerance(a.external_tolerance)?;
    check_observers(a)
}

/// The launch with the scenario's `[deployment] external_nodes` when `--external-node` is not
/// given (the flag replaces the file's list, as every override does); `None` when nothing
/// changes. Not across hosts (version 1 of the node interface is one host's).
fn external_from_scenario(
    o: &LaunchOptions,
    sc: &Scenario,
    target: Option<&DomainTarget>,
) -> Result<Option<LaunchOptions>, IpcError> {
    if sc.external_nodes.is_empty() || !o.args.external_node.is_empty() {
        return Ok(None);
    }
    if target.is_some() {
        return Err(IpcError::Input(
            "the scenario's [deployment] external_nodes: external sensor-nodes run on one host only, not with --hosts or --deployment".into(),
        ));
    }
    let mut with = o.clone();
    with.args.external_node = sc.external_nodes.clone();
    Ok(Some(with))
}

/// The tolerance of the comparison with the in-process run: `None` (byte for byte only) unless
/// a sensor-node is external.
fn external_tolerance(a: &LaunchArgs) -> Option<f64> {
    (!a.external_node.is_empty()).then_some(a.external_tolerance)
}

/// Runs trial 0 in process with the same gains and compares the shared files byte for byte;
/// with a `tolerance` (external sensor-nodes), a CSV that differs is also compared number for
/// number, and passes within it.
fn verify(
    v: &Verifier,
    sc: &Scenario,
    gains: ResolvedGains,
    out: &Path,
    tolerance: Option<f64>,
) -> Result<Verification, IpcError> {
    let parent = out.parent().unwrap_or(out);
    let tmp =
        tempfile::Builder::new().prefix(VERIFY_DIR_PREFIX).tempdir_in(parent).map_err(|e| IpcError::io(parent, e))?;
    in_process(v, sc, gains, tmp.path())?;
    let mut files = Vec::new();
    // with FDI the supervisor also writes fdi.csv from the tests the estimates carry
    let fdi = sc.fdi.enabled.then_some("fdi.csv");
    for f in SHARED_FILES.into_iter().chain(fdi) {
        let (a, b) = (out.join(f), tmp.path().join(f));
        let (bytes, first_difference) = match output::compare_files(&a, &b) {
            Ok(r) => r,
            Err(_) if stop_signal().is_some() => {
                return Err(IpcError::Stopped("the comparison of the files".into(), 128 + stop_signal().unwrap_or(0)))
            }
            Err(e) => return Err(e.into()),
        };
        let max_abs_difference = match (tolerance, first_difference) {
            (Some(_), Some(_)) if f.ends_with(".csv") => {
                Some(output::max_numeric_difference(&a, &b)?.unwrap_or(f64::INFINITY))
            }
            (Some(_), Some(_)) => Some(f64::INFINITY),
            (Some(_), None) => Some(0.0),
            (None, _) => None,
        };
        let identical = first_difference.is_none();
        files.push(FileCheck { file: f.to_string(), identical, bytes, first_difference, max_abs_difference });
    }
    let within = tolerance.map(|t| files.iter().all(|f| f.max_abs_difference.is_some_and(|d| d <= t)));
    Ok(Verification { identical: files.iter().all(|f| f.identical), files, tolerance, within_tolerance: within })
}

/// The prefix of the folder (beside the output folder) the in-process run of the comparison
/// writes into; removed when the comparison ends.
pub const VERIFY_DIR_PREFIX: &str = ".delaytrack-verify-";

/// How long a stopped in-process run is waited for (it stops at its next block of steps).
const STOP_JOIN: Duration = Duration::from_millis(250);

/// Runs the in-process run of the comparison into `dir` on a thread of its own, so that a stop
/// signal ends the launch at once, whatever the run's length: the signal also asks the run to
/// stop ([`crate::run::progress::request_stop`]), which it does at its next block of steps, and
/// it is waited for at most [`STOP_JOIN`] (a run that holds its trials whole, with fault
/// detection's comparison, stops only between trials: it is left to the process's exit).
fn in_process(v: &Verifier, sc: &Scenario, gains: ResolvedGains, dir: &Path) -> Result<(), IpcError> {
    let (f, sc, dir) = (v.0.clone(), sc.clone(), dir.to_path_buf());
    let run = std::thread::Builder::new()
        .name("in-process run".into())
        .spawn(move || f(&sc, gains, &dir))
        .map_err(|e| IpcError::io(Path::new("the in-process run's thread"), e))?;
    let stopped = |s: i32| IpcError::Stopped("the in-process run of the comparison".into(), 128 + s);
    loop {
        if run.is_finished() {
            let r = run.join().unwrap_or_else(|_| Err(IpcError::Child("the in-process run panicked".into())));
            return match stop_signal() {
                Some(s) if r.is_err() => Err(stopped(s)),
                _ => r,
            };
        }
        if let Some(s) = stop_signal() {
            let t0 = Instant::now();
            while !run.is_finished() && t0.elapsed() < STOP_JOIN {
                std::thread::sleep(Duration::from_millis(2));
            }
            return Err(stopped(s));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// One child process of a launch.
struct Planned {
    name: String,
    exe: PathBuf,
    args: Vec<String>,
    cpus: Option<Vec<usize>>,
}

fn plan(
    o: &LaunchOptions,
    sc: &Scenario,
    role: &RoleArgs,
    out: &Path,
    domain: Option<&super::domain::Domain>,
) -> Result<Vec<Planned>, IpcError> {
    let me = std::env::current_exe().map_err(|e| IpcError::io(Path::new("the current executable"), e))?;
    // (name, separate program, role subcommand, extra arguments)
    let mut roles: Vec<(String, &str, Vec<String>)> = Vec::new();
    if domain.is_none_or(|d| d.has_supervisor()) {
        let mut extra = vec!["--out".into(), out.display().to_string()];
        if let Some(r) = &o.args.record.record {
            let r = std::path::absolute(r).map_err(|e| IpcError::io(r, e))?;
            extra.extend(["--record".into(), r.display().to_string()]);
        }
        roles.push(("supervisor".into(), "supervisor", extra));
    }
    roles.push(("link-emulator".into(), "link-emulator", vec![]));
    if domain.is_some() {
        // the bridge has no program of its own: always `delaytrack role bridge`
        roles.push(("bridge".into(), "bridge", vec!["--out".into(), out.display().to_string()]));
    }
    let own = |i: &usize| domain.is_none_or(|d| d.local(*i)) && !o.args.external_node.contains(i);
    for i in (0..sc.n()).filter(own) {
        let mut extra = vec!["--id".into(), i.to_string()];
        if o.args.record.record.is_some() {
            // the node's link times, merged into the recording after the run
            extra.extend(["--link-times".into(), link_times::node_file(out, i).display().to_string()]);
        }
        roles.push((format!("sensor-node {i}"), "sensor-node", extra));
    }
    let mut v = Vec::new();
    for (name, prog, extra) in roles {
        let (exe, mut args) = match &o.args.bin_dir {
            Some(d) if prog != "bridge" => (d.join(prog), vec![]),
            _ => (me.clone(), vec!["role".to_string(), prog.to_string()]),
        };
        if !exe.is_file() {
            return Err(IpcError::Input(format!("cannot start {name}: {} does not exist", exe.display())));
        }
        args.extend(extra);
        args.extend(role.to_args());
        let cpus = cpus_of(&o.args.cpus, &name)?;
        v.push(Planned { name, exe, args, cpus });
    }
    Ok(v)
}

fn describe(status: &ExitStatus) -> String {
    if let Some(c) = status.code() {
        return match c {
            EXIT_TIMEOUT => "timed out".into(),
            EXIT_LAUNCHER_GONE => "lost its launcher".into(),
            c if c > 128 && c < 160 => format!("stopped on {} (exit code {c})", signal_name(c - 128)),
            c => format!("exited with code {c}"),
        };
    }
    match status.signal() {
        Some(libc::SIGBUS) => format!(
            "was killed by signal {} (SIGBUS: shared memory could not be backed; is {} full?)",
            libc::SIGBUS,
            cleanup::SHM_DIR
        ),
        Some(s) => format!("was killed by signal {s} ({})", signal_name(s)),
        None => "ended in an unknown way".into(),
    }
}

/// A child's stderr as the launcher copies it into the child's log ([`copy_stderr`]): its last
/// non-empty line and the first error writing the log, so that a child's last words reach the
/// launcher's message even when its log cannot be written (a full disk).
#[derive(Default)]
struct StderrTail(std::sync::Mutex<TailState>);

#[derive(Default)]
struct TailState {
    last: Option<String>,
    log_error: Option<String>,
    closed: bool,
}

impl StderrTail {
    fn state(&self) -> std::sync::MutexGuard<'_, TailState> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The child's last line (and why its log is incomplete), once its stderr has closed or
    /// after 1 s.
    fn detail(&self) -> Option<String> {
        let t0 = Instant::now();
        while !self.state().closed && t0.elapsed() < Duration::from_secs(1) {
            std::thread::sleep(Duration::from_millis(10));
        }
        let st = self.state();
        match (&st.last, &st.log_error) {
            (Some(l), Some(e)) => Some(format!("{l} (its log is incomplete: {e})")),
            (Some(l), None) => Some(l.clone()),
            (None, Some(e)) => Some(format!("its log could not be written: {e}")),
            (None, None) => None,
        }
    }
}

/// Copies a child's stderr into its log `log` (at `path`) line by line in a thread, keeping the
/// last line in `tail`; a failed write stops the copy into the log, not the reading.
fn copy_stderr(from: std::process::ChildStderr, mut log: std::fs::File, path: PathBuf, tail: Arc<StderrTail>) {
    use std::io::{BufRead, Write};
    std::thread::spawn(move || {
        let mut r = std::io::BufReader::new(from);
        let mut line = Vec::new();
        loop {
            line.clear();
            if !matches!(r.read_until(b'\n', &mut line), Ok(n) if n > 0) {
                break;
            }
            let mut st = tail.state();
            if st.log_error.is_none() {
                if let Err(e) = log.write_all(&line) {
                    st.log_error = Some(format!("{}: {e}", path.display()));
                }
            }
            let text = String::from_utf8_lossy(&line).trim().to_string();
            if !text.is_empty() {
                st.last = Some(text);
            }
        }
        tail.state().closed = true;
    });
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) with the pid of a child we spawned and have not reaped yet.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

/// Why the run ended early.
enum Ending {
    Failed(String),
    Stopped(i32),
}

fn run_children(
    o: &LaunchOptions,
    sc: &Scenario,
    plan: &[Planned],
    out: &Path,
    prefix: &str,
    cfg: &Config,
) -> Result<Vec<ChildInfo>, IpcError> {
    let (tx, rx) = mpsc::channel::<(usize, std::io::Result<ExitStatus>, Option<f64>)>();
    let mut rt_warned = false;
    let mut sched: Vec<Option<String>> = Vec::new();
    let launcher = std::process::id();
    let mut pids: Vec<u32> = Vec::new();
    let mut logs: Vec<Arc<StderrTail>> = Vec::new();
    let mut running: BTreeSet<usize> = BTreeSet::new();
    let mut ending: Option<Ending> = None;
    for (idx, p) in plan.iter().enumerate() {
        let log = out.join("logs").join(format!("{}.log", p.name.replace(' ', "-")));
        let spawned = std::fs::File::create(&log).map_err(|e| IpcError::io(&log, e)).and_then(|f| {
            let mut c = Command::new(&p.exe);
            c.args(&p.args).stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::piped()).env("NO_COLOR", "1");
            let cpus = p.cpus.clone();
            let prio = o.args.rt_priority;
            // SAFETY: only async-signal-safe calls between fork and exec.
            unsafe {
                c.pre_exec(move || {
                    if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    if let Some(cpus) = &cpus {
                        super::sched::set_affinity(0, cpus)?;
                    }
                    if let Some(p) = prio {
                        // not permitted: the launcher sees SCHED_OTHER and warns
                        let _ = super::sched::set_rt_priority(0, p);
                    }
                    // the launcher may have died before the prctl took effect
                    if libc::getppid() as u32 != launcher {
                        libc::_exit(EXIT_LAUNCHER_GONE);
                    }
                    Ok(())
                });
            }
            let mut child = c.spawn().map_err(|e| IpcError::io(&p.exe, e))?;
            let tail = Arc::new(StderrTail::default());
            if let Some(err) = child.stderr.take() {
                copy_stderr(err, f, log.clone(), tail.clone());
            }
            Ok((child, tail))
        });
        match spawned {
            Ok((child, tail)) => {
                pids.push(child.id());
                logs.push(tail);
                running.insert(idx);
                let class = o.args.rt_priority.map(|_| super::sched::current_class(child.id() as i32));
                sched.push(class.map(|c| c.label()));
                if let Some(p) = o.args.rt_priority {
                    if !rt_warned && class == Some(super::sched::SchedClass::Other) {
                        rt_warned = true;
                        eprintln!(
                            "warning: --rt-priority {p}: SCHED_FIFO is not permitted here (needs CAP_SYS_NICE or RLIMIT_RTPRIO); the roles run in SCHED_OTHER"
                        );
                    }
                }
                let tx = tx.clone();
                std::thread::spawn(move || {
                    let child: Child = child;
                    let (r, cpu) = reap(child);
                    let _ = tx.send((idx, r, cpu));
                });
            }
            Err(e) => {
                ending = Some(Ending::Failed(format!("could not start {}: {e}", p.name)));
                break;
            }
        }
    }
    drop(tx);
    let mut children: Vec<ChildInfo> = plan
        .iter()
        .zip(&pids)
        .map(|(p, &pid)| ChildInfo { name: p.name.clone(), pid, cpu_s: None, sched: None })
        .collect();
    for (c, s) in children.iter_mut().zip(sched) {
        c.sched = s;
    }
    let (launcher_start, boot_id) = (lifecycle::start_time(launcher), lifecycle::boot_id());
    let info = |status: String| LaunchJson {
        prefix: prefix.to_string(),
        launcher_pid: launcher,
        launcher_start,
        boot_id: boot_id.clone(),
        root_path: cfg.global.root_path().to_string(),
        children: children.clone(),
        stop_latency_s: stop_latency(&status),
        status,
        verification: None,
    };
    output::write_json(&out.join("launch.json"), &info("running".into()))?;
    let observer_done = Arc::new(AtomicBool::new(false));
    let observer = o.observer.as_ref().filter(|_| ending.is_none()).map(|hook| {
        let (hook, out, done) = (hook.0.clone(), out.to_path_buf(), observer_done.clone());
        std::thread::spawn(move || hook(out, done))
    });
    let phase =
        Ui { quiet: o.quiet }.phase(&format!("running the deployment ({} processes, {} steps)", plan.len(), sc.steps));
    let watch = super::external::ExternalWatch::new(cfg, &o.args.external_node);
    let r = wait_children(o, sc, plan, out, prefix, (&children, &info), (pids, logs), running, ending, rx, &watch);
    phase.finish_and_clear();
    observer_done.store(true, Ordering::SeqCst);
    if let Some(t) = observer {
        if t.join().is_err() {
            eprintln!("warning: the observer thread panicked");
        }
    }
    r
}

/// Waits for every child, stops the others when one fails or a stop signal comes.
#[allow(clippy::too_many_arguments)]
fn wait_children(
    o: &LaunchOptions,
    sc: &Scenario,
    plan: &[Planned],
    out: &Path,
    prefix: &str,
    (children, info): (&[ChildInfo], &dyn Fn(String) -> LaunchJson),
    (pids, logs): (Vec<u32>, Vec<Arc<StderrTail>>),
    mut running: BTreeSet<usize>,
    mut ending: Option<Ending>,
    rx: mpsc::Receiver<(usize, std::io::Result<ExitStatus>, Option<f64>)>,
    watch: &super::external::ExternalWatch,
) -> Result<Vec<ChildInfo>, IpcError> {
    // CPU time of each child, from wait4
    let mut cpu_s: Vec<Option<f64>> = vec![None; plan.len()];
    let run_limit = Duration::from_secs_f64(o.run_timeout_s.unwrap_or_else(|| {
        let per_step = match o.args.mode {
            Mode::Lockstep => 0.005,
            Mode::Realtime => o.args.period_ms / 1e3 + 0.005,
        };
        30.0 + 3.0 * o.args.timeout_s + sc.steps as f64 * per_step
    }));
    let started = Instant::now();
    // time the launcher itself ran (a Ctrl-Z stop does not count against the run limit)
    let mut active = Duration::ZERO;
    let mut last = Instant::now();
    let mut stop_sent: Option<Instant> = None;
    let mut killed = false;
    let stop_all = |running: &BTreeSet<usize>| {
        for &i in running {
            signal(pids[i], libc::SIGTERM);
            // a stopped child acts on SIGTERM only once it runs again
            signal(pids[i], libc::SIGCONT);
        }
    };
    if ending.is_some() {
        stop_all(&running);
        stop_sent = Some(Instant::now());
    }
    while !running.is_empty() {
        let gap = last.elapsed();
        last = Instant::now();
        active += gap.min(lifecycle::STALL);
        if stop_sent.is_none() {
            if let Some(s) = stop_signal() {
                ending = Some(Ending::Stopped(s));
                stop_all(&running);
                stop_sent = Some(Instant::now());
            } else if active > run_limit {
                let names: Vec<&str> = running.iter().map(|&i| plan[i].name.as_str()).collect();
                ending = Some(Ending::Failed(format!(
                    "the run exceeded {:.0} s; still running: {}",
                    run_limit.as_secs_f64(),
                    names.join(", ")
                )));
                stop_all(&running);
                stop_sent = Some(Instant::now());
            } else if let Some(gone) = watch.poll() {
                ending = Some(Ending::Failed(gone));
                stop_all(&running);
                stop_sent = Some(Instant::now());
            }
        } else if stop_sent.is_some_and(|t| t.elapsed() > GRACE) {
            if !killed {
                for &i in &running {
                    signal(pids[i], libc::SIGKILL);
                }
                killed = true;
                stop_sent = Some(Instant::now());
            } else {
                let names: Vec<&str> = running.iter().map(|&i| plan[i].name.as_str()).collect();
                return Err(IpcError::Child(format!("could not reap {} after SIGKILL", names.join(", "))));
            }
        }
        let (idx, r) = match rx.recv_timeout(lifecycle::POLL_SLICE) {
            Ok((i, r, cpu)) => {
                cpu_s[i] = cpu;
                (i, r)
            }
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        running.remove(&idx);
        let ok = matches!(&r, Ok(s) if s.success());
        if ok || ending.is_some() {
            continue;
        }
        // a child that ended on SIGINT/SIGTERM/SIGHUP while the launcher got the same (Ctrl-C
        // reaches the whole process group) is part of the stop, not a failure
        let stop_exit = matches!(&r, Ok(s) if s.code().is_some_and(|c| [129, 130, 143].contains(&c)));
        if stop_exit {
            std::thread::sleep(Duration::from_millis(100));
            if let Some(s) = stop_signal() {
                ending = Some(Ending::Stopped(s));
                stop_all(&running);
                stop_sent = Some(Instant::now());
                continue;
            }
        }
        ending = Some(Ending::Failed(failure_headline(plan, &pids, &logs, &running, idx, &r)));
        stop_all(&running);
        stop_sent = Some(Instant::now());
    }
    end_of_run(ending, children, cpu_s, info, out, prefix, started.elapsed().as_secs_f64())
}

/// The headline of the first failed child `idx` (ended with `r`): its name, pid, cause and last
/// line of stderr, after the peers that are stopped or traced (the likely cause of a timeout).
fn failure_headline(
    plan: &[Planned],
    pids: &[u32],
    logs: &[Arc<StderrTail>],
    running: &BTreeSet<usize>,
    idx: usize,
    r: &std::io::Result<ExitStatus>,
) -> String {
    let why = match r {
        Ok(s) => describe(s),
        Err(e) => format!("could not be waited for: {e}"),
    };
    let detail = logs[idx].detail().map(|l| format!(": {l}")).unwrap_or_default();
    let headline = format!("{} (pid {}) {why}{detail}", plan[idx].name, pids[idx]);
    // the process that stopped making progress, if one is stopped or traced
    let frozen: Vec<String> = running
        .iter()
        .filter_map(|&i| match proc_state(pids[i]) {
            Some(st @ ('T' | 't')) => Some(format!(
                "{} (pid {}) is {} and made no progress",
                plan[i].name,
                pids[i],
                if st == 'T' { "stopped (SIGSTOP or Ctrl-Z)" } else { "stopped by a debugger or tracer" }
            )),
            _ => None,
        })
        .collect();
    match frozen.is_empty() {
        true => headline,
        false => format!("{}; then {headline}", frozen.join("; ")),
    }
}

/// What a run that has reaped every child returns: the children with their CPU times, or the
/// failure or stop (written into `launch.json`).
fn end_of_run(
    ending: Option<Ending>,
    children: &[ChildInfo],
    cpu_s: Vec<Option<f64>>,
    info: &dyn Fn(String) -> LaunchJson,
    out: &Path,
    prefix: &str,
    elapsed: f64,
) -> Result<Vec<ChildInfo>, IpcError> {
    match ending {
        None => {
            let mut children = children.to_vec();
            for (c, t) in children.iter_mut().zip(cpu_s) {
                c.cpu_s = t;
            }
            Ok(children)
        }
        Some(Ending::Failed(f)) => {
            let mut msg = format!(
                "launch {prefix} failed: {f}; the other processes were stopped (logs in {})",
                out.join("logs").display()
            );
            // the failure is the message; a launch.json that cannot be written (a full disk) is
            // said after it
            if let Err(e) = output::write_json(&out.join("launch.json"), &info(format!("failed: {f}"))) {
                msg.push_str(&format!("; launch.json not updated: {e}"));
            }
            Err(IpcError::Child(msg))
        }
        Some(Ending::Stopped(s)) => {
            let after =
                lifecycle::since_stop_signal_s().map(|t| format!(" ({t:.2} s after the signal)")).unwrap_or_default();
            let msg = format!(
                "launch {prefix} stopped by {} after {elapsed:.2} s: {} processes stopped and reaped{after}",
                signal_name(s),
                children.len(),
            );
            output::write_json(&out.join("launch.json"), &info(format!("stopped: {}", signal_name(s))))?;
            Err(IpcError::Stopped(msg, 128 + s))
        }
    }
}

/// Waits for `child` with wait4(2): its exit status and the CPU time (user + system) it used.
fn reap(mut child: Child) -> (std::io::Result<ExitStatus>, Option<f64>) {
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: a zeroed rusage is valid; wait4 writes status and rusage of our own child.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    loop {
        // SAFETY: see above.
        let r = unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
        if r == pid {
            let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
            return (Ok(ExitStatus::from_raw(status)), Some(t(ru.ru_utime) + t(ru.ru_stime)));
        }
        let e = std::io::Error::last_os_error();
        if e.raw_os_error() != Some(libc::EINTR) {
            return (child.wait(), None);
        }
    }
}

#[cfg(test)]
mod cpu_rule_tests {
    use super::cpus_of;

    /// `--cpus` rules: a bare list applies to every role, ROLE=LIST to that role, sensor-node to
    /// every node and sensor-node-I to one; later rules win; an unknown role is an input error.
    #[test]
    fn cpu_rules_select_roles() {
        let r = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let rules = r(&["0-1", "link-emulator=1", "sensor-node=0", "sensor-node-3=1"]);
        assert_eq!(cpus_of(&rules, "supervisor").unwrap(), Some(vec![0, 1]));
        assert_eq!(cpus_of(&rules, "link-emulator").unwrap(), Some(vec![1]));
        assert_eq!(cpus_of(&rules, "sensor-node 2").unwrap(), Some(vec![0]));
        assert_eq!(cpus_of(&rules, "sensor-node 3").unwrap(), Some(vec![1]));
        assert_eq!(cpus_of(&[], "supervisor").unwrap(), None);
        let e = cpus_of(&r(&["emu=1"]), "supervisor").unwrap_err();
        assert_eq!(e.exit_code(), 2);
        assert!(e.to_string().contains("emu"));
    }
}

#[cfg(test)]
mod verdict_tests {
    use super::{LateBudget, Verdict};

    /// `--max-late-ticks`: a count, a percentage or a fraction; out-of-range and malformed
    /// values are refused with a message; the allowed count of a fraction rounds down.
    #[test]
    fn late_budgets_parse_and_count() {
        assert_eq!("200".parse::<LateBudget>(), Ok(LateBudget::Count(200)));
        assert_eq!("10%".parse::<LateBudget>(), Ok(LateBudget::Fraction(0.1)));
        assert_eq!("0.25".parse::<LateBudget>(), Ok(LateBudget::Fraction(0.25)));
        for bad in ["-1", "150%", "1.5", "ten", ""] {
            assert!(bad.parse::<LateBudget>().is_err(), "{bad:?} accepted");
        }
        assert_eq!(LateBudget::Fraction(0.1).allowed(2000), 200);
        assert_eq!(LateBudget::Fraction(0.1).allowed(19), 1);
        assert_eq!(LateBudget::Count(5).allowed(2), 5);
        assert_eq!(LateBudget::default().to_string(), "10%");
    }

    /// The verdict: a differing file wins over late ticks; lateness counts only in real time
    /// and only above the budget; the exit codes are 0, 3 and 4.
    #[test]
    fn verdicts_follow_the_comparison_then_the_late_ticks() {
        use super::{FileCheck, Verification};
        let v = |same: bool| Verification {
            identical: same,
            files: vec![
                FileCheck {
                    file: "estimates.csv".into(),
                    identical: same,
                    bytes: 1,
                    first_difference: None,
                    max_abs_difference: None,
                },
                FileCheck {
                    file: "truth.csv".into(),
                    identical: true,
                    bytes: 1,
                    first_difference: None,
                    max_abs_difference: None,
                },
            ],
            tolerance: None,
            within_tolerance: None,
        };
        let mut s: crate::deploy::summary::DeploymentSummary =
            serde_json::from_str(include_str!("../../tests/fixtures/summary-realtime.json")).unwrap();
        s.steps = 1000;
        s.ticks_late = 100;
        let b = LateBudget::default();
        assert_eq!(Verdict::of(Some(&v(true)), Some(&s), b), Verdict::Ok);
        s.ticks_late = 101;
        let late = Verdict::of(Some(&v(true)), Some(&s), b);
        assert_eq!(late.exit_code(), 4);
        assert!(late.status().starts_with("late: 101 of 1000 ticks late"), "{}", late.status());
        let diff = Verdict::of(Some(&v(false)), Some(&s), b);
        assert_eq!(diff, Verdict::Different { files: vec!["estimates.csv".into()] });
        assert_eq!(diff.exit_code(), 3);
        s.mode = crate::deploy::Mode::Lockstep;
        assert_eq!(Verdict::of(None, Some(&s), b), Verdict::Ok);
    }
}
