//! `epirank synth …`: the synthetic multi-view object benchmark in the
//! CO3Dv2 layout (see `epirank_data::synth`).
//!
//! ```text
//! epirank synth --out DIR [--categories 10 --instances-per-category 40 --frames 24 --size 224 --seed 0 --difficulty medium]
//! epirank synth check DIR
//! epirank synth contact-sheet DIR --out sheet.png [--instances 6 --views 5]
//! ```

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use epirank_data::synth::{self, check::check_dataset, sheet, Difficulty, SynthParams};
use indicatif::{ProgressBar, ProgressStyle};

use epirank_train::output::{emit, Bar};

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct SynthArgs {
    #[command(subcommand)]
    command: Option<SynthCommand>,
    #[command(flatten)]
    generate: GenerateArgs,
}

#[derive(Args)]
struct GenerateArgs {
    /// Dataset root to create (written to DIR.partial, renamed when complete).
    #[arg(long, required = true)]
    out: Option<PathBuf>,
    /// Number of categories (shape families), at most 10.
    #[arg(long, default_value_t = 10)]
    categories: usize,
    /// Object instances (one sequence each) per category.
    #[arg(long, default_value_t = 40)]
    instances_per_category: usize,
    /// Frames per sequence (one orbit of 360°).
    #[arg(long, default_value_t = 24)]
    frames: usize,
    /// Image side in pixels (square images).
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// Image width, overriding --size (non-square images).
    #[arg(long)]
    width: Option<u32>,
    /// Image height, overriding --size (non-square images).
    #[arg(long)]
    height: Option<u32>,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Near-duplicates, clutter and detail size.
    #[arg(long, value_enum, default_value_t = DifficultyArg::Medium)]
    difficulty: DifficultyArg,
}

#[derive(Clone, Copy, ValueEnum)]
enum DifficultyArg {
    Easy,
    Medium,
    Hard,
}

impl From<DifficultyArg> for Difficulty {
    fn from(d: DifficultyArg) -> Self {
        match d {
            DifficultyArg::Easy => Difficulty::Easy,
            DifficultyArg::Medium => Difficulty::Medium,
            DifficultyArg::Hard => Difficulty::Hard,
        }
    }
}

#[derive(Subcommand)]
enum SynthCommand {
    /// Project each sequence's point cloud with every frame's CO3D viewpoint
    /// and check that it lands on the mask; exits non-zero on any failure.
    Check {
        /// Dataset root (CO3Dv2 layout).
        dir: PathBuf,
    },
    /// Write a PNG grid of instances × views.
    ContactSheet {
        /// Dataset root (CO3Dv2 layout).
        dir: PathBuf,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
        /// Rows: instances, round-robin over categories.
        #[arg(long, default_value_t = 6)]
        instances: usize,
        /// Columns: views per instance.
        #[arg(long, default_value_t = 5)]
        views: usize,
        /// Tile width in pixels.
        #[arg(long, default_value_t = 128)]
        tile: u32,
    },
}

pub fn run(args: SynthArgs) -> Result<()> {
    match args.command {
        Some(SynthCommand::Check { dir }) => {
            let report =
                check_dataset(&dir).with_context(|| format!("checking {}", dir.display()))?;
            emit(&report.summary());
            if !report.passed() {
                bail!(
                    "{} sequence(s) failed the projection check",
                    report.failing().len()
                );
            }
            Ok(())
        }
        Some(SynthCommand::ContactSheet {
            dir,
            out,
            instances,
            views,
            tile,
        }) => {
            let opts = sheet::SheetOptions {
                instances,
                views,
                tile,
            };
            let path = sheet::contact_sheet(&dir, &out, &opts)
                .with_context(|| format!("contact sheet of {}", dir.display()))?;
            emit(&format!("wrote {}\n", path.display()));
            Ok(())
        }
        None => generate(args.generate),
    }
}

fn generate(a: GenerateArgs) -> Result<()> {
    let out = a.out.context("--out DIR is required")?;
    let params = SynthParams {
        categories: a.categories,
        instances_per_category: a.instances_per_category,
        frames: a.frames,
        width: a.width.unwrap_or(a.size),
        height: a.height.unwrap_or(a.size),
        seed: a.seed,
        difficulty: a.difficulty.into(),
    };
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {per_sec}  eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let report = synth::generate(&params, &out, &Bar(bar.clone()))
        .with_context(|| format!("generating {}", out.display()))?;
    bar.finish_and_clear();
    if report.already_generated {
        emit(&format!(
            "{}: already generated with these parameters\n",
            out.display()
        ));
        return Ok(());
    }
    let secs = started.elapsed().as_secs_f64();
    emit(&format!(
        "wrote {} ({} images rendered in {:.1} s: {:.1} images/s on {} threads{})\n",
        report.root.display(),
        report.images_rendered,
        secs,
        report.images_rendered as f64 / secs.max(1e-9),
        rayon::current_num_threads(),
        if report.categories_resumed > 0 {
            format!("; {} categories resumed", report.categories_resumed)
        } else {
            String::new()
        }
    ));
    Ok(())
}
