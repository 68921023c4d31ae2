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
            json,
        } => {
            if queries == 0 || k == 0 || ef < k {
                anyhow::bail!("--queries and --k must be at least 1, and --ef at least --k");
            }
            let p = epirank_search::ann::AnnParams {
                ef_construction,
                ef_search: ef,
                seed: 0,
            };
            let b = epirank_search::bench::bench_knn(n, queries, k, &p)?;
            if json {
                let mut v = serde_json::to_value(&b)?;
                v["bench"] = serde_json::json!("knn");
                emit(&format!("{v}\n"));
            } else {
                emit(&format!(
                    "knn: {} descriptors × {}, top {}, {} threads: exact {:.2} ms/query; HNSW (efC {}, ef {}) built in {:.1} s, {:.2} ms/query, recall@{} {:.4}\n",
                    b.n, b.dim, b.k, b.threads, b.exact_ms, b.ef_construction, b.ef_search, b.build_s, b.ann_ms, b.k, b.recall
                ));
            }
            Ok(())
        }
        BenchCommand::Search {
            n,
            queries,
            k,
            rerank_k,
            json,
            device,
        } => {
            if n < 2 || queries == 0 || k == 0 {
                anyhow::bail!("--n must be at least 2, --queries and --k at least 1");
            }
            if device.resolve()? != tch::Device::Cpu {
                anyhow::bail!("bench search runs on the CPU (pass --device cpu)");
            }
            let b = epirank_search::bench::bench_search(n, queries, k, rerank_k, 0)?;
            if json {
                let mut v = serde_json::to_value(&b)?;
                v["bench"] = serde_json::json!("search");
                emit(&format!("{v}\n"));
            } else {
                emit(&format!(
                    "search: 1 query against {} images, {} threads: global top {} {:.1} ms; with the RRT on the top {} {:.1} ms (medians of {})\n",
                    b.n, b.threads, b.k, b.global_ms, b.rerank_k, b.rerank_ms, b.queries
                ));
            }
            Ok(())
        }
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
