//! The deployment (`delaytrack launch`: supervisor, link emulator and one sensor-node process per
//! sensor over iceoryx2 shared memory) against the in-process simulator: the same estimates, byte
//! for byte; isolation of concurrent launches; clean-up of shared memory and child processes;
//! a killed sensor-node fails the launch cleanly; signals (SIGSTOP/SIGCONT, SIGUSR1, SIGTERM and
//! SIGKILL of the launcher), a frozen process, unsafe root paths and symlinks.

use std::collections::HashMap;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use delaytrack::deploy::lifecycle::proc_state;

#[path = "common/bin_dir.rs"]
mod bin_dir;
#[path = "common/matrix_weights.rs"]
mod common;
#[path = "common/geo64.rs"]
mod geo64;
use bin_dir::{foreign_supervisor_bin_dir, short_supervisor_bin_dir};

const STEPS: &str = "2000";
/// A bias of 5 sigma_r on sensor 2 from step 400, with fault detection and isolation.
const FDI_ARGS: &[&str] = &["--fault", "bias:2:400:2.5", "--fdi", "on"];

/// The scenario file of the `FDI_DW` reference: paper.toml with `[fdi] downweight = 0.5`.
const DOWNWEIGHT_TOML: &str = "downweight.toml";

fn delaytrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_delaytrack"))
}

fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

/// Whether `pid` runs (a zombie, dead but not yet reaped by whoever inherited it, does not).
fn alive(pid: u32) -> bool {
    !matches!(proc_state(pid), None | Some('Z' | 'X'))
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a pid this test started (directly or through its launcher).
    unsafe { libc::kill(pid as libc::pid_t, sig) };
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
            Some(d) if d.starts_with("LINKS ") => {
                c.args(d["LINKS ".len()..].split_whitespace());
            }
            Some("FDI_DW") => {
                let toml = format!("{}\n[fdi]\ndownweight = 0.5\n", include_str!("../ipc_config/paper.toml"));
                std::fs::write(dir.path().join(DOWNWEIGHT_TOML), toml).unwrap();
                let gains = include_str!("../ipc_config/paper-gains.json");
                std::fs::write(dir.path().join("paper-gains.json"), gains).unwrap();
                c.arg("--scenario").arg(dir.path().join(DOWNWEIGHT_TOML)).args(FDI_ARGS);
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
        Self::start_at(dir, out, args)
    }

    /// A launch into `out` (the folder of `dir`, kept until the launch is dropped).
    fn start_at(dir: tempfile::TempDir, out: PathBuf, args: &[&str]) -> Launch {
        use std::os::unix::process::CommandExt;
        // its own process group, as a shell gives each job: the group is then not orphaned (its
        // leader's parent, this test, is in another group of the same session), so the kernel
        // delivers job-control stops such as Ctrl-Z's SIGTSTP instead of discarding them
        // a real-time test judges its own lateness: on a loaded CI machine the default budget
        // (10% of the ticks late) would fail runs whose point is elsewhere
        let lenient = args.contains(&"realtime") && !args.contains(&"--max-late-ticks");
        let child = delaytrack()
            .process_group(0)
            .args(["-q", "launch", "--out"])
            .arg(&out)
            .args(args)
            .args(if lenient { &["--max-late-ticks", "100%"][..] } else { &[] })
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Launch { child: Some(child), out, _dir: dir }
    }

    fn pid(&self) -> u32 {
        self.child.as_ref().map(|c| c.id()).unwrap_or(0)
    }

    /// Waits until launch.json names `name` and the run has written estimates, returns its pid.
    fn wait_running(&self, name: &str) -> u32 {
        let t0 = Instant::now();
        loop {
            let est = std::fs::metadata(self.out.join("estimates.csv")).map(|m| m.len()).unwrap_or(0);
            if let Some((_, pid)) = self.child_pids().into_iter().find(|(n, _)| n == name) {
                if est > 4096 {
                    return pid;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(120), "the launch did not get going");
            std::thread::sleep(Duration::from_millis(10));
        }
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
        self.assert_no_files(&prefix);
    }

    fn assert_no_files(&self, prefix: &str) {
        let info = self.info();
        let left: Vec<String> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(prefix))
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
                    // a pid our (now dead) launcher started
                    signal(pid, libc::SIGKILL);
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
    let v = &launch.info()["verification"];
    assert_eq!(v["identical"], true, "the launcher's own comparison: {v}");
    assert_eq!(s["lost"], 0);
    assert_eq!(s["out_of_order"], 0);
    assert_eq!(s["steps"].as_u64(), Some(STEPS.parse().unwrap()));
    for hop in ["beacon", "estimate_to_emulator", "estimate_to_supervisor", "link", "all"] {
        assert!(s["latency_us"][hop]["p50_us"].as_f64().is_some_and(|v| v > 0.0), "{hop}: {s}");
    }
    assert!(s["steps_per_second"].as_f64().is_some_and(|v| v > 0.0));
}

/// Past the old 32-sensor limit of the fixed payloads (the beacon and the monitor are now sized
/// from the scenario): 64 sensors (ipc_config/geo64.toml, local gains) on one host give the files
/// of `simulate --trials 1` byte for byte.
#[test]
fn sixty_four_sensors_match_simulate_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let sim = geo64::simulate(dir.path());
    // 66 processes start before the first beacon: on a loaded 2-core machine that alone took
    // more than the default 10 s wait of the first sensor-nodes (this test is about the bytes)
    let mut l = Launch::start(&["--scenario", geo64::GEO64, "--steps", geo64::STEPS, "--timeout-s", "30"]);
    let o = l.finish(Duration::from_secs(180));
    assert_ok(&o, &l.out);
    for f in ["estimates.csv", "truth.csv", "measurements.csv", "mse.csv", "scenario.json"] {
        assert_same_file(&l.out.join(f), &sim.join(f));
    }
    assert_eq!(l.info()["verification"]["identical"], true);
    assert_eq!(json(&l.out.join("summary.json"))["lost"], 0);
    l.assert_clean();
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
    // real time, 60 s of ticks: certainly still running when we strike
    let mut l = long_realtime_launch(&[]);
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

/// A real-time launch (1 ms) of 60 s of ticks, zero delays, that is still running when a test
/// strikes it.
fn long_realtime_launch(extra: &[&str]) -> Launch {
    let r = reference(Some("zero"));
    let gains = r.gains.display().to_string();
    let mut args =
        vec!["--steps", "60000", "--delays", "zero", "--gains", &gains, "--mode", "realtime", "--period-ms", "1"];
    args.extend_from_slice(extra);
    Launch::start(&args)
}

/// Lock-step: one sensor-node frozen for 1 s (SIGSTOP, then SIGCONT), SIGUSR1 to another, and
/// the whole group suspended by SIGTSTP for 1 s and resumed (Ctrl-Z, fg) interrupt waits but
/// stop nothing: the run completes, byte-identical to `simulate`.
#[test]
fn sigstop_and_sigusr1_of_sensor_nodes_leave_a_lockstep_run_byte_identical() {
    // long enough to be running through 2 s of stops at 60000 steps/s (lock-step, 2 cores)
    const LONG: &str = "200000";
    let r = reference(Some("uniform:20:7"));
    let gains = r.gains.display().to_string();
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    let o = delaytrack()
        .args(["-q", "simulate", "--trials", "1", "--steps", LONG, "--delays", "uniform:20:7", "--out"])
        .arg(&sim)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut l = Launch::start(&["--steps", LONG, "--delays", "uniform:20:7", "--gains", &gains, "--timeout-s", "20"]);
    let frozen = l.wait_running("sensor-node 2");
    let other = l.child_pids().into_iter().find(|(n, _)| n == "sensor-node 4").unwrap().1;
    signal(frozen, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(1));
    assert!(alive(frozen), "sensor-node 2 ended while stopped");
    signal(frozen, libc::SIGCONT);
    signal(other, libc::SIGUSR1);
    // Ctrl-Z and fg: SIGTSTP to the whole group (launcher and every child) suspends it; 1 s
    // later SIGCONT resumes it
    let group: Vec<u32> = std::iter::once(l.pid()).chain(l.child_pids().into_iter().map(|(_, p)| p)).collect();
    // SAFETY: kill(2) on the process group of the launcher this test started (what the
    // terminal does on Ctrl-Z)
    unsafe { libc::kill(-(l.pid() as libc::pid_t), libc::SIGTSTP) };
    std::thread::sleep(Duration::from_millis(300));
    let states: Vec<Option<char>> = group.iter().map(|&p| proc_state(p)).collect();
    std::thread::sleep(Duration::from_millis(700));
    for &p in &group {
        signal(p, libc::SIGCONT);
    }
    assert!(states.iter().all(|s| *s == Some('T')), "Ctrl-Z (SIGTSTP) did not suspend every process: {states:?}");
    let o = l.finish(Duration::from_secs(300));
    assert_ok(&o, &l.out);
    for f in ["estimates.csv", "truth.csv", "measurements.csv", "mse.csv"] {
        assert_same_file(&l.out.join(f), &sim.join(f));
    }
    let s = json(&l.out.join("summary.json"));
    assert!(s["interrupted_waits"].as_u64().unwrap() >= 1, "no wait was interrupted, the signals came too late: {s}");
    l.assert_clean();
}

/// SIGTERM to the launcher pid only: within 3 s it has stopped and reaped every child, removed
/// the shared memory, said so in one line, and exited 143; the folder has no summary.json.
#[test]
fn sigterm_to_the_launcher_stops_everything_within_3_s() {
    let mut l = long_realtime_launch(&[]);
    l.wait_running("supervisor");
    let t0 = Instant::now();
    signal(l.pid(), libc::SIGTERM);
    let o = l.finish(Duration::from_secs(3));
    assert!(t0.elapsed() < Duration::from_secs(3));
    assert_eq!(o.status.code(), Some(143), "{o:?}");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("stopped by SIGTERM") && err.contains("shared memory removed"), "{err}");
    assert_eq!(l.info()["status"], "stopped: SIGTERM");
    assert!(!l.out.join("summary.json").exists());
    l.assert_clean();
}

