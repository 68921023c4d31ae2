//! The strict safetensors loader: every failure names the tensor at fault,
//! BatchNorm running statistics are loaded, prefixes and PyTorch's
//! `num_batches_tracked` can be skipped.
//!
//! Run: `cargo test -p epirank-model --test backbone_weights`.

use std::path::{Path, PathBuf};

use epirank_model::weights::{load_strict_report, LoadOptions, WeightsError};
use tch::{nn, nn::VarStore, Device, Kind, Tensor};

/// A conv + BN + linear store named like a PyTorch module: `conv.weight`, `bn.*`, `fc.*`.
fn tiny() -> (VarStore, nn::BatchNorm) {
    let vs = VarStore::new(Device::Cpu);
    let root = vs.root();
    let _conv = nn::conv2d(
        &root / "conv",
        3,
        4,
        3,
        nn::ConvConfig {
            bias: false,
            ..Default::default()
        },
    );
    let bn = nn::batch_norm2d(&root / "bn", 4, Default::default());
    let _fc = nn::linear(&root / "fc", 4, 2, Default::default());
    (vs, bn)
}

/// All tensors of a checkpoint matching [`tiny`], with recognisable values.
fn full() -> Vec<(String, Tensor)> {
    let f = |shape: &[i64], v: f64| Tensor::full(shape, v, (Kind::Float, Device::Cpu));
    vec![
        ("conv.weight".into(), f(&[4, 3, 3, 3], 0.5)),
        ("bn.weight".into(), f(&[4], 2.0)),
        ("bn.bias".into(), f(&[4], 0.25)),
        ("bn.running_mean".into(), f(&[4], 3.0)),
        ("bn.running_var".into(), f(&[4], 4.0)),
        ("bn.num_batches_tracked".into(), Tensor::from(7i64)),
        ("fc.weight".into(), f(&[2, 4], 1.0)),
        ("fc.bias".into(), f(&[2], 1.0)),
    ]
}

fn write(name: &str, tensors: &[(String, Tensor)]) -> PathBuf {
    let path = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("backbone_weights_{name}.safetensors"));
    if let Err(e) = Tensor::write_safetensors(tensors, &path) {
        panic!("{e}");
    }
    path
}

#[test]
fn loads_everything_including_running_stats() {
    let (mut vs, bn) = tiny();
    let path = write("ok", &full());
    let report =
        load_strict_report(&mut vs, &path, "", &LoadOptions::default()).map_err(|e| e.to_string());
    let report = report.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(report.loaded, 7);
    assert_eq!(report.skipped, vec!["bn.num_batches_tracked".to_string()]);
    assert_eq!(bn.running_mean.double_value(&[0]), 3.0);
    assert_eq!(bn.running_var.double_value(&[3]), 4.0);
}

#[test]
fn missing_tensor_is_named() {
    let (mut vs, _) = tiny();
    let tensors: Vec<_> = full()
        .into_iter()
        .filter(|(n, _)| n != "bn.running_var")
        .collect();
    let path = write("missing", &tensors);
    match load_strict_report(&mut vs, &path, "", &LoadOptions::default()) {
        Err(WeightsError::Missing { names, .. }) => {
            assert_eq!(names, vec!["bn.running_var".to_string()])
        }
        other => panic!("expected Missing, got {other:?}"),
    }
}

#[test]
fn unexpected_tensor_is_named_and_num_batches_tracked_can_be_strict() {
    let (mut vs, _) = tiny();
    let mut tensors = full();
    tensors.push((
        "head.extra".into(),
        Tensor::zeros([1], (Kind::Float, Device::Cpu)),
    ));
    let path = write("unexpected", &tensors);
    let err = load_strict_report(&mut vs, &path, "", &LoadOptions::default()).err();
    let msg = err.as_ref().map(ToString::to_string).unwrap_or_default();
    assert!(
        matches!(err, Some(WeightsError::Unexpected { ref names, .. }) if names == &["head.extra"]),
        "{msg}"
    );
    assert!(msg.contains("`head.extra`"), "{msg}");
    let strict = LoadOptions {
        skip_num_batches_tracked: false,
        ..LoadOptions::default()
    }
    .skip_prefix("head.");
    match load_strict_report(&mut vs, &path, "", &strict) {
        Err(WeightsError::Unexpected { names, .. }) => {
            assert_eq!(names, vec!["bn.num_batches_tracked".to_string()])
        }
        other => panic!("expected Unexpected, got {other:?}"),
    }
}

#[test]
fn shape_mismatch_names_both_shapes() {
    let (mut vs, _) = tiny();
    let mut tensors = full();
    tensors[0].1 = Tensor::zeros([4, 3, 5, 5], (Kind::Float, Device::Cpu));
    let path = write("shape", &tensors);
    let err = load_strict_report(&mut vs, &path, "", &LoadOptions::default()).err();
    let msg = err.as_ref().map(ToString::to_string).unwrap_or_default();
    match err {
        Some(WeightsError::Shape {
            name,
            expected,
            found,
            ..
        }) => {
            assert_eq!(name, "conv.weight");
            assert_eq!(expected, [4, 3, 3, 3]);
            assert_eq!(found, [4, 3, 5, 5]);
        }
        other => panic!("expected Shape, got {other:?}"),
    }
    assert!(
        msg.contains("[4, 3, 5, 5]") && msg.contains("[4, 3, 3, 3]"),
        "{msg}"
    );
}

#[test]
fn skipped_prefix_is_exempt_on_both_sides() {
    let (mut vs, _) = tiny();
    let tensors: Vec<_> = full()
        .into_iter()
        .filter(|(n, _)| !n.starts_with("fc."))
        .collect();
    let path = write("nofc", &tensors);
    let opts = LoadOptions::default().skip_prefix("fc.");
    let report = load_strict_report(&mut vs, &path, "", &opts).map_err(|e| e.to_string());
    assert_eq!(report.map(|r| r.loaded), Ok(5));
}

#[test]
fn unreadable_file_suggests_setup() {
    let (mut vs, _) = tiny();
    let err = load_strict_report(
        &mut vs,
        Path::new("/nonexistent/weights.safetensors"),
        "",
        &LoadOptions::default(),
    );
    let msg = err.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(
        msg.contains("/nonexistent/weights.safetensors") && msg.contains("scripts/setup.sh"),
        "{msg}"
    );
}
