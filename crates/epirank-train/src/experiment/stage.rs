//! One training stage on its own (`epirank train global|rerank`): train in
//! a run folder (resumable), then evaluate it on the test split into
//! `metrics.json` — the same functions as the Table 1 rows.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Result};
use epirank_model::model::RetrievalModel;
use serde_json::{json, Value};
use tch::Device;

use super::{global_backbone_model, global_model, rrt_model, Globals, PresetName, SettingData, KS};
use crate::augment::backbone_fingerprint;
use crate::cache::{backbone_cache, finetuned_test_cache, FeatureCache};
use crate::evaluate::{attention_agreement, rescore, Score};
use crate::global::{global_descriptors, GlobalConfig};
use crate::output::write_json;
use crate::rerank::{EpiLoss, GlobalPrior, RerankConfig, Stage, FUSED};
use crate::run::RunDir;

/// Where and on what a stage trains.
#[derive(Debug, Clone)]
pub struct StageRun {
    /// Dataset folder from `epirank dataset co3d-retrieve`.
    pub data: PathBuf,
    /// Run folder; re-running on it resumes (or reports the finished run).
    pub out: PathBuf,
    /// Masked-background setting (Table 1).
    pub masked: bool,
    pub preset: PresetName,
    pub seed: u64,
    /// Frozen-feature caches (shared; names carry the manifest hash).
    pub cache_dir: PathBuf,
    /// Stop after this many new epochs, as an interruption would (tests).
    pub stop_after_epochs: Option<usize>,
    pub device: Device,
}

/// What a stage run ended with.
pub enum StageOutcome {
    /// Interrupted (`stop_after_epochs`); re-run to resume.
    Stopped,
    /// Finished and evaluated: the `metrics.json` written and its path.
    Done(Value, PathBuf),
}

/// A model path from a run folder or a checkpoint path.
pub fn model_of(p: &Path) -> PathBuf {
    if p.is_dir() {
        RunDir::model_path_of(p)
    } else {
        p.to_path_buf()
    }
}

/// The RRT configuration of `stage` / `epi` / `epe` from the preset's,
/// before any override (a run without an epipolar term has no two-stage
/// schedule).
pub fn rerank_config(
    preset: PresetName,
    stage: Stage,
    epi: EpiLoss,
    epe: bool,
) -> Result<RerankConfig> {
    if epe && epi != EpiLoss::None {
        bail!("--epe and --epi are separate Table 1 rows; choose one");
    }
    let p = preset.preset();
    let mut cfg = match stage {
        Stage::Frozen => p.rrt,
        Stage::Finetune => p.finetune,
    };
    cfg.epi = epi;
    cfg.epe = epe;
    if epi == EpiLoss::None {
        cfg.epi_from_epoch = 0;
        cfg.epi_lr = None;
    }
    Ok(cfg)
}

/// The Table 1 name of an RRT configuration.
pub fn method_name(cfg: &RerankConfig) -> &'static str {
    match (cfg.stage, cfg.epi, cfg.epe) {
        (Stage::Finetune, _, _) => "rrt-finetune",
        (_, _, true) => "rrt-epe-oracle",
        (_, EpiLoss::Epi, _) => "rrt-epi",
        (_, EpiLoss::MaxEpi, _) => "rrt-maxepi",
        _ if cfg.residual => "rrt-residual",
        _ => "rrt-frozen",
    }
}

/// Trains the global head with `cfg` at `image_size` px (224: 7×7 tokens,
/// 448: 14×14; an RRT trained on it follows its size) and evaluates it.
/// With `cfg.finetune_backbone` it finetunes the backbone with the head
/// from the trained global model `init` instead (at `init`'s size), and
/// evaluates through the finetuned backbone.
pub fn train_global(
    r: &StageRun,
    cfg: &GlobalConfig,
    image_size: u32,
    init: Option<&Path>,
) -> Result<StageOutcome> {
    if cfg.finetune_backbone {
        let Some(init) = init else {
            bail!("finetuning the backbone starts from a trained global head: give --init <a `train global` run folder>");
        };
        return train_global_backbone(r, cfg, &model_of(init));
    }
    if init.is_some() {
        bail!("--init is for --finetune-backbone (the head alone trains from scratch on the cached maps)");
    }
    let t0 = Instant::now();
    let preset = r.preset.preset();
    let sd = SettingData::load(
        &r.data,
        &r.cache_dir,
        r.masked,
        preset.val,
        image_size,
        r.device,
    )?;
    let (m, run) = global_model(&sd, &preset, cfg, r.seed, &r.out, r.stop_after_epochs)?;
    if !run.finished() {
        return Ok(StageOutcome::Stopped);
    }
    let mut v = global_test_row(&m, &sd.test, "global-trained", &sd, r.seed)?;
    v["wall_s"] = json!(t0.elapsed().as_secs_f64());
    finish(&r.out, v)
}

fn train_global_backbone(r: &StageRun, cfg: &GlobalConfig, init: &Path) -> Result<StageOutcome> {
    let t0 = Instant::now();
    let preset = r.preset.preset();
    if !init.is_file() {
        bail!(
            "{}: no such model; --init takes a `train global` run folder or its model.safetensors",
            init.display()
        );
    }
    let size = RetrievalModel::read_config(init)?.image_size;
    let sd = SettingData::load(&r.data, &r.cache_dir, r.masked, preset.val, size, r.device)?;
    let (m, run) =
        global_backbone_model(&sd, &preset, cfg, init, r.seed, &r.out, r.stop_after_epochs)?;
    if !run.finished() {
        return Ok(StageOutcome::Stopped);
    }
    let test = backbone_cache(&m, &sd.test_manifest, sd.masked, "test features")?;
    let mut v = global_test_row(&m, &test, "global-backbone", &sd, r.seed)?;
    v["backbone"] = json!(backbone_fingerprint(&m)?);
    v["wall_s"] = json!(t0.elapsed().as_secs_f64());
    finish(&r.out, v)
}

