//! Evaluation of a trained RRT on a feature cache: the global ranking and
//! the ranking after the RRT rescored each query's top-K (paper Sec. 5.1,
//! Table 1), and the attention–epipolar agreement of the last layer's
//! cross-attention (how much attention falls on ground-truth epipolar
//! cells, against chance).

use anyhow::{Context, Result};
use epirank_geometry::GuideRule;
use epirank_model::model::RetrievalModel;
use epirank_model::rrt::HeadReduction;
use epirank_retrieval::{merge_reranked_scored, rank_by_scores, ranking_ranks, Metrics};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::Module;
use tch::{Device, Kind, Tensor};

use crate::cache::{instances_of, FeatureCache};
use crate::rerank::{epe_angles, epe_batch, guides_of};

/// Metrics of the global ranking, and of the ranking after the RRT
/// rescored each query's global top-`k` (followed by the rest of the
/// global ranking). With `epe_oracle` the RRT gets the EPE of the true F
/// for candidates of the query's instance and of a random F otherwise — an
/// oracle upper bound, not the paper's EPE row (its test-time F needs a
/// pseudo-geometry estimator).
pub fn evaluate_reranking(
    model: &RetrievalModel,
    cache: &FeatureCache,
    global: &Tensor,
    k: usize,
    ks: &[usize],
    epe_oracle: bool,
    seed: u64,
) -> Result<(Metrics, Metrics)> {
    let device = cache.maps.device();
    let n = cache.len();
    let g = global.to_device(Device::Cpu);
    let sims = g.matmul(&g.transpose(0, 1));
    let tokens = tch::no_grad(|| model.remap_local.forward(&cache.maps));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut global_rankings = Vec::with_capacity(n);
    let mut reranked = Vec::with_capacity(n);
    let bar = indicatif::ProgressBar::new(n as u64).with_style(
        indicatif::ProgressStyle::with_template("rerank [{bar:30}] {pos}/{len} queries {per_sec}")
            .expect("template"),
    );
    for q in 0..n {
        let scores = Vec::<f32>::try_from(&sims.get(q as i64))?;
        let ranking = rank_by_scores(&scores, Some(q as u32))?;
        let top: Vec<u32> = ranking.iter().copied().take(k).collect();
        let ix: Vec<i64> = top.iter().map(|&j| j as i64).collect();
        let cand = tokens.index_select(0, &Tensor::from_slice(&ix).to_device(device));
        let src = tokens
            .get(q as i64)
            .unsqueeze(0)
            .expand([ix.len() as i64, -1, -1, -1], false);
        let epe = if epe_oracle {
            let c1: Vec<_> = top.iter().map(|_| cache.cameras[q].clone()).collect();
            let c2: Vec<_> = top
                .iter()
                .map(|&j| cache.cameras[j as usize].clone())
                .collect();
            let m: Vec<bool> = top
                .iter()
                .map(|&j| cache.labels[j as usize] == cache.labels[q])
                .collect();
            Some(epe_batch(&c1, &c2, &m, cache.s, &mut rng, device)?)
        } else {
            None
        };
        let logits = tch::no_grad(|| {
            model
                .matcher
                .forward(&src, &cand, epe.as_ref().map(|(x, y)| (x, y)), None)
                .logits
        });
        let l = Vec::<f32>::try_from(&logits.to_device(Device::Cpu))?;
        let pairs: Vec<(u32, f32)> = top.iter().copied().zip(l).collect();
        reranked.push(merge_reranked_scored(&ranking, &pairs)?);
        global_rankings.push(ranking);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let gm = Metrics::from_ranks(&ranking_ranks(&global_rankings, &cache.labels, None)?, ks)?;
    let rm = Metrics::from_ranks(&ranking_ranks(&reranked, &cache.labels, None)?, ks)?;
    Ok((gm, rm))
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
