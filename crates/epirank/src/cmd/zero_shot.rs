//! `epirank experiment zero-shot` (the paper's Table 3 protocol): a
//! reranker trained on one dataset, tested on another's test split. The
//! split is indexed with the reranker's model, then searched three ways —
//! the global ranking, the global top `--rerank-k` rescored by the RRT's
//! logit, and by the fused score at the weight the reranker's own
//! validation chose — and each ranking scored by `eval`. It runs exactly
//! the `index`, `search` and `eval` commands (the same arguments a user
//! would type, parsed by their own definitions), so its numbers are theirs.
//!
//! Resumable: the index is append-only, a ranking whose `eval-<ranking>/
//! metrics.json` exists is kept. Writes `zero-shot.json` and `zero-shot.md`
//! under `--out`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Command, FromArgMatches};
use epirank_train::evaluate::Score;
use epirank_train::output::{emit, write_atomic, write_json};
use serde_json::{json, Value};

use crate::device::{DeviceArg, DeviceOpts};

#[derive(Args)]
pub struct ZeroShotArgs {
    /// The reranker: a `train rerank` model.safetensors or a shipped reranker (models/).
    #[arg(long)]
    pub model: PathBuf,
    /// Weight w of the fused score (`cos / τ + w · logit`) as the reranker's validation chose it
    /// (a run's metrics.json `fused.w`; a shipped reranker and a run's model-fused.safetensors
    /// carry their own). Never pick it on the test split.
    #[arg(long)]
    pub fusion_w: Option<f64>,
    /// The other dataset's test manifest (JSONL: a CO3D-Retrieve test.jsonl, a SOP or folder manifest).
    #[arg(long)]
    pub test: PathBuf,
    /// Evaluate only this split of the manifest (when it holds several).
    #[arg(long)]
    pub split: Option<String>,
    /// Output folder (resumable).
    #[arg(long)]
    pub out: PathBuf,
    /// Candidates of the global ranking the RRT rescores per query.
    #[arg(long, default_value_t = 10)]
    pub rerank_k: usize,
    /// Results kept per query (the rest rank after them, in manifest order).
    #[arg(long, default_value_t = 100)]
    pub k: usize,
    #[command(flatten)]
    pub device: DeviceOpts,
}

/// The three rankings: (name in files, label in the table).
const RANKINGS: [(&str, &str); 3] = [
    ("global", "global"),
    ("logit", "RRT (logit)"),
    ("fused", "RRT fused with global"),
];

/// Parses `argv` with the definition of command `A`, as the CLI would.
fn parse_as<A: Args + FromArgMatches>(name: &'static str, argv: &[String]) -> Result<A> {
    let m = A::augment_args(Command::new(name))
        .try_get_matches_from(std::iter::once(name.to_string()).chain(argv.iter().cloned()))
        .with_context(|| format!("building the {name} step"))?;
    Ok(A::from_arg_matches(&m)?)
}

