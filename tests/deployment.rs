//! The deployment (`delaytrack launch`: supervisor, link emulator and one sensor-node process per
//! sensor over iceoryx2 shared memory) against the in-process simulator: the same estimates, byte
//! for byte; isolation of concurrent launches; clean-up of shared memory and child processes;
//! a killed sensor-node fails the launch cleanly.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

const STEPS: &str = "2000";
/// A bias of 5 sigma_r on sensor 2 from step 400, with fault detection and isolation.
const FDI_ARGS: &[&str] = &["--fault", "bias:2:400:2.5", "--fdi", "on"];

fn delaytrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_delaytrack"))
}

fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks for existence.
    unsafe { libc::kill(pid as libc::pid_t, 0) == 0 }
}

/// The in-process reference run of one delay setting (`simulate --trials 1`), and a gains file
/// with the gains it used.
struct Reference {
    _dir: tempfile::TempDir,
    out: PathBuf,
    gains: PathBuf,
}

/// One reference per delay setting, shared by every test of this file (tuning takes a while).
type Cache = Mutex<HashMap<String, Arc<OnceLock<Arc<Reference>>>>>;

fn reference(delays: Option<&str>) -> Arc<Reference> {
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let key = delays.unwrap_or("default").to_string();
    let cell = CACHE.get_or_init(Default::default).lock().unwrap().entry(key).or_default().clone();
    cell.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("sim");
        let mut c = delaytrack();
        c.args(["-q", "simulate", "--trials", "1", "--steps", STEPS, "--out"]).arg(&out);
        match delays {
            Some("TUNED") => {
                c.args(["--gain", "tuned"]);
            }
            Some("FDI") => {
                c.args(FDI_ARGS);
            }
            Some("FAULT") => {
                c.args(&FDI_ARGS[..2]);
            }
            Some(d) => {
                c.args(["--delays", d]);
            }
            None => {}
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "simulate failed: {}", String::from_utf8_lossy(&o.stderr));
        let sc = json(&out.join("scenario.json"));
        let gains = dir.path().join("gains.json");
        let g = serde_json::json!({ "method": "tuned", "gains": sc["gains"] });
        std::fs::write(&gains, serde_json::to_string(&g).unwrap()).unwrap();
        Arc::new(Reference { _dir: dir, out, gains })
    })
    .clone()
}

/// A running `delaytrack launch`. Dropping it (also when a test fails) kills the launcher and
/// every child it started, by pid, and waits for the launcher.
struct Launch {
    child: Option<Child>,
    out: PathBuf,
    _dir: tempfile::TempDir,
}

impl Launch {
    fn start(args: &[&str]) -> Launch {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("launch");
        let child = delaytrack()
            .args(["-q", "launch", "--out"])
            .arg(&out)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Launch { child: Some(child), out, _dir: dir }
    }

    /// Waits for the launcher to finish (at most `limit`).
    fn finish(&mut self, limit: Duration) -> Output {
        let mut child = self.child.take().unwrap();
        let t0 = Instant::now();
        while child.try_wait().unwrap().is_none() {
            if t0.elapsed() > limit {
                self.child = Some(child);
                panic!("launch did not finish within {limit:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        child.wait_with_output().unwrap()
    }

    fn info(&self) -> serde_json::Value {
        json(&self.out.join("launch.json"))
    }

    fn child_pids(&self) -> Vec<(String, u32)> {
        match std::fs::read_to_string(self.out.join("launch.json")) {
            Ok(t) => {
                let v: serde_json::Value = serde_json::from_str(&t).unwrap_or_default();
                v["children"]
                    .as_array()
                    .map(|a| {
                        a.iter()
                            .map(|c| {
                                (c["name"].as_str().unwrap_or("").to_string(), c["pid"].as_u64().unwrap_or(0) as u32)
                            })
                            .collect()
                    })
                    .unwrap_or_default()
            }
            Err(_) => Vec::new(),
        }
    }

    /// Nothing of the launch is left: no child process, no file of its prefix in /dev/shm, no
    /// root directory.
    fn assert_clean(&self) {
        let info = self.info();
        let prefix = info["prefix"].as_str().unwrap().to_string();
        assert!(prefix.starts_with("dtl"), "{prefix}");
        for (name, pid) in self.child_pids() {
            assert!(!alive(pid), "{name} (pid {pid}) is still running");
        }
        let left: Vec<String> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&prefix))
            .collect();
        assert!(left.is_empty(), "files of launch {prefix} left in /dev/shm: {left:?}");
        let root = info["root_path"].as_str().unwrap();
        assert!(!Path::new(root).exists(), "root directory {root} left");
    }
}

impl Drop for Launch {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
            for (_, pid) in self.child_pids() {
                if pid > 0 && alive(pid) {
                    // SAFETY: a pid our (now dead) launcher started; nothing else reaps it.
                    unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
                }
            }
        }
    }
}

