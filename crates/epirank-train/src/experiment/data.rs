//! The data of one Table 1 setting: a CO3D-Retrieve folder's train and
//! test manifests with their frozen-backbone caches (extracted once, shared
//! between runs; names carry the manifest hash).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use epirank_data::manifest::Manifest;
use serde_json::{json, Value};
use tch::Device;

use crate::cache::FeatureCache;
use crate::extract::{extract, ExtractConfig};
use crate::split::{carve, sub_manifest, Families, ValGallery, ValSplit, ValUnit};
use epirank_model::model::DEFAULT_IMAGE_SIZE;

/// A dataset folder (train.jsonl, test.jsonl) in one setting, with the
/// frozen-backbone caches of its parts: the training split less the
/// validation instances carved from it ([`crate::split`]), validation, and
/// test.
pub struct SettingData {
    /// The dataset folder.
    pub data: PathBuf,
    pub setting: &'static str,
    pub masked: bool,
    /// Network input size of the caches and models (px).
    pub image_size: u32,
    /// The training records that train (validation instances removed).
    pub train_manifest: Manifest,
    /// The validation gallery's records: the validation images (instances
    /// of the training split; the queries, first), then — with
    /// [`ValGallery::WithFit`], the default — the training images
    /// (distractors of the same categories).
    pub val_manifest: Manifest,
    pub test_manifest: Manifest,
    pub train: FeatureCache,
    /// The validation gallery (as `val_manifest`).
    pub val: FeatureCache,
    /// The first `val_queries` images of `val` query.
    pub val_queries: usize,
    pub test: FeatureCache,
    /// How validation was carved.
    pub val_split: ValSplit,
    pub test_store: PathBuf,
    /// Seconds spent extracting caches in this invocation.
    pub extract_s: f64,
    /// Where the caches live (augmentation caches go beside them).
    pub cache_dir: PathBuf,
    /// The fingerprint of the backbone the caches come through when it is
    /// not the ImageNet Lite0 ([`SettingData::load_through`]).
    pub backbone: Option<String>,
}

/// A trained checkpoint whose backbone (finetuned, e.g. by `train global
/// --finetune-backbone`) makes a setting's frozen maps in place of the
/// ImageNet Lite0's.
#[derive(Debug, Clone)]
pub struct FrozenBackbone {
    pub checkpoint: PathBuf,
    /// [`crate::augment::backbone_fingerprint`] of its backbone.
    pub fingerprint: String,
}

impl FrozenBackbone {
    /// The backbone of the global model `model`, loaded from `checkpoint`,
    /// when it was finetuned (lever d): an RRT on that model takes its
    /// frozen maps through it. `None` for the ImageNet Lite0.
    pub fn of(
        model: &epirank_model::model::RetrievalModel,
        checkpoint: &Path,
    ) -> Result<Option<Self>> {
        let fingerprint = crate::augment::backbone_fingerprint(model)?;
        Ok(
            (fingerprint != crate::augment::lite0_fingerprint()?).then(|| Self {
                checkpoint: checkpoint.to_path_buf(),
                fingerprint,
            }),
        )
    }
}

/// The cache of a split: named by the manifest's hash, the setting,
/// (other than the default 224 px) the input size, and (other than the
/// ImageNet Lite0) the backbone's fingerprint.
fn cache_path(
    cache_dir: &Path,
    split: &str,
    m: &Manifest,
    masked: bool,
    size: u32,
    backbone: Option<&FrozenBackbone>,
) -> PathBuf {
    cache_dir.join(format!(
        "{split}-{}{}{}{}.safetensors",
        &m.hash[..12],
        if masked { "-masked" } else { "" },
        backbone.map_or(String::new(), |b| format!("-bb{}", b.fingerprint)),
        if size == DEFAULT_IMAGE_SIZE {
            String::new()
        } else {
            format!("-{size}px")
        }
    ))
}

impl SettingData {
    /// Reads `data/{train,test}.jsonl`, extracts (or reuses) their
    /// pretrained Lite0 caches at `image_size` px (224: 7×7 tokens, 448:
    /// 14×14, the appendix's high-resolution variant) in `cache_dir`, and
    /// carves validation from the training split.
    pub fn load(
        data: &Path,
        cache_dir: &Path,
        masked: bool,
        val_split: ValSplit,
        image_size: u32,
        device: Device,
    ) -> Result<Self> {
        Self::load_through(data, cache_dir, masked, val_split, image_size, device, None)
    }

