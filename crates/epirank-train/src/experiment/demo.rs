//! The demo: the paper's claim end to end on 2 CPU cores, on cached
//! frozen-backbone features. Generates a small synthetic CO3D-Retrieve,
//! extracts the pretrained EfficientNet-Lite0 maps once, then runs five
//! Table 1 rows with the `cpu` preset: the pretrained global descriptor; a
//! trained global head; an RRT trained without and with the Epipolar Loss
//! (same budget, same seed), reranking each query's global top-K; and the
//! RRT fused with the global similarity (`rrt-fused`, chosen on validation). Writes
//! `summary.json`, `table.md` and each row's `metrics.json`. Re-running
//! reuses every stage already done (synth, manifests, caches, trained rows;
//! an interrupted training resumes from its last epoch).

use std::path::PathBuf;

use anyhow::{Context, Result};
use epirank_data::co3d_retrieve::{build_co3d_retrieve, Co3dRetrieveOptions};
use epirank_data::synth::{self, SynthParams};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use tch::Device;

use super::{run_row, table1_markdown, Method, PresetName, SettingData};
use crate::output::{emit, write_atomic, write_json, Bar};

/// What the demo runs.
#[derive(Debug, Clone)]
pub struct DemoConfig {
    /// Run directory.
    pub out: PathBuf,
    /// Instances per category of the synthetic benchmark (10 categories).
    pub instances_per_category: usize,
    /// Seed of data, initialisation and sampling.
    pub seed: u64,
    /// Epochs of each RRT (default: the cpu preset's; the same for every RRT row).
    pub rrt_epochs: Option<usize>,
    pub device: Device,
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
    let sd = SettingData::load(&ret, &out.join("cache"), false, preset.val, cfg.device)?;

    stage("4/4 Table 1 rows on the cached features (cpu preset)");
    if let Some(e) = cfg.rrt_epochs {
        preset.rrt.epochs = e;
    }
    let group = out.join("rows").join(format!("seed-{}", cfg.seed));
    let mut rows = Vec::new();
    for m in [
        Method::GlobalPretrained,
        Method::GlobalTrained,
        Method::RrtFrozen,
        Method::RrtEpi,
        Method::RrtFused,
    ] {
        let mut r = run_row(&sd, &preset, m, cfg.seed, &group)?;
        if m == Method::GlobalPretrained {
            r["wall_s"] = json!(r["wall_s"].as_f64().unwrap_or(0.0) + sd.extract_s);
        }
        rows.push(r);
    }
    let summary = json!({ "rows": rows, "preset": preset.name });
    write_json(&out.join("summary.json"), &summary)?;
    let t = table1_markdown(&rows, &["full"], 1);
    write_atomic(&out.join("table.md"), t.as_bytes())?;
    Ok(t)
}
