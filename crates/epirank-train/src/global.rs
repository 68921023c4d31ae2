//! The global head's training stage (paper Sec. 3.1 and Appendix C): the
//! batch-wise contrastive loss (τ = 0.05) on the `remap` head over cached
//! pooled frozen maps ([`crate::cache::FeatureCache`]). Its descriptors
//! rank the test split (the "global" rows of Table 1) and give the RRT its
//! hard negatives and its candidates.
//!
//! With `finetune_backbone` ([`GlobalImageTask`], issue #10's lever d and
//! the paper's "R50 (trained)", which trains the whole network) the
//! backbone trains too, on images under the training augmentation
//! (random-resized crop + flip, freshly drawn every step), starting from a
//! head trained on the frozen maps. An RRT on such a global model then
//! caches its frozen maps through the finetuned backbone
//! ([`crate::experiment::SettingData::load_through`]).

use anyhow::{bail, Result};
use epirank_model::loss::{contrastive_loss, CONTRASTIVE_TEMPERATURE};
use epirank_model::model::{l2_normalize, RetrievalModel};
use epirank_retrieval::Metrics;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::Module;
use tch::Tensor;

use epirank_data::manifest::Manifest;
use epirank_data::pipeline::{load_sample, Normalization};
use rand::Rng;

use crate::cache::{backbone_cache, index, instances_of, load_job, FeatureCache};
use crate::optim::OptimSpec;
use crate::run::{StepLoss, Task, Validation};

/// Configuration of the global head's training.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct GlobalConfig {
    pub epochs: usize,
    /// Instances per batch `P` (2 views each).
    pub instances_per_batch: usize,
    pub optim: OptimSpec,
    /// Train the backbone with the head, on augmented images
    /// ([`GlobalImageTask`]); recorded only when on, so that run folders
    /// made before the option existed still resume.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub finetune_backbone: bool,
}

/// The batch-wise contrastive loss on the global head over cached pooled
/// maps: batches of `P` instances × 2 random views, τ = 0.05.
pub struct GlobalTask {
    pooled: Tensor,
    instances: Vec<Vec<usize>>,
    p: usize,
    /// Pooled maps and labels of the validation gallery, and how many of
    /// its first images query.
    val: Option<(Tensor, Vec<u32>, usize)>,
}

impl GlobalTask {
    pub fn new(cache: &FeatureCache, instances_per_batch: usize) -> Result<Self> {
        let instances = trainable_instances(&cache.labels)?;
        Ok(Self {
            pooled: cache.pooled(),
            instances,
            p: instances_per_batch.max(2),
            val: None,
        })
    }

    /// Validates every epoch (R@1 and mAP of the global ranking of the
    /// first `queries` images of `val` against all of it); the run's model
    /// is then the best validated epoch.
    pub fn with_validation(mut self, val: &FeatureCache, queries: usize) -> Self {
        if queries > 0 {
            self.val = Some((val.pooled(), val.labels.clone(), queries));
        }
        self
    }
}

/// Batches of `p` instances × 2 random views (indices, labels), every
/// instance with ≥ 2 views once per epoch.
fn instance_batches(
    instances: &[Vec<usize>],
    p: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<(Vec<usize>, Vec<i64>)> {
    let mut order: Vec<usize> = (0..instances.len()).collect();
    order.shuffle(rng);
    order
        .chunks(p)
        .filter(|c| c.len() >= 2)
        .map(|chunk| {
            let mut ix = Vec::new();
            let mut lab = Vec::new();
            for &k in chunk {
                ix.extend(instances[k].choose_multiple(rng, 2).copied());
                lab.extend([k as i64, k as i64]);
            }
            (ix, lab)
        })
        .collect()
}

/// Instances with ≥ 2 views of `labels`, refusing a split with fewer than
/// two of them.
fn trainable_instances(labels: &[u32]) -> Result<Vec<Vec<usize>>> {
    let instances: Vec<Vec<usize>> = instances_of(labels)
        .into_iter()
        .filter(|v| v.len() >= 2)
        .collect();
    if instances.len() < 2 {
        bail!("the training split has {} instances with ≥ 2 views; the contrastive loss needs at least 2", instances.len());
    }
    Ok(instances)
}

/// R@1 / mAP validation of global descriptors `d` (`[N, D]`) whose first
/// `queries` rows query the whole gallery.
fn validate_descriptors(d: &Tensor, labels: &[u32], queries: usize) -> Result<Validation> {
    let dim = d.size()[1] as usize;
    let dv = Vec::<f32>::try_from(d.to_device(tch::Device::Cpu).flatten(0, -1))?;
    let ranks = epirank_retrieval::descriptor_ranks(&dv, dim, labels, None)?;
    let m = Metrics::from_ranks(&ranks[..queries], &[1, 10])?;
    Ok(Validation {
        terms: vec![("R@1", 100.0 * m.r_at_k[0].1), ("mAP", 100.0 * m.map)],
        score: selection_score(&m),
        alt: vec![],
    })
}

/// The images of a split for [`GlobalImageTask`].
pub struct ImageSplit<'a> {
    pub manifest: &'a Manifest,
    pub masked: bool,
    pub norm: Normalization,
    pub size: u32,
}

/// The global contrastive loss with the backbone in the loop (lever d):
/// batches of `P` instances × 2 views, each view a fresh random-resized
/// crop + flip of its image; BatchNorm statistics stay frozen (as the RRT's
/// finetune stage), the weights train. Validation re-extracts its gallery
/// through the backbone as it is after the epoch.
pub struct GlobalImageTask<'a> {
    train: ImageSplit<'a>,
    instances: Vec<Vec<usize>>,
    p: usize,
    val: Option<(ImageSplit<'a>, usize)>,
}

