//! One Table 1 row of one seed: train it (in a resumable run folder, or
//! read the finished one back) and evaluate it into `metrics.json`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use epirank_model::model::{ModelConfig, RetrievalModel};
use epirank_retrieval::{descriptor_ranks, Metrics};
use serde::Serialize;
use serde_json::{json, Value};
use tch::{Device, Tensor};

use super::{FrozenBackbone, Preset, SettingData, KS};
use crate::augment::{aug_cache, backbone_fingerprint, AUG_SEED};
use crate::cache::{finetuned_test_cache, normalization};
use crate::evaluate::{attention_agreement, rescore, Epe, Score};
use crate::extract::{lite0_weights, sha256_file};
use crate::global::{global_descriptors, GlobalConfig, GlobalImageTask, GlobalTask, ImageSplit};
use crate::output::{emit, write_json};
use crate::rerank::{
    check_config, trainable, EpiLoss, GlobalPrior, ImageSource, PseudoSource, RerankConfig,
    RerankTask, RerankVal, Selection, Stage, FUSED,
};
use crate::run::{fit, FitSpec, RunDir};
use crate::split::MIN_INSTANCES_FOR_VAL;
use crate::test_geometry::TestGeometry;
use epirank_geometry::estimate::EstimatorConfig;

/// The rows of Table 1, in the paper's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    GlobalPretrained,
    GlobalTrained,
    RrtFrozen,
    RrtFinetune,
    RrtEpeOracle,
    /// The paper's EPE row: `rrt-epe-oracle`'s training (the same run),
    /// tested with `F` estimated from each query–candidate image pair
    /// (SIFT + MAGSAC++; a random `F` where unreliable) instead of the truth.
    RrtEpe,
    RrtEpi,
    RrtMaxepi,
    /// Beyond the paper: `rrt-frozen`'s training (the same run), its logit
    /// fused with the global similarity (`cos / τ + w · logit`), the epoch
    /// and `w` chosen on the fused validation ranking.
    RrtFused,
    /// `rrt-epi`'s runs (the same trajectories), fused like `rrt-fused`:
    /// epoch, λ and `w` chosen on the fused validation ranking.
    RrtFusedEpi,
    /// Beyond the paper (issue #10, lever e's other form): an RRT trained as
    /// a residual on a fixed global term ([`crate::rerank::GlobalPrior`]),
    /// ranked by that term plus its logit; its epoch chosen on that ranking
    /// on validation.
    RrtResidual,
}

impl Method {
    pub const ALL: [Method; 11] = [
        Method::GlobalPretrained,
        Method::GlobalTrained,
        Method::RrtFrozen,
        Method::RrtFinetune,
        Method::RrtEpeOracle,
        Method::RrtEpe,
        Method::RrtEpi,
        Method::RrtMaxepi,
        Method::RrtFused,
        Method::RrtFusedEpi,
        Method::RrtResidual,
    ];

    /// The order `experiment table1` runs the rows in, each over all seeds
    /// before the next: the cheap rows first, so that a run stopped part way
    /// leaves whole rows (every seed) rather than whole seeds. Each row trains
    /// what it builds on (the global head, `rrt-frozen`) when it is missing.
    pub const RUN_ORDER: [Method; 11] = [
        Method::GlobalPretrained,
        Method::GlobalTrained,
        Method::RrtFrozen,
        Method::RrtFused,
        Method::RrtResidual,
        Method::RrtFinetune,
        Method::RrtEpeOracle,
        Method::RrtEpe,
        Method::RrtEpi,
        Method::RrtFusedEpi,
        Method::RrtMaxepi,
    ];

    /// Rows `experiment table1` runs only when `--methods` names them:
    /// `rrt-residual` measured no gain over `rrt-fused` (README, "The
    /// residual form of lever e") and costs a third RRT run per group.
    pub const OPT_IN: [Method; 1] = [Method::RrtResidual];

    /// The rows `experiment table1` runs without `--methods`, in
    /// [`Self::RUN_ORDER`].
    pub fn defaults() -> Vec<Method> {
        Self::RUN_ORDER
            .into_iter()
            .filter(|m| !Self::OPT_IN.contains(m))
            .collect()
    }