/// Asserts the launch succeeded; on failure the message carries the last lines of every
/// process log of the launch (the temporary folder is gone after the test).
fn assert_ok(o: &Output, out: &Path) {
    if o.status.success() {
        return;
    }
    let mut logs = String::new();
    if let Ok(rd) = std::fs::read_dir(out.join("logs")) {
        let mut files: Vec<PathBuf> = rd.filter_map(|e| e.ok().map(|e| e.path())).collect();
        files.sort();
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(12).collect();
            logs += &format!("--- {}\n", f.display());
            for l in tail.iter().rev() {
                logs += l;
                logs.push('\n');
            }
        }
    }
    panic!(
        "launch failed ({}):\nstdout: {}\nstderr: {}\nlogs:\n{logs}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn assert_same_file(a: &Path, b: &Path) {
    let (x, y) = (std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    if x != y {
        let (xs, ys) = (String::from_utf8_lossy(&x), String::from_utf8_lossy(&y));
        let first = xs.lines().zip(ys.lines()).enumerate().find(|(_, (p, q))| p != q);
        panic!(
            "{} and {} differ ({} vs {} bytes); first differing line: {first:?}",
            a.display(),
            b.display(),
            x.len(),
            y.len()
        );
    }
}

/// Every file the deployment shares with `simulate` is identical, byte for byte.
fn assert_matches(launch: &Launch, r: &Reference) {
    for f in ["estimates.csv", "truth.csv", "measurements.csv", "mse.csv", "scenario.json"] {
        assert_same_file(&launch.out.join(f), &r.out.join(f));
    }
    let s = json(&launch.out.join("summary.json"));
    assert_eq!(s["lost"], 0);
    assert_eq!(s["out_of_order"], 0);
    assert_eq!(s["steps"].as_u64(), Some(STEPS.parse().unwrap()));
    for hop in ["beacon", "estimate_to_emulator", "estimate_to_supervisor", "link", "all"] {
        assert!(s["latency_us"][hop]["p50_us"].as_f64().is_some_and(|v| v > 0.0), "{hop}: {s}");
    }
    assert!(s["steps_per_second"].as_f64().is_some_and(|v| v > 0.0));
}

/// The default scenario (built-in paper.toml, random delays 0..=20, tuned gains resolved by the
/// launcher itself) as real processes gives the same files as `simulate`.
#[test]
fn default_scenario_matches_simulate_byte_for_byte() {
    let mut l = Launch::start(&["--steps", STEPS]);
    let r = reference(None);
    let o = l.finish(Duration::from_secs(240));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);
    assert_eq!(json(&l.out.join("summary.json"))["mode"], "lockstep");
    l.assert_clean();
}

/// All delays 0. Also: stale files of a crashed earlier launch are removed at start.
#[test]
fn zero_delays_match_simulate_and_stale_files_are_swept() {
    // a "crashed" launch: its launcher pid is dead
    let dead = Command::new("true").spawn().unwrap();
    let pid = dead.id();
    let mut dead = dead;
    dead.wait().unwrap();
    let stale_prefix = format!("dtl{pid}x00beef_");
    let stale_file = PathBuf::from(format!("/dev/shm/{stale_prefix}0123456789abcdef.data"));
    std::fs::write(&stale_file, b"stale").unwrap();
    let stale_root = PathBuf::from(format!("/tmp/iceoryx2/{stale_prefix}"));
    std::fs::create_dir_all(stale_root.join("nodes")).unwrap();

    let r = reference(Some("zero"));
    let gains = r.gains.display().to_string();
    let mut l = Launch::start(&["--steps", STEPS, "--delays", "zero", "--gains", &gains]);
    let o = l.finish(Duration::from_secs(120));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);
    l.assert_clean();
    assert!(!stale_file.exists(), "stale {} not removed", stale_file.display());
    assert!(!stale_root.exists(), "stale {} not removed", stale_root.display());
}

/// Mixed delays up to 20 (another draw than the default).
#[test]
fn mixed_delays_match_simulate() {
    let r = reference(Some("uniform:20:7"));
    let gains = r.gains.display().to_string();
    let mut l = Launch::start(&["--steps", STEPS, "--delays", "uniform:20:7", "--gains", &gains]);
    let o = l.finish(Duration::from_secs(120));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);
    l.assert_clean();
}

