//! Feature caches: the frozen backbone maps of a split with their labels
//! and network-input cameras (the fast path of the paper's "RRT + R50
//! (frozen)" rows), and the maps of a split through a finetuned backbone.
//!
//! Data comes from a descriptor store extracted with `--model pretrained
//! --local` ([`crate::extract`]): its `local` tensor is the frozen backbone
//! map of each image under the test-time transform. The cached path keeps
//! the geometry exact (each image's camera follows its test-time resize and
//! centre crop into `K`, and a pair's guides follow) but loses the random
//! crop/flip augmentation, which needs the backbone in the loop. The caches
//! go on to the training stages ([`crate::global`], [`crate::rerank`]) and
//! to evaluation ([`crate::evaluate`]).

use std::path::Path;

use anyhow::{bail, Context, Result};
use epirank_data::manifest::Manifest;
use epirank_data::pipeline::{test_plan, LoadJob, Loader, Normalization, OnError, Sample};
use epirank_geometry::Camera;
use epirank_model::backbone::BackboneKind;
use epirank_model::model::RetrievalModel;
use tch::{Device, Kind, Tensor};

use crate::rerank::Stage;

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
    /// Loads the cache of `manifest` from a store extracted with `--local`
    /// from a frozen backbone (`--model pretrained` or `backbone:CKPT`).
    pub fn load(manifest: &Manifest, store: &Path, device: Device) -> Result<Self> {
        let meta = epirank_retrieval::store::read_meta(store)?;
        epirank_retrieval::store::check_store(store, &meta, &manifest.hash, None)?;
        if !meta.model_hash.starts_with("pretrained") && !meta.model_hash.starts_with("backbone-") {
            bail!(
                "{}: the cache must be extracted with --model pretrained (or backbone:CKPT) --local (found model {})",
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

    /// The images `ix` (in that order) as a cache of their own, with dense
    /// labels renumbered from 0 in order of first appearance.
    pub fn subset(&self, ix: &[usize]) -> FeatureCache {
        let mut dense = std::collections::HashMap::new();
        let labels = ix
            .iter()
            .map(|&i| {
                let n = dense.len() as u32;
                *dense.entry(self.labels[i]).or_insert(n)
            })
            .collect();
        FeatureCache {
            maps: self.maps.index_select(0, &index(ix, self.maps.device())),
            labels,
            cameras: ix.iter().map(|&i| self.cameras[i].clone()).collect(),
            s: self.s,
        }
    }

    /// Whether the cache holds no image.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Pooled maps `[N, C]` (the input of the global head).
    pub fn pooled(&self) -> Tensor {
        self.maps.mean_dim([2i64, 3].as_slice(), false, Kind::Float)
    }
}

/// The pipeline normalisation a backbone expects (its mean and std, as the
/// image pipeline's `f32`s).
pub fn normalization(kind: BackboneKind) -> Normalization {
    let (mean, std) = kind.mean_std();
    Normalization {
        mean: mean.map(|v| v as f32),
        std: std.map(|v| v as f32),
    }
}

/// Indices as a libtorch index tensor on `device`.
pub(crate) fn index(ix: &[usize], device: Device) -> Tensor {
    Tensor::from_slice(&ix.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(device)
}

/// Image indices of each instance (dense labels).
pub(crate) fn instances_of(labels: &[u32]) -> Vec<Vec<usize>> {
    let n = labels.iter().max().map_or(0, |m| *m as usize + 1);
    let mut v = vec![Vec::new(); n];
    for (i, &l) in labels.iter().enumerate() {
        v[l as usize].push(i);
    }
    v
}

/// Network inputs `[B, 3, S, S]` of loaded samples (each `size` px square).
pub fn batch_tensor(samples: &[Sample], size: u32, device: Device) -> Tensor {
    let px: Vec<f32> = samples
        .iter()
        .flat_map(|s| s.pixels.iter().copied())
        .collect();
    let s = size as i64;
    Tensor::from_slice(&px)
        .view([samples.len() as i64, 3, s, s])
        .to_device(device)
}

/// The load job of record `i` (with its mask in the masked setting).
pub fn load_job(
    m: &Manifest,
    i: usize,
    masked: bool,
    augment_seed: Option<u64>,
) -> Result<LoadJob> {
    let mask = if masked {
        Some(m.mask_path(i).with_context(|| {
            format!(
                "{} line {}: the masked setting needs a mask",
                m.source.display(),
                i + 1
            )
        })?)
    } else {
        None
    };
    Ok(LoadJob {
        image: m.image_path(i),
        mask,
        has_camera: m.records[i].camera.is_some(),
        augment_seed,
    })
}

/// The test features of an RRT stage when they are not the cached frozen
/// maps: after finetuning, the maps through the finetuned backbone.
pub fn finetuned_test_cache(
    model: &RetrievalModel,
    stage: Stage,
    manifest: &Manifest,
    masked: bool,
) -> Result<Option<FeatureCache>> {
    match stage {
        Stage::Frozen => Ok(None),
        Stage::Finetune => backbone_cache(model, manifest, masked, "test features").map(Some),
    }
}

/// The eval-mode backbone of `model` as it is now: the fused inference path
/// where the backbone has one (Lite0; within 1e-6 of the plain forward and
/// 2.5× faster, README "Performance"), else the plain eval forward.
pub(crate) fn frozen_backbone(model: &RetrievalModel) -> impl Fn(&Tensor) -> Tensor + '_ {
    let fused = model.backbone.fused();
    move |x| eval_maps(model, fused.as_ref(), x)
}

/// `model`'s eval-mode backbone maps of `x`: through `fused` (the
/// backbone's fused inference path, [`epirank_model::backbone::Backbone::fused`])
/// where given, else the plain eval forward.
pub(crate) fn eval_maps(
    model: &RetrievalModel,
    fused: Option<&epirank_model::backbone::lite0::Lite0Fused>,
    x: &Tensor,
) -> Tensor {
    tch::no_grad(|| match fused {
        Some(f) => f.forward(x),
        None => model.features(x, false),
    })
}

/// Backbone maps `[N, C, s, s]` of every image of `manifest` under the
/// test-time transform through `model`'s backbone (the finetuned rows'
/// evaluation), as a [`FeatureCache`].
pub fn backbone_cache(
    model: &RetrievalModel,
    manifest: &Manifest,
    masked: bool,
    label: &str,
) -> Result<FeatureCache> {
    let size = model.config.image_size;
    let norm = normalization(model.config.backbone);
    let jobs = (0..manifest.len())
        .map(|i| load_job(manifest, i, masked, None))
        .collect::<Result<Vec<_>>>()?;
    let device = model.vs.device();
    let bar = indicatif::ProgressBar::new(manifest.len() as u64).with_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} images {per_sec}")
            .expect("template"),
    );
    bar.set_prefix(label.to_string());
    let mut maps = Vec::new();
    let forward = frozen_backbone(model);
    for batch in Loader::start(jobs, size, norm, 32, 2, OnError::Fail) {
        let batch = batch?;
        maps.push(forward(&batch_tensor(&batch.samples, size, device)));
        bar.inc(batch.samples.len() as u64);
    }
    bar.finish_and_clear();
    let maps = Tensor::cat(&maps, 0);
    let s = maps.size()[2] as usize;
    let cameras = manifest
        .records
        .iter()
        .map(|r| {
            r.camera
                .as_ref()
                .map(|cam| -> Result<Camera> {
                    let plan = test_plan(cam.width, cam.height, size);
                    Ok(plan.transform()?.apply_to_camera(cam)?)
                })
                .transpose()
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(FeatureCache {
        maps,
        labels: manifest.instance_labels(),
        cameras,
        s,
    })
}
