//! Link models end to end: `--variation`, `--processing`, `--drop` on `simulate`, and
//! `delaytrack links`.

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

const RUN: &[&str] = &["simulate", "--quiet", "--steps", "300", "--trials", "2", "--out"];

fn simulate(dir: &Path, out: &str, extra: &[&str]) {
    let mut args = RUN.to_vec();
    args.push(out);
    args.extend(extra);
    let (code, _, err) = delaytrack(&args, dir);
    assert_eq!(code, 0, "{args:?}: {err}");
}

fn same(dir: &Path, a: &str, b: &str, f: &str) -> bool {
    std::fs::read(dir.join(a).join(f)).unwrap() == std::fs::read(dir.join(b).join(f)).unwrap()
}

/// Drop probability 0 with fixed delays reproduces today's run: every file byte for byte,
/// `scenario.json` included, whichever processing is asked for.
#[test]
fn drop_zero_with_fixed_delays_reproduces_todays_run() {
    let d = tempfile::tempdir().unwrap();
    simulate(d.path(), "plain", &[]);
    for p in ["hold", "on-arrival"] {
        let out = format!("fixed-{p}");
        simulate(d.path(), &out, &["--variation", "fixed", "--drop", "0", "--processing", p]);
        for f in ["estimates.csv", "truth.csv", "measurements.csv", "mse.csv", "scenario.json"] {
            assert!(same(d.path(), "plain", &out, f), "{p}: {f} differs");
        }
    }
}

/// Hold with uniform or bursty variation and no loss gives the fixed-delay estimates with
/// taubar_ij exactly; `scenario.json` records the link model. With drops it does not.
#[test]
fn hold_without_loss_gives_the_fixed_delay_estimates() {
    let d = tempfile::tempdir().unwrap();
    simulate(d.path(), "plain", &[]);
    for v in ["uniform", "bursty"] {
        simulate(d.path(), v, &["--variation", v, "--processing", "hold"]);
        for f in ["estimates.csv", "truth.csv", "measurements.csv", "mse.csv"] {
            assert!(same(d.path(), "plain", v, f), "{v}: {f} differs");
        }
        let sc = json(&d.path().join(v).join("scenario.json"));
        assert_eq!(sc["links"]["variation"], v);
        assert_eq!(sc["links"]["processing"], "hold");
        assert_eq!(json(&d.path().join(v).join("summary.json"))["links"]["certified_by_rho_augmented"], true);
    }
    simulate(d.path(), "lossy", &["--variation", "uniform", "--drop", "0.2"]);
    assert!(!same(d.path(), "plain", "lossy", "estimates.csv"));
    assert_eq!(json(&d.path().join("lossy/summary.json"))["links"]["certified_by_rho_augmented"], false);
    assert!(json(&d.path().join("plain/summary.json")).get("links").is_none());
}

/// `delaytrack links` writes its table, JSON and figures; hold without loss is the fixed-delay
/// filter (ratio exactly 1); losing half the samples under hold costs MSE; the on-arrival
/// analysis says it is not a certificate. A drop of 1.5 is refused with exit 2.
#[test]
fn links_command_reports_both_sweeps() {
    let d = tempfile::tempdir().unwrap();
    let (code, stdout, err) =
        delaytrack(&["links", "--quiet", "--steps", "400", "--trials", "2", "--out", "lk"], d.path());
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("on-arrival"), "{stdout}");
    let out = d.path().join("lk");
    for f in ["links.json", "links.csv", "links_mse_vs_drop.png", "links_mse_vs_drop.svg", "links_mse_vs_variation.png"]
    {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let r = json(&out.join("links.json"));
    let rows = r["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2 * (6 + 3));
    let row = |sweep: &str, p: &str, v: &str, drop: f64| {
        rows.iter()
            .find(|x| x["sweep"] == sweep && x["processing"] == p && x["variation"] == v && x["drop"] == drop)
            .unwrap_or_else(|| panic!("no row {sweep} {p} {v} {drop}"))
    };
    assert_eq!(row("drop", "hold", "uniform", 0.0)["ratio_to_fixed"], 1.0);
    assert_eq!(row("variation", "on-arrival", "fixed", 0.0)["ratio_to_fixed"], 1.0);
    let m = |x: &serde_json::Value| x["steady_state_mse"].as_f64().unwrap();
    assert!(m(row("drop", "hold", "uniform", 0.5)) > 1.3 * m(row("drop", "hold", "uniform", 0.0)));
    assert!(r["on_arrival"]["kind"].as_str().unwrap().contains("not a certificate"));
    assert_eq!(r["on_arrival"]["at_taubar"], r["rho_hold"]);
    let (code, _, err) = delaytrack(&["links", "--quiet", "--steps", "20", "--drops", "0,1.5", "--out", "x"], d.path());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--drops"), "{err}");
}