/// SIGKILL of the launcher: its children die with it (PR_SET_PDEATHSIG) within 3 s, and
/// `delaytrack clean` then removes what the launcher could not.
#[test]
fn sigkill_of_the_launcher_takes_its_children_with_it() {
    let mut l = long_realtime_launch(&[]);
    l.wait_running("supervisor");
    let children = l.child_pids();
    assert_eq!(children.len(), 8);
    signal(l.pid(), libc::SIGKILL);
    let o = l.finish(Duration::from_secs(3));
    assert_eq!(o.status.signal(), Some(libc::SIGKILL));
    let t0 = Instant::now();
    while children.iter().any(|&(_, p)| alive(p)) {
        let left: Vec<_> = children.iter().filter(|&&(_, p)| alive(p)).collect();
        assert!(t0.elapsed() < Duration::from_secs(3), "still running 3 s after the launcher died: {left:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
    // launch.json still says running, but a reader can tell the run is dead
    let lj: delaytrack::deploy::launch::LaunchJson =
        serde_json::from_str(&std::fs::read_to_string(l.out.join("launch.json")).unwrap()).unwrap();
    assert_eq!(lj.status, "running");
    assert!(lj.launcher_start.is_some() && lj.boot_id.is_some(), "launch.json records the launcher's start");
    assert_eq!(lj.state(), delaytrack::deploy::launch::RunState::Dead);
    let w = delaytrack().args(["watch", "--json", "--out"]).arg(&l.out).output().unwrap();
    let err = String::from_utf8_lossy(&w.stderr);
    assert_eq!(w.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("its launcher (pid {}) is gone", lj.launcher_pid)), "{err}");
    let o = delaytrack().arg("clean").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let prefix = l.info()["prefix"].as_str().unwrap().to_string();
    l.assert_no_files(&prefix);
}

/// A lock-step run three times as long as the supervisor's row queue (3 x QUEUE_STEPS + 11
/// steps, the rows written by the writer thread as the run goes) with every wait limited to 1 s:
/// it completes, byte-identical to `simulate`, so no write holds the step clock near a timeout.
#[test]
fn a_lockstep_run_longer_than_the_row_queue_with_a_1_s_timeout_matches_simulate() {
    let steps = (3 * delaytrack::deploy::row_writer::QUEUE_STEPS + 11).to_string();
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    let mut c = delaytrack();
    c.args(["-q", "simulate", "--trials", "1", "--steps", &steps, "--delays", "zero", "--out"]);
    let o = c.arg(&sim).output().unwrap();
    assert!(o.status.success(), "simulate: {}", String::from_utf8_lossy(&o.stderr));
    let sc = json(&sim.join("scenario.json"));
    let gains = dir.path().join("gains.json");
    std::fs::write(&gains, serde_json::json!({ "method": "tuned", "gains": sc["gains"] }).to_string()).unwrap();
    let g = gains.display().to_string();
    let mut l = Launch::start(&["--steps", &steps, "--delays", "zero", "--gains", &g, "--timeout-s", "1"]);
    let o = l.finish(Duration::from_secs(180));
    assert_ok(&o, &l.out);
    for f in ["estimates.csv", "truth.csv", "measurements.csv", "mse.csv"] {
        let (a, b) = (std::fs::read(l.out.join(f)).unwrap(), std::fs::read(sim.join(f)).unwrap());
        assert!(a == b, "{f} differs from simulate's");
    }
    l.assert_clean();
}

/// The stop contract: a stop signal ends a launch within 0.5 s whatever it is doing. Read
/// from the launch's own report (`stop_latency_s` in launch.json, from the signal's arrival in
/// the launcher to the status written after the last child is reaped), not from the test's
/// clock; the 0.5 s are the contract's, a responsiveness bound, not a measured speed.
const STOP_CONTRACT_S: f64 = 0.5;

fn assert_stopped_within_the_contract(l: &Launch, o: &Output, sig: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(128 + if sig == "SIGINT" { libc::SIGINT } else { libc::SIGTERM }), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains(&format!("stopped by {sig}")) && err.contains("s after the signal"), "{err}");
    let info = l.info();
    assert_eq!(info["status"], format!("stopped: {sig}"));
    let took = info["stop_latency_s"].as_f64().unwrap_or_else(|| panic!("no stop_latency_s in {info}"));
    assert!(took < STOP_CONTRACT_S, "the launch ended {took} s after {sig}: {info}");
}

