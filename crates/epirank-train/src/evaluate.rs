//! Evaluation of a trained RRT on a feature cache: the global ranking and
//! the ranking after the RRT rescored each query's top-K (paper Sec. 5.1,
//! Table 1), and the attention–epipolar agreement of the last layer's
//! cross-attention (how much attention falls on ground-truth epipolar
//! cells, against chance).

use anyhow::{Context, Result};
use epirank_geometry::GuideRule;
use epirank_model::loss::CONTRASTIVE_TEMPERATURE;
use epirank_model::model::RetrievalModel;
use epirank_model::precision::Precision;
use epirank_model::rrt::HeadReduction;
use epirank_retrieval::{
    merge_reranked_scored, rank_by_scores, ranking_ranks, Metrics, QueryRanks,
};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::Module;
use tch::{Device, Kind, Tensor};

use crate::cache::{instances_of, FeatureCache};
use crate::rerank::{epe_angles, epe_batch, epe_batch_of, guides_of};

/// Each query's global ranking and the RRT's logits for its global top-k:
/// everything the pure and the fused reranked rankings are made of.
pub struct Rescored {
    /// Items of the cache (the gallery).
    pub n: usize,
    /// The items that query, ascending (all of them, or a validation
    /// split's queries against a larger gallery).
    pub queries: Vec<usize>,
    /// Per query: the full global ranking (itself excluded).
    pub global: Vec<Vec<u32>>,
    /// Per query: global similarity and RRT logit of each of its top-k, in
    /// global order.
    pub top: Vec<Vec<(u32, f32, f32)>>,
}

/// How the reranked score of a candidate is formed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Score {
    /// The RRT's match logit alone (the paper's reranking).
    Logit,
    /// `cos / τ + w · logit` (τ = the contrastive temperature): the global
    /// similarity fused with the RRT's evidence.
    Fused { w: f64 },
}

impl Score {
    /// The form a checkpoint's sidecar records (`"ranks_by"`):
    /// `{"score": "logit"}` or `{"score": "fused", "w": w}`.
    pub fn to_json(&self) -> serde_json::Value {
        match self {
            Score::Logit => serde_json::json!({"score": "logit"}),
            Score::Fused { w } => serde_json::json!({"score": "fused", "w": w}),
        }
    }

    /// Reads [`Self::to_json`]'s form back; `None` for anything else.
    pub fn from_json(v: &serde_json::Value) -> Option<Score> {
        match v["score"].as_str()? {
            "logit" => Some(Score::Logit),
            "fused" => v["w"]
                .as_f64()
                .filter(|w| w.is_finite())
                .map(|w| Score::Fused { w }),
            _ => None,
        }
    }
}

impl Rescored {
    /// Metrics over the queries of per-query rankings.
    fn metrics_of(&self, rankings: Vec<Vec<u32>>, labels: &[u32], ks: &[usize]) -> Result<Metrics> {
        let mut full = vec![Vec::new(); self.n];
        for (&q, r) in self.queries.iter().zip(rankings) {
            full[q] = r;
        }
        let ranks = ranking_ranks(&full, labels, None)?;
        let mine: Vec<_> = self.queries.iter().map(|&q| ranks[q].clone()).collect();
        Ok(Metrics::from_ranks(&mine, ks)?)
    }

    /// Metrics of the global ranking.
    pub fn global_metrics(&self, labels: &[u32], ks: &[usize]) -> Result<Metrics> {
        self.metrics_of(self.global.clone(), labels, ks)
    }

    /// The reranked rankings: each query's top-k by `score`, then the rest
    /// of its global ranking.
    pub fn rankings(&self, score: Score) -> Result<Vec<Vec<u32>>> {
        self.global
            .iter()
            .zip(&self.top)
            .map(|(g, top)| {
                let pairs: Vec<(u32, f32)> = top
                    .iter()
                    .map(|&(j, cos, logit)| {
                        let v = match score {
                            Score::Logit => logit as f64,
                            Score::Fused { w } => {
                                cos as f64 / CONTRASTIVE_TEMPERATURE + w * logit as f64
                            }
                        };
                        (j, v as f32)
                    })
                    .collect();
                Ok(merge_reranked_scored(g, &pairs)?)
            })
            .collect()
    }

    /// Metrics of the reranked ranking.
    pub fn metrics(&self, labels: &[u32], ks: &[usize], score: Score) -> Result<Metrics> {
        self.metrics_of(self.rankings(score)?, labels, ks)
    }

