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
    run_with(&["analyze", "--quiet", "--scan-max", "2"], text)
}

/// Runs `delaytrack <args> --scenario s.toml` with `text` as `s.toml` in a fresh folder (also
/// the working directory); returns (exit code, stderr).
fn run_with(args: &[&str], text: &str) -> (i32, String) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.toml");
    std::fs::write(&p, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(args)
        .arg("--scenario")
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

/// Every scenario shipped in ipc_config/ validates, and so does the shipped deployment file
/// (`deployment.toml`, the two-host run of paper.toml's 6 sensors: every host's domain resolves).
#[test]
fn shipped_scenarios_are_valid() {
    let mut scenarios = 0;
    for entry in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config")).unwrap() {
        let p = entry.unwrap().path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        if !name.ends_with(".toml") || name == "iceoryx2.toml" {
            continue;
        }
        if name == "deployment.toml" {
            let f = delaytrack::deploy::domain::DeploymentFile::load(&p, 6);
            let f = f.unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!(f.hosts.len(), 2, "{}", p.display());
            for h in &f.hosts {
                assert!(f.domain(&h.name).is_ok(), "{}: host {}", p.display(), h.name);
            }
            continue;
        }
        let sc = delaytrack::run::scenario::Scenario::load(Some(&p), &Default::default());
        assert!(sc.is_ok(), "{}: {:?}", p.display(), sc.err());
        scenarios += 1;
    }
    assert!(scenarios >= 4, "only {scenarios} scenarios found in ipc_config/");
}

/// `BASE` with the body of section `[sec]` (up to the next blank line) replaced by `body`.
fn with_section(sec: &str, body: &str) -> String {
    let head = format!("[{sec}]\n");
    let start = BASE.find(&head).unwrap_or_else(|| panic!("test bug: no [{sec}] in BASE")) + head.len();
    let end = start + BASE[start..].find("\n\n").unwrap_or(BASE.len() - start);
    format!("{}{body}{}", &BASE[..start], &BASE[end..])
}

/// `BASE` without the section `[sec]`.
fn without_section(sec: &str) -> String {
    let head = format!("[{sec}]\n");
    let start = BASE.find(&head).unwrap_or_else(|| panic!("test bug: no [{sec}] in BASE"));
    let end = start + BASE[start..].find("\n\n").map(|e| e + 2).unwrap_or(BASE.len() - start);
    format!("{}{}", &BASE[..start], &BASE[end..])
}

/// `BASE` cut just before the first occurrence of `at` plus `keep` of its bytes.
fn truncated(at: &str, keep: usize) -> String {
    let i = BASE.find(at).unwrap_or_else(|| panic!("test bug: `{at}` not in BASE"));
    BASE[..i + keep].to_string()
}

const SIM: &[&str] = &["simulate", "--quiet", "--steps", "10", "--trials", "1", "--out", "out"];
const SIM_FILE_COUNTS: &[&str] = &["simulate", "--quiet", "--out", "out"];

/// One malformed scenario: the file, the command line, and a word the message must contain.
struct Case {
    name: &'static str,
    text: String,
    args: &'static [&'static str],
    needle: &'static str,
}

fn case(name: &'static str, text: String, needle: &'static str) -> Case {
    Case { name, text, args: SIM, needle }
}