    pub fn name(self) -> &'static str {
        match self {
            Method::GlobalPretrained => "global-pretrained",
            Method::GlobalTrained => "global-trained",
            Method::RrtFrozen => "rrt-frozen",
            Method::RrtFinetune => "rrt-finetune",
            Method::RrtEpeOracle => "rrt-epe-oracle",
            Method::RrtEpe => "rrt-epe",
            Method::RrtEpi => "rrt-epi",
            Method::RrtMaxepi => "rrt-maxepi",
            Method::RrtFused => "rrt-fused",
            Method::RrtFusedEpi => "rrt-fused-epi",
            Method::RrtResidual => "rrt-residual",
        }
    }

    /// The label of the paper's Table 1 row.
    pub fn label(self) -> &'static str {
        match self {
            Method::GlobalPretrained => "Lite0 (pretrained, global)",
            Method::GlobalTrained => "Lite0 (trained, global)",
            Method::RrtFrozen => "RRT + Lite0 (frozen)",
            Method::RrtFinetune => "RRT + Lite0 (finetune)",
            Method::RrtEpeOracle => "RRT w/ EPE (oracle F, upper bound)",
            Method::RrtEpe => "RRT w/ EPE (F estimated at test time)",
            Method::RrtEpi => "RRT w/ Epipolar Loss",
            Method::RrtMaxepi => "RRT w/ Max-Epipolar Loss",
            Method::RrtFused => "RRT (frozen) fused with global, w on val",
            Method::RrtFusedEpi => "RRT w/ Epipolar Loss fused with global, w on val",
            Method::RrtResidual => "RRT trained as a residual on the global score",
        }
    }

    /// The RRT configuration of this row from the preset's.
    pub fn rrt_config(self, p: &Preset) -> Option<RerankConfig> {
        let base = p.rrt.clone();
        let plain = RerankConfig {
            epi_from_epoch: 0,
            epi_lr: None,
            ..base.clone()
        };
        match self {
            Method::GlobalPretrained | Method::GlobalTrained => None,
            Method::RrtFrozen => Some(plain),
            Method::RrtFused => Some(RerankConfig {
                select: Selection::Fused,
                ..plain
            }),
            Method::RrtFinetune => Some(RerankConfig {
                epi_from_epoch: 0,
                epi_lr: None,
                ..p.finetune.clone()
            }),
            Method::RrtEpeOracle | Method::RrtEpe => Some(RerankConfig { epe: true, ..plain }),
            Method::RrtEpi => Some(RerankConfig {
                epi: EpiLoss::Epi,
                ..base
            }),
            Method::RrtMaxepi => Some(RerankConfig {
                epi: EpiLoss::MaxEpi,
                ..base
            }),
            Method::RrtFusedEpi => Some(RerankConfig {
                epi: EpiLoss::Epi,
                select: Selection::Fused,
                ..base
            }),
            Method::RrtResidual => Some(RerankConfig {
                residual: true,
                ..plain
            }),
        }
    }
}

/// One row's result in the `summary.json` schema.
fn row_json(
    method: Method,
    setting: &str,
    seed: u64,
    m: &Metrics,
    agreement: Option<(f64, f64)>,
    wall: f64,
) -> Value {
    let mut r = m.to_json();
    r["method"] = json!(method.name());
    r["setting"] = json!(setting);
    r["seed"] = json!(seed);
    r["epipolar_agreement"] = json!(agreement.map(|a| 100.0 * a.0));
    r["chance_agreement"] = json!(agreement.map(|a| 100.0 * a.1));
    r["wall_s"] = json!(wall);
    r
}

/// Seconds of training recorded in a run's log (survives resumes).
pub(crate) fn logged_seconds(run: &RunDir) -> f64 {
    run.log()
        .unwrap_or_default()
        .iter()
        .filter_map(|r| r["wall_s"].as_f64())
        .sum()
}

/// Global descriptors `[N, 128]` of the three parts of a setting through a
/// trained global head: hard negatives (train), candidates of validation
/// and of test.
pub struct Globals {
    pub train: Tensor,
    pub val: Tensor,
    pub test: Tensor,
}

impl Globals {
    pub fn of(model: &RetrievalModel, sd: &SettingData) -> Self {
        Self {
            train: global_descriptors(model, &sd.train),
            val: global_descriptors(model, &sd.val),
            test: global_descriptors(model, &sd.test),
        }
    }
}

