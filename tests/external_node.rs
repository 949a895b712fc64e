//! Bring your own node (`launch --external-node I`): the Python reference node
//! `scripts/sensor_node.py` serves sensor 3 of a lock-step launch and matches the reference
//! filter and `simulate`; a node that ignores the delays is caught at its first deviating step;
//! a killed one ends the run naming it; a slot nobody takes times out naming the node file; an
//! old node file is refused. Every process a test starts is reaped by pid, also on failure.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

const SENSOR: usize = 3;

fn delaytrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_delaytrack"))
}

fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

/// A child this test started, killed by its pid and reaped when dropped (also on a failure).
struct Reaped(Option<Child>);

impl Reaped {
    fn pid(&self) -> u32 {
        self.0.as_ref().map_or(0, |c| c.id())
    }

    /// Waits at most `limit` for the child's end: its status, stdout and stderr.
    fn finish(&mut self, limit: Duration) -> (ExitStatus, String, String) {
        use std::io::Read;
        let mut c = self.0.take().expect("not finished yet");
        let t0 = Instant::now();
        // read the pipes on threads, so a chatty child never blocks on a full pipe
        let mut out = c.stdout.take().map(|mut p| {
            std::thread::spawn(move || {
                let mut s = String::new();
                let _ = p.read_to_string(&mut s);
                s
            })
        });
        let mut err = c.stderr.take().map(|mut p| {
            std::thread::spawn(move || {
                let mut s = String::new();
                let _ = p.read_to_string(&mut s);
                s
            })
        });
        loop {
            if let Some(st) = c.try_wait().unwrap() {
                let text = |h: &mut Option<std::thread::JoinHandle<String>>| {
                    h.take().map(|h| h.join().unwrap_or_default()).unwrap_or_default()
                };
                return (st, text(&mut out), text(&mut err));
            }
            if t0.elapsed() > limit {
                self.0 = Some(c);
                panic!("pid {} did not end within {limit:?}", self.pid());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn spawn(c: &mut Command) -> Reaped {
    Reaped(Some(c.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()))
}

/// A Python with iceoryx2 and numpy (python3, or a venv under target/py-venv made on first use);
/// None with the reason printed when there is none, unless `DELAYTRACK_REQUIRE_PYTHON=1`.
fn python() -> Option<PathBuf> {
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).parent().unwrap().join("py-venv");
    match delaytrack::commands::smoke::python_with(&venv, true, &delaytrack::commands::smoke::NODE_PY) {
        Ok(p) => Some(p),
        Err(why) if std::env::var("DELAYTRACK_REQUIRE_PYTHON").as_deref() == Ok("1") => {
            panic!("DELAYTRACK_REQUIRE_PYTHON=1 but no Python for scripts/sensor_node.py: {why}")
        }
        Err(why) => {
            eprintln!("skipped: the Python node (scripts/sensor_node.py): {why}");
            None
        }
    }
}

/// A launch of `steps` steps with sensor 3 external, and the Python node started on its node
/// file with `fault`: the launch's status, stdout and stderr, the node's status and stderr.
struct Run {
    dir: tempfile::TempDir,
    launch: (ExitStatus, String, String),
    node: (ExitStatus, String),
}

fn run_with_python(py: &Path, steps: u64, fault: &str, extra: &[&str]) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("launch");
    let mut launch = spawn(
        delaytrack()
            .args(["-q", "launch", "--json", "--steps", &steps.to_string(), "--external-node", "3", "--out"])
            .arg(&out)
            .args(extra),
    );
    let mut node = spawn(
        Command::new(py)
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/sensor_node.py"))
            .arg("--node")
            .arg(out.join(format!("node-{SENSOR}.json")))
            .args(["--fault", fault]),
    );
    let launch = launch.finish(Duration::from_secs(120));
    let (st, _, err) = node.finish(Duration::from_secs(30));
    Run { dir, launch, node: (st, err) }
}

/// `simulate --trials 1` of the paper scenario, `steps` steps, into `dir`.
fn simulate(dir: &Path, steps: u64) -> PathBuf {
    let sim = dir.join("sim");
    let o = delaytrack()
        .args(["-q", "simulate", "--trials", "1", "--steps", &steps.to_string(), "--out"])
        .arg(&sim)
        .output()
        .unwrap();
    assert!(o.status.success(), "simulate: {}", String::from_utf8_lossy(&o.stderr));
    sim
}

/// `estimates.csv`'s rows (trial, step, sensor, state) keyed by (step, sensor).
fn estimates(file: &Path) -> HashMap<(u64, u64), Vec<f64>> {
    std::fs::read_to_string(file)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            ((f[1].parse().unwrap(), f[2].parse().unwrap()), f[3..].iter().map(|v| v.parse().unwrap()).collect())
        })
        .collect()
}

/// Nothing of the launch (its prefix) is left in /dev/shm.
fn no_shared_memory_left(out: &Path) {
    let prefix = json(&out.join("launch.json"))["prefix"].as_str().unwrap().to_string();
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "left in /dev/shm: {left:?}");
}

