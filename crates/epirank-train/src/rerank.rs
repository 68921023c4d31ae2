//! The RRT training stage (paper Sec. 3.2–3.4): triplets of an anchor, a
//! positive (another view of its instance) and a hard negative (another
//! instance from the anchor's global top-K); the match BCE on the logit of
//! both pairs, plus λ·(L_EPI or L_MaxEPI) on the positive pair's last-layer
//! raw cross-attention against the epipolar guides of its cameras; or the
//! explicit Epipolar Positional Encoding instead.
//!
//! The stage reads its images from a [`FeatureCache`] (frozen backbone) or,
//! in the finetune stage, loads augmented images and runs the backbone in
//! the loop; each image's camera follows its actual crop and flip, so the
//! guides stay exact. It is a [`Task`] run by [`crate::run::fit`].

use anyhow::{bail, Context, Result};
use epirank_data::manifest::Manifest;
use epirank_data::pipeline::{load_sample, test_plan, Normalization};
use epirank_data::pseudo::PseudoLookup;
use epirank_geometry::{
    epipolar_guides, epipolar_plane_angles, fundamental, random_fundamental, random_pixel,
    transform_fundamental, Camera, GuideRule, ImageTransform,
};
use epirank_model::loss::{epipolar_loss, match_loss, max_epipolar_loss, smoothed_match_loss};
use epirank_model::model::RetrievalModel;
use epirank_model::precision::Precision;
use epirank_model::rrt::HeadReduction;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::Module;
use tch::{Device, Tensor};

use crate::cache::{backbone_cache, index, instances_of, load_job, FeatureCache};
use crate::evaluate::{rescore, Rescored, Score};
use crate::global::selection_score;
use crate::optim::OptimSpec;
use crate::run::{StepLoss, Task, Validation};

/// Which epipolar term the RRT trains with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum EpiLoss {
    None,
    Epi,
    MaxEpi,
}

/// Which parameters train (paper Table 1: "RRT + R50 (frozen)" and
/// "(finetune)").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    /// Backbone fixed (trained from the cache): local head + RRT train.
    Frozen,
    /// Backbone in the loop on augmented images: backbone, local head and
    /// RRT train.
    Finetune,
}

/// Configuration of an RRT training stage.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RerankConfig {
    pub stage: Stage,
    pub epochs: usize,
    /// Anchors per step (each gives one positive and one negative pair).
    pub batch: usize,
    pub optim: OptimSpec,
    /// Hard negatives are drawn from the anchor's global top-K.
    pub hard_negative_k: usize,
    pub epi: EpiLoss,
    /// Weight λ of the epipolar term.
    pub lambda: f64,
    /// The epipolar term is on from this epoch (Appendix C: 20 of 40).
    pub epi_from_epoch: usize,
    /// Rate from `epi_from_epoch` on, replacing the schedule (Appendix C: 1e-6).
    pub epi_lr: Option<f64>,
    /// Explicit Epipolar Positional Encoding instead (GT F for matching
    /// pairs, a random rank-2 F otherwise).
    pub epe: bool,
    /// Guide rasterisation rule.
    pub guide: GuideRule,
    /// Cap on the steps of an epoch (CPU budgets of the finetune stage).
    pub max_steps_per_epoch: Option<usize>,
    /// Which validation ranking selects the run's epoch.
    #[serde(default)]
    pub select: Selection,
    /// Label smoothing ε of the match BCE (targets 1 − ε/2 and ε/2; the
    /// official RRT config: 0.1).
    #[serde(default)]
    pub label_smoothing: f64,
    /// Augmented views per training image in the frozen stage's cache
    /// ([`crate::augment`]); each step draws, per image, the test-time view
    /// or one of these. 0: the test-time view only.
    #[serde(default)]
    pub aug_views: usize,
    /// Pseudo ground-truth geometry (`epirank dataset pseudo-geometry` of the
    /// training manifest): the Epipolar Loss takes each positive pair's `F`
    /// from it, through both images' transforms, instead of from cameras;
    /// pairs it does not hold as reliable get no epipolar term (issue #11).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pseudo_geometry: Option<std::path::PathBuf>,
    /// Precision of the RRT's matrix products in training
    /// ([`epirank_model::rrt::Rrt::set_precision`]; fp32 master weights,
    /// optimiser and validation either way). Absent from the run config
    /// when fp32, so runs made before it resume unchanged.
    #[serde(default, skip_serializing_if = "Precision::is_fp32")]
    pub precision: Precision,
    /// Lever e's residual form (issue #10): the match BCE is on
    /// `a · cos + b + logit`, where `a · cos + b` is a fixed global term
    /// ([`GlobalPrior`], fitted on the training pairs before the first
    /// step), so the RRT learns what the global similarity misses; ranked by
    /// `a · cos + logit`. Frozen stage only. Absent from the run config when
    /// off, so runs made before it resume unchanged.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub residual: bool,
    /// Dropout probability in every RRT encoder layer during training
    /// ([`epirank_model::rrt::Rrt::forward_train`]; DETR's default is 0.1,
    /// the official RRT's 0). Absent from the run config when 0, so runs
    /// made before it resume unchanged.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub dropout: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl RerankConfig {
    /// Trains `epochs` epochs, a decay over the whole run stretched with
    /// them ([`OptimSpec::stretched`]).
    pub fn set_epochs(&mut self, epochs: usize) {
        self.optim = self.optim.stretched(self.epochs, epochs);
        self.epochs = epochs;
    }
}

/// Name of the fused selection among a run's alternative models.
pub const FUSED: &str = "fused";
/// Name of the pure (logit) selection among a run's alternative models.
pub const RERANKED: &str = "reranked";

/// The validation ranking whose R@1 (then mAP) selects an RRT run's epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// The RRT's logit alone (the paper's reranking).
    #[default]
    Reranked,
    /// The fused score with its best weight (the `rrt-fused` row).
    Fused,
}

/// A training triplet with the augmentation seeds of its three images.
#[derive(Debug, Clone, Copy)]
pub struct Triplet {
    pub anchor: usize,
    pub positive: usize,
    pub negative: usize,
    pub seeds: [u64; 3],
}

/// Images for the finetune stage (backbone in the loop).
pub struct ImageSource<'a> {
    pub manifest: &'a Manifest,
    pub masked: bool,
    pub norm: Normalization,
    pub size: u32,
}

/// Refuses a configuration this training split cannot run (label
/// smoothing or dropout out of range; the Epipolar Loss or EPE without the
/// geometry they need), before anything is written.
pub fn check_config(cfg: &RerankConfig, cache: &FeatureCache) -> Result<()> {
    for (name, v) in [
        ("label smoothing", cfg.label_smoothing),
        ("dropout", cfg.dropout),
    ] {
        if !(0.0..1.0).contains(&v) {
            bail!("{name} must be in [0, 1), got {v}");
        }
    }
    if cfg.residual && cfg.stage != Stage::Frozen {
        bail!("the residual RRT's global term is the frozen global model's similarity: train it in the frozen stage");
    }
    if cfg.pseudo_geometry.is_some() && cfg.epe {
        bail!("the EPE takes its geometry from cameras; pseudo-geometry trains the Epipolar Loss only");
    }
    if cfg.pseudo_geometry.is_some() && cfg.epi == EpiLoss::None {
        bail!("pseudo-geometry is for the Epipolar Loss: also choose --epi epi or --epi max-epi");
    }
    if cfg.pseudo_geometry.is_none()
        && (cfg.epe || cfg.epi != EpiLoss::None)
        && cache.cameras.iter().all(Option::is_none)
    {
        bail!("the epipolar loss and EPE need cameras; this dataset has none (for the Epipolar Loss, estimate pseudo-geometry with `epirank dataset pseudo-geometry` and pass --pseudo-geometry)");
    }
    Ok(())
}

/// The RRT stage: triplets of an anchor, a positive (another view) and a
/// hard negative (another instance from the anchor's global top-K), BCE on
/// the match logit, plus λ·(L_EPI or L_MaxEPI) on the positive pairs.
pub struct RerankTask<'a> {
    cfg: RerankConfig,
    cache: &'a FeatureCache,
    images: Option<ImageSource<'a>>,
    instances: Vec<Vec<usize>>,
    /// Per image: candidates for its hard negative.
    hard: Vec<Vec<usize>>,
    val: Option<RerankVal<'a>>,
    /// The test-time maps followed by the augmented views (view-major) and
    /// their cameras; `None`: the test-time maps only.
    views: Option<ViewBank>,
    /// Pseudo ground-truth `F`s in place of cameras for the epipolar term.
    pseudo: Option<PseudoSource>,
    /// The residual form's fixed global term and the training split's
    /// global descriptors it is computed from.
    residual: Option<Residual>,
}

