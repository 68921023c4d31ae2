//! The global head's training stage (paper Sec. 3.1 and Appendix C): the
//! batch-wise contrastive loss (τ = 0.05) on the `remap` head over cached
//! pooled frozen maps ([`crate::cache::FeatureCache`]). Its descriptors
//! rank the test split (the "global" rows of Table 1) and give the RRT its
//! hard negatives and its candidates.

use anyhow::{bail, Result};
use epirank_model::loss::{contrastive_loss, CONTRASTIVE_TEMPERATURE};
use epirank_model::model::{l2_normalize, RetrievalModel};
use epirank_retrieval::Metrics;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::Module;
use tch::Tensor;

use crate::cache::{index, instances_of, FeatureCache};
use crate::optim::OptimSpec;
use crate::run::{StepLoss, Task, Validation};

/// Configuration of the global head's training.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct GlobalConfig {
    pub epochs: usize,
    /// Instances per batch `P` (2 views each).
    pub instances_per_batch: usize,
    pub optim: OptimSpec,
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
        let instances: Vec<Vec<usize>> = instances_of(&cache.labels)
            .into_iter()
            .filter(|v| v.len() >= 2)
            .collect();
        if instances.len() < 2 {
            bail!("the training split has {} instances with ≥ 2 views; the contrastive loss needs at least 2", instances.len());
        }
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

/// The selection score of a validation ranking: R@1, then mAP (both in
/// percent; mAP only breaks R@1 ties in practice).
pub fn selection_score(m: &Metrics) -> f64 {
    100.0 * m.r_at_k[0].1 + 0.01 * 100.0 * m.map
}

impl Task for GlobalTask {
    type Batch = (Vec<usize>, Vec<i64>);

    fn batches(&mut self, _epoch: usize, rng: &mut ChaCha8Rng) -> Result<Vec<Self::Batch>> {
        let mut order: Vec<usize> = (0..self.instances.len()).collect();
        order.shuffle(rng);
        Ok(order
            .chunks(self.p)
            .filter(|c| c.len() >= 2)
            .map(|chunk| {
                let mut ix = Vec::new();
                let mut lab = Vec::new();
                for &k in chunk {
                    ix.extend(self.instances[k].choose_multiple(rng, 2).copied());
                    lab.extend([k as i64, k as i64]);
                }
                (ix, lab)
            })
            .collect())
    }

    fn validate(&mut self, model: &RetrievalModel) -> Result<Option<Validation>> {
        let Some((pooled, labels, queries)) = &self.val else {
            return Ok(None);
        };
        let d = l2_normalize(&model.remap.forward(pooled));
        let dim = d.size()[1] as usize;
        let dv = Vec::<f32>::try_from(d.to_device(tch::Device::Cpu).flatten(0, -1))?;
        let ranks = epirank_retrieval::descriptor_ranks(&dv, dim, labels, None)?;
        let m = Metrics::from_ranks(&ranks[..*queries], &[1, 10])?;
        Ok(Some(Validation {
            terms: vec![("R@1", 100.0 * m.r_at_k[0].1), ("mAP", 100.0 * m.map)],
            score: selection_score(&m),
            alt: vec![],
        }))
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
        let d = l2_normalize(&model.remap.forward(&x));
        let loss = contrastive_loss(
            &d,
            &Tensor::from_slice(&lab).to_device(d.device()),
            CONTRASTIVE_TEMPERATURE,
        );
        let v = loss.double_value(&[]);
        Ok(StepLoss {
            loss,
            terms: vec![("contrastive", v)],
        })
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
