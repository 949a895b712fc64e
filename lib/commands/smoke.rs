//! `delaytrack smoke`: the deployment's smoke test, one command for a CI job on two cores. It
//! starts real launches of this program and judges each by its exit code and its `launch.json`:
//!
//! - `lockstep`: the built-in scenario in lock-step, byte-identical to the in-process run;
//! - `realtime`: the same in real time (2 ms ticks), identical and within the late-tick budget;
//! - `python-observer`: the official iceoryx2 Python bindings (`scripts/watch.py`) follow the
//!   real-time run (skipped with its reason when no Python with the bindings is found, a failure
//!   with `require_python`);
//! - `killed-role`: SIGKILL of sensor-node 2 in the middle of a run ends the launch with exit 1
//!   naming the node, `launch.json` says `failed`, and the launch leaves nothing in /dev/shm.
//!
//! Every child is waited for with a limit, and killed by its pid and reaped when it overruns.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use serde::Serialize;

use super::CommandError;
use crate::deploy::launch::{LaunchJson, RunState};

/// What the smoke test was asked to do.
#[derive(Debug, Clone)]
pub struct SmokeOptions {
    /// Where the launches write (one folder per check).
    pub out: PathBuf,
    /// Start the roles from this folder's programs (`launch --bin-dir`).
    pub bin_dir: Option<PathBuf>,
    /// A missing Python client is a failure, not a skip.
    pub require_python: bool,
    /// The `delaytrack` program the launches run (default: this one).
    pub exe: Option<PathBuf>,
}

/// One check of the smoke test.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub name: &'static str,
    /// `pass`, `fail` or `skip`.
    pub result: &'static str,
    pub seconds: f64,
    pub detail: String,
}

/// The smoke test's verdict: every check, and whether all of them hold.
#[derive(Debug, Clone, Serialize)]
pub struct SmokeReport {
    pub ok: bool,
    pub seconds: f64,
    pub checks: Vec<Check>,
}

/// How long one launch of the smoke test may take before it is killed.
const LIMIT: Duration = Duration::from_secs(90);

/// The Python client shipped with the repository (absent in an installed binary's tree).
pub const WATCH_PY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/watch.py");

/// The pinned version of the official bindings.
pub const ICEORYX2_PY: &str = "iceoryx2==0.10.0";

/// A Python interpreter that imports the iceoryx2 bindings: `$DELAYTRACK_PYTHON`, else
/// `python3`, else the one of the virtual environment `venv`. With `install`, a missing `venv`
/// is created (`python3 -m venv`, then pip of [`ICEORYX2_PY`]; under a lock, so concurrent
/// callers install once). The error says why none could be had.
pub fn python_with_iceoryx2(venv: &Path, install: bool) -> Result<PathBuf, String> {
    python_with(venv, install, &[("iceoryx2", ICEORYX2_PY)])
}

/// The Python packages `scripts/sensor_node.py` needs: the iceoryx2 bindings and numpy.
pub const NODE_PY: [(&str, &str); 2] = [("iceoryx2", ICEORYX2_PY), ("numpy", "numpy")];

/// [`python_with_iceoryx2`] for an interpreter that imports every module of `modules`
/// (`(module, pip requirement)`); a venv that lacks one gets it by pip.
pub fn python_with(venv: &Path, install: bool, modules: &[(&str, &str)]) -> Result<PathBuf, String> {
    let import = format!("import {}", modules.iter().map(|m| m.0).collect::<Vec<_>>().join(", "));
    let imports = |py: &Path| {
        run_limited(Command::new(py).args(["-c", &import]), Duration::from_secs(30)).is_ok_and(|(st, _)| st.success())
    };
    let wanted: Vec<&str> = modules.iter().map(|m| m.1).collect();
    if let Some(p) = std::env::var_os("DELAYTRACK_PYTHON") {
        let p = PathBuf::from(p);
        return if imports(&p) { Ok(p) } else { Err(format!("DELAYTRACK_PYTHON={} cannot `{import}`", p.display())) };
    }
    let system = PathBuf::from("python3");
    if imports(&system) {
        return Ok(system);
    }
    let py = venv.join("bin").join("python");
    if imports(&py) {
        return Ok(py);
    }
    if !install {
        return Err(format!("no python3 that can `{import}` (pip install {}), nor {}", wanted.join(" "), py.display()));
    }
    let parent = venv.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
    let lock_path = venv.with_extension("lock");
    let lock = std::fs::File::create(&lock_path).map_err(|e| format!("{}: {e}", lock_path.display()))?;
    lock.lock().map_err(|e| format!("{}: {e}", lock_path.display()))?;
    if imports(&py) {
        return Ok(py);
    }
    let step = |what: &str, c: &mut Command| -> Result<(), String> {
        match run_limited(c, Duration::from_secs(600)) {
            Ok((st, _)) if st.success() => Ok(()),
            Ok((st, err)) => Err(format!("{what} failed ({st}): {}", err.lines().last().unwrap_or(""))),
            Err(e) => Err(format!("{what}: {e}")),
        }
    };
    if !py.is_file() {
        step("python3 -m venv", Command::new("python3").args(["-m", "venv"]).arg(venv))?;
    }
    step(
        &format!("pip install {}", wanted.join(" ")),
        Command::new(&py).args(["-m", "pip", "install", "-q", "--disable-pip-version-check"]).args(&wanted),
    )?;
    if imports(&py) {
        Ok(py)
    } else {
        Err(format!("{} still cannot `{import}` after pip", py.display()))
    }
}