/// SIGINT to the launcher of a long lock-step run while the supervisor's writer thread is
/// writing rows (estimates.csv past 2 MB and growing): the run ends within the stop contract,
/// exit 130, and what was written is whole rows: every file ends with a line break and
/// estimates.csv holds only steps whose truth row was written (the writer flushed its queue).
#[test]
fn sigint_while_rows_are_written_ends_the_run_within_half_a_second() {
    let r = reference(Some("zero"));
    let gains = r.gains.display().to_string();
    let mut l = Launch::start(&["--steps", "10000000", "--delays", "zero", "--gains", &gains]);
    l.wait_running("supervisor");
    let est = l.out.join("estimates.csv");
    let t0 = Instant::now();
    while std::fs::metadata(&est).map(|m| m.len()).unwrap_or(0) < 2 << 20 {
        assert!(t0.elapsed() < Duration::from_secs(120), "estimates.csv did not reach 2 MB");
        std::thread::sleep(Duration::from_millis(5));
    }
    signal(l.pid(), libc::SIGINT);
    let o = l.finish(Duration::from_secs(10));
    assert_stopped_within_the_contract(&l, &o, "SIGINT");
    assert!(!l.out.join("summary.json").exists(), "a stopped run has no summary.json");
    let last_step = |f: &str| {
        let text = std::fs::read(l.out.join(f)).unwrap();
        assert_eq!(text.last(), Some(&b'\n'), "{f} ends inside a row");
        let line = text[..text.len() - 1].rsplit(|&c| c == b'\n').next().unwrap();
        let line = String::from_utf8_lossy(line).to_string();
        line.split(',').nth(1).unwrap().parse::<u64>().unwrap_or_else(|_| panic!("{f}: last row {line}"))
    };
    let (e, t) = (last_step("estimates.csv"), last_step("truth.csv"));
    assert!(e > 1000 && e <= t, "estimates up to step {e}, truth up to step {t}");
    last_step("measurements.csv");
    l.assert_clean();
}

/// SIGINT while the launcher compares the deployment with the in-process run (its supervisor
/// ran 20 steps, the in-process run has 10^6 to go, so the comparison is long): the launch
/// ends within the stop contract, exit 130, says the files are not verified, and leaves no
/// in-process run's folder behind.
#[test]
fn sigint_during_the_comparison_with_the_in_process_run_ends_it_within_half_a_second() {
    let r = reference(Some("zero"));
    let gains = r.gains.display().to_string();
    let dir = tempfile::tempdir().unwrap();
    // the deployment stops after 20 steps (the stop beacon names its last step); the launcher
    // compares with its own scenario's 10^6
    let bin = short_supervisor_bin_dir(dir.path(), 20);
    let b = bin.display().to_string();
    let out = dir.path().join("launch");
    let mut l = Launch::start_at(
        tempfile::tempdir().unwrap(),
        out.clone(),
        &["--steps", "1000000", "--delays", "zero", "--gains", &gains, "--bin-dir", &b],
    );
    let verify_dir = || {
        std::fs::read_dir(dir.path())
            .unwrap()
            .flatten()
            .any(|e| e.file_name().to_string_lossy().starts_with(delaytrack::deploy::launch::VERIFY_DIR_PREFIX))
    };
    let t0 = Instant::now();
    while !verify_dir() {
        assert!(t0.elapsed() < Duration::from_secs(120), "the comparison did not start");
        std::thread::sleep(Duration::from_millis(2));
    }
    signal(l.pid(), libc::SIGINT);
    let o = l.finish(Duration::from_secs(10));
    assert_stopped_within_the_contract(&l, &o, "SIGINT");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("during the in-process run of the comparison") && err.contains("not verified"), "{err}");
    assert!(!verify_dir(), "the in-process run's folder was left");
    l.assert_clean();
}

