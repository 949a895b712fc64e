//! End-to-end checks of the in-process commands on the default (paper) scenario.

use std::path::Path;
use std::process::Command;

fn delaytrack(args: &[&str], dir: &Path) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_delaytrack")).args(args).current_dir(dir).output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// `simulate` on the default scenario writes every documented file with the documented
/// headers and keys; the MSE is bounded and the run is stable; `filter` on the recorded
/// measurements reproduces the estimates byte for byte.
#[test]
fn simulate_writes_documented_files_and_replay_reproduces_them() {
    let dir = tempfile::tempdir().unwrap();
    let (code, stdout, err) = delaytrack(&["simulate", "--steps", "400", "--trials", "2", "--out", "sim"], dir.path());
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("steady-state MSE"), "{stdout}");
    let sim = dir.path().join("sim");
    let sc = json(&sim.join("scenario.json"));
    let mut keys: Vec<&str> = sc.as_object().unwrap().keys().map(|s| s.as_str()).collect();
    keys.sort();
    let mut want = vec![
        "T",
        "sigma_q",
        "sigma_r",
        "noise_model",
        "positions",
        "edges",
        "weights",
        "delays",
        "taubar",
        "xhat_0",
        "gains",
        "steps",
        "trials",
        "seed",
    ];
    want.sort();
    assert_eq!(keys, want);
    assert_eq!(sc["gains"].as_array().unwrap().len(), 6);
    assert_eq!(sc["gains"][0].as_array().unwrap().len(), 6);
    assert_eq!(sc["delays"][0].as_array().unwrap().len(), 6);
    for (f, header, rows) in [
        ("truth.csv", "trial,step,px,py,pz,vx,vy,vz", 2 * 401),
        ("estimates.csv", "trial,step,sensor,px,py,pz,vx,vy,vz", 2 * 401 * 6),
        ("measurements.csv", "trial,step,sensor,neighbor,value", 2 * 400 * 12),
        ("mse.csv", "step,mse", 401),
    ] {
        let text = std::fs::read_to_string(sim.join(f)).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(header), "{f}");
        assert_eq!(lines.count(), rows, "{f}");
    }
    let s = json(&sim.join("summary.json"));
    let mse = s["steady_state_mse"].as_f64().unwrap();
    assert!(mse.is_finite() && mse > 0.0 && mse < 1.0, "steady-state MSE {mse}");
    assert_eq!(s["stable"], true);
    assert!(s["rho_augmented"].as_f64().unwrap() < 1.0);
    for k in ["final_mse", "elapsed_s"] {
        assert!(s[k].as_f64().is_some(), "{k}");
    }
    // mse.csv is the mean over trials, sensors and states of estimates vs truth
    let truth = std::fs::read_to_string(sim.join("truth.csv")).unwrap();
    let est = std::fs::read_to_string(sim.join("estimates.csv")).unwrap();
    let parse = |l: &str| l.split(',').map(|v| v.parse::<f64>().unwrap()).collect::<Vec<f64>>();
    let truth: Vec<Vec<f64>> = truth.lines().skip(1).map(parse).collect();
    let est: Vec<Vec<f64>> = est.lines().skip(1).map(parse).collect();
    let k = 300usize;
    let mut acc = 0.0;
    for t in 0..2 {
        let x = &truth[t * 401 + k][2..];
        for i in 0..6 {
            let e = &est[(t * 401 + k) * 6 + i][3..];
            acc += x.iter().zip(e).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
        }
    }
    let mse_csv = std::fs::read_to_string(sim.join("mse.csv")).unwrap();
    let row: Vec<f64> = parse(mse_csv.lines().nth(k + 1).unwrap());
    assert!((row[1] - acc / (2.0 * 6.0 * 6.0)).abs() <= 1e-12 * row[1], "{} vs {}", row[1], acc / 72.0);

    let (code, _, err) = delaytrack(
        &["filter", "--steps", "400", "--measurements", "sim/measurements.csv", "--out", "replay"],
        dir.path(),
    );
    assert_eq!(code, 0, "{err}");
    let replayed = std::fs::read(dir.path().join("replay/estimates.csv")).unwrap();
    assert!(replayed == std::fs::read(sim.join("estimates.csv")).unwrap(), "replay differs from simulate");
}

/// A corrupted measurements file is refused with exit code 2 and the line named.
#[test]
fn replay_refuses_bad_measurements() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("m.csv"), "trial,step,sensor,neighbor,value\n0,1,0,1,0.5\n0,1,0,3,0.5\n").unwrap();
    let (code, _, err) = delaytrack(&["filter", "--measurements", "m.csv", "--out", "r"], dir.path());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("m.csv:3") && err.contains("not a neighbour"), "{err}");
    std::fs::write(dir.path().join("m.csv"), "trial,step,sensor,neighbor,value\n0,1,0,1,0.5\n").unwrap();
    let (code, _, err) = delaytrack(&["filter", "--measurements", "m.csv", "--out", "r"], dir.path());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("missing measurement"), "{err}");
}