/// The test metrics of a trained global model's ranking of `test`'s cached
/// maps, labelled with the row's method, setting and seed.
fn global_test_row(
    m: &RetrievalModel,
    test: &FeatureCache,
    method: &str,
    sd: &SettingData,
    seed: u64,
) -> Result<Value> {
    let g = global_descriptors(m, test);
    let gv = Vec::<f32>::try_from(g.to_device(Device::Cpu).flatten(0, -1))?;
    let met = epirank_retrieval::evaluate_descriptors(&gv, 128, &test.labels, &KS)?;
    let mut v = met.to_json();
    v["method"] = json!(method);
    v["setting"] = json!(sd.setting);
    v["seed"] = json!(seed);
    Ok(v)
}

/// Trains an RRT stage with `cfg` from `init` (default: the global model)
/// and evaluates it reranking each test query's top `k` of the global
/// model (a `train global` run folder or its checkpoint).
pub fn train_rerank(
    r: &StageRun,
    cfg: &RerankConfig,
    global: &Path,
    init: Option<&Path>,
    k: Option<usize>,
) -> Result<StageOutcome> {
    let t0 = Instant::now();
    let preset = r.preset.preset();
    let gpath = model_of(global);
    let gm = RetrievalModel::load(&gpath, r.device)?;
    // A global model whose backbone was finetuned (lever d) gives the RRT
    // its frozen maps through that backbone.
    let sd = SettingData::for_global(
        &r.data,
        &r.cache_dir,
        r.masked,
        preset.val,
        &gm,
        &gpath,
        r.device,
    )?;
    let globals = Globals::of(&gm, &sd);
    let init = init.map(model_of).unwrap_or(gpath);
    let (m, run) = rrt_model(
        &sd,
        &preset,
        cfg,
        &init,
        &globals,
        r.seed,
        &r.out,
        "rerank",
        r.stop_after_epochs,
    )?;
    if !run.finished() {
        return Ok(StageOutcome::Stopped);
    }
    let finetuned = finetuned_test_cache(&m, cfg.stage, &sd.test_manifest, sd.masked)?;
    let test = finetuned.as_ref().unwrap_or(&sd.test);
    let k = k.unwrap_or(preset.k);
    let rescored = rescore(&m, test, &globals.test, k, None, cfg.epe, r.seed)?;
    // A residual RRT ranks by its global term plus its logit.
    let prior = GlobalPrior::of_training(cfg, &sd.train, &globals.train)?;
    let (gmet, rmet) = (
        rescored.global_metrics(&test.labels, &KS)?,
        rescored.metrics(&test.labels, &KS, prior.map_or(Score::Logit, |p| p.score()))?,
    );
    let agree = attention_agreement(&m, test, preset.agreement_pairs, cfg.epe, r.seed)?;
    let mut v = rmet.to_json();
    v["global"] = gmet.to_json();
    // The fused score with its weight chosen on validation (never on test),
    // from the epoch selected on the fused validation ranking where the run
    // kept one (`model-fused.safetensors`), else from the run's model.
    if sd.val_queries > 0 && cfg.stage == Stage::Frozen {
        let alt = run.alt_best(FUSED)?;
        let best_epoch = run.best()?.map(|b| b.epoch);
        // The fused selection's own model only where it is another epoch
        // than the run's model: the same epoch has the same weights, and
        // its test rescoring is `rescored`.
        let fm = match &alt {
            Some(b) if Some(b.epoch) != best_epoch => Some(RetrievalModel::load(
                &run.alt_model_path(FUSED),
                sd.train.maps.device(),
            )?),
            _ => None,
        };
        let fm_ref = fm.as_ref().unwrap_or(&m);
        let val = rescore(
            fm_ref,
            &sd.val,
            &globals.val,
            preset.k,
            Some(sd.val_queries),
            cfg.epe,
            r.seed,
        )?;
        let (w, _) = val.best_fusion(&sd.val.labels, &KS)?;
        let on_test = match &fm {
            Some(fm) => rescore(fm, test, &globals.test, k, None, cfg.epe, r.seed)?,
            None => rescored,
        };
        let mut f = on_test
            .metrics(&test.labels, &KS, Score::Fused { w })?
            .to_json();
        f["w"] = json!(w);
        f["selected_epoch"] = json!(alt.map_or(best_epoch, |b| Some(b.epoch)));
        v["fused"] = f;
    }
    if let Some(p) = prior {
        v["residual_prior"] = p.to_json();
    }
    v["method"] = json!(method_name(cfg));
    v["setting"] = json!(sd.setting);
    v["seed"] = json!(r.seed);
    v["reranked"] = json!(k);
    v["selected_epoch"] = json!(run.best()?.map(|b| b.epoch));
    v["epipolar_agreement"] = json!(agree.map(|a| 100.0 * a.0));
    v["chance_agreement"] = json!(agree.map(|a| 100.0 * a.1));
    v["wall_s"] = json!(t0.elapsed().as_secs_f64());
    finish(&r.out, v)
}

fn finish(out: &Path, v: Value) -> Result<StageOutcome> {
    let p = out.join("metrics.json");
    write_json(&p, &v)?;
    Ok(StageOutcome::Done(v, p))
}
