//! `epirank model rrt-forward` against the PyTorch parity fixture.

mod common;

use std::path::PathBuf;

use common::{fails, ok, s};
use tch::Tensor;

#[test]
fn rrt_forward_matches_the_pytorch_fixture() {
    let fx = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../epirank-model/tests/fixtures/rrt_parity.safetensors");
    let t: std::collections::BTreeMap<String, Tensor> =
        Tensor::read_safetensors(&fx).unwrap().into_iter().collect();
    let dir = tempfile::tempdir().unwrap();
    let x = dir.path().join("x.safetensors");
    Tensor::write_safetensors(
        &[
            ("src_local", &t["input.src_local"]),
            ("tgt_local", &t["input.tgt_local"]),
        ],
        &x,
    )
    .unwrap();
    let y = dir.path().join("y.safetensors");
    let args = [
        "model",
        "rrt-forward",
        "--device",
        "cpu",
        "--weights",
        s(&fx),
        "--input",
        s(&x),
        "--out",
        s(&y),
    ];
    let stdout = ok(&args);
    assert!(stdout.contains("RRT (3 layers, FF 256, 4 heads) on 2 pairs"));
    let got: std::collections::BTreeMap<String, Tensor> =
        Tensor::read_safetensors(&y).unwrap().into_iter().collect();
    for (name, want) in [
        ("logits", "output.logits"),
        ("a12", "output.a12"),
        ("a21", "output.a21"),
    ] {
        let d = (&got[name] - &t[want]).abs().max().double_value(&[]);
        assert!(d < 1e-4, "{name} differs by {d:e}");
    }
    // Inputs of the wrong width are refused with both shapes.
    Tensor::write_safetensors(
        &[
            (
                "src_local",
                &t["input.src_local"].narrow(1, 0, 64).contiguous(),
            ),
            ("tgt_local", &t["input.tgt_local"]),
        ],
        &x,
    )
    .unwrap();
    let err = fails(&args);
    assert!(err.contains("[2, 64, 7, 7]"), "{err}");
}
