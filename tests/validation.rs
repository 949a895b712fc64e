//! Every kind of bad scenario input is refused before anything runs, with exit code 2 and a
//! message that names the field and what is wrong; never a panic.

use std::process::Command;

const BASE: &str = r#"
name = "small"
T = 0.1
steps = 20
trials = 1
seed = 1

[noise]
sigma_q = 0.1
sigma_r = 0.5
model = "tdoa"

[sensors]
kind = "explicit"
positions = [[1.0, 2.0, 0.5], [7.0, 1.0, 3.0], [9.0, 6.0, 1.0], [5.0, 9.0, 8.0]]

[topology]
kind = "explicit"
edges = [[0, 1], [1, 2], [2, 3], [3, 0]]

[weights]
kind = "metropolis"

[delays]
kind = "explicit"
taubar = 3
links = [{ from = 1, to = 0, tau = 2 }, { from = 0, to = 1, tau = 3 }]

[target]
kind = "explicit"
state = [5.0, 5.0, 5.0, 0.1, 0.0, -0.1]

[gains]
method = "tuned"
"#;

/// Runs `delaytrack analyze --scenario` on `text`; returns (exit code, stderr).
fn run(text: &str) -> (i32, String) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.toml");
    std::fs::write(&p, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["analyze", "--quiet", "--scan-max", "2", "--scenario"])
        .arg(&p)
        .current_dir(dir.path())
        .output()
        .unwrap();
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn replace(from: &str, to: &str) -> String {
    assert!(BASE.contains(from), "test bug: `{from}` not in BASE");
    BASE.replacen(from, to, 1)
}

#[track_caller]
fn refused(text: &str, needles: &[&str]) {
    let (code, err) = run(text);
    assert_eq!(code, 2, "exit code for input error, stderr: {err}");
    assert!(!err.contains("panicked"), "{err}");
    for n in needles {
        assert!(err.contains(n), "stderr should name `{n}`: {err}");
    }
}

#[test]
fn base_scenario_is_accepted() {
    let (code, err) = run(BASE);
    assert_eq!(code, 0, "{err}");
}

#[test]
fn unknown_field() {
    refused(&replace("seed = 1\n", "seed = 1\nsede = 2\n"), &["sede"]);
    refused(&replace("kind = \"metropolis\"", "kind = \"metropolis\"\nalpha = 3"), &["alpha"]);
}

#[test]
fn wrong_type() {
    refused(&replace("steps = 20", "steps = \"twenty\""), &["steps"]);
}

#[test]
fn too_few_sensors() {
    let t = replace(
        "positions = [[1.0, 2.0, 0.5], [7.0, 1.0, 3.0], [9.0, 6.0, 1.0], [5.0, 9.0, 8.0]]",
        "positions = [[1.0, 2.0, 0.5]]",
    );
    refused(&t, &["at least 2 sensors"]);
}

#[test]
fn edge_to_missing_sensor_and_self_loop_and_duplicate() {
    refused(&replace("[3, 0]]", "[3, 4]]"), &["edge [3, 4]", "does not exist"]);
    refused(&replace("[3, 0]]", "[3, 0], [2, 2]]"), &["self-loop"]);
    refused(&replace("[3, 0]]", "[3, 0], [1, 0]]"), &["more than once"]);
}

#[test]
fn disconnected_graph() {
    let t = replace("edges = [[0, 1], [1, 2], [2, 3], [3, 0]]", "edges = [[0, 1], [2, 3]]")
        .replace("links = [{ from = 1, to = 0, tau = 2 }, { from = 0, to = 1, tau = 3 }]", "links = []");
    refused(&t, &["disconnected", "[2, 3]"]);
}

fn weights(m: &str) -> String {
    replace("kind = \"metropolis\"", &format!("kind = \"explicit\"\nmatrix = {m}"))
}

