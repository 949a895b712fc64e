//! `delaytrack launch --hosts K`: K domains on this machine, connected only through Zenoh over
//! 127.0.0.1 (module [`super::domain`]). The demo and the test of a multi-host run: the
//! launcher writes a deployment file (`<out>/deployment.toml`, hosts `h0 .. h<K-1>`, the
//! supervisor on `h0`), resolves the gains once, and starts one domain launcher per host
//! (`delaytrack launch --deployment <out>/deployment.toml --host hD --out <out>/hD`), exactly as
//! each machine of a real run would; each has its own iceoryx2 prefix and root path. It reaps
//! every one by pid; when one fails it waits up to [`super::launch::GRACE`] for the others to
//! notice (their bridges see the lost domain), then stops them. After the run it removes the
//! shared memory of any domain that could not clean its own (one that was killed).

use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::cleanup::{check_root_safety, sweep_stale};
use super::config::{base_config, base_root};
use super::domain::{placement, DeploymentFile};
use super::launch::{LaunchJson, LaunchOptions, Verification, GRACE, SHARED_FILES};
use super::lifecycle::{self, install_stop_handler, mono_ns, signal_name, stop_signal};
use super::summary::DeploymentSummary;
use super::{check_limits, IpcError, Mode};
use crate::io::output;
use crate::run::scenario::Scenario;

/// What `--hosts` adds to a launch.
#[derive(Debug, Clone)]
pub struct HostsOptions {
    pub hosts: usize,
    /// `0,0,1,1,...`: the domain of each sensor (default round-robin).
    pub placement: Option<String>,
    /// Host `d` listens on `127.0.0.1:<port_base + d>` (default: free ports chosen by the
    /// system).
    pub port_base: Option<u16>,
}

/// One domain of a `--hosts` run, in `<out>/hosts.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DomainInfo {
    pub host: String,
    pub sensors: Vec<usize>,
    pub endpoint: String,
    /// The domain launcher's pid.
    pub pid: u32,
    pub prefix: Option<String>,
    pub root_path: Option<String>,
    pub out: PathBuf,
    /// `ok` or why it failed.
    pub status: String,
}

/// `<out>/hosts.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HostsJson {
    pub run: String,
    pub placement: Vec<usize>,
    pub domains: Vec<DomainInfo>,
    pub verification: Option<Verification>,
    /// Each bridge's `bridge.json`.
    pub bridges: Vec<serde_json::Value>,
}

/// What a successful `--hosts` launch reports.
#[derive(Debug, Clone)]
pub struct HostsReport {
    pub json: HostsJson,
    pub summary: DeploymentSummary,
    pub out: PathBuf,
    pub verdict: super::launch::Verdict,
}

/// Free TCP ports on 127.0.0.1, one per domain (bound together, so they differ, then released).
pub(crate) fn free_ports(k: usize) -> Result<Vec<u16>, IpcError> {
    let ls = (0..k)
        .map(|_| std::net::TcpListener::bind("127.0.0.1:0"))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| IpcError::io(Path::new("127.0.0.1:0"), e))?;
    ls.iter().map(|l| l.local_addr().map(|a| a.port()).map_err(|e| IpcError::io(Path::new("127.0.0.1"), e))).collect()
}

fn describe(status: &ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with code {c}"),
        (_, Some(s)) => format!("was killed by signal {s} ({})", signal_name(s)),
        _ => "ended in an unknown way".into(),
    }
}

fn last_error_line(p: &Path) -> Option<String> {
    let text = std::fs::read_to_string(p).ok()?;
    let lines: Vec<&str> = text.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    lines.iter().rev().find(|l| l.starts_with("error")).or(lines.last()).map(|l| l.to_string())
}