/// A row group's global model: the head on the cached maps, then — with
/// `preset.train_backbone` — the backbone finetuned with it
/// (`global-trained/backbone-run`); with the setting's data through that
/// backbone, which its RRT rows train and rerank on.
pub struct GroupGlobal {
    pub model: RetrievalModel,
    /// Its checkpoint (what the RRT rows start from).
    pub path: std::path::PathBuf,
    /// Its runs (head, then backbone).
    pub runs: Vec<RunDir>,
    /// The setting through the finetuned backbone (`None`: the ImageNet maps).
    pub through: Option<SettingData>,
}

impl GroupGlobal {
    pub fn of(sd: &SettingData, preset: &Preset, seed: u64, group: &Path) -> Result<Self> {
        let dir = group.join(Method::GlobalTrained.name());
        let (m, run) = global_model(sd, preset, &preset.global, seed, &dir.join("run"), None)?;
        let head = run.model_path();
        if !preset.train_backbone {
            return Ok(Self {
                model: m,
                path: head,
                runs: vec![run],
                through: None,
            });
        }
        let (bm, brun) = global_backbone_model(
            sd,
            preset,
            &preset.global_backbone,
            &head,
            seed,
            &dir.join("backbone-run"),
            None,
        )?;
        let path = brun.model_path();
        let through = sd.through(&FrozenBackbone {
            checkpoint: path.clone(),
            fingerprint: backbone_fingerprint(&bm)?,
        })?;
        Ok(Self {
            model: bm,
            path,
            runs: vec![run, brun],
            through: Some(through),
        })
    }

    /// The setting data the group's RRT rows use.
    pub fn data<'a>(&'a self, sd: &'a SettingData) -> &'a SettingData {
        self.through.as_ref().unwrap_or(sd)
    }
}

/// Each row group's [`GroupGlobal`], made once per invocation: a group's
/// rows share its global model and the setting's data through its
/// backbone, which would otherwise be loaded (caches, checkpoints,
/// fingerprint) again for every row.
#[derive(Default)]
pub struct Groups(HashMap<PathBuf, GroupGlobal>);

impl Groups {
    /// The group in folder `group` (trained, resumed or loaded the first
    /// time it is asked for).
    pub fn get(
        &mut self,
        sd: &SettingData,
        preset: &Preset,
        seed: u64,
        group: &Path,
    ) -> Result<&GroupGlobal> {
        if !self.0.contains_key(group) {
            let g = GroupGlobal::of(sd, preset, seed, group)?;
            self.0.insert(group.to_path_buf(), g);
        }
        Ok(&self.0[group])
    }
}

/// Trains (or resumes, or loads) the global head of a row group; the model
/// is its best validated epoch.
pub fn global_model(
    sd: &SettingData,
    preset: &Preset,
    cfg: &GlobalConfig,
    seed: u64,
    dir: &Path,
    stop_after: Option<usize>,
) -> Result<(RetrievalModel, RunDir)> {
    let record = global_record(sd, preset, cfg, seed, json!({}));
    let label = format!("global-trained {} seed {seed}", sd.setting);
    fit_global(
        dir,
        &record,
        cfg,
        seed,
        stop_after,
        &["remap."],
        &label,
        || {
            let config = ModelConfig {
                image_size: sd.image_size,
                ..ModelConfig::default()
            };
            let mut m = RetrievalModel::new(config, sd.device());
            m.load_backbone(&lite0_weights()?)?;
            let task = GlobalTask::new(&sd.train, cfg.instances_per_batch)?
                .with_validation(&sd.val, sd.val_queries);
            Ok((m, task))
        },
    )
}

/// What a global run's `config.json` records: the stage, preset, config,
/// seed and data, plus `extra`'s fields.
fn global_record(
    sd: &SettingData,
    preset: &Preset,
    cfg: &GlobalConfig,
    seed: u64,
    extra: Value,
) -> Value {
    let mut v = json!({
        "stage": "global",
        "preset": preset.name,
        "config": cfg,
        "seed": seed,
        "data": sd.describe(),
    });
    if let (Some(o), Value::Object(e)) = (v.as_object_mut(), extra) {
        o.extend(e);
    }
    v
}