/// `analyze --json` has the documented keys; with the paper's LMI gains the default delays are
/// stable and the all-links-at-taubar case is reported with the radius found (here above 1),
/// with the disagreement with Theorem 1 said plainly.
#[test]
fn analyze_json_reports_both_verdicts() {
    let dir = tempfile::tempdir().unwrap();
    let (code, stdout, err) = delaytrack(&["analyze", "--json", "--quiet", "--scan-max", "30"], dir.path());
    assert_eq!(code, 0, "{err}");
    let r: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    for k in [
        "observable",
        "rho_delay_free",
        "rho_augmented",
        "rho_augmented_worst",
        "theorem1",
        "max_uniform_delay",
        "verdict",
    ] {
        assert!(r.get(k).is_some(), "missing key {k}");
    }
    assert_eq!(r["theorem1"].as_array().unwrap().len(), 21);
    // the information limit of the default delays: above the delay-free centralised KF floor
    // (9.33e-4 by its Riccati equation) and below the consensus filter's own MSE
    let limit = r["info_limit_mse"].as_f64().expect("info_limit_mse");
    assert!(limit > 9.4e-4 && limit < 5e-2, "info_limit_mse {limit}");
    // the gains' predicted MSE (factored impulse response) lies above that bound
    let pred = r["predicted_mse"].as_f64().expect("predicted_mse");
    assert!(pred > limit && pred < 1.0, "predicted_mse {pred} vs limit {limit}");
    assert!((r["predicted_mse_ratio_to_info_limit"].as_f64().unwrap() - pred / limit).abs() < 1e-9 * pred / limit);
    assert!(r["theorem1"][20]["tau"] == 20 && r["theorem1"][20]["lhs"].as_f64().is_some());
    let rho = r["rho_augmented"].as_f64().unwrap();
    let worst = r["rho_augmented_worst"].as_f64().unwrap();
    assert!(rho < 1.0, "actual delays: {rho}");
    let verdict = r["verdict"].as_str().unwrap();
    assert!(verdict.starts_with("STABLE"), "{verdict}");
    assert!(verdict.contains(&format!("{worst:.6}")), "{verdict}");
    if worst >= 1.0 {
        assert!(verdict.contains("NOT stable with every link at taubar"), "{verdict}");
        assert!(r["theorem1_holds"] == true && verdict.contains("DISAGREEMENT"), "{verdict}");
    }
}

/// `--version` and every subcommand's `--help` work.
#[test]
fn help_and_version() {
    let dir = tempfile::tempdir().unwrap();
    let (code, out, _) = delaytrack(&["--version"], dir.path());
    assert_eq!(code, 0);
    assert!(out.starts_with("delaytrack "));
    for sub in ["simulate", "analyze", "design", "filter", "plot", "paper"] {
        let (code, out, err) = delaytrack(&[sub, "--help"], dir.path());
        assert_eq!(code, 0, "{sub}: {err}");
        assert!(out.contains("Usage"), "{sub}");
    }
}

/// `--fault` and `--fdi`: bad values exit with 2 naming the field; a run with a fault and FDI
/// writes `fdi.csv`, `fdi_mse.csv` and the documented `fdi` keys of `summary.json`.
#[test]
fn fault_and_fdi_options() {
    let dir = tempfile::tempdir().unwrap();
    for (args, field) in [
        (vec!["--fault", "bias:9:400:2.5"], "faults[0].sensor"),
        (vec!["--fault", "drift:2:400:2.5"], "--fault"),
        (vec!["--fdi", "maybe"], "--fdi"),
        (vec!["--fault", "bias:2:400:300:1"], "faults[0].end"),
    ] {
        let mut a = vec!["simulate", "--steps", "50", "--trials", "1", "--out", "bad"];
        a.extend(args);
        let (code, _, err) = delaytrack(&a, dir.path());
        assert_eq!(code, 2, "{a:?}: {err}");
        assert!(err.contains(field), "{a:?}: {err}");
    }
    let a = ["simulate", "--steps", "600", "--trials", "2", "--fault", "bias:2:400:2.5", "--fdi", "on", "--out", "f"];
    let (code, stdout, err) = delaytrack(&a, dir.path());
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("detected in"), "{stdout}");
    let f = dir.path().join("f");
    let csv = std::fs::read_to_string(f.join("fdi.csv")).unwrap();
    assert_eq!(csv.lines().next(), Some("trial,step,sensor,statistic,threshold,flagged"));
    assert_eq!(csv.lines().count(), 1 + 2 * 600 * 6);
    let mse = std::fs::read_to_string(f.join("fdi_mse.csv")).unwrap();
    assert_eq!(mse.lines().next(), Some("step,with_fdi,without_fdi,fault_free,fault_free_fdi"));
    let s = json(&f.join("summary.json"))["fdi"].clone();
    for k in ["threshold", "false_alarms_per_1000", "mse_with_fdi", "mse_without_fdi", "mse_fault_free"] {
        assert!(!s[k].is_null(), "{k}: {s}");
    }
    let fault = &s["faults"][0];
    assert_eq!(fault["sensor"], 2);
    assert_eq!(fault["detection_step"].as_array().unwrap().len(), 2);
}

