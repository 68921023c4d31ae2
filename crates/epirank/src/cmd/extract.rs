//! `epirank extract`: global descriptors (and optionally local tokens) of
//! every image of a manifest into a descriptor store (DESIGN.md), through
//! `epirank_train::extract` (batched, with progress, resumable; a store of
//! another manifest or model is refused).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use epirank_train::extract::{extract, ExtractConfig, CHUNK};

use crate::device::DeviceOpts;

#[derive(Args, Clone)]
pub struct ExtractArgs {
    /// Manifest (JSONL) of the images.
    #[arg(long)]
    pub manifest: PathBuf,
    /// `pretrained` (ImageNet EfficientNet-Lite0), `resnet50:WEIGHTS` (a
    /// torchvision ResNet-50 state_dict converted with
    /// scripts/convert_state_dict.py), `backbone:CKPT` (the raw maps of a trained checkpoint's
    /// backbone, e.g. one from `train global --finetune-backbone`), or a checkpoint path.
    #[arg(long, default_value = "pretrained")]
    pub model: String,
    /// Output store (safetensors; its sidecar is <out>.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Network input size (224 → 7×7 tokens, 448 → 14×14).
    #[arg(long, default_value_t = 224)]
    pub size: u32,
    /// Black out backgrounds with the manifest's masks (Table 1, "masked").
    #[arg(long)]
    pub masked: bool,
    /// Also store the local tokens [N, s², C].
    #[arg(long)]
    pub local: bool,
    /// Images per batch.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Skip unreadable images instead of stopping (they are counted; the store then refuses to be written).
    #[arg(long)]
    pub skip_bad: bool,
    /// Images per resumable chunk.
    #[arg(long, default_value_t = CHUNK, hide = true)]
    pub chunk: usize,
    /// Stop after this many new chunks, as an interruption would (tests).
    #[arg(long, hide = true)]
    pub stop_after_chunks: Option<usize>,
    #[command(flatten)]
    pub device: DeviceOpts,
}

pub fn run(args: ExtractArgs) -> Result<()> {
    extract(&ExtractConfig {
        manifest: args.manifest,
        model: args.model,
        out: args.out,
        size: args.size,
        masked: args.masked,
        local: args.local,
        batch: args.batch,
        skip_bad: args.skip_bad,
        chunk: args.chunk,
        stop_after_chunks: args.stop_after_chunks,
        device: args.device.resolve()?,
    })
    .map(|_| ())
}