/// Runs K domains on this machine (module docs).
pub fn launch_hosts(o: &LaunchOptions, h: &HostsOptions) -> Result<HostsReport, IpcError> {
    if !cfg!(feature = "zenoh") {
        return Err(IpcError::no_zenoh("--hosts"));
    }
    install_stop_handler();
    let base = base_config(o.args.iox_config.as_deref())?;
    check_root_safety(&base_root(&base))?;
    let p = prepare(o, h)?;
    let me = std::env::current_exe().map_err(|e| IpcError::io(Path::new("the current executable"), e))?;
    let sc_args = o.args.children_sc()?.to_args();
    let started = start_domains(o, &p, &me, &sc_args);
    let names: Vec<String> = p.file.hosts.iter().map(|h| h.name.clone()).collect();
    let ended = wait_domains(o, &p, &names, started);
    // a killed domain could not remove its shared memory: every launch that is no longer alive
    let sweep = sweep_stale(&base, None);
    for l in &sweep.cleaned {
        tracing::info!("removed the resources of launch {l}, which could not clean up itself");
    }
    let mut json = hosts_json(&p, &ended);
    let out = &p.out;
    if let Some(s) = ended.stopped_by {
        output::write_json(&out.join("hosts.json"), &json)?;
        return Err(IpcError::Stopped(
            format!("launch --hosts {} stopped by {}: every domain stopped and reaped", h.hosts, signal_name(s)),
            128 + s,
        ));
    }
    if !ended.failures.is_empty() {
        output::write_json(&out.join("hosts.json"), &json)?;
        let left = if sweep.left.is_empty() {
            "shared memory removed".to_string()
        } else {
            format!("shared-memory files left: {}", sweep.left.join(", "))
        };
        return Err(IpcError::Child(format!(
            "launch --hosts {} failed: {}; {left} (logs in {})",
            h.hosts,
            ended.failures.join("; then "),
            p.logs.display()
        )));
    }
    // the supervisor's domain wrote the results; a copy at the top of the output folder
    let h0 = out.join(&names[0]);
    for f in SHARED_FILES.iter().chain(&["summary.json", "fdi.csv"]) {
        if h0.join(f).is_file() {
            std::fs::copy(h0.join(f), out.join(f)).map_err(|e| IpcError::io(&out.join(f), e))?;
        }
    }
    let lj: LaunchJson = read_json(&h0.join("launch.json"))?;
    json.verification = lj.verification;
    output::write_json(&out.join("hosts.json"), &json)?;
    let summary: DeploymentSummary = read_json(&h0.join("summary.json"))?;
    let verdict = super::launch::Verdict::of(json.verification.as_ref(), Some(&summary), o.args.max_late_ticks);
    Ok(HostsReport { json, summary, out: p.out, verdict })
}

/// A JSON file a domain wrote.
fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, IpcError> {
    let text = std::fs::read_to_string(path).map_err(|e| IpcError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| IpcError::Child(format!("{}: {e}", path.display())))
}

/// A `--hosts` launch prepared: the scenario, the placement, the output folder with the gains
/// and the deployment file every domain launcher reads.
struct Prepared {
    sc: Scenario,
    place: Vec<usize>,
    out: PathBuf,
    gains_path: PathBuf,
    dep_path: PathBuf,
    file: DeploymentFile,
    run: String,
    logs: PathBuf,
}

/// Loads the scenario, places the sensors, resolves the gains once, and writes `gains.json` and
/// `deployment.toml` into a fresh output folder.
fn prepare(o: &LaunchOptions, h: &HostsOptions) -> Result<Prepared, IpcError> {
    let mut sc = Scenario::load(o.args.sc.scenario.as_deref(), &o.args.sc.overrides_with(&o.args.gain, None))?;
    sc.trials = 1;
    check_limits(&sc)?;
    let place = placement(h.placement.as_deref(), sc.n(), h.hosts)?;
    let gains = super::launch::launch_gains(o, &sc)?;
    std::fs::create_dir_all(&o.args.out).map_err(|e| IpcError::io(&o.args.out, e))?;
    let out = o.args.out.canonicalize().map_err(|e| IpcError::io(&o.args.out, e))?;
    for f in SHARED_FILES.iter().chain(&["fdi.csv", "summary.json", "hosts.json", "deployment.toml"]) {
        let p = out.join(f);
        if std::fs::symlink_metadata(&p).is_ok() {
            std::fs::remove_file(&p).map_err(|e| IpcError::io(&p, e))?;
        }
    }
    let gains_path = out.join("gains.json");
    output::write_json(&gains_path, &gains.record)?;
    let ports = match h.port_base {
        Some(b) => (0..h.hosts)
            .map(|d| b.checked_add(d as u16))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| IpcError::Input(format!("--zenoh-port {b}: the ports of {} hosts pass 65535", h.hosts)))?,
        None => free_ports(h.hosts)?,
    };
    let run = format!("l{}x{:06x}", std::process::id(), (mono_ns() / 1000) & 0xff_ffff);
    let file = DeploymentFile::local(&run, &place, &ports);
    let dep_path = out.join("deployment.toml");
    let text = toml::to_string(&file).map_err(|e| IpcError::Input(format!("deployment file: {e}")))?;
    std::fs::write(&dep_path, text).map_err(|e| IpcError::io(&dep_path, e))?;
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs).map_err(|e| IpcError::io(&logs, e))?;
    Ok(Prepared { sc, place, out, gains_path, dep_path, file, run, logs })
}

