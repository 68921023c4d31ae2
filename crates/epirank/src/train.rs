//! Training on cached backbone features (the frozen-backbone fast path of
//! the paper's "RRT + R50 (frozen)" rows; issue "Training"): the global
//! head with the batch-wise contrastive loss, and the local head + RRT with
//! the match BCE and, optionally, the Epipolar Loss (Sec. 3.3).
//!
//! The cache is a descriptor store extracted with `--model pretrained
//! --local`: its `local` tensor is the frozen backbone map of each image
//! under the test-time transform. The cached path therefore keeps the
//! geometry exact (each image's camera follows its test-time resize and
//! centre crop into `K`, and the pair's guides follow) but loses the random
//! crop/flip augmentation, which would need the backbone in the loop.

use std::path::Path;

use anyhow::{bail, Context, Result};
use epirank_data::manifest::Manifest;
use epirank_data::pipeline::test_plan;
use epirank_geometry::{epipolar_guides, fundamental, Camera, GuideRule};
use epirank_model::loss::{
    contrastive_loss, epipolar_loss, match_loss, max_epipolar_loss, CONTRASTIVE_TEMPERATURE,
};
use epirank_model::model::{l2_normalize, RetrievalModel};
use epirank_model::rrt::HeadReduction;
use epirank_retrieval::{merge_reranked_scored, rank_by_scores, ranking_ranks, Metrics};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// Frozen backbone maps of a split with their labels and (transformed) cameras.
pub struct FeatureCache {
    /// `[N, C, s, s]` on the training device.
    pub maps: Tensor,
    /// Dense instance labels.
    pub labels: Vec<u32>,
    /// Cameras of the network inputs (after the test-time transform).
    pub cameras: Vec<Option<Camera>>,
    /// Grid side `s`.
    pub s: usize,
}

impl FeatureCache {
    /// Loads the cache of `manifest` from a store extracted with `--local`.
    pub fn load(manifest: &Manifest, store: &Path, device: Device) -> Result<Self> {
        let meta = epirank_retrieval::store::read_meta(store)?;
        epirank_retrieval::store::check_store(store, &meta, &manifest.hash, None)?;
        if !meta.model_hash.starts_with("pretrained") {
            bail!(
                "{}: the cache must be extracted with --model pretrained --local (found model {})",
                store.display(),
                meta.model_hash
            );
        }
        let t = epirank_model::weights::read_tensors(store)?;
        let local = t.get("local").with_context(|| {
            format!("{}: no local tokens; extract with --local", store.display())
        })?;
        let (n, cells, c) = local.size3()?;
        let s = meta.grid as i64;
        if cells != s * s || n as usize != manifest.len() {
            bail!(
                "{}: local is {:?}, expected [{}, {}, C]",
                store.display(),
                local.size(),
                manifest.len(),
                s * s
            );
        }
        let maps = local
            .view([n, s, s, c])
            .permute([0, 3, 1, 2])
            .contiguous()
            .to_device(device);
        let cameras = manifest
            .records
            .iter()
            .map(|r| {
                r.camera.as_ref().map(|cam| -> Result<Camera> {
                    let plan = test_plan(cam.width, cam.height, meta.image_size);
                    Ok(plan.transform()?.apply_to_camera(cam)?)
                })
            })
            .map(Option::transpose)
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            maps,
            labels: manifest.instance_labels(),
            cameras,
            s: s as usize,
        })
    }

    /// Number of images.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// Pooled maps `[N, C]` (the input of the global head).
    pub fn pooled(&self) -> Tensor {
        self.maps.mean_dim([2i64, 3].as_slice(), false, Kind::Float)
    }

    fn instances(&self) -> Vec<Vec<usize>> {
        let n = self.labels.iter().max().map_or(0, |m| *m as usize + 1);
        let mut v = vec![Vec::new(); n];
        for (i, &l) in self.labels.iter().enumerate() {
            v[l as usize].push(i);
        }
        v
    }
}

/// Freezes every variable except those whose name starts with one of
/// `prefixes` (the optimiser skips variables without a gradient).
fn thaw_only(model: &mut RetrievalModel, prefixes: &[&str]) {
    model.vs.freeze();
    for (name, t) in model.vs.variables() {
        if prefixes.iter().any(|p| name.starts_with(p)) {
            let _ = t.set_requires_grad(true);
        }
    }
}

