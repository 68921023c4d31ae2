//! `epirank demo`: synth → CO3D-Retrieve → frozen Lite0 features → the
//! global rows and an RRT without/with the Epipolar Loss, then the shipped
//! reranker on the same test split, through
//! `epirank_train::experiment::demo` (resumable stage by stage); ends with
//! the HTML report of its best reranker (`report.html`, through
//! `epirank_search::index_and_report`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use epirank_search::index_and_report;
use epirank_train::evaluate::Score;
use epirank_train::experiment::{default_shipped, demo, DemoConfig};
use epirank_train::output::emit;

use crate::device::DeviceOpts;

#[derive(Args)]
pub struct DemoArgs {
    /// Run directory.
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// Instances per category of the synthetic benchmark (10 categories; 40 is the default benchmark,
    /// the test split the shipped reranker is evaluated on).
    #[arg(long, default_value_t = 40)]
    instances_per_category: usize,
    /// Seed of data, initialisation and sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Epochs of each RRT (default 5, the demo's budget; the cpu preset trains 20).
    #[arg(long)]
    rrt_epochs: Option<usize>,
    /// The shipped reranker to evaluate beside the live rows (default: the repository's models/).
    #[arg(long)]
    shipped: Option<PathBuf>,
    /// Do not evaluate a shipped reranker.
    #[arg(long, conflicts_with = "shipped")]
    no_shipped: bool,
    #[command(flatten)]
    device: DeviceOpts,
}

pub fn run(args: DemoArgs) -> Result<()> {
    let t0 = Instant::now();
    let out = args.out.clone();
    let device = args.device.resolve()?;
    let shipped = if args.no_shipped {
        None
    } else {
        Some(args.shipped.clone().unwrap_or_else(default_shipped))
    };
    let t = demo(&DemoConfig {
        out: args.out,
        instances_per_category: args.instances_per_category,
        seed: args.seed,
        rrt_epochs: args.rrt_epochs,
        shipped_required: args.shipped.is_some(),
        shipped: shipped.clone(),
        device,
    })?;
    // The report of its best reranker: the shipped one where it was
    // evaluated (its fused row is the demo's best), else the live RRT.
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json"))?)?;
    let shipped_ran = summary["rows"]
        .as_array()
        .is_some_and(|r| r.iter().any(|r| r["method"] == "rrt-fused-shipped"));
    let (model, score) = match (&shipped, shipped_ran) {
        (Some(p), true) => (
            p.clone(),
            Score::Fused {
                w: epirank_train::shipped::read_info(p)?.fusion_w,
            },
        ),
        _ => (
            out.join(format!(
                "rows/seed-{}/rrt-frozen/run/model.safetensors",
                args.seed
            )),
            Score::Logit,
        ),
    };
    let model = model.canonicalize().unwrap_or(model);
    emit(&format!("== report of the reranker {}\n", model.display()));
    let report = out.join("report.html");
    index_and_report(
        &out.join("retrieve/test.jsonl"),
        &model,
        // One index per model: the index holds the model's local tokens.
        &out.join(format!(
            "index-{}",
            &epirank_train::extract::sha256_file(&model)?[..12]
        )),
        &report,
        12,
        10,
        score,
        device,
    )?;
    emit(&format!(
        "\n{t}\nresults: {}/summary.json, {}/table.md ({:.0} s in all)\nreport: {} (open it in a browser)\n",
        out.display(),
        out.display(),
        t0.elapsed().as_secs_f64(),
        report.display()
    ));
    Ok(())
}
