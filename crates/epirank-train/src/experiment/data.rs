//! The data of one Table 1 setting: a CO3D-Retrieve folder's train and
//! test manifests with their frozen-backbone caches (extracted once, shared
//! between runs; names carry the manifest hash).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Result};
use epirank_data::manifest::Manifest;
use serde_json::{json, Value};
use tch::Device;

use crate::cache::FeatureCache;
use crate::extract::{extract, ExtractConfig};

/// A dataset folder (train.jsonl, test.jsonl) in one setting, with the
/// frozen-backbone caches of both splits.
pub struct SettingData {
    pub setting: &'static str,
    pub masked: bool,
    pub train_manifest: Manifest,
    pub test_manifest: Manifest,
    pub train: FeatureCache,
    pub test: FeatureCache,
    pub test_store: PathBuf,
    /// Seconds spent extracting caches in this invocation.
    pub extract_s: f64,
}

fn cache_path(cache_dir: &Path, split: &str, m: &Manifest, masked: bool) -> PathBuf {
    cache_dir.join(format!(
        "{split}-{}{}.safetensors",
        &m.hash[..12],
        if masked { "-masked" } else { "" }
    ))
}

impl SettingData {
    /// Reads `data/{train,test}.jsonl` and extracts (or reuses) their
    /// pretrained Lite0 caches in `cache_dir`.
    pub fn load(data: &Path, cache_dir: &Path, masked: bool, device: Device) -> Result<Self> {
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
            let out = cache_path(cache_dir, split, m, masked);
            extract(&ExtractConfig {
                masked,
                local: true,
                ..ExtractConfig::new(path.clone(), out.clone(), device)
            })?;
            stores.push(out);
        }
        let extract_s = t0.elapsed().as_secs_f64();
        let train = FeatureCache::load(&train_manifest, &stores[0], device)?;
        let test = FeatureCache::load(&test_manifest, &stores[1], device)?;
        Ok(Self {
            setting: if masked { "masked" } else { "full" },
            masked,
            train_manifest,
            test_manifest,
            train,
            test,
            test_store: stores[1].clone(),
            extract_s,
        })
    }

    pub(crate) fn device(&self) -> Device {
        self.train.maps.device()
    }

    /// What a run's config records about the data.
    pub(crate) fn describe(&self) -> Value {
        json!({
            "setting": self.setting,
            "train_manifest": self.train_manifest.source,
            "train_hash": self.train_manifest.hash,
            "test_hash": self.test_manifest.hash,
        })
    }
}
