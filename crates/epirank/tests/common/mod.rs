//! Helpers shared by the CLI tests: run the built `epirank` binary.
#![allow(dead_code)]

use std::path::Path;
use std::process::{Command, Output};

/// Runs `epirank ARGS` and returns its output, whatever the exit code.
pub fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_epirank"))
        .args(args)
        .output()
        .expect("run epirank")
}

/// Runs `epirank ARGS`, asserts success, returns stdout.
pub fn ok(args: &[&str]) -> String {
    let out = run(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("stdout is UTF-8")
}

/// Runs `epirank ARGS`, asserts failure, returns stderr.
pub fn fails(args: &[&str]) -> String {
    let out = run(args);
    assert!(!out.status.success(), "{args:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A path as a `&str` argument.
pub fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}
