//! `epirank bench search`: one query against an index of `n` images, with
//! and without the RRT reranking its global top K. The index is synthetic
//! (random unit descriptors and random local tokens — search time does not
//! depend on what the images show), held in memory; the RRT is the paper's
//! architecture with random weights (same cost as a trained one).

use std::time::Instant;

use anyhow::Result;
use epirank_data::manifest::ManifestRecord;
use epirank_model::model::{ModelConfig, RetrievalModel, EMBED_DIM};
use epirank_model::precision::Precision;
use epirank_model::rrt::{Rrt, RrtConfig};
use epirank_train::bench::median;
use epirank_train::evaluate::Score;
use tch::{Device, Kind, Tensor};

use crate::index::{Index, IndexInfo, INDEX_FORMAT};
use crate::search::{search, Query, Reranker, SearchOptions};

/// Median milliseconds per query.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SearchBench {
    pub n: usize,
    pub queries: usize,
    pub k: usize,
    pub rerank_k: usize,
    pub precision: Precision,
    pub threads: i32,
    /// Global top-K only.
    pub global_ms: f64,
    /// Global top-K, then the RRT on the top `rerank_k`.
    pub rerank_ms: f64,
}

/// An in-memory index of `global` (`[n, dim]`) and optional `local`
/// tokens, its records named `synthetic/NNNNNNN.jpg` in clusters of 5.
fn synthetic_index(
    global: Vec<f32>,
    dim: usize,
    local: Option<Tensor>,
    grid: u32,
    model: &str,
) -> Result<Index> {
    let records = (0..global.len() / dim)
        .map(|i| ManifestRecord {
            path: format!("synthetic/{i:07}.jpg"),
            instance: format!("i{}", i / 5),
            category: "synthetic".into(),
            split: "index".into(),
            mask: None,
            camera: None,
            extra_view: false,
        })
        .collect();
    let info = IndexInfo {
        format: INDEX_FORMAT.into(),
        model: model.into(),
        model_hash: model.into(),
        image_size: 224,
        grid,
        dim,
        local: local.is_some(),
        root: "/".into(),
        segments: Vec::new(),
    };
    Index::from_parts(info, records, global, local)
}