fn cases() -> Vec<Case> {
    let w_ok = ["[0.4, 0.3, 0.0, 0.3]", "[0.3, 0.4, 0.3, 0.0]", "[0.0, 0.3, 0.4, 0.3]", "[0.3, 0.0, 0.3, 0.4]"];
    let weights =
        |rows: [&str; 4]| with_section("weights", &format!("kind = \"explicit\"\nmatrix = [{}]", rows.join(", ")));
    let w_with = |r: usize, row: &str| {
        let mut rows = w_ok;
        rows[r] = row;
        weights(rows)
    };
    let delays = |body: &str| with_section("delays", body);
    let links = |l: &str| delays(&format!("kind = \"explicit\"\ntaubar = 3\nlinks = [{l}]"));
    let sensors = |body: &str| with_section("sensors", body);
    let positions = |p: &str| sensors(&format!("kind = \"explicit\"\npositions = [{p}]"));
    let p4 = "[1.0, 2.0, 0.5], [7.0, 1.0, 3.0], [9.0, 6.0, 1.0]";
    let random_box = |count: &str, low: &str, high: &str| {
        sensors(&format!("kind = \"random-box\"\ncount = {count}\nlow = {low}\nhigh = {high}\nseed = 1"))
            .replace("kind = \"explicit\"\nedges = [[0, 1], [1, 2], [2, 3], [3, 0]]", "kind = \"cycle\"")
            .replace("links = [{ from = 1, to = 0, tau = 2 }, { from = 0, to = 1, tau = 3 }]", "links = []")
    };
    let edges = |e: &str| with_section("topology", &format!("kind = \"explicit\"\nedges = [{e}]"));
    let target_box = |low: &str, high: &str, vlow: &str, vhigh: &str| {
        with_section(
            "target",
            &format!(
                "kind = \"random-box\"\nlow = {low}\nhigh = {high}\nvelocity_low = {vlow}\nvelocity_high = {vhigh}\nseed = 4"
            ),
        )
    };
    let gains = |body: &str| with_section("gains", body);
    let deep = format!("{}T = {}1{}\n", BASE.replace("T = 0.1\n", ""), "[".repeat(5000), "]".repeat(5000));
    let many: Vec<String> = (0..5000).map(|i| format!("[{i}.0, {}.5, {}.25]", i % 7, i % 11)).collect();
    vec![
        // Empty, truncated and syntactically broken files.
        case("empty file", String::new(), "missing field `T`"),
        case("comments only", "# nothing here\n".into(), "missing field `T`"),
        case("truncated inside an array", truncated("positions = [[1.0, 2.0, 0.5], [7.0", 34), "positions"),
        case("truncated inside a key", truncated("taubar = 3", 4), "taub"),
        case("truncated before [gains]", truncated("[gains]", 0), "missing field `gains`"),
        case("unclosed table header", replace("[noise]", "[noise"), "[noise"),
        case("value missing", replace("sigma_q = 0.1", "sigma_q ="), "sigma_q"),
        case("duplicate key", replace("steps = 20", "steps = 20\nsteps = 30"), "steps"),
        case("duplicate table", replace("[target]", "[noise]\nsigma_q = 1.0\n\n[target]"), "noise"),
        case("integer too large for TOML", replace("seed = 1\n", "seed = 99999999999999999999\n"), "seed"),
        case("nesting 5000 deep", deep, "recursion"),
        // Unknown fields and missing sections.
        case("unknown top-level field", replace("seed = 1\n", "seed = 1\nsede = 2\n"), "sede"),
        case("unknown table", format!("{BASE}\n[extra]\nx = 1\n"), "extra"),
        case(
            "unknown field in [sensors]",
            replace("kind = \"explicit\"\npositions", "radius = 2.0\nkind = \"explicit\"\npositions"),
            "radius",
        ),
        case(
            "unknown field in a delay link",
            replace("{ from = 1, to = 0, tau = 2 }", "{ from = 1, to = 0, tau = 2, jitter = 1 }"),
            "jitter",
        ),
        case("missing [noise]", without_section("noise"), "missing field `noise`"),
        case("missing noise.sigma_r", replace("sigma_r = 0.5\n", ""), "sigma_r"),
        case("unknown topology kind", edges("").replace("kind = \"explicit\"\nedges = []", "kind = \"star\""), "star"),
        case("unknown noise model", replace("model = \"tdoa\"", "model = \"gaussian\""), "gaussian"),
        case("unknown gain method", gains("method = \"magic\""), "magic"),
        // Wrong types.
        case("steps is a string", replace("steps = 20", "steps = \"twenty\""), "steps"),
        case("steps is a float", replace("steps = 20", "steps = 1.5"), "steps"),
        case("sigma_q is a boolean", replace("sigma_q = 0.1", "sigma_q = true"), "sigma_q"),
        case("positions is a string", positions("").replace("positions = []", "positions = \"here\""), "positions"),
        case("a position of 2 coordinates", positions(&format!("{p4}, [5.0, 9.0]")), "positions"),
        case("a delay of 2.5 steps", replace("tau = 2 }", "tau = 2.5 }"), "tau"),
        case("negative sensor count", random_box("-4", "[0.0, 0.0, 0.0]", "[10.0, 10.0, 10.0]"), "count"),
        case(
            "target.state of 5 entries",
            replace("state = [5.0, 5.0, 5.0, 0.1, 0.0, -0.1]", "state = [5.0, 5.0, 5.0, 0.1, 0.0]"),
            "state",
        ),
        // Period, noise, counts.
        case("T = 0", replace("T = 0.1", "T = 0.0"), "`T`"),
        case("T = nan", replace("T = 0.1", "T = nan"), "`T`"),
        case("T = 1e300", replace("T = 0.1", "T = 1e300"), "`T`"),
        case("sigma_q < 0", replace("sigma_q = 0.1", "sigma_q = -0.1"), "noise.sigma_q"),
        case("sigma_r = inf", replace("sigma_r = 0.5", "sigma_r = inf"), "noise.sigma_r"),
        case("sigma_q = 1e300", replace("sigma_q = 0.1", "sigma_q = 1e300"), "noise.sigma_q"),
        Case { name: "steps = 0", text: replace("steps = 20", "steps = 0"), args: SIM_FILE_COUNTS, needle: "`steps`" },
        Case {
            name: "steps = 10^18",
            text: replace("steps = 20", "steps = 1000000000000000000"),
            args: SIM_FILE_COUNTS,
            needle: "`steps`",
        },
        Case {
            name: "--steps 10^18",
            text: BASE.into(),
            args: &["simulate", "--quiet", "--steps", "1000000000000000000", "--out", "out"],
            needle: "--steps 1000000000000000000: must be at most",
        },
        Case { name: "steps < 0", text: replace("steps = 20", "steps = -5"), args: SIM_FILE_COUNTS, needle: "steps" },
        Case {
            name: "trials = 0",
            text: replace("trials = 1", "trials = 0"),
            args: SIM_FILE_COUNTS,
            needle: "`trials`",
        },
        Case {
            name: "trials = 10^12",
            text: replace("trials = 1", "trials = 1000000000000"),
            args: SIM_FILE_COUNTS,
            needle: "`trials`",
        },
        // Sensors.
        case("one sensor", positions("[1.0, 2.0, 0.5]"), "sensors"),
        case(
            "sensor count 10^12",
            random_box("1000000000000", "[0.0, 0.0, 0.0]", "[10.0, 10.0, 10.0]"),
            "sensors.count",
        ),
        case("5000 explicit sensors", positions(&many.join(", ")), "sensors.positions"),
        case("random-box low > high", random_box("6", "[0.0, 20.0, 0.0]", "[10.0, 10.0, 10.0]"), "sensors.high"),
        case(
            "random-box of infinite width",
            random_box("6", "[-1e308, 0.0, 0.0]", "[1e308, 10.0, 10.0]"),
            "sensors.low",
        ),
        case("a position is nan", positions(&format!("{p4}, [nan, 9.0, 8.0]")), "sensors.positions[3]"),
        case("a position is 1e300", positions(&format!("{p4}, [1e300, 9.0, 8.0]")), "sensors.positions[3]"),
        case("coincident sensors", positions(&format!("{p4}, [9.0, 6.0, 1.0]")), "sensors"),
        case(
            "planar sensors",
            positions("[1.0, 2.0, 0.0], [7.0, 1.0, 0.0], [9.0, 6.0, 0.0], [5.0, 9.0, 0.0]"),
            "sensors",
        ),
        // Topology.
        case("edge to a missing sensor", edges("[0, 1], [1, 2], [2, 3], [3, 4]"), "topology.edges"),
        case("self edge", edges("[0, 1], [1, 2], [2, 3], [3, 0], [2, 2]"), "topology.edges"),
        case("duplicate edge", edges("[0, 1], [1, 2], [2, 3], [3, 0], [1, 0]"), "topology.edges"),
        case(
            "disconnected graph",
            edges("[0, 1], [2, 3]").replace("{ from = 1, to = 0, tau = 2 }, { from = 0, to = 1, tau = 3 }", ""),
            "topology.edges",
        ),
        case("ring-lattice k = 0", with_section("topology", "kind = \"ring-lattice\"\nk = 0"), "topology.k"),
        case(
            "ring-lattice k = 10^12",
            with_section("topology", "kind = \"ring-lattice\"\nk = 1000000000000"),
            "topology.k",
        ),
        case(
            "random-geometric radius < 0",
            with_section("topology", "kind = \"random-geometric\"\nradius = -1.0"),
            "topology.radius",
        ),
        case(
            "random-geometric radius too small",
            with_section("topology", "kind = \"random-geometric\"\nradius = 0.5"),
            "topology.radius",
        ),
        // Weights.
        case("weights not symmetric", w_with(1, "[0.2, 0.5, 0.3, 0.0]"), "weights.matrix"),
        case("weights not doubly stochastic", w_with(0, "[0.5, 0.3, 0.0, 0.3]"), "weights.matrix"),
        case(
            "negative weight",
            weights(["[1.0, 0.3, -0.6, 0.3]", w_ok[1], "[-0.6, 0.3, 1.0, 0.3]", w_ok[3]]),
            "weights.matrix",
        ),
        case(
            "weight on a non-edge",
            weights(["[0.2, 0.3, 0.2, 0.3]", w_ok[1], "[0.2, 0.3, 0.2, 0.3]", w_ok[3]]),
            "weights.matrix",
        ),
        case("weights not square", w_with(1, "[0.3, 0.4, 0.3]"), "weights.matrix"),
        case(
            "weights 2 x 2 for 4 sensors",
            with_section("weights", "kind = \"explicit\"\nmatrix = [[0.4, 0.6], [0.6, 0.4]]"),
            "weights.matrix",
        ),
        case("weight is nan", w_with(1, "[0.3, nan, 0.3, 0.0]"), "weights.matrix"),
        // Delays.
        case("delay above taubar", replace("tau = 3 }", "tau = 4 }"), "delays.links"),
        case("negative delay", replace("tau = 3 }", "tau = -1 }"), "delays.links"),
        case("delay on a non-link", links("{ from = 2, to = 0, tau = 2 }"), "delays.links"),
        case("delay link to a missing sensor", links("{ from = 9, to = 0, tau = 2 }"), "delays.links"),
        case(
            "delay link listed twice",
            links("{ from = 1, to = 0, tau = 2 }, { from = 1, to = 0, tau = 1 }"),
            "delays.links",
        ),
        case(
            "delay of 10^9 steps",
            delays("kind = \"explicit\"\ntaubar = 1000000000\nlinks = [{ from = 1, to = 0, tau = 1000000000 }]"),
            "delays.taubar",
        ),
        case(
            "explicit delays with matrix and links",
            delays("kind = \"explicit\"\ntaubar = 3\nlinks = []\nmatrix = []"),
            "delays",
        ),
        case("explicit delays with neither", delays("kind = \"explicit\"\ntaubar = 3"), "delays"),
        case(
            "delay matrix not square",
            delays("kind = \"explicit\"\ntaubar = 3\nmatrix = [[0, 1, 0, 1], [1, 0, 1], [0, 1, 0, 1], [1, 0, 1, 0]]"),
            "delays.matrix",
        ),
        case("constant delay 10^9", delays("kind = \"constant\"\nvalue = 1000000000"), "delays.value"),
        case("constant delay < 0", delays("kind = \"constant\"\nvalue = -2"), "delays.value"),
        case("constant delay above its taubar", delays("kind = \"constant\"\nvalue = 5\ntaubar = 3"), "delays.value"),
        case(
            "uniform-random taubar 10^12",
            delays("kind = \"uniform-random\"\ntaubar = 1000000000000\nseed = 3"),
            "delays.taubar",
        ),
        case(
            "distance steps_per_unit = nan",
            delays("kind = \"distance\"\ntaubar = 3\nsteps_per_unit = nan"),
            "delays.steps_per_unit",
        ),
        case(
            "distance delays above taubar",
            delays("kind = \"distance\"\ntaubar = 2\nsteps_per_unit = 10.0"),
            "delays.steps_per_unit",
        ),
        // Target, estimate, gains.
        case("target.state has nan", replace("state = [5.0, 5.0, 5.0", "state = [nan, 5.0, 5.0"), "target.state"),
        case(
            "target box low > high",
            target_box("[0.0, 0.0, 9.0]", "[10.0, 10.0, 1.0]", "[0.0, 0.0, 0.0]", "[0.0, 0.0, 0.0]"),
            "target.high",
        ),
        case(
            "target velocity_high < velocity_low",
            target_box("[0.0, 0.0, 0.0]", "[10.0, 10.0, 10.0]", "[0.5, 0.0, 0.0]", "[-0.5, 0.0, 0.0]"),
            "target.velocity_high",
        ),
        case(
            "target box of infinite width",
            target_box("[-1e308, 0.0, 0.0]", "[1e308, 10.0, 10.0]", "[0.0, 0.0, 0.0]", "[0.0, 0.0, 0.0]"),
            "target.low",
        ),
        case(
            "xhat_0 = inf",
            format!("{BASE}\n[estimate]\nxhat_0 = [inf, 0.0, 0.0, 0.0, 0.0, 0.0]\n"),
            "estimate.xhat_0",
        ),
        case("gains file without a path", gains("method = \"file\""), "gains.path"),
        case("gains file that does not exist", gains("method = \"file\"\npath = \"no-such-gains.json\""), "gains.path"),
        case("gains.alpha < 0", gains("method = \"tuned\"\nalpha = -0.5"), "gains.alpha"),
        case("gains.alpha = nan", gains("method = \"tuned\"\nalpha = nan"), "gains.alpha"),
        // Link models.
        case("links.variation unknown", format!("{BASE}\n[links]\nvariation = \"wobbly\"\n"), "links.variation"),
        case("links.processing unknown", format!("{BASE}\n[links]\nprocessing = \"later\"\n"), "links.processing"),
        case("links.drop = 1", format!("{BASE}\n[links]\ndrop = 1.0\n"), "links.drop"),
        case("links.drop < 0", format!("{BASE}\n[links]\ndrop = -0.25\n"), "links.drop"),
        case("links.drop = nan", format!("{BASE}\n[links]\ndrop = nan\n"), "links.drop"),
        case("links.drop_model unknown", format!("{BASE}\n[links]\ndrop_model = \"gilbert\"\n"), "links.drop_model"),
        case("links.tau_min < 0", format!("{BASE}\n[links]\ntau_min = -1\n"), "links.tau_min"),
        case("links.p_to_bad = 0", format!("{BASE}\n[links]\np_to_bad = 0.0\n"), "links.p_to_bad"),
        case("links.p_to_good > 1", format!("{BASE}\n[links]\np_to_good = 1.5\n"), "links.p_to_good"),
        case("links.burst < 1", format!("{BASE}\n[links]\nburst = 0.5\n"), "links.burst"),
        case(
            "links: bursts too short for the drop rate",
            format!("{BASE}\n[links]\ndrop = 0.9\ndrop_model = \"bursty\"\nburst = 2.0\n"),
            "links.burst",
        ),
        case("links: unknown field", format!("{BASE}\n[links]\njitter = 2\n"), "jitter"),
        case("links.drop a string", format!("{BASE}\n[links]\ndrop = \"high\"\n"), "drop"),
        Case {
            name: "--variation unknown",
            text: BASE.to_string(),
            args: &["simulate", "--quiet", "--steps", "10", "--variation", "wobbly", "--out", "out"],
            needle: "--variation",
        },
        Case {
            name: "--processing unknown",
            text: BASE.to_string(),
            args: &["simulate", "--quiet", "--steps", "10", "--processing", "later", "--out", "out"],
            needle: "--processing",
        },
        Case {
            name: "--drop 0.5x",
            text: BASE.to_string(),
            args: &["simulate", "--quiet", "--steps", "10", "--drop", "0.5x", "--out", "out"],
            needle: "--drop",
        },
        Case {
            name: "--drop 1.5",
            text: BASE.to_string(),
            args: &["simulate", "--quiet", "--steps", "10", "--drop", "1.5", "--out", "out"],
            needle: "--drop",
        },
    ]
}

