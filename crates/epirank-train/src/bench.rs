//! Benchmarks of the training hot paths, compared against PyTorch by
//! `benches/rrt_step.sh` (never timed in tests).
//!
//! [`rrt_step`] times one optimiser step of the frozen RRT stage exactly as
//! [`crate::run::fit`] runs it — the task's loss on a batch of triplets
//! (local head, pairs, RRT forward, smoothed match BCE), backward, gradient
//! clipping, Adam — on random 320-channel 7×7 maps with the full RRT
//! (6 layers, 4 heads, d 128, FF 1024). `benches/rrt_step_pytorch.py` does
//! the same in plain PyTorch.

use std::time::Instant;

use anyhow::Result;
use epirank_model::model::{ModelConfig, RetrievalModel};
use epirank_model::precision::Precision;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

use crate::cache::FeatureCache;
use crate::experiment::PresetName;
use crate::optim::Optimizer;
use crate::rerank::{trainable, RerankTask, Stage};
use crate::run::Task;

/// The median of timings (the upper one of an even count; NaN for none).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Timings of [`rrt_step`].
#[derive(Debug, Clone, Serialize)]
pub struct StepTimes {
    /// Anchors per step (each gives a positive and a negative pair).
    pub batch: usize,
    /// Median milliseconds per step.
    pub ms: f64,
    /// Every timed step, ms.
    pub all_ms: Vec<f64>,
}

/// Times `iters` steps (after `warmup`) of the frozen RRT stage with the
/// `cpu` preset's optimiser and `batch` anchors per step.
pub fn rrt_step(
    batch: usize,
    warmup: usize,
    iters: usize,
    precision: Precision,
    device: Device,
) -> Result<StepTimes> {
    tch::manual_seed(0);
    let mut model = RetrievalModel::new(ModelConfig::default(), device);
    model.matcher.set_precision(precision);
    // 2 views per instance, enough instances for distinct triplets.
    let n = (4 * batch).max(8);
    let cache = FeatureCache {
        maps: Tensor::randn([n as i64, 320, 7, 7], (Kind::Float, device)),
        labels: (0..n as u32).map(|i| i / 2).collect(),
        cameras: vec![None; n],
        s: 7,
    };
    let global = Tensor::randn([n as i64, 128], (Kind::Float, device));
    let mut cfg = PresetName::Cpu.preset().rrt;
    cfg.batch = batch;
    cfg.precision = precision;
    let mut task = RerankTask::new(cfg.clone(), &cache, &global, None)?;
    let mut opt = Optimizer::new(&model.vs, &trainable(Stage::Frozen), cfg.optim.clone())?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut batches = Vec::new();
    let mut all_ms = Vec::new();
    for i in 0..warmup + iters {
        if batches.is_empty() {
            batches = task.batches(0, &mut rng)?;
        }
        let b = batches.pop().expect("a batch");
        let t0 = Instant::now();
        opt.zero_grad();
        let sl = task.loss(&model, b, 0, &mut rng)?;
        sl.loss.backward();
        opt.clip();
        opt.step(cfg.optim.lr);
        if device.is_cuda() {
            tch::Cuda::synchronize(0);
        }
        if i >= warmup {
            all_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    let ms = median(all_ms.clone());
    Ok(StepTimes { batch, ms, all_ms })
}

/// [`extract_rate`]'s result.
#[derive(Debug, Clone, Serialize)]
pub struct ExtractTimes {
    pub images: usize,
    pub batch: usize,
    /// Median images/s end to end (decode, resize, crop, forward, heads),
    /// fused backbone.
    pub fused_per_s: f64,
    /// The same through the plain eval forward.
    pub plain_per_s: f64,
    /// `fused_per_s / plain_per_s`.
    pub ratio: f64,
    /// Largest difference between the two paths' global descriptors.
    pub max_diff: f64,
}

/// Times the pretrained extraction of the first `limit` images of
/// `manifest` end to end through the fused backbone and through the plain
/// eval forward, alternated `repeats` times (after one untimed pass each),
/// and compares the descriptors the two give.
pub fn extract_rate(
    manifest: &std::path::Path,
    limit: usize,
    batch: usize,
    repeats: usize,
    device: Device,
) -> Result<ExtractTimes> {
    use epirank_data::pipeline::{Loader, OnError};
    let m = epirank_data::manifest::Manifest::read(manifest, None)?;
    let n = limit.min(m.len());
    if n == 0 || batch == 0 || repeats == 0 {
        anyhow::bail!("nothing to time: --limit, --batch and --repeats must be at least 1 and the manifest not empty");
    }
    let mut ex = crate::extract::Extractor::new("pretrained", 224, device)?;
    let norm = ex.normalization();
    let run = |ex: &crate::extract::Extractor| -> Result<(f64, Tensor)> {
        let jobs = (0..n)
            .map(|i| crate::cache::load_job(&m, i, false, None))
            .collect::<Result<Vec<_>>>()?;
        let t0 = Instant::now();
        let mut out = Vec::new();
        for b in Loader::start(jobs, 224, norm, batch, 2, OnError::Fail) {
            let x = crate::cache::batch_tensor(&b?.samples, 224, device);
            out.push(ex.embed(&x).0.to_device(Device::Cpu));
        }
        Ok((n as f64 / t0.elapsed().as_secs_f64(), Tensor::cat(&out, 0)))
    };
    let (mut fused, mut plain) = (Vec::new(), Vec::new());
    let mut last = (None, None);
    for r in 0..=repeats {
        for on in [true, false] {
            ex.set_fused(on);
            let (rate, g) = run(&ex)?;
            if r > 0 {
                if on {
                    fused.push(rate)
                } else {
                    plain.push(rate)
                }
            }
            if on {
                last.0 = Some(g)
            } else {
                last.1 = Some(g)
            }
        }
    }
    let (f, p) = (median(fused), median(plain));
    let (a, b) = (last.0.expect("ran"), last.1.expect("ran"));
    Ok(ExtractTimes {
        images: n,
        batch,
        fused_per_s: f,
        plain_per_s: p,
        ratio: f / p,
        max_diff: (a - b).abs().max().double_value(&[]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_step_bench_runs_real_steps() {
        let _g = crate::TORCH_RNG.lock();
        for p in [Precision::Fp32, Precision::Bf16] {
            let t = rrt_step(2, 1, 2, p, Device::Cpu).unwrap();
            assert_eq!(t.all_ms.len(), 2);
            assert!(t.ms > 0.0 && t.ms.is_finite());
        }
    }
}