fn index(ix: &[usize], device: Device) -> Tensor {
    Tensor::from_slice(&ix.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(device)
}

/// Options of [`train_global`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct GlobalOptions {
    pub epochs: usize,
    /// Instances per batch (2 views each).
    pub instances_per_batch: usize,
    pub lr: f64,
    pub seed: u64,
}

/// Trains the global head `remap` on cached maps with the batch-wise
/// contrastive loss (P instances × 2 views per batch, τ = 0.05, Adam).
/// Returns the mean loss of each epoch.
pub fn train_global(
    model: &mut RetrievalModel,
    cache: &FeatureCache,
    o: &GlobalOptions,
    mut log: impl FnMut(usize, f64),
) -> Result<Vec<f64>> {
    let mut opt = tch::nn::Adam::default().build(&model.vs, o.lr)?;
    // Only the global head trains: freeze everything, then thaw `remap`.
    thaw_only(model, &["remap."]);
    let pooled = cache.pooled();
    let inst: Vec<Vec<usize>> = cache
        .instances()
        .into_iter()
        .filter(|v| v.len() >= 2)
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let mut history = Vec::new();
    for epoch in 0..o.epochs {
        let mut order: Vec<usize> = (0..inst.len()).collect();
        order.shuffle(&mut rng);
        let (mut sum, mut steps) = (0.0, 0);
        for chunk in order.chunks(o.instances_per_batch.max(2)) {
            let mut ix = Vec::new();
            let mut lab = Vec::new();
            for &k in chunk {
                let views: Vec<usize> = inst[k].choose_multiple(&mut rng, 2).copied().collect();
                ix.extend(&views);
                lab.extend([k as i64, k as i64]);
            }
            let x = pooled.index_select(0, &index(&ix, pooled.device()));
            let d = l2_normalize(&model.remap.forward(&x));
            let loss = contrastive_loss(
                &d,
                &Tensor::from_slice(&lab).to_device(d.device()),
                CONTRASTIVE_TEMPERATURE,
            );
            let v = loss.double_value(&[]);
            if !v.is_finite() {
                bail!("non-finite contrastive loss at epoch {epoch}: stopping (the last good checkpoint is kept)");
            }
            opt.backward_step(&loss);
            sum += v;
            steps += 1;
        }
        let mean = sum / steps.max(1) as f64;
        log(epoch, mean);
        history.push(mean);
    }
    model.vs.unfreeze();
    Ok(history)
}

/// Global descriptors `[N, 128]` of cached maps through the trained head.
pub fn global_descriptors(model: &RetrievalModel, cache: &FeatureCache) -> Tensor {
    tch::no_grad(|| l2_normalize(&model.remap.forward(&cache.pooled())))
}

/// Which epipolar term the RRT trains with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
pub enum EpiLoss {
    None,
    Epi,
    MaxEpi,
}

/// Options of [`train_rerank`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct RerankOptions {
    pub epochs: usize,
    /// Anchors per step (each gives one positive and one negative pair).
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// Hard negatives are drawn from the anchor's global top-K.
    pub hard_negative_k: usize,
    pub epi: EpiLoss,
    /// Weight λ of the epipolar term.
    pub lambda: f64,
}

/// Guides `(G12, G21)` `[s², s²]` of two cached images, if both have cameras.
fn pair_guides(cache: &FeatureCache, a: usize, b: usize) -> Option<(Vec<f32>, Vec<f32>)> {
    let (c1, c2) = (cache.cameras[a].as_ref()?, cache.cameras[b].as_ref()?);
    let f = fundamental(c1, c2).ok()?;
    let g = epipolar_guides(
        &f,
        (c1.width, c1.height),
        (c2.width, c2.height),
        cache.s,
        GuideRule::Band,
    )
    .ok()?;
    Some((
        g.g12.iter().map(|&v| v as f32).collect(),
        g.g21.iter().map(|&v| v as f32).collect(),
    ))
}