/// The table of malformed scenarios: each one makes `simulate` exit with 2 and a message that
/// names the field (or, for syntax errors, quotes the offending line), never a panic. The base
/// file itself runs, so each row fails for its own change.
#[test]
fn malformed_scenarios_exit_2_naming_the_field() {
    let (code, err) = run_with(SIM, BASE);
    assert_eq!(code, 0, "the base scenario must simulate: {err}");
    let cases = cases();
    assert!(cases.len() >= 30);
    let mut failures = Vec::new();
    for c in &cases {
        let (code, err) = run_with(c.args, &c.text);
        if code != 2 || !err.contains(c.needle) || err.contains("panicked") {
            failures.push(format!("{}: exit {code}, expected 2 with `{}`; stderr: {err}", c.name, c.needle));
        }
    }
    assert!(failures.is_empty(), "{} of {} cases failed:\n{}", failures.len(), cases.len(), failures.join("\n"));
}

/// A scenario file that is not UTF-8 is refused as unreadable, naming the file.
#[test]
fn non_utf8_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("latin1.toml");
    std::fs::write(&p, b"name = \"caf\xe9\"\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["simulate", "--quiet", "--steps", "10", "--trials", "1", "--out"])
        .arg(dir.path().join("out"))
        .arg("--scenario")
        .arg(&p)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("latin1.toml") && err.contains("UTF-8"), "{err}");
}

