//! Helpers shared by the `backbone_*` tests (included with `#[path]`; as a test
//! target of its own it holds no tests).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

use epirank_model::backbone::{Lite0, Lite0Tap};
use epirank_model::weights::{load_strict, LoadOptions};
use sha2::{Digest, Sha256};
use tch::{nn::VarStore, Device, Tensor};

/// What to do when the Python side or the pretrained weights are missing.
pub const SETUP_HINT: &str = "run `bash scripts/setup.sh` from the repository root";
/// File name of the converted Lite0 weights in the cache directory.
pub const LITE0_WEIGHTS: &str = "efficientnet_lite0.safetensors";

/// The workspace root (two levels above this crate).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `.venv/bin/python`; panics with the setup hint when it is not there.
pub fn venv_python() -> PathBuf {
    let py = repo_root().join(".venv/bin/python");
    assert!(py.is_file(), "{} not found: {SETUP_HINT}", py.display());
    py
}

/// `$EPIRANK_CACHE` (default `~/.cache/epirank`)/efficientnet_lite0.safetensors;
/// panics with the setup hint when it is not there.
pub fn lite0_weights() -> PathBuf {
    let cache = match std::env::var_os("EPIRANK_CACHE") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".cache/epirank"),
    };
    let path = cache.join(LITE0_WEIGHTS);
    assert!(
        path.is_file(),
        "pretrained Lite0 weights {} not found: {SETUP_HINT}",
        path.display()
    );
    path
}

/// Lite0 with the pretrained ImageNet weights (classifier included), on CPU.
pub fn pretrained_lite0(tap: Lite0Tap) -> (VarStore, Lite0) {
    let mut vs = VarStore::new(Device::Cpu);
    let model = Lite0::new(vs.root(), tap);
    let path = lite0_weights();
    if let Err(e) = load_strict(&mut vs, &path, "", &LoadOptions::default()) {
        panic!("{e}");
    }
    (vs, model)
}

/// The tensors of a safetensors fixture by name.
pub fn read_fixture(path: &Path) -> std::collections::HashMap<String, Tensor> {
    match Tensor::read_safetensors(path) {
        Ok(v) => v.into_iter().collect(),
        Err(e) => panic!("cannot read fixture {}: {e}", path.display()),
    }
}

/// One named tensor of a fixture.
pub fn get<'a>(fx: &'a std::collections::HashMap<String, Tensor>, name: &str) -> &'a Tensor {
    fx.get(name).unwrap_or_else(|| {
        panic!("fixture lacks `{name}`; regenerate it with scripts/parity/backbones.py")
    })
}

/// max |a − b| over all elements; shapes must agree.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shape mismatch");
    (a - b).abs().max().double_value(&[])
}

/// max |a|.
pub fn max_abs(a: &Tensor) -> f64 {
    a.abs().max().double_value(&[])
}

/// Runs `scripts/parity/backbones.py --which <which> --out <dir>` once per
/// version of the script: the output lives in
/// `target/parity-fixtures/<which>/<sha256(script)[..16]>/` and is reused.
pub fn generated_fixture(which: &str) -> PathBuf {
    let script = repo_root().join("scripts/parity/backbones.py");
    let text = std::fs::read(&script).unwrap_or_else(|e| panic!("{}: {e}", script.display()));
    let digest = Sha256::digest(&text);
    let hash: String = digest.iter().take(8).map(|b| format!("{b:02x}")).collect();
    let tmpdir = Path::new(env!("CARGO_TARGET_TMPDIR"));
    let target = tmpdir.parent().unwrap_or(tmpdir);
    let dir = target.join("parity-fixtures").join(which).join(hash);
    if dir.join("io.safetensors").is_file() {
        return dir;
    }
    let tmp = dir.with_extension(format!("tmp{}", std::process::id()));
    let status = Command::new(venv_python())
        .arg(&script)
        .args(["--which", which, "--out"])
        .arg(&tmp)
        .current_dir(repo_root())
        .status()
        .unwrap_or_else(|e| panic!("cannot run the venv python ({e}): {SETUP_HINT}"));
    assert!(
        status.success(),
        "{} failed ({status}): {SETUP_HINT}",
        script.display()
    );
    // Another test process may have won the race; either copy is the same.
    if std::fs::rename(&tmp, &dir).is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    dir
}