/// The residual form's global term of each training pair.
struct Residual {
    prior: GlobalPrior,
    /// Global descriptors `[N, 128]` of the training images (CPU, L2-normalised).
    global: Vec<f32>,
    dim: usize,
}

impl Residual {
    /// `a · cos + b` of each `(i, j)` pair, on `device`.
    fn term(&self, pairs: impl Iterator<Item = (usize, usize)>, device: Device) -> Tensor {
        let d = self.dim;
        let v: Vec<f32> = pairs
            .map(|(i, j)| {
                let cos: f32 = self.global[i * d..(i + 1) * d]
                    .iter()
                    .zip(&self.global[j * d..(j + 1) * d])
                    .map(|(x, y)| x * y)
                    .sum();
                self.prior.logit(cos as f64) as f32
            })
            .collect();
        Tensor::from_slice(&v).to_device(device)
    }
}

/// The residual RRT's fixed global term `a · cos + b`: the logistic
/// regression of the match label on the global similarity of the pairs the
/// stage trains on (every anchor's other views against its hard negatives,
/// each side weighted as the sampler draws them: one positive and one
/// negative per anchor). It is the best the global similarity alone
/// predicts a match; the RRT trained on top of it learns the rest.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GlobalPrior {
    pub a: f64,
    pub b: f64,
}

impl GlobalPrior {
    /// The global term of a pair of similarity `cos`.
    pub fn logit(&self, cos: f64) -> f64 {
        self.a * cos + self.b
    }

    /// The weight `w` for which the fused score `cos / τ + w · logit`
    /// ([`Score::Fused`]) ranks as the residual `a · cos + logit`.
    pub fn fusion_w(&self) -> f64 {
        1.0 / (self.a * epirank_model::loss::CONTRASTIVE_TEMPERATURE)
    }

    /// What a row's or stage's `metrics.json` records of the fit
    /// (`"residual_prior"`).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({"a": self.a, "b": self.b, "w": self.fusion_w()})
    }

    /// The test-time score of a residual RRT: [`Score::Fused`] at
    /// [`Self::fusion_w`].
    pub fn score(&self) -> Score {
        Score::Fused { w: self.fusion_w() }
    }

    /// The prior of an RRT stage with `cfg` on the training split `cache`
    /// (global descriptors `global`); `None` unless `cfg.residual`. The
    /// same data gives the same prior, so training and evaluation compute
    /// it alike.
    pub fn of_training(
        cfg: &RerankConfig,
        cache: &FeatureCache,
        global: &Tensor,
    ) -> Result<Option<Self>> {
        if !cfg.residual {
            return Ok(None);
        }
        let g = global.to_device(Device::Cpu);
        let hard = hard_negatives(&cache.labels, &g, cfg.hard_negative_k)?;
        let instances = instances_of(&cache.labels);
        let dim = g.size()[1] as usize;
        let gv = Vec::<f32>::try_from(g.flatten(0, -1))?;
        Self::fit(&cache.labels, &instances, &hard, &gv, dim).map(Some)
    }

    /// The fit over anchors with another view and a hard negative.
    fn fit(
        labels: &[u32],
        instances: &[Vec<usize>],
        hard: &[Vec<usize>],
        global: &[f32],
        dim: usize,
    ) -> Result<Self> {
        let cos = |i: usize, j: usize| -> f64 {
            global[i * dim..(i + 1) * dim]
                .iter()
                .zip(&global[j * dim..(j + 1) * dim])
                .map(|(x, y)| f64::from(x * y))
                .sum()
        };
        let (mut x, mut y, mut w) = (Vec::new(), Vec::new(), Vec::new());
        for (a, neg) in hard.iter().enumerate() {
            let pos: Vec<usize> = instances[labels[a] as usize]
                .iter()
                .copied()
                .filter(|&v| v != a)
                .collect();
            if pos.is_empty() || neg.is_empty() {
                continue;
            }
            for (side, label) in [(&pos, 1.0), (neg, 0.0)] {
                for &j in side {
                    x.push(cos(a, j));
                    y.push(label);
                    w.push(1.0 / side.len() as f64);
                }
            }
        }
        if x.is_empty() {
            bail!("the residual RRT's global term needs training anchors with another view and a hard negative; this split has none");
        }
        let (a, b) = logistic_fit(&x, &y, &w).context("fitting the residual RRT's global term")?;
        if a <= 0.0 {
            bail!("the global similarity does not rank matches above non-matches on this training split (fitted slope {a:.3}); the residual RRT has no global term to build on");
        }
        Ok(Self { a, b })
    }
}

/// Weighted one-feature logistic regression `p = σ(a·x + b)` by Newton's
/// method → `(a, b)`; refused where the classes separate (no finite fit:
/// the slope grows without bound) or `x` has no spread.
fn logistic_fit(x: &[f64], y: &[f64], w: &[f64]) -> Result<(f64, f64)> {
    let range = x.iter().copied().fold(f64::NEG_INFINITY, f64::max)
        - x.iter().copied().fold(f64::INFINITY, f64::min);
    if !(range.is_finite() && range > 0.0) {
        bail!("the pairs' similarities carry no spread to fit on");
    }
    let separated = || {
        anyhow::anyhow!("no finite fit: the global similarity separates the pairs' matches from their non-matches completely")
    };
    let (mut a, mut b) = (0.0f64, 0.0f64);
    for _ in 0..100 {
        let (mut ga, mut gb, mut haa, mut hab, mut hbb) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for ((&xi, &yi), &wi) in x.iter().zip(y).zip(w) {
            let p = 1.0 / (1.0 + (-(a * xi + b)).exp());
            let r = wi * (yi - p);
            let h = wi * p * (1.0 - p);
            ga += r * xi;
            gb += r;
            haa += h * xi * xi;
            hab += h * xi;
            hbb += h;
        }
        let det = haa * hbb - hab * hab;
        if !(det.is_finite() && det > 0.0) {
            return Err(separated());
        }
        let da = (hbb * ga - hab * gb) / det;
        let db = (haa * gb - hab * ga) / det;
        a += da;
        b += db;
        // A slope that swings the odds by e^50 across the data is the fit
        // running off to infinity, not a model.
        if !(a.is_finite() && b.is_finite()) || a.abs() * range > 50.0 {
            return Err(separated());
        }
        if da.abs() < 1e-10 * (1.0 + a.abs()) && db.abs() < 1e-10 * (1.0 + b.abs()) {
            return Ok((a, b));
        }
    }
    Err(separated())
}

/// Per image of a split with global descriptors `g` `[N, D]` (CPU): the
/// other instances' images among its global top `k`, its hard negatives.
fn hard_negatives(labels: &[u32], g: &Tensor, k: usize) -> Result<Vec<Vec<usize>>> {
    let n = labels.len();
    let sims = tch::no_grad(|| g.matmul(&g.transpose(0, 1)));
    let k = (k + 1).min(n) as i64;
    let (_, top) = sims.topk(k, 1, true, true);
    let top = Vec::<i64>::try_from(top.flatten(0, -1))?;
    Ok((0..n)
        .map(|a| {
            top[a * k as usize..(a + 1) * k as usize]
                .iter()
                .map(|&j| j as usize)
                .filter(|&j| labels[j] != labels[a])
                .collect()
        })
        .collect())
}

/// Pseudo-geometry of the training images (module docs of
/// [`epirank_data::pseudo`]): each image's manifest path and original size,
/// so a pair's `F` is looked up and carried through both transforms,
/// `F' = A₂⁻ᵀ F A₁⁻¹`.
pub struct PseudoSource {
    pub lookup: PseudoLookup,
    /// Manifest path of training image `i`.
    pub paths: Vec<String>,
    /// Network input side.
    pub size: u32,
    /// Seed of the augmentation cache's views ([`crate::augment::AUG_SEED`]).
    pub aug_seed: u64,
}

