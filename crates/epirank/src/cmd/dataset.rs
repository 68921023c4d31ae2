//! `epirank dataset …`: build manifests from CO3Dv2 (CO3D-Retrieve),
//! Stanford Online Products, or a folder of images.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use epirank_data::co3d_retrieve::{build_co3d_retrieve, Co3dRetrieveOptions};
use epirank_data::manifest::{count, dataset_info_json, to_jsonl, DATASET_INFO};
use indicatif::{ProgressBar, ProgressStyle};

use epirank_train::output::{emit, write_atomic};

#[derive(Args)]
pub struct DatasetArgs {
    #[command(subcommand)]
    command: DatasetCommand,
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// CO3D-Retrieve (paper Sec. 4): 5 frames ≈72° apart per CO3Dv2 video, train/test halves.
    Co3dRetrieve {
        /// CO3Dv2-layout root (real CO3Dv2 or `epirank synth` output).
        #[arg(long)]
        co3d_root: PathBuf,
        /// Output directory for train.jsonl, test.jsonl, dataset.json, summary.json.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the instance split.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Only these categories (comma-separated).
        #[arg(long, value_delimiter = ',')]
        categories: Vec<String>,
        /// Fix the test split to the instances of this test.jsonl (every other sequence trains):
        /// data scaling on a larger `synth` generation with the same seed keeps the test split exactly.
        #[arg(long)]
        test_from: Option<PathBuf>,
        /// At most this many training instances per category (nested as N grows).
        #[arg(long)]
        train_per_category: Option<usize>,
        /// Views per training sequence: the five standard ones ≈72° apart plus the frames nearest
        /// the other targets j·360/K° (K a multiple of 5; test sequences keep their five).
        #[arg(long)]
        train_views: Option<usize>,
    },
    /// Stanford Online Products: Ebay_train.txt / Ebay_test.txt → manifests.
    Sop {
        /// SOP root holding Ebay_train.txt, Ebay_test.txt and the images.
        #[arg(long)]
        root: PathBuf,
        /// Output directory (default: <root>/epirank).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Do not check that every listed image exists.
        #[arg(long)]
        no_check_files: bool,
    },
    /// Your own images: <root>/<instance>/<image> or a CSV (path,instance[,category][,split]).
    Folder {
        /// Dataset root; manifest paths are relative to it.
        #[arg(long)]
        root: PathBuf,
        /// CSV listing the images instead of the folder layout.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// Cameras JSON: {"<path>": {"k", "r", "t", "width", "height"}, …}.
        #[arg(long)]
        cameras: Option<PathBuf>,
        /// Split name for records without one.
        #[arg(long, default_value = "test")]
        split: String,
        /// Output manifest (default: <root>/manifest.jsonl).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Pseudo ground-truth F (SIFT + MAGSAC++, the images alone) for every ordered pair of views
    /// of each instance of a manifest: the Epipolar Loss's geometry without camera poses
    /// (`train rerank --pseudo-geometry`). Parallel and resumable.
    PseudoGeometry {
        /// Manifest whose instances' view pairs to estimate (e.g. a dataset's train.jsonl).
        #[arg(long)]
        manifest: PathBuf,
        /// Output JSON (written when complete; progress is kept in <out>.partial.jsonl).
        #[arg(long)]
        out: PathBuf,
        /// Worker threads (default: all cores).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        #[command(flatten)]
        opts: crate::cmd::geometry::EstimateOpts,
    },
}

fn print_counts(name: &str, c: &epirank_data::manifest::SplitCounts) {
    emit(&format!(
        "  {name:<5}: {:>7} images of {:>6} instances in {} categories\n",
        c.images, c.instances, c.categories
    ));
}

pub fn run(args: DatasetArgs) -> Result<()> {
    match args.command {
        DatasetCommand::PseudoGeometry {
            manifest,
            out,
            threads,
            opts,
        } => {
            let m = epirank_data::manifest::Manifest::read(&manifest, None)?;
            let bar = ProgressBar::new(0).with_style(
                ProgressStyle::with_template(
                    "pseudo-geometry [{bar:30}] {pos}/{len} pairs {per_sec} eta {eta}",
                )
                .expect("valid template"),
            );
            let t = std::time::Instant::now();
            let pg = epirank_data::pseudo::build_pseudo_geometry(
                &m,
                &opts.config(),
                &out,
                threads,
                &mut |done, total| {
                    bar.set_length(total as u64);
                    bar.set_position(done as u64);
                },
            )?;
            bar.finish_and_clear();
            let s = &pg.summary;
            emit(&format!(
                "pseudo-geometry: {} ordered pairs of {} images ({} instances); {} reliable ({:.1} %)\n",
                s.pairs,
                s.images,
                s.instances,
                s.reliable,
                100.0 * s.reliable_fraction()
            ));
            emit(&format!(
                "  {:.1} ms per pair on one core ({:.1} s of work, {:.1} s wall this run)\n",
                s.ms_per_pair,
                s.seconds,
                t.elapsed().as_secs_f64()
            ));
            if let Some(g) = epirank_data::pseudo::guide_agreement(&pg, &m, 7, 0) {
                emit(&format!(
                    "  against the manifest's cameras: reliable pairs' 7×7 guides overlap the true ones with mean IoU {:.2} ({:.0} % of {} pairs ≥ 0.5; a random rank-2 F: {:.2})\n",
                    g.mean_iou,
                    100.0 * g.good_fraction,
                    g.pairs,
                    g.chance_iou
                ));
            }
            emit(&format!("wrote {}\n", out.display()));
            Ok(())
        }
        DatasetCommand::Co3dRetrieve {
            co3d_root,
            out,
            seed,
            categories,
            test_from,
            train_per_category,
            train_views,
        } => {
            let test_instances = match &test_from {
                Some(p) => Some(
                    epirank_data::manifest::Manifest::read(p, None)?
                        .records
                        .into_iter()
                        .map(|r| r.instance)
                        .collect(),
                ),
                None => None,
            };
            let bar = ProgressBar::new(0).with_style(
                ProgressStyle::with_template(
                    "{prefix} [{bar:30}] {pos}/{len} categories {elapsed}",
                )
                .expect("valid template"),
            );
            bar.set_prefix("co3d-retrieve");
            let options = Co3dRetrieveOptions {
                seed,
                categories,
                test_instances,
                train_per_category,
                train_views,
            };
            let summary = build_co3d_retrieve(&co3d_root, &out, &options, &mut |done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            })?;
            bar.finish_and_clear();
            let total = summary.train.images + summary.test.images;
            let inst = summary.train.instances + summary.test.instances;
            emit(&format!(
                "CO3D-Retrieve: {total} images of {inst} object instances\n"
            ));
            print_counts("train", &summary.train);
            print_counts("test", &summary.test);
            emit(&format!(
                "  {} of {} sequences skipped (coverage too small){}\n",
                summary.skipped.len(),
                summary.sequences_seen,
                if summary.skipped.is_empty() {
                    ""
                } else {
                    "; reasons in summary.json"
                }
            ));
            if summary.unused > 0 {
                emit(&format!(
                    "  {} training sequences left out by --train-per-category\n",
                    summary.unused
                ));
            }
            let os = out.join(epirank_data::co3d_retrieve::OVERLAP_FILE);
            emit(&format!(
                "wrote {}/{{train,test}}.jsonl{}\n",
                out.display(),
                if os.is_file() {
                    " and the instances' Overlap Scores (overlap.json; eval reports R@1 by them)"
                } else {
                    " (no point clouds: no Overlap Scores)"
                }
            ));
            Ok(())
        }
        DatasetCommand::Sop {
            root,
            out,
            no_check_files,
        } => {
            let out = out.unwrap_or_else(|| root.join("epirank"));
            let s = epirank_data::sop::build_sop(&root, &out, !no_check_files)?;
            emit("Stanford Online Products:\n");
            print_counts("train", &s.train);
            print_counts("test", &s.test);
            emit(&format!("wrote {}/{{train,test}}.jsonl\n", out.display()));
            Ok(())
        }
        DatasetCommand::Folder {
            root,
            csv,
            cameras,
            split,
            out,
        } => {
            let mut records = match &csv {
                Some(c) => epirank_data::folder::read_csv(c, &split)?,
                None => epirank_data::folder::scan_folder(&root, &split)?,
            };
            for r in &records {
                if !root.join(&r.path).is_file() {
                    anyhow::bail!(
                        "{}: image {} does not exist under {}",
                        csv.as_ref().unwrap_or(&root).display(),
                        r.path,
                        root.display()
                    );
                }
            }
            if let Some(c) = &cameras {
                epirank_data::folder::attach_cameras(&mut records, c)?;
            }
            let out = out.unwrap_or_else(|| root.join("manifest.jsonl"));
            let abs =
                std::fs::canonicalize(&root).with_context(|| format!("{}", root.display()))?;
            write_atomic(&out, to_jsonl(&records).as_bytes())?;
            let info = out
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .map_or_else(|| PathBuf::from(DATASET_INFO), |p| p.join(DATASET_INFO));
            write_atomic(&info, dataset_info_json(&abs).as_bytes())?;
            emit("folder dataset:\n");
            print_counts(&split, &count(&records));
            emit(&format!("wrote {}\n", out.display()));
            Ok(())
        }
    }
}