/// Times `queries` single-query searches of a synthetic `n`-image index.
pub fn bench_search(
    n: usize,
    queries: usize,
    k: usize,
    rerank_k: usize,
    precision: Precision,
    seed: i64,
) -> Result<SearchBench> {
    tch::manual_seed(seed);
    let model = RetrievalModel::new(ModelConfig::default(), Device::Cpu);
    let s = model.config.grid();
    let d = EMBED_DIM;
    let unit = |t: Tensor| &t / t.norm_scalaropt_dim(2.0, [1i64].as_slice(), true);
    let global = unit(Tensor::randn([n as i64, d], (Kind::Float, Device::Cpu)));
    let local = Tensor::randn([n as i64, s * s, d], (Kind::Float, Device::Cpu));
    let index = synthetic_index(
        Vec::<f32>::try_from(global.flatten(0, -1))?,
        d as usize,
        Some(local),
        s as u32,
        "random",
    )?;
    let qs: Vec<Query> = (0..queries)
        .map(|_| -> Result<Query> {
            let g = unit(Tensor::randn([1, d], (Kind::Float, Device::Cpu)));
            Ok(Query {
                name: "q".into(),
                global: Vec::<f32>::try_from(g.flatten(0, -1))?,
                local: Some(Tensor::randn([s * s, d], (Kind::Float, Device::Cpu))),
                in_index: None,
            })
        })
        .collect::<Result<_>>()?;
    let rr = Reranker::new(&model, Score::Logit, precision);
    let opt = SearchOptions { k, rerank_k };
    let time = |rerank: bool| -> Result<f64> {
        // One untimed query first (allocations, thread pools).
        search(&index, &qs[..1], rerank.then_some(&rr), &opt)?;
        let mut t = Vec::new();
        for q in &qs {
            let t0 = Instant::now();
            search(&index, std::slice::from_ref(q), rerank.then_some(&rr), &opt)?;
            t.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        Ok(median(t))
    };
    Ok(SearchBench {
        n,
        queries,
        k,
        rerank_k,
        precision,
        threads: tch::get_num_threads(),
        global_ms: time(false)?,
        rerank_ms: time(true)?,
    })
}

/// Exact against approximate global search of `n` clustered descriptors.
#[derive(Debug, Clone, serde::Serialize)]
pub struct KnnBench {
    pub n: usize,
    pub dim: usize,
    pub queries: usize,
    pub k: usize,
    pub ef_construction: usize,
    pub ef_search: usize,
    pub threads: usize,
    /// Validating and packing the index for exact search (once), seconds.
    pub pack_s: f64,
    /// Exact search of all the queries at once (blocks of up to 1,024): median ms.
    pub exact_batch_ms: f64,
    /// The same per query.
    pub exact_ms: f64,
    /// Building the HNSW graph, seconds (NaN: not measured).
    pub build_s: f64,
    /// HNSW search (candidates rescored exactly): ms per query.
    pub ann_ms: f64,
    /// Mean fraction of the exact top `k` the approximate top `k` holds.
    pub recall: f64,
}

/// Unit descriptors in clusters of 5 (an instance's views): centre + noise.
fn clustered(n: usize, dim: usize, noise: f32, seed: u64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut normal = move || -> f32 {
        // Box–Muller.
        let (u, v): (f32, f32) = (rng.gen_range(1e-7..1.0), rng.gen());
        (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
    };
    let unit = |v: &mut [f32]| {
        let s = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= s);
    };
    let mut out = Vec::with_capacity(n * dim);
    let mut centre = vec![0.0f32; dim];
    for i in 0..n {
        if i % 5 == 0 {
            centre.iter_mut().for_each(|c| *c = normal());
            unit(&mut centre);
        }
        let mut v: Vec<f32> = centre
            .iter()
            .map(|c| c + noise * normal() / (dim as f32).sqrt())
            .collect();
        unit(&mut v);
        out.extend(v);
    }
    out
}

/// Timed repeats of the exact search.
const EXACT_REPEATS: usize = 5;

/// Writes what `benches/knn_faiss.py` needs to search the same data:
/// `base.f32` (`n × dim`) and `queries.f32` (`q × dim`), little-endian f32
/// row-major; `exact.i64` (`q × k`) the exact top `k` found here, best first;
/// `meta.json` the sizes.
fn save_knn(
    dir: &std::path::Path,
    base: &[f32],
    qs: &[Query],
    exact: &[Vec<crate::search::Hit>],
    dim: usize,
    k: usize,
) -> Result<()> {
    use anyhow::Context as _;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let f32s = |v: &mut dyn Iterator<Item = f32>| v.flat_map(f32::to_le_bytes).collect::<Vec<u8>>();
    let write = |name: &str, bytes: Vec<u8>| -> Result<()> {
        epirank_fs::write_atomic(&dir.join(name), &bytes)
            .with_context(|| format!("writing {}", dir.join(name).display()))
    };
    write("base.f32", f32s(&mut base.iter().copied()))?;
    write(
        "queries.f32",
        f32s(&mut qs.iter().flat_map(|q| q.global.iter().copied())),
    )?;
    write(
        "exact.i64",
        exact
            .iter()
            .flat_map(|r| r.iter().map(|h| h.index as i64))
            .flat_map(i64::to_le_bytes)
            .collect(),
    )?;
    let meta = serde_json::json!({"n": base.len() / dim, "dim": dim, "queries": qs.len(), "k": k});
    write("meta.json", serde_json::to_vec_pretty(&meta)?)
}

/// Times exact and HNSW search of `queries` queries (views of the indexed
/// clusters not in the index) over `n` clustered descriptors.
pub fn bench_knn(
    n: usize,
    queries: usize,
    k: usize,
    p: &crate::ann::AnnParams,
    save: Option<&std::path::Path>,
    approximate: bool,
) -> Result<KnnBench> {
    let dim = EMBED_DIM as usize;
    if queries * 5 > n {
        anyhow::bail!("--queries must be at most n / 5");
    }
    let all = clustered(n, dim, 1.0, 7);
    // The first view of each of the first `queries` clusters queries; the
    // index holds every other descriptor (so each query has its cluster's
    // four other views there).
    let is_query = |i: usize| i.is_multiple_of(5) && i / 5 < queries;
    let qs: Vec<Query> = (0..queries)
        .map(|c| Query {
            name: format!("q{c}"),
            global: all[c * 5 * dim..(c * 5 + 1) * dim].to_vec(),
            local: None,
            in_index: None,
        })
        .collect();
    let global: Vec<f32> = (0..n)
        .filter(|&i| !is_query(i))
        .flat_map(|i| all[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    let n = n - queries;
    let mut index = synthetic_index(global, dim, None, 7, "synthetic")?;
    let opt = SearchOptions { k, rerank_k: 0 };
    let t0 = Instant::now();
    index.packed()?;
    let pack_s = t0.elapsed().as_secs_f64();
    // One untimed search, then the median of `EXACT_REPEATS`.
    let exact = search(&index, &qs, None, &opt)?;
    let mut times = Vec::with_capacity(EXACT_REPEATS);
    for _ in 0..EXACT_REPEATS {
        let t0 = Instant::now();
        let again = search(&index, &qs, None, &opt)?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        debug_assert_eq!(again, exact);
    }
    let exact_batch_ms = median(times);
    let exact_ms = exact_batch_ms / queries as f64;
    if let Some(dir) = save {
        save_knn(dir, index.global(), &qs, &exact, dim, k)?;
    }
    let (build_s, ann_ms, recall) = if approximate {
        let t0 = Instant::now();
        index.build_ann(p);
        let build_s = t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        let approx: Vec<Vec<crate::search::Hit>> = qs
            .iter()
            .map(|q| search(&index, std::slice::from_ref(q), None, &opt).map(|mut r| r.remove(0)))
            .collect::<Result<_>>()?;
        let ann_ms = t0.elapsed().as_secs_f64() * 1e3 / queries as f64;
        let recall = exact
            .iter()
            .zip(&approx)
            .map(|(e, a)| {
                let want: std::collections::HashSet<usize> = e.iter().map(|h| h.index).collect();
                a.iter().filter(|h| want.contains(&h.index)).count() as f64 / e.len().max(1) as f64
            })
            .sum::<f64>()
            / queries as f64;
        (build_s, ann_ms, recall)
    } else {
        (f64::NAN, f64::NAN, f64::NAN)
    };
    Ok(KnnBench {
        n,
        dim,
        queries,
        k,
        ef_construction: p.ef_construction,
        ef_search: p.ef_search,
        threads: rayon::current_num_threads(),
        pack_s,
        exact_batch_ms,
        exact_ms,
        build_s,
        ann_ms,
        recall,
    })
}

/// The RRT's reranking of `pairs` query–candidate pairs: median ms of a
/// batch and the rate it reaches.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RerankBench {
    pub pairs: usize,
    pub precision: Precision,
    pub threads: i32,
    /// Median milliseconds per batch of `pairs`.
    pub ms: f64,
    /// Every timed batch, ms.
    pub all_ms: Vec<f64>,
    /// Arithmetic of one batch (multiply–adds × 2), GFLOP.
    pub gflop: f64,
    /// `gflop / (ms / 1000)`.
    pub gflops: f64,
}

/// Floating-point operations of one RRT pair (multiply–adds × 2): per
/// layer the QKV, output and two feed-forward projections of `L = 2s² + 2`
/// tokens and the two attention products; the classifier is negligible.
pub fn rrt_flop_per_pair(cfg: &RrtConfig, s: i64) -> f64 {
    let l = (2 * s * s + 2) as f64;
    let d = cfg.d_model as f64;
    let ff = cfg.ff as f64;
    let per_layer = 2.0 * l * d * (3.0 * d) // QKV
        + 2.0 * l * d * d // output projection
        + 2.0 * 2.0 * l * d * ff // feed-forward, two GEMMs
        + 2.0 * 2.0 * l * l * d; // Q·Kᵀ and P·V over all heads
    per_layer * cfg.layers as f64
}

/// Times the RRT scorer ([`epirank_model::rrt::RrtScorer`], the path
/// `search --rerank` and every reranking evaluation take) on `pairs`
/// random 7×7×128 token-map pairs with the paper's RRT (random weights):
/// `warmup` untimed batches, then the median of `iters`.
pub fn bench_rerank(
    pairs: usize,
    precision: Precision,
    warmup: usize,
    iters: usize,
    device: Device,
) -> Result<RerankBench> {
    tch::manual_seed(0);
    let vs = tch::nn::VarStore::new(device);
    let cfg = RrtConfig::paper();
    let rrt = Rrt::new(&vs.root() / "matcher", cfg);
    let s = 7;
    let scorer = rrt.scorer(s, precision);
    let o = (Kind::Float, device);
    // One query against `pairs` candidates, as in search.
    let q = Tensor::randn([1, cfg.d_model, s, s], o).expand([pairs as i64, -1, -1, -1], false);
    let c = Tensor::randn([pairs as i64, cfg.d_model, s, s], o);
    let mut all_ms = Vec::with_capacity(iters);
    for i in 0..warmup + iters {
        let t0 = Instant::now();
        let l = scorer.score(&q, &c, None);
        // Reading the logits back is part of every rerank.
        let v = Vec::<f32>::try_from(&l.to_device(Device::Cpu))?;
        if !v.iter().all(|x| x.is_finite()) {
            anyhow::bail!("the RRT gave a non-finite logit in {precision}");
        }
        if i >= warmup {
            all_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    let ms = median(all_ms.clone());
    let gflop = rrt_flop_per_pair(&cfg, s) * pairs as f64 / 1e9;
    Ok(RerankBench {
        pairs,
        precision,
        threads: tch::get_num_threads(),
        ms,
        all_ms,
        gflop,
        gflops: gflop / (ms / 1e3),
    })
}

/// The GEMM rate libtorch reaches on this machine: a `size`² × `size`²
/// matmul in `precision`, median of `iters` after one warm-up, GFLOP/s.
pub fn gemm_peak(size: i64, precision: Precision, iters: usize, device: Device) -> Result<f64> {
    tch::manual_seed(0);
    let o = (precision.kind(), device);
    let a = Tensor::randn([size, size], o);
    let b = Tensor::randn([size, size], o);
    let mut t = Vec::with_capacity(iters);
    for i in 0..=iters {
        let t0 = Instant::now();
        let c = a.matmul(&b);
        let _ = c.sum(Kind::Float).double_value(&[]);
        if i > 0 {
            t.push(t0.elapsed().as_secs_f64());
        }
    }
    Ok(2.0 * (size as f64).powi(3) / median(t) / 1e9)
}

#[cfg(test)]
mod tests {
    #[test]
    fn rerank_bench_counts_the_paper_s_arithmetic() {
        // 424 MFLOP per pair for the paper's RRT on 7×7 grids (issue #13).
        let f = super::rrt_flop_per_pair(&epirank_model::rrt::RrtConfig::paper(), 7);
        assert!((f / 1e6 - 423.936).abs() < 1e-3, "{f}");
        let b = super::bench_rerank(
            3,
            epirank_model::precision::Precision::Fp32,
            0,
            2,
            tch::Device::Cpu,
        )
        .unwrap();
        assert_eq!((b.pairs, b.all_ms.len()), (3, 2));
        assert!(b.ms > 0.0 && (b.gflop - 3.0 * f / 1e9).abs() < 1e-9);
    }

    #[test]
    fn knn_bench_recall_is_high_on_a_small_index() {
        let p = crate::ann::AnnParams {
            ef_construction: 100,
            ef_search: 100,
            seed: 0,
        };
        let b = super::bench_knn(2000, 20, 10, &p, None, true).unwrap();
        assert!(b.recall > 0.9 && b.recall <= 1.0, "{}", b.recall);
    }

    #[test]
    fn bench_runs_on_a_small_index() {
        let b =
            super::bench_search(40, 2, 5, 3, epirank_model::precision::Precision::Fp32, 0).unwrap();
        assert_eq!((b.n, b.k, b.rerank_k), (40, 5, 3));
        assert!(b.global_ms > 0.0 && b.rerank_ms > b.global_ms);
    }
}
