//! Rerankers the repository ships (issue #10: the demo may load an RRT
//! trained beyond its own budget, beside what it trains live).
//!
//! A shipped reranker is the part of a frozen-backbone model that trains —
//! the global head `remap.*`, the local head `remap_local.*` and the RRT
//! `matcher.*` — as a safetensors file without the backbone (which is the
//! pretrained EfficientNet-Lite0 that `scripts/setup.sh` installs), plus a
//! JSON sidecar `<file>.json` holding the model config, the fusion weight
//! chosen on the training run's validation split, the backbone fingerprint
//! it was trained on, and its provenance: the commands, seed and data that
//! made it, and the validation metrics of its selected epoch.
//!
//! `epirank model export-reranker --run RUN --out FILE` writes one from a
//! finished `train rerank` run; [`load_reranker`] reads it back, refusing a
//! backbone other than the one it was trained on.

use std::path::Path;

use anyhow::{bail, Context, Result};
use epirank_model::model::{ModelConfig, RetrievalModel};
use epirank_model::weights::{load_strict, LoadOptions};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tch::Device;

use crate::augment::backbone_fingerprint;
use crate::extract::lite0_weights;
use crate::rerank::FUSED;
use crate::run::RunDir;

/// Prefixes of the variables a shipped reranker holds.
pub const SHIPPED_PREFIXES: [&str; 3] = ["remap.", "remap_local.", "matcher."];

/// The sidecar of a shipped reranker.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ShippedInfo {
    pub format: String,
    pub config: ModelConfig,
    /// `w` of the fused score `cos / τ + w · logit`, chosen on validation.
    pub fusion_w: f64,
    /// [`backbone_fingerprint`] of the backbone it was trained on.
    pub backbone: String,
    /// How it was made: commands, seed, data, selected epoch, val metrics.
    pub provenance: Value,
}

const FORMAT: &str = "epirank-shipped-reranker/1";

