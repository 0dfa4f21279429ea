//! Files written whole or not at all: to a temporary name beside the destination, then renamed into place, so a
//! failure never leaves a half-written output. The bottom of the module graph (std only): every writer uses it,
//! the exports (`export`, which re-exports it under its old path) as much as the checkpoints of `model` and `train`.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// `dir/.name.tmp-<pid>`: same filesystem as the destination, so the rename is atomic.
pub fn temp_path(dest: &Path) -> PathBuf {
    let name = dest.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dest.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Runs `write` against a temporary path and renames it to `dest` on success.
pub fn write_atomically(dest: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = temp_path(dest);
    let result = write(&tmp).and_then(|_| {
        std::fs::rename(&tmp, dest).with_context(|| format!("cannot move {} into place", dest.display()))
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.with_context(|| format!("failed to write {}", dest.display()))
}