#[test]
fn bad_weights() {
    let ok = "[[0.4, 0.3, 0.0, 0.3], [0.3, 0.4, 0.3, 0.0], [0.0, 0.3, 0.4, 0.3], [0.3, 0.0, 0.3, 0.4]]";
    assert_eq!(run(&weights(ok)).0, 0);
    refused(
        &weights("[[0.4, 0.3, 0.0, 0.3], [0.2, 0.5, 0.3, 0.0], [0.0, 0.3, 0.4, 0.3], [0.3, 0.0, 0.3, 0.4]]"),
        &["weights", "symmetric"],
    );
    refused(
        &weights("[[0.5, 0.3, 0.0, 0.3], [0.3, 0.4, 0.3, 0.0], [0.0, 0.3, 0.4, 0.3], [0.3, 0.0, 0.3, 0.4]]"),
        &["weights", "row 0", "sum to 1"],
    );
    refused(
        &weights("[[1.0, 0.3, -0.6, 0.3], [0.3, 0.4, 0.3, 0.0], [-0.6, 0.3, 1.0, 0.3], [0.3, 0.0, 0.3, 0.4]]"),
        &["weights", "negative"],
    );
    refused(
        &weights("[[0.2, 0.3, 0.2, 0.3], [0.3, 0.4, 0.3, 0.0], [0.2, 0.3, 0.2, 0.3], [0.3, 0.0, 0.3, 0.4]]"),
        &["weights", "non-edge"],
    );
    refused(&weights("[[0.4, 0.6], [0.6, 0.4]]"), &["weights", "4 x 4"]);
}

#[test]
fn bad_delays() {
    refused(&replace("tau = 3 }", "tau = 4 }"), &["delays", "0 -> 1", "above taubar = 3"]);
    refused(&replace("tau = 3 }", "tau = -1 }"), &["delays", "negative"]);
    refused(
        &replace("{ from = 1, to = 0, tau = 2 }", "{ from = 2, to = 0, tau = 2 }"),
        &["delays", "2 -> 0", "not a link"],
    );
}

#[test]
fn non_finite_numbers() {
    refused(&replace("state = [5.0, 5.0, 5.0", "state = [nan, 5.0, 5.0"), &["target.state", "finite"]);
    refused(&replace("[9.0, 6.0, 1.0]", "[inf, 6.0, 1.0]"), &["sensors.positions[2]", "finite"]);
    refused(&replace("sigma_r = 0.5", "sigma_r = nan"), &["noise.sigma_r"]);
}

#[test]
fn bad_period_and_noise() {
    refused(&replace("T = 0.1", "T = 0.0"), &["`T`", "> 0"]);
    refused(&replace("T = 0.1", "T = -1.0"), &["`T`"]);
    refused(&replace("sigma_q = 0.1", "sigma_q = -0.1"), &["noise.sigma_q", ">= 0"]);
}

#[test]
fn coincident_and_planar_sensors() {
    refused(&replace("[9.0, 6.0, 1.0]", "[7.0, 1.0, 3.0]"), &["sensors 1 and 2", "same position"]);
    let planar = replace(
        "positions = [[1.0, 2.0, 0.5], [7.0, 1.0, 3.0], [9.0, 6.0, 1.0], [5.0, 9.0, 8.0]]",
        "positions = [[1.0, 2.0, 0.0], [7.0, 1.0, 0.0], [9.0, 6.0, 0.0], [5.0, 9.0, 0.0]]",
    );
    refused(&planar, &["sensors", "plane", "not observable"]);
}

#[test]
fn gains_file_of_wrong_shape() {
    let dir = tempfile::tempdir().unwrap();
    let bad = r#"{"method": "lmi", "gains": [[[1,0,0,0,0,0],[0,1,0,0,0,0]]]}"#;
    std::fs::write(dir.path().join("g.json"), bad).unwrap();
    let text = replace("method = \"tuned\"", "method = \"file\"\npath = \"g.json\"");
    let p = dir.path().join("s.toml");
    std::fs::write(&p, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["analyze", "--quiet", "--scenario"])
        .arg(&p)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("g.json") && err.contains("N x 6 x 6") && err.contains("found 1 gains"), "{err}");
}

#[test]
fn bad_override_and_missing_file() {
    let out = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["analyze", "--quiet", "--delays", "constant:x"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--delays"));
    let out = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["analyze", "--scenario", "/nonexistent/s.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/s.toml"));
}

/// Every scenario shipped in ipc_config/ validates.
#[test]
fn shipped_scenarios_are_valid() {
    for entry in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config")).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "toml") && p.file_name().is_some_and(|n| n != "iceoryx2.toml") {
            let sc = delaytrack::scenario::Scenario::load(Some(&p), &Default::default());
            assert!(sc.is_ok(), "{}: {:?}", p.display(), sc.err());
        }
    }
}