/// `bench --json` prints one JSON line per case with `case`, `ratio_to_floor` and the figures
/// with units in their names; the ipc-floor peer (a second process of the same program) is
/// reaped and the floor's shared memory removed; the timer floor counts the ticks it asked for.
/// No timing is asserted (figures go in BENCHMARKS.md).
#[test]
fn bench_cases_print_one_json_line_each_and_leave_no_shared_memory() {
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "bench",
        "--json",
        "--case",
        "ipc-floor,timer-floor,simulate",
        "--ipc-rounds",
        "200",
        "--rt-seconds",
        "0.2",
        "--periods-ms",
        "1",
        "--reps",
        "1",
        "--steps",
        "200",
    ];
    let (code, stdout, err) = delaytrack(&args, dir.path());
    assert_eq!(code, 0, "{err}");
    let lines: Vec<serde_json::Value> = stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let cases: Vec<&str> = lines.iter().map(|v| v["case"].as_str().unwrap()).collect();
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).min(2);
    assert_eq!(cases.iter().filter(|c| **c == "ipc-floor").count(), 3 * cpus, "{stdout}");
    assert_eq!(cases.iter().filter(|c| **c == "timer-floor").count(), 1, "{stdout}");
    assert_eq!(cases.iter().filter(|c| **c == "simulate").count(), 1, "{stdout}");
    for v in &lines {
        assert!(v.get("ratio_to_floor").is_some(), "{v}");
    }
    for v in lines.iter().filter(|v| v["case"] == "ipc-floor") {
        assert_eq!(v["rounds"], 200);
        let (p50, p99) = (v["p50_us"].as_f64().unwrap(), v["p99_us"].as_f64().unwrap());
        assert!(p50 > 0.0 && p50 <= p99, "{v}");
        // both sides' CPU over the measured rounds was read (the peer's from its last pong)
        let cpu = &v["cpu_us_per_round_trip"];
        for side in ["pinger", "peer"] {
            let c = cpu[side].as_f64().unwrap();
            assert!(c.is_finite() && c > 0.0, "{side}: {v}");
        }
        assert!(v["cpu_us_per_wakeup"].as_f64().unwrap() > 0.0, "{v}");
    }
    let t = lines.iter().find(|v| v["case"] == "timer-floor").unwrap();
    // 0.2 s at 1 ms: 200 periods, read in at most 200 wake-ups (fewer when a loaded machine
    // lets expirations pile up, which count as late ticks)
    let ticks = t["ticks"].as_u64().unwrap();
    assert!((1..=200).contains(&ticks), "{t}");
    assert!(t["ticks_late"].as_u64().unwrap() <= ticks, "{t}");
    let s = lines.iter().find(|v| v["case"] == "simulate").unwrap();
    assert!(s["sensor_steps_per_second"].as_f64().unwrap() > 0.0);
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with("dtb"))
        .collect();
    assert!(left.is_empty(), "ipc-floor left {left:?} in /dev/shm");
}

/// Monte Carlo trials run in parallel (rayon) and still write the bytes of a sequential run:
/// `simulate` with one worker thread (trials one after the other) and with four (trials of a
/// chunk at once, finishing in any order) writes identical files, FDI included.
#[test]
fn parallel_trials_write_the_same_bytes_as_sequential() {
    let dir = tempfile::tempdir().unwrap();
    let run = |threads: &str, out: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
            .args([
                "simulate",
                "--trials",
                "7",
                "--steps",
                "300",
                "--fdi",
                "on",
                "--fault",
                "bias:2:100:2.5",
                "--out",
                out,
            ])
            .env("RAYON_NUM_THREADS", threads)
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run("1", "seq");
    run("4", "par");
    for f in ["truth.csv", "estimates.csv", "measurements.csv", "mse.csv", "fdi.csv", "scenario.json"] {
        let a = std::fs::read(dir.path().join("seq").join(f)).unwrap();
        let b = std::fs::read(dir.path().join("par").join(f)).unwrap();
        assert!(!a.is_empty(), "{f} is empty");
        assert!(a == b, "{f} differs between one and four threads");
    }
}

