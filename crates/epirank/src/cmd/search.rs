//! `epirank search`: exact global top-K over an index, optionally reranked
//! by the RRT, through `epirank_search::search`.
//!
//! Results are JSONL, one line per query:
//! `{"query": path, "ranked": [{"path": …, "global": cos, "rerank": score | null,
//! "logit": RRT logit | null}, …]}`, paths as in the index's manifest
//! (`epirank eval --ranking` reads it). `rerank` is the score the reranked
//! top is ordered by (the logit, or the fused `cos / τ + w · logit`);
//! `logit` is the RRT's raw logit either way.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use epirank_data::manifest::Manifest;
use epirank_geometry::Camera;
use epirank_model::precision::Precision;
use epirank_search::{
    embed_queries, search, write_report, Index, Query, ReportQuery, ReportSpec, Reranker,
    SearchOptions,
};
use epirank_train::evaluate::Score;
use epirank_train::extract::{sha256_file, Extractor};
use epirank_train::output::emit;
use serde_json::json;

use crate::device::DeviceOpts;

/// A query's instance and camera, where known (the report's borders and lines).
type Known = (Option<String>, Option<Camera>);

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ScoreArg {
    /// The RRT's match logit (the paper's reranking).
    Logit,
    /// `cos / τ + w · logit`: the global similarity fused with the logit.
    Fused,
}

#[derive(Args)]
pub struct SearchArgs {
    /// Index folder from `epirank index`.
    #[arg(long)]
    index: PathBuf,
    /// Query images.
    #[arg(long, num_args = 1.., conflicts_with = "queries", required_unless_present = "queries")]
    query: Vec<PathBuf>,
    /// A manifest whose images are the queries (those in the index use its stored descriptors).
    #[arg(long)]
    queries: Option<PathBuf>,
    /// Only the queries of this split of --queries.
    #[arg(long, requires = "queries")]
    split: Option<String>,
    /// Results per query.
    #[arg(long, default_value_t = 100)]
    k: usize,
    /// Rerank the global top N (default: --k).
    #[arg(long)]
    rerank_k: Option<usize>,
    /// Rerank with this model: the one the index was made with (a checkpoint or shipped reranker).
    #[arg(long)]
    rerank: Option<PathBuf>,
    /// Reranking score (default: the one the model records it was validated on — fused at its w
    /// for a shipped reranker or a run's model-fused.safetensors, else logit).
    #[arg(long, value_enum, requires = "rerank")]
    score: Option<ScoreArg>,
    /// w of the fused score (implies --score fused).
    #[arg(long, requires = "rerank")]
    fusion_w: Option<f64>,
    /// The RRT's arithmetic, fp32 or bf16. Default: bf16 for the fused score
    /// where the device computes bf16 natively (AVX-512 BF16 / AMX, CUDA) —
    /// on the benchmark it moves fused R@1 and mAP by under 0.1 point at
    /// 3× the speed — and fp32 for the logit score, whose R@1 bf16 moved
    /// by 0.4 (README, "Performance").
    #[arg(long, requires = "rerank")]
    precision: Option<Precision>,
    /// Results file (JSONL).
    #[arg(long)]
    out: PathBuf,
    /// Search an HNSW graph of the index's global descriptors instead of
    /// scanning them all (built in memory first: seconds per 100k images).
    #[arg(long)]
    approximate: bool,
    /// HNSW candidates per query with --approximate (at least --k).
    #[arg(long, default_value_t = 200, requires = "approximate")]
    ef: usize,
    /// Also write a self-contained HTML report: top results before and after
    /// reranking, and the attention figures of a few pairs.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Queries in the report.
    #[arg(long, default_value_t = 20)]
    report_queries: usize,
    /// Results per row in the report.
    #[arg(long, default_value_t = 8)]
    report_k: usize,
    /// Queries whose attention figures the report draws (with --rerank).
    #[arg(long, default_value_t = 2)]
    report_pairs: usize,
    /// Overwrite an existing results file (and report).
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    device: DeviceOpts,
}

