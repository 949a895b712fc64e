//! Folders of role programs for `launch --bin-dir`: the real sensor-node and link-emulator, and
//! a supervisor wrapped by a shell script that changes its command line (a stale or foreign
//! supervisor program, or one that runs fewer steps than the launcher asked for).

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

/// `dir/bin` with the real sensor-node and link-emulator, and a bash `supervisor` whose body is
/// `body` with `SUPERVISOR` replaced by the real supervisor's path. The body must `exec` it, so
/// the supervisor stays the launcher's child (it checks its parent).
pub fn bin_dir_with_supervisor(dir: &Path, body: &str) -> PathBuf {
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    std::os::unix::fs::symlink(env!("CARGO_BIN_EXE_sensor-node"), bin.join("sensor-node")).unwrap();
    std::os::unix::fs::symlink(env!("CARGO_BIN_EXE_link-emulator"), bin.join("link-emulator")).unwrap();
    let script = format!("#!/bin/bash\n{}\n", body.replace("SUPERVISOR", env!("CARGO_BIN_EXE_supervisor")));
    let sup = bin.join("supervisor");
    std::fs::write(&sup, script).unwrap();
    std::fs::set_permissions(&sup, std::fs::Permissions::from_mode(0o755)).unwrap();
    bin
}

/// A supervisor that is the real one run with another seed than the launcher's (as a stale or
/// foreign supervisor program would): the run completes, with other truth, measurements and
/// estimates than the in-process run of the launcher's scenario.
#[allow(dead_code)]
pub fn foreign_supervisor_bin_dir(dir: &Path) -> PathBuf {
    bin_dir_with_supervisor(dir, "exec \"SUPERVISOR\" \"$@\" --seed 7")
}

/// A supervisor that runs `steps` steps whatever `--steps` the launcher gave it (the flag's
/// value replaced; it cannot be given twice).
#[allow(dead_code)]
pub fn short_supervisor_bin_dir(dir: &Path, steps: u64) -> PathBuf {
    let body = format!(
        "args=(); prev=\nfor a in \"$@\"; do if [ \"$prev\" = --steps ]; then args+=({steps}); else args+=(\"$a\"); fi; prev=$a; done\nexec \"SUPERVISOR\" \"${{args[@]}}\""
    );
    bin_dir_with_supervisor(dir, &body)
}