/// `compare` (and so `paper`, which runs it) runs its trials in parallel and still gives the
/// figures of a sequential run: one worker thread against four, every method's MSE series
/// (`compare_mse.csv`), the link-model sweep (`links.csv`) and every trial-derived figure of
/// compare.json. (The spectral radii in compare.json and links.json come from faer, whose own
/// kernels split work over rayon's threads: they may differ in the last bits with the thread
/// count, trials or not, so they are left out.)
#[test]
fn compare_parallel_trials_write_the_same_bytes_as_sequential() {
    let dir = tempfile::tempdir().unwrap();
    let run = |threads: &str, out: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
            .args(["compare", "--quiet", "--trials", "5", "--steps", "150", "--out", out])
            .env("RAYON_NUM_THREADS", threads)
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run("1", "seq");
    run("4", "par");
    for f in ["compare_mse.csv", "links.csv"] {
        let a = std::fs::read(dir.path().join("seq").join(f)).unwrap();
        let b = std::fs::read(dir.path().join("par").join(f)).unwrap();
        assert!(!a.is_empty(), "{f} is empty");
        assert!(a == b, "{f} differs between one and four threads");
    }
    let mse = |d: &str| -> Vec<serde_json::Value> {
        let v = json(&dir.path().join(d).join("compare.json"));
        v["methods"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| {
                let keys = ["method", "steady_state_mse", "steady_state_mse_ci95", "ratio_to_centralized_kf"];
                keys.iter().map(|k| m[*k].clone()).collect()
            })
            .collect()
    };
    let (a, b) = (mse("seq"), mse("par"));
    assert!(a.len() >= 5, "compare.json lists the methods");
    assert_eq!(a, b, "compare.json's trial figures differ between one and four threads");
}

/// Without the `zenoh` feature, `bench --deployment --hosts 2` is a clear input error (exit 2,
/// naming the feature) before any case runs, never a panic; `--hosts` needs `--deployment`, and
/// fewer than 2 hosts is refused by the parser.
#[cfg(not(feature = "zenoh"))]
#[test]
fn bench_hosts_without_zenoh_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let (code, _, err) = delaytrack(&["bench", "--deployment", "--hosts", "2"], dir.path());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--hosts: this build has no Zenoh transport (build with --features zenoh)"), "{err}");
    let (code, _, err) = delaytrack(&["bench", "--hosts", "2"], dir.path());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--deployment"), "{err}");
    let (code, _, err) = delaytrack(&["bench", "--deployment", "--hosts", "1"], dir.path());
    assert_eq!(code, 2, "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// Without a terminal (stderr captured), a long command writes a progress line at every
/// interval (`DELAYTRACK_PROGRESS_INTERVAL_MS`): a run that lasts at least three intervals
/// writes at least two, each naming the command, what it is doing and the time elapsed;
/// with `--quiet` it writes none.
#[test]
fn without_a_terminal_a_long_command_writes_progress_lines_and_quiet_hides_them() {
    let dir = tempfile::tempdir().unwrap();
    let interval_ms = 40u64;
    let run = |quiet: bool| {
        let mut args = vec!["simulate", "--trials", "4", "--steps", "600", "--out", "o"];
        if quiet {
            args.push("--quiet");
        }
        let t = std::time::Instant::now();
        let o = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
            .args(&args)
            .env("DELAYTRACK_PROGRESS_INTERVAL_MS", interval_ms.to_string())
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        (t.elapsed(), err)
    };
    let (took, err) = run(false);
    assert!(took.as_millis() as u64 >= 3 * interval_ms, "the run took {took:?}, not long enough to show the interval");
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("delaytrack simulate: ")).collect();
    assert!(lines.len() >= 2, "progress lines in {err}");
    assert!(lines.iter().all(|l| l.ends_with(" s elapsed")), "{lines:?}");
    let (_, quiet) = run(true);
    assert!(!quiet.contains("delaytrack simulate: "), "--quiet: {quiet}");
}

/// The `--help` of a subcommand.
fn help(cmd: &str) -> String {
    let (code, out, err) = delaytrack(&[cmd, "--help"], Path::new("."));
    assert_eq!(code, 0, "{cmd} --help: {err}");
    out
}