/// The domain launchers started: their pids and logs, the channel their exits arrive on, and
/// why the next one could not be started, if one could not.
struct Started {
    pids: Vec<u32>,
    log_paths: Vec<PathBuf>,
    rx: mpsc::Receiver<(usize, std::io::Result<ExitStatus>)>,
    start_error: Option<String>,
}

/// The arguments of domain `d`'s launcher (`delaytrack launch --deployment ... --host ...`).
fn domain_args(o: &LaunchOptions, p: &Prepared, d: usize, sc_args: &[String]) -> Vec<String> {
    let host = &p.file.hosts[d];
    let mut args: Vec<String> = vec!["launch".into()];
    args.extend(sc_args.iter().cloned());
    for (k, v) in [
        ("--deployment", p.dep_path.display().to_string()),
        ("--host", host.name.clone()),
        ("--out", p.out.join(&host.name).display().to_string()),
        ("--gains", p.gains_path.display().to_string()),
        ("--mode", o.args.mode.as_str().to_string()),
        ("--period-ms", o.args.period_ms.to_string()),
        ("--timeout-s", o.args.timeout_s.to_string()),
        ("--spin-us", o.args.spin_us.to_string()),
        // each domain's launcher judges its own real-time lateness
        ("--max-late-ticks", o.args.max_late_ticks.to_string()),
    ] {
        args.extend([k.to_string(), v]);
    }
    if let Some(p) = o.args.rt_priority {
        args.extend(["--rt-priority".into(), p.to_string()]);
    }
    if let Some(c) = &o.args.iox_config {
        args.extend(["--iox-config".into(), c.display().to_string()]);
    }
    if let Some(b) = &o.args.bin_dir {
        args.extend(["--bin-dir".into(), b.display().to_string()]);
    }
    if o.verify.is_none() || d != 0 {
        args.push("--no-verify".into());
    }
    // the gains were resolved and checked once, by this launcher (`launch_gains`): a domain
    // runs them without certifying them again (for 64 sensors that is a long eigen-solve in
    // every domain at once)
    args.push("--allow-unstable".into());
    args
}

/// Starts one launcher per domain, each ended with the parent (PDEATHSIG) and logged into
/// `logs/<host>.log`; a thread per child sends its exit.
fn start_domains(o: &LaunchOptions, p: &Prepared, me: &Path, sc_args: &[String]) -> Started {
    let (tx, rx) = mpsc::channel::<(usize, std::io::Result<ExitStatus>)>();
    let mut st = Started { pids: Vec::new(), log_paths: Vec::new(), rx, start_error: None };
    let launcher = std::process::id();
    for (d, host) in p.file.hosts.iter().enumerate() {
        let log = p.logs.join(format!("{}.log", host.name));
        let args = domain_args(o, p, d, sc_args);
        let spawned = std::fs::File::create(&log).map_err(|e| IpcError::io(&log, e)).and_then(|f| {
            let f2 = f.try_clone().map_err(|e| IpcError::io(&log, e))?;
            let mut c = Command::new(me);
            c.arg("--quiet").args(&args).stdin(Stdio::null()).stdout(Stdio::from(f)).stderr(Stdio::from(f2));
            c.env("NO_COLOR", "1");
            // SAFETY: only async-signal-safe calls between fork and exec.
            unsafe {
                c.pre_exec(move || {
                    if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    if libc::getppid() as u32 != launcher {
                        libc::_exit(super::EXIT_LAUNCHER_GONE);
                    }
                    Ok(())
                });
            }
            c.spawn().map_err(|e| IpcError::io(me, e))
        });
        match spawned {
            Ok(mut child) => {
                st.pids.push(child.id());
                st.log_paths.push(log);
                let tx = tx.clone();
                std::thread::spawn(move || {
                    let _ = tx.send((d, child.wait()));
                });
            }
            Err(e) => {
                st.start_error = Some(format!("could not start the launcher of host {}: {e}", host.name));
                break;
            }
        }
    }
    st
}

/// How the domain launchers ended: each domain's status, the failures in order, the stop signal.
struct Ended {
    pids: Vec<u32>,
    status: Vec<String>,
    failures: Vec<String>,
    stopped_by: Option<i32>,
}