/// Opens the run folder (refusing one made with another `record`), seeds
/// torch, builds the model and task with `make` and fits `trainable` with
/// `cfg`'s schedule (or resumes, or loads a finished run's model).
#[allow(clippy::too_many_arguments)]
fn fit_global<T: crate::run::Task>(
    dir: &Path,
    record: &Value,
    cfg: &GlobalConfig,
    seed: u64,
    stop_after: Option<usize>,
    trainable: &[&str],
    label: &str,
    make: impl FnOnce() -> Result<(RetrievalModel, T)>,
) -> Result<(RetrievalModel, RunDir)> {
    let run = RunDir::open(dir, record)?;
    tch::manual_seed(seed as i64);
    let (mut m, mut task) = make()?;
    let spec = FitSpec {
        epochs: cfg.epochs,
        seed,
        optim: cfg.optim.clone(),
        trainable: trainable.iter().map(|t| t.to_string()).collect(),
        stop_after,
    };
    fit(&run, &mut m, &mut task, &spec, label)?;
    Ok((m, run))
}

/// Finetunes (or resumes, or loads) the backbone with the global head from
/// the trained global model `init` on augmented images (lever d); the model
/// is its best validated epoch.
#[allow(clippy::too_many_arguments)]
pub fn global_backbone_model(
    sd: &SettingData,
    preset: &Preset,
    cfg: &GlobalConfig,
    init: &Path,
    seed: u64,
    dir: &Path,
    stop_after: Option<usize>,
) -> Result<(RetrievalModel, RunDir)> {
    if !cfg.finetune_backbone {
        bail!("global_backbone_model needs a configuration with finetune_backbone");
    }
    let record = global_record(
        sd,
        preset,
        cfg,
        seed,
        json!({ "init": init, "init_sha256": sha256_file(init)? }),
    );
    let label = format!("global-backbone {} seed {seed}", sd.setting);
    let trainable = ["backbone.", "remap."];
    fit_global(
        dir,
        &record,
        cfg,
        seed,
        stop_after,
        &trainable,
        &label,
        || {
            let m = RetrievalModel::load(init, sd.device())
                .with_context(|| format!("loading the initial model {}", init.display()))?;
            if m.config.image_size != sd.image_size {
                bail!(
                    "{}: a {} px model; this run's caches are {} px",
                    init.display(),
                    m.config.image_size,
                    sd.image_size
                );
            }
            let split = |manifest| ImageSplit {
                manifest,
                masked: sd.masked,
                norm: normalization(m.config.backbone),
                size: m.config.image_size,
            };
            let task = GlobalImageTask::new(split(&sd.train_manifest), cfg.instances_per_batch)?
                .with_validation(split(&sd.val_manifest), sd.val_queries);
            Ok((m, task))
        },
    )
}

/// Trains (or resumes, or loads) an RRT stage from `init`; the model is its
/// best validated epoch.
#[allow(clippy::too_many_arguments)]
pub fn rrt_model(
    sd: &SettingData,
    preset: &Preset,
    cfg: &RerankConfig,
    init: &Path,
    globals: &Globals,
    seed: u64,
    dir: &Path,
    label: &str,
    stop_after: Option<usize>,
) -> Result<(RetrievalModel, RunDir)> {
    // Refuse what cannot run before the run folder is made.
    check_config(cfg, &sd.train)?;
    let pseudo = match &cfg.pseudo_geometry {
        Some(path) => {
            let pg = epirank_data::pseudo::read_pseudo_geometry(path)?;
            let lookup = epirank_data::pseudo::PseudoLookup::new(&pg);
            eprintln!(
                "rerank: pseudo-geometry {}: {} of {} pairs reliable",
                path.display(),
                lookup.reliable,
                lookup.pairs
            );
            // The input size is the model's, set once it is loaded.
            Some(
                PseudoSource::new(lookup, &sd.train_manifest, 0, AUG_SEED)
                    .with_context(|| path.display().to_string())?,
            )
        }
        None => None,
    };
    let run = RunDir::open(
        dir,
        &json!({
            "stage": "rerank",
            "preset": preset.name,
            "config": cfg,
            "init": init,
            "seed": seed,
            "data": sd.describe(),
        }),
    )?;
    tch::manual_seed(seed as i64);
    let mut m = RetrievalModel::load(init, sd.device())
        .with_context(|| format!("loading the initial model {}", init.display()))?;
    m.matcher.set_precision(cfg.precision);
    let finetune = cfg.stage == Stage::Finetune;
    let images = finetune.then(|| ImageSource {
        manifest: &sd.train_manifest,
        masked: sd.masked,
        norm: normalization(m.config.backbone),
        size: m.config.image_size,
    });
    let val = RerankVal {
        cache: &sd.val,
        global: globals.val.shallow_clone(),
        manifest: finetune.then_some(&sd.val_manifest),
        k: preset.k,
        queries: sd.val_queries,
        seed,
    };
    let mut task =
        RerankTask::new(cfg.clone(), &sd.train, &globals.train, images)?.with_validation(val);
    // A finished run only loads its model: no views to build.
    if cfg.aug_views > 0 && !run.finished() {
        if finetune {
            bail!("augmented views (aug_views) are for the frozen stage; the finetune stage augments in the loop");
        }
        let aug = aug_cache(
            &m,
            &sd.train_manifest,
            sd.masked,
            cfg.aug_views,
            AUG_SEED,
            &sd.cache_dir,
        )?;
        task = task.with_views(&aug)?;
    }
    if let (Some(mut src), false) = (pseudo, run.finished()) {
        src.size = m.config.image_size;
        task = task.with_pseudo_geometry(src)?;
    }
    let spec = FitSpec {
        epochs: cfg.epochs,
        seed,
        optim: cfg.optim.clone(),
        trainable: trainable(cfg.stage),
        stop_after,
    };
    fit(&run, &mut m, &mut task, &spec, label)?;
    Ok((m, run))
}