/// Trains `remap_local` and the RRT on triplets (anchor, positive = another
/// view, negative from the anchor's global top-K) with the match BCE plus
/// λ·(L_EPI or L_MaxEPI) on the positive pairs. Returns per-epoch mean
/// (match, epipolar) losses.
pub fn train_rerank(
    model: &mut RetrievalModel,
    cache: &FeatureCache,
    global: &Tensor,
    o: &RerankOptions,
    mut log: impl FnMut(usize, f64, f64),
) -> Result<Vec<(f64, f64)>> {
    let device = cache.maps.device();
    let mut opt = tch::nn::Adam::default().build(&model.vs, o.lr)?;
    // Only the local head and the RRT train.
    thaw_only(model, &["remap_local.", "matcher."]);
    let inst = cache.instances();
    let sims = tch::no_grad(|| global.matmul(&global.transpose(0, 1))).to_device(Device::Cpu);
    let n = cache.len();
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let s2 = (cache.s * cache.s) as i64;
    let mut history = Vec::new();
    for epoch in 0..o.epochs {
        let mut anchors: Vec<usize> = (0..n)
            .filter(|&i| inst[cache.labels[i] as usize].len() >= 2)
            .collect();
        anchors.shuffle(&mut rng);
        let (mut sm, mut se, mut steps) = (0.0, 0.0, 0);
        for chunk in anchors.chunks(o.batch.max(1)) {
            let (mut src, mut tgt, mut g12, mut g21, mut valid) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for &a in chunk {
                let views: Vec<usize> = inst[cache.labels[a] as usize]
                    .iter()
                    .copied()
                    .filter(|&v| v != a)
                    .collect();
                let p = *views.choose(&mut rng).expect("≥ 2 views");
                src.push(a);
                tgt.push(p);
                match pair_guides(cache, a, p) {
                    Some((x, y)) => {
                        g12.extend(x);
                        g21.extend(y);
                        valid.push(1f32);
                    }
                    None => {
                        g12.extend(std::iter::repeat_n(0f32, (s2 * s2) as usize));
                        g21.extend(std::iter::repeat_n(0f32, (s2 * s2) as usize));
                        valid.push(0.0);
                    }
                }
            }
            for &a in chunk {
                let row = sims.get(a as i64);
                let (_, top) = row.topk((o.hard_negative_k + 1).min(n) as i64, 0, true, true);
                let cands: Vec<usize> = Vec::<i64>::try_from(&top)?
                    .into_iter()
                    .map(|j| j as usize)
                    .filter(|&j| cache.labels[j] != cache.labels[a])
                    .collect();
                let neg = match cands.choose(&mut rng) {
                    Some(&j) => j,
                    None => loop {
                        let j = rng.gen_range(0..n);
                        if cache.labels[j] != cache.labels[a] {
                            break j;
                        }
                    },
                };
                src.push(a);
                tgt.push(neg);
            }
            let b = chunk.len();
            let tokens = |ix: &[usize]| {
                model
                    .remap_local
                    .forward(&cache.maps.index_select(0, &index(ix, device)))
            };
            let want = (o.epi != EpiLoss::None).then_some(HeadReduction::Mean);
            let out = model
                .matcher
                .forward(&tokens(&src), &tokens(&tgt), None, want);
            let labels: Vec<f32> = (0..2 * b).map(|i| if i < b { 1.0 } else { 0.0 }).collect();
            let lm = match_loss(&out.logits, &Tensor::from_slice(&labels).to_device(device));
            let le = match (o.epi, out.a12, out.a21) {
                (EpiLoss::None, _, _) | (_, None, _) | (_, _, None) => {
                    Tensor::zeros([], (Kind::Float, device))
                }
                (kind, Some(a12), Some(a21)) => {
                    let shape = [b as i64, s2, s2];
                    let g12 = Tensor::from_slice(&g12).view(shape).to_device(device);
                    let g21 = Tensor::from_slice(&g21).view(shape).to_device(device);
                    let v = Tensor::from_slice(&valid).to_device(device);
                    let (a12, a21) = (a12.narrow(0, 0, b as i64), a21.narrow(0, 0, b as i64));
                    if kind == EpiLoss::Epi {
                        epipolar_loss(&a12, &a21, &g12, &g21, &v)
                    } else {
                        max_epipolar_loss(&a12, &a21, &g12, &g21, &v)
                    }
                }
            };
            let loss = &lm + &le * o.lambda;
            let (vm, ve) = (lm.double_value(&[]), le.double_value(&[]));
            if !(vm.is_finite() && ve.is_finite()) {
                bail!("non-finite loss at epoch {epoch} (match {vm}, epipolar {ve}): stopping");
            }
            opt.backward_step(&loss);
            sm += vm;
            se += ve;
            steps += 1;
        }
        let k = steps.max(1) as f64;
        log(epoch, sm / k, se / k);
        history.push((sm / k, se / k));
    }
    model.vs.unfreeze();
    Ok(history)
}

