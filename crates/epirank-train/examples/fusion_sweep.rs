//! Diagnostic, not a selection tool: the validation and the test R@1 / mAP
//! of the fused score `cos / τ + w · logit` over a wide grid of `w` (finer
//! near 0 than `FUSION_WEIGHTS`), and of the logit alone, for an RRT
//! trained on a global model. Runs choose `w` on validation only; this
//! shows how much any `w` could have gained on test (the ceiling of the
//! fused row), and whether validation and test agree on it.
//!
//! ```text
//! cargo run --release -p epirank-train --example fusion_sweep -- \
//!     DATA CACHE_DIR GLOBAL_MODEL RRT_MODEL [--masked]
//! ```
//! e.g. `runs/co3d-retrieve-1000 runs/cache
//! runs/t1-1000bb/full/seed-0/global-trained/backbone-run/model.safetensors
//! runs/t1-1000bb/full/seed-0/rrt-frozen/run/model.safetensors`: a
//! dataset folder, the frozen-feature cache folder of `experiment table1`
//! (`runs/cache`), the global model the RRT reranks (its frozen maps go
//! through that model's backbone when it was finetuned) and the RRT
//! checkpoint. The validation split is the `cpu` preset's.
use std::path::PathBuf;

use anyhow::{bail, Result};
use epirank_model::model::RetrievalModel;
use epirank_train::evaluate::{rescore, Score, FUSION_WEIGHTS};
use epirank_train::experiment::{Globals, PresetName, SettingData, KS};
use tch::Device;

/// Steps below `FUSION_WEIGHTS`' smallest non-zero weight, added to it.
const FINER: [f64; 3] = [1.0 / 64.0, 1.0 / 32.0, 1.0 / 16.0];

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let masked = args.iter().any(|a| a == "--masked");
    let paths: Vec<PathBuf> = args
        .iter()
        .filter(|a| *a != "--masked")
        .map(PathBuf::from)
        .collect();
    let [data, cache, gpath, rpath] = paths.as_slice() else {
        bail!("usage: fusion_sweep DATA CACHE_DIR GLOBAL_MODEL RRT_MODEL [--masked]");
    };
    let preset = PresetName::Cpu.preset();
    let gm = RetrievalModel::load(gpath, Device::Cpu)?;
    let sd = SettingData::for_global(data, cache, masked, preset.val, &gm, gpath, Device::Cpu)?;
    let g = Globals::of(&gm, &sd);
    let m = RetrievalModel::load(rpath, Device::Cpu)?;
    let val = rescore(
        &m,
        &sd.val,
        &g.val,
        preset.k,
        Some(sd.val_queries),
        false,
        0,
    )?;
    let test = rescore(&m, &sd.test, &g.test, preset.k, None, false, 0)?;
    println!("| score | val R@1 | val mAP | test R@1 | test mAP |");
    println!("|---|---|---|---|---|");
    let mut weights: Vec<f64> = FUSION_WEIGHTS.iter().chain(&FINER).copied().collect();
    weights.sort_by(f64::total_cmp);
    let scores = weights
        .into_iter()
        .map(|w| (format!("fused, w {w}"), Score::Fused { w }))
        .chain([("logit".to_string(), Score::Logit)]);
    for (name, score) in scores {
        let v = val.metrics(&sd.val.labels, &KS, score)?;
        let t = test.metrics(&sd.test.labels, &KS, score)?;
        println!(
            "| {name} | {:.1} | {:.2} | {:.1} | {:.2} |",
            100.0 * v.r_at_k[0].1,
            100.0 * v.map,
            100.0 * t.r_at_k[0].1,
            100.0 * t.map
        );
    }
    Ok(())
}
