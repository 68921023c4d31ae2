//! The Table 1 experiment (`epirank experiment table1`), the training
//! commands (`epirank train global|rerank`) and the demo share this code:
//! presets, the frozen-feature caches of a dataset, and one function per
//! Table 1 row that trains (in a resumable run folder) and evaluates it.
//!
//! Rows (paper Table 1; `summary.json` names):
//! - `global-pretrained`: the frozen ImageNet backbone's pooled map;
//! - `global-trained`: the global head trained with the contrastive loss;
//! - `rrt-frozen`: RRT + local head on the frozen backbone (cached maps);
//! - `rrt-finetune`: from `rrt-frozen`, backbone + local head + RRT on
//!   augmented images, guides following each crop and flip;
//! - `rrt-epe-oracle`: RRT with the Epipolar Positional Encoding of the true
//!   F for matching pairs and a random F otherwise, at training and at test
//!   time — an oracle upper bound, not the paper's EPE row;
//! - `rrt-epi`, `rrt-maxepi`: RRT with λ·L_EPI or λ·L_MaxEPI.
//!
//! Every RRT row reranks the same candidate lists (the global top-K of the
//! row group's `global-trained` model) and the frozen-backbone RRT rows
//! have equal budgets (epochs, batch, optimiser).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use epirank_data::manifest::Manifest;
use epirank_data::pipeline::Normalization;
use epirank_geometry::GuideRule;
use epirank_model::model::{ModelConfig, RetrievalModel};
use epirank_retrieval::Metrics;
use serde::Serialize;
use serde_json::{json, Value};
use tch::Device;

use crate::cmd::extract::{extract, lite0_weights, ExtractArgs};
use crate::device::DeviceOpts;
use crate::optim::{OptimSpec, Rule};
use crate::output::{emit, write_atomic};
use crate::run::{fit, FitSpec, RunDir};
use crate::train::*;

/// Recall levels of every table.
pub const KS: [usize; 3] = [1, 10, 50];

// ---------------------------------------------------------------- presets

