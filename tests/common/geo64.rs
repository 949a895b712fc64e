//! The 64-sensor scenario (past the old 32-sensor limit of the deployment's payloads) and its
//! `simulate --trials 1` reference, shared by the single-host and the multi-host tests.

use std::path::{Path, PathBuf};
use std::process::Command;

/// ipc_config/geo64.toml: 64 sensors, random-geometric links, local gains.
pub const GEO64: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config/geo64.toml");

/// Steps of the 64-sensor runs.
pub const STEPS: &str = "40";

/// `simulate --trials 1` of [`GEO64`] for [`STEPS`] steps into `dir/sim`.
pub fn simulate(dir: &Path) -> PathBuf {
    let sim = dir.join("sim");
    let o = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["-q", "simulate", "--trials", "1", "--steps", STEPS, "--scenario", GEO64, "--out"])
        .arg(&sim)
        .output()
        .unwrap();
    assert!(o.status.success(), "simulate of geo64 failed: {}", String::from_utf8_lossy(&o.stderr));
    sim
}
