//! `epirank train global|rerank`: one training stage in a run folder
//! (config.json, log.jsonl, per-epoch checkpoints, exact resume; see
//! `crate::run`), then its evaluation on the test split (`metrics.json`).
//! Thin wrappers over `crate::cmd::experiment`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use serde_json::json;
use tch::Device;

use crate::cmd::experiment::{global_model, rrt_model, PresetName, SettingData, KS};
use crate::device::DeviceOpts;
use crate::output::{emit, write_atomic};
use crate::run::RunDir;
use crate::train::*;

#[derive(Args)]
pub struct TrainArgs {
    #[command(subcommand)]
    command: TrainCommand,
}

#[derive(Subcommand)]
enum TrainCommand {
    /// The global head: batch-wise contrastive loss on cached frozen features.
    Global(GlobalArgs),
    /// The RRT (frozen backbone from the cache, or finetuned on images), optionally with L_EPI / L_MaxEPI or the EPE.
    Rerank(RerankArgs),
}

#[derive(Args)]
struct Common {
    /// Dataset folder from `epirank dataset co3d-retrieve` (train.jsonl, test.jsonl).
    #[arg(long)]
    data: PathBuf,
    /// Run folder; re-running on it resumes (or reports the finished run).
    #[arg(long)]
    out: PathBuf,
    /// Masked-background setting (Table 1).
    #[arg(long)]
    masked: bool,
    #[arg(long, value_enum, default_value_t = PresetName::Cpu)]
    preset: PresetName,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Override the preset's epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Override the preset's (peak) learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Frozen-feature caches (shared; names carry the manifest hash).
    #[arg(long, default_value = "runs/cache")]
    cache_dir: PathBuf,
    /// Stop after this many new epochs, as an interruption would (tests).
    #[arg(long, hide = true)]
    stop_after_epochs: Option<usize>,
    #[command(flatten)]
    device: DeviceOpts,
}

#[derive(Args)]
struct GlobalArgs {
    #[command(flatten)]
    c: Common,
}

#[derive(Args)]
struct RerankArgs {
    #[command(flatten)]
    c: Common,
    /// The global model (a `train global` run folder or its model.safetensors):
    /// hard negatives come from its training-split ranking, test candidates from its test ranking.
    #[arg(long)]
    global: PathBuf,
    /// Start from this checkpoint (default: the global model); the finetune stage starts from a frozen RRT run.
    #[arg(long)]
    init: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = Stage::Frozen)]
    stage: Stage,
    #[arg(long, value_enum, default_value_t = EpiLoss::None)]
    epi: EpiLoss,
    /// Weight λ of the epipolar term.
    #[arg(long)]
    lambda: Option<f64>,
    /// Epoch from which the epipolar term is on (two-stage schedule; default 0).
    #[arg(long)]
    epi_from_epoch: Option<usize>,
    /// Rate while the epipolar term is on (replaces the schedule).
    #[arg(long)]
    epi_lr: Option<f64>,
    /// Explicit Epipolar Positional Encoding (GT F for matches, random F otherwise; an oracle at test time).
    #[arg(long)]
    epe: bool,
    /// Anchors per step.
    #[arg(long)]
    batch: Option<usize>,
    /// Candidates reranked per test query.
    #[arg(long)]
    k: Option<usize>,
}

/// A model path from a run folder or a checkpoint path.
fn model_of(p: &std::path::Path) -> PathBuf {
    if p.is_dir() {
        RunDir::model_path_of(p)
    } else {
        p.to_path_buf()
    }
}

