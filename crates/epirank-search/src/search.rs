//! Exact search over an index, with the RRT rescoring each query's global
//! top-K (paper Sec. 5.1).
//!
//! With an approximate index ([`Index::build_ann`]) the candidates come
//! from its HNSW graph and are then scored exactly as below.
//!
//! Global similarities are the cosine of the L2-normalised descriptors,
//! computed with exactly the arithmetic of `epirank eval --store`
//! (`epirank_retrieval::kernel`), and ranked by the crate-wide tie rule
//! (equal score → lower index first), so a search of an index's own images
//! reproduces `eval`'s rankings. A query that is itself in the index never
//! ranks itself. With a reranker, the first `rerank_k` candidates are
//! ordered by the RRT's score — its match logit, or the fused
//! `cos / τ + w · logit` — equal scores keeping their global order, and the
//! rest of the list follows in global order.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use epirank_data::pipeline::{LoadJob, Loader, OnError};
use epirank_model::loss::CONTRASTIVE_TEMPERATURE;
use epirank_model::model::RetrievalModel;
use epirank_model::precision::Precision;
use epirank_model::rrt::RrtScorer;
use epirank_train::cache::batch_tensor;
use epirank_train::evaluate::Score;
use epirank_train::extract::Extractor;
use indicatif::{ProgressBar, ProgressStyle};
use tch::{Device, Tensor};

use crate::index::Index;

/// One query: its descriptors, and where it sits in the index if it is
/// one of the index's images.
pub struct Query {
    /// How results name it (the path given, or its manifest path).
    pub name: String,
    /// `[dim]`, L2-normalised.
    pub global: Vec<f32>,
    /// `[s², 128]` local tokens, where the model has a local head.
    pub local: Option<Tensor>,
    /// Its position in the index (excluded from its own results).
    pub in_index: Option<usize>,
}

impl Query {
    /// The query of the index's own image `i`: its stored descriptors.
    pub fn from_index(index: &Index, i: usize, name: String) -> Self {
        let d = index.info.dim;
        Self {
            name,
            global: index.global()[i * d..(i + 1) * d].to_vec(),
            local: index.local.as_ref().map(|l| l.get(i as i64)),
            in_index: Some(i),
        }
    }
}

/// Embeds the images `files` (named `names` in results) with the index's
/// model `ex`; an image the index holds keeps its position (so that it
/// does not rank itself) but is embedded afresh. An unreadable file is an
/// error naming it.
pub fn embed_queries(
    index: &Index,
    ex: &Extractor,
    files: &[PathBuf],
    names: Vec<String>,
    device: Device,
) -> Result<Vec<Query>> {
    let size = index.info.image_size;
    let jobs: Vec<LoadJob> = files
        .iter()
        .map(|f| LoadJob {
            image: f.clone(),
            mask: None,
            has_camera: false,
            augment_seed: None,
        })
        .collect();
    let mut out = Vec::with_capacity(files.len());
    let mut names = names.into_iter();
    for batch in Loader::start(jobs, size, ex.normalization(), 32, 2, OnError::Fail) {
        let batch = batch.context("reading a query image")?;
        let x = batch_tensor(&batch.samples, size, device);
        let (g, l) = ex.embed(&x);
        let g = g.to_device(Device::Cpu);
        let l = l.to_device(Device::Cpu);
        for (b, &i) in batch.indices.iter().enumerate() {
            let global = Vec::<f32>::try_from(g.get(b as i64))?;
            if global.len() != index.info.dim {
                bail!(
                    "the model gives {}-d descriptors, the index holds {}-d ones",
                    global.len(),
                    index.info.dim
                );
            }
            out.push(Query {
                name: names.next().expect("one name per file"),
                global,
                local: index.info.local.then(|| l.get(b as i64)),
                in_index: index.position_of_file(&files[i]),
            });
        }
    }
    Ok(out)
}

/// How the reranked top is scored.
pub struct Reranker<'a> {
    /// A model with the index's local head (the one the index was made with).
    pub model: &'a RetrievalModel,
    pub score: Score,
    /// Its RRT's inference path, in the chosen precision.
    pub scorer: RrtScorer,
}

impl<'a> Reranker<'a> {
    /// Reranks with `model`'s RRT in `precision`, scoring by `score`.
    pub fn new(model: &'a RetrievalModel, score: Score, precision: Precision) -> Self {
        let scorer = model.matcher.scorer(model.config.grid(), precision);
        Self {
            model,
            score,
            scorer,
        }
    }
}

/// How many results, how many of them reranked.
#[derive(Debug, Clone, Copy)]
pub struct SearchOptions {
    /// Results per query.
    pub k: usize,
    /// Candidates (of the global top) the reranker rescores.
    pub rerank_k: usize,
}

/// One result.
#[derive(Debug, Clone, PartialEq)]
pub struct Hit {
    /// Position in the index.
    pub index: usize,
    /// Cosine similarity of the global descriptors.
    pub global: f32,
    /// The reranker's score, for the candidates it rescored: the RRT's
    /// logit, or the fused `cos / τ + w · logit` under `Score::Fused`.
    pub rerank: Option<f32>,
    /// The RRT's raw match logit, for the candidates it rescored (equal to
    /// `rerank` under `Score::Logit`), so one fused search also yields the
    /// pure RRT ranking.
    pub logit: Option<f32>,
}