/// Runs `c` to its end (stdout discarded, stderr kept), killing it by pid after `limit`.
fn run_limited(c: &mut Command, limit: Duration) -> std::io::Result<(ExitStatus, String)> {
    let mut child = c.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::piped()).spawn()?;
    let mut err = child.stderr.take().map(drain);
    let st = wait_limited(&mut child, limit)?;
    Ok((st, err.take().map(|h| h.join().unwrap_or_default()).unwrap_or_default()))
}

/// Reads a pipe to its end on a thread (so a chatty child never blocks on a full pipe).
fn drain(mut r: impl Read + Send + 'static) -> std::thread::JoinHandle<String> {
    std::thread::spawn(move || {
        let mut s = String::new();
        let _ = r.read_to_string(&mut s);
        s
    })
}

/// Waits for `child` at most `limit` ([`crate::deploy::floor::reap_within`]: past it, SIGKILL by
/// pid and reap), and a timed-out error then.
fn wait_limited(child: &mut Child, limit: Duration) -> std::io::Result<ExitStatus> {
    crate::deploy::floor::reap_within(child, limit).ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::TimedOut,
            format!("pid {} still running after {:.0} s (killed)", child.id(), limit.as_secs_f64()),
        )
    })
}

/// A child killed by pid and reaped when dropped (also when a check fails half-way).
struct Reaped(Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// A launch started by the smoke test.
struct Launch {
    child: Reaped,
    out: PathBuf,
    stdout: Option<std::thread::JoinHandle<String>>,
    stderr: Option<std::thread::JoinHandle<String>>,
}

impl Launch {
    fn start(o: &SmokeOptions, exe: &Path, name: &str, args: &[&str]) -> Result<Launch, String> {
        let out = o.out.join(name);
        let mut c = Command::new(exe);
        c.args(["-q", "launch", "--json", "--out"]).arg(&out).args(args);
        if let Some(d) = &o.bin_dir {
            c.arg("--bin-dir").arg(d);
        }
        let mut child =
            c.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().map_err(|e| e.to_string())?;
        let stdout = child.stdout.take().map(drain);
        let stderr = child.stderr.take().map(drain);
        Ok(Launch { child: Reaped(child), out, stdout, stderr })
    }

    /// Waits for the end: the exit status, the `--json` summary and stderr.
    fn finish(mut self) -> Result<(ExitStatus, serde_json::Value, String), String> {
        let st = wait_limited(&mut self.child.0, LIMIT).map_err(|e| e.to_string())?;
        let out = self.stdout.take().map(|h| h.join().unwrap_or_default()).unwrap_or_default();
        let err = self.stderr.take().map(|h| h.join().unwrap_or_default()).unwrap_or_default();
        let v = serde_json::from_str(out.trim()).unwrap_or(serde_json::Value::Null);
        Ok((st, v, err))
    }

    /// `launch.json` once it says `running` (at most `limit`).
    fn running(&mut self, limit: Duration) -> Result<LaunchJson, String> {
        let t0 = Instant::now();
        loop {
            if let Some(l) = read_launch_json(&self.out) {
                if l.state() == RunState::Live {
                    return Ok(l);
                }
            }
            if let Ok(Some(st)) = self.child.0.try_wait() {
                return Err(format!("the launch ended ({st}) before it was seen running"));
            }
            if t0.elapsed() > limit {
                return Err(format!("no running launch in {} after {:.0} s", self.out.display(), limit.as_secs_f64()));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn read_launch_json(out: &Path) -> Option<LaunchJson> {
    serde_json::from_str(&std::fs::read_to_string(out.join("launch.json")).ok()?).ok()
}

/// The /dev/shm files of the launch `prefix`.
fn shm_files(prefix: &str) -> Vec<String> {
    std::fs::read_dir(crate::deploy::cleanup::SHM_DIR)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// A completed launch that must hold: exit 0, status ok, the files identical.
fn judge_ok(r: Result<(ExitStatus, serde_json::Value, String), String>) -> Result<String, String> {
    let (st, v, err) = r?;
    if !st.success() {
        return Err(format!("exit {st}: {}", err.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("")));
    }
    if v["status"] != "ok" || v["verification"]["identical"] != true {
        return Err(format!("status {}, verification {}", v["status"], v["verification"]["identical"]));
    }
    Ok(format!(
        "{} steps, {:.0} steps/s, hop p50 {:.1} us, {} ticks late (allowed {}), identical",
        v["steps"],
        v["steps_per_second"].as_f64().unwrap_or(f64::NAN),
        v["hop_latency_us"]["p50"].as_f64().unwrap_or(f64::NAN),
        v["ticks_late"],
        v["max_late_ticks"]["allowed"]
    ))
}

/// Runs `f` as the check `name`.
fn check(name: &'static str, f: impl FnOnce() -> Result<String, String>) -> Check {
    let t0 = Instant::now();
    let (result, detail) = match f() {
        Ok(d) => ("pass", d),
        Err(d) => ("fail", d),
    };
    Check { name, result, seconds: t0.elapsed().as_secs_f64(), detail }
}

/// Runs every check of the smoke test.
pub fn smoke(o: &SmokeOptions) -> Result<SmokeReport, CommandError> {
    let t0 = Instant::now();
    let exe = match &o.exe {
        Some(e) => e.clone(),
        None => std::env::current_exe().map_err(|e| {
            CommandError::Output(crate::io::output::OutputError::io(Path::new("the current executable"), e))
        })?,
    };
    let mut checks =
        vec![check("lockstep", || judge_ok(Launch::start(o, &exe, "lockstep", &["--steps", "2000"])?.finish()))];

    // real time, with the Python client attached while it runs
    let venv = exe.parent().and_then(Path::parent).unwrap_or(Path::new(".")).join("py-venv");
    let python = if Path::new(WATCH_PY).is_file() {
        python_with_iceoryx2(&venv, false)
    } else {
        Err(format!("{WATCH_PY} is not there (an installed binary without its repository)"))
    };
    let t_rt = Instant::now();
    let rt = Launch::start(o, &exe, "realtime", &["--steps", "1500", "--mode", "realtime", "--period-ms", "2"]);
    let observer = match (&rt, &python) {
        (Ok(l), Ok(py)) => {
            let mut c = Command::new(py);
            c.arg(WATCH_PY).arg("--out").arg(&l.out).args(["--max-samples", "200", "--timeout", "30"]);
            Some(c.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().map(Reaped))
        }
        _ => None,
    };
    let rt_result = rt.and_then(Launch::finish);
    checks.push(Check { seconds: t_rt.elapsed().as_secs_f64(), ..check("realtime", || judge_ok(rt_result)) });
    checks.push(match (observer, python) {
        (Some(obs), _) => check("python-observer", || {
            let mut obs = obs.map_err(|e| format!("could not start python: {e}"))?;
            let out = obs.0.stdout.take().map(drain);
            let err = obs.0.stderr.take().map(drain);
            let st = wait_limited(&mut obs.0, Duration::from_secs(40)).map_err(|e| e.to_string())?;
            let out = out.map(|h| h.join().unwrap_or_default()).unwrap_or_default();
            let samples = out.lines().filter(|l| l.contains("\"kind\"")).count();
            if !st.success() || samples == 0 {
                let err = err.map(|h| h.join().unwrap_or_default()).unwrap_or_default();
                return Err(format!("scripts/watch.py {st}, {samples} samples: {}", err.lines().last().unwrap_or("")));
            }
            Ok(format!("scripts/watch.py received {samples} monitor samples"))
        }),
        (None, Err(why)) if o.require_python => {
            Check { name: "python-observer", result: "fail", seconds: 0.0, detail: format!("required: {why}") }
        }
        (None, Err(why)) => Check { name: "python-observer", result: "skip", seconds: 0.0, detail: why },
        (None, Ok(_)) => Check {
            name: "python-observer",
            result: "fail",
            seconds: 0.0,
            detail: "the real-time launch did not start".into(),
        },
    });

    checks.push(check("killed-role", || {
        let mut l = Launch::start(o, &exe, "killed", &["--steps", "100000", "--mode", "realtime", "--period-ms", "1"])?;
        let lj = l.running(Duration::from_secs(30))?;
        let victim = lj
            .children
            .iter()
            .find(|c| c.name == "sensor-node 2")
            .ok_or_else(|| "launch.json names no sensor-node 2".to_string())?
            .pid;
        std::thread::sleep(Duration::from_millis(300));
        // SAFETY: kill(2) of a pid the launch we started recorded as its child, still running.
        unsafe { libc::kill(victim as libc::pid_t, libc::SIGKILL) };
        let t_kill = Instant::now();
        let out = l.out.clone();
        let (st, _, err) = l.finish()?;
        let took = t_kill.elapsed().as_secs_f64();
        if st.code() != Some(1) {
            return Err(format!("the launch exited {st}, not 1"));
        }
        if !err.contains(&format!("sensor-node 2 (pid {victim})")) {
            return Err(format!("the error does not name sensor-node 2 (pid {victim}): {}", err.trim()));
        }
        let status = read_launch_json(&out).map(|l| l.status).unwrap_or_default();
        if !status.starts_with("failed") {
            return Err(format!("launch.json status {status:?}, not failed"));
        }
        let left = shm_files(&lj.prefix);
        if !left.is_empty() {
            return Err(format!("left in /dev/shm: {}", left.join(", ")));
        }
        Ok(format!("ended {took:.2} s after SIGKILL of sensor-node 2 (pid {victim}), exit 1, nothing left in /dev/shm"))
    }));
    let ok = checks.iter().all(|c| c.result != "fail");
    Ok(SmokeReport { ok, seconds: t0.elapsed().as_secs_f64(), checks })
}
