//! `delaytrack launch`: starts the supervisor, the link emulator and one sensor-node per sensor
//! for a scenario, waits, reaps every child, and on any failure stops the others and names the
//! process that failed and why. Before and after, it removes the shared-memory files of its own
//! launch and of crashed earlier launches.
//!
//! Isolation: every launch gets its own iceoryx2 prefix `dtl<launcher pid>x<nonce>_` (all its
//! files in /dev/shm start with it) and its own root directory `<root-path>/<prefix>/`. The
//! launcher writes into the output folder:
//! - `gains.json`: the gains, resolved once (children read them, so `tuned` runs once);
//! - `iceoryx2.toml`: the effective iceoryx2 config of this launch (children load it);
//! - `launch.json`: prefix, launcher pid and every child's name and pid;
//! - `logs/<child>.log`: each child's stderr.

use std::collections::BTreeSet;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use serde::Serialize;

use super::{check_limits, mono_ns, Ctx, IpcError, Mode, RoleArgs};
use crate::commands::{resolve_gains, Ui};
use crate::gain::GainsFile;
use crate::output;
use crate::scenario::{Overrides, Scenario};

/// The built-in copy of `ipc_config/iceoryx2.toml`.
pub const ICEORYX2_TOML: &str = include_str!("../../ipc_config/iceoryx2.toml");
/// Every launch prefix starts with this.
pub const PREFIX_TAG: &str = "dtl";

/// What `delaytrack launch` was asked to do.
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    pub scenario: Option<PathBuf>,
    pub overrides: Overrides,
    /// Use these gains instead of resolving the scenario's.
    pub gains: Option<PathBuf>,
    /// iceoryx2 settings (default: the built-in copy of ipc_config/iceoryx2.toml).
    pub iox_config: Option<PathBuf>,
    pub mode: Mode,
    pub period_ms: f64,
    pub out: PathBuf,
    /// Every wait of every child gives up after this long.
    pub timeout_s: f64,
    /// The whole run gives up after this long (default: derived from steps and mode).
    pub run_timeout_s: Option<f64>,
    /// Folder of the `supervisor`, `sensor-node`, `link-emulator` binaries (default: next to
    /// the running executable).
    pub bin_dir: Option<PathBuf>,
    pub quiet: bool,
}

/// What a successful launch reports.
#[derive(Debug, Clone)]
pub struct LaunchReport {
    pub prefix: String,
    pub summary: serde_json::Value,
    pub out: PathBuf,
}

#[derive(Debug, Serialize)]
struct ChildInfo {
    name: String,
    pid: u32,
}

#[derive(Debug, Serialize)]
struct LaunchJson {
    prefix: String,
    launcher_pid: u32,
    root_path: String,
    children: Vec<ChildInfo>,
}

fn io_err(p: &Path, e: impl std::fmt::Display) -> IpcError {
    IpcError::Io { path: p.display().to_string(), msg: e.to_string() }
}

/// The base iceoryx2 config: the file given, else the built-in copy of ipc_config/iceoryx2.toml.
pub fn base_config(path: Option<&Path>) -> Result<Config, IpcError> {
    match path {
        Some(p) => {
            let fp =
                FilePath::new(p.display().to_string().as_bytes()).ctx("launch", &format!("naming {}", p.display()))?;
            Config::from_file(&fp).ctx("launch", &format!("loading the iceoryx2 config {}", p.display()))
        }
        None => toml::from_str::<Config>(ICEORYX2_TOML)
            .map_err(|e| io_err(Path::new("built-in ipc_config/iceoryx2.toml"), e)),
    }
}

/// `base` with the launch's prefix and root directory.
pub fn launch_config(base: &Config, prefix: &str) -> Result<Config, IpcError> {
    let mut cfg = base.clone();
    cfg.global.prefix = FileName::new(prefix.as_bytes()).ctx("launch", &format!("using prefix {prefix}"))?;
    let root = format!("{}{prefix}/", base_root(base));
    cfg.global.set_root_path(
        &iceoryx2::prelude::Path::new(root.as_bytes()).ctx("launch", &format!("using root path {root}"))?,
    );
    Ok(cfg)
}