/// Everything a Table 1 run trains with.
#[derive(Debug, Clone, Serialize)]
pub struct Preset {
    pub name: String,
    pub global: GlobalConfig,
    /// The frozen-backbone RRT (no epipolar term; the rows set it).
    pub rrt: RerankConfig,
    /// The finetune stage from the frozen RRT.
    pub finetune: RerankConfig,
    /// Candidates reranked per query.
    pub k: usize,
    /// Held-out matching pairs for the attention–epipolar agreement.
    pub agreement_pairs: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
pub enum PresetName {
    /// Appendix C: global Adam 1e-4 ×0.1/20 epochs, 50 epochs; RRT SGD 5e-5
    /// ×0.1 over 40 epochs; with L_EPI 20 + 20 epochs at 1e-6.
    PaperCo3d,
    /// The RRT recipe for SOP: SGD Nesterov 0.9, lr 1e-3, wd 4e-4; L_EPI 40
    /// epochs at a constant 1e-4.
    PaperSop,
    /// Small and fast for 2 CPU cores (the demo and the README's Table 1).
    Cpu,
}

fn sgd(lr: f64, wd: f64, decay_every: usize) -> OptimSpec {
    OptimSpec {
        rule: Rule::SGD_NESTEROV,
        lr,
        weight_decay: wd,
        warmup_steps: 0,
        decay_every,
        gamma: if decay_every > 0 { 0.1 } else { 1.0 },
        smooth_decay: true,
        clip_norm: None,
    }
}

fn rrt_base(epochs: usize, batch: usize, optim: OptimSpec) -> RerankConfig {
    RerankConfig {
        stage: Stage::Frozen,
        epochs,
        batch,
        optim,
        hard_negative_k: 100,
        epi: EpiLoss::None,
        lambda: 1.0,
        epi_from_epoch: 0,
        epi_lr: None,
        epe: false,
        guide: GuideRule::Band,
        max_steps_per_epoch: None,
    }
}

impl PresetName {
    pub fn preset(self) -> Preset {
        match self {
            PresetName::PaperCo3d => {
                let rrt = RerankConfig {
                    epi_from_epoch: 20,
                    epi_lr: Some(1e-6),
                    ..rrt_base(40, 32, sgd(5e-5, 4e-4, 40))
                };
                Preset {
                    name: "paper-co3d".into(),
                    global: GlobalConfig {
                        epochs: 50,
                        instances_per_batch: 400,
                        optim: OptimSpec {
                            rule: Rule::ADAM,
                            lr: 1e-4,
                            weight_decay: 0.0,
                            warmup_steps: 0,
                            decay_every: 20,
                            gamma: 0.1,
                            smooth_decay: true,
                            clip_norm: None,
                        },
                    },
                    finetune: RerankConfig {
                        stage: Stage::Finetune,
                        ..rrt.clone()
                    },
                    rrt,
                    k: 100,
                    agreement_pairs: 500,
                }
            }
            PresetName::PaperSop => {
                let rrt = RerankConfig {
                    epi_from_epoch: 0,
                    epi_lr: Some(1e-4),
                    ..rrt_base(100, 32, sgd(1e-3, 4e-4, 0))
                };
                Preset {
                    name: "paper-sop".into(),
                    global: GlobalConfig {
                        epochs: 100,
                        instances_per_batch: 400,
                        optim: sgd(1e-3, 4e-4, 0),
                    },
                    finetune: RerankConfig {
                        stage: Stage::Finetune,
                        ..rrt.clone()
                    },
                    rrt,
                    k: 100,
                    agreement_pairs: 500,
                }
            }
            PresetName::Cpu => {
                // Found by a probe on the demo's caches: post-norm RRT needs a
                // short warm-up and clipping (Adam 1e-3 without them
                // collapses to a constant logit; 3e-4 without warm-up stalls
                // at chance for most of the budget).
                let adam = |lr: f64, warmup: usize, decay_every: usize| OptimSpec {
                    rule: Rule::ADAM,
                    lr,
                    weight_decay: 0.0,
                    warmup_steps: warmup,
                    decay_every,
                    gamma: if decay_every > 0 { 0.1 } else { 1.0 },
                    smooth_decay: true,
                    clip_norm: Some(1.0),
                };
                let rrt = RerankConfig {
                    lambda: 2e-4,
                    ..rrt_base(5, 16, adam(3e-4, 40, 5))
                };
                Preset {
                    name: "cpu".into(),
                    global: GlobalConfig {
                        epochs: 60,
                        instances_per_batch: 32,
                        optim: OptimSpec {
                            clip_norm: None,
                            ..adam(1e-3, 0, 0)
                        },
                    },
                    finetune: RerankConfig {
                        stage: Stage::Finetune,
                        epochs: 1,
                        batch: 8,
                        max_steps_per_epoch: Some(20),
                        optim: adam(1e-5, 0, 0),
                        ..rrt.clone()
                    },
                    rrt,
                    k: 10,
                    agreement_pairs: 200,
                }
            }
        }
    }
}

// ---------------------------------------------------------------- data

/// A dataset folder (train.jsonl, test.jsonl) in one setting, with the
/// frozen-backbone caches of both splits.
pub struct SettingData {
    pub setting: &'static str,
    pub masked: bool,
    pub train_manifest: Manifest,
    pub test_manifest: Manifest,
    pub train: FeatureCache,
    pub test: FeatureCache,
    pub test_store: PathBuf,
    /// Seconds spent extracting caches in this invocation.
    pub extract_s: f64,
}

fn cache_path(cache_dir: &Path, split: &str, m: &Manifest, masked: bool) -> PathBuf {
    cache_dir.join(format!(
        "{split}-{}{}.safetensors",
        &m.hash[..12],
        if masked { "-masked" } else { "" }
    ))
}

impl SettingData {
    /// Reads `data/{train,test}.jsonl` and extracts (or reuses) their
    /// pretrained Lite0 caches in `cache_dir`.
    pub fn load(data: &Path, cache_dir: &Path, masked: bool, dev: &DeviceOpts) -> Result<Self> {
        let device = dev.resolve()?;
        let (trp, tep) = (data.join("train.jsonl"), data.join("test.jsonl"));
        for p in [&trp, &tep] {
            if !p.is_file() {
                bail!(
                    "{} not found: --data must be a folder made by `epirank dataset co3d-retrieve` (train.jsonl, test.jsonl)",
                    p.display()
                );
            }
        }
        let train_manifest = Manifest::read(&trp, None)?;
        let test_manifest = Manifest::read(&tep, None)?;
        let t0 = Instant::now();
        let mut stores = Vec::new();
        for (m, path, split) in [
            (&train_manifest, &trp, "train"),
            (&test_manifest, &tep, "test"),
        ] {
            let out = cache_path(cache_dir, split, m, masked);
            extract(&ExtractArgs {
                manifest: path.clone(),
                model: "pretrained".into(),
                out: out.clone(),
                size: 224,
                masked,
                local: true,
                batch: 32,
                skip_bad: false,
                chunk: 256,
                stop_after_chunks: None,
                device: dev.clone(),
            })?;
            stores.push(out);
        }
        let extract_s = t0.elapsed().as_secs_f64();
        let train = FeatureCache::load(&train_manifest, &stores[0], device)?;
        let test = FeatureCache::load(&test_manifest, &stores[1], device)?;
        Ok(Self {
            setting: if masked { "masked" } else { "full" },
            masked,
            train_manifest,
            test_manifest,
            train,
            test,
            test_store: stores[1].clone(),
            extract_s,
        })
    }