impl<'a> GlobalImageTask<'a> {
    pub fn new(train: ImageSplit<'a>, instances_per_batch: usize) -> Result<Self> {
        let instances = trainable_instances(&train.manifest.instance_labels())?;
        Ok(Self {
            train,
            instances,
            p: instances_per_batch.max(2),
            val: None,
        })
    }

    /// Validates every epoch on the gallery `val` (its first `queries`
    /// images query).
    pub fn with_validation(mut self, val: ImageSplit<'a>, queries: usize) -> Self {
        if queries > 0 {
            self.val = Some((val, queries));
        }
        self
    }
}

impl Task for GlobalImageTask<'_> {
    /// Images, labels, augmentation seeds.
    type Batch = (Vec<usize>, Vec<i64>, Vec<u64>);

    fn batches(&mut self, _epoch: usize, rng: &mut ChaCha8Rng) -> Result<Vec<Self::Batch>> {
        Ok(instance_batches(&self.instances, self.p, rng)
            .into_iter()
            .map(|(ix, lab)| {
                let seeds = ix.iter().map(|_| rng.gen()).collect();
                (ix, lab, seeds)
            })
            .collect())
    }

    fn validate(&mut self, model: &RetrievalModel) -> Result<Option<Validation>> {
        let Some((val, queries)) = &self.val else {
            return Ok(None);
        };
        let cache = backbone_cache(model, val.manifest, val.masked, "validation")?;
        let d = global_descriptors(model, &cache);
        validate_descriptors(&d, &cache.labels, *queries).map(Some)
    }

    fn loss(
        &mut self,
        model: &RetrievalModel,
        (ix, lab, seeds): Self::Batch,
        _epoch: usize,
        _rng: &mut ChaCha8Rng,
    ) -> Result<StepLoss> {
        use rayon::prelude::*;
        let src = &self.train;
        let px = ix
            .par_iter()
            .zip(&seeds)
            .map(|(&i, &seed)| {
                let job = load_job(src.manifest, i, src.masked, Some(seed))?;
                Ok(load_sample(&job, src.size, &src.norm)?.pixels)
            })
            .collect::<Result<Vec<_>>>()?;
        let s = src.size as i64;
        let x = Tensor::from_slice(&px.concat())
            .view([ix.len() as i64, 3, s, s])
            .to_device(model.vs.device());
        let pooled =
            model
                .features(&x, false)
                .mean_dim([2i64, 3].as_slice(), false, tch::Kind::Float);
        Ok(contrastive_step(model, &pooled, &lab))
    }
}

/// The global loss on pooled backbone maps `[B, C]`: the head's remap,
/// L2 normalisation, contrastive loss over the batch's instance labels.
fn contrastive_step(model: &RetrievalModel, pooled: &Tensor, labels: &[i64]) -> StepLoss {
    let d = l2_normalize(&model.remap.forward(pooled));
    let loss = contrastive_loss(
        &d,
        &Tensor::from_slice(labels).to_device(d.device()),
        CONTRASTIVE_TEMPERATURE,
    );
    let v = loss.double_value(&[]);
    StepLoss {
        loss,
        terms: vec![("contrastive", v)],
    }
}

/// The selection score of a validation ranking: R@1, then mAP (both in
/// percent; mAP only breaks R@1 ties in practice).
pub fn selection_score(m: &Metrics) -> f64 {
    100.0 * m.r_at_k[0].1 + 0.01 * 100.0 * m.map
}

impl Task for GlobalTask {
    type Batch = (Vec<usize>, Vec<i64>);

    fn batches(&mut self, _epoch: usize, rng: &mut ChaCha8Rng) -> Result<Vec<Self::Batch>> {
        Ok(instance_batches(&self.instances, self.p, rng))
    }

    fn validate(&mut self, model: &RetrievalModel) -> Result<Option<Validation>> {
        let Some((pooled, labels, queries)) = &self.val else {
            return Ok(None);
        };
        let d = tch::no_grad(|| l2_normalize(&model.remap.forward(pooled)));
        validate_descriptors(&d, labels, *queries).map(Some)
    }

    fn loss(
        &mut self,
        model: &RetrievalModel,
        (ix, lab): Self::Batch,
        _epoch: usize,
        _rng: &mut ChaCha8Rng,
    ) -> Result<StepLoss> {
        let x = self
            .pooled
            .index_select(0, &index(&ix, self.pooled.device()));
        Ok(contrastive_step(model, &x, &lab))
    }
}

/// Global descriptors `[N, 128]` of cached maps through the trained head.
pub fn global_descriptors(model: &RetrievalModel, cache: &FeatureCache) -> Tensor {
    tch::no_grad(|| l2_normalize(&model.remap.forward(&cache.pooled())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::*;
    use epirank_model::model::ModelConfig;
    use tch::Device;

    #[test]
    fn global_head_learns_and_nothing_else_moves() {
        let _g = crate::TORCH_RNG.lock();
        let cache = toy_cache();
        let mut m = RetrievalModel::new(ModelConfig::default(), Device::Cpu);
        let (bb, rrt, head) = (
            snapshot(&m, "backbone."),
            snapshot(&m, "matcher."),
            snapshot(&m, "remap."),
        );
        let mut task = GlobalTask::new(&cache, 6).unwrap();
        let log = fit_in_tmp(&mut m, &mut task, 30, 1e-2, vec!["remap.".into()]);
        let loss = |i: usize| log[i]["contrastive"].as_f64().unwrap();
        assert!(loss(29) < 0.5 * loss(0), "contrastive loss {log:?}");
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
}