/// SIGINT while the launcher designs the gains (`--gain tuned`: seconds of
/// CPU that look at no signal, before any child exists): the launcher ends at once, exit 130,
/// one line saying no process was started, no launch.json. The bound is the test's own clock
/// and generous (2 s against the design's several seconds): a responsiveness contract.
#[test]
fn sigint_while_the_gains_are_designed_ends_the_launch_at_once() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("launch");
    let child = delaytrack()
        .env("DELAYTRACK_PROGRESS_INTERVAL_MS", "20")
        .args(["launch", "--steps", "1000", "--gain", "tuned", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut l = Launch { child: Some(child), out: out.clone(), _dir: dir };
    let stderr = l.child.as_mut().unwrap().stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let t0 = Instant::now();
    loop {
        let line = rx.recv_timeout(Duration::from_secs(60)).expect("no progress line naming the gains' design");
        if line.contains("tuning gains") {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "no progress line naming the gains' design");
    }
    let t1 = Instant::now();
    signal(l.pid(), libc::SIGINT);
    let o = l.finish(Duration::from_secs(10));
    let took = t1.elapsed();
    assert_eq!(o.status.code(), Some(130), "{o:?}");
    assert!(took < Duration::from_secs(2), "the launch ended {took:?} after SIGINT");
    let mut rest = Vec::new();
    while let Ok(line) = rx.recv_timeout(Duration::from_secs(5)) {
        if !line.starts_with("delaytrack launch:") {
            rest.push(line);
        }
    }
    assert_eq!(rest.len(), 1, "{rest:?}");
    assert!(
        rest[0].contains("stopped by SIGINT while preparing") && rest[0].contains("no process was started"),
        "{rest:?}"
    );
    assert!(!out.join("launch.json").exists());
}

/// A launch whose files differ from the in-process run (its supervisor ran another seed)
/// exits 3, says which files differ, and launch.json's status and `--json` say so.
#[test]
fn a_launch_whose_files_differ_exits_3() {
    let r = reference(Some("zero"));
    let gains = r.gains.display().to_string();
    let dir = tempfile::tempdir().unwrap();
    let bin = foreign_supervisor_bin_dir(dir.path());
    let bin = bin.display().to_string();
    let mut l = Launch::start(&["--steps", STEPS, "--delays", "zero", "--gains", &gains, "--bin-dir", &bin, "--json"]);
    let o = l.finish(Duration::from_secs(120));
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert_eq!(o.status.code(), Some(3), "stdout {out}\nstderr {err}");
    assert!(err.contains("differ from the in-process run: estimates.csv, truth.csv"), "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let status = v["status"].as_str().unwrap();
    assert!(status.starts_with("different: estimates.csv, truth.csv"), "{status}");
    assert_eq!(v["exit_code"], 3);
    assert_eq!(v["verification"]["identical"], false);
    assert_eq!(l.info()["status"], status);
    l.assert_clean();
}

/// A real-time run with more late ticks than --max-late-ticks fails with exit 4 (ticks of
/// 10 us, far below what 8 processes on this machine can keep), and the same run with the
/// budget at 100% passes: the budget decides, and the summary prints it.
#[test]
fn a_realtime_launch_over_its_late_budget_exits_4() {
    let r = reference(Some("zero"));
    let gains = r.gains.display().to_string();
    let args = ["--steps", "3000", "--delays", "zero", "--gains", &gains, "--mode", "realtime", "--period-ms", "0.01"];
    let mut over = args.to_vec();
    over.extend(["--max-late-ticks", "0"]);
    let mut l = Launch::start(&over);
    let o = l.finish(Duration::from_secs(120));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(4), "{err}");
    assert!(err.contains("ticks late, more than the 0 allowed (--max-late-ticks 0)"), "{err}");
    let status = l.info()["status"].as_str().unwrap().to_string();
    assert!(status.starts_with("late: "), "{status}");
    let mut all = args.to_vec();
    all.extend(["--max-late-ticks", "100%", "--no-verify"]);
    let mut l = Launch::start(&all);
    let o = l.finish(Duration::from_secs(120));
    assert_ok(&o, &l.out);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("(allowed 3000: --max-late-ticks 100%)"), "{text}");
}

/// A second launch (or simulate) into a folder a live launch holds is refused with exit 2
/// naming the holder's pid, and the first launch completes byte-identical.
#[test]
fn a_second_run_into_a_held_folder_is_refused() {
    let r = reference(Some("zero"));
    let gains = r.gains.display().to_string();
    let mut l = Launch::start(&[
        "--steps",
        STEPS,
        "--delays",
        "zero",
        "--gains",
        &gains,
        "--mode",
        "realtime",
        "--period-ms",
        "1",
    ]);
    l.wait_running("supervisor");
    let o = delaytrack().args(["-q", "launch", "--steps", "10", "--out"]).arg(&l.out).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("held by a live run (pid {}", l.pid())), "{err}");
    let o = delaytrack().args(["-q", "simulate", "--steps", "10", "--out"]).arg(&l.out).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
    let o = l.finish(Duration::from_secs(120));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);
    // released at the end: the folder can be written again
    let o =
        delaytrack().args(["-q", "simulate", "--steps", "10", "--trials", "1", "--out"]).arg(&l.out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A sensor-node frozen past the timeout: the headline names it (not the first process that
/// gave up waiting), and everything is stopped and cleaned.
#[test]
fn a_frozen_sensor_node_is_named_in_the_headline() {
    let mut l = long_realtime_launch(&["--timeout-s", "2"]);
    let victim = l.wait_running("sensor-node 4");
    signal(victim, libc::SIGSTOP);
    let o = l.finish(Duration::from_secs(30));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    let head = format!("sensor-node 4 (pid {victim}) is stopped");
    assert!(err.contains(&head), "headline does not name the frozen process: {err}");
    assert!(err.find(&head) < err.find("timed out"), "{err}");
    l.assert_clean();
}

/// A root path in a directory anyone may write is refused (exit 2) before anything is deleted,
/// so a symlink planted there never makes the launcher delete what it points to; in a private
/// root the same symlink is reported and left alone, never followed.
#[test]
fn a_planted_symlink_is_never_followed() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("victim");
    std::fs::create_dir(&victim).unwrap();
    std::fs::write(victim.join("precious"), b"keep me").unwrap();
    let open = dir.path().join("open");
    let root = open.join("iox");
    std::fs::create_dir_all(&root).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
    std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o777)).unwrap();
    std::os::unix::fs::symlink(&victim, root.join("dtl999999x5_")).unwrap();
    let cfg = dir.path().join("iceoryx2.toml");
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/iceoryx2.toml")).unwrap();
    let text = text.replace("root-path = \"/tmp/iceoryx2/\"", &format!("root-path = \"{}/\"", root.display()));
    assert!(text.contains(&root.display().to_string()));
    std::fs::write(&cfg, text).unwrap();
    let cfg_s = cfg.display().to_string();

    let mut l = Launch::start(&["--steps", "50", "--iox-config", &cfg_s]);
    let o = l.finish(Duration::from_secs(60));
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("unsafe iceoryx2 root path"), "{o:?}");
    assert!(victim.join("precious").exists(), "the launcher deleted through a symlink");

    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o700)).unwrap();
    let mut l = Launch::start(&["--steps", "50", "--iox-config", &cfg_s]);
    let o = l.finish(Duration::from_secs(60));
    assert_ok(&o, &l.out);
    assert!(victim.join("precious").exists(), "the launcher deleted through a symlink");
    assert!(String::from_utf8_lossy(&o.stderr).contains("symbolic link, not followed"), "{o:?}");
    l.assert_clean();
}