    fn device(&self) -> Device {
        self.train.maps.device()
    }

    /// What a run's config records about the data.
    fn describe(&self) -> Value {
        json!({
            "setting": self.setting,
            "train_manifest": self.train_manifest.source,
            "train_hash": self.train_manifest.hash,
            "test_hash": self.test_manifest.hash,
        })
    }
}

// ---------------------------------------------------------------- rows

/// The rows of Table 1, in the paper's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    GlobalPretrained,
    GlobalTrained,
    RrtFrozen,
    RrtFinetune,
    RrtEpeOracle,
    RrtEpi,
    RrtMaxepi,
}

impl Method {
    pub const ALL: [Method; 7] = [
        Method::GlobalPretrained,
        Method::GlobalTrained,
        Method::RrtFrozen,
        Method::RrtFinetune,
        Method::RrtEpeOracle,
        Method::RrtEpi,
        Method::RrtMaxepi,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Method::GlobalPretrained => "global-pretrained",
            Method::GlobalTrained => "global-trained",
            Method::RrtFrozen => "rrt-frozen",
            Method::RrtFinetune => "rrt-finetune",
            Method::RrtEpeOracle => "rrt-epe-oracle",
            Method::RrtEpi => "rrt-epi",
            Method::RrtMaxepi => "rrt-maxepi",
        }
    }

    /// The label of the paper's Table 1 row.
    pub fn label(self) -> &'static str {
        match self {
            Method::GlobalPretrained => "Lite0 (pretrained, global)",
            Method::GlobalTrained => "Lite0 (trained, global)",
            Method::RrtFrozen => "RRT + Lite0 (frozen)",
            Method::RrtFinetune => "RRT + Lite0 (finetune)",
            Method::RrtEpeOracle => "RRT w/ EPE (oracle F, upper bound)",
            Method::RrtEpi => "RRT w/ Epipolar Loss",
            Method::RrtMaxepi => "RRT w/ Max-Epipolar Loss",
        }
    }

    /// The RRT configuration of this row from the preset's.
    fn rrt_config(self, p: &Preset) -> Option<RerankConfig> {
        let base = p.rrt.clone();
        let plain = RerankConfig {
            epi_from_epoch: 0,
            epi_lr: None,
            ..base.clone()
        };
        match self {
            Method::GlobalPretrained | Method::GlobalTrained => None,
            Method::RrtFrozen => Some(plain),
            Method::RrtFinetune => Some(RerankConfig {
                epi_from_epoch: 0,
                epi_lr: None,
                ..p.finetune.clone()
            }),
            Method::RrtEpeOracle => Some(RerankConfig { epe: true, ..plain }),
            Method::RrtEpi => Some(RerankConfig {
                epi: EpiLoss::Epi,
                ..base
            }),
            Method::RrtMaxepi => Some(RerankConfig {
                epi: EpiLoss::MaxEpi,
                ..base
            }),
        }
    }
}