    /// Each query's positive ranks in the reranked ranking (what its
    /// metrics, PR curve and overlap bins are made of).
    pub fn query_ranks(&self, labels: &[u32], score: Score) -> Result<Vec<QueryRanks>> {
        let mut full = vec![Vec::new(); self.n];
        for (&q, r) in self.queries.iter().zip(self.rankings(score)?) {
            full[q] = r;
        }
        let ranks = ranking_ranks(&full, labels, None)?;
        Ok(self.queries.iter().map(|&q| ranks[q].clone()).collect())
    }

    /// The fusion weight of [`FUSION_WEIGHTS`] with the best R@1 (then
    /// mAP; then the smaller weight) and its metrics. Choose it on a
    /// validation split only.
    pub fn best_fusion(&self, labels: &[u32], ks: &[usize]) -> Result<(f64, Metrics)> {
        let mut best: Option<(f64, Metrics)> = None;
        for &w in FUSION_WEIGHTS {
            let m = self.metrics(labels, ks, Score::Fused { w })?;
            let better = match &best {
                None => true,
                Some((_, b)) => (m.r_at_k[0].1, m.map) > (b.r_at_k[0].1, b.map),
            };
            if better {
                best = Some((w, m));
            }
        }
        Ok(best.expect("FUSION_WEIGHTS is not empty"))
    }
}

/// Which geometry the EPE of a reranking gets.
#[derive(Clone, Copy)]
pub enum Epe<'g> {
    /// No EPE (every row but the EPE ones).
    Off,
    /// The true `F` for candidates of the query's instance, a random one
    /// otherwise: an upper bound (`rrt-epe-oracle`).
    Oracle,
    /// `F` estimated from each query–candidate image pair where reliable, a
    /// random one otherwise: the paper's EPE row (`rrt-epe`). Image indices
    /// are the cache's.
    Estimated(&'g crate::test_geometry::TestGeometry),
}

impl From<bool> for Epe<'_> {
    /// `true`: the oracle.
    fn from(oracle: bool) -> Self {
        if oracle {
            Epe::Oracle
        } else {
            Epe::Off
        }
    }
}

/// Weights `w` of the fused score tried on validation: 0 is the global
/// ranking itself; the logits of a trained RRT are O(1–10), the similarity
/// term `cos / 0.05` spans O(10) over a top-k.
pub const FUSION_WEIGHTS: &[f64] = &[0.0, 0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0];

/// The global ranking of every query of `cache` (descriptors `global`) and
/// the RRT's logits for its top `k`; the queries are the first `queries`
/// items (`None`: all), the gallery all of them. `epe` picks the EPE's
/// geometry ([`Epe`]; a `bool` means the oracle or none).
pub fn rescore<'g>(
    model: &RetrievalModel,
    cache: &FeatureCache,
    global: &Tensor,
    k: usize,
    queries: Option<usize>,
    epe: impl Into<Epe<'g>>,
    seed: u64,
) -> Result<Rescored> {
    // The inference path `search --rerank` takes, in fp32 so that every
    // evaluated number stays comparable across machines.
    rescore_as(
        model,
        cache,
        global,
        k,
        queries,
        epe,
        seed,
        Precision::Fp32,
        Order::QueryFirst,
    )
}

/// Which image of a pair goes first into the RRT (`[CLS] first [SEP]
/// second`). The transformer is not symmetric in its two inputs, so the
/// two orders give two different logits for the same pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// `[CLS] query [SEP] candidate`: the training and search order.
    QueryFirst,
    /// `[CLS] candidate [SEP] query`.
    CandidateFirst,
}