/// Whether a `--help` text lists the option `flag` (an option line starting with it).
fn lists(help: &str, flag: &str) -> bool {
    help.lines().any(|l| {
        let l = l.trim_start();
        l.starts_with(&format!("{flag} ")) || l == flag || l.starts_with(&format!("-q, {flag}"))
    })
}

/// The scenario flags are only on the commands that use them: `--trials` on the Monte Carlo
/// commands, `--gains FILE` (one flag) on every command that runs gains and not on `design`,
/// `--quiet` only where there are progress bars; a flag a command does not take is refused.
#[test]
fn scenario_flags_are_only_on_the_commands_that_use_them() {
    let monte_carlo = ["simulate", "paper", "compare", "links"];
    let runs_gains = ["simulate", "analyze", "paper", "compare", "links", "filter", "bench", "launch"];
    let progress = ["simulate", "analyze", "design", "paper", "compare", "links", "filter", "bench", "launch"];
    let all = [
        "simulate", "analyze", "design", "paper", "compare", "links", "filter", "bench", "launch", "watch", "clean",
        "plot", "smoke",
    ];
    for cmd in all {
        let h = help(cmd);
        assert_eq!(lists(&h, "--trials"), monte_carlo.contains(&cmd), "{cmd}: --trials\n{h}");
        assert_eq!(lists(&h, "--gains"), runs_gains.contains(&cmd), "{cmd}: --gains\n{h}");
        assert_eq!(lists(&h, "--gain"), runs_gains.contains(&cmd), "{cmd}: --gain\n{h}");
        assert_eq!(lists(&h, "--allow-unstable"), runs_gains.contains(&cmd), "{cmd}: --allow-unstable\n{h}");
        assert_eq!(lists(&h, "--quiet"), progress.contains(&cmd), "{cmd}: --quiet\n{h}");
    }
    let dir = tempfile::tempdir().unwrap();
    for args in
        [&["analyze", "--trials", "3"][..], &["design", "--method", "tuned", "--trials", "3"], &["watch", "--quiet"]]
    {
        let (code, _, err) = delaytrack(args, dir.path());
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains("unexpected argument"), "{args:?}: {err}");
    }
    // before the command name too: refused where there is no progress bar
    for cmd in ["watch", "clean"] {
        let (code, _, err) = delaytrack(&["--quiet", cmd], dir.path());
        assert_eq!(code, 2, "{cmd}: {err}");
        assert!(err.contains("--quiet: this command shows no progress bars"), "{cmd}: {err}");
    }
}

/// `design` takes its method with `--method` only: `--gain` (the method other commands run) is
/// refused with a message pointing at `--method`, before anything is designed.
#[test]
fn design_refuses_gain_and_points_at_method() {
    let dir = tempfile::tempdir().unwrap();
    let (code, _, err) = delaytrack(&["design", "--gain", "tuned", "--method", "tuned", "--out", "g.json"], dir.path());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--gain") && err.contains("design takes the method it designs with --method"), "{err}");
    assert!(!dir.path().join("g.json").exists());
}

/// `launch --trials N` is refused (a launch runs trial 0) with the way to run another trial.
#[test]
fn launch_refuses_trials_and_says_how_to_pick_a_run() {
    let dir = tempfile::tempdir().unwrap();
    let (code, _, err) = delaytrack(&["launch", "--trials", "3", "--out", "l"], dir.path());
    assert_eq!(code, 2, "{err}");
    for want in ["--trials", "a launch runs one trial", "--seed S", "simulate --trials N"] {
        assert!(err.contains(want), "{want}: {err}");
    }
    assert!(!dir.path().join("l").exists(), "nothing was launched");
}

/// An error that comes from a flag names the flag with its value, bad input exits 2, and a
/// refused run leaves no `--out` folder behind.
#[test]
fn flag_errors_name_the_flag_and_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("afile"), "x").unwrap();
    std::fs::write(dir.path().join("broken.toml"), "steps = \"abc\"\n").unwrap();
    let cases: [(&[&str], &str); 8] = [
        (&["simulate", "--steps", "5", "--out", "afile"], "--out afile: exists and is not a directory"),
        (&["simulate", "--steps", "0", "--out", "o"], "--steps 0: must be at least 1"),
        (&["simulate", "--steps", "5", "--trials", "0", "--out", "o"], "--trials 0: must be at least 1"),
        (&["analyze", "--steps", "0"], "--steps 0: must be at least 1"),
        (&["filter", "--measurements", "nosuch.csv", "--out", "o"], "--measurements nosuch.csv: No such file"),
        (&["simulate", "--steps", "5", "--gains", "nosuch.json", "--out", "o"], "--gains nosuch.json: No such file"),
        (&["launch", "--steps", "5", "--gains", "nosuch.json", "--out", "o"], "--gains nosuch.json: No such file"),
        (&["launch", "--scenario", "broken.toml", "--out", "o"], "invalid type: string \"abc\", expected u64"),
    ];
    for (args, want) in cases {
        let (code, _, err) = delaytrack(args, dir.path());
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: want {want:?}, got {err}");
        assert!(!dir.path().join("o").exists(), "{args:?} left an --out folder behind");
    }
}