/// Format tag of a row's `ranks.json`.
pub const RANKS_FORMAT: &str = "epirank-ranks/1";

/// The metrics of a row's test ranking, keeping each query's positive
/// ranks in `<dir>/ranks.json` (`{"format", "manifest", "positive_ranks":
/// [[…], …]}`, queries in test-manifest order): what `epirank report
/// --run` draws PR curves and R@1 by Overlap Score from.
fn ranked_metrics(
    dir: &Path,
    sd: &SettingData,
    ranks: Vec<epirank_retrieval::QueryRanks>,
) -> Result<Metrics> {
    let m = Metrics::from_ranks(&ranks, &KS)?;
    std::fs::create_dir_all(dir)?;
    let pr: Vec<&[u32]> = ranks.iter().map(|r| r.positive_ranks.as_slice()).collect();
    write_json(
        &dir.join("ranks.json"),
        &json!({"format": RANKS_FORMAT, "manifest": sd.test_manifest.source, "positive_ranks": pr}),
    )?;
    Ok(m)
}

/// The runs of the epipolar row `row` (`rrt-epi`, `rrt-maxepi`): one per
/// value of the preset's λ sweep (`<row>/lambda-<λ>/run`), or the row's own
/// run (`<row>/run`, its configured λ) where the preset has one value.
fn epi_runs(
    sd: &SettingData,
    preset: &Preset,
    row: Method,
    seed: u64,
    group: &Path,
    globals: &Globals,
    init: &Path,
) -> Result<Vec<(f64, RetrievalModel, RunDir)>> {
    let cfg = row.rrt_config(preset).expect("an RRT row");
    let own = group.join(row.name());
    let label = format!("{} {} seed {seed}", row.name(), sd.setting);
    if preset.lambdas.len() <= 1 {
        let (m, r) = rrt_model(
            sd,
            preset,
            &cfg,
            init,
            globals,
            seed,
            &own.join("run"),
            &label,
            None,
        )?;
        return Ok(vec![(cfg.lambda, m, r)]);
    }
    preset
        .lambdas
        .iter()
        .map(|&lambda| {
            let c = RerankConfig {
                lambda,
                ..cfg.clone()
            };
            let dir = own.join(format!("lambda-{lambda:e}")).join("run");
            let l = format!("{label} λ {lambda:e}");
            let (m, r) = rrt_model(sd, preset, &c, init, globals, seed, &dir, &l, None)?;
            Ok((lambda, m, r))
        })
        .collect()
}

