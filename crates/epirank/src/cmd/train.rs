//! `epirank train global|rerank`: one training stage in a run folder
//! (config.json, log.jsonl, per-epoch checkpoints, exact resume), then its
//! evaluation on the test split (`metrics.json`). Parses the options into
//! `epirank_train::experiment`'s configs and calls it.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use epirank_model::model::DEFAULT_IMAGE_SIZE;
use epirank_model::precision::Precision;
use epirank_train::experiment::{
    lambda_grid_factor, model_of, rerank_config, train_global, train_rerank, PresetName,
    StageOutcome, StageRun,
};
use epirank_train::output::emit;
use epirank_train::rerank::{EpiLoss, Stage};

use crate::device::DeviceOpts;

#[derive(Args)]
pub struct TrainArgs {
    #[command(subcommand)]
    command: TrainCommand,
}

#[derive(Subcommand)]
enum TrainCommand {
    /// The global head: batch-wise contrastive loss on cached frozen features (with
    /// --finetune-backbone, the backbone too, on augmented images, from a trained head).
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
    /// Override the preset's epochs (a decay over the whole run stretches with it).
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

impl Common {
    fn stage_run(&self) -> Result<StageRun> {
        Ok(StageRun {
            data: self.data.clone(),
            out: self.out.clone(),
            masked: self.masked,
            preset: self.preset,
            seed: self.seed,
            cache_dir: self.cache_dir.clone(),
            stop_after_epochs: self.stop_after_epochs,
            device: self.device.resolve()?,
        })
    }
}

#[derive(Args)]
struct GlobalArgs {
    #[command(flatten)]
    c: Common,
    /// Network input size: 224 (7×7 tokens) or 448 (14×14, the paper's appendix). An RRT
    /// trained on this head (`train rerank --global`) follows it.
    #[arg(long, default_value_t = DEFAULT_IMAGE_SIZE, value_parser = parse_image_size)]
    image_size: u32,
    /// Finetune the backbone with the head (the preset's `global_backbone` recipe), on images
    /// under the training augmentation, from the trained global model --init; an RRT trained
    /// on the result (`train rerank --global`) caches its frozen maps through this backbone.
    #[arg(long, requires = "init")]
    finetune_backbone: bool,
    /// The trained global model (a `train global` run folder or its model.safetensors) that
    /// --finetune-backbone starts from.
    #[arg(long)]
    init: Option<PathBuf>,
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
    /// Weight λ of the epipolar term, taken as given. Default: the preset's, which is for 7×7
    /// tokens and is scaled by 1/16 on a 448 px global model's 14×14 (the term sums over 16×
    /// the cells there).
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
    /// Hard negatives: each anchor's negative is drawn from the other instances' images among
    /// its global top K on the training split (preset: 100; smaller K draws the nearest
    /// lookalikes, such as a near-duplicate's views, more often).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    hard_negatives: Option<u64>,
    /// Label smoothing ε of the match BCE (official RRT: 0.1).
    #[arg(long)]
    label_smoothing: Option<f64>,
    /// Dropout probability in every RRT encoder layer while training, in [0, 1) (preset: 0, as
    /// in the official RRT; DETR's encoder uses 0.1). Off at validation and test time.
    #[arg(long)]
    dropout: Option<f64>,
    /// Augmented (random-resized-crop + flip) views per training image, cached beside the
    /// frozen features and drawn among with the test-time view each step (frozen stage).
    #[arg(long)]
    aug_views: Option<usize>,
    /// Select the epoch on the fused validation ranking (global + w·logit, the rrt-fused row).
    #[arg(long)]
    select_fused: bool,
    /// Train the RRT as a residual on a fixed global term (a·cos + b, fitted on the training
    /// pairs; the rrt-residual row): its match BCE is on a·cos + b + logit, and it ranks by
    /// a·cos + logit (frozen stage).
    #[arg(long)]
    residual: bool,
    /// Take the Epipolar Loss's F from this pseudo-geometry (`epirank dataset pseudo-geometry`
    /// of the training manifest) instead of from cameras; pairs it does not hold as reliable
    /// get no epipolar term.
    #[arg(long)]
    pseudo_geometry: Option<PathBuf>,
    /// Precision of the RRT's matrix products in training (fp32 master weights, optimiser and
    /// validation either way). Default: bf16 where the device computes it natively (CUDA, a CPU
    /// with AVX-512 BF16 or AMX), fp32 elsewhere.
    #[arg(long)]
    precision: Option<Precision>,
}

/// `--image-size`: a network input the backbone's stride 32 divides, from
/// 64 to 1024 px (224: 7×7 tokens, 448: 14×14).
pub(crate) fn parse_image_size(s: &str) -> std::result::Result<u32, String> {
    let v: u32 = s
        .parse()
        .map_err(|_| format!("{s:?} is not a size in pixels"))?;
    if !(64..=1024).contains(&v) || !v.is_multiple_of(32) {
        return Err(format!(
            "{v} px: the input size must be a multiple of 32 between 64 and 1024 (224: 7×7 tokens, 448: 14×14)"
        ));
    }
    Ok(v)
}

/// Replaces `field` with the override when one was given.
fn set<T>(field: &mut T, value: Option<T>) {
    if let Some(v) = value {
        *field = v;
    }
}

pub fn run(args: TrainArgs) -> Result<()> {
    let (out, outcome) = match args.command {
        TrainCommand::Global(GlobalArgs {
            c,
            image_size,
            finetune_backbone,
            init,
        }) => {
            let p = c.preset.preset();
            let mut cfg = if finetune_backbone {
                p.global_backbone
            } else {
                p.global
            };
            if let Some(e) = c.epochs {
                cfg.optim = cfg.optim.stretched(cfg.epochs, e);
            }
            set(&mut cfg.epochs, c.epochs);
            set(&mut cfg.optim.lr, c.lr);
            (
                c.out.clone(),
                train_global(&c.stage_run()?, &cfg, image_size, init.as_deref())?,
            )
        }
        TrainCommand::Rerank(a) => {
            let c = &a.c;
            let device = c.device.resolve()?;
            let mut cfg = rerank_config(c.preset, a.stage, a.epi, a.epe)?;
            if let Some(e) = c.epochs {
                cfg.set_epochs(e);
            }
            set(&mut cfg.label_smoothing, a.label_smoothing);
            set(&mut cfg.dropout, a.dropout);
            set(
                &mut cfg.hard_negative_k,
                a.hard_negatives.map(|k| k as usize),
            );
            set(&mut cfg.aug_views, a.aug_views);
            cfg.precision = super::precision_for(a.precision, device);
            if let Some(p) = &a.pseudo_geometry {
                if !p.is_file() {
                    anyhow::bail!(
                        "{}: no such pseudo-geometry file; make it with `epirank dataset pseudo-geometry --manifest <train.jsonl> --out {}`",
                        p.display(),
                        p.display()
                    );
                }
                cfg.pseudo_geometry = Some(p.clone());
            }
            cfg.residual = a.residual;
            if a.select_fused {
                cfg.select = epirank_train::rerank::Selection::Fused;
            }
            set(&mut cfg.optim.lr, c.lr);
            match a.lambda {
                Some(l) => cfg.lambda = l,
                None => scale_default_lambda(&mut cfg, &a.global),
            }
            set(&mut cfg.epi_from_epoch, a.epi_from_epoch);
            set(&mut cfg.batch, a.batch);
            if a.epi_lr.is_some() {
                cfg.epi_lr = a.epi_lr;
            }
            let outcome = train_rerank(&c.stage_run()?, &cfg, &a.global, a.init.as_deref(), a.k)?;
            (c.out.clone(), outcome)
        }
    };
    match outcome {
        StageOutcome::Stopped => emit(&format!(
            "stopped; re-run the same command to resume {}\n",
            out.display()
        )),
        StageOutcome::Done(r, p) => {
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
        }
    }
    Ok(())
}

/// The preset's λ (given for 7×7 tokens) on the token grid of the global
/// model `global` ([`epirank_train::experiment::lambda_grid_factor`]). A
/// model whose config cannot be read is left to `train rerank` to report.
fn scale_default_lambda(cfg: &mut epirank_train::rerank::RerankConfig, global: &std::path::Path) {
    let Ok(c) = epirank_model::model::RetrievalModel::read_config(&model_of(global)) else {
        return;
    };
    let f = lambda_grid_factor(c.grid());
    if f != 1.0 && cfg.epi != EpiLoss::None {
        cfg.lambda *= f;
        emit(&format!(
            "λ {:e}: the preset's ×{f} for {g}×{g} tokens (--lambda sets it as given)\n",
            cfg.lambda,
            g = c.grid()
        ));
    }
}
