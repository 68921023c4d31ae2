//! Parity of the Rust backbones with their PyTorch references in
//! `scripts/parity/backbones.py` (eval mode, CPU, float32).
//!
//! Tolerance: max |rust − torch| ≤ 1e-4 · max(1, max |torch|) — absolute 1e-4
//! for O(1) outputs, relative for larger ones (random-weight ResNet-50
//! logits). Both sides call the same libtorch kernels, so the differences are
//! float32 summation-order noise (≈1e-6 relative); a wrong layer, padding,
//! epsilon or activation gives errors of order 1e-2 or more.
//!
//! Fixtures: Lite0 (real weights from `bash scripts/setup.sh`) is checked in at
//! `tests/fixtures/backbones/lite0.safetensors` (regenerate:
//! `.venv/bin/python scripts/parity/backbones.py --which lite0 --out crates/epirank-model/tests/fixtures/backbones`);
//! ResNet-50's random weights (~100 MB) are generated on first run into
//! `target/parity-fixtures/resnet50/`.

#[path = "backbone_support.rs"]
mod support;

use epirank_model::backbone::{normalize, Backbone, BackboneKind, Lite0Tap, LITE0_MEAN, LITE0_STD};
use epirank_model::weights::{load_strict_report, LoadOptions};
use support::*;
use tch::{nn::VarStore, Device, Kind, Tensor};

/// Relative tolerance (see the module doc).
const TOL: f64 = 1e-4;

fn check(name: &str, rust: &Tensor, torch: &Tensor) {
    let diff = max_abs_diff(rust, torch);
    let bound = TOL * max_abs(torch).max(1.0);
    println!(
        "{name}: max |diff| = {diff:.3e} (max |ref| = {:.3e}, bound {bound:.1e})",
        max_abs(torch)
    );
    assert!(
        diff <= bound,
        "{name}: max |rust − torch| = {diff:e} > {bound:e}"
    );
}

fn lite0_fixture() -> std::collections::HashMap<String, Tensor> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/backbones/lite0.safetensors");
    read_fixture(&path)
}

#[test]
fn lite0_small_input_matches_pytorch() {
    let fx = lite0_fixture();
    let (_vs, model) = pretrained_lite0(Lite0Tap::Head);
    let x = get(&fx, "small_input");
    let maps = tch::no_grad(|| model.maps(x, false));
    check("lite0 small blocks", &maps.blocks, get(&fx, "small_blocks"));
    check("lite0 small head", &maps.head, get(&fx, "small_head"));
    let logits = tch::no_grad(|| model.logits(&maps.head, false));
    check("lite0 small logits", &logits, get(&fx, "small_logits"));
}

/// The fixture's photo, normalised: [224,224,3] u8 → [1,3,224,224] in
/// [0,1], as the script's `normalise`, then Lite0's mean and std.
fn chelsea_input(fx: &std::collections::HashMap<String, Tensor>) -> Tensor {
    let rgb = get(fx, "chelsea_rgb")
        .permute([2, 0, 1])
        .unsqueeze(0)
        .to_kind(Kind::Float)
        / 255.0;
    normalize(&rgb, LITE0_MEAN, LITE0_STD)
}

#[test]
fn lite0_chelsea_matches_pytorch() {
    let fx = lite0_fixture();
    let (_vs, model) = pretrained_lite0(Lite0Tap::Blocks);
    let x = chelsea_input(&fx);
    let maps = tch::no_grad(|| model.maps(&x, false));
    assert_eq!(maps.blocks.size(), [1, 320, 7, 7]);
    assert_eq!(maps.head.size(), [1, 1280, 7, 7]);
    check(
        "lite0 chelsea blocks",
        &maps.blocks,
        get(&fx, "chelsea_blocks"),
    );
    check("lite0 chelsea head", &maps.head, get(&fx, "chelsea_head"));
    let tapped = tch::no_grad(|| model.forward_t(&x, false));
    assert_eq!(
        max_abs_diff(&tapped, &maps.blocks),
        0.0,
        "forward_t must return the Blocks tap"
    );
    let logits = tch::no_grad(|| model.classify(&x, false));
    check("lite0 chelsea logits", &logits, get(&fx, "chelsea_logits"));
}

/// The fused inference path (BatchNorm folded, channels-last; issue #13)
/// against PyTorch and against the plain eval forward, for both taps and on
/// a non-square size whose stride-2 convolutions pad asymmetrically.
#[test]
fn lite0_fused_matches_pytorch_and_the_eval_forward() {
    let fx = lite0_fixture();
    let x = chelsea_input(&fx);
    for (tap, want) in [
        (Lite0Tap::Blocks, "chelsea_blocks"),
        (Lite0Tap::Head, "chelsea_head"),
    ] {
        let (_vs, model) = pretrained_lite0(tap);
        let fused = model.fused();
        let got = fused.forward(&x);
        check(&format!("fused {tap:?}"), &got, get(&fx, want));
        assert!(got.is_contiguous());
        // Another size, a batch of two different images.
        let y = Tensor::cat(
            &[
                x.narrow(2, 0, 200).narrow(3, 0, 168),
                x.narrow(2, 24, 200).narrow(3, 56, 168),
            ],
            0,
        );
        let plain = tch::no_grad(|| model.forward_t(&y, false));
        let f = fused.forward(&y);
        assert_eq!(f.size(), plain.size());
        check(&format!("fused {tap:?} 200×168"), &f, &plain);
    }
}

#[test]
fn resnet50_random_weights_match_pytorch() {
    let dir = generated_fixture("resnet50");
    let mut vs = VarStore::new(Device::Cpu);
    let backbone = Backbone::new(vs.root(), BackboneKind::ResNet50);
    let weights = dir.join("weights.safetensors");
    let report = match load_strict_report(&mut vs, &weights, "", &LoadOptions::default()) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    };
    // 161 parameters + 106 BatchNorm running stats (53 BN layers × 2).
    assert_eq!(report.loaded, 267, "{report:?}");
    let io = read_fixture(&dir.join("io.safetensors"));
    let x = get(&io, "input");
    let map = tch::no_grad(|| backbone.features(x, false));
    assert_eq!(map.size(), [2, 2048, 2, 3]);
    check("resnet50 layer4", &map, get(&io, "layer4"));
    let Backbone::ResNet50(model) = &backbone else {
        unreachable!()
    };
    let logits = tch::no_grad(|| model.logits(&map));
    check("resnet50 logits", &logits, get(&io, "logits"));
}