/// One row's result in the `summary.json` schema.
fn row_json(
    method: Method,
    setting: &str,
    seed: u64,
    m: &Metrics,
    agreement: Option<(f64, f64)>,
    wall: f64,
) -> Value {
    let mut r = crate::cmd::eval::metrics_json(m);
    r["method"] = json!(method.name());
    r["setting"] = json!(setting);
    r["seed"] = json!(seed);
    r["epipolar_agreement"] = json!(agreement.map(|a| 100.0 * a.0));
    r["chance_agreement"] = json!(agreement.map(|a| 100.0 * a.1));
    r["wall_s"] = json!(wall);
    r
}

/// Seconds of training recorded in a run's log (survives resumes).
fn logged_seconds(run: &RunDir) -> f64 {
    run.log()
        .unwrap_or_default()
        .iter()
        .filter_map(|r| r["wall_s"].as_f64())
        .sum()
}

/// Trains (or resumes, or loads) the global head of a row group.
pub fn global_model(
    sd: &SettingData,
    preset: &Preset,
    cfg: &GlobalConfig,
    seed: u64,
    dir: &Path,
    stop_after: Option<usize>,
) -> Result<(RetrievalModel, RunDir)> {
    let run = RunDir::open(
        dir,
        &json!({
            "stage": "global",
            "preset": preset.name,
            "config": cfg,
            "seed": seed,
            "data": sd.describe(),
        }),
    )?;
    tch::manual_seed(seed as i64);
    let mut m = RetrievalModel::new(ModelConfig::default(), sd.device());
    m.load_backbone(&lite0_weights()?)?;
    let mut task = GlobalTask::new(&sd.train, cfg.instances_per_batch)?;
    let spec = FitSpec {
        epochs: cfg.epochs,
        seed,
        optim: cfg.optim.clone(),
        trainable: vec!["remap.".into()],
        stop_after,
    };
    fit(
        &run,
        &mut m,
        &mut task,
        &spec,
        &format!("global-trained {} seed {seed}", sd.setting),
    )?;
    Ok((m, run))
}

/// Trains (or resumes, or loads) an RRT stage from `init`.
#[allow(clippy::too_many_arguments)]
pub fn rrt_model(
    sd: &SettingData,
    preset: &Preset,
    cfg: &RerankConfig,
    init: &Path,
    global_train: &tch::Tensor,
    seed: u64,
    dir: &Path,
    label: &str,
    stop_after: Option<usize>,
) -> Result<(RetrievalModel, RunDir)> {
    let run = RunDir::open(
        dir,
        &json!({
            "stage": "rerank",
            "preset": preset.name,
            "config": cfg,
            "init": init,
            "seed": seed,
            "data": sd.describe(),
        }),
    )?;
    tch::manual_seed(seed as i64);
    let mut m = RetrievalModel::load(init, sd.device())
        .with_context(|| format!("loading the initial model {}", init.display()))?;
    let images = (cfg.stage == Stage::Finetune).then(|| {
        let (mean, std) = m.config.backbone.mean_std();
        ImageSource {
            manifest: &sd.train_manifest,
            masked: sd.masked,
            norm: Normalization {
                mean: mean.map(|v| v as f32),
                std: std.map(|v| v as f32),
            },
            size: m.config.image_size,
        }
    });
    let mut task = RerankTask::new(cfg.clone(), &sd.train, global_train, images)?;
    let spec = FitSpec {
        epochs: cfg.epochs,
        seed,
        optim: cfg.optim.clone(),
        trainable: trainable(cfg.stage),
        stop_after,
    };
    fit(&run, &mut m, &mut task, &spec, label)?;
    Ok((m, run))
}