/// Waits for every domain launcher; on the first failure gives the others GRACE to end on
/// their own (their bridges see the lost domain), then SIGTERM, then SIGKILL; a stop signal is
/// passed on at once.
fn wait_domains(o: &LaunchOptions, p: &Prepared, names: &[String], st: Started) -> Ended {
    let Started { pids, log_paths, rx, start_error } = st;
    let who = |d: usize| format!("domain {d} (host {}, launcher pid {})", names[d], pids[d]);
    let run_limit = Duration::from_secs_f64({
        let per_step = match o.args.mode {
            Mode::Lockstep => 0.005,
            Mode::Realtime => o.args.period_ms / 1e3 + 0.005,
        };
        60.0 + 3.0 * o.args.timeout_s + p.sc.steps as f64 * per_step
    });
    let started = Instant::now();
    let mut running: Vec<bool> = vec![true; pids.len()];
    let mut failures: Vec<String> = Vec::new();
    let mut status: Vec<String> = vec!["not started".into(); names.len()];
    let mut first_failure: Option<Instant> = start_error.as_ref().map(|_| Instant::now());
    let mut termed: Option<Instant> = None;
    let mut stopped_by = None;
    let signal_all = |running: &[bool], sig: i32| {
        for (d, r) in running.iter().enumerate() {
            if *r {
                // SAFETY: kill(2) on a child we spawned and have not reaped.
                unsafe { libc::kill(pids[d] as libc::pid_t, sig) };
            }
        }
    };
    while running.iter().any(|r| *r) {
        if stopped_by.is_none() {
            if let Some(s) = stop_signal() {
                stopped_by = Some(s);
                signal_all(&running, libc::SIGTERM);
                termed = Some(Instant::now());
            }
        }
        if termed.is_none() && (first_failure.is_some_and(|t| t.elapsed() > GRACE) || started.elapsed() > run_limit) {
            if started.elapsed() > run_limit && first_failure.is_none() {
                failures.push(format!("the run exceeded {:.0} s", run_limit.as_secs_f64()));
            }
            signal_all(&running, libc::SIGTERM);
            termed = Some(Instant::now());
        } else if termed.is_some_and(|t| t.elapsed() > GRACE) {
            signal_all(&running, libc::SIGKILL);
        }
        match rx.recv_timeout(lifecycle::POLL_SLICE) {
            Ok((d, r)) => {
                running[d] = false;
                match r {
                    Ok(s) if s.success() => status[d] = "ok".into(),
                    Ok(s) => {
                        let detail = last_error_line(&log_paths[d]).map(|l| format!(": {l}")).unwrap_or_default();
                        let f = format!("{} {}{detail}", who(d), describe(&s));
                        status[d] = format!("failed: {f}");
                        failures.push(f);
                        first_failure.get_or_insert_with(Instant::now);
                    }
                    Err(e) => {
                        failures.push(format!("{} could not be waited for: {e}", who(d)));
                        first_failure.get_or_insert_with(Instant::now);
                    }
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    if let Some(e) = start_error {
        failures.insert(0, e);
    }
    Ended { pids, status, failures, stopped_by }
}

/// `hosts.json` (without the verification): every domain as its launcher left it, and each
/// bridge's `bridge.json`.
fn hosts_json(p: &Prepared, ended: &Ended) -> HostsJson {
    let out = &p.out;
    let domains: Vec<DomainInfo> = p
        .file
        .hosts
        .iter()
        .enumerate()
        .map(|(d, hst)| {
            let lj: Option<LaunchJson> = std::fs::read_to_string(out.join(&hst.name).join("launch.json"))
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok());
            DomainInfo {
                host: hst.name.clone(),
                sensors: hst.sensors.clone(),
                endpoint: hst.listen[0].clone(),
                pid: ended.pids.get(d).copied().unwrap_or(0),
                prefix: lj.as_ref().map(|l| l.prefix.clone()),
                root_path: lj.as_ref().map(|l| l.root_path.clone()),
                out: out.join(&hst.name),
                status: ended.status[d].clone(),
            }
        })
        .collect();
    let bridges: Vec<serde_json::Value> = p
        .file
        .hosts
        .iter()
        .filter_map(|hst| std::fs::read_to_string(out.join(&hst.name).join("bridge.json")).ok())
        .filter_map(|t| serde_json::from_str(&t).ok())
        .collect();
    HostsJson { run: p.run.clone(), placement: p.place.clone(), domains, verification: None, bridges }
}