/// Writes the reranker of the finished RRT run `run` — its epoch selected
/// on the fused validation ranking — to `out` (+ sidecar); `provenance` is
/// stored as given, with that epoch and its validation record added.
pub fn export_reranker(run: &Path, out: &Path, mut provenance: Value) -> Result<ShippedInfo> {
    let rd = RunDir::open_existing(run)?;
    if !rd.finished() {
        bail!(
            "{}: the run has not finished; finish it first (re-run its command)",
            run.display()
        );
    }
    // The epoch selected on the fused validation ranking: the run's own
    // selection, or its alternative one.
    let config = rd.config()?;
    let (path, best) = if config["config"]["select"] == FUSED {
        (rd.model_path(), rd.best()?)
    } else {
        (rd.alt_model_path(FUSED), rd.alt_best(FUSED)?)
    };
    let best = best.with_context(|| format!("{}: no epoch selected on the fused validation ranking (the run did not validate, or an older epirank made it)", run.display()))?;
    let model = RetrievalModel::load(&path, Device::Cpu)?;
    let log = rd.log()?;
    let rec = log
        .iter()
        .find(|r| r["epoch"].as_u64() == Some(best.epoch as u64))
        .with_context(|| {
            format!(
                "{}: no log line for the selected epoch {}",
                run.display(),
                best.epoch
            )
        })?;
    let fusion_w = rec["val_fused_w"].as_f64().with_context(|| {
        format!(
            "{}: the selected epoch logged no fused weight",
            run.display()
        )
    })?;
    provenance["selected_epoch"] = best.epoch.into();
    provenance["validation"] = rec.clone();
    let info = ShippedInfo {
        format: FORMAT.into(),
        config: model.config,
        fusion_w,
        backbone: backbone_fingerprint(&model)?,
        provenance,
    };
    let named: Vec<(String, tch::Tensor)> = {
        let mut v: Vec<_> = model
            .vs
            .variables()
            .into_iter()
            .filter(|(k, _)| SHIPPED_PREFIXES.iter().any(|p| k.starts_with(p)))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    epirank_model::weights::write_named_atomic(&named, out)?;
    let side = epirank_model::model::sidecar_path(out);
    crate::output::write_json(&side, &serde_json::to_value(&info)?)?;
    Ok(info)
}

/// Reads and checks the sidecar of the shipped reranker at `path`: it must
/// parse as a [`ShippedInfo`] of this epirank's format.
pub fn read_info(path: &Path) -> Result<ShippedInfo> {
    let side = epirank_model::model::sidecar_path(path);
    let v = epirank_model::model::read_sidecar(path)?;
    let info: ShippedInfo = serde_json::from_value(v)
        .with_context(|| format!("{}: not a shipped reranker's sidecar", side.display()))?;
    if info.format != FORMAT {
        bail!(
            "{}: format {:?}, expected {FORMAT:?}",
            side.display(),
            info.format
        );
    }
    Ok(info)
}

/// Whether `path` is a shipped reranker (its sidecar names the format)
/// rather than a full checkpoint.
pub fn is_shipped(path: &Path) -> bool {
    epirank_model::model::read_sidecar(path).is_ok_and(|v| v["format"] == FORMAT)
}

/// Loads a shipped reranker onto the pretrained Lite0 backbone.
pub fn load_reranker(path: &Path, device: Device) -> Result<(RetrievalModel, ShippedInfo)> {
    let info = read_info(path)?;
    let mut m = RetrievalModel::new(info.config, device);
    m.load_backbone(&lite0_weights()?)?;
    let fp = backbone_fingerprint(&m)?;
    if fp != info.backbone {
        bail!(
            "{}: trained on the backbone with fingerprint {}, but the installed Lite0 weights give {fp}; re-run scripts/setup.sh",
            path.display(),
            info.backbone
        );
    }
    let opts = LoadOptions {
        allow_missing_prefixes: vec!["backbone.".into()],
        ..Default::default()
    };
    load_strict(&mut m.vs, path, "", &opts)
        .with_context(|| format!("loading the shipped reranker {}", path.display()))?;
    Ok((m, info))
}

/// Refuses the shipped reranker at `path` for `sd` unless it was trained on
/// a dataset folder whose test split is exactly `sd`'s (its training
/// instances are then disjoint from these test instances by construction),
/// in the full setting. Reads the sidecar only.
pub fn check_test_split(sd: &crate::experiment::SettingData, path: &Path) -> Result<ShippedInfo> {
    let info = read_info(path)?;
    let trained_test = info.provenance["run_config"]["data"]["test_hash"].as_str();
    if trained_test != Some(sd.test_manifest.hash.as_str()) {
        bail!(
            "{}: trained on data whose test split (hash {}) is not this test split ({}); its training instances may overlap these test instances, so it is not evaluated here",
            path.display(),
            trained_test.map_or("unknown", |h| &h[..12.min(h.len())]),
            &sd.test_manifest.hash[..12]
        );
    }
    if sd.masked || info.provenance["run_config"]["data"]["setting"] != "full" {
        bail!(
            "{}: shipped rerankers are trained and evaluated in the full setting",
            path.display()
        );
    }
    Ok(info)
}

/// The rows of a shipped reranker on a setting's test split, in the
/// `summary.json` schema: its own global ranking (`global-shipped`), the
/// RRT reranking its top `k` alone (`rrt-shipped`) and fused with the
/// global similarity at its validated weight (`rrt-fused-shipped`).
///
/// Refused unless the reranker was trained on a dataset folder whose test
/// split is exactly this one: its training instances are then disjoint
/// from these test instances by construction.
pub fn shipped_rows(
    sd: &crate::experiment::SettingData,
    path: &Path,
    k: usize,
    agreement_pairs: usize,
    seed: u64,
) -> Result<Vec<Value>> {
    use crate::evaluate::{attention_agreement, rescore, Score};
    use crate::experiment::KS;
    use serde_json::json;
    let t0 = std::time::Instant::now();
    check_test_split(sd, path)?;
    let (m, info) = load_reranker(path, sd.device())?;
    let g = crate::global::global_descriptors(&m, &sd.test);
    let r = rescore(&m, &sd.test, &g, k, None, false, seed)?;
    let agree = attention_agreement(&m, &sd.test, agreement_pairs, false, seed)?;
    let wall = t0.elapsed().as_secs_f64();
    let w = info.fusion_w;
    let rows = [
        (
            "global-shipped",
            "Shipped global head (global)",
            r.global_metrics(&sd.test.labels, &KS)?,
            None,
        ),
        (
            "rrt-shipped",
            "Shipped RRT (frozen)",
            r.metrics(&sd.test.labels, &KS, Score::Logit)?,
            agree,
        ),
        (
            "rrt-fused-shipped",
            "Shipped RRT fused with global, w on val",
            r.metrics(&sd.test.labels, &KS, Score::Fused { w })?,
            agree,
        ),
    ];
    Ok(rows
        .into_iter()
        .map(|(name, label, met, agree)| {
            let mut v = met.to_json();
            v["method"] = json!(name);
            v["label"] = json!(label);
            v["setting"] = json!(sd.setting);
            v["seed"] = json!(seed);
            v["epipolar_agreement"] = json!(agree.map(|a| 100.0 * a.0));
            v["chance_agreement"] = json!(agree.map(|a| 100.0 * a.1));
            v["wall_s"] = json!(wall / 3.0);
            v["shipped"] = json!(path);
            v["fusion_w"] = json!((name == "rrt-fused-shipped").then_some(w));
            v
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_sidecar(dir: &Path, format: &str) -> std::path::PathBuf {
        let path = dir.join("r.safetensors");
        let info = ShippedInfo {
            format: format.into(),
            config: ModelConfig::default(),
            fusion_w: 0.5,
            backbone: "0123456789abcdef".into(),
            provenance: serde_json::json!({}),
        };
        let side = epirank_model::model::sidecar_path(&path);
        std::fs::write(&side, serde_json::to_string(&info).unwrap()).unwrap();
        path
    }

    #[test]
    fn sidecar_of_another_format_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let ok = write_sidecar(dir.path(), FORMAT);
        assert_eq!(read_info(&ok).unwrap().fusion_w, 0.5);
        let sub = dir.path().join("old");
        std::fs::create_dir(&sub).unwrap();
        let old = write_sidecar(&sub, "epirank-shipped-reranker/0");
        let e = format!("{:#}", read_info(&old).unwrap_err());
        assert!(e.contains("format") && e.contains("old"), "{e}");
        let e = format!(
            "{:#}",
            read_info(&dir.path().join("none.safetensors")).unwrap_err()
        );
        assert!(e.contains("none.safetensors.json"), "{e}");
    }
}