pub fn run(a: SearchArgs) -> Result<()> {
    for p in std::iter::once(&a.out).chain(&a.report) {
        if p.exists() && !a.force {
            bail!(
                "{} exists: pass --force to overwrite it, or choose another path",
                p.display()
            );
        }
    }
    let device = a.device.resolve()?;
    let mut index = Index::open(&a.index)?;
    if a.approximate {
        let t = Instant::now();
        index.build_ann(&epirank_search::ann::AnnParams {
            ef_construction: a.ef.max(100),
            ef_search: a.ef,
            seed: 0,
        });
        emit(&format!(
            "built the HNSW graph of {} images in {:.1} s\n",
            index.len(),
            t.elapsed().as_secs_f64()
        ));
    }
    // The reranker must be the index's model: the index's local tokens
    // come from its local head.
    let reranker = match &a.rerank {
        Some(_) if !index.info.local => bail!(
            "{} was made with {}, which has no local head: index with a trained model (a checkpoint or a shipped reranker) to rerank",
            a.index.display(),
            index.info.model
        ),
        Some(p) => {
            let h = sha256_file(p)?;
            if h != index.info.model_hash {
                bail!(
                    "{} was made with the model {}, and --rerank {} is another model: rerank with {}, or index with --model {}",
                    a.index.display(),
                    index.info.model,
                    p.display(),
                    index.info.model,
                    p.display()
                );
            }
            let ex = Extractor::new(&p.to_string_lossy(), index.info.image_size, device)?;
            // The score the model was validated on: a shipped reranker's
            // fused weight, or what a run's checkpoint records.
            let validated = if epirank_train::shipped::is_shipped(p) {
                let w = epirank_train::shipped::read_info(p)?.fusion_w;
                Some(Score::Fused { w })
            } else {
                epirank_train::rerank::checkpoint_score(p)?
            };
            let score = match (a.score, a.fusion_w, validated) {
                (Some(ScoreArg::Logit), Some(_), _) => {
                    bail!("--fusion-w is the weight of --score fused")
                }
                (Some(ScoreArg::Logit), None, _) => Score::Logit,
                (_, Some(w), _) => Score::Fused { w },
                (Some(ScoreArg::Fused), None, Some(s @ Score::Fused { .. })) => s,
                (None, None, Some(s)) => s,
                (Some(ScoreArg::Fused), None, _) => bail!(
                    "--score fused needs --fusion-w: {} records no validated fusion weight (a shipped reranker, or an RRT run's model-fused.safetensors, carries one)",
                    p.display()
                ),
                (None, None, None) => Score::Logit,
            };
            if let (None, None, Some(s)) = (a.score, a.fusion_w, validated) {
                emit(&format!(
                    "reranking by the score {} was validated on: {}\n",
                    p.display(),
                    match s {
                        Score::Logit => "the match logit".to_string(),
                        Score::Fused { w } => format!("fused, w {w}"),
                    }
                ));
            }
            Some((ex, score))
        }
        None => None,
    };
    // (name, file) of every query, and its instance and camera where known.
    let (items, known): (Vec<(String, PathBuf)>, Vec<Known>) = match &a.queries {
        Some(m) => {
            let m = Manifest::read(m, None)?;
            (0..m.len())
                .filter(|&i| a.split.as_ref().is_none_or(|s| &m.records[i].split == s))
                .map(|i| {
                    let r = &m.records[i];
                    (
                        (r.path.clone(), m.image_path(i)),
                        (Some(r.instance.clone()), r.camera.clone()),
                    )
                })
                .unzip()
        }
        None => a
            .query
            .iter()
            .map(|p| {
                let rec = index.position_of_file(p).map(|i| &index.records[i]);
                (
                    (p.to_string_lossy().into_owned(), p.clone()),
                    (
                        rec.map(|r| r.instance.clone()),
                        rec.and_then(|r| r.camera.clone()),
                    ),
                )
            })
            .unzip(),
    };
    if items.is_empty() {
        bail!("no queries (is --split right?)");
    }
    let t0 = Instant::now();
    let stored: Vec<Option<usize>> = items
        .iter()
        .map(|(_, f)| a.queries.as_ref().and_then(|_| index.position_of_file(f)))
        .collect();
    let (fresh_files, fresh_names): (Vec<PathBuf>, Vec<String>) = items
        .iter()
        .zip(&stored)
        .filter(|(_, s)| s.is_none())
        .map(|((n, f), _)| (f.clone(), n.clone()))
        .unzip();
    let mut embedded = if fresh_files.is_empty() {
        Vec::new()
    } else {
        let own;
        let ex = match &reranker {
            Some((ex, _)) => ex,
            None => {
                own = Extractor::new(&index.info.model, index.info.image_size, device)
                    .with_context(|| {
                        format!(
                            "loading {}, the model {} was made with, to embed the queries",
                            index.info.model,
                            a.index.display()
                        )
                    })?;
                if own.model_hash != index.info.model_hash {
                    bail!(
                        "{} is not the model {} was made with any more (its hash changed): re-index",
                        index.info.model,
                        a.index.display()
                    );
                }
                &own
            }
        };
        embed_queries(&index, ex, &fresh_files, fresh_names, device)?
    }
    .into_iter();
    let files: Vec<PathBuf> = items.iter().map(|(_, f)| f.clone()).collect();
    let queries: Vec<Query> = items
        .into_iter()
        .zip(stored)
        .map(|((name, _), s)| match s {
            Some(i) => Query::from_index(&index, i, name),
            None => embedded.next().expect("one embedding per fresh query"),
        })
        .collect();
    let rr = reranker.as_ref().map(|(ex, score)| {
        let precision = a.precision.unwrap_or(match score {
            Score::Fused { .. } => Precision::fast_for(device),
            Score::Logit => Precision::Fp32,
        });
        super::warn_precision(precision, device);
        Reranker::new(&ex.model, *score, precision)
    });
    let opt = SearchOptions {
        k: a.k,
        rerank_k: a.rerank_k.unwrap_or(a.k),
    };
    let results = search(&index, &queries, rr.as_ref(), &opt)?;
    let mut text = String::new();
    for (q, hits) in queries.iter().zip(&results) {
        let ranked: Vec<_> = hits
            .iter()
            .map(|h| {
                json!({"path": index.records[h.index].path, "global": h.global, "rerank": h.rerank, "logit": h.logit})
            })
            .collect();
        text += &serde_json::to_string(&json!({"query": q.name, "ranked": ranked}))?;
        text.push('\n');
    }
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    epirank_train::output::write_atomic(&a.out, text.as_bytes())?;
    let secs = t0.elapsed().as_secs_f64();
    if let Some(rp) = &a.report {
        let rq: Vec<ReportQuery> = queries
            .iter()
            .zip(&results)
            .zip(files)
            .zip(known)
            .map(|(((query, hits), file), (label, camera))| ReportQuery {
                query,
                file,
                label,
                camera,
                hits,
            })
            .collect();
        let spec = ReportSpec {
            title: format!("epirank search: {}", a.index.display()),
            subtitle: format!(
                "{} images indexed with {}; {} queries, top {} by the global descriptor{}",
                index.len(),
                index.info.model,
                queries.len(),
                a.k,
                match &rr {
                    Some(r) => format!(
                        ", the top {} reranked by the RRT ({})",
                        opt.rerank_k,
                        match r.score {
                            Score::Logit => "match logit".to_string(),
                            Score::Fused { w } => format!("cos / 0.05 + {w} · logit"),
                        }
                    ),
                    None => String::new(),
                }
            ),
            show_k: a.report_k,
            max_queries: a.report_queries,
            pairs: a.report_pairs,
        };
        write_report(rp, &index, &rq, rr.as_ref().map(|r| r.model), &spec)?;
        emit(&format!("report: {}\n", rp.display()));
    }
    let how = match &rr {
        Some(r) => format!(
            ", the top {} reranked by {} ({}, {})",
            opt.rerank_k,
            index.info.model,
            match r.score {
                Score::Logit => "logit".to_string(),
                Score::Fused { w } => format!("fused, w {w}"),
            },
            r.scorer.precision()
        ),
        None => String::new(),
    };
    emit(&format!(
        "searched {} queries against {} images{how} in {:.2} s ({:.1} ms per query) → {}\n",
        queries.len(),
        index.len(),
        secs,
        1e3 * secs / queries.len() as f64,
        a.out.display()
    ));
    Ok(())
}
