//! The output files of the default scenario are the same bytes as those the code wrote before
//! the refactor of the library (the fixture in `tests/fixtures/default/`, recorded on the
//! unchanged code): `simulate` (with and without a fault and FDI), `analyze --json`, `design
//! --method tuned`, `filter` on recorded measurements, `compare` and `plot`.
//!
//! CSV and JSON files are kept whole and compared byte for byte; the figures (PNG, SVG) are
//! kept as their size and 64-bit FNV-1a hash in `figures.txt`. Wall-clock fields (`elapsed_s`,
//! `*_seconds`, the seconds in a `note`) are the only text not compared. `FIXTURE_BLESS=1`
//! rewrites the fixture from the current code (only ever on a commit whose outputs are the
//! reference).

use std::path::{Path, PathBuf};
use std::process::Command;

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/default")
}

fn run(args: &[&str], dir: &Path) -> String {
    // no progress bars: stderr is not a terminal
    let out = Command::new(env!("CARGO_BIN_EXE_delaytrack")).args(args).current_dir(dir).output().unwrap();
    assert!(out.status.success(), "delaytrack {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// The commands of the fixture, each writing into `dir`.
fn write_outputs(dir: &Path) {
    let small = ["--trials", "2", "--steps", "40"];
    run(&[&["simulate"][..], &small, &["--out", "simulate"]].concat(), dir);
    run(
        &[&["simulate"][..], &small, &["--fault", "bias:2:10:30:2.5", "--fdi", "on", "--out", "simulate-fdi"]].concat(),
        dir,
    );
    let a = run(&["analyze", "--json", "--steps", "40"], dir);
    std::fs::write(dir.join("analyze.json"), a).unwrap();
    run(&["design", "--method", "tuned", "--delays", "constant:1", "--out", "gains-tuned.json"], dir);
    // filter takes its trials from the recorded file
    run(&["filter", "--steps", "40", "--measurements", "simulate/measurements.csv", "--out", "filter"], dir);
    run(&["plot", "simulate", "--out", "plot"], dir);
    run(&[&["compare"][..], &small, &["--delays", "constant:1", "--out", "compare"]].concat(), dir);
}

/// FNV-1a, 64 bits: a stable content hash for the figures.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x100000001b3))
}

fn is_figure(p: &Path) -> bool {
    matches!(p.extension().and_then(|e| e.to_str()), Some("png" | "svg"))
}

/// Every file under `root`, as paths relative to it, sorted; not the lock a command holds on
/// its output folder while it runs (`.delaytrack.lock`, not an output).
fn files(root: &Path) -> Vec<PathBuf> {
    fn walk(root: &Path, d: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.file_name().is_some_and(|n| n == delaytrack::io::output::LOCK_FILE) {
                continue;
            }
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    let mut v = Vec::new();
    walk(root, root, &mut v);
    v.sort();
    v
}

/// A JSON line with its wall-clock value cut: `"elapsed_s": 0.16` -> `"elapsed_s":`, and a
/// note's `..., 1.9 s"` -> `..., s"`.
fn mask_line(line: &str) -> String {
    let key = line.trim_start().split(':').next().unwrap_or("");
    if key == "\"elapsed_s\"" || key.ends_with("_seconds\"") {
        return format!("{key}:");
    }
    if key == "\"note\"" {
        if let Some(cut) = line.rfind(", ") {
            if line[cut..].trim_end_matches(',').ends_with(" s\"") {
                return format!("{}, s\"", &line[..cut]);
            }
        }
    }
    line.to_string()
}

fn masked(text: &str) -> Vec<String> {
    text.lines().map(mask_line).collect()
}

fn figures_manifest(root: &Path) -> String {
    files(root)
        .iter()
        .filter(|p| is_figure(p))
        .map(|p| {
            let b = std::fs::read(root.join(p)).unwrap();
            format!("{} {} {:016x}\n", p.display(), b.len(), fnv1a(&b))
        })
        .collect()
}

/// The refactored code writes the bytes the unchanged code wrote, for every file of the
/// fixture's commands (and no file more or less).
#[test]
fn default_scenario_outputs_match_the_recorded_fixture() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write_outputs(dir);
    let fx = fixture_dir();
    if std::env::var_os("FIXTURE_BLESS").is_some() {
        let _ = std::fs::remove_dir_all(&fx);
        for p in files(dir).iter().filter(|p| !is_figure(p)) {
            std::fs::create_dir_all(fx.join(p).parent().unwrap()).unwrap();
            std::fs::copy(dir.join(p), fx.join(p)).unwrap();
        }
        std::fs::write(fx.join("figures.txt"), figures_manifest(dir)).unwrap();
        return;
    }
    let now: Vec<PathBuf> = files(dir).into_iter().filter(|p| !is_figure(p)).collect();
    let want: Vec<PathBuf> =
        files(&fx).into_iter().filter(|p| !is_figure(p) && p != Path::new("figures.txt")).collect();
    assert_eq!(now, want, "the set of files differs from the fixture");
    for p in &now {
        let (a, b) = (std::fs::read(dir.join(p)).unwrap(), std::fs::read(fx.join(p)).unwrap());
        if p.extension().is_some_and(|e| e == "json") {
            let (a, b) = (String::from_utf8(a).unwrap(), String::from_utf8(b).unwrap());
            assert_eq!(masked(&a), masked(&b), "{} differs from the fixture", p.display());
            assert_eq!(a.ends_with('\n'), b.ends_with('\n'), "{}: final newline", p.display());
        } else {
            assert!(a == b, "{} differs from the fixture (not the same bytes)", p.display());
        }
    }
    let manifest = std::fs::read_to_string(fx.join("figures.txt")).unwrap();
    assert_eq!(figures_manifest(dir), manifest, "a figure differs from the fixture");
}

/// The masking cuts only wall-clock values: two lines that differ elsewhere stay different.
#[test]
fn masking_cuts_only_wall_clock_values() {
    assert_eq!(mask_line("  \"elapsed_s\": 0.16,"), mask_line("  \"elapsed_s\": 9.5,"));
    assert_eq!(mask_line("  \"design_seconds\": 1.0"), mask_line("  \"design_seconds\": 2.0"));
    assert_eq!(mask_line("  \"note\": \"x, 1.9 s\","), mask_line("  \"note\": \"x, 2.0 s\","));
    assert_ne!(mask_line("  \"steady_state_mse\": 0.16,"), mask_line("  \"steady_state_mse\": 0.17,"));
    assert_ne!(mask_line("  \"note\": \"a, 1.9 s\","), mask_line("  \"note\": \"b, 1.9 s\","));
    assert_eq!(fnv1a(b""), 0xcbf29ce484222325);
    assert_eq!(fnv1a(b"a"), 0xaf63dc4c8601ec8c);
}
