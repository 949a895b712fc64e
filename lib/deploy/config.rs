//! The iceoryx2 configuration of a launch: the built-in base config, the launch's own prefix and
//! root path, and the file each role loads. Shared by the launcher ([`crate::deploy::launch`]), the
//! clean-up ([`crate::deploy::cleanup`]), the observer and the floors, so none of them imports another
//! for it.

use std::path::{Path, PathBuf};

use iceoryx2::prelude::*;

use super::{Ctx, IpcError};

/// The built-in copy of `ipc_config/iceoryx2.toml`.
pub const ICEORYX2_TOML: &str = include_str!("../../ipc_config/iceoryx2.toml");

/// The effective iceoryx2 config of a launch, relative to its output folder: where iceoryx2's
/// own search path looks first (`./config/iceoryx2.toml`), so `cd <out> && iox2 service list`
/// sees the launch.
pub const CONFIG_FILE: &str = "config/iceoryx2.toml";

/// The configured root path without its trailing slash.
pub fn base_root(base: &Config) -> PathBuf {
    let r = base.global.root_path().to_string();
    PathBuf::from(r.trim_end_matches('/'))
}

/// The base iceoryx2 config: the file given, else the built-in copy of ipc_config/iceoryx2.toml.
pub fn base_config(path: Option<&Path>) -> Result<Config, IpcError> {
    match path {
        Some(p) => {
            if !p.is_file() {
                return Err(IpcError::Input(format!("--iox-config {}: no such file", p.display())));
            }
            let fp =
                FilePath::new(p.display().to_string().as_bytes()).ctx("launch", &format!("naming {}", p.display()))?;
            Config::from_file(&fp).map_err(|e| IpcError::Input(format!("--iox-config {}: {e:?}", p.display())))
        }
        None => {
            let mut cfg = toml::from_str::<Config>(ICEORYX2_TOML)
                .map_err(|e| IpcError::Input(format!("built-in ipc_config/iceoryx2.toml: {e}")))?;
            let root = default_root();
            cfg.global.set_root_path(
                &iceoryx2::prelude::Path::new(root.as_bytes()).ctx("launch", &format!("using root path {root}"))?,
            );
            Ok(cfg)
        }
    }
}

/// The root path of the built-in settings: `/tmp/iceoryx2/` (ipc_config/iceoryx2.toml) for root,
/// `/tmp/iceoryx2-UID/` for any other user, so that a second user never meets the first's
/// owner-only root folder.
pub fn default_root() -> String {
    // SAFETY: geteuid cannot fail.
    match unsafe { libc::geteuid() } {
        0 => "/tmp/iceoryx2/".to_string(),
        uid => format!("/tmp/iceoryx2-{uid}/"),
    }
}

/// `base` with the launch's prefix and root directory.
pub fn launch_config(base: &Config, prefix: &str) -> Result<Config, IpcError> {
    let mut cfg = base.clone();
    cfg.global.prefix = FileName::new(prefix.as_bytes()).ctx("launch", &format!("using prefix {prefix}"))?;
    let root = format!("{}/{prefix}/", base_root(base).display());
    cfg.global.set_root_path(
        &iceoryx2::prelude::Path::new(root.as_bytes()).ctx("launch", &format!("using root path {root}"))?,
    );
    Ok(cfg)
}

/// Loads the launch's effective config file and makes it the process-wide iceoryx2 config too
/// (internal fall-backs such as dead-node clean-up then use the same prefix).
pub fn load_launch_config(role: &str, path: &Path) -> Result<Config, IpcError> {
    let fp = FilePath::new(path.display().to_string().as_bytes())
        .ctx(role, &format!("naming the config file {}", path.display()))?;
    let g = Config::setup_global_config_from_file(&fp)
        .ctx(role, &format!("loading the iceoryx2 config {}", path.display()))?;
    Ok(g.clone())
}