/// Metrics of the global ranking, and of the ranking after the RRT
/// rescored each query's global top-`k` (followed by the rest of the
/// global ranking).
pub fn evaluate_reranking(
    model: &RetrievalModel,
    cache: &FeatureCache,
    global: &Tensor,
    k: usize,
    ks: &[usize],
) -> Result<(Metrics, Metrics)> {
    let device = cache.maps.device();
    let n = cache.len();
    let g = global.to_device(Device::Cpu);
    let sims = g.matmul(&g.transpose(0, 1));
    let tokens = tch::no_grad(|| model.remap_local.forward(&cache.maps));
    let mut global_rankings = Vec::with_capacity(n);
    let mut reranked = Vec::with_capacity(n);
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
        let logits = tch::no_grad(|| model.matcher.forward(&src, &cand, None, None).logits);
        let l = Vec::<f32>::try_from(&logits.to_device(Device::Cpu))?;
        let pairs: Vec<(u32, f32)> = top.iter().copied().zip(l).collect();
        reranked.push(merge_reranked_scored(&ranking, &pairs)?);
        global_rankings.push(ranking);
    }
    let gm = Metrics::from_ranks(&ranking_ranks(&global_rankings, &cache.labels, None)?, ks)?;
    let rm = Metrics::from_ranks(&ranking_ranks(&reranked, &cache.labels, None)?, ks)?;
    Ok((gm, rm))
}

