//! Shared-memory hygiene: which launches are alive, what may be removed, and removing it without
//! ever following a symbolic link.
//!
//! Every launch has the prefix `dtl<launcher pid>x<nonce>_`: each of its files in /dev/shm starts
//! with it, and its node and service files live under `<root-path>/<prefix>/`. A launch is
//! *alive* while its launcher runs or while any of its iceoryx2 nodes is alive (iceoryx2's own
//! node registry, [`Node::list`]); only a launch that is not alive is swept. Only regular files
//! owned by this user are removed from /dev/shm; anything else with a launch's prefix (a
//! directory, a symlink, another user's file) is reported and left alone.

use std::collections::BTreeSet;
use std::io::Write as _;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

use iceoryx2::prelude::*;

pub use super::config::base_root;
use super::config::launch_config;
use super::lifecycle::alive;
use super::{Ctx, IpcError};

/// Every launch prefix starts with this.
pub const PREFIX_TAG: &str = "dtl";

/// Where POSIX shared memory lives on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// The launch prefix and launcher pid encoded in a name `dtl<pid>x<nonce>_...`.
pub fn prefix_of(name: &str) -> Option<(String, u32)> {
    let rest = name.strip_prefix(PREFIX_TAG)?;
    let x = rest.find('x')?;
    let pid: u32 = rest[..x].parse().ok()?;
    let us = rest.find('_')?;
    if us <= x + 1 || !rest[x + 1..us].chars().all(|c| c.is_ascii_hexdigit()) {
        return None;
    }
    Some((format!("{PREFIX_TAG}{}", &rest[..=us]), pid))
}

fn euid() -> u32 {
    // SAFETY: geteuid cannot fail.
    unsafe { libc::geteuid() }
}

/// Whether this user may create files in the directory `p` (access(2), W_OK | X_OK).
fn writable(p: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(c) = std::ffi::CString::new(p.as_os_str().as_bytes()) else { return false };
    // SAFETY: a valid NUL-terminated path.
    unsafe { libc::access(c.as_ptr(), libc::W_OK | libc::X_OK) == 0 }
}

/// Refuses a root path that others could plant files or links in: the root path must be a real
/// directory (not a symlink) owned by this user (or root) and writable by nobody else; its parent
/// must not be writable by others either, unless it has the sticky bit (as /tmp does), which keeps
/// others from replacing our directory. Creates the root path (mode 0700) when it is missing.
pub fn check_root_safety(root: &Path) -> Result<(), IpcError> {
    let bad = |msg: String| IpcError::Input(format!("unsafe iceoryx2 root path {}: {msg}", root.display()));
    let parent = root.parent().ok_or_else(|| bad("it has no parent directory".into()))?;
    let pm = std::fs::metadata(parent).map_err(|e| IpcError::io(parent, e))?;
    let pmode = pm.permissions().mode();
    if pmode & 0o022 != 0 && pmode & 0o1000 == 0 {
        return Err(bad(format!(
            "its parent {} is writable by group or others (mode {:o}) without the sticky bit; choose a root-path in a directory only you can write",
            parent.display(),
            pmode & 0o7777
        )));
    }
    match std::fs::symlink_metadata(root) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            use std::os::unix::fs::DirBuilderExt;
            std::fs::DirBuilder::new().mode(0o700).create(root).map_err(|e| IpcError::io(root, e))?;
            Ok(())
        }
        Err(e) => Err(IpcError::io(root, e)),
        Ok(m) if m.file_type().is_symlink() => Err(bad("it is a symbolic link".into())),
        Ok(m) if !m.is_dir() => Err(bad("it is not a directory".into())),
        Ok(m) if m.uid() != euid() && m.uid() != 0 => {
            Err(bad(format!("it belongs to uid {}, not to this user (uid {})", m.uid(), euid())))
        }
        Ok(m) if !writable(root) => Err(bad(format!(
            "it belongs to {} (uid {}, mode {:o}) and this user (uid {}) cannot create files in it; use a root-path of your own: global.root-path in a file given with --iox-config (the built-in settings use {} for this user)",
            if m.uid() == 0 { "root" } else { "another user" },
            m.uid(),
            m.permissions().mode() & 0o7777,
            euid(),
            super::config::default_root()
        ))),
        Ok(m) if m.permissions().mode() & 0o022 != 0 => Err(bad(format!(
            "it is writable by group or others (mode {:o}); run `chmod go-w {}` or choose another root-path",
            m.permissions().mode() & 0o7777,
            root.display()
        ))),
        Ok(_) => Ok(()),
    }
}