/// Queries per pass over the index: each pass streams the packed index
/// once and keeps `BLOCK × depth` candidates.
const BLOCK: usize = 1024;

/// Searches `index` for every query (module docs).
pub fn search(
    index: &Index,
    queries: &[Query],
    reranker: Option<&Reranker>,
    opt: &SearchOptions,
) -> Result<Vec<Vec<Hit>>> {
    if index.is_empty() {
        bail!(
            "{} is empty: add images with `epirank index`",
            index.dir.display()
        );
    }
    if opt.k == 0 {
        bail!("--k must be at least 1");
    }
    let local = match (reranker, &index.local) {
        (Some(_), None) => bail!(
            "{} was made with {}, which has no local head: index with a trained model to rerank",
            index.dir.display(),
            index.info.model
        ),
        (Some(_), Some(l)) => Some(l),
        (None, _) => None,
    };
    let dim = index.info.dim;
    let depth = if reranker.is_some() {
        opt.k.max(opt.rerank_k)
    } else {
        opt.k
    };
    let bar = ProgressBar::new(queries.len() as u64).with_style(
        ProgressStyle::with_template("search [{bar:30}] {pos}/{len} queries {per_sec} eta {eta}")
            .expect("valid template"),
    );
    let mut out = Vec::with_capacity(queries.len());
    for block in queries.chunks(BLOCK) {
        let mut q = Vec::with_capacity(block.len() * dim);
        for query in block {
            if query.global.len() != dim {
                bail!(
                    "query {}: a {}-d descriptor for a {dim}-d index",
                    query.name,
                    query.global.len()
                );
            }
            q.extend_from_slice(&query.global);
        }
        // Exact: one pass over the packed index for the whole block.
        let mut exact = match &index.ann {
            None => {
                let excl: Vec<Option<usize>> = block.iter().map(|q| q.in_index).collect();
                index
                    .packed()?
                    .top_k(&q, depth, &excl)
                    .context("the query descriptors")?
                    .into_iter()
            }
            Some(_) => Vec::new().into_iter(),
        };
        for query in block {
            let (top, global): (Vec<u32>, Vec<f32>) = match &index.ann {
                None => exact
                    .next()
                    .expect("one result per query")
                    .into_iter()
                    .unzip(),
                Some(ann) => {
                    if depth > ann.ef_search() {
                        bail!(
                            "the approximate index returns at most {} candidates (--ef): fewer than the {depth} asked for",
                            ann.ef_search()
                        );
                    }
                    // The graph's candidates, rescored exactly.
                    let mut scored: Vec<(u32, f32)> = ann
                        .candidates(&query.global, query.in_index)
                        .into_iter()
                        .map(|j| {
                            let r = j as usize * dim..(j as usize + 1) * dim;
                            (j, epirank_retrieval::dot(&query.global, &index.global()[r]))
                        })
                        .collect();
                    if let Some(i) = scored.iter().position(|s| !s.1.is_finite()) {
                        bail!("global similarity {i} is not finite: the index or the query is damaged");
                    }
                    scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
                    scored.truncate(depth);
                    scored.into_iter().unzip()
                }
            };
            let mut hits: Vec<Hit> = top
                .iter()
                .zip(&global)
                .map(|(&j, &g)| Hit {
                    index: j as usize,
                    global: g,
                    rerank: None,
                    logit: None,
                })
                .collect();
            if let (Some(rr), Some(local)) = (reranker, local) {
                let m = opt.rerank_k.min(hits.len());
                let ql = query.local.as_ref().with_context(|| {
                    format!("query {}: no local tokens to rerank with", query.name)
                })?;
                let scores = rerank_scores(rr, ql, local, &top[..m])?;
                for (h, logit) in hits[..m].iter_mut().zip(scores) {
                    let v = match rr.score {
                        Score::Logit => logit as f64,
                        Score::Fused { w } => {
                            h.global as f64 / CONTRASTIVE_TEMPERATURE + w * logit as f64
                        }
                    };
                    h.rerank = Some(v as f32);
                    h.logit = Some(logit);
                }
                // Stable: equal scores keep their global order.
                hits[..m].sort_by(|a, b| {
                    b.rerank
                        .unwrap_or(f32::NEG_INFINITY)
                        .total_cmp(&a.rerank.unwrap_or(f32::NEG_INFINITY))
                });
            }
            hits.truncate(opt.k);
            out.push(hits);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(out)
}

/// The RRT's match logits of the query tokens `ql` `[s², d]` against the
/// index's candidates `cand`.
fn rerank_scores(rr: &Reranker, ql: &Tensor, local: &Tensor, cand: &[u32]) -> Result<Vec<f32>> {
    if cand.is_empty() {
        return Ok(Vec::new());
    }
    let device = rr.model.vs.device();
    let ix: Vec<i64> = cand.iter().map(|&j| j as i64).collect();
    let k = ix.len() as i64;
    // Token sequences [m, s², d], the index's layout.
    let c = local
        .index_select(0, &Tensor::from_slice(&ix))
        .to_device(device);
    let q = ql.unsqueeze(0).to_device(device).expand([k, -1, -1], false);
    let logits = rr.scorer.score_tokens(&q, &c, None);
    let v = Vec::<f32>::try_from(&logits.to_device(Device::Cpu))?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        bail!("the RRT's logit for candidate {} is not finite", cand[i]);
    }
    Ok(v)
}