fn base_root(base: &Config) -> String {
    let r = base.global.root_path().to_string();
    if r.ends_with('/') {
        r
    } else {
        format!("{r}/")
    }
}

/// Runs a whole deployment. On failure, names the process that failed first and why.
pub fn launch(o: &LaunchOptions) -> Result<LaunchReport, IpcError> {
    let base = base_config(o.iox_config.as_deref())?;
    sweep_stale(&base);
    let sc = Scenario::load(o.scenario.as_deref(), &o.overrides)?;
    check_limits(&sc)?;
    if o.mode == Mode::Realtime && !(o.period_ms.is_finite() && o.period_ms > 0.0) {
        return Err(IpcError::Input(format!("--period-ms must be a number > 0, got {}", o.period_ms)));
    }
    if !(o.timeout_s.is_finite() && o.timeout_s > 0.0) {
        return Err(IpcError::Input(format!("--timeout-s must be a number > 0, got {}", o.timeout_s)));
    }
    std::fs::create_dir_all(o.out.join("logs")).map_err(|e| io_err(&o.out, e))?;
    let out = o.out.canonicalize().map_err(|e| io_err(&o.out, e))?;
    // gains, resolved once
    let gains_path = out.join("gains.json");
    let record: GainsFile = match &o.gains {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| io_err(p, e))?;
            GainsFile::parse(&text, &p.display().to_string(), sc.n())?.0
        }
        None => resolve_gains(&sc, Ui { quiet: o.quiet })?.record,
    };
    output::write_json(&gains_path, &record)?;

    let prefix = format!("{PREFIX_TAG}{}x{:06x}_", std::process::id(), (mono_ns() / 1000) & 0xff_ffff);
    let cfg = launch_config(&base, &prefix)?;
    let cfg_path = out.join("iceoryx2.toml");
    let text = toml::to_string(&cfg).map_err(|e| io_err(&cfg_path, e))?;
    std::fs::write(&cfg_path, text).map_err(|e| io_err(&cfg_path, e))?;

    let role = RoleArgs {
        scenario: match &o.scenario {
            Some(p) => Some(p.canonicalize().map_err(|e| io_err(p, e))?),
            None => None,
        },
        steps: o.overrides.steps,
        seed: o.overrides.seed,
        delays: o.overrides.delays.clone(),
        faults: o.overrides.faults.clone(),
        fdi: o.overrides.fdi.clone(),
        gains: gains_path,
        iox_config: cfg_path,
        mode: o.mode,
        period_ms: o.period_ms,
        timeout_s: o.timeout_s,
    };
    let bin_dir = match &o.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()
            .map_err(|e| io_err(Path::new("current executable"), e))?
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from(".")),
    };
    let mut plan: Vec<(String, String, Vec<String>)> = vec![
        (
            "supervisor".into(),
            "supervisor".into(),
            [vec!["--out".into(), out.display().to_string()], role.to_args()].concat(),
        ),
        ("link-emulator".into(), "link-emulator".into(), role.to_args()),
    ];
    for i in 0..sc.n() {
        plan.push((
            format!("sensor-node {i}"),
            "sensor-node".into(),
            [vec!["--id".into(), i.to_string()], role.to_args()].concat(),
        ));
    }

    let result = run_children(o, &sc, &plan, &bin_dir, &out, &prefix, &cfg);
    let leftovers = cleanup_prefix(&cfg, &prefix);
    result?;
    if !leftovers.is_empty() {
        return Err(IpcError::Child(format!(
            "launch {prefix}: shared-memory files left after clean-up: {}",
            leftovers.join(", ")
        )));
    }
    let sp = out.join("summary.json");
    let text = std::fs::read_to_string(&sp).map_err(|e| io_err(&sp, e))?;
    let summary: serde_json::Value = serde_json::from_str(&text).map_err(|e| io_err(&sp, e))?;
    Ok(LaunchReport { prefix, summary, out })
}

fn describe(status: &ExitStatus) -> String {
    if let Some(c) = status.code() {
        return format!("exited with code {c}");
    }
    match status.signal() {
        Some(s) => format!("was killed by signal {s} ({})", signal_name(s)),
        None => "ended in an unknown way".into(),
    }
}

