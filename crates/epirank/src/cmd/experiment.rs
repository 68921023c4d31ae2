//! `epirank experiment table1`: every Table 1 row × setting × seed, through
//! `epirank_train::experiment::table1` (resumable row by row; writes
//! `summary.json` and `table1.md`); `experiment scaling` (the data-scaling
//! curves) and `experiment zero-shot` (Table 3's protocol, [`super::zero_shot`]).

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use epirank_model::precision::Precision;
use epirank_train::curves::{scaling_png, scaling_point};
use epirank_train::experiment::{table1, Method, PresetName, Setting, Table1Config};
use epirank_train::output::{emit, write_atomic, write_json};
use epirank_train::split::{ValGallery, ValUnit};

use crate::device::DeviceOpts;

#[derive(Args)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    command: ExperimentCommand,
}

#[derive(Subcommand)]
enum ExperimentCommand {
    /// Train and evaluate every Table 1 row in the full and masked settings.
    Table1(Table1Args),
    /// Draw the data-scaling curves of finished `train rerank` runs or `experiment table1`
    /// seeds (R@1 of global, RRT and fused against training instances, validation and test).
    Scaling(ScalingArgs),
    /// The paper's Table 3 protocol: a reranker trained on one dataset, tested on another's
    /// test split (global, RRT and fused rankings through index → search → eval).
    ZeroShot(super::zero_shot::ZeroShotArgs),
}

#[derive(Args)]
pub struct ScalingArgs {
    /// Finished `train rerank` run folders, or `experiment table1` seed folders
    /// (`OUT/full/seed-0`: its rrt-frozen and rrt-fused rows), one point each; their
    /// training manifests give the instance counts, their configs the recipe.
    #[arg(long, num_args = 1.., required = true)]
    runs: Vec<PathBuf>,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
    /// Also write the points as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
pub struct Table1Args {
    /// Dataset folder from `epirank dataset co3d-retrieve` (train.jsonl, test.jsonl).
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder (resumable row by row).
    #[arg(long, default_value = "runs/table1")]
    pub out: PathBuf,
    /// How many seeds: seeds 0..N, or --first-seed K..K+N.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// The first seed. With --seeds 2 --first-seed 1, only the seed-1 and seed-2 groups run
    /// (and the table's mean is over those two); a group already in --out is read back either
    /// way.
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    #[arg(long, value_enum, default_value_t = PresetName::Cpu)]
    pub preset: PresetName,
    /// Settings to run.
    #[arg(long, value_delimiter = ',', default_values_t = [Setting::Full, Setting::Masked])]
    pub settings: Vec<Setting>,
    /// Rows to run (default: all but rrt-residual, which runs only when named).
    #[arg(long, value_delimiter = ',', value_enum)]
    pub methods: Vec<Method>,
    /// Frozen-feature caches (shared between runs; names carry the manifest hash).
    #[arg(long, default_value = "runs/cache")]
    pub cache_dir: PathBuf,
    /// Override the preset's frozen-RRT epochs (its schedule stretched to them).
    #[arg(long)]
    pub rrt_epochs: Option<usize>,
    /// Precision of the RRT's training GEMMs (fp32 master weights, optimiser and evaluation
    /// either way). Default: bf16 where the device computes it natively (CUDA, a CPU with
    /// AVX-512 BF16 or AMX), fp32 elsewhere.
    #[arg(long)]
    pub precision: Option<Precision>,
    /// Network input size: 224 (7×7 tokens, the paper's Table 1) or 448 (14×14 tokens with
    /// 196×196 guides, its appendix); use another --out for each.
    #[arg(long, default_value_t = epirank_model::model::DEFAULT_IMAGE_SIZE, value_parser = crate::cmd::train::parse_image_size)]
    pub image_size: u32,
    /// Finetune the backbone after the global head in the `global-trained` row (the preset's
    /// `global_backbone` recipe; the paper's "R50 (trained)" trains the whole network) and run
    /// every RRT row on that backbone's frozen maps. Default: the preset's `train_backbone`.
    #[arg(long)]
    pub train_backbone: Option<bool>,
    /// Instances per batch (two views each) of the backbone stage. Default: the preset's
    /// (`cpu`: 32). Its memory grows with the batch and with the square of --image-size: at
    /// 448 px the preset's 32 ran out of 24 GiB.
    #[arg(long)]
    pub backbone_batch: Option<usize>,
    /// The values of λ the epipolar rows sweep (each keeps the best on validation), taken as
    /// given. Default: the preset's, given for 7×7 tokens and scaled by 1/16 at 448 px (the
    /// epipolar sums run over 16× the cells there).
    #[arg(long, value_delimiter = ',')]
    pub lambdas: Option<Vec<f64>>,
    /// What validation ranks its queries against, to choose epochs, fusion weights and λ:
    /// `with-fit` (the default; the validation images and every training image as
    /// distractors) or `val-only` (the validation images alone, a gallery made like the test
    /// split's). Use another --out for each.
    #[arg(long, value_enum)]
    pub val_gallery: Option<ValGallery>,
    /// What the validation carve deals out whole: `instance` (the default) or `family`
    /// (near-duplicate families, read from the `synth.json` of the generation the training
    /// split was made from, so that validation holds near-duplicate pairs as the test split
    /// does). Use another --out for each.
    #[arg(long, value_enum)]
    pub val_unit: Option<ValUnit>,
    #[command(flatten)]
    pub device: DeviceOpts,
}

pub fn run(args: ExperimentArgs) -> Result<()> {
    match args.command {
        ExperimentCommand::Scaling(a) => {
            let points = a
                .runs
                .iter()
                .map(|r| scaling_point(r))
                .collect::<Result<Vec<_>>>()?;
            let png = scaling_png(&points, "data scaling: R@1 against training instances")?;
            write_atomic(&a.out, &png)?;
            let mut t = String::from(
                "| training instances | recipe | val global | val RRT | val fused | test global | test RRT | test fused |\n|---|---|---|---|---|---|---|---|\n",
            );
            for p in &points {
                t += &format!(
                    "| {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
                    p.instances,
                    p.recipe,
                    p.val[0],
                    p.val[1],
                    p.val[2],
                    p.test[0],
                    p.test[1],
                    p.test[2]
                );
            }
            if let Some(j) = &a.json {
                write_json(j, &points)?;
            }
            emit(&format!("{t}wrote {}\n", a.out.display()));
            Ok(())
        }
        ExperimentCommand::ZeroShot(a) => super::zero_shot::run(a),
        ExperimentCommand::Table1(a) => {
            let device = a.device.resolve()?;
            let t = table1(&Table1Config {
                data: a.data,
                out: a.out.clone(),
                seeds: a.seeds,
                first_seed: a.first_seed,
                preset: a.preset,
                settings: a.settings,
                methods: a.methods,
                cache_dir: a.cache_dir,
                device,
                rrt_epochs: a.rrt_epochs,
                precision: Some(super::precision_for(a.precision, device)),
                image_size: a.image_size,
                train_backbone: a.train_backbone,
                backbone_batch: a.backbone_batch,
                lambdas: a.lambdas,
                val_gallery: a.val_gallery,
                val_unit: a.val_unit,
            })?;
            emit(&format!(
                "\n{t}\nresults: {}/table1.md, {}/summary.json\n",
                a.out.display(),
                a.out.display()
            ));
            Ok(())
        }
    }
}