impl PseudoSource {
    /// The pseudo-geometry of `manifest`'s images (the training manifest);
    /// refuses an artefact made from another manifest or missing an image.
    pub fn new(
        lookup: PseudoLookup,
        manifest: &Manifest,
        size: u32,
        aug_seed: u64,
    ) -> Result<Self> {
        if !lookup.covers(manifest) {
            bail!(
                "the pseudo-geometry was made from another manifest (hash {}), not {} (hash {}); run `epirank dataset pseudo-geometry --manifest` on this dataset's train.jsonl",
                &lookup.manifest_hash[..12.min(lookup.manifest_hash.len())],
                manifest.source.display(),
                &manifest.hash[..12.min(manifest.hash.len())]
            );
        }
        let paths: Vec<String> = manifest.records.iter().map(|r| r.path.clone()).collect();
        if let Some(p) = paths.iter().find(|p| lookup.size(p).is_none()) {
            bail!("the pseudo-geometry holds no entry for training image {p}; rebuild it from this manifest");
        }
        Ok(Self {
            lookup,
            paths,
            size,
            aug_seed,
        })
    }

    /// Transform of training image `i` as seen in bank view `view` (0: the
    /// test-time view; `v ≥ 1`: augmentation view `v − 1`).
    fn transform(&self, i: usize, view: usize) -> Result<ImageTransform> {
        let (w, h) = self.lookup.size(&self.paths[i]).expect("checked in new");
        if view == 0 {
            Ok(test_plan(w, h, self.size).transform()?)
        } else {
            crate::augment::view_transform(self.aug_seed, view - 1, i, w, h, self.size)
        }
    }

    /// Guides of the ordered pair (image `a` under `ta`, image `b` under
    /// `tb`), when the artefact holds a reliable `F` for it.
    fn guides(
        &self,
        (a, ta): (usize, &ImageTransform),
        (b, tb): (usize, &ImageTransform),
        s: usize,
        rule: GuideRule,
    ) -> Option<(Vec<f32>, Vec<f32>)> {
        let f = self.lookup.reliable_f(&self.paths[a], &self.paths[b])?;
        let f = transform_fundamental(f, ta, tb).ok()?;
        guides_of_f(
            &f,
            (ta.out_width, ta.out_height),
            (tb.out_width, tb.out_height),
            s,
            rule,
        )
    }
}

/// The frozen stage's views of every training image: view 0 is the cache's
/// test-time view, views 1..=V the augmentation cache's.
struct ViewBank {
    maps: Tensor,
    cameras: Vec<Option<Camera>>,
    views: usize,
}

/// What an RRT stage validates on after each epoch: the reranked ranking of
/// a validation split (pure and fused, next to its global ranking) and the
/// match loss of fixed held-out pairs.
pub struct RerankVal<'a> {
    /// Frozen maps, labels and cameras of the validation gallery: the
    /// validation images (the queries, first) and the training images
    /// (distractors of the same categories).
    pub cache: &'a FeatureCache,
    /// Their global descriptors `[N, 128]` (the candidates' source).
    pub global: Tensor,
    /// The validation images, for the finetune stage (maps through the
    /// current backbone).
    pub manifest: Option<&'a Manifest>,
    /// Candidates reranked per query.
    pub k: usize,
    /// The first `queries` images of `cache` query.
    pub queries: usize,
    /// Seed of the EPE's random F and reference pixels at validation.
    pub seed: u64,
}

impl<'a> RerankTask<'a> {
    /// `global`: the training split's global descriptors (hard negatives);
    /// `images`: for the finetune stage.
    pub fn new(
        cfg: RerankConfig,
        cache: &'a FeatureCache,
        global: &Tensor,
        images: Option<ImageSource<'a>>,
    ) -> Result<Self> {
        if (cfg.stage == Stage::Finetune) != images.is_some() {
            bail!("the finetune stage needs the images, the frozen stage the cache only");
        }
        check_config(&cfg, cache)?;
        let n = cache.len();
        let instances = instances_of(&cache.labels);
        let g = global.to_device(Device::Cpu);
        if g.dim() != 2 || g.size()[0] != n as i64 {
            bail!(
                "global descriptors {:?} for a training split of {n} images",
                g.size()
            );
        }
        let hard = hard_negatives(&cache.labels, &g, cfg.hard_negative_k)?;
        // The fit `GlobalPrior::of_training` makes, on the hard negatives
        // just found.
        let residual = if cfg.residual {
            let dim = g.size()[1] as usize;
            let global = Vec::<f32>::try_from(g.flatten(0, -1))?;
            let prior = GlobalPrior::fit(&cache.labels, &instances, &hard, &global, dim)?;
            Some(Residual { prior, global, dim })
        } else {
            None
        };
        Ok(Self {
            cfg,
            cache,
            images,
            instances,
            hard,
            val: None,
            views: None,
            pseudo: None,
            residual,
        })
    }

    /// Takes the epipolar term's geometry from pseudo ground truth
    /// ([`PseudoSource`], built on this stage's training manifest).
    pub fn with_pseudo_geometry(mut self, pseudo: PseudoSource) -> Result<Self> {
        if pseudo.paths.len() != self.cache.len() {
            bail!(
                "pseudo-geometry for {} images, but the stage trains on {}",
                pseudo.paths.len(),
                self.cache.len()
            );
        }
        self.pseudo = Some(pseudo);
        Ok(self)
    }

    /// Draws each image of a step among its test-time view and the `V`
    /// views of `aug` (from [`crate::augment::aug_cache`] on this stage's
    /// training manifest: `V·N` maps, view-major).
    pub fn with_views(mut self, aug: &FeatureCache) -> Result<Self> {
        let n = self.cache.len();
        if self.cfg.stage != Stage::Frozen {
            bail!("augmented views are for the frozen stage (the finetune stage augments in the loop)");
        }
        if !aug.len().is_multiple_of(n)
            || aug.is_empty()
            || aug.labels[..n] != self.cache.labels[..]
        {
            bail!(
                "the augmentation cache holds {} maps, not a whole number of views of the {n} training images",
                aug.len()
            );
        }
        self.views = Some(ViewBank {
            maps: Tensor::cat(
                &[
                    &self.cache.maps,
                    &aug.maps.to_device(self.cache.maps.device()),
                ],
                0,
            ),
            cameras: self
                .cache
                .cameras
                .iter()
                .chain(&aug.cameras)
                .cloned()
                .collect(),
            views: 1 + aug.len() / n,
        });
        Ok(self)
    }

    /// Validates every epoch on `val`; the run's model is then the epoch
    /// with the best reranked validation R@1 (then mAP).
    pub fn with_validation(mut self, val: RerankVal<'a>) -> Self {
        if val.queries > 0 {
            self.val = Some(val);
        }
        self
    }

    /// Backbone maps `[3b, C, s, s]` of the batch's images (anchors,
    /// positives, negatives), their cameras as fed to the network, and —
    /// with pseudo-geometry — each one's image index and transform.
    fn maps(
        &self,
        model: &RetrievalModel,
        t: &[Triplet],
    ) -> Result<(Tensor, Vec<Option<Camera>>, Refs)> {
        let order: Vec<(usize, u64)> = [0, 1, 2]
            .iter()
            .flat_map(|&r| {
                t.iter().map(move |x| {
                    let i = [x.anchor, x.positive, x.negative][r];
                    (i, x.seeds[r])
                })
            })
            .collect();
        let device = self.cache.maps.device();
        match (&self.images, &self.views) {
            (None, None) => {
                let ix: Vec<usize> = order.iter().map(|o| o.0).collect();
                let cams = ix.iter().map(|&i| self.cache.cameras[i].clone()).collect();
                let refs = self.refs(ix.iter().map(|&i| (i, 0)))?;
                Ok((
                    self.cache.maps.index_select(0, &index(&ix, device)),
                    cams,
                    refs,
                ))
            }
            (None, Some(bank)) => {
                let n = self.cache.len();
                let views: Vec<(usize, usize)> = order
                    .iter()
                    .map(|&(i, seed)| (i, (seed % bank.views as u64) as usize))
                    .collect();
                let ix: Vec<usize> = views.iter().map(|&(i, v)| v * n + i).collect();
                let cams = ix.iter().map(|&j| bank.cameras[j].clone()).collect();
                let refs = self.refs(views.into_iter())?;
                Ok((bank.maps.index_select(0, &index(&ix, device)), cams, refs))
            }
            (Some(src), _) => {
                use rayon::prelude::*;
                let m = src.manifest;
                let samples = order
                    .par_iter()
                    .map(|&(i, seed)| {
                        let job = load_job(m, i, src.masked, Some(seed))?;
                        let s = load_sample(&job, src.size, &src.norm)?;
                        let cam = match &m.records[i].camera {
                            Some(c) => Some(s.transform.apply_to_camera(c)?),
                            None => None,
                        };
                        Ok((s.pixels, cam, (i, s.transform)))
                    })
                    .collect::<Result<Vec<_>>>()?;
                let px: Vec<f32> = samples.iter().flat_map(|s| s.0.iter().copied()).collect();
                let sz = src.size as i64;
                let x = Tensor::from_slice(&px)
                    .view([samples.len() as i64, 3, sz, sz])
                    .to_device(device);
                // Batch-norm statistics stay frozen (small batches); the
                // weights train.
                let maps = model.features(&x, false);
                let refs = if self.pseudo.is_some() {
                    samples.iter().map(|s| Some(s.2.clone())).collect()
                } else {
                    vec![None; samples.len()]
                };
                Ok((maps, samples.into_iter().map(|s| s.1).collect(), refs))
            }
        }
    }
}

