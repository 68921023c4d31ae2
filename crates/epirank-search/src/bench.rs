//! `epirank bench search`: one query against an index of `n` images, with
//! and without the RRT reranking its global top K. The index is synthetic
//! (random unit descriptors and random local tokens — search time does not
//! depend on what the images show), held in memory; the RRT is the paper's
//! architecture with random weights (same cost as a trained one).

use std::time::Instant;

use anyhow::Result;
use epirank_data::manifest::ManifestRecord;
use epirank_model::model::{ModelConfig, RetrievalModel, EMBED_DIM};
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
    pub threads: i32,
    /// Global top-K only.
    pub global_ms: f64,
    /// Global top-K, then the RRT on the top `rerank_k`.
    pub rerank_ms: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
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
    let rr = Reranker {
        model: &model,
        score: Score::Logit,
    };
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
    /// Exact scan, queries in blocks of 64: ms per query.
    pub exact_ms: f64,
    /// Building the HNSW graph, seconds.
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

/// Times exact and HNSW search of `queries` queries (views of the indexed
/// clusters not in the index) over `n` clustered descriptors.
pub fn bench_knn(
    n: usize,
    queries: usize,
    k: usize,
    p: &crate::ann::AnnParams,
) -> Result<KnnBench> {
    let dim = EMBED_DIM as usize;
    if queries * 5 > n {
        anyhow::bail!("--queries must be at most n / 5");
    }
    let all = clustered(n, dim, 1.0, 7);
    // The first view of each of the first `queries` clusters queries; the
    // index holds every other descriptor (so each query has its cluster's
    // four other views there).
    let is_query = |i: usize| i % 5 == 0 && i / 5 < queries;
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
    let exact = search(&index, &qs, None, &opt)?;
    let exact_ms = t0.elapsed().as_secs_f64() * 1e3 / queries as f64;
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
    Ok(KnnBench {
        n,
        dim,
        queries,
        k,
        ef_construction: p.ef_construction,
        ef_search: p.ef_search,
        threads: rayon::current_num_threads(),
        exact_ms,
        build_s,
        ann_ms,
        recall,
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn knn_bench_recall_is_high_on_a_small_index() {
        let p = crate::ann::AnnParams {
            ef_construction: 100,
            ef_search: 100,
            seed: 0,
        };
        let b = super::bench_knn(2000, 20, 10, &p).unwrap();
        assert!(b.recall > 0.9 && b.recall <= 1.0, "{}", b.recall);
    }

    #[test]
    fn bench_runs_on_a_small_index() {
        let b = super::bench_search(40, 2, 5, 3, 0).unwrap();
        assert_eq!((b.n, b.k, b.rerank_k), (40, 5, 3));
        assert!(b.global_ms > 0.0 && b.rerank_ms > b.global_ms);
    }
}