/// Whether launch `prefix` is alive: its launcher runs, or one of its nodes is alive (or cannot be
/// inspected, which counts as alive).
pub fn launch_is_alive(base: &Config, prefix: &str, launcher_pid: u32) -> bool {
    if alive(launcher_pid) {
        return true;
    }
    match launch_config(base, prefix) {
        Ok(cfg) => nodes_alive(&cfg),
        Err(_) => true,
    }
}

/// Whether any node of the launch with config `cfg` is alive (or cannot be inspected).
pub(crate) fn nodes_alive(cfg: &Config) -> bool {
    match std::fs::symlink_metadata(base_root(cfg)) {
        Ok(m) if m.is_dir() => {}
        // no node directory of the launch: no node can be alive
        _ => return false,
    }
    let mut live = false;
    let listed = Node::<ipc::Service>::list(cfg, |state| {
        if matches!(state, NodeState::Alive(_) | NodeState::Inaccessible(_)) {
            live = true;
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    live || listed.is_err()
}

/// What a clean-up did.
#[derive(Debug, Default, Clone)]
pub struct Cleanup {
    /// Files and directories removed.
    pub removed: usize,
    /// Our own files that could not be removed.
    pub left: Vec<String>,
    /// Entries with the prefix that are not ours to remove (other users' files, links,
    /// directories): reported, never followed or removed.
    pub foreign: Vec<String>,
}

/// The global management segment of a launch in /dev/shm
/// (`<prefix><hash>_node.<iceoryx2 version>.global_mgmt`), if it exists.
pub fn global_mgmt_path(prefix: &str) -> Option<PathBuf> {
    std::fs::read_dir(SHM_DIR)
        .ok()?
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .find_map(|n| (n.starts_with(prefix) && n.ends_with(".global_mgmt")).then(|| Path::new(SHM_DIR).join(n)))
}

/// Makes the launch's global management segment owner-only: iceoryx2 creates it 0666 (global
/// access) and has no setting for it, so the launcher creates it (its own node) before any child
/// starts and fixes the mode.
pub fn restrict_global_mgmt(prefix: &str) -> Result<(), IpcError> {
    let p = global_mgmt_path(prefix).ok_or_else(|| {
        IpcError::Child(format!("launch {prefix}: iceoryx2 created no global management segment in {SHM_DIR}"))
    })?;
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).map_err(|e| IpcError::io(&p, e))
}

/// Removes everything of launch `prefix`: dead nodes' resources, the global management segment,
/// our files of the prefix in /dev/shm, and the launch's root directory. Only call when the
/// launch is not alive.
pub fn cleanup_prefix(cfg: &Config, prefix: &str) -> Cleanup {
    let mut c = Cleanup::default();
    let root = base_root(cfg);
    let root_is_dir = matches!(std::fs::symlink_metadata(&root), Ok(m) if m.is_dir());
    if root_is_dir {
        let _ = Node::<ipc::Service>::list(cfg, |state| {
            if let NodeState::Dead(v) = state {
                let _ = v.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        });
    }
    if let Ok(rd) = std::fs::read_dir(SHM_DIR) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if !name.starts_with(prefix) {
                continue;
            }
            match std::fs::symlink_metadata(e.path()) {
                Ok(m) if m.file_type().is_file() && m.uid() == euid() => match std::fs::remove_file(e.path()) {
                    Ok(()) => c.removed += 1,
                    Err(err) if err.kind() == std::io::ErrorKind::NotFound => {}
                    Err(err) => c.left.push(format!("{name} ({err})")),
                },
                Ok(m) => c.foreign.push(format!("{SHM_DIR}/{name} ({})", describe(&m))),
                Err(_) => {}
            }
        }
    }
    if root.to_string_lossy().contains(prefix) {
        match std::fs::symlink_metadata(&root) {
            Ok(m) if m.is_dir() && m.uid() == euid() => match std::fs::remove_dir_all(&root) {
                // remove_dir_all does not follow links inside the tree
                Ok(()) => c.removed += 1,
                Err(err) => c.left.push(format!("{} ({err})", root.display())),
            },
            Ok(m) => c.foreign.push(format!("{} ({})", root.display(), describe(&m))),
            Err(_) => {}
        }
    }
    c
}

fn describe(m: &std::fs::Metadata) -> String {
    let t = if m.file_type().is_symlink() {
        "a symbolic link, not followed"
    } else if m.is_dir() {
        "a directory"
    } else {
        "a file"
    };
    if m.uid() != euid() {
        format!("{t} of uid {}", m.uid())
    } else {
        t.to_string()
    }
}

/// What a sweep of earlier launches found.
#[derive(Debug, Default, Clone)]
pub struct Sweep {
    /// Stale launches cleaned.
    pub cleaned: Vec<String>,
    /// Launches left alone because they are alive.
    pub alive: Vec<String>,
    /// Foreign entries found with a launch prefix (reported, not removed).
    pub foreign: Vec<String>,
    /// Our files that could not be removed.
    pub left: Vec<String>,
}

/// Cleans the resources of earlier launches that are not alive ([`launch_is_alive`]); never
/// touches `except` (the caller's own launch).
pub fn sweep_stale(base: &Config, except: Option<&str>) -> Sweep {
    let mut prefixes = BTreeSet::new();
    if let Ok(rd) = std::fs::read_dir(SHM_DIR) {
        for e in rd.flatten() {
            if let Some(p) = prefix_of(&e.file_name().to_string_lossy()) {
                prefixes.insert(p);
            }
        }
    }
    if let Ok(rd) = std::fs::read_dir(base_root(base)) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if let Some((p, pid)) = prefix_of(&name) {
                if p == name {
                    prefixes.insert((p, pid));
                }
            }
        }
    }
    let mut s = Sweep::default();
    for (p, pid) in prefixes {
        if Some(p.as_str()) == except {
            continue;
        }
        if launch_is_alive(base, &p, pid) {
            s.alive.push(p);
            continue;
        }
        let Ok(cfg) = launch_config(base, &p) else { continue };
        let c = cleanup_prefix(&cfg, &p);
        s.foreign.extend(c.foreign);
        s.left.extend(c.left);
        if c.removed > 0 {
            s.cleaned.push(p);
        }
    }
    s
}