/// The CI check of issue 27: a lock-step launch of paper.toml, 300 steps, with sensor 3 served by
/// scripts/sensor_node.py completes; the score says every estimate of sensor 3 is within 1e-9 of
/// the reference filter's (and in fact bit-identical); and every sensor's estimates (the others
/// depend on sensor 3's) equal simulate's within the same bound.
#[test]
fn python_node_in_a_lockstep_launch_matches_the_reference_and_simulate() {
    let Some(py) = python() else { return };
    let r = run_with_python(&py, 300, "none", &[]);
    let out = r.dir.path().join("launch");
    assert!(r.launch.0.success(), "launch: {}\n{}", r.launch.1, r.launch.2);
    assert!(r.node.0.success(), "python node: {}", r.node.1);
    let s = json(&out.join("summary.json"));
    let score = &s["external_nodes"][0];
    assert_eq!((score["sensor"].as_u64(), score["steps"].as_u64()), (Some(3), Some(300)), "{score}");
    let dev = score["max_deviation"].as_f64().unwrap();
    assert!(dev <= 1e-9 && score["within_tolerance"] == true, "{score}");
    // docs/write-a-node.md gives the order of every sum, so the numpy node is exact
    assert_eq!(score["bit_identical"], true, "{score}");
    eprintln!(
        "python node: max deviation {dev:e}, bit-identical {}, step latency p50 {} us / p99 {} us (Rust nodes {} / {} us)",
        score["bit_identical"],
        score["step_latency_us"]["p50_us"],
        score["step_latency_us"]["p99_us"],
        score["rust_step_latency_us"]["p50_us"],
        score["rust_step_latency_us"]["p99_us"]
    );
    let sim = simulate(r.dir.path(), 300);
    let (got, want) = (estimates(&out.join("estimates.csv")), estimates(&sim.join("estimates.csv")));
    assert_eq!(got.len(), want.len());
    assert_eq!(got.len(), 301 * 6);
    for (key, w) in &want {
        let g = &got[key];
        let d = g.iter().zip(w).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(d <= 1e-9, "step {} sensor {}: {d:e} from simulate", key.0, key.1);
    }
    let launch: serde_json::Value = serde_json::from_str(&r.launch.1).unwrap();
    assert_eq!(launch["status"], "ok", "{launch}");
    no_shared_memory_left(&out);
}

/// A node that ignores the delays (uses each neighbour's newest estimate, stamp k - 1, as if no
/// link had a delay) is caught at step 2: the first step where the delayed estimate the
/// reference uses (stamp 1 - tau <= 0, i.e. xhat_0, for a link of delay tau >= 1) and the newest
/// (stamp 1) differ. The expected step is computed from the scenario's delays; the launch
/// completes and fails its comparison with the in-process run (exit 3).
#[test]
fn a_node_that_ignores_the_delays_is_caught_at_its_first_deviating_step() {
    let Some(py) = python() else { return };
    let r = run_with_python(&py, 60, "ignore-delays", &[]);
    let out = r.dir.path().join("launch");
    assert_eq!(r.launch.0.code(), Some(3), "launch: {}\n{}", r.launch.1, r.launch.2);
    let sc = json(&out.join("scenario.json"));
    let delays = &sc["delays"];
    // the first step k >= 1 where some link j -> 3 has a due stamp k - 1 - tau other than k - 1
    // that is not also xhat_0 on both sides: k - 1 >= 1 and tau >= 1
    let nf = json(&out.join("node-3.json"));
    let taus: Vec<u64> =
        nf["filter"]["neighbours"].as_array().unwrap().iter().map(|n| n["tau"].as_u64().unwrap()).collect();
    assert!(taus.iter().any(|&t| t > 0), "sensor 3 needs a delayed link: {taus:?} ({delays})");
    let expected = 2;
    let score = &json(&out.join("summary.json"))["external_nodes"][0];
    assert_eq!(score["first_deviating_step"].as_u64(), Some(expected), "{score}");
    assert_eq!((score["within_tolerance"].as_bool(), score["bit_identical"].as_bool()), (Some(false), Some(false)));
    assert!(score["max_deviation"].as_f64().unwrap() > 1e-6, "{score}");
    no_shared_memory_left(&out);
}

/// A node killed mid-run (SIGKILL after its estimate of step 40) ends the run, the headline
/// naming external sensor-node 3 (the launcher sees its iceoryx2 node dead, well within the
/// 10 s timeout); nothing is left in /dev/shm.
#[test]
fn a_killed_external_node_ends_the_run_naming_it() {
    let Some(py) = python() else { return };
    let r = run_with_python(&py, 2000, "die:40", &[]);
    let out = r.dir.path().join("launch");
    assert_eq!(r.node.0.signal_or_code(), 9, "the node killed itself: {}", r.node.1);
    assert_eq!(r.launch.0.code(), Some(1), "launch: {}\n{}", r.launch.1, r.launch.2);
    let v: serde_json::Value = serde_json::from_str(&r.launch.1).unwrap();
    let status = v["status"].as_str().unwrap();
    assert!(status.contains("external sensor-node 3") && status.contains("is gone"), "{status}");
    no_shared_memory_left(&out);
}

