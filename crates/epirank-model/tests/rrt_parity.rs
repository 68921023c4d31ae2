//! RRT parity with the plain-PyTorch reference of `scripts/parity/rrt.py`
//! (fixture checked in beside this file; regenerate with
//! `.venv/bin/python scripts/parity/rrt.py --out crates/epirank-model/tests/fixtures/rrt_parity.safetensors`).
//! Tolerance: 1e-4 absolute on the match logit and on the raw attention
//! logits (float32 on CPU; observed differences are ~1e-6).

use std::collections::BTreeMap;
use std::path::PathBuf;

use epirank_model::rrt::{HeadReduction, Rrt, RrtConfig};
use epirank_model::weights::{load_tensors_strict, read_tensors, LoadOptions, WeightsError};
use tch::{nn, Device, Tensor};

const TOL: f64 = 1e-4;

fn fixture() -> (PathBuf, BTreeMap<String, Tensor>) {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rrt_parity.safetensors");
    let t = read_tensors(&p).expect("read the RRT fixture");
    (p, t)
}

fn fixture_config() -> RrtConfig {
    RrtConfig {
        layers: 3,
        ff: 256,
        ..RrtConfig::paper()
    }
}

fn weights(t: &BTreeMap<String, Tensor>) -> BTreeMap<String, Tensor> {
    t.iter()
        .filter(|(k, _)| k.starts_with("matcher."))
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a - b).abs().max().double_value(&[])
}

#[test]
fn logits_and_raw_attention_match_pytorch() {
    let (path, t) = fixture();
    let mut vs = nn::VarStore::new(Device::Cpu);
    let rrt = Rrt::new(vs.root() / "matcher", fixture_config());
    load_tensors_strict(&mut vs, &weights(&t), &path, &LoadOptions::default()).unwrap();
    let out = tch::no_grad(|| {
        rrt.forward(
            &t["input.src_local"],
            &t["input.tgt_local"],
            None,
            Some(HeadReduction::Mean),
        )
    });
    let d = max_diff(&out.logits, &t["output.logits"]);
    assert!(d < TOL, "logits differ by {d:e}");
    let d12 = max_diff(out.a12.as_ref().unwrap(), &t["output.a12"]);
    let d21 = max_diff(out.a21.as_ref().unwrap(), &t["output.a21"]);
    assert!(
        d12 < TOL && d21 < TOL,
        "A12 differs by {d12:e}, A21 by {d21:e}"
    );
    // A12 and A21 are not each other's transpose (asymmetric Q/K).
    let asym = max_diff(
        out.a12.as_ref().unwrap(),
        &out.a21.as_ref().unwrap().transpose(1, 2),
    );
    assert!(asym > 1e-2);
    // The epipolar positional encoding variant.
    let epe = tch::no_grad(|| {
        rrt.forward(
            &t["input.src_local"],
            &t["input.tgt_local"],
            Some((&t["input.src_angles"], &t["input.tgt_angles"])),
            None,
        )
    });
    let de = max_diff(&epe.logits, &t["output.logits_epe"]);
    assert!(de < TOL, "EPE logits differ by {de:e}");
    assert!(
        max_diff(&epe.logits, &out.logits) > 1e-3,
        "the encoding changed nothing"
    );
    // Per-head output averages to the mean.
    let ph = tch::no_grad(|| {
        rrt.forward(
            &t["input.src_local"],
            &t["input.tgt_local"],
            None,
            Some(HeadReduction::PerHead),
        )
    });
    let a = ph.a12.unwrap();
    assert_eq!(a.size(), vec![2, 4, 49, 49]);
    assert!(
        max_diff(
            &a.mean_dim(1, false, tch::Kind::Float),
            out.a12.as_ref().unwrap()
        ) < 1e-6
    );
}

#[test]
fn loading_is_strict() {
    let (path, t) = fixture();
    let w = weights(&t);
    let mut vs = nn::VarStore::new(Device::Cpu);
    let _rrt = Rrt::new(vs.root() / "matcher", fixture_config());

    let mut missing = w
        .iter()
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect::<BTreeMap<_, _>>();
    missing.remove("matcher.encoder.layers.2.norm2.bias");
    let e = load_tensors_strict(&mut vs, &missing, &path, &LoadOptions::default()).unwrap_err();
    assert!(
        matches!(&e, WeightsError::Missing { names, .. } if names == &["matcher.encoder.layers.2.norm2.bias".to_string()]),
        "{e}"
    );

    let mut extra = w
        .iter()
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect::<BTreeMap<_, _>>();
    extra.insert(
        "matcher.encoder.layers.3.norm1.weight".into(),
        Tensor::zeros([128], (tch::Kind::Float, Device::Cpu)),
    );
    let e = load_tensors_strict(&mut vs, &extra, &path, &LoadOptions::default()).unwrap_err();
    assert!(
        e.to_string()
            .contains("unexpected tensor matcher.encoder.layers.3.norm1.weight"),
        "{e}"
    );

    // An RRT with the paper's FF width cannot take the fixture: the error names both shapes.
    let mut vs_ff = nn::VarStore::new(Device::Cpu);
    let _big = Rrt::new(
        vs_ff.root() / "matcher",
        RrtConfig {
            layers: 3,
            ..RrtConfig::paper()
        },
    );
    let e = load_tensors_strict(&mut vs_ff, &w, &path, &LoadOptions::default()).unwrap_err();
    assert!(
        e.to_string()
            .contains("linear1.bias has shape [256] in the file but [1024] in the model"),
        "{e}"
    );
}

/// Dropout is a training regulariser only: `forward_train` at 0 is
/// `forward` exactly, and at p > 0 it perturbs the logits (in both GEMM
/// paths: the fused kernel without attention maps, the explicit product
/// with them) and is random from call to call.
#[test]
fn dropout_is_off_at_zero_and_random_above_it() {
    let (path, t) = fixture();
    let mut vs = nn::VarStore::new(Device::Cpu);
    let rrt = Rrt::new(vs.root() / "matcher", fixture_config());
    load_tensors_strict(&mut vs, &weights(&t), &path, &LoadOptions::default()).unwrap();
    let (x1, x2) = (&t["input.src_local"], &t["input.tgt_local"]);
    for attention in [None, Some(HeadReduction::Mean)] {
        let run = |p: f64| tch::no_grad(|| rrt.forward_train(x1, x2, None, attention, p).logits);
        let plain = tch::no_grad(|| rrt.forward(x1, x2, None, attention).logits);
        assert_eq!(max_diff(&run(0.0), &plain), 0.0, "{attention:?}");
        tch::manual_seed(1);
        let (a, b) = (run(0.3), run(0.3));
        assert!(
            max_diff(&a, &plain) > 1e-3,
            "{attention:?}: dropout changed nothing"
        );
        assert!(
            max_diff(&a, &b) > 1e-3,
            "{attention:?}: two dropout draws agree"
        );
    }
}