/// Attention–epipolar agreement (issue "Training", item 8) on up to
/// `max_pairs` matching pairs of the cache: the fraction of the last layer's
/// cross-attention mass (softmax of the raw logits over the other image's
/// cells, mean over heads, both directions) that falls on ground-truth
/// epipolar cells, and the same fraction for uniform attention (the guide
/// density, i.e. chance). Rows with an empty guide are left out.
pub fn attention_agreement(
    model: &RetrievalModel,
    cache: &FeatureCache,
    max_pairs: usize,
    seed: u64,
) -> Result<Option<(f64, f64)>> {
    let device = cache.maps.device();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pairs = Vec::new();
    for views in cache.instances() {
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
        let Some((g12, g21)) = pair_guides(cache, a, b) else {
            continue;
        };
        let out = tch::no_grad(|| {
            model.matcher.forward(
                &tokens.get(a as i64).unsqueeze(0),
                &tokens.get(b as i64).unsqueeze(0),
                None,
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
    let _ = device;
    Ok((rows > 0).then(|| (mass / rows as f64, chance / rows as f64)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use epirank_model::model::ModelConfig;
    use nalgebra::{Matrix3, Point3, Vector3};

    /// A camera on a circle around the origin looking at it, 224² input.
    fn orbit(az: f64) -> Camera {
        let c = Point3::new(4.0 * az.cos(), 4.0 * az.sin(), 1.0);
        let z = (-c.coords).normalize();
        let x = z.cross(&Vector3::z()).normalize();
        let y = z.cross(&x);
        let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        Camera::new(
            Camera::intrinsics(250.0, 250.0, 111.5, 111.5),
            r,
            -(r * c.coords),
            224,
            224,
        )
        .unwrap()
    }

    /// 6 instances × 3 views of random 320-channel 7×7 maps; views of an
    /// instance share a base map plus noise, so they are learnable.
    fn toy_cache() -> FeatureCache {
        tch::manual_seed(1);
        let base = Tensor::randn([6, 1, 320, 7, 7], (Kind::Float, Device::Cpu));
        let maps = (base.expand([6, 3, 320, 7, 7], false)
            + Tensor::randn([6, 3, 320, 7, 7], (Kind::Float, Device::Cpu)) * 0.5)
            .reshape([18, 320, 7, 7]);
        let labels = (0..18).map(|i| i / 3).collect();
        let cameras = (0..18)
            .map(|i| Some(orbit((i % 3) as f64 * 1.2566)))
            .collect();
        FeatureCache {
            maps,
            labels,
            cameras,
            s: 7,
        }
    }

    fn snapshot(m: &RetrievalModel, prefix: &str) -> Vec<(String, Tensor)> {
        let mut v: Vec<_> =
            m.vs.variables()
                .into_iter()
                .filter(|(k, _)| k.starts_with(prefix))
                .map(|(k, t)| (k, t.detach().copy()))
                .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    fn changed(before: &[(String, Tensor)], m: &RetrievalModel) -> bool {
        let now = m.vs.variables();
        before
            .iter()
            .any(|(k, t)| (t - &now[k]).abs().max().double_value(&[]) > 0.0)
    }

    #[test]
    fn global_head_learns_and_nothing_else_moves() {
        let cache = toy_cache();
        let mut m = RetrievalModel::new(ModelConfig::default(), Device::Cpu);
        let (bb, rrt, head) = (
            snapshot(&m, "backbone."),
            snapshot(&m, "matcher."),
            snapshot(&m, "remap."),
        );
        let o = GlobalOptions {
            epochs: 30,
            instances_per_batch: 6,
            lr: 1e-2,
            seed: 0,
        };
        let hist = train_global(&mut m, &cache, &o, |_, _| {}).unwrap();
        assert!(
            hist[hist.len() - 1] < 0.5 * hist[0],
            "contrastive loss {:?}",
            hist
        );
        assert!(changed(&head, &m), "remap did not train");
        assert!(
            !changed(&bb, &m) && !changed(&rrt, &m),
            "frozen parts moved"
        );
        // Descriptors are unit vectors.
        let g = global_descriptors(&m, &cache);
        let n = g.norm_scalaropt_dim(2.0, [1i64].as_slice(), false);
        assert!((n - 1.0).abs().max().double_value(&[]) < 1e-5);
    }

    #[test]
    fn rrt_trains_with_the_epipolar_loss() {
        let cache = toy_cache();
        let mut m = RetrievalModel::new(
            ModelConfig {
                rrt: epirank_model::rrt::RrtConfig {
                    layers: 2,
                    ff: 128,
                    ..Default::default()
                },
                ..ModelConfig::default()
            },
            Device::Cpu,
        );
        let global = global_descriptors(&m, &cache);
        let (bb, head) = (snapshot(&m, "backbone."), snapshot(&m, "remap."));
        let o = RerankOptions {
            epochs: 8,
            batch: 18,
            lr: 1e-3,
            seed: 0,
            hard_negative_k: 5,
            epi: EpiLoss::Epi,
            lambda: 2e-4,
        };
        let hist = train_rerank(&mut m, &cache, &global, &o, |_, _, _| {}).unwrap();
        let (first, last) = (hist[0], hist[hist.len() - 1]);
        assert!(last.1 < first.1, "epipolar loss did not fall: {hist:?}");
        assert!(
            first.1 > 100.0,
            "the epipolar term was not computed: {hist:?}"
        );
        assert!(!changed(&bb, &m), "the backbone moved");
        // `remap.` also matches `remap_local.`, which trains; check the global head alone.
        let now = m.vs.variables();
        assert!(head
            .iter()
            .filter(|(k, _)| k.starts_with("remap."))
            .all(|(k, t)| (t - &now[k]).abs().max().double_value(&[]) == 0.0));
        // Reranking and agreement run, and agreement is a fraction.
        let (g, r) = evaluate_reranking(&m, &cache, &global, 4, &[1, 10]).unwrap();
        assert_eq!((g.n_queries, r.n_queries), (18, 18));
        let (a, c) = attention_agreement(&m, &cache, 10, 0).unwrap().unwrap();
        assert!((0.0..=1.0).contains(&a) && c > 0.0 && c < 1.0);
    }
}
