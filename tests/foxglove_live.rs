//! The live Foxglove view (`launch --foxglove ADDR` and `watch --foxglove ADDR`, feature
//! `foxglove`): a WebSocket client of the Foxglove protocol (scripts/foxglove_client.py, Python
//! `websockets`) connects to a running launch, subscribes to the scene and the MSE, and receives
//! at least 100 messages of each with increasing log times; the launch it watched still
//! verifies byte-identical.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A child that is killed and reaped when the test ends, also on a failure.
struct Reaped(Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            // SAFETY: SIGTERM to the pid of a child this test started.
            unsafe { libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM) };
        }
        let _ = self.0.wait();
    }
}

/// `python3` with `websockets`, or None with the reason printed (a failure under
/// `DELAYTRACK_REQUIRE_PYTHON=1`).
fn python_with_websockets() -> Option<&'static str> {
    let ok = Command::new("python3").args(["-c", "import websockets"]).output().is_ok_and(|o| o.status.success());
    if ok {
        return Some("python3");
    }
    let why = "python3 with the `websockets` package (pip install websockets) is not available";
    if std::env::var("DELAYTRACK_REQUIRE_PYTHON").as_deref() == Ok("1") {
        panic!("DELAYTRACK_REQUIRE_PYTHON=1 but {why}");
    }
    eprintln!("skipped: the Foxglove WebSocket client: {why}");
    None
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A real-time launch of `steps` steps of 2 ms, its stdout and stderr piped, with `extra`
/// arguments.
fn realtime_launch(out: &Path, steps: u64, extra: &[&str]) -> Reaped {
    let launch = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["launch", "--quiet", "--mode", "realtime", "--period-ms", "2", "--steps", &steps.to_string()])
        // the view is under test, not the machine's real-time margin (2 cores shared in CI)
        .args(["--max-late-ticks", "100%"])
        .args(extra)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    Reaped(launch)
}

/// scripts/foxglove_client.py on `ws://addr`: it subscribes to `/scene` and `/mse` and must get
/// 100 messages of each, with increasing log times, the scene's schema advertised and a finite
/// MSE. Returns its report.
fn client_sees_scene_and_mse(python: &str, addr: &str) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/foxglove_client.py");
    let client = Command::new(python)
        .arg(&script)
        .args(["--url", &format!("ws://{addr}"), "--topics", "/scene,/mse", "--min", "100", "--timeout", "30"])
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&client.stdout).to_string();
    assert!(client.status.success(), "client: {report}\n{}", String::from_utf8_lossy(&client.stderr));
    let r: serde_json::Value = serde_json::from_str(report.trim()).unwrap();
    for topic in ["/scene", "/mse"] {
        assert!(r["received"][topic].as_u64().unwrap() >= 100, "{report}");
        assert_eq!(r["log_time_increasing"][topic], true, "{report}");
    }
    assert_eq!(r["advertised"]["/scene"]["schemaName"], "foxglove.SceneUpdate", "{report}");
    assert!(r["last_mse"]["mse"].as_f64().is_some_and(f64::is_finite), "{report}");
    r
}

/// Waits up to `limit` for `child` to end; its exit status and stderr.
fn finish(child: &mut Reaped, what: &str, limit: Duration) -> (std::process::ExitStatus, String) {
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.0.try_wait().unwrap() {
            break s;
        }
        assert!(start.elapsed() < limit, "{what} did not end within {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    if let Some(mut e) = child.0.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut stderr);
    }
    (status, stderr)
}

fn assert_verified(out: &Path) {
    let lj: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("launch.json")).unwrap()).unwrap();
    assert_eq!(lj["verification"]["identical"], true, "{lj}");
}

/// A real-time launch (2 ms a step, 2000 steps: 4 s) served on a free port; the client gets
/// 100 messages of `/scene` and of `/mse` while it runs, then the launch ends and verifies.
#[test]
fn a_websocket_client_sees_a_live_launch_and_the_launch_still_verifies() {
    let Some(python) = python_with_websockets() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let addr = format!("127.0.0.1:{}", free_port());
    let mut launch = realtime_launch(&out, 2000, &["--foxglove", &addr]);
    client_sees_scene_and_mse(python, &addr);
    let (status, stderr) = finish(&mut launch, "the launch", Duration::from_secs(60));
    assert!(status.success(), "launch: {stderr}");
    assert!(stderr.contains(&format!("ws://{addr}")), "the launch did not say where it serves: {stderr}");
    assert_verified(&out);
}

/// `watch --foxglove ADDR --out DIR` attached to a real-time launch already running (started
/// without a view; 4000 steps of 2 ms: 8 s): the client gets 100 messages of `/scene` and of
/// `/mse` from the watch, the watch ends by itself when the run ends (exit 0), and the launch it
/// watched verifies byte-identical.
#[test]
fn watch_foxglove_serves_a_running_launch_to_a_websocket_client() {
    let Some(python) = python_with_websockets() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let addr = format!("127.0.0.1:{}", free_port());
    let mut launch = realtime_launch(&out, 4000, &[]);
    // the watch waits for the launch's launch.json (up to 10 s)
    let watch = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["watch", "--foxglove", &addr, "--out"])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut watch = Reaped(watch);
    client_sees_scene_and_mse(python, &addr);
    let (launched, launch_err) = finish(&mut launch, "the launch", Duration::from_secs(60));
    let (watched, watch_err) = finish(&mut watch, "the watch", Duration::from_secs(30));
    assert!(launched.success(), "launch: {launch_err}");
    assert!(watched.success(), "watch: {watch_err}");
    assert!(watch_err.contains(&format!("ws://{addr}")), "the watch did not say where it serves: {watch_err}");
    assert_verified(&out);
}
