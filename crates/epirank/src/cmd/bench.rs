//! `epirank bench`: medians of the hot paths, each compared with its
//! reference on the same machine by a script under `benches/` —
//! `rerank` (the RRT scorer of search and evaluation; `benches/perf.sh`
//! with `benches/rerank_pytorch.py`), `extract` (the fused backbone against
//! the plain eval forward, end to end), `gemm` (the matmul rate libtorch
//! reaches, the peak that `rerank` is measured against), `knn` (exact and
//! HNSW search; against faiss in `benches/perf.sh`), `search`, and
//! `rrt-step` (one frozen-RRT training step; `benches/rrt_step.sh`).

use anyhow::Result;
use clap::{Args, Subcommand};
use epirank_model::precision::Precision;
use epirank_train::output::emit;

use crate::device::DeviceOpts;

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    command: BenchCommand,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Exact against approximate (HNSW) global top-K over N clustered synthetic descriptors: speed and recall.
    Knn {
        /// Descriptors (the index holds N minus the queries).
        #[arg(long, default_value_t = 100_000)]
        n: usize,
        /// Queries (each one view of a cluster of 5 whose other views are indexed).
        #[arg(long, default_value_t = 200)]
        queries: usize,
        #[arg(long, default_value_t = 100)]
        k: usize,
        /// HNSW candidates while building.
        #[arg(long, default_value_t = 200)]
        ef_construction: usize,
        /// HNSW candidates while searching.
        #[arg(long, default_value_t = 200)]
        ef: usize,
        /// Also write the descriptors, queries and exact results to DIR
        /// (what benches/knn_faiss.py searches with faiss).
        #[arg(long)]
        save: Option<std::path::PathBuf>,
        /// Threads of the scans (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// Time the exact search only (no HNSW graph: building it takes minutes at 100k).
        #[arg(long)]
        exact_only: bool,
        /// One JSON line instead of text.
        #[arg(long)]
        json: bool,
    },
    /// One query against a synthetic in-memory index of N images: global top-K, and with the RRT reranking the top K.
    Search {
        /// Images in the index.
        #[arg(long, default_value_t = 100_000)]
        n: usize,
        /// Timed queries (the median is reported).
        #[arg(long, default_value_t = 10)]
        queries: usize,
        /// Results per query.
        #[arg(long, default_value_t = 100)]
        k: usize,
        /// Candidates the RRT rescores.
        #[arg(long, default_value_t = 100)]
        rerank_k: usize,
        /// The RRT's precision.
        #[arg(long, default_value = "fp32")]
        precision: Precision,
        /// One JSON line instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        device: DeviceOpts,
    },
    /// The RRT reranking one query's candidates (search's hot path): median ms per batch and GFLOP/s.
    Rerank {
        /// Query–candidate pairs per batch.
        #[arg(long, default_value_t = 100)]
        pairs: usize,
        /// fp32 or bf16 (default: bf16 where the hardware computes it natively, else fp32).
        #[arg(long)]
        precision: Option<Precision>,
        /// Untimed batches first.
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        /// Timed batches (the median is reported).
        #[arg(long, default_value_t = 20)]
        iters: usize,
        /// Also measure the GEMM peak in the same precision and report the fraction reached.
        #[arg(long)]
        peak: bool,
        /// One JSON line instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        device: DeviceOpts,
    },
    /// libtorch's matmul rate (size² × size²): the peak the rerank rate is compared with.
    Gemm {
        #[arg(long, default_value_t = 2048)]
        size: i64,
        /// fp32 or bf16 (default: bf16 where the hardware computes it natively, else fp32).
        #[arg(long)]
        precision: Option<Precision>,
        /// Timed products (the median is reported).
        #[arg(long, default_value_t = 10)]
        iters: usize,
        /// One JSON line instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        device: DeviceOpts,
    },
    /// Pretrained extraction end to end (decode, resize, crop, forward): the fused backbone against the plain eval forward.
    Extract {
        /// Manifest whose first --limit images are extracted.
        #[arg(long)]
        manifest: std::path::PathBuf,
        #[arg(long, default_value_t = 300)]
        limit: usize,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Timed passes of each path, alternated (the medians are reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// One JSON line instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        device: DeviceOpts,
    },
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
        /// Precision of the RRT's matrix products (fp32 master weights either way).
        #[arg(long, default_value = "fp32")]
        precision: Precision,
        /// One JSON line instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        device: DeviceOpts,
    },
}

