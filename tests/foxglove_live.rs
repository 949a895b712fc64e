//! The live Foxglove view (`launch --foxglove ADDR`, feature `foxglove`): a WebSocket client of
//! the Foxglove protocol (scripts/foxglove_client.py, Python `websockets`) connects to a running
//! launch, subscribes to the scene and the MSE, and receives at least 100 messages of each with
//! increasing log times; the launch it watched still verifies byte-identical.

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

/// A real-time launch (2 ms a step, 2000 steps: 4 s) served on a free port; the client gets
/// 100 messages of `/scene` and of `/mse` while it runs, then the launch ends and verifies.
#[test]
fn a_websocket_client_sees_a_live_launch_and_the_launch_still_verifies() {
    let Some(python) = python_with_websockets() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let addr = format!("127.0.0.1:{}", free_port());
    let launch = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["launch", "--quiet", "--mode", "realtime", "--period-ms", "2", "--steps", "2000", "--foxglove", &addr])
        // the view is under test, not the machine's real-time margin (2 cores shared in CI)
        .args(["--max-late-ticks", "100%"])
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut launch = Reaped(launch);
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
    let start = Instant::now();
    let status = loop {
        if let Some(s) = launch.0.try_wait().unwrap() {
            break s;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "the launch did not end");
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    if let Some(mut e) = launch.0.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut stderr);
    }
    assert!(status.success(), "launch: {stderr}");
    assert!(stderr.contains(&format!("ws://{addr}")), "the launch did not say where it serves: {stderr}");
    let lj: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("launch.json")).unwrap()).unwrap();
    assert_eq!(lj["verification"]["identical"], true, "{lj}");
}