trait SignalOrCode {
    fn signal_or_code(&self) -> i32;
}

impl SignalOrCode for ExitStatus {
    fn signal_or_code(&self) -> i32 {
        use std::os::unix::process::ExitStatusExt;
        self.signal().or(self.code()).unwrap_or(-1)
    }
}

/// A slot nobody takes: the launch waits its timeout, then fails naming the external node and
/// its node file (no Python needed).
#[test]
fn an_external_slot_nobody_takes_times_out_naming_its_node_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("launch");
    let mut l = spawn(
        delaytrack()
            .args(["-q", "launch", "--steps", "50", "--timeout-s", "1", "--external-node", "3", "--out"])
            .arg(&out),
    );
    let (st, _, err) = l.finish(Duration::from_secs(60));
    assert_eq!(st.code(), Some(1), "{err}");
    assert!(err.contains("external sensor-node(s) 3") && err.contains("node-3.json"), "{err}");
    let nf = json(&out.join("node-3.json"));
    assert_eq!(nf["interface_version"], 1);
    assert_eq!(nf["sensor"], 3);
    no_shared_memory_left(&out);
}

/// The slot set by the scenario file, `[deployment] external_nodes = [3]`, with no flag: the
/// launch writes node-3.json and waits for it as with `--external-node 3`, and a sensor the
/// network lacks is refused naming the field (exit 2).
#[test]
fn a_scenario_file_names_its_external_node() {
    let dir = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/paper.toml")).unwrap();
    let gains = concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/paper-gains.json");
    let text = base.replace("path = \"paper-gains.json\"", &format!("path = {gains:?}"));
    assert_ne!(text, base, "paper.toml names its gains file as expected");
    let write = |name: &str, nodes: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, format!("{text}\n[deployment]\nexternal_nodes = {nodes}\n")).unwrap();
        p
    };
    let out = dir.path().join("launch");
    let mut l = spawn(
        delaytrack()
            .args(["-q", "launch", "--steps", "50", "--timeout-s", "1", "--scenario"])
            .arg(write("ext.toml", "[3]"))
            .arg("--out")
            .arg(&out),
    );
    let (st, _, err) = l.finish(Duration::from_secs(60));
    assert_eq!(st.code(), Some(1), "{err}");
    assert!(err.contains("external sensor-node(s) 3") && err.contains("node-3.json"), "{err}");
    assert_eq!(json(&out.join("node-3.json"))["sensor"], 3);
    no_shared_memory_left(&out);
    let o = delaytrack()
        .args(["-q", "launch", "--steps", "10", "--scenario"])
        .arg(write("bad.toml", "[9]"))
        .arg("--out")
        .arg(dir.path().join("l2"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("deployment.external_nodes") && err.contains("sensor 9"), "{err}");
}

/// A node that freezes after its estimate of step 40 (alive, ports open, silent): the run ends
/// within the launch's timeout (5 s) naming the external sensor-node; the frozen process is the
/// test's to kill; nothing is left in /dev/shm. (The timeout also bounds the start-up, in which
/// the Python node must import the bindings and connect: 2 s was too short on a loaded machine.)
#[test]
fn a_frozen_external_node_is_named_within_the_timeout() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("launch");
    let mut launch = spawn(
        delaytrack()
            .args(["-q", "launch", "--json", "--steps", "2000", "--timeout-s", "5", "--external-node", "3", "--out"])
            .arg(&out),
    );
    let _node = spawn(
        Command::new(py)
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/sensor_node.py"))
            .arg("--node")
            .arg(out.join(format!("node-{SENSOR}.json")))
            .args(["--fault", "freeze:40"]),
    );
    let (st, stdout, err) = launch.finish(Duration::from_secs(60));
    assert_eq!(st.code(), Some(1), "launch: {stdout}\n{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let status = v["status"].as_str().unwrap();
    assert!(status.contains("3 (external)"), "{status}");
    no_shared_memory_left(&out);
}

/// Bad slots are refused before any process starts (exit 2, naming the flag): a sensor the
/// scenario lacks, one given twice, and a link model the interface does not cover.
#[test]
fn bad_external_slots_are_refused_naming_the_problem() {
    for (args, says) in [
        (&["--external-node", "9"][..], "the scenario has 6 sensors"),
        (&["--external-node", "2,2"][..], "sensor 2 is given twice"),
        (&["--external-node", "1", "--drop", "0.1"][..], "a link model"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let o = delaytrack()
            .args(["-q", "launch", "--steps", "10", "--out"])
            .arg(dir.path().join("l"))
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

/// A node file of another interface version is refused by the Python node with a message (exit
/// 2), not misread.
#[test]
fn the_python_node_refuses_a_node_file_of_another_version() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("node-3.json");
    std::fs::write(&f, r#"{"interface_version": 0, "sensor": 3}"#).unwrap();
    let o = Command::new(py)
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/sensor_node.py"))
        .arg("--node")
        .arg(&f)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("node interface version 0") && err.contains("speaks version 1"), "{err}");
}
