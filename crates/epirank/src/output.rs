//! Writing results without leaving half-written files behind.

use std::path::Path;

use anyhow::Result;

/// Writes `bytes` to `path` atomically (temporary file + rename), so a
/// reader or an interrupted run never sees a partial file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(epirank_data::fsutil::write_atomic(path, bytes)?)
}

/// Prints to stdout; a closed pipe (`epirank … | head`) ends the process
/// quietly instead of panicking.
pub fn emit(text: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_all(text.as_bytes()).and_then(|_| out.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("error: writing to stdout: {e}");
        std::process::exit(1);
    }
}