    /// [`SettingData::load`] with the frozen maps through `backbone`'s
    /// backbone when given (lever d: an RRT on a finetuned global model).
    pub fn load_through(
        data: &Path,
        cache_dir: &Path,
        masked: bool,
        val_split: ValSplit,
        image_size: u32,
        device: Device,
        backbone: Option<&FrozenBackbone>,
    ) -> Result<Self> {
        let (trp, tep) = (data.join("train.jsonl"), data.join("test.jsonl"));
        for p in [&trp, &tep] {
            if !p.is_file() {
                bail!(
                    "{} not found: --data must be a folder made by `epirank dataset co3d-retrieve` (train.jsonl, test.jsonl)",
                    p.display()
                );
            }
        }
        let train_manifest = Manifest::read(&trp, None)?;
        let test_manifest = Manifest::read(&tep, None)?;
        let t0 = Instant::now();
        let mut stores = Vec::new();
        for (m, path, split) in [
            (&train_manifest, &trp, "train"),
            (&test_manifest, &tep, "test"),
        ] {
            let out = cache_path(cache_dir, split, m, masked, image_size, backbone);
            extract(&ExtractConfig {
                masked,
                local: true,
                size: image_size,
                model: backbone.map_or("pretrained".into(), |b| {
                    format!("backbone:{}", b.checkpoint.display())
                }),
                ..ExtractConfig::new(path.clone(), out.clone(), device)
            })?;
            stores.push(out);
        }
        let extract_s = t0.elapsed().as_secs_f64();
        let full = FeatureCache::load(&train_manifest, &stores[0], device)?;
        let test = FeatureCache::load(&test_manifest, &stores[1], device)?;
        let families = Families::for_unit(val_split.unit, &train_manifest.root)
            .with_context(|| format!("carving validation from {}", trp.display()))?;
        let (fit_ix, val_ix) = carve(&train_manifest, val_split, &families);
        let gallery = val_split.gallery.records(&fit_ix, &val_ix);
        // The parts' names go into the manifests' hashes, which key caches
        // and run configs: another carve must not read as the same split.
        let unit = match val_split.unit {
            ValUnit::Instance => "",
            ValUnit::Family => "-family",
        };
        let part = match val_split.gallery {
            ValGallery::WithFit => "val",
            ValGallery::ValOnly => "val-only",
        };
        let val_manifest = sub_manifest(&train_manifest, &gallery, &format!("{part}{unit}"));
        let train_manifest = if val_ix.is_empty() {
            train_manifest
        } else {
            sub_manifest(&train_manifest, &fit_ix, &format!("fit{unit}"))
        };
        let train = full.subset(&fit_ix);
        let val = full.subset(&gallery);
        let val_queries = val_ix.len();
        Ok(Self {
            data: data.to_path_buf(),
            setting: if masked { "masked" } else { "full" },
            masked,
            image_size,
            train_manifest,
            val_manifest,
            test_manifest,
            train,
            val,
            val_queries,
            test,
            val_split,
            test_store: stores[1].clone(),
            extract_s,
            cache_dir: cache_dir.to_path_buf(),
            backbone: backbone.map(|b| b.fingerprint.clone()),
        })
    }

    /// [`SettingData::load_through`] at the global model `gm`'s input size,
    /// with the frozen maps through its backbone when it was finetuned
    /// (lever d; `gm` loaded from `checkpoint`), the ImageNet Lite0's
    /// otherwise: the data an RRT on that global model trains on.
    pub fn for_global(
        data: &Path,
        cache_dir: &Path,
        masked: bool,
        val_split: ValSplit,
        gm: &epirank_model::model::RetrievalModel,
        checkpoint: &Path,
        device: Device,
    ) -> Result<Self> {
        let through = FrozenBackbone::of(gm, checkpoint)?;
        let size = gm.config.image_size;
        Self::load_through(
            data,
            cache_dir,
            masked,
            val_split,
            size,
            device,
            through.as_ref(),
        )
    }

    /// The same setting with its frozen maps through `backbone`.
    pub fn through(&self, backbone: &FrozenBackbone) -> Result<SettingData> {
        Self::load_through(
            &self.data,
            &self.cache_dir,
            self.masked,
            self.val_split,
            self.image_size,
            self.device(),
            Some(backbone),
        )
    }

    pub(crate) fn device(&self) -> Device {
        self.train.maps.device()
    }

    /// What a run's config records about the data.
    pub(crate) fn describe(&self) -> Value {
        let mut v = json!({
            "setting": self.setting,
            "train_manifest": self.train_manifest.source,
            "train_hash": self.train_manifest.hash,
            "val": {
                "fraction": self.val_split.fraction,
                "seed": self.val_split.seed,
                "images": self.val_queries,
            },
            "test_hash": self.test_manifest.hash,
        });
        // Recorded only where it is not the default, so that run folders
        // made before the option existed still resume.
        if self.image_size != DEFAULT_IMAGE_SIZE {
            v["image_size"] = json!(self.image_size);
        }
        if let Some(fp) = &self.backbone {
            v["backbone"] = json!(fp);
        }
        if !self.val_split.gallery.is_default() {
            v["val"]["gallery"] = json!(self.val_split.gallery.name());
        }
        if !self.val_split.unit.is_default() {
            v["val"]["unit"] = json!(self.val_split.unit.name());
        }
        v
    }
}
