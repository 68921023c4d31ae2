//! `epirank report --run DIR`: the self-contained HTML report of an
//! `experiment table1` or `demo` folder, through
//! `epirank_search::write_run_report`. (A search's report is
//! `epirank search --report`.)

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use epirank_train::output::emit;

#[derive(Args)]
pub struct ReportArgs {
    /// An `experiment table1` or `demo` folder (its summary.json and row folders).
    #[arg(long)]
    run: PathBuf,
    /// The HTML file (default: <run>/report-run.html).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Overwrite an existing report.
    #[arg(long)]
    force: bool,
}

pub fn run(a: ReportArgs) -> Result<()> {
    let out = a.out.unwrap_or_else(|| a.run.join("report-run.html"));
    if out.exists() && !a.force {
        bail!(
            "{} exists: pass --force to overwrite it, or choose another --out",
            out.display()
        );
    }
    let n = epirank_search::write_run_report(&a.run, &out)?;
    emit(&format!(
        "report of {} ({n} evaluated rows with stored ranks): {}\n",
        a.run.display(),
        out.display()
    ));
    Ok(())
}