/// Two launches at the same time do not disturb each other.
#[test]
fn two_concurrent_launches_both_match() {
    let (ra, rb) = (reference(Some("zero")), reference(Some("uniform:20:7")));
    let (ga, gb) = (ra.gains.display().to_string(), rb.gains.display().to_string());
    let mut a = Launch::start(&["--steps", STEPS, "--delays", "zero", "--gains", &ga]);
    let mut b = Launch::start(&["--steps", STEPS, "--delays", "uniform:20:7", "--gains", &gb]);
    let (oa, ob) = (a.finish(Duration::from_secs(120)), b.finish(Duration::from_secs(120)));
    assert_ok(&oa, &a.out);
    assert_ok(&ob, &b.out);
    assert_ne!(a.info()["prefix"], b.info()["prefix"]);
    assert_matches(&a, &ra);
    assert_matches(&b, &rb);
    a.assert_clean();
    b.assert_clean();
}

/// Real-time mode (1 ms period): the same estimates, and the release lateness is reported.
#[test]
fn realtime_mode_matches_and_reports_lateness() {
    let r = reference(Some("uniform:20:7"));
    let gains = r.gains.display().to_string();
    let mut l = Launch::start(&[
        "--steps",
        STEPS,
        "--delays",
        "uniform:20:7",
        "--gains",
        &gains,
        "--mode",
        "realtime",
        "--period-ms",
        "1",
    ]);
    let o = l.finish(Duration::from_secs(120));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);
    let s = json(&l.out.join("summary.json"));
    assert_eq!(s["mode"], "realtime");
    assert_eq!(s["period_ms"].as_f64(), Some(1.0));
    let late = &s["release_lateness_us"];
    assert!(late["count"].as_u64().is_some_and(|c| c > 0), "{s}");
    assert!(late["p50_us"].as_f64().is_some_and(|v| v >= 0.0), "{s}");
    // 2000 ticks of 1 ms cannot take less than 2 s
    assert!(s["wall_s"].as_f64().unwrap() >= 1.99, "{s}");
    l.assert_clean();
}

/// kill -9 of one sensor-node mid-run: the launch exits non-zero naming it, the others are
/// stopped and reaped, and shared memory is clean.
#[test]
fn killed_sensor_node_fails_the_launch_cleanly() {
    let r = reference(Some("zero"));
    let gains = r.gains.display().to_string();
    // real time, 60 s of ticks: certainly still running when we strike
    let mut l = Launch::start(&[
        "--steps",
        "60000",
        "--delays",
        "zero",
        "--gains",
        &gains,
        "--mode",
        "realtime",
        "--period-ms",
        "1",
    ]);
    let t0 = Instant::now();
    let victim = loop {
        if let Some((_, pid)) = l.child_pids().into_iter().find(|(n, _)| n == "sensor-node 2") {
            break pid;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "launch.json did not appear");
        std::thread::sleep(Duration::from_millis(20));
    };
    // let the run get going (start-up handshake, some steps)
    std::thread::sleep(Duration::from_millis(1500));
    assert!(alive(victim));
    // SAFETY: the pid of a child of our launcher, alive right now.
    unsafe { libc::kill(victim as libc::pid_t, libc::SIGKILL) };
    let o = l.finish(Duration::from_secs(30));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(&format!("sensor-node 2 (pid {victim})")) && err.contains("SIGKILL"), "{err}");
    assert!(!l.out.join("summary.json").exists());
    l.assert_clean();
}

/// Tuned gains: the launcher designs them once and hands them to every child through its gains
/// file; the estimates still equal `simulate --gain tuned` (the slowest test: two designs).
#[test]
fn tuned_gains_resolved_once_by_the_launcher_match_simulate() {
    let mut l = Launch::start(&["--steps", STEPS, "--gain", "tuned"]);
    let r = reference(Some("TUNED"));
    let o = l.finish(Duration::from_secs(240));
    assert_ok(&o, &l.out);
    assert_eq!(json(&l.out.join("gains.json"))["method"], "tuned");
    assert_matches(&l, &r);
    l.assert_clean();
}

/// A biased sensor with fault detection and isolation: every sensor-node runs the same FDI as
/// `simulate`, so the files are identical byte for byte; and they differ from the run without
/// FDI (the isolation did act in the nodes).
#[test]
fn fault_with_fdi_matches_simulate() {
    let r = reference(Some("FDI"));
    let gains = r.gains.display().to_string();
    let mut args = vec!["--steps", STEPS, "--gains", &gains];
    args.extend(FDI_ARGS);
    let mut l = Launch::start(&args);
    let o = l.finish(Duration::from_secs(120));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);
    l.assert_clean();
    let off = reference(Some("FAULT"));
    let (a, b) =
        (std::fs::read(l.out.join("estimates.csv")).unwrap(), std::fs::read(off.out.join("estimates.csv")).unwrap());
    assert_ne!(a, b, "the estimates with FDI equal those without: the nodes did not isolate the fault");
    let s = json(&r.out.join("summary.json"));
    assert!(s["fdi"]["faults"][0]["detection_step"][0].as_u64().is_some(), "{s}");
}