pub fn run(args: TrainArgs) -> Result<()> {
    let t0 = Instant::now();
    match args.command {
        TrainCommand::Global(GlobalArgs { c }) => {
            let sd = SettingData::load(&c.data, &c.cache_dir, c.masked, &c.device)?;
            let preset = c.preset.preset();
            let mut cfg = preset.global.clone();
            if let Some(e) = c.epochs {
                cfg.epochs = e;
            }
            if let Some(lr) = c.lr {
                cfg.optim.lr = lr;
            }
            let (m, run) = global_model(&sd, &preset, &cfg, c.seed, &c.out, c.stop_after_epochs)?;
            if !run.finished() {
                emit(&format!(
                    "stopped; re-run the same command to resume {}\n",
                    c.out.display()
                ));
                return Ok(());
            }
            let g = global_descriptors(&m, &sd.test);
            let gv = Vec::<f32>::try_from(g.to_device(Device::Cpu).flatten(0, -1))?;
            let met = epirank_retrieval::evaluate_descriptors(&gv, 128, &sd.test.labels, &KS)?;
            let mut r = crate::cmd::eval::metrics_json(&met);
            r["method"] = json!("global-trained");
            r["setting"] = json!(sd.setting);
            r["seed"] = json!(c.seed);
            r["wall_s"] = json!(t0.elapsed().as_secs_f64());
            finish(&c.out, &r)
        }
        TrainCommand::Rerank(a) => {
            let c = &a.c;
            let sd = SettingData::load(&c.data, &c.cache_dir, c.masked, &c.device)?;
            let preset = c.preset.preset();
            let mut cfg = match a.stage {
                Stage::Frozen => preset.rrt.clone(),
                Stage::Finetune => preset.finetune.clone(),
            };
            cfg.epi = a.epi;
            cfg.epe = a.epe;
            if a.epi == EpiLoss::None {
                cfg.epi_from_epoch = 0;
                cfg.epi_lr = None;
            }
            if a.epe && a.epi != EpiLoss::None {
                bail!("--epe and --epi are separate Table 1 rows; choose one");
            }
            macro_rules! set {
                ($field:expr, $v:expr) => {
                    if let Some(v) = $v {
                        $field = v;
                    }
                };
            }
            set!(cfg.epochs, c.epochs);
            set!(cfg.optim.lr, c.lr);
            set!(cfg.lambda, a.lambda);
            set!(cfg.epi_from_epoch, a.epi_from_epoch);
            set!(cfg.batch, a.batch);
            if a.epi_lr.is_some() {
                cfg.epi_lr = a.epi_lr;
            }
            let gpath = model_of(&a.global);
            let gm = epirank_model::model::RetrievalModel::load(&gpath, sd.train.maps.device())?;
            let (gtrain, gtest) = (
                global_descriptors(&gm, &sd.train),
                global_descriptors(&gm, &sd.test),
            );
            let init = a.init.as_deref().map(model_of).unwrap_or(gpath);
            let (m, run) = rrt_model(
                &sd,
                &preset,
                &cfg,
                &init,
                &gtrain,
                c.seed,
                &c.out,
                "rerank",
                c.stop_after_epochs,
            )?;
            if !run.finished() {
                emit(&format!(
                    "stopped; re-run the same command to resume {}\n",
                    c.out.display()
                ));
                return Ok(());
            }
            let finetuned = finetuned_test_cache(&m, cfg.stage, &sd.test_manifest, sd.masked)?;
            let test = finetuned.as_ref().unwrap_or(&sd.test);
            let k = a.k.unwrap_or(preset.k);
            let (gmet, rmet) = evaluate_reranking(&m, test, &gtest, k, &KS, cfg.epe, c.seed)?;
            let agree = attention_agreement(&m, test, preset.agreement_pairs, cfg.epe, c.seed)?;
            let mut r = crate::cmd::eval::metrics_json(&rmet);
            r["global"] = crate::cmd::eval::metrics_json(&gmet);
            r["method"] = json!(match (a.stage, a.epi, a.epe) {
                (Stage::Finetune, _, _) => "rrt-finetune",
                (_, _, true) => "rrt-epe-oracle",
                (_, EpiLoss::Epi, _) => "rrt-epi",
                (_, EpiLoss::MaxEpi, _) => "rrt-maxepi",
                _ => "rrt-frozen",
            });
            r["setting"] = json!(sd.setting);
            r["seed"] = json!(c.seed);
            r["reranked"] = json!(k);
            r["epipolar_agreement"] = json!(agree.map(|a| 100.0 * a.0));
            r["chance_agreement"] = json!(agree.map(|a| 100.0 * a.1));
            r["wall_s"] = json!(t0.elapsed().as_secs_f64());
            finish(&c.out, &r)
        }
    }
}

fn finish(out: &std::path::Path, r: &serde_json::Value) -> Result<()> {
    let p = out.join("metrics.json");
    write_atomic(&p, (serde_json::to_string_pretty(r)? + "\n").as_bytes())?;
    let f = |k: &str| r[k].as_f64().map_or("–".into(), |v| format!("{v:.2}"));
    emit(&format!(
        "{}: R@1 {} R@10 {} R@50 {} mAP {} — {}\n",
        r["method"].as_str().unwrap_or("?"),
        f("R@1"),
        f("R@10"),
        f("R@50"),
        f("mAP"),
        p.display()
    ));
    Ok(())
}