/// Runs (or reads back) one row of one seed; writes `<dir>/metrics.json`.
pub fn run_row(
    sd: &SettingData,
    preset: &Preset,
    method: Method,
    seed: u64,
    group: &Path,
) -> Result<Value> {
    let dir = group.join(method.name());
    let done = dir.join("metrics.json");
    if done.is_file() {
        let text = std::fs::read_to_string(&done)?;
        return serde_json::from_str(&text)
            .with_context(|| format!("{}: malformed; delete it to redo the row", done.display()));
    }
    emit(&format!(
        "== {} · {} · seed {seed}\n",
        method.name(),
        sd.setting
    ));
    let t0 = Instant::now();
    let row = match method {
        Method::GlobalPretrained => {
            let pre = epirank_retrieval::store::read_global(&sd.test_store)?;
            let m =
                epirank_retrieval::evaluate_descriptors(&pre.data, pre.dim, &sd.test.labels, &KS)?;
            row_json(
                method,
                sd.setting,
                seed,
                &m,
                None,
                t0.elapsed().as_secs_f64(),
            )
        }
        Method::GlobalTrained => {
            let (m, run) = global_model(sd, preset, &preset.global, seed, &dir.join("run"), None)?;
            let g = global_descriptors(&m, &sd.test);
            let gv = Vec::<f32>::try_from(g.to_device(Device::Cpu).flatten(0, -1))?;
            let met = epirank_retrieval::evaluate_descriptors(&gv, 128, &sd.test.labels, &KS)?;
            let wall = logged_seconds(&run) + t0.elapsed().as_secs_f64();
            row_json(method, sd.setting, seed, &met, None, wall)
        }
        _ => {
            let cfg = method.rrt_config(preset).expect("an RRT row");
            let gpath = group.join(Method::GlobalTrained.name()).join("run");
            let (gm, _) = global_model(sd, preset, &preset.global, seed, &gpath, None)?;
            let (gtrain, gtest) = (
                global_descriptors(&gm, &sd.train),
                global_descriptors(&gm, &sd.test),
            );
            let init = if method == Method::RrtFinetune {
                // From the frozen row's model (trained first if needed).
                let fcfg = Method::RrtFrozen.rrt_config(preset).expect("rrt");
                let fdir = group.join(Method::RrtFrozen.name()).join("run");
                let label = format!("rrt-frozen {} seed {seed}", sd.setting);
                let (_, frun) = rrt_model(
                    sd,
                    preset,
                    &fcfg,
                    &RunDir::model_path_of(&gpath),
                    &gtrain,
                    seed,
                    &fdir,
                    &label,
                    None,
                )?;
                frun.model_path()
            } else {
                RunDir::model_path_of(&gpath)
            };
            let label = format!("{} {} seed {seed}", method.name(), sd.setting);
            let (m, run) = rrt_model(
                sd,
                preset,
                &cfg,
                &init,
                &gtrain,
                seed,
                &dir.join("run"),
                &label,
                None,
            )?;
            let t1 = Instant::now();
            let finetuned = finetuned_test_cache(&m, cfg.stage, &sd.test_manifest, sd.masked)?;
            let test = finetuned.as_ref().unwrap_or(&sd.test);
            let (_, rm) = evaluate_reranking(&m, test, &gtest, preset.k, &KS, cfg.epe, seed)?;
            let agree = attention_agreement(&m, test, preset.agreement_pairs, cfg.epe, seed)?;
            let wall = logged_seconds(&run) + t1.elapsed().as_secs_f64();
            row_json(method, sd.setting, seed, &rm, agree, wall)
        }
    };
    std::fs::create_dir_all(&dir)?;
    write_atomic(
        &done,
        (serde_json::to_string_pretty(&row)? + "\n").as_bytes(),
    )?;
    Ok(row)
}

// ---------------------------------------------------------------- tables

