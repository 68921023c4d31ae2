//! The retrieval model of the paper (Sec. 3.1): a CNN backbone, the global
//! head `remap` (avg-pool → Linear → 128 → L2-normalise), the local head
//! `remap_local` (1×1 conv → 128 channels, the RRT's tokens) and the RRT
//! `matcher`, with the official RRT parameter names (`backbone.*`,
//! `remap.*`, `remap_local.*`, `matcher.*`).
//!
//! Checkpoints are a safetensors file plus a JSON sidecar `<ckpt>.json`
//! holding [`ModelConfig`] and whatever the trainer adds (DESIGN.md,
//! "Checkpoints"); loading is strict.
//!
//! Run it: `epirank extract --manifest M.jsonl --model pretrained --out store.safetensors`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::backbone::{Backbone, BackboneKind, Lite0Tap};
use crate::rrt::{Rrt, RrtConfig};
use crate::weights::{load_strict, save_atomic, LoadOptions, WeightsError};

/// Width of the global descriptor and of the local tokens (paper: m = 128).
pub const EMBED_DIM: i64 = 128;

/// The network input side of the paper's main tables (7×7 tokens).
pub const DEFAULT_IMAGE_SIZE: u32 = 224;

/// Everything needed to rebuild a model; stored in checkpoint sidecars.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub backbone: BackboneKind,
    /// Network input side, pixels (224 → s = 7, 448 → s = 14; Appendix F).
    pub image_size: u32,
    pub rrt: RrtConfig,
}

impl Default for ModelConfig {
    /// EfficientNet-Lite0 (its 320-channel last block) at 224 px with the paper's RRT.
    fn default() -> Self {
        Self {
            backbone: BackboneKind::Lite0 {
                tap: Lite0Tap::Blocks,
            },
            image_size: DEFAULT_IMAGE_SIZE,
            rrt: RrtConfig::paper(),
        }
    }
}

impl ModelConfig {
    /// Side `s` of the local feature grid.
    pub fn grid(&self) -> i64 {
        (self.image_size as i64 + crate::backbone::BACKBONE_STRIDE - 1)
            / crate::backbone::BACKBONE_STRIDE
    }
}

/// Global and local outputs for a batch of images.
#[derive(Debug)]
pub struct Embedding {
    /// `[B, D]`, L2-normalised.
    pub global: Tensor,
    /// `[B, C, s, s]` local tokens.
    pub local: Tensor,
}

/// L2-normalises rows: `[B, D]` → `[B, D]`.
pub fn l2_normalize(x: &Tensor) -> Tensor {
    x / x
        .norm_scalaropt_dim(2.0, [1i64].as_slice(), true)
        .clamp_min(1e-12)
}

/// The frozen ImageNet baseline of Table 1 ("pretrained"): the backbone map
/// itself as local tokens, its average-pooled, L2-normalised map as the
/// global descriptor. `fmap`: `[B, C, s, s]`.
pub fn pretrained_embedding(fmap: &Tensor) -> Embedding {
    let pooled = fmap.mean_dim([2i64, 3].as_slice(), false, Kind::Float);
    Embedding {
        global: l2_normalize(&pooled),
        local: fmap.shallow_clone(),
    }
}

/// Errors of model construction and checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("{}: {reason}", path.display())]
    Sidecar { path: PathBuf, reason: String },
}

/// Path of a checkpoint's sidecar: `<ckpt>.json`.
pub fn sidecar_path(ckpt: &Path) -> PathBuf {
    let mut s = ckpt.as_os_str().to_owned();
    s.push(".json");
    PathBuf::from(s)
}

/// Reads the sidecar of the checkpoint (or shipped reranker) at `ckpt` as
/// JSON; the callers check their own fields.
pub fn read_sidecar(ckpt: &Path) -> Result<serde_json::Value, ModelError> {
    let side = sidecar_path(ckpt);
    let bad = |reason: String| ModelError::Sidecar {
        path: side.clone(),
        reason,
    };
    let text = std::fs::read_to_string(&side).map_err(|e| {
        bad(format!(
            "{e} (every checkpoint and shipped reranker has its .json sidecar beside it; copy both files)"
        ))
    })?;
    serde_json::from_str(&text).map_err(|e| bad(format!("malformed JSON: {e}")))
}

