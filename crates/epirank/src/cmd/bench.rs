//! `epirank bench rrt-step`: the median time of one frozen-RRT training
//! step (`epirank_train::bench`); `benches/rrt_step.sh` runs it beside the
//! PyTorch reference on the same machine and prints the ratio.

use anyhow::Result;
use clap::{Args, Subcommand};
use epirank_train::output::emit;

use crate::device::DeviceOpts;

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    command: BenchCommand,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// One frozen-RRT training step (loss, backward, clipping, Adam) on random 7×7 maps.
    RrtStep {
        /// Anchors per step (each gives one positive and one negative pair).
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// Untimed steps first.
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        /// Timed steps (the median is reported).
        #[arg(long, default_value_t = 20)]
        iters: usize,
        /// One JSON line instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        device: DeviceOpts,
    },
}

pub fn run(args: BenchArgs) -> Result<()> {
    match args.command {
        BenchCommand::RrtStep {
            batch,
            warmup,
            iters,
            json,
            device,
        } => {
            if batch == 0 || iters == 0 {
                anyhow::bail!("--batch and --iters must be at least 1");
            }
            let t = epirank_train::bench::rrt_step(batch, warmup, iters, device.resolve()?)?;
            if json {
                let v = serde_json::json!({
                    "bench": "rrt-step", "impl": "epirank", "batch": t.batch,
                    "threads": tch::get_num_threads(), "ms": t.ms,
                });
                emit(&format!("{v}\n"));
            } else {
                emit(&format!(
                    "rrt-step: batch {} ({} pairs), {} threads: {:.1} ms per step (median of {iters})\n",
                    t.batch,
                    2 * t.batch,
                    tch::get_num_threads(),
                    t.ms
                ));
            }
            Ok(())
        }
    }
}