/// A relative gains path in a scenario file that cannot be read is reported with the path it
/// resolved to and that it is relative to the scenario's folder.
#[test]
fn a_relative_path_in_a_scenario_is_reported_as_resolved_against_its_folder() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/paper.toml")).unwrap();
    let text: String = text
        .lines()
        .map(|l| if l.starts_with("path = ") { "path = \"gone/g.json\"".to_string() } else { l.to_string() })
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::create_dir(dir.path().join("sc")).unwrap();
    std::fs::write(dir.path().join("sc/p.toml"), text).unwrap();
    let (code, _, err) = delaytrack(&["simulate", "--scenario", "sc/p.toml", "--steps", "5", "--out", "o"], dir.path());
    assert_eq!(code, 2, "{err}");
    for want in
        ["gains.path", "sc/gone/g.json", "No such file", "\"gone/g.json\" is relative to the scenario's folder sc"]
    {
        assert!(err.contains(want), "{want}: {err}");
    }
}

/// The steady part of `analyze --json`'s augmented spectral radius for `delays`.
fn rho_augmented(delays: &str, dir: &Path) -> f64 {
    let (code, out, err) = delaytrack(&["analyze", "--json", "--scan-max", "1", "--delays", delays], dir);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    v["rho_augmented"].as_f64().unwrap_or_else(|| panic!("no rho_augmented in {out}"))
}

/// `--gains FILE` runs that file: the paper's gains file given with `--gains` gives the bytes
/// of the built-in scenario (which runs the same file); the file is refused when its closed loop
/// is unstable for the delays (as `analyze` computes the radius) unless `--allow-unstable`, and
/// when it was designed for other sensor positions, naming the first that differs.
#[test]
fn gains_file_flag_runs_the_file_and_refuses_unstable_or_foreign_gains() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let gains = concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/paper-gains.json");
    let run = |extra: &[&str], out: &str| {
        let args: Vec<&str> = [&["simulate", "--steps", "30", "--trials", "1"][..], extra, &["--out", out]].concat();
        delaytrack(&args, d)
    };
    let (code, stdout, err) = run(&[], "builtin");
    assert_eq!(code, 0, "{err}");
    // stable at the scenario's delays (the radius simulate reports), unstable at a uniform 40
    // (analyze's radius)
    assert!(stdout.lines().any(|l| l.starts_with("rho augmented") && l.contains("(stable")), "{stdout}");
    let (code, _, err) = run(&["--gains", gains], "flag");
    assert_eq!(code, 0, "{err}");
    for f in ["estimates.csv", "scenario.json"] {
        assert_eq!(
            std::fs::read(d.join("builtin").join(f)).unwrap(),
            std::fs::read(d.join("flag").join(f)).unwrap(),
            "{f}"
        );
    }
    let unstable = "constant:40";
    let rho = rho_augmented(unstable, d);
    assert!(rho >= 1.0, "rho {rho}");
    let (code, _, err) = run(&["--gains", gains, "--delays", unstable], "unstable");
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("unstable") && err.contains("--allow-unstable") && err.contains("--gains"), "{err}");
    let (code, _, err) = run(&["--gains", gains, "--delays", unstable, "--allow-unstable"], "allowed");
    assert_eq!(code, 0, "{err}");
    // other sensor positions: sensor 3 moved by 1 m
    let mut g = json(Path::new(gains));
    g["positions"][3][1] = serde_json::json!(g["positions"][3][1].as_f64().unwrap() + 1.0);
    std::fs::write(d.join("moved.json"), g.to_string()).unwrap();
    let (code, _, err) = run(&["--gains", "moved.json"], "moved");
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("designed for other sensor positions: sensor 3"), "{err}");
}

/// A tmpfs mounted on a folder, unmounted when dropped (also when the test fails).
struct Tmpfs(std::path::PathBuf);

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// A 200 KiB tmpfs on `dir`, or `None` (with the reason printed) where mounting is not permitted.
fn small_tmpfs(dir: &Path) -> Option<Tmpfs> {
    std::fs::create_dir_all(dir).unwrap();
    match Command::new("mount").args(["-t", "tmpfs", "-o", "size=200k", "tmpfs"]).arg(dir).output() {
        Ok(o) if o.status.success() => Some(Tmpfs(dir.to_path_buf())),
        Ok(o) => {
            println!("skipped: mount -t tmpfs is not permitted here: {}", String::from_utf8_lossy(&o.stderr).trim());
            None
        }
        Err(e) => {
            println!("skipped: cannot run mount: {e}");
            None
        }
    }
}

