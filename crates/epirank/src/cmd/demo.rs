//! `epirank demo`: the paper's claim end to end on 2 CPU cores, on cached
//! frozen-backbone features. Generates a small synthetic CO3D-Retrieve,
//! extracts the pretrained EfficientNet-Lite0 maps once, then evaluates:
//! the pretrained global descriptor; a trained global head; an RRT trained
//! without and with the Epipolar Loss (same budget, same seed), reranking
//! each query's global top-K. Prints the table, writes `summary.json`,
//! `table.md` and each row's `metrics.json`. Re-running reuses every stage
//! already done (synth, manifests, caches, trained models).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use epirank_data::co3d_retrieve::{build_co3d_retrieve, Co3dRetrieveOptions};
use epirank_data::manifest::Manifest;
use epirank_data::synth::{self, SynthParams};
use epirank_model::model::{ModelConfig, RetrievalModel};
use epirank_retrieval::Metrics;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Value};

use crate::cmd::extract::{extract, lite0_weights, ExtractArgs};
use crate::cmd::synth::Bar;
use crate::device::DeviceOpts;
use crate::output::{emit, write_atomic};
use crate::train::*;

#[derive(Args)]
pub struct DemoArgs {
    /// Run directory.
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// Instances per category of the synthetic benchmark (10 categories).
    #[arg(long, default_value_t = 12)]
    instances_per_category: usize,
    /// Seed of data, initialisation and sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Epochs of the global head.
    #[arg(long, default_value_t = 60)]
    global_epochs: usize,
    /// Epochs of each RRT (the same for every RRT row).
    #[arg(long, default_value_t = 12)]
    rrt_epochs: usize,
    /// Learning rate of the RRT (Adam).
    #[arg(long, default_value_t = 3e-4)]
    rrt_lr: f64,
    /// Candidates reranked per query.
    #[arg(long, default_value_t = 20)]
    k: usize,
    /// Weight λ of the epipolar term (2e-4 ≈ one per-cell mean at s = 7).
    #[arg(long, default_value_t = 2e-4)]
    lambda: f64,
    #[command(flatten)]
    device: DeviceOpts,
}

const KS: [usize; 3] = [1, 10, 50];

fn row(method: &str, seed: u64, m: &Metrics, agreement: Option<(f64, f64)>, wall: f64) -> Value {
    let mut r = crate::cmd::eval::metrics_json(m);
    r["method"] = json!(method);
    r["setting"] = json!("full");
    r["seed"] = json!(seed);
    r["epipolar_agreement"] = json!(agreement.map(|a| 100.0 * a.0));
    r["chance_agreement"] = json!(agreement.map(|a| 100.0 * a.1));
    r["wall_s"] = json!(wall);
    r
}

fn table(rows: &[Value]) -> String {
    let mut s = String::from("| method | R@1 | R@10 | R@50 | mAP | attention on epipolar cells (chance) | wall s |\n|---|---|---|---|---|---|---|\n");
    for r in rows {
        let f = |k: &str| r[k].as_f64().map_or("–".into(), |v| format!("{v:.2}"));
        let agree = match (
            r["epipolar_agreement"].as_f64(),
            r["chance_agreement"].as_f64(),
        ) {
            (Some(a), Some(c)) => format!("{a:.1} % ({c:.1} %)"),
            _ => "–".into(),
        };
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {:.0} |\n",
            r["method"].as_str().unwrap_or("?"),
            f("R@1"),
            f("R@10"),
            f("R@50"),
            f("mAP"),
            agree,
            r["wall_s"].as_f64().unwrap_or(0.0)
        );
    }
    s
}

fn stage(name: &str) {
    emit(&format!("== {name}\n"));
}

fn cache_args(manifest: &Path, out: &Path, device: &DeviceOpts) -> ExtractArgs {
    ExtractArgs {
        manifest: manifest.to_path_buf(),
        model: "pretrained".into(),
        out: out.to_path_buf(),
        size: 224,
        masked: false,
        local: true,
        batch: 32,
        skip_bad: false,
        chunk: 256,
        stop_after_chunks: None,
        device: device.clone(),
    }
}

