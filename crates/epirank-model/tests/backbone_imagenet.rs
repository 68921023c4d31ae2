//! End-to-end check of the pretrained EfficientNet-Lite0 on real photos from
//! scikit-image's wheel: parity with PyTorch only proves the two
//! implementations agree; the ImageNet classifier shows the weights are used
//! the way they were trained (architecture, epsilon, activation, normalisation).
//!
//! Preprocessing: shorter side → 224 (bilinear), centre crop 224×224,
//! [`LITE0_MEAN`] / [`LITE0_STD`].
//!
//! Run: `cargo test -p epirank-model --test backbone_imagenet -- --nocapture`.

#[path = "backbone_support.rs"]
mod support;

use epirank_model::backbone::{normalize, Lite0Tap, LITE0_MEAN, LITE0_STD};
use image::imageops::FilterType;
use support::*;
use tch::Tensor;

/// Input side of the ImageNet check (Lite0's training resolution).
const SIDE: u32 = 224;
/// ImageNet class "tabby, tabby cat".
const TABBY: i64 = 281;
/// ImageNet class "espresso".
const ESPRESSO: i64 = 967;
/// ImageNet class "coffee mug".
const COFFEE_MUG: i64 = 504;

/// skimage/data/<name> → [1, 3, 224, 224] in [0, 1].
fn photo(name: &str) -> Tensor {
    let path = repo_root()
        .join(".venv/lib/python3.11/site-packages/skimage/data")
        .join(name);
    let img = image::open(&path)
        .unwrap_or_else(|e| panic!("cannot open {} ({e}): {SETUP_HINT}", path.display()))
        .to_rgb8();
    let (w, h) = img.dimensions();
    let scale = f64::from(SIDE) / f64::from(w.min(h));
    let (rw, rh) = (
        ((f64::from(w) * scale).round() as u32).max(SIDE),
        ((f64::from(h) * scale).round() as u32).max(SIDE),
    );
    let resized = image::imageops::resize(&img, rw, rh, FilterType::Triangle);
    let crop = image::imageops::crop_imm(&resized, (rw - SIDE) / 2, (rh - SIDE) / 2, SIDE, SIDE)
        .to_image();
    let hw = i64::from(SIDE);
    Tensor::from_slice(crop.as_raw())
        .view([hw, hw, 3])
        .permute([2, 0, 1])
        .unsqueeze(0)
        .to_kind(tch::Kind::Float)
        / 255.0
}

/// Lite0 top-5 ImageNet classes and softmax probabilities of a photo.
fn top5(name: &str) -> Vec<(i64, f64)> {
    let (_vs, model) = pretrained_lite0(Lite0Tap::Head);
    let x = normalize(&photo(name), LITE0_MEAN, LITE0_STD);
    let probs = tch::no_grad(|| model.classify(&x, false)).softmax(-1, tch::Kind::Float);
    let (p, i) = probs.topk(5, -1, true, true);
    let top: Vec<(i64, f64)> = (0..5)
        .map(|k| (i.int64_value(&[0, k]), p.double_value(&[0, k])))
        .collect();
    println!("{name}: top-5 (class, prob) = {top:.3?}");
    top
}

#[test]
fn lite0_chelsea_is_a_tabby_cat() {
    let top = top5("chelsea.png");
    assert!(
        top.iter().any(|&(c, _)| c == TABBY),
        "281 (tabby) not in top-5 {top:?}"
    );
}

#[test]
fn lite0_coffee_is_espresso_or_mug() {
    let top = top5("coffee.png");
    assert!(
        top.iter().any(|&(c, _)| c == ESPRESSO || c == COFFEE_MUG),
        "neither 967 (espresso) nor 504 (coffee mug) in top-5 {top:?}"
    );
}