/// The run of a λ sweep with the best validation score (the first of equal
/// ones); records every value's score in `tried` (a sweep of more than one
/// value only) and the sweep's summed training seconds in `sweep_s`.
fn pick_lambda(
    scored: Vec<(f64, Option<f64>, RetrievalModel, RunDir)>,
    tried: &mut Vec<Value>,
    sweep_s: &mut f64,
) -> (RetrievalModel, RunDir, f64) {
    let sweep = scored.len() > 1;
    *sweep_s = scored.iter().map(|s| logged_seconds(&s.3)).sum();
    let mut best: Option<(RetrievalModel, RunDir, f64, f64)> = None;
    for (lambda, val, m, r) in scored {
        if sweep {
            tried.push(json!({"lambda": lambda, "val_score": val}));
        }
        let score = val.unwrap_or(f64::NEG_INFINITY);
        if best.as_ref().is_none_or(|b| score > b.3) {
            best = Some((m, r, lambda, score));
        }
    }
    let (m, r, lambda, _) = best.expect("at least one value of λ");
    (m, r, lambda)
}

/// Runs (or reads back) one row of one seed; writes `<dir>/metrics.json`.
/// `groups` holds the row groups this invocation has loaded.
pub fn run_row(
    groups: &mut Groups,
    sd: &SettingData,
    preset: &Preset,
    method: Method,
    seed: u64,
    group: &Path,
) -> Result<Value> {
    let dir = group.join(method.name());
    let done = dir.join("metrics.json");
    if done.is_file() {
        let text = std::fs::read_to_string(&done)?;
        return serde_json::from_str(&text)
            .with_context(|| format!("{}: malformed; delete it to redo the row", done.display()));
    }
    emit(&format!(
        "== {} · {} · seed {seed}\n",
        method.name(),
        sd.setting
    ));
    let t0 = Instant::now();
    let row = match method {
        Method::GlobalPretrained => {
            let pre = epirank_retrieval::store::read_global(&sd.test_store)?;
            let m = ranked_metrics(
                &dir,
                sd,
                descriptor_ranks(&pre.data, pre.dim, &sd.test.labels, None)?,
            )?;
            row_json(
                method,
                sd.setting,
                seed,
                &m,
                None,
                t0.elapsed().as_secs_f64(),
            )
        }
        Method::GlobalTrained => {
            let gg = groups.get(sd, preset, seed, group)?;
            // Training time from the runs' logs (also for runs finished by
            // an earlier invocation), evaluation time from here: `t0` would
            // count this invocation's training twice.
            let t1 = Instant::now();
            let test = &gg.data(sd).test;
            let g = global_descriptors(&gg.model, test);
            let gv = Vec::<f32>::try_from(g.to_device(Device::Cpu).flatten(0, -1))?;
            let met = ranked_metrics(&dir, sd, descriptor_ranks(&gv, 128, &test.labels, None)?)?;
            let trained: f64 = gg.runs.iter().map(logged_seconds).sum();
            let wall = trained + t1.elapsed().as_secs_f64();
            let mut r = row_json(method, sd.setting, seed, &met, None, wall);
            let last = gg
                .runs
                .last()
                .expect("the head's run, or the backbone's after it");
            r["selected_epoch"] = json!(last.best()?.map(|b| b.epoch));
            if let Some(t) = &gg.through {
                r["backbone"] = json!(t.backbone);
            }
            r
        }
        _ => rrt_row(groups, sd, preset, method, seed, group)?,
    };
    std::fs::create_dir_all(&dir)?;
    write_json(&done, &row)?;
    Ok(row)
}