fn mean_std(v: &[f64]) -> (f64, Option<f64>) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let sd =
        (v.len() > 1).then(|| (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
    (m, sd)
}

fn fmt_cell(rows: &[&Value], key: &str, digits: usize) -> String {
    let v: Vec<f64> = rows.iter().filter_map(|r| r[key].as_f64()).collect();
    if v.is_empty() {
        return "–".into();
    }
    match mean_std(&v) {
        (m, Some(s)) => format!("{m:.digits$} ± {s:.digits$}"),
        (m, None) => format!("{m:.digits$}"),
    }
}

/// `table1.md`: one line per method, R@1/R@10/R@50/mAP per setting (mean ±
/// std over seeds), attention on epipolar cells vs chance, wall time.
pub fn table1_markdown(rows: &[Value], settings: &[&str], seeds: usize) -> String {
    let mut s = String::new();
    s += "| Method |";
    for st in settings {
        s += &format!(" {st}: R@1 | R@10 | R@50 | mAP |");
    }
    for st in settings {
        s += &format!(" {st}: on epipolar cells (chance) |");
    }
    s += " wall s |\n|---|";
    for _ in settings {
        s += "---|---|---|---|---|";
    }
    s += "---|\n";
    for method in Method::ALL {
        let mine: Vec<&Value> = rows
            .iter()
            .filter(|r| r["method"] == method.name())
            .collect();
        if mine.is_empty() {
            continue;
        }
        s += &format!("| {} |", method.label());
        let of = |st: &str| -> Vec<&Value> {
            mine.iter()
                .copied()
                .filter(|r| r["setting"] == st)
                .collect()
        };
        for st in settings {
            for k in ["R@1", "R@10", "R@50", "mAP"] {
                s += &format!(" {} |", fmt_cell(&of(st), k, 2));
            }
        }
        for st in settings {
            let r = of(st);
            let a = fmt_cell(&r, "epipolar_agreement", 1);
            let c = fmt_cell(&r, "chance_agreement", 1);
            s += &if a == "–" {
                " – |".to_string()
            } else {
                format!(" {a} ({c}) |")
            };
        }
        let wall: f64 = mine.iter().filter_map(|r| r["wall_s"].as_f64()).sum();
        s += &format!(" {wall:.0} |\n");
    }
    s += &if seeds == 1 {
        "\nOne seed (no spread); metrics and attention shares in percent; wall s is the row's training and evaluation time summed over settings.\n".to_string()
    } else {
        format!("\nMean ± sample std over {seeds} seeds; metrics and attention shares in percent; wall s is the row's training and evaluation time summed over settings and seeds.\n")
    };
    s
}

// ---------------------------------------------------------------- CLI

#[derive(Args)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    command: ExperimentCommand,
}

#[derive(Subcommand)]
enum ExperimentCommand {
    /// Train and evaluate every Table 1 row in the full and masked settings.
    Table1(Table1Args),
}

#[derive(Args)]
pub struct Table1Args {
    /// Dataset folder from `epirank dataset co3d-retrieve` (train.jsonl, test.jsonl).
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder (resumable row by row).
    #[arg(long, default_value = "runs/table1")]
    pub out: PathBuf,
    /// Seeds 0..N.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    #[arg(long, value_enum, default_value_t = PresetName::Cpu)]
    pub preset: PresetName,
    /// Settings to run.
    #[arg(long, value_delimiter = ',', default_values_t = [Setting::Full, Setting::Masked])]
    pub settings: Vec<Setting>,
    /// Rows to run (default: all).
    #[arg(long, value_delimiter = ',', value_enum)]
    pub methods: Vec<Method>,
    /// Frozen-feature caches (shared between runs; names carry the manifest hash).
    #[arg(long, default_value = "runs/cache")]
    pub cache_dir: PathBuf,
    #[command(flatten)]
    pub device: DeviceOpts,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Setting {
    Full,
    Masked,
}

impl std::fmt::Display for Setting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Setting::Full => "full",
            Setting::Masked => "masked",
        })
    }
}