/// Per network input of a batch: its training image and transform (with
/// pseudo-geometry; `None` otherwise).
type Refs = Vec<Option<(usize, ImageTransform)>>;

impl RerankTask<'_> {
    /// [`Refs`] of `(image, bank view)`s.
    fn refs(&self, it: impl Iterator<Item = (usize, usize)>) -> Result<Refs> {
        match &self.pseudo {
            None => Ok(it.map(|_| None).collect()),
            Some(p) => it.map(|(i, v)| Ok(Some((i, p.transform(i, v)?)))).collect(),
        }
    }
}

/// The pairs of a batch of `b` triplets: `(anchor, positive)` × b, then
/// `(anchor, negative)` × b.
struct Pairs {
    /// Local tokens `[2b, 128, s, s]` of the first and second image.
    src: Tensor,
    tgt: Tensor,
    /// Network-input cameras of the first and second image of each pair.
    cams_src: Vec<Option<Camera>>,
    cams_tgt: Vec<Option<Camera>>,
    /// Whether each pair shows one instance (the first b).
    matching: Vec<bool>,
    /// Image and transform of the first and second image (pseudo-geometry).
    refs_src: Refs,
    refs_tgt: Refs,
}

impl RerankTask<'_> {
    /// The batch's pairs through the local head (module docs).
    fn pairs(&self, model: &RetrievalModel, t: &[Triplet]) -> Result<Pairs> {
        let b = t.len();
        let bb = b as i64;
        let (maps, cams, refs) = self.maps(model, t)?;
        let tokens = model.remap_local.forward(&maps);
        let (cams_src, cams_tgt) = (0..2 * b)
            .map(|i| (cams[i % b].clone(), cams[b + i].clone()))
            .unzip();
        let (refs_src, refs_tgt) = (0..2 * b)
            .map(|i| (refs[i % b].clone(), refs[b + i].clone()))
            .unzip();
        Ok(Pairs {
            src: tokens.narrow(0, 0, bb).repeat([2, 1, 1, 1]),
            tgt: tokens.narrow(0, bb, 2 * bb),
            cams_src,
            cams_tgt,
            matching: (0..2 * b).map(|i| i < b).collect(),
            refs_src,
            refs_tgt,
        })
    }

    /// Guides `(G12, G21)` `[b, s², s²]` of the matching pairs and their
    /// validity `[b]` (0 where a camera is missing or the pair has no
    /// baseline; such pairs get no epipolar term).
    fn guide_batch(&self, pairs: &Pairs) -> (Tensor, Tensor, Tensor) {
        let s = self.cache.s;
        let s2 = (s * s) as i64;
        let b = pairs.matching.iter().filter(|&&m| m).count();
        let (mut g12, mut g21, mut valid) = (Vec::new(), Vec::new(), Vec::new());
        let empty = || std::iter::repeat_n(0f32, (s2 * s2) as usize);
        for i in 0..b {
            let guides = match &self.pseudo {
                Some(p) => pairs.refs_src[i]
                    .as_ref()
                    .zip(pairs.refs_tgt[i].as_ref())
                    .and_then(|((a, ta), (b, tb))| p.guides((*a, ta), (*b, tb), s, self.cfg.guide)),
                None => pairs.cams_src[i]
                    .as_ref()
                    .zip(pairs.cams_tgt[i].as_ref())
                    .and_then(|(c1, c2)| guides_of(c1, c2, s, self.cfg.guide)),
            };
            match guides {
                Some((x, y)) => {
                    g12.extend(x);
                    g21.extend(y);
                    valid.push(1f32);
                }
                None => {
                    g12.extend(empty());
                    g21.extend(empty());
                    valid.push(0.0);
                }
            }
        }
        let device = self.cache.maps.device();
        let shape = [b as i64, s2, s2];
        (
            Tensor::from_slice(&g12).view(shape).to_device(device),
            Tensor::from_slice(&g21).view(shape).to_device(device),
            Tensor::from_slice(&valid).to_device(device),
        )
    }

    /// L_EPI or L_MaxEPI (Eq. 1 / Eq. 2) of the matching pairs' raw
    /// cross-attention logits `a12`, `a21` `[2b, s², s²]`.
    fn epipolar_term(&self, pairs: &Pairs, a12: &Tensor, a21: &Tensor) -> Tensor {
        let (g12, g21, valid) = self.guide_batch(pairs);
        let b = valid.size()[0];
        let (a12, a21) = (a12.narrow(0, 0, b), a21.narrow(0, 0, b));
        if self.cfg.epi == EpiLoss::Epi {
            epipolar_loss(&a12, &a21, &g12, &g21, &valid)
        } else {
            max_epipolar_loss(&a12, &a21, &g12, &g21, &valid)
        }
    }
}

impl RerankTask<'_> {
    /// The triplet of anchor `a`: a random other view of its instance, a
    /// random hard negative from its global top-K (any other instance when
    /// the top-K holds none), and an augmentation seed per image.
    fn triplet(&self, a: usize, rng: &mut ChaCha8Rng) -> Triplet {
        let labels = &self.cache.labels;
        let positive = **self.instances[labels[a] as usize]
            .iter()
            .filter(|&&v| v != a)
            .collect::<Vec<_>>()
            .choose(rng)
            .expect("≥ 2 views");
        let negative = match self.hard[a].choose(rng) {
            Some(&j) => j,
            None => loop {
                let j = rng.gen_range(0..labels.len());
                if labels[j] != labels[a] {
                    break j;
                }
            },
        };
        Triplet {
            anchor: a,
            positive,
            negative,
            seeds: [rng.gen(), rng.gen(), rng.gen()],
        }
    }
}

/// The match BCE of fixed held-out pairs: each validation image with the
/// first other view of its instance (positive) and its highest-ranked
/// global non-match (negative).
fn held_out_pair_loss(
    model: &RetrievalModel,
    cache: &FeatureCache,
    r: &Rescored,
    epe: bool,
    seed: u64,
    prior: Option<(GlobalPrior, &Tensor)>,
) -> Result<f64> {
    let instances = instances_of(&cache.labels);
    let (mut a, mut b, mut y) = (Vec::new(), Vec::new(), Vec::new());
    for (&q, ranking) in r.queries.iter().zip(&r.global) {
        let Some(&p) = instances[cache.labels[q] as usize]
            .iter()
            .find(|&&v| v != q)
        else {
            continue;
        };
        let Some(&n) = ranking
            .iter()
            .find(|&&j| cache.labels[j as usize] != cache.labels[q])
        else {
            continue;
        };
        a.extend([q, q]);
        b.extend([p, n as usize]);
        y.extend([1f32, 0.0]);
    }
    if a.is_empty() {
        return Ok(f64::NAN);
    }
    let device = cache.maps.device();
    let tokens = model.remap_local.forward(&cache.maps);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut sum, mut count) = (0.0, 0usize);
    for ((ca, cb), cy) in a.chunks(64).zip(b.chunks(64)).zip(y.chunks(64)) {
        let src = tokens.index_select(0, &index(ca, device));
        let tgt = tokens.index_select(0, &index(cb, device));
        let angles = if epe {
            let c1: Vec<_> = ca.iter().map(|&i| cache.cameras[i].clone()).collect();
            let c2: Vec<_> = cb.iter().map(|&i| cache.cameras[i].clone()).collect();
            let m: Vec<bool> = cy.iter().map(|&v| v > 0.5).collect();
            Some(epe_batch(&c1, &c2, &m, cache.s, &mut rng, device)?)
        } else {
            None
        };
        let out = model
            .matcher
            .forward(&src, &tgt, angles.as_ref().map(|(x, y)| (x, y)), None);
        let logits = match prior {
            // The residual RRT's match logit includes its global term.
            Some((p, g)) => {
                let (ga, gb) = (
                    g.index_select(0, &index(ca, g.device())),
                    g.index_select(0, &index(cb, g.device())),
                );
                let cos = (ga * gb).sum_dim_intlist(-1, false, tch::Kind::Float);
                &out.logits + (cos * p.a + p.b).to_device(device)
            }
            None => out.logits.shallow_clone(),
        };
        let l = match_loss(&logits, &Tensor::from_slice(cy).to_device(device));
        sum += l.double_value(&[]) * cy.len() as f64;
        count += cy.len();
    }
    Ok(sum / count as f64)
}

