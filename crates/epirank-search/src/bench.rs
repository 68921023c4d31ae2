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
    let records = (0..n)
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
        model: "random".into(),
        model_hash: "random".into(),
        image_size: model.config.image_size,
        grid: s as u32,
        dim: d as usize,
        local: true,
        root: "/".into(),
        segments: Vec::new(),
    };
    let index = Index::from_parts(
        info,
        records,
        Vec::<f32>::try_from(global.flatten(0, -1))?,
        Some(local),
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

#[cfg(test)]
mod tests {
    #[test]
    fn bench_runs_on_a_small_index() {
        let b = super::bench_search(40, 2, 5, 3, 0).unwrap();
        assert_eq!((b.n, b.k, b.rerank_k), (40, 5, 3));
        assert!(b.global_ms > 0.0 && b.rerank_ms > b.global_ms);
    }
}
