//! Resource limits (issue #15): a store, checkpoint or tensor file whose
//! header claims gigabytes to terabytes must be refused with an error
//! naming the file while the process runs under an address-space cap far
//! below the claim — nothing is allocated from what a header says, only
//! from the bytes the file has. Each hostile file has a valid twin that
//! runs under the same cap, so the cap itself is not what fails.

mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::s;
use epirank_data::manifest::Manifest;
use epirank_retrieval::store::{write_store, StoreMeta, STORE_FORMAT, STORE_VERSION};
use serde_json::json;

/// The address-space cap of every run here (`ulimit -v`, KiB): 2 GiB,
/// room for libtorch and the debug binary, a tenth of the smallest claim.
const CAP_KIB: u64 = 2 << 20;

/// 16 GiB: the smallest size a hostile header below claims.
const CLAIM: u64 = 16 << 30;

fn capped(args: &[String]) -> Output {
    Command::new("sh")
        .arg("-c")
        .arg(format!("ulimit -v {CAP_KIB} && exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_epirank"))
        .args(args)
        .output()
        .expect("run epirank under sh")
}

fn succeeds(args: &[String]) {
    let o = capped(args);
    assert!(
        o.status.success(),
        "{args:?} failed under the cap: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Fails with an ordinary error (exit code, not a signal: an allocation
/// failure aborts) whose message names `file`.
fn refused(args: &[String], file: &Path) -> String {
    let o = capped(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(
        o.status.code().is_some_and(|c| c != 0),
        "{args:?}: {:?} {err}",
        o.status
    );
    let name = file.file_name().unwrap().to_str().unwrap();
    assert!(
        err.contains(name),
        "{args:?}: the error names no file: {err}"
    );
    err
}

/// A safetensors file with `header` (JSON) and `data` bytes; `declared`
/// overrides the header length field.
fn safetensors(path: &Path, header: &serde_json::Value, data: &[u8], declared: Option<u64>) {
    let h = header.to_string().into_bytes();
    let mut b = declared.unwrap_or(h.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(&h);
    b.extend_from_slice(data);
    std::fs::write(path, b).unwrap();
}

#[test]
fn headers_claiming_gigabytes_allocate_nothing_under_a_two_gib_cap() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();

    // Descriptor stores through `eval --store`: a manifest of 8 images.
    let manifest = dir.join("test.jsonl");
    let lines: String = (0..8)
        .map(|i| {
            json!({"path": format!("c/i{}/f{i}.jpg", i / 2), "instance": format!("c/i{}", i / 2), "category": "c", "split": "test"})
                .to_string()
                + "\n"
        })
        .collect();
    std::fs::write(&manifest, lines).unwrap();
    let m = Manifest::read(&manifest, None).unwrap();
    let (n, dim) = (8usize, 4usize);
    let meta = |n: usize| StoreMeta {
        format: STORE_FORMAT.into(),
        version: STORE_VERSION,
        manifest_hash: m.hash.clone(),
        model_hash: "test".into(),
        image_size: 48,
        grid: 7,
        n,
        dim,
    };
    let global: Vec<f32> = (0..n * dim).map(|i| (i % 5) as f32 + 1.0).collect();
    let store = dir.join("store.safetensors");
    write_store(&store, &global, None, &meta(n)).unwrap();
    let out = dir.join("eval");
    let eval = |st: &Path| {
        vec![
            "eval".to_string(),
            "--manifest".into(),
            s(&manifest).into(),
            "--store".into(),
            s(st).into(),
            "--out".into(),
            s(&out).into(),
            "--force".into(),
        ]
    };
    succeeds(&eval(&store));
    let sidecar = std::fs::read_to_string(dir.join("store.safetensors.json")).unwrap();
    let data: Vec<u8> = global.iter().flat_map(|v| v.to_le_bytes()).collect();
    let rows = CLAIM as usize / (4 * dim);
    let lies = [
        // A shape of 16 GiB and offsets to match, over 128 bytes of data.
        (
            json!({"global": {"dtype": "F32", "shape": [rows, dim], "data_offsets": [0, CLAIM]}}),
            None,
        ),
        // Offsets in range of the file, a shape of 16 GiB.
        (
            json!({"global": {"dtype": "F32", "shape": [rows, dim], "data_offsets": [0, data.len()]}}),
            None,
        ),
        // A header length of 64 GiB.
        (
            json!({"global": {"dtype": "F32", "shape": [n, dim], "data_offsets": [0, data.len()]}}),
            Some(64u64 << 30),
        ),
    ];
    for (i, (header, declared)) in lies.iter().enumerate() {
        let p = dir.join(format!("lie{i}.safetensors"));
        safetensors(&p, header, &data, *declared);
        std::fs::write(dir.join(format!("lie{i}.safetensors.json")), &sidecar).unwrap();
        refused(&eval(&p), &p);
    }
    // A sidecar claiming 2^40 descriptors in front of a valid store.
    let p = dir.join("many.safetensors");
    std::fs::copy(&store, &p).unwrap();
    let mut side: serde_json::Value = serde_json::from_str(&sidecar).unwrap();
    side["n"] = json!(1u64 << 40);
    std::fs::write(dir.join("many.safetensors.json"), side.to_string()).unwrap();
    refused(&eval(&p), &p);

    // Checkpoints and tensor files through libtorch's reader
    // (`model rrt-forward --weights … --input …`).
    let fx = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../epirank-model/tests/fixtures/rrt_parity.safetensors");
    let t: std::collections::BTreeMap<String, tch::Tensor> = tch::Tensor::read_safetensors(&fx)
        .unwrap()
        .into_iter()
        .collect();
    let input = dir.join("x.safetensors");
    tch::Tensor::write_safetensors(
        &[
            ("src_local", &t["input.src_local"]),
            ("tgt_local", &t["input.tgt_local"]),
        ],
        &input,
    )
    .unwrap();
    let y = dir.join("y.safetensors");
    let fwd = |w: &Path, x: &Path| {
        vec![
            "model".to_string(),
            "rrt-forward".into(),
            "--device".into(),
            "cpu".into(),
            "--weights".into(),
            s(w).into(),
            "--input".into(),
            s(x).into(),
            "--out".into(),
            s(&y).into(),
        ]
    };
    succeeds(&fwd(&fx, &input));
    let floats = CLAIM / 4;
    let tensor_lies = [
        (
            json!({"src_local": {"dtype": "F32", "shape": [floats / 49, 1, 7, 7], "data_offsets": [0, CLAIM]}}),
            None,
        ),
        (
            json!({"src_local": {"dtype": "F32", "shape": [floats / 49, 1, 7, 7], "data_offsets": [0, 196]}}),
            None,
        ),
        (
            json!({"src_local": {"dtype": "F32", "shape": [1, 1, 7, 7], "data_offsets": [0, 196]}}),
            Some(64u64 << 30),
        ),
    ];
    let small = vec![0u8; 196];
    for (i, (header, declared)) in tensor_lies.iter().enumerate() {
        let w = dir.join(format!("weights{i}.safetensors"));
        safetensors(&w, header, &small, *declared);
        refused(&fwd(&w, &input), &w);
        let x = dir.join(format!("input{i}.safetensors"));
        safetensors(&x, header, &small, *declared);
        refused(&fwd(&fx, &x), &x);
    }
}