// ---------------------------------------------------------------------------------------------
// Property test: the loader on mutated and random TOML never panics, and what it accepts keeps
// the scenario's invariants (and runs through `simulate` when that is cheap).

mod loader_property {
    use std::cell::Cell;

    use delaytrack::commands::{simulate, Ui};
    use delaytrack::math::network::validate_weights;
    use delaytrack::run::scenario::{
        GainMethod, Overrides, Scenario, Source, MAX_ABS, MAX_SENSORS, MAX_STEPS, MAX_TAUBAR, MAX_TRIALS, PAPER_TOML,
    };
    use proptest::prelude::*;
    use proptest::sample::{select, Index};
    use proptest::test_runner::{Config, RngSeed, TestRunner};

    const RING20: &str = include_str!("../ipc_config/ring20.toml");

    fn bases() -> [&'static str; 3] {
        [PAPER_TOML, super::BASE, RING20]
    }

    const EXTREMES: &[&str] = &[
        "0",
        "-1",
        "1",
        "2",
        "0.0",
        "-0.0",
        "1e-300",
        "1e300",
        "-1e300",
        "nan",
        "inf",
        "-inf",
        "4096",
        "4097",
        "10000",
        "10001",
        "100000000",
        "100000001",
        "1000000000000",
        "9223372036854775807",
        "-9223372036854775808",
        "1000000000000000000",
    ];

