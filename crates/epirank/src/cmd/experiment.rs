//! `epirank experiment table1`: every Table 1 row × setting × seed, through
//! `epirank_train::experiment::table1` (resumable row by row; writes
//! `summary.json` and `table1.md`).

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use epirank_train::experiment::{table1, Method, PresetName, Setting, Table1Config};
use epirank_train::output::emit;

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
}

#[derive(Args)]
pub struct Table1Args {
    /// Dataset folder from `epirank dataset co3d-retrieve` (train.jsonl, test.jsonl).
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder (resumable row by row).
    #[arg(long, default_value = "runs/table1")]
    pub out: PathBuf,
    /// Seeds 0..N.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    #[arg(long, value_enum, default_value_t = PresetName::Cpu)]
    pub preset: PresetName,
    /// Settings to run.
    #[arg(long, value_delimiter = ',', default_values_t = [Setting::Full, Setting::Masked])]
    pub settings: Vec<Setting>,
    /// Rows to run (default: all).
    #[arg(long, value_delimiter = ',', value_enum)]
    pub methods: Vec<Method>,
    /// Frozen-feature caches (shared between runs; names carry the manifest hash).
    #[arg(long, default_value = "runs/cache")]
    pub cache_dir: PathBuf,
    #[command(flatten)]
    pub device: DeviceOpts,
}

pub fn run(args: ExperimentArgs) -> Result<()> {
    match args.command {
        ExperimentCommand::Table1(a) => {
            let t = table1(&Table1Config {
                data: a.data,
                out: a.out.clone(),
                seeds: a.seeds,
                preset: a.preset,
                settings: a.settings,
                methods: a.methods,
                cache_dir: a.cache_dir,
                device: a.device.resolve()?,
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