pub fn run(args: DemoArgs) -> Result<()> {
    let t_all = Instant::now();
    let device = args.device.resolve()?;
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;

    stage("1/6 synthetic benchmark");
    let params = SynthParams {
        instances_per_category: args.instances_per_category,
        seed: args.seed,
        ..SynthParams::default()
    };
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("synth [{bar:30}] {pos}/{len} images {per_sec}")
            .expect("template"),
    );
    let root = out.join("synth");
    synth::generate(&params, &root, &Bar(bar.clone()))?;
    bar.finish_and_clear();

    stage("2/6 CO3D-Retrieve manifests");
    let ret = out.join("retrieve");
    if !ret.join("test.jsonl").is_file() {
        build_co3d_retrieve(
            &root,
            &ret,
            &Co3dRetrieveOptions {
                seed: args.seed,
                categories: vec![],
            },
            &mut |_, _| {},
        )?;
    }
    let (train_m, test_m) = (ret.join("train.jsonl"), ret.join("test.jsonl"));

    stage("3/6 frozen EfficientNet-Lite0 features (extracted once)");
    let cache_dir = out.join("cache");
    let (train_s, test_s) = (
        cache_dir.join("train.safetensors"),
        cache_dir.join("test.safetensors"),
    );
    let t0 = Instant::now();
    extract(&cache_args(&train_m, &train_s, &args.device))?;
    extract(&cache_args(&test_m, &test_s, &args.device))?;
    let extract_s = t0.elapsed().as_secs_f64();
    let (train_manifest, test_manifest) = (
        Manifest::read(&train_m, None)?,
        Manifest::read(&test_m, None)?,
    );
    let train = FeatureCache::load(&train_manifest, &train_s, device)?;
    let test = FeatureCache::load(&test_manifest, &test_s, device)?;

    let mut rows = Vec::new();
    stage("4/6 global descriptors: pretrained, then a trained head");
    let pre = epirank_retrieval::store::read_global(&test_s)?;
    let pm = epirank_retrieval::evaluate_descriptors(&pre.data, pre.dim, &test.labels, &KS)?;
    rows.push(row("global-pretrained", args.seed, &pm, None, extract_s));

    tch::manual_seed(args.seed as i64);
    let models = out.join("models");
    let gpath = models.join("global.safetensors");
    let t0 = Instant::now();
    let mut base = if gpath.is_file() {
        RetrievalModel::load(&gpath, device)?
    } else {
        let mut m = RetrievalModel::new(ModelConfig::default(), device);
        m.load_backbone(&lite0_weights()?)?;
        let o = GlobalOptions {
            epochs: args.global_epochs,
            instances_per_batch: 32,
            lr: 1e-3,
            seed: args.seed,
        };
        let bar = ProgressBar::new(o.epochs as u64).with_style(
            ProgressStyle::with_template("global head [{bar:30}] epoch {pos}/{len} {msg}")
                .expect("template"),
        );
        let hist = train_global(&mut m, &train, &o, |e, l| {
            bar.set_position(e as u64 + 1);
            bar.set_message(format!("contrastive loss {l:.4}"));
        })?;
        bar.finish_and_clear();
        m.save(
            &gpath,
            json!({"stage": "global", "options": o, "loss": hist}),
        )?;
        m
    };
    let gtest = global_descriptors(&base, &test);
    let gtrain = global_descriptors(&base, &train);
    let gv = Vec::<f32>::try_from(gtest.to_device(tch::Device::Cpu).flatten(0, -1))?;
    let gm = epirank_retrieval::evaluate_descriptors(&gv, 128, &test.labels, &KS)?;
    rows.push(row(
        "global-trained",
        args.seed,
        &gm,
        None,
        t0.elapsed().as_secs_f64(),
    ));

    for (method, epi) in [("rrt-frozen", EpiLoss::None), ("rrt-epi", EpiLoss::Epi)] {
        stage(&format!(
            "{}/6 {method}: RRT on the frozen features, reranking the global top-{}",
            if epi == EpiLoss::None { 5 } else { 6 },
            args.k
        ));
        let t0 = Instant::now();
        let path = models.join(format!("{method}.safetensors"));
        let model = if path.is_file() {
            RetrievalModel::load(&path, device)?
        } else {
            tch::manual_seed(args.seed as i64);
            let mut m = RetrievalModel::load(&gpath, device)?;
            let o = RerankOptions {
                epochs: args.rrt_epochs,
                batch: 32,
                lr: args.rrt_lr,
                seed: args.seed,
                hard_negative_k: 100,
                epi,
                lambda: args.lambda,
            };
            let bar = ProgressBar::new(o.epochs as u64).with_style(
                ProgressStyle::with_template("{prefix} [{bar:30}] epoch {pos}/{len} {msg}")
                    .expect("template"),
            );
            bar.set_prefix(method.to_string());
            let hist = train_rerank(&mut m, &train, &gtrain, &o, |e, lm, le| {
                bar.set_position(e as u64 + 1);
                bar.set_message(format!("match {lm:.4} epipolar {le:.1}"));
            })?;
            bar.finish_and_clear();
            m.save(&path, json!({"stage": method, "options": o, "loss": hist}))?;
            m
        };
        let (_, rm) = evaluate_reranking(&model, &test, &gtest, args.k, &KS)?;
        let agree = attention_agreement(&model, &test, 200, args.seed)?;
        rows.push(row(
            method,
            args.seed,
            &rm,
            agree,
            t0.elapsed().as_secs_f64(),
        ));
        base = model;
    }
    drop(base);
    let summary = json!({ "rows": rows });
    write_atomic(
        &out.join("summary.json"),
        (serde_json::to_string_pretty(&summary)? + "\n").as_bytes(),
    )?;
    let t = table(&rows);
    write_atomic(&out.join("table.md"), t.as_bytes())?;
    emit(&format!(
        "\n{t}\nresults: {}/summary.json, {}/table.md ({:.0} s in all)\n",
        out.display(),
        out.display(),
        t_all.elapsed().as_secs_f64()
    ));
    Ok(())
}