    /// In-range replacements, so that a fair share of the mutants still load.
    const MILD: &[&str] = &["3", "4", "5", "7", "8", "12", "0.25", "0.5", "2.5", "7.75", "-0.25"];

    const KEYS: &[&str] = &[
        "T",
        "steps",
        "trials",
        "seed",
        "name",
        "sigma_q",
        "sigma_r",
        "model",
        "kind",
        "count",
        "low",
        "high",
        "positions",
        "k",
        "radius",
        "edges",
        "matrix",
        "taubar",
        "links",
        "value",
        "steps_per_unit",
        "state",
        "velocity_low",
        "velocity_high",
        "xhat_0",
        "method",
        "path",
        "alpha",
    ];

    const WORDS: &[&str] = &[
        "explicit",
        "random-box",
        "cycle",
        "ring-lattice",
        "random-geometric",
        "complete",
        "metropolis",
        "constant",
        "uniform-random",
        "distance",
        "tdoa",
        "range",
        "lmi",
        "tuned",
        "file",
        "optimal",
        "robust-optimal",
        "paper-gains.json",
        "",
    ];

    const SECTIONS: &[&str] = &["noise", "sensors", "topology", "weights", "delays", "target", "estimate", "gains"];

    /// A TOML value: numbers (extremes included), strings, arrays, arrays of arrays, link tables.
    fn value() -> impl Strategy<Value = String> {
        let scalar = prop_oneof![
            select(EXTREMES).prop_map(str::to_string),
            (-20i64..20).prop_map(|v| v.to_string()),
            (-20.0f64..20.0).prop_map(|v| format!("{v:?}")),
            select(WORDS).prop_map(|w| format!("\"{w}\"")),
            any::<bool>().prop_map(|b| b.to_string()),
        ];
        let scalar = scalar.boxed();
        let array = prop::collection::vec(scalar.clone(), 0..8).prop_map(|v| format!("[{}]", v.join(", ")));
        let nested = prop::collection::vec(prop::collection::vec(scalar.clone(), 0..7), 0..7).prop_map(|v| {
            format!("[{}]", v.iter().map(|r| format!("[{}]", r.join(", "))).collect::<Vec<_>>().join(", "))
        });
        let links = prop::collection::vec((0usize..8, 0usize..8, -2i64..30), 0..6).prop_map(|v| {
            let t: Vec<String> =
                v.iter().map(|(f, t, tau)| format!("{{ from = {f}, to = {t}, tau = {tau} }}")).collect();
            format!("[{}]", t.join(", "))
        });
        prop_oneof![4 => scalar, 2 => array, 2 => nested, 1 => links]
    }