/// A full output disk (a 200 KiB tmpfs as `--out`): `simulate` and `launch` fail with a
/// non-zero exit naming the file and "No space left on device", without a panic; the launch
/// names its supervisor and removes its shared memory.
#[test]
fn a_full_output_disk_is_named_with_the_file_and_no_panic() {
    for cmd in [&["simulate", "--trials", "1"][..], &["launch"]] {
        let dir = tempfile::tempdir().unwrap();
        let Some(_mounted) = small_tmpfs(&dir.path().join("full")) else { return };
        let args: Vec<&str> = [cmd, &["--steps", "2000", "--out", "full/o"]].concat();
        let (code, _, err) = delaytrack(&args, dir.path());
        assert!(code != 0 && code != 101, "{cmd:?}: exit {code}: {err}");
        assert!(err.contains("No space left on device"), "{cmd:?}: {err}");
        let named = err.split("No space left on device").next().unwrap_or_default();
        assert!(named.contains("full/o/"), "{cmd:?}: the file is named: {err}");
        assert!(!err.contains("panicked"), "{cmd:?}: {err}");
        if cmd[0] == "launch" {
            // the supervisor's last words reach the launcher although its log is on the full disk
            assert!(err.contains("supervisor (pid") && err.contains("its log is incomplete"), "{err}");
            assert!(err.contains("shared memory removed"), "{err}");
        }
    }
}