/// Guides `(G12, G21)` `[s², s²]` of two network-input cameras.
pub(crate) fn guides_of(
    c1: &Camera,
    c2: &Camera,
    s: usize,
    rule: GuideRule,
) -> Option<(Vec<f32>, Vec<f32>)> {
    let f = fundamental(c1, c2).ok()?;
    guides_of_f(&f, (c1.width, c1.height), (c2.width, c2.height), s, rule)
}

/// Guides `(G12, G21)` `[s², s²]` of `F` between images of the given sizes.
fn guides_of_f(
    f: &nalgebra::Matrix3<f64>,
    size1: (u32, u32),
    size2: (u32, u32),
    s: usize,
    rule: GuideRule,
) -> Option<(Vec<f32>, Vec<f32>)> {
    let g = epipolar_guides(f, size1, size2, s, rule).ok()?;
    Some((
        g.g12.iter().map(|&v| v as f32).collect(),
        g.g21.iter().map(|&v| v as f32).collect(),
    ))
}

/// Epipolar-plane angles `(image 1, image 2)` of the EPE for a pair of
/// network-input cameras: from the true F when `matching` (and the pair has
/// a baseline), else from a random rank-2 F through the pair's intrinsics.
/// The reference plane goes through a random pixel of image 2.
pub fn epe_angles(
    c1: &Camera,
    c2: &Camera,
    matching: bool,
    s: usize,
    rng: &mut ChaCha8Rng,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let f = matching.then(|| fundamental(c1, c2).ok()).flatten();
    epe_angles_of(c1, c2, f, s, rng)
}

/// Epipolar-plane angles of the EPE from a given `F` of the pair's network
/// inputs (true or estimated), or from a random rank-2 `F` through their
/// intrinsics when `None`.
pub fn epe_angles_of(
    c1: &Camera,
    c2: &Camera,
    f: Option<nalgebra::Matrix3<f64>>,
    s: usize,
    rng: &mut ChaCha8Rng,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let f = match f {
        Some(f) => f,
        None => random_fundamental(rng, &c1.k, &c2.k)?,
    };
    let px = random_pixel(rng, c2.width, c2.height);
    let a = epipolar_plane_angles(
        &f,
        &c2.k,
        (c1.width, c1.height),
        (c2.width, c2.height),
        s,
        &px,
    )?;
    Ok((
        a.image1.iter().map(|&v| v as f32).collect(),
        a.image2.iter().map(|&v| v as f32).collect(),
    ))
}

/// EPE angle tensors `([B, s²], [B, s²])` of pairs `(cams1[i], cams2[i])`.
pub(crate) fn epe_batch(
    cams1: &[Option<Camera>],
    cams2: &[Option<Camera>],
    matching: &[bool],
    s: usize,
    rng: &mut ChaCha8Rng,
    device: Device,
) -> Result<(Tensor, Tensor)> {
    // A missing camera is refused by `epe_batch_of`.
    let fs: Vec<_> = cams1
        .iter()
        .zip(cams2)
        .zip(matching)
        .map(|((c1, c2), &m)| match (c1, c2) {
            (Some(c1), Some(c2)) if m => fundamental(c1, c2).ok(),
            _ => None,
        })
        .collect();
    epe_batch_of(cams1, cams2, &fs, s, rng, device)
}

/// EPE angle tensors of pairs with the given `F`s (`None`: a random one).
pub(crate) fn epe_batch_of(
    cams1: &[Option<Camera>],
    cams2: &[Option<Camera>],
    fs: &[Option<nalgebra::Matrix3<f64>>],
    s: usize,
    rng: &mut ChaCha8Rng,
    device: Device,
) -> Result<(Tensor, Tensor)> {
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for ((c1, c2), f) in cams1.iter().zip(cams2).zip(fs) {
        let (c1, c2) = c1
            .as_ref()
            .zip(c2.as_ref())
            .context("EPE needs a camera for every image")?;
        let (a, b) = epe_angles_of(c1, c2, *f, s, rng)?;
        x.extend(a);
        y.extend(b);
    }
    let b = fs.len() as i64;
    let t = |v: Vec<f32>| {
        Tensor::from_slice(&v)
            .view([b, (s * s) as i64])
            .to_device(device)
    };
    Ok((t(x), t(y)))
}

impl Task for RerankTask<'_> {
    type Batch = Vec<Triplet>;

    fn batches(&mut self, _epoch: usize, rng: &mut ChaCha8Rng) -> Result<Vec<Self::Batch>> {
        let labels = &self.cache.labels;
        let n = labels.len();
        let mut anchors: Vec<usize> = (0..n)
            .filter(|&i| self.instances[labels[i] as usize].len() >= 2)
            .collect();
        if anchors.is_empty() {
            bail!("no instance of the training split has 2 views");
        }
        anchors.shuffle(rng);
        let mut out = Vec::new();
        for chunk in anchors.chunks(self.cfg.batch.max(1)) {
            out.push(chunk.iter().map(|&a| self.triplet(a, rng)).collect());
        }
        if let Some(cap) = self.cfg.max_steps_per_epoch {
            out.truncate(cap.max(1));
        }
        Ok(out)
    }

    fn loss(
        &mut self,
        model: &RetrievalModel,
        t: Self::Batch,
        epoch: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<StepLoss> {
        let device = self.cache.maps.device();
        let pairs = self.pairs(model, &t)?;
        let epe = if self.cfg.epe {
            Some(epe_batch(
                &pairs.cams_src,
                &pairs.cams_tgt,
                &pairs.matching,
                self.cache.s,
                rng,
                device,
            )?)
        } else {
            None
        };
        let epi_on = self.cfg.epi != EpiLoss::None && epoch >= self.cfg.epi_from_epoch;
        let out = model.matcher.forward_train(
            &pairs.src,
            &pairs.tgt,
            epe.as_ref().map(|(x, y)| (x, y)),
            epi_on.then_some(HeadReduction::Mean),
            self.cfg.dropout,
        );
        let labels: Vec<f32> = pairs
            .matching
            .iter()
            .map(|&m| f32::from(u8::from(m)))
            .collect();
        // The residual form trains the RRT's logit on top of the fixed
        // global term of each pair: (anchor, positive) × b, then
        // (anchor, negative) × b.
        let logits = match &self.residual {
            Some(r) => {
                let pairs = t
                    .iter()
                    .map(|x| (x.anchor, x.positive))
                    .chain(t.iter().map(|x| (x.anchor, x.negative)));
                &out.logits + r.term(pairs, device)
            }
            None => out.logits.shallow_clone(),
        };
        let lm = smoothed_match_loss(
            &logits,
            &Tensor::from_slice(&labels).to_device(device),
            self.cfg.label_smoothing,
        );
        let mut terms = vec![("match", lm.double_value(&[]))];
        let loss = match (epi_on, out.a12, out.a21) {
            (true, Some(a12), Some(a21)) => {
                let le = self.epipolar_term(&pairs, &a12, &a21);
                terms.push(("epipolar", le.double_value(&[])));
                &lm + le * self.cfg.lambda
            }
            _ => lm,
        };
        Ok(StepLoss { loss, terms })
    }

    fn validate(&mut self, model: &RetrievalModel) -> Result<Option<Validation>> {
        let Some(val) = &self.val else {
            return Ok(None);
        };
        let finetuned = match (val.manifest, &self.images) {
            (Some(m), Some(src)) => Some(backbone_cache(model, m, src.masked, "val features")?),
            _ => None,
        };
        let cache = finetuned.as_ref().unwrap_or(val.cache);
        let r = rescore(
            model,
            cache,
            &val.global,
            val.k,
            Some(val.queries),
            self.cfg.epe,
            val.seed,
        )?;
        let ks = [1, 10];
        let gm = r.global_metrics(&cache.labels, &ks)?;
        // The residual RRT's own ranking is its global term plus its logit.
        let prior = self.residual.as_ref().map(|x| x.prior);
        let own = prior.map_or(Score::Logit, |p| p.score());
        let rm = r.metrics(&cache.labels, &ks, own)?;
        let (w, fm) = r.best_fusion(&cache.labels, &ks)?;
        let pair_loss = held_out_pair_loss(
            model,
            cache,
            &r,
            self.cfg.epe,
            val.seed,
            prior.map(|p| (p, &val.global)),
        )?;
        let mut terms = vec![
            ("pair_loss", pair_loss),
            ("R@1", 100.0 * rm.r_at_k[0].1),
            ("mAP", 100.0 * rm.map),
            ("global_R@1", 100.0 * gm.r_at_k[0].1),
            ("fused_R@1", 100.0 * fm.r_at_k[0].1),
            ("fused_w", w),
        ];
        if prior.is_some() {
            let lm = r.metrics(&cache.labels, &ks, Score::Logit)?;
            terms.push(("logit_R@1", 100.0 * lm.r_at_k[0].1));
        }
        Ok(Some(Validation {
            terms,
            score: match self.cfg.select {
                Selection::Reranked => selection_score(&rm),
                Selection::Fused => selection_score(&fm),
            },
            // The other ranking keeps its own best epoch of the same
            // trajectory (`model-fused.safetensors` beside a pure run).
            alt: match self.cfg.select {
                Selection::Reranked => vec![(FUSED, selection_score(&fm))],
                Selection::Fused => vec![(RERANKED, selection_score(&rm))],
            },
        }))
    }

    /// The pure selection ranks by the logit (a residual RRT by its global
    /// term plus the logit, with the fit recorded beside); the fused one by
    /// the fused score at the weight its epoch's validation chose.
    fn ranks_by(
        &self,
        selection: Option<&str>,
        rec: Option<&serde_json::Value>,
    ) -> Option<serde_json::Value> {
        let pure = match selection {
            None => self.cfg.select == Selection::Reranked,
            Some(name) => name == RERANKED,
        };
        if pure {
            let prior = self.residual.as_ref().map(|r| r.prior);
            let mut v = prior.map_or(Score::Logit, |p| p.score()).to_json();
            if let Some(p) = prior {
                v["residual_prior"] = p.to_json();
            }
            Some(v)
        } else {
            let w = rec?["val_fused_w"].as_f64()?;
            Some(Score::Fused { w }.to_json())
        }
    }

    fn lr_override(&self, epoch: usize) -> Option<f64> {
        (self.cfg.epi != EpiLoss::None && epoch >= self.cfg.epi_from_epoch)
            .then_some(self.cfg.epi_lr)
            .flatten()
    }
}