/// An RRT row: its model (trained after the group's global head, and for
/// the finetune and fused rows after `rrt-frozen`), reranking the test
/// split's global top-K.
fn rrt_row(
    groups: &mut Groups,
    sd: &SettingData,
    preset: &Preset,
    method: Method,
    seed: u64,
    group: &Path,
) -> Result<Value> {
    let cfg = method.rrt_config(preset).expect("an RRT row");
    let fused = matches!(method, Method::RrtFused | Method::RrtFusedEpi);
    if fused && sd.val_queries == 0 {
        bail!("{} chooses its epoch and weight on the validation split, and this training split has too few instances to carve one (at least {MIN_INSTANCES_FOR_VAL} are needed)", method.name());
    }
    let gg = groups.get(sd, preset, seed, group)?;
    let sd = gg.data(sd);
    let globals = Globals::of(&gg.model, sd);
    let frozen = || {
        let fcfg = Method::RrtFrozen.rrt_config(preset).expect("rrt");
        let fdir = group.join(Method::RrtFrozen.name()).join("run");
        let label = format!("rrt-frozen {} seed {seed}", sd.setting);
        let init = gg.path.clone();
        rrt_model(
            sd, preset, &fcfg, &init, &globals, seed, &fdir, &label, None,
        )
    };
    let label = format!("{} {} seed {seed}", method.name(), sd.setting);
    let own = group.join(method.name());
    let mut lambda_val = Vec::new();
    // Training seconds of every run of a λ sweep (the row's cost).
    let mut sweep_s = f64::NAN;
    let (m, run, lambda) = match method {
        Method::RrtFinetune => {
            let (_, frun) = frozen()?;
            let init = frun.model_path();
            let (m, r) = rrt_model(
                sd,
                preset,
                &cfg,
                &init,
                &globals,
                seed,
                &own.join("run"),
                &label,
                None,
            )?;
            (m, r, None)
        }
        Method::RrtEpe => {
            // rrt-epe-oracle's training: only the test-time F differs.
            let odir = group.join(Method::RrtEpeOracle.name()).join("run");
            let l = format!("rrt-epe-oracle {} seed {seed}", sd.setting);
            let (m, r) = rrt_model(sd, preset, &cfg, &gg.path, &globals, seed, &odir, &l, None)?;
            (m, r, None)
        }
        Method::RrtFused => {
            // The same trajectory as rrt-frozen (same config but for the
            // selection): its run keeps the best fused epoch beside the best
            // pure one.
            let (_, frun) = frozen()?;
            let p = frun.alt_model_path(FUSED);
            if !p.is_file() {
                bail!(
                    "{}: no fused selection in this rrt-frozen run (made by an older epirank); delete {} to retrain it",
                    p.display(),
                    frun.dir.display()
                );
            }
            (RetrievalModel::load(&p, sd.device())?, frun, None)
        }
        Method::RrtEpi | Method::RrtMaxepi => {
            // λ chosen on validation: one run per value, the best validated kept.
            let runs = epi_runs(sd, preset, method, seed, group, &globals, &gg.path)?;
            let mut scored = Vec::new();
            for (lambda, m, r) in runs {
                // Without a validation split every value scores alike and
                // the first is kept.
                let val = r.best()?.map(|b| b.score);
                scored.push((lambda, val, m, r));
            }
            let (m, r, lambda) = pick_lambda(scored, &mut lambda_val, &mut sweep_s);
            (m, r, Some(lambda))
        }
        Method::RrtFusedEpi => {
            // rrt-epi's runs (the same trajectories): each keeps the best
            // fused epoch beside the best pure one; λ is chosen on the fused
            // validation score.
            let runs = epi_runs(sd, preset, Method::RrtEpi, seed, group, &globals, &gg.path)?;
            let mut scored = Vec::new();
            for (lambda, _, r) in runs {
                let p = r.alt_model_path(FUSED);
                if !p.is_file() {
                    bail!(
                        "{}: no fused selection in this rrt-epi run (made by an older epirank); delete {} to retrain it",
                        p.display(),
                        r.dir.display()
                    );
                }
                let val = r.alt_best(FUSED)?.map(|b| b.score);
                scored.push((lambda, val, RetrievalModel::load(&p, sd.device())?, r));
            }
            let (m, r, lambda) = pick_lambda(scored, &mut lambda_val, &mut sweep_s);
            // Its training is counted in rrt-epi's row.
            sweep_s = 0.0;
            (m, r, Some(lambda))
        }
        _ => {
            let (m, r) = rrt_model(
                sd,
                preset,
                &cfg,
                &gg.path,
                &globals,
                seed,
                &own.join("run"),
                &label,
                None,
            )?;
            let lambda = (cfg.epi != EpiLoss::None).then_some(cfg.lambda);
            (m, r, lambda)
        }
    };
    let t1 = Instant::now();
    let finetuned = finetuned_test_cache(&m, cfg.stage, &sd.test_manifest, sd.masked)?;
    let test = finetuned.as_ref().unwrap_or(&sd.test);
    let geo = if method == Method::RrtEpe {
        let fill = normalization(m.config.backbone).mean_colour();
        Some(TestGeometry::new(
            &sd.test_manifest,
            m.config.image_size,
            sd.masked,
            fill,
            &EstimatorConfig::default(),
        )?)
    } else {
        None
    };
    let epe = match &geo {
        Some(g) => Epe::Estimated(g),
        None => cfg.epe.into(),
    };
    let rescored = rescore(&m, test, &globals.test, preset.k, None, epe, seed)?;
    let prior = GlobalPrior::of_training(&cfg, &sd.train, &globals.train)?;
    let (score, fusion_w) = if let Some(p) = prior {
        (p.score(), None)
    } else if fused {
        let v = rescore(
            &m,
            &sd.val,
            &globals.val,
            preset.k,
            Some(sd.val_queries),
            cfg.epe,
            seed,
        )?;
        let (w, _) = v.best_fusion(&sd.val.labels, &KS)?;
        (Score::Fused { w }, Some(w))
    } else {
        (Score::Logit, None)
    };
    let rm = ranked_metrics(
        &group.join(method.name()),
        sd,
        rescored.query_ranks(&test.labels, score)?,
    )?;
    let agree = attention_agreement(&m, test, preset.agreement_pairs, cfg.epe, seed)?;
    // rrt-fused shares rrt-frozen's training and rrt-fused-epi rrt-epi's:
    // their time is counted there.
    let selected = if matches!(method, Method::RrtFused | Method::RrtFusedEpi) {
        run.alt_best(FUSED)?
    } else {
        run.best()?
    };
    let train_s = match method {
        Method::RrtFused | Method::RrtEpe => 0.0,
        _ if !sweep_s.is_nan() => sweep_s,
        _ => logged_seconds(&run),
    };
    let wall = train_s + t1.elapsed().as_secs_f64();
    let mut r = row_json(method, sd.setting, seed, &rm, agree, wall);
    r["global"] = rescored.global_metrics(&test.labels, &KS)?.to_json();
    r["selected_epoch"] = json!(selected.map(|b| b.epoch));
    r["fusion_w"] = json!(fusion_w);
    r["lambda"] = json!(lambda);
    if let Some(p) = prior {
        r["residual_prior"] = p.to_json();
    }
    if let Some(g) = &geo {
        let (pairs, reliable) = g.counts();
        r["estimated_f"] = json!({"pairs": pairs, "reliable": reliable});
    }
    if !lambda_val.is_empty() {
        r["lambda_val"] = json!(lambda_val);
    }
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::PresetName;

    #[test]
    fn run_order_is_every_row_once_and_each_after_what_it_builds_on() {
        let mut a: Vec<_> = Method::RUN_ORDER.iter().map(|m| m.name()).collect();
        let mut b: Vec<_> = Method::ALL.iter().map(|m| m.name()).collect();
        a.sort_unstable();
        b.sort_unstable();
        assert_eq!(a, b);
        let at = |m: Method| Method::RUN_ORDER.iter().position(|&x| x == m).unwrap();
        for m in Method::RUN_ORDER {
            if m.rrt_config(&PresetName::Cpu.preset()).is_some() {
                assert!(at(m) > at(Method::GlobalTrained), "{}", m.name());
            }
        }
        assert!(at(Method::RrtFused) > at(Method::RrtFrozen));
        assert!(at(Method::RrtFinetune) > at(Method::RrtFrozen));
        assert!(at(Method::RrtEpe) > at(Method::RrtEpeOracle));
        assert!(at(Method::RrtFusedEpi) > at(Method::RrtEpi));
        // The default set is every row but the opt-in ones.
        let d = Method::defaults();
        assert_eq!(d.len() + Method::OPT_IN.len(), Method::RUN_ORDER.len());
        assert!(!d.contains(&Method::RrtResidual) && d.contains(&Method::RrtFused));
    }

    #[test]
    fn rows_have_equal_rrt_budgets() {
        let p = PresetName::Cpu.preset();
        let cfgs: Vec<RerankConfig> = [
            Method::RrtFrozen,
            Method::RrtEpeOracle,
            Method::RrtEpi,
            Method::RrtMaxepi,
        ]
        .iter()
        .map(|m| m.rrt_config(&p).unwrap())
        .collect();
        for c in &cfgs {
            assert_eq!(
                (c.epochs, c.batch, &c.optim),
                (cfgs[0].epochs, cfgs[0].batch, &cfgs[0].optim)
            );
            assert_eq!(c.stage, Stage::Frozen);
        }
        assert_eq!(cfgs[2].epi, EpiLoss::Epi);
        assert_eq!(cfgs[3].epi, EpiLoss::MaxEpi);
        assert!(cfgs[1].epe && !cfgs[0].epe);
        assert_eq!(
            Method::RrtFinetune.rrt_config(&p).unwrap().stage,
            Stage::Finetune
        );
    }
}