/// `delaytrack` without arguments (what `cargo run --release` runs on a fresh clone) launches
/// the built-in scenario as separate processes and reports the byte-for-byte comparison.
#[test]
fn no_subcommand_launches_the_deployment_and_compares_it() {
    let dir = tempfile::tempdir().unwrap();
    let o = delaytrack().current_dir(dir.path()).output().unwrap();
    assert_ok(&o, &dir.path().join("out-launch"));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("processes        8: supervisor"), "{text}");
    assert!(text.contains("identical, byte for byte"), "{text}");
    let s = json(&dir.path().join("out-launch/summary.json"));
    assert_eq!(s["mode"], "lockstep");
    assert_eq!(s["processes"], 8);
    assert_eq!(json(&dir.path().join("out-launch/launch.json"))["verification"]["identical"], true);
    // `watch` without flags looks where the bare command wrote: it finds the ended launch
    let w = delaytrack().current_dir(dir.path()).args(["watch", "--json"]).output().unwrap();
    let err = String::from_utf8_lossy(&w.stderr);
    assert!(err.contains("out-launch has ended (launch.json: status ok)"), "{err}");
}

/// A failed launch into the folder of an earlier good run leaves no file of the earlier run.
#[test]
fn a_failed_launch_does_not_leave_an_earlier_summary_behind() {
    let r = reference(Some("zero"));
    let gains = r.gains.display().to_string();
    let mut l = Launch::start(&["--steps", "200", "--delays", "zero", "--gains", &gains]);
    let o = l.finish(Duration::from_secs(60));
    assert_ok(&o, &l.out);
    assert!(l.out.join("summary.json").exists());
    let mut again = Launch::start_at(
        tempfile::tempdir().unwrap(),
        l.out.clone(),
        &["--steps", "60000", "--delays", "zero", "--gains", &gains, "--mode", "realtime", "--period-ms", "1"],
    );
    let t0 = Instant::now();
    while std::fs::read_to_string(l.out.join("launch.json")).map(|t| !t.contains("running")).unwrap_or(true) {
        assert!(t0.elapsed() < Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(!l.out.join("summary.json").exists(), "the earlier run's summary.json is still there");
    signal(again.pid(), libc::SIGINT);
    let o = again.finish(Duration::from_secs(10));
    assert_eq!(o.status.code(), Some(130), "{o:?}");
    assert!(!l.out.join("summary.json").exists());
    assert_eq!(again.info()["status"], "stopped: SIGINT");
    again.assert_clean();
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
    // fdi.csv: written by the supervisor from the tests the estimates carry, and in the
    // launcher's own comparison
    assert_same_file(&l.out.join("fdi.csv"), &r.out.join("fdi.csv"));
    let checked = l.info()["verification"]["files"].as_array().unwrap().iter().any(|f| f["file"] == "fdi.csv");
    assert!(checked, "fdi.csv not in the launcher's verification: {}", l.info());
    l.assert_clean();
    let off = reference(Some("FAULT"));
    let (a, b) =
        (std::fs::read(l.out.join("estimates.csv")).unwrap(), std::fs::read(off.out.join("estimates.csv")).unwrap());
    assert_ne!(a, b, "the estimates with FDI equal those without: the nodes did not isolate the fault");
    let s = json(&r.out.join("summary.json"));
    assert!(s["fdi"]["faults"][0]["detection_step"][0].as_u64().is_some(), "{s}");
}

/// The start-up sweep never removes a live deployment: a role whose launcher pid is dead but
/// whose iceoryx2 node is alive (an orphan, still running) keeps its files through another
/// launch; once it has ended, `delaytrack clean` removes them.
#[test]
fn the_sweep_spares_a_launch_whose_nodes_are_alive() {
    let dead = {
        let mut c = Command::new("true").spawn().unwrap();
        let pid = c.id();
        c.wait().unwrap();
        pid
    };
    let prefix = format!("dtl{dead}x00cafe_");
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("iceoryx2.toml");
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/iceoryx2.toml")).unwrap();
    let text = text
        .replace("prefix = \"dt_\"", &format!("prefix = \"{prefix}\""))
        .replace("root-path = \"/tmp/iceoryx2/\"", &format!("root-path = \"/tmp/iceoryx2/{prefix}/\""));
    assert!(text.contains(&prefix));
    std::fs::write(&cfg, text).unwrap();
    let r = reference(Some("zero"));
    let mut orphan = Launch {
        child: Some(
            delaytrack()
                .args(["role", "link-emulator", "--delays", "zero", "--timeout-s", "60", "--gains"])
                .arg(&r.gains)
                .arg("--iox-config")
                .arg(&cfg)
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        ),
        out: dir.path().join("none"),
        _dir: tempfile::tempdir().unwrap(),
    };
    let files = || -> usize {
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .count()
    };
    let t0 = Instant::now();
    while files() < 3 {
        assert!(t0.elapsed() < Duration::from_secs(60), "the orphan role created no shared memory");
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = files();
    let gains = r.gains.display().to_string();
    let mut l = Launch::start(&["--steps", "200", "--delays", "zero", "--gains", &gains]);
    let o = l.finish(Duration::from_secs(120));
    assert_ok(&o, &l.out);
    assert!(alive(orphan.pid()), "the orphan role ended early");
    assert!(files() >= before, "the sweep removed files of a live node ({} of {before} left)", files());
    signal(orphan.pid(), libc::SIGTERM);
    let st = orphan.finish(Duration::from_secs(10));
    assert_eq!(st.status.code(), Some(143), "{st:?}");
    let o = delaytrack().arg("clean").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(files(), 0, "clean left files of the ended launch");
    assert!(!Path::new(&format!("/tmp/iceoryx2/{prefix}")).exists());
}

/// An observer process of a launch (`delaytrack watch` or `scripts/watch.py`), killed by pid and
/// reaped when dropped, also when the test fails.
#[cfg(feature = "tui")]
struct Observer(Option<Child>);

#[cfg(feature = "tui")]
impl Observer {
    fn start(mut c: Command) -> (Observer, std::sync::mpsc::Receiver<String>) {
        let mut child = c.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        (Observer(Some(child)), rx)
    }

    fn pid(&self) -> u32 {
        self.0.as_ref().map(|c| c.id()).unwrap_or(0)
    }

    /// Waits for the observer to end (at most `limit`) and returns its status and stderr.
    fn finish(&mut self, limit: Duration) -> (std::process::ExitStatus, String) {
        let mut c = self.0.take().unwrap();
        let t0 = Instant::now();
        loop {
            if let Some(st) = c.try_wait().unwrap() {
                let mut err = String::new();
                use std::io::Read;
                c.stderr.take().unwrap().read_to_string(&mut err).unwrap();
                return (st, err);
            }
            if t0.elapsed() > limit {
                self.0 = Some(c);
                panic!("observer did not end within {limit:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

#[cfg(feature = "tui")]
impl Drop for Observer {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A Python interpreter with the official iceoryx2 bindings: python3 if it has them, else a
/// virtual environment under `target/py-venv`, created on first use (pip needs the network).
/// None, with the reason printed, when neither can be had; `DELAYTRACK_REQUIRE_PYTHON=1` (set by
/// `.ci/run`) makes that a failure instead.
#[cfg(feature = "tui")]
fn python_client() -> Option<PathBuf> {
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).parent().unwrap().join("py-venv");
    match delaytrack::commands::smoke::python_with_iceoryx2(&venv, true) {
        Ok(p) => Some(p),
        Err(why) if std::env::var("DELAYTRACK_REQUIRE_PYTHON").as_deref() == Ok("1") => {
            panic!("DELAYTRACK_REQUIRE_PYTHON=1 but no Python client: {why}")
        }
        Err(why) => {
            eprintln!("skipped: the Python observer (scripts/watch.py): {why}");
            None
        }
    }
}

/// The rows of `file` (a CSV of `simulate`) keyed by their leading integer columns.
#[cfg(feature = "tui")]
fn csv_rows(file: &Path, keys: usize) -> HashMap<Vec<u64>, Vec<f64>> {
    std::fs::read_to_string(file)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                f[..keys].iter().map(|v| v.parse().unwrap()).collect(),
                f[keys..].iter().map(|v| v.parse().unwrap()).collect(),
            )
        })
        .collect()
}

/// Four observers on one launch (the monitor service's safe overflow and its observer slots):
/// `delaytrack watch --json` reading every sample, a second one frozen by SIGSTOP for the whole
/// run, the Python client `scripts/watch.py` (official iceoryx2 bindings) and the terminal view
/// rendered in this test (ratatui's test backend). The run stays byte-identical to `simulate`;
/// the samples carry exactly the truth and estimates of the output files.
#[cfg(feature = "tui")]
#[test]
fn observers_reading_or_frozen_leave_the_run_byte_identical() {
    // with a fault and FDI, so the monitor's isolation marks are checked against fdi.csv too
    // the Python client first: a virtual environment may have to be made for it
    let python_exe = python_client();
    let mut args = vec!["--steps", STEPS, "--mode", "realtime", "--period-ms", "1"];
    args.extend(FDI_ARGS);
    let mut l = Launch::start(&args);
    let watch = |extra: &[&str]| {
        let mut c = delaytrack();
        c.args(["watch", "--json", "--timeout-s", "60", "--out"]).arg(&l.out).args(extra);
        Observer::start(c)
    };
    let (mut reader, lines) = watch(&[]);
    let (frozen, frozen_lines) = watch(&[]);
    let mut python = python_exe.map(|py| {
        let mut c = Command::new(py);
        c.arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/watch.py")).arg("--out").arg(&l.out);
        c.args(["--max-samples", "300", "--timeout", "60"]);
        Observer::start(c)
    });

    // freeze the second observer once it receives samples
    let first = frozen_lines.recv_timeout(Duration::from_secs(60)).expect("the observer to be frozen got no sample");
    assert!(first.contains("\"kind\":\"step\""), "{first}");
    signal(frozen.pid(), libc::SIGSTOP);
    let t0 = Instant::now();
    while proc_state(frozen.pid()) != Some('T') {
        assert!(t0.elapsed() < Duration::from_secs(5), "SIGSTOP did not stop the observer");
        std::thread::sleep(Duration::from_millis(5));
    }

    // the terminal view, attached through the library
    use delaytrack::deploy::observer::{Observer as Attached, Target, WatchState};
    let target = Target::from_out(&l.out, Duration::from_secs(60)).unwrap();
    let view = Attached::attach(target, "test-view").unwrap();
    let mut st = WatchState::new(&view.target.prefix);
    let t0 = Instant::now();
    while st.received < 50 {
        assert!(t0.elapsed() < Duration::from_secs(60), "the view got {} samples", st.received);
        for m in view.next(Duration::from_millis(100)).unwrap() {
            st.on_sample(&m);
        }
    }
    let last = st.last.clone().unwrap();
    let frame = delaytrack::ui::watch::frame_text(&st, 100, 24);
    assert!(frame.contains(&format!("launch {}", view.target.prefix)), "{frame}");
    assert!(frame.contains(&format!("step {}/{STEPS}", last.head.step)), "{frame}");
    assert!(frame.contains("sensor 5") && frame.contains("hop latency"), "{frame}");
    assert!(frame.contains(&format!("{:.3e}", last.sensors[3].sq_err)), "sensor 3's error in {frame}");
    drop(view);

    // the in-process reference only now: the run must not end before the observers attach
    let r = reference(Some("FDI"));
    let o = l.finish(Duration::from_secs(240));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);

    // what the observers received is exactly what the files hold
    let truth = csv_rows(&l.out.join("truth.csv"), 2);
    let est = csv_rows(&l.out.join("estimates.csv"), 3);
    let fdi = csv_rows(&l.out.join("fdi.csv"), 3);
    let isolated = std::cell::Cell::new(0);
    let check = |v: &serde_json::Value| {
        let k = v["step"].as_u64().unwrap();
        for (i, f) in v["fdi"].as_array().unwrap().iter().enumerate() {
            // fdi.csv: statistic, threshold, flagged
            let flagged = fdi[&vec![0, k, i as u64]][2] == 1.0;
            assert_eq!(f.as_str(), Some(if flagged { "isolated" } else { "clear" }), "sensor {i} at step {k}");
            isolated.set(isolated.get() + flagged as usize);
        }
        let x: Vec<f64> = v["truth"].as_array().unwrap().iter().map(|e| e.as_f64().unwrap()).collect();
        assert_eq!(x, truth[&vec![0, k]], "truth of step {k}");
        for (i, xi) in v["xhat"].as_array().unwrap().iter().enumerate() {
            let xi: Vec<f64> = xi.as_array().unwrap().iter().map(|e| e.as_f64().unwrap()).collect();
            assert_eq!(xi, est[&vec![0, k, i as u64]], "estimate of sensor {i} at step {k}");
        }
    };
    let (st, err) = reader.finish(Duration::from_secs(60));
    assert!(st.success(), "watch --json: {st} {err}");
    let got: Vec<serde_json::Value> = lines.try_iter().map(|l| serde_json::from_str(&l).unwrap()).collect();
    assert!(got.len() > 1000, "the reading observer got {} samples", got.len());
    assert_eq!(got.last().unwrap()["kind"], "end");
    assert_eq!(got.last().unwrap()["lost"], 0);
    for v in got.iter().filter(|v| v["kind"] == "step") {
        check(v);
    }
    assert!(isolated.get() > 100, "the faulty sensor was seen isolated {} times", isolated.get());
    if let Some((python, py_lines)) = python.as_mut() {
        let (st, err) = python.finish(Duration::from_secs(60));
        assert!(st.success(), "scripts/watch.py ({st}): {err}");
        let got: Vec<serde_json::Value> = py_lines.try_iter().map(|l| serde_json::from_str(&l).unwrap()).collect();
        assert!(got[0]["attached"].as_str().is_some_and(|p| p.starts_with("dtl")), "{:?}", got[0]);
        assert_eq!(got.len(), 301, "attached line + 300 samples");
        for v in &got[1..] {
            check(v);
        }
    }
    assert_eq!(proc_state(frozen.pid()), Some('T'), "the frozen observer stayed frozen");
    drop(frozen);
    l.assert_clean();
}

/// Past the monitor service's observer slots (eight, `MONITOR_SUBSCRIBERS`), every client says
/// "observer limit (8) reached" and exits 1: `delaytrack watch` and `scripts/watch.py`, while
/// eight observers (attached through the library) hold the slots; the run is not disturbed.
#[cfg(feature = "tui")]
#[test]
fn a_ninth_observer_is_told_the_observer_limit() {
    use delaytrack::deploy::observer::{Observer as Attached, Target};
    use delaytrack::deploy::services::MONITOR_SUBSCRIBERS;
    let python_exe = python_client();
    let mut l = long_realtime_launch(&[]);
    l.wait_running("supervisor");
    let held: Vec<Attached> = (0..MONITOR_SUBSCRIBERS)
        .map(|i| {
            Attached::attach(Target::from_out(&l.out, Duration::from_secs(60)).unwrap(), &format!("held-{i}")).unwrap()
        })
        .collect();
    let limit = format!("observer limit ({MONITOR_SUBSCRIBERS}) reached");
    let mut c = delaytrack();
    c.args(["watch", "--json", "--timeout-s", "20", "--out"]).arg(&l.out);
    let (mut watch, _) = Observer::start(c);
    let (st, err) = watch.finish(Duration::from_secs(30));
    assert_eq!(st.code(), Some(1), "delaytrack watch: {err}");
    assert!(err.contains(&limit), "delaytrack watch: {err}");
    if let Some(py) = python_exe {
        let mut c = Command::new(py);
        c.arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/watch.py")).arg("--out").arg(&l.out);
        c.args(["--timeout", "20"]);
        let (mut python, _) = Observer::start(c);
        let (st, err) = python.finish(Duration::from_secs(30));
        assert_eq!(st.code(), Some(1), "scripts/watch.py: {err}");
        assert!(err.contains(&limit) && !err.contains("Traceback"), "scripts/watch.py: {err}");
    }
    assert!(held.iter().all(|o| o.target.alive()), "the launch kept running");
    drop(held);
    signal(l.pid(), libc::SIGTERM);
    let o = l.finish(Duration::from_secs(10));
    assert_eq!(o.status.code(), Some(143), "{o:?}");
    l.assert_clean();
}

/// The launcher's process line lists a few processes by name and pid, and a run of four or
/// more of one kind as one entry with its count and first and last pid.
#[test]
fn the_process_line_summarises_a_large_launch() {
    use delaytrack::deploy::launch::ChildInfo;
    let child = |name: &str, pid: u32| ChildInfo { name: name.into(), pid, cpu_s: None, sched: None };
    let mut big = vec![child("supervisor", 10), child("link-emulator", 11)];
    big.extend((0..64).map(|i| child(&format!("sensor-node {i}"), 100 + 2 * i)));
    assert_eq!(
        delaytrack::ui::launch::process_list(&big),
        "supervisor [10], link-emulator [11], 64 sensor-nodes [100..226]"
    );
    let small =
        [child("supervisor", 1), child("link-emulator", 2), child("sensor-node 0", 3), child("sensor-node 1", 4)];
    assert_eq!(
        delaytrack::ui::launch::process_list(&small[..3]),
        "supervisor [1], link-emulator [2], sensor-node 0 [3]"
    );
    assert_eq!(
        delaytrack::ui::launch::process_list(&small),
        "supervisor [1], link-emulator [2], sensor-node 0 [3], sensor-node 1 [4]"
    );
}

/// Link models in lock-step: per-sample delays and drops drawn by the emulator from
/// the same per-link streams as the simulator, the receivers' hold or on-arrival rule, and the
/// emulator's end-of-step marks give the same files as `simulate --trials 1`, byte for byte
/// (scenario.json records the link model); and the estimates differ from the fixed-delay run
/// (the link model did act in the deployment).
#[test]
fn link_models_match_simulate_byte_for_byte() {
    let fixed = reference(None);
    for links in
        ["--variation uniform --processing on-arrival --drop 0.2", "--variation bursty --processing hold --drop 0.3"]
    {
        let r = reference(Some(&format!("LINKS {links}")));
        let gains = r.gains.display().to_string();
        let mut args = vec!["--steps", STEPS, "--gains", &gains];
        args.extend(links.split_whitespace());
        let mut l = Launch::start(&args);
        let o = l.finish(Duration::from_secs(120));
        assert_ok(&o, &l.out);
        assert_matches(&l, &r);
        l.assert_clean();
        let (a, b) = (
            std::fs::read(l.out.join("estimates.csv")).unwrap(),
            std::fs::read(fixed.out.join("estimates.csv")).unwrap(),
        );
        assert_ne!(a, b, "{links}: the same estimates as with fixed delays");
        assert!(json(&l.out.join("scenario.json"))["links"]["drop"].as_f64().is_some_and(|d| d > 0.0));
    }
}

/// A link model in real-time mode (1 ms period): samples also wait for `send_time + d P`, and
/// the files are still those of `simulate`.
#[test]
fn link_model_in_realtime_matches_simulate() {
    let links = "--variation uniform --processing on-arrival --drop 0.2";
    let r = reference(Some(&format!("LINKS {links}")));
    let gains = r.gains.display().to_string();
    let mut args = vec!["--steps", STEPS, "--gains", &gains, "--mode", "realtime", "--period-ms", "1"];
    args.extend(links.split_whitespace());
    let mut l = Launch::start(&args);
    let o = l.finish(Duration::from_secs(120));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);
    assert_eq!(json(&l.out.join("summary.json"))["mode"], "realtime");
    l.assert_clean();
}

/// With `[fdi] downweight = 0.5` the neighbours of a flagged sensor use its degraded mark, so the
/// estimates differ from those with the mark ignored; the deployment still matches `simulate`
/// byte for byte (estimates and fdi.csv) only if every mark travels in the `Estimate` and
/// `LinkSample` payloads with the estimate of its own stamp.
#[test]
fn downweighted_marks_travel_with_their_estimates() {
    let r = reference(Some("FDI_DW"));
    let (gains, sc) = (r.gains.display().to_string(), r._dir.path().join(DOWNWEIGHT_TOML).display().to_string());
    let mut args = vec!["--steps", STEPS, "--gains", &gains, "--scenario", &sc];
    args.extend(FDI_ARGS);
    let mut l = Launch::start(&args);
    let o = l.finish(Duration::from_secs(120));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);
    assert_same_file(&l.out.join("fdi.csv"), &r.out.join("fdi.csv"));
    l.assert_clean();
    let plain = reference(Some("FDI"));
    let (a, b) =
        (std::fs::read(l.out.join("estimates.csv")).unwrap(), std::fs::read(plain.out.join("estimates.csv")).unwrap());
    assert_ne!(a, b, "down-weighting changed nothing: the marks did not reach the neighbours");
}

/// A gains file with matrix consensus weights (paper.toml's LMI gains, a non-scalar 6 x 6 block
/// `W_ij` on every link, rows summing to `I`), named by the scenario's `[gains]` for
/// `simulate` and handed to the launcher with `--gains`: the deployment's sensor-nodes run the
/// matrix weights and give the same files as `simulate`, byte for byte (also by the launcher's
/// own comparison); and the weights matter (the estimates differ from the scalar run's).
#[test]
#[allow(non_snake_case)]
fn matrix_weight_gains_file_matches_simulate_byte_for_byte() {
    use delaytrack::math::prediction::MsePredictor;
    use delaytrack::run::scenario::{Overrides, Scenario};
    let sc = Scenario::load(None, &Overrides::default()).unwrap();
    let K = sc.read_gains_file().unwrap().K;
    let W = common::perturbed(&MsePredictor::new(&sc.system).unwrap(), 1.0 / 3.0);
    let record = delaytrack::math::gain::GainsFile::new("matrix-weights", Default::default(), &sc.system.positions, &K)
        .with_matrix_weights(&sc.system.graph, &W);
    let dir = tempfile::tempdir().unwrap();
    let gains = dir.path().join("mw-gains.json");
    std::fs::write(&gains, serde_json::to_string_pretty(&record).unwrap()).unwrap();
    let toml = include_str!("../ipc_config/paper.toml").replace("\"paper-gains.json\"", "\"mw-gains.json\"");
    assert!(toml.contains("mw-gains.json"));
    let scenario = dir.path().join("mw.toml");
    std::fs::write(&scenario, toml).unwrap();
    let out = dir.path().join("sim");
    let o = delaytrack()
        .args(["-q", "simulate", "--trials", "1", "--steps", STEPS, "--scenario"])
        .arg(&scenario)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "simulate failed: {}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(json(&out.join("summary.json"))["stable"], true, "the matrix-weight loop is certified stable");
    let r = Reference { _dir: dir, out, gains };
    let g = r.gains.display().to_string();
    let mut l = Launch::start(&["--steps", STEPS, "--gains", &g]);
    let o = l.finish(Duration::from_secs(240));
    assert_ok(&o, &l.out);
    assert_matches(&l, &r);
    assert!(json(&l.out.join("gains.json"))["weights"].as_array().is_some_and(|w| !w.is_empty()));
    l.assert_clean();
    let plain = reference(None);
    let (a, b) =
        (std::fs::read(l.out.join("estimates.csv")).unwrap(), std::fs::read(plain.out.join("estimates.csv")).unwrap());
    assert_ne!(a, b, "the matrix weights changed nothing");
}

/// `launch --peer KIND`: every sensor-node runs a distributed filter of the literature over the
/// same services (one estimate sample per consensus round, each carrying that round's message).
/// For ICF with L = 3 and HCMCI with L = 2 rounds a step, and KCF (one), on the paper's network
/// with its delays: the launch completes, its files are the in-process run of the same peer byte
/// for byte (the launcher's own comparison), and its steady-state MSE is the one `compare`
/// computes for that peer on the same trial (another path through the library: compare's trial
/// loop and mean), and not the consensus filter's.
#[test]
fn peers_as_sensor_nodes_match_their_in_process_run() {
    use delaytrack::run::simulation::steady_state_start;
    let steps = 300u64;
    for (peer, rounds) in [("icf", "3"), ("hcmci", "2"), ("kcf", "1")] {
        let mut l = Launch::start(&["--steps", &steps.to_string(), "--peer", peer, "--peer-rounds", rounds]);
        let o = l.finish(Duration::from_secs(120));
        assert_ok(&o, &l.out);
        let v = &l.info()["verification"];
        assert_eq!(v["identical"], true, "{peer}: the launcher's comparison with the in-process peer: {v}");
        let s = json(&l.out.join("summary.json"));
        assert_eq!((s["lost"].as_u64(), s["steps"].as_u64()), (Some(0), Some(steps)), "{peer}: {s}");
        l.assert_clean();

        let mse: Vec<f64> = std::fs::read_to_string(l.out.join("mse.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|r| r.split(',').nth(1).unwrap().parse().unwrap())
            .collect();
        let tail = &mse[steady_state_start(steps)..];
        let launched = tail.iter().sum::<f64>() / tail.len() as f64;

        let dir = tempfile::tempdir().unwrap();
        let c = delaytrack()
            .current_dir(dir.path())
            .args(["-q", "compare", "--trials", "1", "--steps", &steps.to_string(), "--skip-designs"])
            .args(["--peer-rounds", rounds, "--out", "c"])
            .output()
            .unwrap();
        assert!(c.status.success(), "compare: {}", String::from_utf8_lossy(&c.stderr));
        let report = json(&dir.path().join("c/compare.json"));
        let of = |m: &str| {
            report["methods"].as_array().unwrap().iter().find(|x| x["method"] == m).unwrap()["steady_state_mse"]
                .as_f64()
                .unwrap()
        };
        let own = report["methods"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["method"].as_str().unwrap().starts_with("consensus_"));
        let (want, consensus) = (of(peer), of(own.unwrap()["method"].as_str().unwrap()));
        assert!((launched - want).abs() <= 1e-12 * want, "{peer}: launch MSE {launched:e}, compare {want:e}");
        assert!((launched - consensus).abs() > 1e-6 * consensus, "{peer}: the consensus filter's MSE {consensus:e}");
    }
}
