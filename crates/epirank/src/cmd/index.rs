//! `epirank index`: an index folder of a collection's global descriptors
//! and local tokens, through `epirank_search::build_index` (append-only,
//! resumable; an index made with another model is refused).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use epirank_search::{build_index, IndexConfig, Source};
use epirank_train::output::emit;

use crate::device::DeviceOpts;

#[derive(Args)]
pub struct IndexArgs {
    /// Index every image under this folder (recursively; other files are skipped and counted).
    #[arg(
        long,
        conflicts_with = "manifest",
        required_unless_present = "manifest"
    )]
    images: Option<PathBuf>,
    /// Index the images of this manifest (JSONL), labels and cameras kept.
    #[arg(long)]
    manifest: Option<PathBuf>,
    /// `pretrained` (global only), a trained checkpoint, or a shipped reranker (models/).
    #[arg(long)]
    model: String,
    /// The index folder (created, or extended with the images it lacks).
    #[arg(long)]
    out: PathBuf,
    /// Network input size in pixels.
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// Images per batch.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Images per segment (the unit a killed run resumes after).
    #[arg(long, default_value_t = 256)]
    chunk: usize,
    #[command(flatten)]
    device: DeviceOpts,
}

pub fn run(a: IndexArgs) -> Result<()> {
    let source = match (a.images, a.manifest) {
        (Some(d), _) => Source::Images(d),
        (None, Some(m)) => Source::Manifest(m),
        (None, None) => anyhow::bail!("pass --images DIR or --manifest M"),
    };
    let mut cfg = IndexConfig::new(source, a.model, a.out.clone(), a.device.resolve()?);
    cfg.size = a.size;
    cfg.batch = a.batch;
    cfg.chunk = a.chunk;
    let r = build_index(&cfg)?;
    let mut s = format!(
        "indexed {} new images into {} ({} already there); {} in the index — {:.1} images/s\n",
        r.added,
        a.out.display(),
        r.already,
        r.total,
        r.added as f64 / r.secs.max(1e-9)
    );
    if r.not_images > 0 {
        s += &format!("skipped {} files that are not images\n", r.not_images);
    }
    if !r.unreadable.is_empty() {
        s += &format!(
            "skipped {} unreadable images, e.g. {}\n",
            r.unreadable.len(),
            r.unreadable[0]
        );
    }
    emit(&s);
    Ok(())
}
