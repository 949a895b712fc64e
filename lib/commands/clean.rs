//! `delaytrack clean`: removes the shared memory of earlier launches that are gone.

use std::path::Path;

use super::CommandError;
use crate::deploy::cleanup::{base_root, check_root_safety, sweep_stale, Sweep};
use crate::deploy::launch::base_config;

/// Sweeps the iceoryx2 root of `iox_config` (default: the built-in settings) after checking
/// that it is safe to sweep; the report lists what was removed, left alive, not ours, and what
/// could not be removed (a non-empty `left` is the caller's failure to report).
pub fn clean(iox_config: Option<&Path>) -> Result<Sweep, CommandError> {
    let base = base_config(iox_config)?;
    check_root_safety(&base_root(&base))?;
    Ok(sweep_stale(&base, None))
}
