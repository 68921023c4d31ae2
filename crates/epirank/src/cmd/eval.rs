//! `epirank eval`: the paper-style table (R@1, R@10, R@50, mAP) of a
//! descriptor store or a ranking file over a manifest, and `metrics.json`,
//! through `epirank_train::eval`.
//!
//! Protocol (paper Sec. 5.1): every image of the evaluated split queries the
//! rest of that split, itself excluded; positives share its instance.
//! A ranking file is JSONL, one line per query:
//! `{"query": "<manifest path>", "ranked": ["<manifest path>", …]}`; the
//! query may appear in its own list (ignored), and gallery items missing
//! from a partial list rank after all listed ones, in manifest order.
//! `metrics.json` holds `{"R@1", "R@10", "R@50", "mAP"}` in percent, plus
//! counts and per-category rows. These formats are a stable interface.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use epirank_train::eval::{evaluate, Ranked};
use epirank_train::output::{emit, write_json};

#[derive(Args)]
pub struct EvalArgs {
    /// Manifest (JSONL) of the evaluated images.
    #[arg(long)]
    manifest: PathBuf,
    /// Ranking file (JSONL): {"query": path, "ranked": [path, …]} per line.
    #[arg(long, conflicts_with = "store", required_unless_present = "store")]
    ranking: Option<PathBuf>,
    /// Descriptor store (safetensors + sidecar) made from this manifest.
    #[arg(long)]
    store: Option<PathBuf>,
    /// Output directory for metrics.json.
    #[arg(long)]
    out: PathBuf,
    /// Evaluate only this split (required when the manifest holds several).
    #[arg(long)]
    split: Option<String>,
    /// Cut-offs K of R@K.
    #[arg(long, value_delimiter = ',', default_value = "1,10,50")]
    ks: Vec<usize>,
    /// Overwrite an existing metrics.json.
    #[arg(long)]
    force: bool,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let metrics_path = args.out.join("metrics.json");
    if metrics_path.exists() && !args.force {
        bail!(
            "{} exists: pass --force to overwrite it, or choose another --out",
            metrics_path.display()
        );
    }
    let ranked = match (args.ranking, args.store) {
        (Some(r), _) => Ranked::RankingFile(r),
        (None, Some(s)) => Ranked::Store(s),
        (None, None) => bail!("pass --store or --ranking"),
    };
    let e = evaluate(&args.manifest, &ranked, args.split.as_deref(), &args.ks)?;
    emit(&e.table);
    if e.excluded > 0 {
        emit(&format!(
            "({} queries without positives excluded)\n",
            e.excluded
        ));
    }
    write_json(&metrics_path, &e.json)?;
    emit(&format!("wrote {}\n", metrics_path.display()));
    Ok(())
}
