//! `epirank demo`: synth → CO3D-Retrieve → frozen Lite0 features → the
//! global rows and an RRT without/with the Epipolar Loss, through
//! `epirank_train::experiment::demo` (resumable stage by stage).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use epirank_train::experiment::{demo, DemoConfig};
use epirank_train::output::emit;

use crate::device::DeviceOpts;

#[derive(Args)]
pub struct DemoArgs {
    /// Run directory.
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// Instances per category of the synthetic benchmark (10 categories).
    #[arg(long, default_value_t = 12)]
    instances_per_category: usize,
    /// Seed of data, initialisation and sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Epochs of each RRT (default: the cpu preset's; the same for every RRT row).
    #[arg(long)]
    rrt_epochs: Option<usize>,
    #[command(flatten)]
    device: DeviceOpts,
}

pub fn run(args: DemoArgs) -> Result<()> {
    let t0 = Instant::now();
    let out = args.out.clone();
    let t = demo(&DemoConfig {
        out: args.out,
        instances_per_category: args.instances_per_category,
        seed: args.seed,
        rrt_epochs: args.rrt_epochs,
        device: args.device.resolve()?,
    })?;
    emit(&format!(
        "\n{t}\nresults: {}/summary.json, {}/table.md ({:.0} s in all)\n",
        out.display(),
        out.display(),
        t0.elapsed().as_secs_f64()
    ));
    Ok(())
}