fn path(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

pub fn run(a: ZeroShotArgs) -> Result<()> {
    for (p, what) in [(&a.model, "model"), (&a.test, "test manifest")] {
        if !p.is_file() {
            bail!("{}: no such {what}", p.display());
        }
    }
    if a.rerank_k == 0 || a.k == 0 {
        bail!("--k and --rerank-k must be at least 1");
    }
    let shipped = epirank_train::shipped::is_shipped(&a.model);
    // The fused row's weight: given, or the one the model was validated at.
    let w = match a.fusion_w {
        Some(w) => w,
        None if shipped => epirank_train::shipped::read_info(&a.model)?.fusion_w,
        None => match epirank_train::rerank::checkpoint_score(&a.model)? {
            Some(Score::Fused { w }) => w,
            _ => bail!(
                "{} records no validated fusion weight (a shipped reranker, or an RRT run's model-fused.safetensors, carries one): pass --fusion-w, the `fused.w` of its run's metrics.json",
                a.model.display()
            ),
        },
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let device = match a.device.device {
        DeviceArg::Auto => "auto",
        DeviceArg::Cpu => "cpu",
        DeviceArg::Cuda => "cuda",
    };
    let mut dev = vec!["--device".to_string(), device.into()];
    if let Some(t) = a.device.threads {
        dev.extend(["--threads".into(), t.to_string()]);
    }
    let index = a.out.join("index");
    let mut argv = vec![
        "--manifest".to_string(),
        path(&a.test),
        "--model".into(),
        path(&a.model),
        "--out".into(),
        path(&index),
    ];
    argv.extend(dev.clone());
    emit(&format!(
        "== index {} with {}\n",
        a.test.display(),
        a.model.display()
    ));
    super::index::run(parse_as("index", &argv)?)?;

    let mut rows = Vec::new();
    for (name, label) in RANKINGS {
        let eval_dir = a.out.join(format!("eval-{name}"));
        let metrics = eval_dir.join("metrics.json");
        if !metrics.is_file() {
            emit(&format!("== {label}\n"));
            let ranking = a.out.join(format!("{name}.jsonl"));
            let mut argv = vec![
                "--index".to_string(),
                path(&index),
                "--queries".into(),
                path(&a.test),
                "--k".into(),
                a.k.to_string(),
                "--out".into(),
                path(&ranking),
                // A ranking without its metrics is from an interrupted run.
                "--force".into(),
            ];
            if let Some(s) = &a.split {
                argv.extend(["--split".into(), s.clone()]);
            }
            if name != "global" {
                argv.extend([
                    "--rerank".into(),
                    path(&a.model),
                    "--rerank-k".into(),
                    a.rerank_k.to_string(),
                    "--score".into(),
                    if name == "logit" { "logit" } else { "fused" }.into(),
                ]);
                if name == "fused" {
                    argv.extend(["--fusion-w".into(), w.to_string()]);
                }
            }
            argv.extend(dev.clone());
            super::search::run(parse_as("search", &argv)?)?;
            let mut argv = vec![
                "--manifest".to_string(),
                path(&a.test),
                "--ranking".into(),
                path(&ranking),
                "--out".into(),
                path(&eval_dir),
                "--force".into(),
            ];
            if let Some(s) = &a.split {
                argv.extend(["--split".into(), s.clone()]);
            }
            super::eval::run(parse_as("eval", &argv)?)?;
        }
        let m: Value = serde_json::from_str(
            &std::fs::read_to_string(&metrics)
                .with_context(|| format!("reading {}", metrics.display()))?,
        )
        .with_context(|| format!("parsing {}", metrics.display()))?;
        let mut row = json!({"ranking": name});
        for k in ["R@1", "R@10", "R@50", "mAP"] {
            row[k] = m[k].clone();
        }
        rows.push(row);
    }
    let summary = json!({
        "model": a.model,
        "test": a.test,
        "split": a.split,
        "k": a.k,
        "rerank_k": a.rerank_k,
        "fusion_w": w,
        "rows": rows,
    });
    write_json(&a.out.join("zero-shot.json"), &summary)?;
    let mut t = format!(
        "zero-shot: {} on {} (top {} rescored; fused w {w})\n\n| ranking | R@1 | R@10 | R@50 | mAP |\n|---|---|---|---|---|\n",
        a.model.display(),
        a.test.display(),
        a.rerank_k
    );
    for ((_, label), r) in RANKINGS.iter().zip(&rows) {
        let f = |k: &str| r[k].as_f64().map_or("–".into(), |v| format!("{v:.2}"));
        t += &format!(
            "| {label} | {} | {} | {} | {} |\n",
            f("R@1"),
            f("R@10"),
            f("R@50"),
            f("mAP")
        );
    }
    write_atomic(&a.out.join("zero-shot.md"), t.as_bytes())?;
    emit(&format!(
        "\n{t}\nresults: {}/zero-shot.md, {}/zero-shot.json\n",
        a.out.display(),
        a.out.display()
    ));
    Ok(())
}