/// A second user (`nobody`, through setpriv) with the built-in settings launches under a root
/// path of its own; given the root user's owner-only root path it is told what is wrong and what
/// to do; `watch` of the root user's run says that the run belongs to another user.
#[test]
fn a_second_user_gets_its_own_iceoryx2_root_and_is_told_about_another_users() {
    // SAFETY: geteuid cannot fail.
    if unsafe { libc::geteuid() } != 0 || Command::new("setpriv").arg("--version").output().is_err() {
        println!("skipped: needs root and setpriv to act as a second user");
        return;
    }
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o777)).unwrap();
    let as_nobody = |args: &[&str]| {
        let o = Command::new("setpriv")
            .args(["--reuid=65534", "--regid=65534", "--clear-groups", env!("CARGO_BIN_EXE_delaytrack")])
            .args(args)
            .current_dir(dir.path())
            .output()
            .unwrap();
        (
            o.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let (code, out, err) = as_nobody(&["launch", "--steps", "20", "--out", "n1"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("identical, byte for byte"), "{out}");
    // the root user's root path, owner-only
    let root = Path::new("/tmp/iceoryx2");
    std::fs::create_dir_all(root).unwrap();
    std::fs::set_permissions(root, std::fs::Permissions::from_mode(0o700)).unwrap();
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/iceoryx2.toml");
    let (code, _, err) = as_nobody(&["launch", "--steps", "20", "--iox-config", cfg, "--out", "n2"]);
    assert_eq!(code, 2, "{err}");
    for want in
        ["/tmp/iceoryx2", "belongs to root", "cannot create files in it", "--iox-config", "/tmp/iceoryx2-65534/"]
    {
        assert!(err.contains(want), "{want}: {err}");
    }
    // a run of the root user, watched by the second user
    let mut run = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        // late ticks do not matter here (a loaded machine has them): the run must only go on
        .args(["launch", "--mode", "realtime", "--period-ms", "5", "--steps", "800", "--max-late-ticks", "100%"])
        .args(["--no-verify", "--out", "r1"])
        .current_dir(dir.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let lj = dir.path().join("r1/launch.json");
    let t0 = std::time::Instant::now();
    while !std::fs::read_to_string(&lj).is_ok_and(|t| t.contains("\"running\"")) && t0.elapsed().as_secs() < 20 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let (code, _, err) = as_nobody(&["watch", "--out", "r1", "--plain", "--limit", "1"]);
    let status = run.wait().unwrap();
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("belongs to another user (uid 0"), "{err}");
    assert!(!err.contains("is it running"), "{err}");
    assert!(status.success(), "the watched run");
}

/// Gains run past their certificate (`--allow-unstable`, the paper's LMI gains file at a uniform
/// delay of 40 steps, augmented radius above 1 by `analyze`) drive the estimates to infinity:
/// the run fails with exit 1 naming the sensor, the step, the gains (their method, from the
/// file) and their radius, not a bare "non-finite estimate".
#[test]
fn a_diverging_filter_names_its_gain_and_radius() {
    let dir = tempfile::tempdir().unwrap();
    let gains = concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/paper-gains.json");
    let args = [
        "simulate",
        "--steps",
        "100000",
        "--trials",
        "1",
        "--gains",
        gains,
        "--delays",
        "constant:40",
        "--allow-unstable",
        "--out",
        "o",
    ];
    let (code, _, err) = delaytrack(&args, dir.path());
    assert_eq!(code, 1, "{err}");
    for want in ["non-finite", "estimate at step", "the filter diverged with the lmi gains, K_", "not stable"] {
        assert!(err.contains(want), "{want}: {err}");
    }
}

/// `compare --peer-rounds 0` (and a non-number) is bad input: exit code 2, the flag and the
/// reason named, before any design or trial runs, and no output folder left behind.
#[test]
fn compare_refuses_zero_peer_rounds() {
    let dir = tempfile::tempdir().unwrap();
    for (value, reason) in [("0", "at least 1 consensus round a step, got 0"), ("two", "`two` is not a whole number")] {
        let (code, _, err) = delaytrack(&["compare", "--peer-rounds", value, "--out", "c"], dir.path());
        assert_eq!(code, 2, "{value}: {err}");
        assert!(err.contains("--peer-rounds") && err.contains(reason), "{value}: {err}");
        assert!(!err.contains("panicked"), "{value}: {err}");
        assert!(!dir.path().join("c").exists(), "{value}: an output folder was left behind");
    }
}

/// `compare` on ring20 (the `range` noise model) exits 0 instead of failing on the delay-aware
/// design, and every method it cannot run there gets its row saying why: `flooding` (no
/// information limit), `consensus_optimal`, `consensus_optimal_weights` and
/// `consensus_matrix_weights` (the design predicts the MSE, which needs `tdoa` noise) and the
/// three peers (linear-TDOA filters) carry `skipped` and a `skipped: ...` note in compare.json
/// with `null` figures (no made-up number), and a `skipped:` line in the printed table; the
/// methods that ran have finite figures and no `skipped` key, and compare_mse.csv has a column
/// for each method that ran and none for a skipped one.
#[test]
fn compare_skipped_methods_get_their_note_rows() {
    let dir = tempfile::tempdir().unwrap();
    let ring20 = Path::new(env!("CARGO_MANIFEST_DIR")).join("ipc_config/ring20.toml");
    let args = ["compare", "--scenario", ring20.to_str().unwrap(), "--gain", "local", "--steps", "30", "--trials", "1"];
    let (code, stdout, err) = delaytrack(&[&args[..], &["--out", "c"]].concat(), dir.path());
    assert_eq!(code, 0, "{err}");
    let rows = json(&dir.path().join("c/compare.json"))["methods"].as_array().unwrap().clone();
    let skipped = [
        "flooding",
        "consensus_optimal",
        "consensus_optimal_weights",
        "consensus_matrix_weights",
        "kcf",
        "icf",
        "hcmci",
    ];
    let ran = [
        "centralized_kf",
        "consensus_local",
        "consensus_local_naive",
        "local_kf",
        "nonlinear_ekf",
        "nonlinear_consensus",
    ];
    let row = |name: &str| rows.iter().find(|r| r["method"] == name).unwrap_or_else(|| panic!("no row {name}")).clone();
    for name in skipped {
        let r = row(name);
        let why = r["skipped"].as_str().unwrap_or_else(|| panic!("{name}: no reason"));
        assert!(!why.is_empty() && r["note"] == format!("skipped: {why}"), "{name}: {r}");
        assert!(r["steady_state_mse"].is_null() && r["ratio_to_centralized_kf"].is_null(), "{name}: {r}");
        assert!(r["predicted_mse"].is_null() && r["stable"].is_null(), "{name}: {r}");
        assert!(
            stdout.lines().any(|l| l.starts_with(name) && l.contains(&format!("skipped: {why}"))),
            "{name}: {stdout}"
        );
    }
    assert!(row("kcf")["skipped"].as_str().unwrap().contains("range"));
    assert!(row("consensus_optimal")["skipped"].as_str().unwrap().contains("tdoa"));
    for name in ran {
        let r = row(name);
        assert!(r.get("skipped").is_none(), "{name}: {r}");
        assert!(r["steady_state_mse"].as_f64().is_some_and(f64::is_finite), "{name}: {r}");
    }
    assert_eq!(rows.len(), skipped.len() + ran.len());
    let csv = std::fs::read_to_string(dir.path().join("c/compare_mse.csv")).unwrap();
    assert_eq!(csv.lines().next().unwrap(), format!("step,{}", ran.join(",")));
}
