//! `epirank model …`: inspection commands for parity checks.
//!
//! `rrt-forward --weights W --input X --out Y`: `W` holds RRT weights with
//! the official names (`matcher.*`; other tensors, e.g. a whole checkpoint's
//! `backbone.*`, are ignored); `X` holds `src_local`, `tgt_local`
//! `[B, 128, s, s]`; `Y` receives `logits` `[B]`, `a12`, `a21`
//! `[B, s², s²]` (raw last-layer cross-attention logits, mean over heads).
//! The RRT's depth and FF width are read off the weights.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use epirank_model::rrt::{HeadReduction, Rrt, RrtConfig};
use epirank_model::weights::{load_tensors_strict, read_tensors, write_named_atomic, LoadOptions};
use tch::{nn, Tensor};

use crate::device::DeviceOpts;
use epirank_train::output::emit;

#[derive(Args)]
pub struct ModelArgs {
    #[command(subcommand)]
    command: ModelCommand,
}

#[derive(Subcommand)]
enum ModelCommand {
    /// Run the RRT on given local tokens; write logits and raw attention logits.
    RrtForward {
        /// RRT weights (safetensors, official RRT names `matcher.*`).
        #[arg(long)]
        weights: PathBuf,
        /// Inputs: `src_local`, `tgt_local` [B, 128, s, s].
        #[arg(long)]
        input: PathBuf,
        /// Output: `logits` [B], `a12`, `a21` [B, s², s²].
        #[arg(long)]
        out: PathBuf,
        /// Attention heads (not recorded in RRT weights).
        #[arg(long, default_value_t = RrtConfig::paper().heads)]
        heads: i64,
        #[command(flatten)]
        device: DeviceOpts,
    },
    /// Write a finished `train rerank` run's heads and RRT (no backbone) as a shipped reranker.
    ExportReranker {
        /// The finished run folder (frozen stage, validated).
        #[arg(long)]
        run: PathBuf,
        /// Output safetensors (a .json sidecar is written beside it).
        #[arg(long)]
        out: PathBuf,
        /// The commands that made the run, recorded in the sidecar (repeatable).
        #[arg(long = "made-by")]
        made_by: Vec<String>,
    },
}

const MATCHER: &str = "matcher.";

/// Reads an RRT configuration off its weights: depth from the layer
/// indices, FF width from `linear1`, token width from the segment table.
pub fn rrt_config_from_weights(
    w: &BTreeMap<String, Tensor>,
    heads: i64,
    path: &Path,
) -> Result<RrtConfig> {
    let seg = w.get("matcher.seg_encoder.weight").with_context(|| {
        format!(
            "{}: no tensor matcher.seg_encoder.weight: not RRT weights",
            path.display()
        )
    })?;
    let layers = w
        .keys()
        .filter_map(|k| {
            k.strip_prefix("matcher.encoder.layers.")?
                .split('.')
                .next()?
                .parse::<usize>()
                .ok()
        })
        .max()
        .map(|m| m + 1)
        .with_context(|| format!("{}: no matcher.encoder.layers.*", path.display()))?;
    let ff = w
        .get("matcher.encoder.layers.0.linear1.weight")
        .with_context(|| {
            format!(
                "{}: no matcher.encoder.layers.0.linear1.weight",
                path.display()
            )
        })?
        .size()[0];
    let d = seg.size()[1];
    if heads < 1 || d % heads != 0 {
        bail!("--heads {heads} must divide the token width {d}");
    }
    Ok(RrtConfig {
        d_model: d,
        heads,
        layers,
        ff,
    })
}

fn input(x: &BTreeMap<String, Tensor>, name: &str, path: &Path) -> Result<Tensor> {
    let t = x
        .get(name)
        .with_context(|| format!("{}: missing tensor {name} [B, d, s, s]", path.display()))?;
    if t.dim() != 4 {
        bail!(
            "{}: {name} must be [B, d, s, s], found {:?}",
            path.display(),
            t.size()
        );
    }
    Ok(t.shallow_clone())
}

pub fn run(args: ModelArgs) -> Result<()> {
    match args.command {
        ModelCommand::ExportReranker { run, out, made_by } => {
            let config: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(run.join("config.json"))
                    .with_context(|| format!("reading {}/config.json", run.display()))?,
            )?;
            let provenance = serde_json::json!({ "commands": made_by, "run_config": config });
            let info = epirank_train::shipped::export_reranker(&run, &out, provenance)?;
            let bytes = std::fs::metadata(&out)?.len();
            emit(&format!(
                "wrote {} ({:.1} MB; fusion w {} chosen on validation at epoch {} of the run)\n",
                out.display(),
                bytes as f64 / 1e6,
                info.fusion_w,
                // The sidecar keeps the 0-based index of log.jsonl; the
                // training log printed this epoch as one more.
                info.provenance["selected_epoch"]
                    .as_u64()
                    .map_or_else(|| "?".into(), |e| (e + 1).to_string())
            ));
            Ok(())
        }
        ModelCommand::RrtForward {
            weights,
            input: xpath,
            out,
            heads,
            device,
        } => {
            let device = device.resolve()?;
            let all = read_tensors(&weights)?;
            let w: BTreeMap<String, Tensor> = all
                .into_iter()
                .filter(|(k, _)| k.starts_with(MATCHER))
                .collect();
            let cfg = rrt_config_from_weights(&w, heads, &weights)?;
            let mut vs = nn::VarStore::new(device);
            let rrt = Rrt::new(vs.root() / "matcher", cfg);
            load_tensors_strict(&mut vs, &w, &weights, &LoadOptions::default())?;
            let x = read_tensors(&xpath)?;
            let src = input(&x, "src_local", &xpath)?;
            let tgt = input(&x, "tgt_local", &xpath)?;
            if src.size() != tgt.size() || src.size()[1] != cfg.d_model {
                bail!(
                    "{}: src_local {:?} and tgt_local {:?} must both be [B, {}, s, s]",
                    xpath.display(),
                    src.size(),
                    tgt.size(),
                    cfg.d_model
                );
            }
            let o = tch::no_grad(|| {
                rrt.forward(
                    &src.to_device(device),
                    &tgt.to_device(device),
                    None,
                    Some(HeadReduction::Mean),
                )
            });
            let named = vec![
                ("logits".to_string(), o.logits.to_device(tch::Device::Cpu)),
                (
                    "a12".to_string(),
                    o.a12.expect("requested").to_device(tch::Device::Cpu),
                ),
                (
                    "a21".to_string(),
                    o.a21.expect("requested").to_device(tch::Device::Cpu),
                ),
            ];
            write_named_atomic(&named, &out)?;
            emit(&format!(
                "RRT ({} layers, FF {}, {} heads) on {} pairs: wrote {}\n",
                cfg.layers,
                cfg.ff,
                cfg.heads,
                src.size()[0],
                out.display()
            ));
            Ok(())
        }
    }
}