pub fn run(args: BenchArgs) -> Result<()> {
    match args.command {
        BenchCommand::Knn {
            n,
            queries,
            k,
            ef_construction,
            ef,
            save,
            threads,
            exact_only,
            json,
        } => {
            if let Some(t) = threads {
                if t == 0 {
                    anyhow::bail!("--threads must be at least 1");
                }
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build_global()
                    .map_err(|e| anyhow::anyhow!("--threads {t}: {e}"))?;
            }
            if queries == 0 || k == 0 || ef < k {
                anyhow::bail!("--queries and --k must be at least 1, and --ef at least --k");
            }
            let p = epirank_search::ann::AnnParams {
                ef_construction,
                ef_search: ef,
                seed: 0,
            };
            let b =
                epirank_search::bench::bench_knn(n, queries, k, &p, save.as_deref(), !exact_only)?;
            if json {
                let mut v = serde_json::to_value(&b)?;
                v["bench"] = serde_json::json!("knn");
                emit(&format!("{v}\n"));
            } else {
                let mut line = format!(
                    "knn: {} descriptors × {}, {} queries, top {}, {} threads: exact {:.1} ms for all ({:.3} ms/query; packing {:.2} s once)",
                    b.n, b.dim, b.queries, b.k, b.threads, b.exact_batch_ms, b.exact_ms, b.pack_s
                );
                if !exact_only {
                    line += &format!(
                        "; HNSW (efC {}, ef {}) built in {:.1} s, {:.2} ms/query, recall@{} {:.4}",
                        b.ef_construction, b.ef_search, b.build_s, b.ann_ms, b.k, b.recall
                    );
                }
                emit(&format!("{line}\n"));
            }
            Ok(())
        }
        BenchCommand::Search {
            n,
            queries,
            k,
            rerank_k,
            precision,
            json,
            device,
        } => {
            if n < 2 || queries == 0 || k == 0 {
                anyhow::bail!("--n must be at least 2, --queries and --k at least 1");
            }
            if device.resolve()? != tch::Device::Cpu {
                anyhow::bail!("bench search runs on the CPU (pass --device cpu)");
            }
            let b = epirank_search::bench::bench_search(n, queries, k, rerank_k, precision, 0)?;
            if json {
                let mut v = serde_json::to_value(&b)?;
                v["bench"] = serde_json::json!("search");
                emit(&format!("{v}\n"));
            } else {
                emit(&format!(
                    "search: 1 query against {} images, {} threads: global top {} {:.1} ms; with the RRT ({}) on the top {} {:.1} ms (medians of {})\n",
                    b.n, b.threads, b.k, b.global_ms, b.precision, b.rerank_k, b.rerank_ms, b.queries
                ));
            }
            Ok(())
        }
        BenchCommand::Rerank {
            pairs,
            precision,
            warmup,
            iters,
            peak,
            json,
            device,
        } => {
            if pairs == 0 || iters == 0 {
                anyhow::bail!("--pairs and --iters must be at least 1");
            }
            let device = device.resolve()?;
            let precision = super::precision_for(precision, device);
            let b = epirank_search::bench::bench_rerank(pairs, precision, warmup, iters, device)?;
            let peak = if peak {
                Some(epirank_search::bench::gemm_peak(
                    2048, precision, 10, device,
                )?)
            } else {
                None
            };
            if json {
                let mut v = serde_json::to_value(&b)?;
                v["bench"] = serde_json::json!("rerank");
                v["impl"] = serde_json::json!("epirank");
                if let Some(p) = peak {
                    v["peak_gflops"] = serde_json::json!(p);
                    v["of_peak"] = serde_json::json!(b.gflops / p);
                }
                emit(&format!("{v}\n"));
            } else {
                emit(&format!(
                    "rerank: {} pairs in {}, {} threads: {:.1} ms per batch (median of {iters}), {:.1} GFLOP/s{}\n",
                    b.pairs,
                    b.precision,
                    b.threads,
                    b.ms,
                    b.gflops,
                    peak.map_or(String::new(), |p| format!(
                        " = {:.0} % of the {p:.0} GFLOP/s GEMM peak",
                        100.0 * b.gflops / p
                    ))
                ));
            }
            Ok(())
        }
        BenchCommand::Gemm {
            size,
            precision,
            iters,
            json,
            device,
        } => {
            if size < 1 || iters == 0 {
                anyhow::bail!("--size and --iters must be at least 1");
            }
            let device = device.resolve()?;
            let precision = super::precision_for(precision, device);
            let g = epirank_search::bench::gemm_peak(size, precision, iters, device)?;
            if json {
                let v = serde_json::json!({
                    "bench": "gemm", "impl": "epirank", "size": size, "precision": precision,
                    "threads": tch::get_num_threads(), "gflops": g,
                });
                emit(&format!("{v}\n"));
            } else {
                emit(&format!(
                    "gemm: {size}² in {precision}, {} threads: {g:.0} GFLOP/s\n",
                    tch::get_num_threads()
                ));
            }
            Ok(())
        }
        BenchCommand::Extract {
            manifest,
            limit,
            batch,
            repeats,
            json,
            device,
        } => {
            let t = epirank_train::bench::extract_rate(
                &manifest,
                limit,
                batch,
                repeats,
                device.resolve()?,
            )?;
            if json {
                let mut v = serde_json::to_value(&t)?;
                v["bench"] = serde_json::json!("extract");
                v["threads"] = serde_json::json!(tch::get_num_threads());
                emit(&format!("{v}\n"));
            } else {
                emit(&format!(
                    "extract: {} images, batch {}, {} threads: fused backbone {:.1} images/s, plain eval forward {:.1} images/s ({:.2}x); descriptors differ by at most {:.1e}\n",
                    t.images, t.batch, tch::get_num_threads(), t.fused_per_s, t.plain_per_s, t.ratio, t.max_diff
                ));
            }
            Ok(())
        }
        BenchCommand::RrtStep {
            batch,
            warmup,
            iters,
            precision,
            json,
            device,
        } => {
            if batch == 0 || iters == 0 {
                anyhow::bail!("--batch and --iters must be at least 1");
            }
            let t = {
                let device = device.resolve()?;
                super::warn_precision(precision, device);
                epirank_train::bench::rrt_step(batch, warmup, iters, precision, device)?
            };
            if json {
                let v = serde_json::json!({
                    "bench": "rrt-step", "impl": "epirank", "batch": t.batch,
                    "precision": precision, "threads": tch::get_num_threads(), "ms": t.ms,
                });
                emit(&format!("{v}\n"));
            } else {
                emit(&format!(
                    "rrt-step: batch {} ({} pairs), {precision}, {} threads: {:.1} ms per step (median of {iters})\n",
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