/// Runs `methods` × `settings` × seeds into `out`; writes `summary.json`
/// and `table1.md`; returns the table.
pub fn table1(a: &Table1Args) -> Result<String> {
    let t0 = Instant::now();
    if a.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let methods: Vec<Method> = if a.methods.is_empty() {
        Method::ALL.to_vec()
    } else {
        Method::ALL
            .into_iter()
            .filter(|m| a.methods.contains(m))
            .collect()
    };
    let preset = a.preset.preset();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    write_atomic(
        &a.out.join("preset.json"),
        (serde_json::to_string_pretty(&preset)? + "\n").as_bytes(),
    )?;
    let mut rows = Vec::new();
    let mut settings = Vec::new();
    for st in &a.settings {
        let masked = *st == Setting::Masked;
        let sd = SettingData::load(&a.data, &a.cache_dir, masked, &a.device)?;
        settings.push(sd.setting);
        for seed in 0..a.seeds {
            let group = a.out.join(sd.setting).join(format!("seed-{seed}"));
            for &m in &methods {
                rows.push(run_row(&sd, &preset, m, seed, &group)?);
            }
        }
    }
    let summary = json!({
        "rows": rows,
        "preset": preset.name,
        "data": a.data,
        "seeds": a.seeds,
        "invocation_s": t0.elapsed().as_secs_f64(),
    });
    write_atomic(
        &a.out.join("summary.json"),
        (serde_json::to_string_pretty(&summary)? + "\n").as_bytes(),
    )?;
    let t = table1_markdown(&rows, &settings, a.seeds as usize);
    write_atomic(&a.out.join("table1.md"), t.as_bytes())?;
    Ok(t)
}

pub fn run(args: ExperimentArgs) -> Result<()> {
    match args.command {
        ExperimentCommand::Table1(a) => {
            let t = table1(&a)?;
            emit(&format!(
                "\n{t}\nresults: {}/table1.md, {}/summary.json\n",
                a.out.display(),
                a.out.display()
            ));
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_has_mean_and_std_per_setting() {
        let r = |m: &str, st: &str, seed: u64, r1: f64| {
            json!({"method": m, "setting": st, "seed": seed, "R@1": r1, "R@10": 90.0, "R@50": 99.0,
                   "mAP": 50.0, "epipolar_agreement": null, "chance_agreement": null, "wall_s": 1.0})
        };
        let rows = vec![
            r("global-trained", "full", 0, 80.0),
            r("global-trained", "full", 1, 82.0),
            r("global-trained", "masked", 0, 70.0),
            r("global-trained", "masked", 1, 70.0),
        ];
        let t = table1_markdown(&rows, &["full", "masked"], 2);
        let line = t.lines().find(|l| l.contains("trained, global")).unwrap();
        assert!(line.contains("81.00 ± 1.41"), "{line}");
        assert!(line.contains("70.00 ± 0.00"), "{line}");
        assert!(!t.contains("RRT"), "rows without results are left out");
    }

    #[test]
    fn rows_have_equal_rrt_budgets() {
        let p = PresetName::Cpu.preset();
        let cfgs: Vec<RerankConfig> = [
            Method::RrtFrozen,
            Method::RrtEpeOracle,
            Method::RrtEpi,
            Method::RrtMaxepi,
        ]
        .iter()
        .map(|m| m.rrt_config(&p).unwrap())
        .collect();
        for c in &cfgs {
            assert_eq!(
                (c.epochs, c.batch, &c.optim),
                (cfgs[0].epochs, cfgs[0].batch, &cfgs[0].optim)
            );
            assert_eq!(c.stage, Stage::Frozen);
        }
        assert_eq!(cfgs[2].epi, EpiLoss::Epi);
        assert_eq!(cfgs[3].epi, EpiLoss::MaxEpi);
        assert!(cfgs[1].epe && !cfgs[0].epe);
        assert_eq!(
            Method::RrtFinetune.rrt_config(&p).unwrap().stage,
            Stage::Finetune
        );
    }
}
