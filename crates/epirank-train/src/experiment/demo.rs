//! The demo: the paper's claim end to end on 2 CPU cores, on cached
//! frozen-backbone features. Generates the synthetic CO3D-Retrieve
//! benchmark, extracts the pretrained EfficientNet-Lite0 maps once, then
//! runs four Table 1 rows live with the `cpu` preset — the pretrained global
//! descriptor; a trained global head; an RRT trained without and with the
//! Epipolar Loss (same budget, same seed, λ the preset's), reranking each
//! query's global top-K — and evaluates the reranker the repository ships
//! ([`crate::shipped`]: trained beyond the demo's budget, on more training
//! instances of the same generation, never on these test instances) on the
//! same test split: its global ranking, its RRT alone and fused with the
//! global similarity. Writes `summary.json`, `table.md` and each row's
//! `metrics.json`. Re-running reuses every stage already done (synth,
//! manifests, caches, trained rows; an interrupted training resumes from
//! its last epoch).

use std::path::PathBuf;

use anyhow::{Context, Result};
use epirank_data::co3d_retrieve::{build_co3d_retrieve, Co3dRetrieveOptions};
use epirank_data::synth::{self, SynthParams};
use epirank_model::model::DEFAULT_IMAGE_SIZE;
use epirank_model::precision::Precision;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use tch::Device;

use super::{run_row, table1_markdown, Groups, Method, PresetName, SettingData};
use crate::output::{emit, write_atomic, write_json, Bar};
use crate::shipped::{check_test_split, shipped_rows};

/// What the demo runs.
/// The demo's RRT epochs unless told otherwise (the `cpu` preset trains 20).
pub const DEMO_RRT_EPOCHS: usize = 5;

#[derive(Debug, Clone)]
pub struct DemoConfig {
    /// Run directory.
    pub out: PathBuf,
    /// Instances per category of the synthetic benchmark (10 categories).
    pub instances_per_category: usize,
    /// Seed of data, initialisation and sampling.
    pub seed: u64,
    /// Epochs of each RRT (default [`DEMO_RRT_EPOCHS`]; the same for every RRT row).
    pub rrt_epochs: Option<usize>,
    /// The shipped reranker to evaluate beside the live rows, and whether
    /// it must be (`false`: skipped with a note when missing or trained
    /// on another test split's data).
    pub shipped: Option<PathBuf>,
    pub shipped_required: bool,
    pub device: Device,
}

/// The reranker the repository ships (`models/`, see its README there).
pub fn default_shipped() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/rrt-fused-synth1000.safetensors"
    ))
}

fn stage(name: &str) {
    emit(&format!("== {name}\n"));
}

/// Runs the demo into `cfg.out`; returns the table (markdown) it wrote to
/// `table.md`.
pub fn demo(cfg: &DemoConfig) -> Result<String> {
    let out = &cfg.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;

    stage("1/4 synthetic benchmark");
    let params = SynthParams {
        instances_per_category: cfg.instances_per_category,
        seed: cfg.seed,
        ..SynthParams::default()
    };
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("synth [{bar:30}] {pos}/{len} images {per_sec}")
            .expect("template"),
    );
    let root = out.join("synth");
    synth::generate(&params, &root, &Bar(bar.clone()))?;
    bar.finish_and_clear();

    stage("2/4 CO3D-Retrieve manifests");
    let ret = out.join("retrieve");
    if !ret.join("test.jsonl").is_file() {
        build_co3d_retrieve(
            &root,
            &ret,
            &Co3dRetrieveOptions {
                seed: cfg.seed,
                ..Default::default()
            },
            &mut |_, _| {},
        )?;
    }

    stage("3/4 frozen EfficientNet-Lite0 features (extracted once)");
    let mut preset = PresetName::Cpu.preset();
    // The backbone stage (about 20 min at 500 instances) does not fit the
    // demo's ten minutes: its rows train the heads on the ImageNet maps.
    preset.train_backbone = false;
    let sd = SettingData::load(
        &ret,
        &out.join("cache"),
        false,
        preset.val,
        DEFAULT_IMAGE_SIZE,
        cfg.device,
    )?;

    // A shipped reranker made for another test split is refused before
    // anything trains (or skipped with a note when it was not asked for).
    let shipped = match &cfg.shipped {
        Some(p) => {
            let ok = if p.is_file() {
                check_test_split(&sd, p).map(|_| ())
            } else {
                Err(anyhow::anyhow!("{} not found", p.display()))
            };
            match ok {
                Ok(()) => Some(p.clone()),
                Err(e) if !cfg.shipped_required => {
                    emit(&format!("shipped reranker skipped: {e:#}\n"));
                    None
                }
                Err(e) => return Err(e),
            }
        }
        None => None,
    };

    stage("4/4 Table 1 rows on the cached features (cpu preset), then the shipped reranker");
    // The demo's budget: 5 RRT epochs (the preset's 20 would take it past
    // ten minutes), in fp32 like the run its README table comes from.
    preset.override_rrt(
        Some(cfg.rrt_epochs.unwrap_or(DEMO_RRT_EPOCHS)),
        Some(Precision::Fp32),
    );
    // One λ, the preset's (Table 1 chooses it on validation among three).
    preset.lambdas = vec![preset.rrt.lambda];
    let group = out.join("rows").join(format!("seed-{}", cfg.seed));
    let mut rows = Vec::new();
    let mut groups = Groups::default();
    for m in [
        Method::GlobalPretrained,
        Method::GlobalTrained,
        Method::RrtFrozen,
        Method::RrtEpi,
    ] {
        let mut r = run_row(&mut groups, &sd, &preset, m, cfg.seed, &group)?;
        if m == Method::GlobalPretrained {
            r["wall_s"] = json!(r["wall_s"].as_f64().unwrap_or(0.0) + sd.extract_s);
        }
        rows.push(r);
    }
    if let Some(path) = &shipped {
        emit(&format!("== shipped reranker {}\n", path.display()));
        rows.extend(shipped_rows(
            &sd,
            path,
            preset.k,
            preset.agreement_pairs,
            cfg.seed,
        )?);
    }
    let summary = json!({ "rows": rows, "preset": preset.name });
    write_json(&out.join("summary.json"), &summary)?;
    let t = table1_markdown(&rows, &["full"], &[cfg.seed]);
    write_atomic(&out.join("table.md"), t.as_bytes())?;
    Ok(t)
}