    fn key_values() -> impl Strategy<Value = String> {
        prop::collection::vec((select(KEYS), value()), 0..6)
            .prop_map(|kv| kv.iter().map(|(k, v)| format!("{k} = {v}\n")).collect())
    }

    /// Random TOML built from the scenario's own keys, sections and kinds.
    fn random_toml() -> impl Strategy<Value = String> {
        (key_values(), prop::collection::vec((select(SECTIONS), key_values()), 0..9)).prop_map(|(top, secs)| {
            let mut s = top;
            for (name, body) in secs {
                s.push_str(&format!("\n[{name}]\n{body}"));
            }
            s
        })
    }

    /// A shipped scenario with one section's body replaced by random key-value lines.
    fn section_replaced() -> impl Strategy<Value = String> {
        (0..3usize, select(SECTIONS), key_values(), any::<bool>()).prop_map(|(b, sec, body, keep_kind)| {
            let base = bases()[b];
            let head = format!("[{sec}]\n");
            let Some(start) = base.find(&head).map(|i| i + head.len()) else {
                return format!("{base}\n{head}{body}");
            };
            let end = start + base[start..].find("\n\n").unwrap_or(base.len() - start);
            let kind: String = if keep_kind {
                base[start..end].lines().filter(|l| l.starts_with("kind")).collect()
            } else {
                String::new()
            };
            format!("{}{kind}\n{body}{}", &base[..start], &base[end..])
        })
    }

    #[derive(Debug, Clone)]
    enum Mutation {
        Delete(Index),
        Duplicate(Index),
        Swap(Index, Index),
        Replace(Index, String),
        Insert(Index, String),
        Flip(Index, char),
        Number(Index, &'static str),
        Truncate(Index),
    }

    fn line() -> impl Strategy<Value = String> {
        prop_oneof![
            (select(KEYS), value()).prop_map(|(k, v)| format!("{k} = {v}")),
            select(SECTIONS).prop_map(|s| format!("[{s}]")),
            prop::collection::vec(any::<char>(), 0..30).prop_map(|v| v.into_iter().collect()),
        ]
    }

    fn mutation() -> impl Strategy<Value = Mutation> {
        let c = prop_oneof![
            select(&['[', ']', '=', '"', '\n', '#', '.', ',', '-', '9', 'e', ' ', '{', '\0'][..]),
            any::<char>()
        ];
        prop_oneof![
            1 => any::<Index>().prop_map(Mutation::Delete),
            1 => any::<Index>().prop_map(Mutation::Duplicate),
            1 => (any::<Index>(), any::<Index>()).prop_map(|(a, b)| Mutation::Swap(a, b)),
            1 => (any::<Index>(), line()).prop_map(|(i, l)| Mutation::Replace(i, l)),
            1 => (any::<Index>(), line()).prop_map(|(i, l)| Mutation::Insert(i, l)),
            1 => (any::<Index>(), c).prop_map(|(i, c)| Mutation::Flip(i, c)),
            4 => (any::<Index>(), select(EXTREMES)).prop_map(|(i, v)| Mutation::Number(i, v)),
            4 => (any::<Index>(), select(MILD)).prop_map(|(i, v)| Mutation::Number(i, v)),
            1 => any::<Index>().prop_map(Mutation::Truncate),
        ]
    }

