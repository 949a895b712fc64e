//! `delaytrack smoke`, the deployment's smoke test for CI, tested itself: on this build every
//! check passes and the verdict is exit 0; with a broken sensor-node program the launches fail,
//! the verdict says which checks failed, and the exit code is 1.

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::Command;

fn smoke(out: &Path, extra: &[&str]) -> (Option<i32>, serde_json::Value, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["smoke", "--json", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let v = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("not one JSON verdict ({e}): {stdout}"));
    (o.status.code(), v, String::from_utf8_lossy(&o.stderr).into_owned())
}

fn result<'a>(v: &'a serde_json::Value, name: &str) -> &'a str {
    v["checks"].as_array().unwrap().iter().find(|c| c["name"] == name).and_then(|c| c["result"].as_str()).unwrap()
}

#[test]
fn smoke_passes_on_this_build_and_fails_when_a_role_is_broken() {
    let dir = tempfile::tempdir().unwrap();
    let (code, v, err) = smoke(&dir.path().join("good"), &[]);
    assert_eq!(code, Some(0), "{v}\n{err}");
    assert_eq!(v["ok"], true);
    for c in ["lockstep", "realtime", "killed-role"] {
        assert_eq!(result(&v, c), "pass", "{c}: {v}");
    }
    assert!(["pass", "skip"].contains(&result(&v, "python-observer")), "{v}");

    // a sensor-node program that exits at once: every launch fails
    let bin = dir.path().join("bin");
    std::fs::create_dir(&bin).unwrap();
    std::os::unix::fs::symlink(env!("CARGO_BIN_EXE_supervisor"), bin.join("supervisor")).unwrap();
    std::os::unix::fs::symlink(env!("CARGO_BIN_EXE_link-emulator"), bin.join("link-emulator")).unwrap();
    let node = bin.join("sensor-node");
    std::fs::write(&node, "#!/bin/sh\necho 'broken on purpose' >&2\nexit 1\n").unwrap();
    std::fs::set_permissions(&node, std::fs::Permissions::from_mode(0o755)).unwrap();
    let (code, v, err) = smoke(&dir.path().join("broken"), &["--bin-dir", bin.to_str().unwrap()]);
    assert_eq!(code, Some(1), "{v}\n{err}");
    assert_eq!(v["ok"], false);
    assert_eq!(result(&v, "lockstep"), "fail", "{v}");
    assert_eq!(result(&v, "realtime"), "fail", "{v}");
    assert!(err.contains("smoke test failed: lockstep, realtime"), "{err}");
}
