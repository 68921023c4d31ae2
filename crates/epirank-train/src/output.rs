//! Writing results without leaving half-written files behind, and status
//! lines on stdout.

use std::path::Path;

use anyhow::Result;

/// Writes `bytes` to `path` atomically (`epirank-fs`: temporary file +
/// rename), so a reader or an interrupted run never sees a partial file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(epirank_fs::write_atomic(path, bytes)?)
}

/// Writes `value` as pretty JSON with a final newline, atomically.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    write_atomic(
        path,
        (serde_json::to_string_pretty(value)? + "\n").as_bytes(),
    )
}

/// Prints a status line to stdout; a closed pipe (`epirank … | head`) ends
/// the process quietly instead of panicking.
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

/// An indicatif progress bar as the synthetic renderer's progress sink
/// (frames).
pub struct Bar(pub indicatif::ProgressBar);

impl epirank_data::synth::Progress for Bar {
    fn start(&self, total: u64) {
        self.0.set_length(total);
    }
    fn advance(&self, n: u64) {
        self.0.inc(n);
    }
}