/// [`rescore`] at a given precision and pair order (diagnostics: bf16 for
/// speed, the swapped order for a symmetrised score). The EPE needs the
/// query first.
#[allow(clippy::too_many_arguments)]
pub fn rescore_as<'g>(
    model: &RetrievalModel,
    cache: &FeatureCache,
    global: &Tensor,
    k: usize,
    queries: Option<usize>,
    epe: impl Into<Epe<'g>>,
    seed: u64,
    precision: Precision,
    order: Order,
) -> Result<Rescored> {
    let epe = epe.into();
    if order == Order::CandidateFirst && !matches!(epe, Epe::Off) {
        anyhow::bail!("the EPE rescoring puts the query first; it has no swapped order");
    }
    let scorer = model.matcher.scorer(cache.s as i64, precision);
    let device = cache.maps.device();
    let n = cache.len();
    let nq = queries.unwrap_or(n).min(n);
    let g = global.to_device(Device::Cpu);
    // Rows of the queries only, against the whole gallery.
    let sims = g.narrow(0, 0, nq as i64).matmul(&g.transpose(0, 1));
    let tokens = tch::no_grad(|| model.remap_local.forward(&cache.maps));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Rescored {
        n,
        queries: (0..nq).collect(),
        global: Vec::with_capacity(nq),
        top: Vec::with_capacity(nq),
    };
    let bar = indicatif::ProgressBar::new(nq as u64).with_style(
        indicatif::ProgressStyle::with_template("rerank [{bar:30}] {pos}/{len} queries {per_sec}")
            .expect("template"),
    );
    for q in 0..nq {
        let scores = Vec::<f32>::try_from(&sims.get(q as i64))?;
        let ranking = rank_by_scores(&scores, Some(q as u32))?;
        let top: Vec<u32> = ranking.iter().copied().take(k).collect();
        let ix: Vec<i64> = top.iter().map(|&j| j as i64).collect();
        let cand = tokens.index_select(0, &Tensor::from_slice(&ix).to_device(device));
        let src = tokens
            .get(q as i64)
            .unsqueeze(0)
            .expand([ix.len() as i64, -1, -1, -1], false);
        let c1: Vec<_> = top.iter().map(|_| cache.cameras[q].clone()).collect();
        let c2: Vec<_> = top
            .iter()
            .map(|&j| cache.cameras[j as usize].clone())
            .collect();
        let epe = match epe {
            Epe::Off => None,
            Epe::Oracle => {
                let m: Vec<bool> = top
                    .iter()
                    .map(|&j| cache.labels[j as usize] == cache.labels[q])
                    .collect();
                Some(epe_batch(&c1, &c2, &m, cache.s, &mut rng, device)?)
            }
            Epe::Estimated(geo) => {
                let fs = top
                    .iter()
                    .map(|&j| geo.f(q, j as usize))
                    .collect::<Result<Vec<_>>>()?;
                Some(epe_batch_of(&c1, &c2, &fs, cache.s, &mut rng, device)?)
            }
        };
        let logits = match order {
            Order::QueryFirst => scorer.score(&src, &cand, epe.as_ref().map(|(x, y)| (x, y))),
            Order::CandidateFirst => scorer.score(&cand, &src, None),
        };
        let l = Vec::<f32>::try_from(&logits.to_device(Device::Cpu))?;
        out.top.push(
            top.iter()
                .zip(l)
                .map(|(&j, logit)| (j, scores[j as usize], logit))
                .collect(),
        );
        out.global.push(ranking);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(out)
}

/// Metrics of the global ranking, and of the ranking after the RRT
/// rescored each query's global top-`k` by its logit (followed by the rest
/// of the global ranking); see [`rescore`].
pub fn evaluate_reranking(
    model: &RetrievalModel,
    cache: &FeatureCache,
    global: &Tensor,
    k: usize,
    ks: &[usize],
    epe_oracle: bool,
    seed: u64,
) -> Result<(Metrics, Metrics)> {
    let r = rescore(model, cache, global, k, None, epe_oracle, seed)?;
    Ok((
        r.global_metrics(&cache.labels, ks)?,
        r.metrics(&cache.labels, ks, Score::Logit)?,
    ))
}

/// Attention–epipolar agreement (issue "Training", item 8) on up to
/// `max_pairs` matching pairs of the cache: the fraction of the last layer's
/// cross-attention mass (softmax of the raw logits over the other image's
/// cells, mean over heads, both directions) that falls on ground-truth
/// epipolar cells, and the same fraction for uniform attention (the guide
/// density, i.e. chance). Rows with an empty guide are left out. An EPE
/// model gets the true F's encoding (these are matching pairs).
pub fn attention_agreement(
    model: &RetrievalModel,
    cache: &FeatureCache,
    max_pairs: usize,
    epe: bool,
    seed: u64,
) -> Result<Option<(f64, f64)>> {
    let device = cache.maps.device();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pairs = Vec::new();
    for views in instances_of(&cache.labels) {
        for (k, &a) in views.iter().enumerate() {
            for &b in &views[k + 1..] {
                pairs.push((a, b));
            }
        }
    }
    pairs.shuffle(&mut rng);
    let (mut mass, mut chance, mut rows) = (0.0, 0.0, 0usize);
    let tokens = tch::no_grad(|| model.remap_local.forward(&cache.maps));
    for &(a, b) in pairs.iter().take(max_pairs) {
        let (Some(c1), Some(c2)) = (&cache.cameras[a], &cache.cameras[b]) else {
            continue;
        };
        let Some((g12, g21)) = guides_of(c1, c2, cache.s, GuideRule::Band) else {
            continue;
        };
        let angles = if epe {
            let (x, y) = epe_angles(c1, c2, true, cache.s, &mut rng)?;
            let t = |v: Vec<f32>| Tensor::from_slice(&v).unsqueeze(0).to_device(device);
            Some((t(x), t(y)))
        } else {
            None
        };
        let out = tch::no_grad(|| {
            model.matcher.forward(
                &tokens.get(a as i64).unsqueeze(0),
                &tokens.get(b as i64).unsqueeze(0),
                angles.as_ref().map(|(x, y)| (x, y)),
                Some(HeadReduction::PerHead),
            )
        });
        for (att, g) in [(out.a12, g12), (out.a21, g21)] {
            let att = att
                .context("attention requested")?
                .softmax(-1, Kind::Float)
                .mean_dim(1, false, Kind::Float)
                .squeeze_dim(0);
            let att = Vec::<f32>::try_from(att.to_device(Device::Cpu).flatten(0, -1))?;
            let n = cache.s * cache.s;
            for i in 0..n {
                let row_g = &g[i * n..(i + 1) * n];
                let ones: f32 = row_g.iter().sum();
                if ones == 0.0 {
                    continue;
                }
                mass += row_g
                    .iter()
                    .zip(&att[i * n..(i + 1) * n])
                    .map(|(g, p)| (g * p) as f64)
                    .sum::<f64>();
                chance += ones as f64 / n as f64;
                rows += 1;
            }
        }
    }
    Ok((rows > 0).then(|| (mass / rows as f64, chance / rows as f64)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 3 queries × 3 candidates: labels [0, 0, 1, 1]; query 0's global
    /// top-3 puts the non-match first, and the RRT's logits fix it.
    fn rescored() -> (Rescored, Vec<u32>) {
        let labels = vec![0, 0, 1, 1];
        let r = Rescored {
            n: 4,
            queries: vec![0, 1, 2, 3],
            global: vec![vec![2, 1, 3], vec![0, 2, 3], vec![3, 0, 1], vec![2, 0, 1]],
            top: vec![
                vec![(2, 0.9, -3.0), (1, 0.8, 4.0)],
                vec![(0, 0.9, 2.0), (2, 0.5, -1.0)],
                vec![(3, 0.7, 1.0), (0, 0.6, 0.0)],
                vec![(2, 0.8, 3.0), (0, 0.1, -2.0)],
            ],
        };
        (r, labels)
    }

    #[test]
    fn fused_scores_span_global_to_logit() {
        let (r, labels) = rescored();
        let g = r.global_metrics(&labels, &[1]).unwrap();
        assert_eq!(g.r_at_k[0].1, 0.75, "query 0 starts with a non-match");
        // w = 0 keeps the global order; a large w is the logit order.
        let zero = r.rankings(Score::Fused { w: 0.0 }).unwrap();
        assert_eq!(zero, r.global);
        let logit = r.rankings(Score::Logit).unwrap();
        assert_eq!(logit[0], vec![1, 2, 3]);
        assert_eq!(r.rankings(Score::Fused { w: 1e4 }).unwrap(), logit);
        // cos/τ: 0.9/0.05 = 18 vs 16; w = 0.25 gives 17.25 vs 17 (global
        // order), w = 0.5 gives 16.5 vs 18 (the match first).
        let quarter = r.rankings(Score::Fused { w: 0.25 }).unwrap();
        assert_eq!(quarter[0][0], 2);
        let half = r.rankings(Score::Fused { w: 0.5 }).unwrap();
        assert_eq!(half[0][0], 1);
        // The chosen weight is the smallest with the best R@1 then mAP.
        let (w, m) = r.best_fusion(&labels, &[1]).unwrap();
        assert_eq!(m.r_at_k[0].1, 1.0);
        assert_eq!(
            w, 0.5,
            "0.25 does not fix query 0; 0.5 is the first that does"
        );
    }
}