/// Backbone + heads + RRT (module docs).
#[derive(Debug)]
pub struct RetrievalModel {
    pub vs: nn::VarStore,
    pub backbone: Backbone,
    pub remap: nn::Linear,
    pub remap_local: nn::Conv2D,
    pub matcher: Rrt,
    pub config: ModelConfig,
}

impl RetrievalModel {
    /// A randomly initialised model on `device`.
    pub fn new(config: ModelConfig, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let backbone = Backbone::new(&root / "backbone", config.backbone);
        let c = config.backbone.out_channels();
        let remap = nn::linear(&root / "remap", c, EMBED_DIM, Default::default());
        let remap_local = nn::conv2d(&root / "remap_local", c, EMBED_DIM, 1, Default::default());
        let matcher = Rrt::new(&root / "matcher", config.rrt);
        Self {
            vs,
            backbone,
            remap,
            remap_local,
            matcher,
            config,
        }
    }

    /// Loads backbone-only weights (e.g. the pretrained Lite0 file, whose
    /// names carry no prefix) into `backbone.*`; the heads and the RRT keep
    /// their initialisation.
    pub fn load_backbone(&mut self, path: &Path) -> Result<(), WeightsError> {
        let opts = LoadOptions {
            allow_missing_prefixes: vec!["remap".into(), "matcher.".into()],
            ..Default::default()
        };
        load_strict(&mut self.vs, path, "backbone.", &opts)
    }

    /// Backbone map: normalised images `[B, 3, H, W]` → `[B, C, s, s]`.
    pub fn features(&self, x: &Tensor, train: bool) -> Tensor {
        self.backbone.features(x, train)
    }

    /// Heads on a backbone map `[B, C, s, s]` → global `[B, 128]`
    /// (L2-normalised), local `[B, 128, s, s]`.
    pub fn heads(&self, fmap: &Tensor) -> Embedding {
        let pooled = fmap.mean_dim([2i64, 3].as_slice(), false, Kind::Float);
        Embedding {
            global: l2_normalize(&self.remap.forward(&pooled)),
            local: self.remap_local.forward(fmap),
        }
    }

    /// Images → embeddings through backbone and heads.
    pub fn embed(&self, x: &Tensor, train: bool) -> Embedding {
        self.heads(&self.features(x, train))
    }

    /// Saves weights and a sidecar (config + `extra`), both atomically.
    pub fn save(&self, path: &Path, extra: serde_json::Value) -> Result<(), ModelError> {
        save_atomic(&self.vs, path)?;
        let side = sidecar_path(path);
        let doc = serde_json::json!({ "config": self.config, "extra": extra });
        let text = serde_json::to_string_pretty(&doc).expect("json") + "\n";
        epirank_fs::write_atomic(&side, text.as_bytes()).map_err(|e| ModelError::Sidecar {
            path: side.clone(),
            reason: e.source.to_string(),
        })?;
        Ok(())
    }

    /// Reads the config of a checkpoint from its sidecar.
    pub fn read_config(path: &Path) -> Result<ModelConfig, ModelError> {
        let v = read_sidecar(path)?;
        serde_json::from_value(v["config"].clone()).map_err(|e| ModelError::Sidecar {
            path: sidecar_path(path),
            reason: format!("field \"config\": {e}"),
        })
    }

    /// Loads a checkpoint (weights + sidecar), strictly.
    pub fn load(path: &Path, device: Device) -> Result<Self, ModelError> {
        let config = Self::read_config(path)?;
        let mut m = Self::new(config, device);
        load_strict(&mut m.vs, path, "", &LoadOptions::default())?;
        Ok(m)
    }
}
