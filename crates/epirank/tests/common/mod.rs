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

/// [`ok`] on owned arguments.
pub fn ok_owned(args: &[String]) -> String {
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// [`fails`] on owned arguments.
pub fn fails_owned(args: &[String]) -> String {
    fails(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// `epirank head… --data D --out O --cache-dir C extra…` as owned arguments.
pub fn on_data(
    head: &[&str],
    data: &Path,
    out: &Path,
    cache: &Path,
    extra: &[&str],
) -> Vec<String> {
    let mut v: Vec<String> = head.iter().map(|x| x.to_string()).collect();
    for (flag, p) in [("--data", data), ("--out", out), ("--cache-dir", cache)] {
        v.extend([flag.to_string(), s(p).to_string()]);
    }
    v.extend(extra.iter().map(|x| x.to_string()));
    v
}

/// A path as a `&str` argument.
pub fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

/// Generates a tiny synthetic benchmark in `dir/synth` (`categories` ×
/// `instances` sequences of `frames` square frames of `size` px) and builds
/// its CO3D-Retrieve manifests in `dir/retrieve`; returns that directory
/// and what the builder printed.
pub fn tiny_retrieve(
    dir: &Path,
    categories: usize,
    instances: usize,
    frames: usize,
    size: u32,
) -> (std::path::PathBuf, String) {
    let root = dir.join("synth");
    let (c, i, f, z) = (
        categories.to_string(),
        instances.to_string(),
        frames.to_string(),
        size.to_string(),
    );
    ok(&[
        "synth",
        "--out",
        s(&root),
        "--categories",
        &c,
        "--instances-per-category",
        &i,
        "--frames",
        &f,
        "--size",
        &z,
    ]);
    let ret = dir.join("retrieve");
    let text = ok(&[
        "dataset",
        "co3d-retrieve",
        "--co3d-root",
        s(&root),
        "--out",
        s(&ret),
    ]);
    (ret, text)
}

/// A JSON file, parsed.
pub fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// Every line of a run folder's `log.jsonl`, parsed.
pub fn run_log(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// Log lines or table rows without their timings (`wall_s`).
pub fn untimed(v: Vec<serde_json::Value>) -> Vec<serde_json::Value> {
    v.into_iter()
        .map(|mut r| {
            r.as_object_mut().unwrap().remove("wall_s");
            r
        })
        .collect()
}