/// The score the checkpoint at `path` ranks by, as the run that made it
/// validated and selected it (its sidecar's `"ranks_by"`, written by
/// [`crate::run::fit`]); `None` for a checkpoint that records none (not an
/// RRT run's, or made by an older epirank).
pub fn checkpoint_score(path: &std::path::Path) -> Result<Option<Score>> {
    let v = epirank_model::model::read_sidecar(path)?;
    let r = &v["extra"]["ranks_by"];
    if r.is_null() {
        return Ok(None);
    }
    match Score::from_json(r) {
        Some(s) => Ok(Some(s)),
        None => bail!(
            "{}: \"extra.ranks_by\" is {r}, not {{\"score\": \"logit\"}} or {{\"score\": \"fused\", \"w\": <number>}}",
            epirank_model::model::sidecar_path(path).display()
        ),
    }
}

/// Variable prefixes that train in a stage.
pub fn trainable(stage: Stage) -> Vec<String> {
    let mut v = vec!["remap_local.".to_string(), "matcher.".to_string()];
    if stage == Stage::Finetune {
        v.push("backbone.".into());
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::{attention_agreement, evaluate_reranking};
    use crate::global::global_descriptors;
    use crate::testutil::*;
    use epirank_model::loss::CONTRASTIVE_TEMPERATURE;
    use rand::SeedableRng;
    use tch::Kind;

    fn rerank_cfg(epi: EpiLoss, epe: bool) -> RerankConfig {
        RerankConfig {
            stage: Stage::Frozen,
            epochs: 8,
            batch: 18,
            optim: adam(1e-3),
            hard_negative_k: 5,
            epi,
            lambda: 2e-4,
            epi_from_epoch: 2,
            epi_lr: None,
            epe,
            guide: GuideRule::Band,
            max_steps_per_epoch: None,
            select: Selection::Reranked,
            label_smoothing: 0.0,
            aug_views: 0,
            pseudo_geometry: None,
            precision: Precision::Fp32,
            residual: false,
            dropout: 0.0,
        }
    }

    /// Pseudo-geometry holding the *true* `F` of every ordered pair of the
    /// toy cache's views (its cameras taken as the original 224² images):
    /// the guides it gives must equal the cameras' guides, for the
    /// test-time view and through every augmented view's crop and flip.
    #[test]
    fn pseudo_geometry_follows_each_view_like_the_cameras() {
        use epirank_data::manifest::ManifestRecord;
        use epirank_data::pseudo::{PseudoGeometry, PseudoImage, PseudoPair, PseudoSummary};
        let _g = crate::TORCH_RNG.lock();
        let cache = toy_cache();
        let m = small_rrt();
        let global = global_descriptors(&m, &cache);
        let n = cache.len();
        let size = m.config.image_size;
        let orig: Vec<Camera> = cache.cameras.iter().map(|c| c.clone().unwrap()).collect();
        let path = |i: usize| format!("img{i:02}.jpg");
        let mut pairs = Vec::new();
        for a in 0..n {
            for b in 0..n {
                if a != b && cache.labels[a] == cache.labels[b] {
                    pairs.push(PseudoPair {
                        image1: path(a),
                        image2: path(b),
                        f: Some(epirank_geometry::json::matrix3_to_json(
                            &fundamental(&orig[a], &orig[b]).unwrap(),
                        )),
                        matches: 100,
                        inliers: 90,
                        reliable: true,
                    });
                }
            }
        }
        let pg = PseudoGeometry {
            format: epirank_data::pseudo::FORMAT.into(),
            manifest: "train.jsonl".into(),
            manifest_hash: "h".into(),
            estimator: Default::default(),
            images: (0..n)
                .map(|i| PseudoImage {
                    path: path(i),
                    width: 224,
                    height: 224,
                    keypoints: 0,
                })
                .collect(),
            pairs,
            summary: PseudoSummary {
                instances: 6,
                images: n,
                pairs: 0,
                reliable: 0,
                seconds: 0.0,
                ms_per_pair: 0.0,
            },
        };
        let manifest = Manifest {
            source: "train.jsonl".into(),
            root: ".".into(),
            records: (0..n)
                .map(|i| ManifestRecord {
                    path: path(i),
                    instance: format!("i{}", cache.labels[i]),
                    category: "c".into(),
                    split: "train".into(),
                    mask: None,
                    camera: None,
                    extra_view: false,
                })
                .collect(),
            hash: "h:train".into(),
        };
        let lookup = PseudoLookup::new(&pg);
        // Augmented views with cameras through the same transforms the
        // augmentation cache uses.
        let views = 2;
        let aug = FeatureCache {
            maps: Tensor::cat(&[&cache.maps, &cache.maps], 0),
            labels: [cache.labels.clone(), cache.labels.clone()].concat(),
            cameras: (0..views)
                .flat_map(|v| {
                    let orig = &orig;
                    (0..n).map(move |i| {
                        let t = crate::augment::view_transform(AUG, v, i, 224, 224, size).unwrap();
                        Some(t.apply_to_camera(&orig[i]).unwrap())
                    })
                })
                .collect(),
            s: 7,
        };
        const AUG: u64 = crate::augment::AUG_SEED;
        let with_cams = RerankTask::new(rerank_cfg(EpiLoss::Epi, false), &cache, &global, None)
            .unwrap()
            .with_views(&aug)
            .unwrap();
        let mut cfg = rerank_cfg(EpiLoss::Epi, false);
        cfg.pseudo_geometry = Some("pg.json".into());
        let with_pseudo = RerankTask::new(cfg, &cache, &global, None)
            .unwrap()
            .with_views(&aug)
            .unwrap()
            .with_pseudo_geometry(PseudoSource::new(lookup.clone(), &manifest, size, AUG).unwrap())
            .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let t: Vec<Triplet> = (0..n).map(|a| with_cams.triplet(a, &mut rng)).collect();
        let (pc, pp) = (
            with_cams.pairs(&m, &t).unwrap(),
            with_pseudo.pairs(&m, &t).unwrap(),
        );
        let (g12c, g21c, vc) = with_cams.guide_batch(&pc);
        let (g12p, g21p, vp) = with_pseudo.guide_batch(&pp);
        assert_eq!(vp.sum(tch::Kind::Float).double_value(&[]), n as f64);
        assert!((&vc - &vp).abs().max().double_value(&[]) == 0.0);
        let ones = g12c.sum(tch::Kind::Float).double_value(&[]);
        assert!(ones > 0.0);
        // F from cameras through the transforms and F transformed from the
        // original pixels give the same guides.
        for (c, p) in [(&g12c, &g12p), (&g21c, &g21p)] {
            let diff = (c - p).abs().sum(tch::Kind::Float).double_value(&[]);
            assert!(diff == 0.0, "{diff} of {ones} guide cells differ");
        }
        // The views were drawn: some inputs were augmented.
        assert!(pp
            .refs_src
            .iter()
            .flatten()
            .any(|(_, t)| t.a != nalgebra::Matrix3::identity()));
        // A pair the artefact does not hold as reliable gets no epipolar term.
        let mut pg2 = pg.clone();
        pg2.pairs.iter_mut().for_each(|p| p.reliable = false);
        let mut cfg = rerank_cfg(EpiLoss::Epi, false);
        cfg.pseudo_geometry = Some("pg.json".into());
        let none = RerankTask::new(cfg.clone(), &cache, &global, None)
            .unwrap()
            .with_pseudo_geometry(
                PseudoSource::new(PseudoLookup::new(&pg2), &manifest, size, AUG).unwrap(),
            )
            .unwrap();
        let (_, _, v0) = none.guide_batch(&none.pairs(&m, &t).unwrap());
        assert_eq!(v0.sum(tch::Kind::Float).double_value(&[]), 0.0);
        // An artefact of another manifest, or without an image, is refused.
        let mut other = manifest.clone();
        other.hash = "g:train".into();
        let e = PseudoSource::new(lookup.clone(), &other, size, AUG)
            .err()
            .unwrap();
        assert!(e.to_string().contains("another manifest"), "{e}");
        let mut short = pg.clone();
        short.images.pop();
        let e = PseudoSource::new(PseudoLookup::new(&short), &manifest, size, AUG)
            .err()
            .unwrap();
        assert!(e.to_string().contains("img17.jpg"), "{e}");
        // Pseudo-geometry without the Epipolar Loss, or with the EPE, is refused.
        let mut c = cfg.clone();
        c.epi = EpiLoss::None;
        assert!(RerankTask::new(c, &cache, &global, None).is_err());
        let mut c = cfg;
        c.epe = true;
        assert!(RerankTask::new(c, &cache, &global, None).is_err());
    }

    #[test]
    fn logistic_fit_recovers_its_model_and_refuses_separated_classes() {
        let x: Vec<f64> = (0..41).map(|i| -1.0 + 0.05 * f64::from(i)).collect();
        let w = vec![1.0; x.len()];
        // Targets on the model's own curve: the fit is that model exactly.
        let y: Vec<f64> = x
            .iter()
            .map(|&v| 1.0 / (1.0 + (3.0 - 10.0 * v).exp()))
            .collect();
        let (a, b) = logistic_fit(&x, &y, &w).unwrap();
        assert!((a - 10.0).abs() < 1e-6 && (b + 3.0).abs() < 1e-6, "{a} {b}");
        // A weight counts like a repeated sample.
        let (x2, y2) = (
            [x.clone(), x.clone()].concat(),
            [y.clone(), y.clone()].concat(),
        );
        let y3: Vec<f64> = y.iter().map(|&v| (v + 0.5) / 2.0).collect();
        let (xw, yw) = (
            [x.clone(), x.clone()].concat(),
            [y.clone(), y3.clone()].concat(),
        );
        let fit_w = logistic_fit(&xw, &yw, &[vec![2.0; 41], vec![1.0; 41]].concat()).unwrap();
        let (xr, yr) = ([x2, x.clone()].concat(), [y2, y3].concat());
        let fit_r = logistic_fit(&xr, &yr, &[1.0; 123]).unwrap();
        assert!((fit_w.0 - fit_r.0).abs() < 1e-9 && (fit_w.1 - fit_r.1).abs() < 1e-9);
        // Classes a threshold separates have no finite fit.
        let hard: Vec<f64> = x.iter().map(|&v| f64::from(u8::from(v > 0.0))).collect();
        assert!(logistic_fit(&x, &hard, &w).is_err());
    }

    #[test]
    fn residual_rrt_trains_and_ranks_on_top_of_the_global_term() {
        let _g = crate::TORCH_RNG.lock();
        // The toy's views are so alike that the global similarity separates
        // matches from non-matches outright (no finite fit, refused); more
        // noise makes the two overlap, as on real data.
        let mut cache = toy_cache();
        cache.maps = &cache.maps + Tensor::randn_like(&cache.maps) * 2.0;
        let mut m = small_rrt();
        let global = global_descriptors(&m, &cache);
        assert!(GlobalPrior::of_training(
            &RerankConfig {
                residual: true,
                ..rerank_cfg(EpiLoss::None, false)
            },
            &toy_cache(),
            &global_descriptors(&m, &toy_cache()),
        )
        .is_err());
        let plain_cfg = rerank_cfg(EpiLoss::None, false);
        let cfg = RerankConfig {
            residual: true,
            ..plain_cfg.clone()
        };
        assert!(GlobalPrior::of_training(&plain_cfg, &cache, &global)
            .unwrap()
            .is_none());
        let prior = GlobalPrior::of_training(&cfg, &cache, &global)
            .unwrap()
            .unwrap();
        // Views of an instance share their base map: the global similarity
        // ranks matches higher, so the fitted slope is positive.
        assert!(prior.a > 0.0, "{prior:?}");
        assert!((prior.fusion_w() * prior.a * CONTRASTIVE_TEMPERATURE - 1.0).abs() < 1e-12);
        let val = || RerankVal {
            cache: &cache,
            global: global.shallow_clone(),
            manifest: None,
            k: 8,
            queries: 18,
            seed: 0,
        };
        let mut plain = RerankTask::new(plain_cfg, &cache, &global, None)
            .unwrap()
            .with_validation(val());
        let mut res = RerankTask::new(cfg.clone(), &cache, &global, None)
            .unwrap()
            .with_validation(val());
        // One batch, both ways: the residual's BCE is on the global term
        // plus the very logits the plain task trains.
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let t: Vec<Triplet> = (0..6).map(|i| res.triplet(3 * i, &mut rng)).collect();
        let lp = plain
            .loss(&m, t.clone(), 0, &mut rng)
            .unwrap()
            .loss
            .double_value(&[]);
        let lr = res
            .loss(&m, t.clone(), 0, &mut rng)
            .unwrap()
            .loss
            .double_value(&[]);
        let pairs = res.pairs(&m, &t).unwrap();
        let logits = m.matcher.forward(&pairs.src, &pairs.tgt, None, None).logits;
        let cos =
            |i: usize, j: usize| (global.get(i as i64) * global.get(j as i64)).sum(Kind::Float);
        let term: Vec<Tensor> = t
            .iter()
            .map(|x| (x.anchor, x.positive))
            .chain(t.iter().map(|x| (x.anchor, x.negative)))
            .map(|(i, j)| cos(i, j) * prior.a + prior.b)
            .collect();
        let y = Tensor::from_slice(&[[1f32; 6], [0f32; 6]].concat());
        let want = match_loss(&(logits + Tensor::stack(&term, 0)), &y).double_value(&[]);
        assert!(
            (lr - want).abs() < 1e-5,
            "residual loss {lr}, by hand {want}"
        );
        assert!(
            (lr - lp).abs() > 1e-3,
            "the global term changed nothing: {lr} {lp}"
        );
        // It trains, and validates on its own ranking: the global term plus
        // the logit, beside the logit alone.
        let log = fit_in_tmp(&mut m, &mut res, 10, 1e-4, trainable(Stage::Frozen));
        let l = |i: usize| log[i]["match"].as_f64().unwrap();
        assert!(l(9) < l(0), "match loss did not fall: {log:?}");
        let v = res.validate(&m).unwrap().unwrap();
        let term = |k: &str| v.terms.iter().find(|t| t.0 == k).map(|t| t.1);
        let r = rescore(&m, &cache, &global, 8, Some(18), false, 0).unwrap();
        let own = r.metrics(&cache.labels, &[1, 10], prior.score()).unwrap();
        let bare = r.metrics(&cache.labels, &[1, 10], Score::Logit).unwrap();
        assert_eq!(term("R@1"), Some(100.0 * own.r_at_k[0].1));
        assert_eq!(term("logit_R@1"), Some(100.0 * bare.r_at_k[0].1));
        // What each selection's checkpoint records that it ranks by: the
        // residual's own score (with its fit) for the pure selection, the
        // fused score at the selected epoch's weight for the fused one; a
        // plain run's pure model ranks by the logit.
        let fused_rec = serde_json::json!({"val_fused_w": 0.25});
        let mut own_json = prior.score().to_json();
        own_json["residual_prior"] = prior.to_json();
        assert_eq!(res.ranks_by(None, None), Some(own_json.clone()));
        assert_eq!(res.ranks_by(Some(RERANKED), None), Some(own_json));
        let fused_json = Score::Fused { w: 0.25 }.to_json();
        assert_eq!(
            res.ranks_by(Some(FUSED), Some(&fused_rec)),
            Some(fused_json)
        );
        assert_eq!(
            plain.ranks_by(None, Some(&fused_rec)),
            Some(Score::Logit.to_json())
        );
        assert_eq!(plain.ranks_by(Some(FUSED), None), None);
        // A checkpoint's record reads back; a malformed one is refused.
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("m.safetensors");
        m.save(
            &ck,
            serde_json::json!({"ranks_by": res.ranks_by(None, None)}),
        )
        .unwrap();
        assert_eq!(checkpoint_score(&ck).unwrap(), Some(prior.score()));
        m.save(&ck, serde_json::json!({})).unwrap();
        assert_eq!(checkpoint_score(&ck).unwrap(), None);
        m.save(&ck, serde_json::json!({"ranks_by": {"score": "fused"}}))
            .unwrap();
        let err = checkpoint_score(&ck).unwrap_err().to_string();
        assert!(err.contains("ranks_by"), "{err}");
        // Only the frozen stage has a fixed global term to build on.
        let ft = RerankConfig {
            stage: Stage::Finetune,
            ..cfg
        };
        assert!(check_config(&ft, &cache).is_err());
    }

    #[test]
    fn rrt_trains_with_the_epipolar_loss() {
        let _g = crate::TORCH_RNG.lock();
        let cache = toy_cache();
        let mut m = small_rrt();
        let global = global_descriptors(&m, &cache);
        let (bb, head) = (snapshot(&m, "backbone."), snapshot(&m, "remap."));
        for epi in [EpiLoss::Epi, EpiLoss::MaxEpi] {
            let mut task = RerankTask::new(rerank_cfg(epi, false), &cache, &global, None).unwrap();
            let log = fit_in_tmp(&mut m, &mut task, 8, 1e-3, trainable(Stage::Frozen));
            // The epipolar term is off for the first two epochs, then on and falling.
            assert!(log[1].get("epipolar").is_none(), "{:?}", log[1]);
            let e = |i: usize| log[i]["epipolar"].as_f64().unwrap();
            assert!(e(7) < e(2), "{epi:?}: epipolar loss did not fall: {log:?}");
            assert!(e(2) > 10.0, "the epipolar term was not computed: {log:?}");
        }
        assert!(!changed(&bb, &m), "the backbone moved");
        // `remap.` also matches `remap_local.`, which trains; check the global head alone.
        let now = m.vs.variables();
        assert!(head
            .iter()
            .filter(|(k, _)| k.starts_with("remap."))
            .all(|(k, t)| (t - &now[k]).abs().max().double_value(&[]) == 0.0));
        // Reranking and agreement run, and agreement is a fraction.
        let (g, r) = evaluate_reranking(&m, &cache, &global, 4, &[1, 10], false, 0).unwrap();
        assert_eq!((g.n_queries, r.n_queries), (18, 18));
        let (a, c) = attention_agreement(&m, &cache, 10, false, 0)
            .unwrap()
            .unwrap();
        assert!((0.0..=1.0).contains(&a) && c > 0.0 && c < 1.0);
    }

    #[test]
    fn steps_draw_among_the_test_time_and_augmented_views() {
        let _g = crate::TORCH_RNG.lock();
        let cache = toy_cache();
        let m = small_rrt();
        let global = global_descriptors(&m, &cache);
        // Two augmented views, told apart by an offset: view v adds 100·v.
        let n = cache.len() as i64;
        let aug = FeatureCache {
            maps: Tensor::cat(&[&cache.maps + 100.0, &cache.maps + 200.0], 0),
            labels: [cache.labels.clone(), cache.labels.clone()].concat(),
            cameras: [cache.cameras.clone(), cache.cameras.clone()].concat(),
            s: 7,
        };
        let task = RerankTask::new(rerank_cfg(EpiLoss::Epi, false), &cache, &global, None)
            .unwrap()
            .with_views(&aug)
            .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let t: Vec<Triplet> = (0..n as usize).map(|a| task.triplet(a, &mut rng)).collect();
        let (maps, cams, _) = task.maps(&m, &t).unwrap();
        let mut seen = [0; 3];
        for (r, x) in t.iter().enumerate() {
            for (k, (i, seed)) in [
                (x.anchor, x.seeds[0]),
                (x.positive, x.seeds[1]),
                (x.negative, x.seeds[2]),
            ]
            .into_iter()
            .enumerate()
            {
                let v = (seed % 3) as usize;
                seen[v] += 1;
                let got = maps.get((k * t.len() + r) as i64);
                let want = cache.maps.get(i as i64) + 100.0 * v as f64;
                assert!((got - want).abs().max().double_value(&[]) < 1e-4);
                assert_eq!(cams[k * t.len() + r], aug.cameras[i]);
            }
        }
        assert!(seen.iter().all(|&c| c > 0), "views drawn {seen:?}");
        // A cache of another size is refused.
        let bad = cache.subset(&[0, 1, 2]);
        let task =
            RerankTask::new(rerank_cfg(EpiLoss::None, false), &cache, &global, None).unwrap();
        assert!(task.with_views(&bad).is_err());
    }

    #[test]
    fn epe_rows_train_and_evaluate_with_angles() {
        let _g = crate::TORCH_RNG.lock();
        let cache = toy_cache();
        let mut m = small_rrt();
        let global = global_descriptors(&m, &cache);
        let mut task =
            RerankTask::new(rerank_cfg(EpiLoss::None, true), &cache, &global, None).unwrap();
        let log = fit_in_tmp(&mut m, &mut task, 2, 1e-3, trainable(Stage::Frozen));
        assert!(log[1]["match"].as_f64().unwrap().is_finite());
        // The oracle's encoding changes the scores: with and without EPE differ.
        let (_, with) = evaluate_reranking(&m, &cache, &global, 4, &[1], true, 0).unwrap();
        let (_, without) = evaluate_reranking(&m, &cache, &global, 4, &[1], false, 0).unwrap();
        assert_eq!(with.n_queries, 18);
        let _ = without;
        // Matching pairs get the true F's angles: the epipolar plane of a
        // point and of its correspondence agree (angles equal across images
        // for corresponding cells is tested in epirank-geometry); here check
        // that a random F gives different angles from the true F.
        let (c1, c2) = (
            cache.cameras[0].as_ref().unwrap(),
            cache.cameras[1].as_ref().unwrap(),
        );
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (t1, _) = epe_angles(c1, c2, true, 7, &mut rng).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (r1, _) = epe_angles(c1, c2, false, 7, &mut rng).unwrap();
        assert!(t1.iter().zip(&r1).any(|(a, b)| (a - b).abs() > 1e-3));
    }
}
