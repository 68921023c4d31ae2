//! File-system helpers of the data crate: the workspace's one atomic writer
//! (`epirank-fs`) with this crate's error type.

use std::path::Path;

use crate::error::{DataError, Result};

/// Writes `bytes` to `path` atomically (temporary file in the same
/// directory, synced, renamed over `path`), so a reader or an interrupted
/// run never sees a partial file. Creates the directory.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    epirank_fs::write_atomic(path, bytes).map_err(|e| DataError::io(&e.path, e.source))
}