fn signal_name(s: i32) -> &'static str {
    match s {
        libc::SIGKILL => "SIGKILL",
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        libc::SIGBUS => "SIGBUS",
        libc::SIGPIPE => "SIGPIPE",
        _ => "signal",
    }
}

fn last_log_line(p: &Path) -> Option<String> {
    let text = std::fs::read_to_string(p).ok()?;
    text.lines().rev().find(|l| !l.trim().is_empty()).map(|l| l.trim().to_string())
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) with a pid of a child we spawned and have not reaped yet.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

fn run_children(
    o: &LaunchOptions,
    sc: &Scenario,
    plan: &[(String, String, Vec<String>)],
    bin_dir: &Path,
    out: &Path,
    prefix: &str,
    cfg: &Config,
) -> Result<(), IpcError> {
    let (tx, rx) = mpsc::channel::<(usize, std::io::Result<ExitStatus>)>();
    let mut pids: Vec<u32> = Vec::new();
    let mut logs: Vec<PathBuf> = Vec::new();
    let mut running: BTreeSet<usize> = BTreeSet::new();
    let mut failure: Option<String> = None;
    for (idx, (name, bin, args)) in plan.iter().enumerate() {
        let exe = bin_dir.join(bin);
        let log = out.join("logs").join(format!("{}.log", name.replace(' ', "-")));
        let spawned = std::fs::File::create(&log).map_err(|e| io_err(&log, e)).and_then(|f| {
            Command::new(&exe)
                .args(args)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::from(f))
                .spawn()
                .map_err(|e| io_err(&exe, e))
        });
        match spawned {
            Ok(child) => {
                pids.push(child.id());
                logs.push(log);
                running.insert(idx);
                let tx = tx.clone();
                std::thread::spawn(move || {
                    let mut child: Child = child;
                    let r = child.wait();
                    let _ = tx.send((idx, r));
                });
            }
            Err(e) => {
                failure = Some(format!("could not start {name}: {e}"));
                break;
            }
        }
    }
    drop(tx);
    let info = LaunchJson {
        prefix: prefix.to_string(),
        launcher_pid: std::process::id(),
        root_path: cfg.global.root_path().to_string(),
        children: plan.iter().zip(&pids).map(|((n, _, _), &pid)| ChildInfo { name: n.clone(), pid }).collect(),
    };
    output::write_json(&out.join("launch.json"), &info)?;

    let run_limit = Duration::from_secs_f64(o.run_timeout_s.unwrap_or_else(|| {
        let per_step = match o.mode {
            Mode::Lockstep => 0.005,
            Mode::Realtime => o.period_ms / 1e3 + 0.005,
        };
        30.0 + 3.0 * o.timeout_s + sc.steps as f64 * per_step
    }));
    let started = Instant::now();
    let mut stop_sent: Option<Instant> = None;
    let mut killed = false;
    if failure.is_some() {
        for &i in &running {
            signal(pids[i], libc::SIGTERM);
        }
        stop_sent = Some(Instant::now());
    }
    while !running.is_empty() {
        let wait = match stop_sent {
            Some(t) => Duration::from_secs(3).saturating_sub(t.elapsed()),
            None => run_limit.saturating_sub(started.elapsed()),
        };
        match rx.recv_timeout(wait.max(Duration::from_millis(1))) {
            Ok((idx, r)) => {
                running.remove(&idx);
                let name = &plan[idx].0;
                let ok = matches!(&r, Ok(s) if s.success());
                if !ok && failure.is_none() {
                    let why = match &r {
                        Ok(s) => describe(s),
                        Err(e) => format!("could not be waited for: {e}"),
                    };
                    let detail = last_log_line(&logs[idx]).map(|l| format!(": {l}")).unwrap_or_default();
                    failure = Some(format!("{name} (pid {}) {why}{detail}", pids[idx]));
                }
                if !ok && stop_sent.is_none() {
                    for &i in &running {
                        signal(pids[i], libc::SIGTERM);
                    }
                    stop_sent = Some(Instant::now());
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {
                if stop_sent.is_none() {
                    let names: Vec<&str> = running.iter().map(|&i| plan[i].0.as_str()).collect();
                    failure = Some(format!(
                        "the run exceeded {:.0} s; still running: {}",
                        run_limit.as_secs_f64(),
                        names.join(", ")
                    ));
                    for &i in &running {
                        signal(pids[i], libc::SIGTERM);
                    }
                    stop_sent = Some(Instant::now());
                } else if !killed {
                    for &i in &running {
                        signal(pids[i], libc::SIGKILL);
                    }
                    killed = true;
                    stop_sent = Some(Instant::now());
                } else {
                    let names: Vec<&str> = running.iter().map(|&i| plan[i].0.as_str()).collect();
                    return Err(IpcError::Child(format!("could not reap {} after SIGKILL", names.join(", "))));
                }
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    match failure {
        None => Ok(()),
        Some(f) => Err(IpcError::Child(format!(
            "launch {prefix} failed: {f}; the other processes were stopped (logs in {})",
            out.join("logs").display()
        ))),
    }
}

/// Removes everything of one launch prefix: stale nodes, the global management segment, any
/// remaining file of the prefix in /dev/shm, and the launch's root directory. Returns the names
/// of files that could not be removed. Only call when no process of the prefix runs.
pub fn cleanup_prefix(cfg: &Config, prefix: &str) -> Vec<String> {
    let _ = Node::<ipc::Service>::list(cfg, |state| {
        if let NodeState::Dead(v) = state {
            let _ = v.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
    // SAFETY: no process of this prefix runs any more (all children are reaped).
    let _ = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(cfg) };
    let mut left = Vec::new();
    if let Ok(rd) = std::fs::read_dir("/dev/shm") {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if name.starts_with(prefix) && std::fs::remove_file(e.path()).is_err() && e.path().exists() {
                left.push(name);
            }
        }
    }
    let root = cfg.global.root_path().to_string();
    if root.contains(prefix) {
        let _ = std::fs::remove_dir_all(&root);
    }
    left
}

/// The launcher pid encoded in a prefix `dtl<pid>x<nonce>_...`.
pub fn prefix_of(name: &str) -> Option<(String, u32)> {
    let rest = name.strip_prefix(PREFIX_TAG)?;
    let x = rest.find('x')?;
    let pid: u32 = rest[..x].parse().ok()?;
    let us = rest.find('_')?;
    if us <= x || !rest[x + 1..us].chars().all(|c| c.is_ascii_hexdigit()) {
        return None;
    }
    Some((format!("{PREFIX_TAG}{}", &rest[..=us]), pid))
}

fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks whether the process exists.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

/// Cleans the resources of earlier launches whose launcher no longer runs.
pub fn sweep_stale(base: &Config) {
    let mut stale = BTreeSet::new();
    if let Ok(rd) = std::fs::read_dir("/dev/shm") {
        for e in rd.flatten() {
            if let Some((p, pid)) = prefix_of(&e.file_name().to_string_lossy()) {
                if !alive(pid) {
                    stale.insert(p);
                }
            }
        }
    }
    if let Ok(rd) = std::fs::read_dir(base_root(base)) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if let Some((p, pid)) = prefix_of(&name) {
                if !alive(pid) && p == name {
                    stale.insert(p);
                }
            }
        }
    }
    for p in stale {
        if let Ok(cfg) = launch_config(base, &p) {
            let left = cleanup_prefix(&cfg, &p);
            if left.is_empty() {
                tracing::info!("removed the stale resources of launch {p}");
            } else {
                tracing::warn!("stale files of launch {p} could not be removed: {}", left.join(", "));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefix_parsing() {
        assert_eq!(prefix_of("dtl123x00ab12_deadbeef.data"), Some(("dtl123x00ab12_".into(), 123)));
        assert_eq!(prefix_of("dtl123_x"), None);
        assert_eq!(prefix_of("iox2_abc"), None);
    }

    #[test]
    fn built_in_config_parses() {
        let c = base_config(None).unwrap();
        let l = launch_config(&c, "dtl1x000001_").unwrap();
        assert_eq!(l.global.prefix.to_string(), "dtl1x000001_");
        assert!(l.global.root_path().to_string().ends_with("/dtl1x000001_/"));
    }
}