    /// Byte ranges of the number literals of `s` (a digit run, with sign, point and exponent).
    fn numbers(s: &str) -> Vec<(usize, usize)> {
        let b = s.as_bytes();
        let mut out = Vec::new();
        let mut i = 0;
        while i < b.len() {
            let starts = b[i].is_ascii_digit() && (i == 0 || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_'));
            if starts {
                let s0 = if i > 0 && b[i - 1] == b'-' { i - 1 } else { i };
                let mut j = i;
                while j < b.len()
                    && (b[j].is_ascii_digit()
                        || b"._eE".contains(&b[j])
                        || (b"+-".contains(&b[j]) && b"eE".contains(&b[j - 1])))
                {
                    j += 1;
                }
                out.push((s0, j));
                i = j;
            } else {
                i += 1;
            }
        }
        out
    }

    fn apply(text: &str, m: &Mutation) -> String {
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        if lines.is_empty() {
            lines.push(String::new());
        }
        match m {
            Mutation::Delete(i) => {
                lines.remove(i.index(lines.len()));
            }
            Mutation::Duplicate(i) => {
                let k = i.index(lines.len());
                lines.insert(k, lines[k].clone());
            }
            Mutation::Swap(a, b) => {
                let (a, b) = (a.index(lines.len()), b.index(lines.len()));
                lines.swap(a, b);
            }
            Mutation::Replace(i, l) => {
                let k = i.index(lines.len());
                lines[k] = l.clone();
            }
            Mutation::Insert(i, l) => {
                let k = i.index(lines.len() + 1);
                lines.insert(k, l.clone());
            }
            Mutation::Flip(i, c) => {
                let chars: Vec<char> = text.chars().collect();
                if chars.is_empty() {
                    return c.to_string();
                }
                let k = i.index(chars.len());
                return chars.iter().enumerate().map(|(j, &x)| if j == k { *c } else { x }).collect();
            }
            Mutation::Number(i, v) => {
                let nums = numbers(text);
                if nums.is_empty() {
                    return text.to_string();
                }
                let (a, b) = nums[i.index(nums.len())];
                return format!("{}{v}{}", &text[..a], &text[b..]);
            }
            Mutation::Truncate(i) => {
                let chars: Vec<char> = text.chars().collect();
                return chars[..i.index(chars.len() + 1)].iter().collect();
            }
        }
        lines.join("\n") + "\n"
    }

    fn mutated() -> impl Strategy<Value = String> {
        (0..3usize, prop::collection::vec(mutation(), 1..5))
            .prop_map(|(b, ms)| ms.iter().fold(bases()[b].to_string(), |t, m| apply(&t, m)))
    }

    /// The invariants `Scenario::resolve` promises, checked here from the public fields.
    fn check_invariants(sc: &Scenario) -> Result<(), String> {
        let n = sc.n();
        let ensure = |ok: bool, what: &str| if ok { Ok(()) } else { Err(what.to_string()) };
        ensure((2..=MAX_SENSORS).contains(&n) && sc.system.positions.len() == n, "sensor count")?;
        ensure(sc.system.positions.iter().flatten().all(|v| v.is_finite() && v.abs() <= MAX_ABS), "positions bounded")?;
        ensure(sc.system.model.T.is_finite() && sc.system.model.T > 0.0 && sc.system.model.T <= MAX_ABS, "T")?;
        ensure(
            [sc.system.model.sigma_q, sc.system.sigma_r].iter().all(|v| v.is_finite() && *v >= 0.0 && *v <= MAX_ABS),
            "sigmas",
        )?;
        ensure((1..=MAX_STEPS).contains(&sc.steps) && (1..=MAX_TRIALS).contains(&sc.trials), "steps/trials")?;
        ensure(
            sc.system.x_0.iter().chain(sc.system.xhat_0.iter()).all(|v| v.is_finite() && v.abs() <= MAX_ABS),
            "x_0, xhat_0",
        )?;
        // Connected, symmetric, loop-free neighbour sets (a BFS of our own).
        let mut seen = vec![false; n];
        let mut stack = vec![0];
        seen[0] = true;
        while let Some(v) = stack.pop() {
            for &u in sc.system.graph.neighbors(v) {
                ensure(u != v && u < n && sc.system.graph.neighbors(u).contains(&v), "neighbour sets")?;
                if !seen[u] {
                    seen[u] = true;
                    stack.push(u);
                }
            }
        }
        ensure(seen.iter().all(|&s| s), "connected")?;
        // W: doubly stochastic, symmetric, on the links (recomputed here, then the library's check).
        ensure(sc.system.W.nrows() == n && sc.system.W.ncols() == n, "W shape")?;
        for i in 0..n {
            let row: f64 = sc.system.W.row(i).iter().sum();
            let col: f64 = sc.system.W.column(i).iter().sum();
            ensure((row - 1.0).abs() < 1e-8 && (col - 1.0).abs() < 1e-8, "W doubly stochastic")?;
            for j in 0..n {
                let w = sc.system.W[(i, j)];
                ensure(w.is_finite() && w >= 0.0 && (w - sc.system.W[(j, i)]).abs() < 1e-9, "W entries")?;
                ensure(i == j || w == 0.0 || sc.system.graph.has_edge(i, j), "W off the links")?;
                let tau = sc.system.delays.tau(i, j);
                ensure(tau <= sc.system.delays.taubar() && (tau == 0 || sc.system.graph.has_edge(i, j)), "delays")?;
            }
        }
        validate_weights(&sc.system.graph, &sc.system.W).map_err(|e| e.to_string())?;
        ensure(sc.system.delays.taubar() <= MAX_TAUBAR, "taubar bounded")?;
        // The sensors span 3-D (TDOA observability precondition): smallest singular value of the
        // position differences well above zero.
        let d = nalgebra::DMatrix::from_fn(n - 1, 3, |r, a| sc.system.positions[r + 1][a] - sc.system.positions[0][a]);
        let sv = d.svd(false, false).singular_values;
        ensure(sv.len() == 3 && sv.min() > 0.0, "sensors not coplanar")?;
        ensure(
            sc.system.H.len() == n && (0..n).all(|i| sc.system.H[i].nrows() == sc.system.graph.degree(i)),
            "H shapes",
        )?;
        Ok(())
    }

    fn cases() -> u32 {
        std::env::var("LOADER_PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(3000)
    }

    /// Loads `text`; a panic fails the test. Accepted scenarios must keep the invariants, and the
    /// cheap ones (at most 8 sensors, delays at most 30, file or tuned gains) must run through
    /// `simulate --steps 5 --trials 1` in-process to Ok or Err.
    fn property(text: &str, sim_budget: &Cell<usize>, tuned_budget: &Cell<usize>) -> Result<(), TestCaseError> {
        let loaded = Scenario::from_toml_str(text, Source::BuiltIn, &Overrides::default());
        let sc = match loaded {
            Err(e) => {
                prop_assert!(!e.to_string().is_empty());
                return Ok(());
            }
            Ok(sc) => sc,
        };
        if let Err(what) = check_invariants(&sc) {
            return Err(TestCaseError::fail(format!("accepted scenario breaks `{what}`:\n{text}")));
        }
        let method = sc.gains.method;
        let cheap = sc.n() <= 8 && sc.system.delays.max_delay() <= 30;
        let tuned_ok = method == GainMethod::Tuned && tuned_budget.get() > 0;
        if cheap && sim_budget.get() > 0 && (method == GainMethod::File || tuned_ok) {
            if method == GainMethod::Tuned {
                tuned_budget.set(tuned_budget.get() - 1);
            }
            let ov = Overrides { steps: Some(5), trials: Some(1), ..Default::default() };
            let sc =
                Scenario::from_toml_str(text, Source::BuiltIn, &ov).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let dir = tempfile::tempdir().unwrap();
            let _ = simulate(&sc, dir.path(), Ui { quiet: true });
            sim_budget.set(sim_budget.get() - 1);
        }
        Ok(())
    }

    /// Mutations of the shipped scenarios (paper.toml, ring20.toml, the test base): lines
    /// deleted, duplicated, swapped, replaced or inserted, characters flipped, numbers set to
    /// extremes, truncation; plus random TOML and random section bodies. Fixed seed, so CI is
    /// reproducible (`LOADER_PROPTEST_CASES` and `LOADER_PROPTEST_SEED` for a longer hunt).
    #[test]
    fn loader_never_panics_on_mutated_or_random_toml() {
        let config = Config {
            cases: cases(),
            failure_persistence: None,
            rng_seed: RngSeed::Fixed(
                std::env::var("LOADER_PROPTEST_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(0x5ce7_a410),
            ),
            ..Config::default()
        };
        let mut runner = TestRunner::new(config);
        // Each simulate costs a dense eigenvalue solve (order up to 6 x 8 x 31): a dozen runs.
        const SIMULATE_RUNS: usize = 12;
        let sim_budget = Cell::new(SIMULATE_RUNS);
        let tuned_budget = Cell::new(3);
        let accepted = Cell::new(0);
        let strategy = prop_oneof![6 => mutated(), 2 => section_replaced(), 1 => random_toml()];
        runner
            .run(&strategy, |text| {
                if Scenario::from_toml_str(&text, Source::BuiltIn, &Overrides::default()).is_ok() {
                    accepted.set(accepted.get() + 1);
                }
                property(&text, &sim_budget, &tuned_budget)
            })
            .unwrap();
        // The generator must reach past the parser: a fair share of the cases load, and some of
        // them run through simulate.
        let n = cases() as usize;
        let simulated = SIMULATE_RUNS - sim_budget.get();
        assert!(accepted.get() * 10 >= n, "only {} of {n} generated scenarios loaded", accepted.get());
        assert!(simulated >= 5, "only {simulated} cases ran through simulate");
        eprintln!("{n} cases: {} loaded, {simulated} simulated", accepted.get());
    }
}