/// After a role of launch `prefix` ended with its launcher gone (SIGKILLed, say): if nothing of
/// the launch is alive any more, remove what the launcher would have removed. The last role to
/// end does it; when two end at the same moment both may leave it to `delaytrack clean` or the
/// next launch's sweep.
pub fn after_orphaned_role(iox_config: &Path, launcher_pid: u32) {
    let Ok(fp) = FilePath::new(iox_config.display().to_string().as_bytes()) else { return };
    let Ok(cfg) = Config::from_file(&fp) else { return };
    let prefix = cfg.global.prefix.to_string();
    if !prefix.starts_with(PREFIX_TAG) || alive(launcher_pid) || nodes_alive(&cfg) {
        return;
    }
    let c = cleanup_prefix(&cfg, &prefix);
    if c.removed > 0 {
        // a role's stderr may be gone with its launcher: never a panic for it
        let _ = writeln!(
            std::io::stderr(),
            "launch {prefix}: the launcher (pid {launcher_pid}) is gone; removed the launch's shared memory"
        );
    }
}

/// Fails unless /dev/shm has `needed` bytes free, naming both figures.
pub fn check_shm_space(needed: u64) -> Result<(), IpcError> {
    let avail = shm_available().ctx("launch", "reading the free space of /dev/shm")?;
    if avail < needed {
        return Err(IpcError::Input(format!(
            "{SHM_DIR} has {:.1} MiB free, the deployment needs about {:.1} MiB: free some space (or enlarge the tmpfs) and try again",
            avail as f64 / 1048576.0,
            needed as f64 / 1048576.0
        )));
    }
    Ok(())
}

fn shm_available() -> Result<u64, std::io::Error> {
    let path = std::ffi::CString::new(SHM_DIR).expect("no NUL");
    // SAFETY: statvfs writes into the zeroed struct we pass.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(path.as_ptr(), &mut st) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(st.f_bavail as u64 * st.f_frsize as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefix_parsing() {
        assert_eq!(prefix_of("dtl123x00ab12_deadbeef.data"), Some(("dtl123x00ab12_".into(), 123)));
        assert_eq!(prefix_of("dtl123x_"), None);
        assert_eq!(prefix_of("dtl123_x"), None);
        assert_eq!(prefix_of("iox2_abc"), None);
    }

    /// A root path in a directory others can write (no sticky bit), or one that is itself
    /// writable by others or a symlink, is refused; a private one is accepted.
    #[test]
    fn unsafe_root_paths_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let open = d.path().join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = check_root_safety(&open.join("iox")).unwrap_err().to_string();
        assert!(e.contains("writable by group or others") && e.contains("sticky"), "{e}");
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o755)).unwrap();
        let root = open.join("iox");
        check_root_safety(&root).unwrap();
        assert_eq!(std::fs::metadata(&root).unwrap().permissions().mode() & 0o777, 0o700);
        std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = check_root_safety(&root).unwrap_err().to_string();
        assert!(e.contains("chmod go-w"), "{e}");
        let link = open.join("link");
        std::os::unix::fs::symlink(&root, &link).unwrap();
        assert!(check_root_safety(&link).unwrap_err().to_string().contains("symbolic link"));
    }
}
