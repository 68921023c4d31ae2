//! Run hygiene of every training command (issue "Training", item 6).
//!
//! A run folder holds
//! - `config.json`: the full configuration including the seed; re-running
//!   on the folder with a different configuration is refused;
//! - `log.jsonl`: one line per finished epoch (loss terms, lr, steps, time,
//!   validation), drawn after each epoch to `curves.png` ([`crate::curves`]);
//! - `ckpt/epoch-NNNN.safetensors`: the trainable variables (`model.*`)
//!   and the optimiser state (`optim.*`) after each epoch, written
//!   atomically (the frozen variables are those of the initial model, which
//!   the config names); `state.json` names the last complete one and is
//!   written last, so an interruption at any point leaves a consistent run;
//!   the last two are kept;
//! - `model.safetensors` (+ sidecar): the final model, once finished — the
//!   best validated epoch's weights when the stage validates
//!   ([`Task::validate`]: each new best is written to
//!   `ckpt/best-epoch-NNNN.safetensors` before the state that names it),
//!   else the last epoch's.
//!
//! Re-running on the folder resumes exactly: model, optimiser state and
//! step count come from the last checkpoint, and every epoch's random
//! numbers come from a generator seeded by `(seed, epoch)`, so a resumed run
//! equals an uninterrupted one bit for bit. A non-finite loss stops the run
//! with a message; the last good checkpoint stays.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use epirank_model::model::RetrievalModel;
use epirank_model::weights::{load_strict, LoadOptions};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tch::Tensor;

use crate::optim::{OptimSpec, Optimizer};

/// The learning-curve figure of a run folder.
pub const CURVES: &str = "curves.png";
use crate::output::{emit, write_atomic, write_json};

/// The random generator of one epoch: a pure function of `(seed, epoch)`.
pub fn epoch_rng(seed: u64, epoch: usize) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(epoch as u64 + 1);
    r
}

/// A run folder (module docs).
pub struct RunDir {
    pub dir: PathBuf,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct State {
    epochs_done: usize,
    checkpoint: String,
    finished: bool,
    /// The best validated epoch so far (runs whose task validates).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    best: Option<Best>,
    /// The best epoch under each alternative selection
    /// ([`Validation::alt`]).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    alt_best: BTreeMap<String, Best>,
}

/// The epoch whose validation score is highest so far and its weights.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Best {
    pub epoch: usize,
    pub score: f64,
    /// All variables of the model after that epoch, relative to the run folder.
    pub weights: String,
}

impl RunDir {
    /// Opens `dir` for a run with `config`: creates it and writes
    /// `config.json`, or checks that an existing run has the same config.
    pub fn open(dir: &Path, config: &Value) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let rd = Self {
            dir: dir.to_path_buf(),
        };
        let path = dir.join("config.json");
        if path.is_file() {
            let old = rd.config()?;
            if &old != config {
                let diff = diff_keys(&old, config);
                bail!(
                    "{} was started with another configuration (its config.json differs in: {}); use another --out or delete the folder",
                    dir.display(),
                    diff.join(", ")
                );
            }
        } else {
            write_json(&path, config)?;
        }
        Ok(rd)
    }

    /// An existing run folder, read as it is (no configuration check).
    pub fn open_existing(dir: &Path) -> Result<Self> {
        if !dir.join("config.json").is_file() {
            bail!("{}: not a run folder (no config.json)", dir.display());
        }
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    /// The run's `config.json`, as it was written.
    pub fn config(&self) -> Result<Value> {
        let path = self.dir.join("config.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}: malformed JSON", path.display()))
    }

    /// The final model of a finished run.
    pub fn model_path(&self) -> PathBuf {
        Self::model_path_of(&self.dir)
    }

    /// The final model of the run in `dir`.
    pub fn model_path_of(dir: &Path) -> PathBuf {
        dir.join("model.safetensors")
    }

    /// Whether the run has finished (its final model exists).
    pub fn finished(&self) -> bool {
        self.read_state().ok().flatten().is_some_and(|s| s.finished) && self.model_path().is_file()
    }

    /// `state.json`, checked: it only ever names this run's own files
    /// (a hostile one must not make a resume read, overwrite or delete
    /// anything outside `ckpt/`), and its epochs are consistent.
    fn read_state(&self) -> Result<Option<State>> {
        let p = self.dir.join("state.json");
        if !p.is_file() {
            return Ok(None);
        }
        let text =
            std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let st: State = serde_json::from_str(&text)
            .with_context(|| format!("{}: malformed; delete the run folder", p.display()))?;
        self.check_state(&st)
            .with_context(|| format!("{}: inconsistent; delete the run folder", p.display()))?;
        Ok(Some(st))
    }

    fn check_state(&self, st: &State) -> Result<()> {
        let ck = match st.epochs_done {
            0 => String::new(),
            n => rel(&self.dir, &self.ckpt(n - 1)),
        };
        if st.checkpoint != ck {
            bail!(
                "checkpoint {:?} after {} epochs (expected {ck:?})",
                st.checkpoint,
                st.epochs_done
            );
        }
        let named = |what: &str, b: &Best, expected: PathBuf| -> Result<()> {
            if b.epoch >= st.epochs_done {
                bail!("{what} epoch {} of {} done", b.epoch, st.epochs_done);
            }
            let expected = rel(&self.dir, &expected);
            if b.weights != expected {
                bail!("{what} weights {:?} (expected {expected:?})", b.weights);
            }
            Ok(())
        };
        if let Some(b) = &st.best {
            named("best", b, self.best_path(b.epoch))?;
        }
        for (name, b) in &st.alt_best {
            if !epirank_fs::is_plain_name(name) {
                bail!("selection name {name:?} is not a plain name");
            }
            named(
                &format!("best {name}"),
                b,
                self.alt_best_path(name, b.epoch),
            )?;
        }
        Ok(())
    }

    fn write_state(&self, s: &State) -> Result<()> {
        write_json(&self.dir.join("state.json"), s)
    }

    /// The best validated epoch of the run, if its task validates.
    pub fn best(&self) -> Result<Option<Best>> {
        Ok(self.read_state()?.and_then(|s| s.best))
    }

    /// The best epoch under the alternative selection `name`.
    pub fn alt_best(&self, name: &str) -> Result<Option<Best>> {
        Ok(self
            .read_state()?
            .and_then(|s| s.alt_best.get(name).cloned()))
    }

    /// The final model under the alternative selection `name`.
    pub fn alt_model_path(&self, name: &str) -> PathBuf {
        self.dir.join(format!("model-{name}.safetensors"))
    }

    fn alt_best_path(&self, name: &str, epoch: usize) -> PathBuf {
        self.dir
            .join("ckpt")
            .join(format!("best-{name}-epoch-{epoch:04}.safetensors"))
    }

    fn best_path(&self, epoch: usize) -> PathBuf {
        self.dir
            .join("ckpt")
            .join(format!("best-epoch-{epoch:04}.safetensors"))
    }

    fn ckpt(&self, epoch: usize) -> PathBuf {
        self.dir
            .join("ckpt")
            .join(format!("epoch-{epoch:04}.safetensors"))
    }

    /// Log records of finished epochs.
    pub fn log(&self) -> Result<Vec<Value>> {
        let p = self.dir.join("log.jsonl");
        if !p.is_file() {
            return Ok(Vec::new());
        }
        std::fs::read_to_string(&p)
            .with_context(|| format!("reading {}", p.display()))?
            .lines()
            .enumerate()
            .map(|(i, l)| {
                serde_json::from_str(l)
                    .with_context(|| format!("{} line {}: malformed", p.display(), i + 1))
            })
            .collect()
    }

    /// Keeps the log records of the first `epochs` epochs only (the rest
    /// belong to epochs whose checkpoint never completed).
    fn truncate_log(&self, epochs: usize) -> Result<()> {
        let keep: Vec<String> = self
            .log()?
            .into_iter()
            .filter(|r| r["epoch"].as_u64().is_some_and(|e| (e as usize) < epochs))
            .map(|r| r.to_string())
            .collect();
        let mut text = keep.join("\n");
        if !text.is_empty() {
            text.push('\n');
        }
        write_atomic(&self.dir.join("log.jsonl"), text.as_bytes())
    }

    fn append_log(&self, rec: &Value) -> Result<()> {
        let p = self.dir.join("log.jsonl");
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&p)
            .with_context(|| format!("opening {}", p.display()))?;
        writeln!(f, "{rec}")?;
        f.sync_data()?;
        Ok(())
    }
}

fn rel(dir: &Path, p: &Path) -> String {
    p.strip_prefix(dir).unwrap_or(p).display().to_string()
}

/// Keys of two JSON objects whose values differ (for the refusal message).
/// Top-level keys whose values differ between two JSON objects.
pub(crate) fn diff_keys(a: &Value, b: &Value) -> Vec<String> {
    match (a.as_object(), b.as_object()) {
        (Some(x), Some(y)) => {
            let mut keys: Vec<String> = x
                .keys()
                .chain(y.keys())
                .filter(|k| x.get(*k) != y.get(*k))
                .cloned()
                .collect();
            keys.sort();
            keys.dedup();
            keys
        }
        _ => vec!["(whole file)".into()],
    }
}

/// One step's loss: the tensor to minimise and named scalar terms to log.
pub struct StepLoss {
    pub loss: Tensor,
    pub terms: Vec<(&'static str, f64)>,
}

/// What a training stage does each epoch and step.
pub trait Task {
    type Batch;
    /// The epoch's batches, drawn from `rng`.
    fn batches(&mut self, epoch: usize, rng: &mut ChaCha8Rng) -> Result<Vec<Self::Batch>>;
    /// The loss of one batch (randomness, e.g. augmentation, from `rng`).
    fn loss(
        &mut self,
        model: &RetrievalModel,
        batch: Self::Batch,
        epoch: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<StepLoss>;
    /// A rate that replaces the schedule's in `epoch` (two-stage schedules).
    fn lr_override(&self, _epoch: usize) -> Option<f64> {
        None
    }
    /// Held-out evaluation after an epoch (`None`: the task does not
    /// validate, and the run's model is its last epoch's).
    fn validate(&mut self, _model: &RetrievalModel) -> Result<Option<Validation>> {
        Ok(None)
    }
    /// The score the model of a selection ranks by, as its sidecar records
    /// it (`"ranks_by"`, e.g. [`crate::evaluate::Score::to_json`]):
    /// `selection` is `None` for the run's own model and an alternative's
    /// name otherwise; `rec` is the selected epoch's log line (`None` when
    /// the task does not validate). `None`: nothing to record.
    fn ranks_by(&self, _selection: Option<&str>, _rec: Option<&Value>) -> Option<Value> {
        None
    }
}

/// One epoch's held-out evaluation: terms to log (as `val_<name>`) and the
/// score that selects the run's model (higher is better; the first epoch
/// with the highest score wins).
#[derive(Debug, Clone)]
pub struct Validation {
    pub terms: Vec<(&'static str, f64)>,
    pub score: f64,
    /// Scores of alternative selections of the same trajectory (e.g. an
    /// RRT's fused ranking beside its pure one): each keeps its own best
    /// epoch, written as `model-<name>.safetensors` when the run finishes.
    pub alt: Vec<(&'static str, f64)>,
}

/// How long and what to train.
#[derive(Debug, Clone, Serialize)]
pub struct FitSpec {
    pub epochs: usize,
    pub seed: u64,
    pub optim: OptimSpec,
    /// Variable-name prefixes that train; everything else is frozen.
    pub trainable: Vec<String>,
    /// Stop (as an interruption would) after this many new epochs (tests).
    #[serde(skip)]
    pub stop_after: Option<usize>,
}

/// What [`fit`] did.
#[derive(Debug)]
#[cfg_attr(not(test), allow(dead_code))]
pub struct FitOutcome {
    /// Epochs that were already done when it started.
    pub resumed_from: usize,
    pub finished: bool,
}

/// Trains `model` on `task` in the run folder `run` (module docs). A
/// finished run is loaded, not retrained. `label` prefixes the progress bar.
pub fn fit<T: Task>(
    run: &RunDir,
    model: &mut RetrievalModel,
    task: &mut T,
    spec: &FitSpec,
    label: &str,
) -> Result<FitOutcome> {
    let mut opt = Optimizer::new(&model.vs, &spec.trainable, spec.optim.clone())?;
    let state = run.read_state()?;
    let start = match resume(run, &mut opt, state.as_ref())? {
        Resume::Finished(done) => {
            model.vs.unfreeze();
            // The run's model may be a validated epoch rather than the last.
            load_strict(
                &mut model.vs,
                &run.model_path(),
                "",
                &LoadOptions::default(),
            )
            .with_context(|| {
                format!("loading the finished run's model in {}", run.dir.display())
            })?;
            return Ok(FitOutcome {
                resumed_from: done,
                finished: true,
            });
        }
        Resume::From(start) => start,
    };
    if start > spec.epochs {
        bail!(
            "{}: {start} epochs done but the run has {}; delete the run folder",
            run.dir.join("state.json").display(),
            spec.epochs
        );
    }
    if start > 0 {
        emit(&format!(
            "{label}: resuming {} after epoch {start}/{}\n",
            run.dir.display(),
            spec.epochs
        ));
    }
    run.truncate_log(start)?;
    let mut new_epochs = 0;
    for epoch in start..spec.epochs {
        if spec.stop_after == Some(new_epochs) {
            model.vs.unfreeze();
            return Ok(FitOutcome {
                resumed_from: start,
                finished: false,
            });
        }
        let stats = train_epoch(run, model, task, &mut opt, spec, epoch, label)?;
        let val = tch::no_grad(|| task.validate(model))?;
        record_epoch(
            run,
            model,
            &*task,
            &opt,
            spec,
            epoch,
            &stats,
            val.as_ref(),
            label,
        )?;
        new_epochs += 1;
    }
    if new_epochs == 0 {
        // Nothing left to train (0 epochs, or interrupted after the last
        // checkpoint): the current model (or the best validated) is the result.
        let best = state.as_ref().and_then(|s| s.best.clone());
        let alt_best = state
            .as_ref()
            .map(|s| s.alt_best.clone())
            .unwrap_or_default();
        save_final(run, model, &*task, spec, best.as_ref(), &alt_best)?;
        run.write_state(&State {
            epochs_done: start,
            checkpoint: state.map(|s| s.checkpoint).unwrap_or_default(),
            finished: true,
            best,
            alt_best,
        })?;
    }
    model.vs.unfreeze();
    Ok(FitOutcome {
        resumed_from: start,
        finished: true,
    })
}

/// Where a run folder's training starts.
enum Resume {
    /// The run had finished after this many epochs; nothing to train.
    Finished(usize),
    /// Train from this epoch (0: a fresh run).
    From(usize),
}

/// Restores the optimiser (moments, step count, and through it the trained
/// variables) from the last complete checkpoint named by `state`.
fn resume(run: &RunDir, opt: &mut Optimizer, state: Option<&State>) -> Result<Resume> {
    let Some(st) = state.filter(|s| s.epochs_done > 0) else {
        return Ok(Resume::From(0));
    };
    if st.finished && run.model_path().is_file() {
        // `fit` loads the final model itself; the optimiser is not needed.
        return Ok(Resume::Finished(st.epochs_done));
    }
    let ck = run.dir.join(&st.checkpoint);
    let t = epirank_model::weights::read_tensors(&ck)
        .with_context(|| format!("resuming from {}", ck.display()))?;
    opt.load_checkpoint(&t)
        .with_context(|| format!("resuming from {}", ck.display()))?;
    Ok(Resume::From(st.epochs_done))
}

/// What one epoch did: the mean of each loss term, steps, the last rate.
struct EpochStats {
    means: Vec<(&'static str, f64)>,
    steps: usize,
    lr: f64,
    wall_s: f64,
}

/// One epoch of optimisation with its progress bar; a non-finite loss
/// stops the run, naming the last good checkpoint.
fn train_epoch<T: Task>(
    run: &RunDir,
    model: &mut RetrievalModel,
    task: &mut T,
    opt: &mut Optimizer,
    spec: &FitSpec,
    epoch: usize,
    label: &str,
) -> Result<EpochStats> {
    let te = Instant::now();
    let mut rng = epoch_rng(spec.seed, epoch);
    tch::manual_seed((spec.seed as i64).wrapping_mul(1_000_003) + epoch as i64);
    let batches = task.batches(epoch, &mut rng)?;
    let bar = ProgressBar::new(batches.len() as u64).with_style(
        ProgressStyle::with_template(
            "{prefix} epoch {msg:.dim} [{bar:25}] step {pos}/{len} {wide_msg}",
        )
        .expect("template")
        .progress_chars("=> "),
    );
    let bar = bar.with_prefix(format!("{label} {}/{}", epoch + 1, spec.epochs));
    let mut sums: Vec<(&'static str, f64)> = Vec::new();
    let mut steps = 0usize;
    let mut lr = 0.0;
    for batch in batches {
        lr = task
            .lr_override(epoch)
            .unwrap_or_else(|| spec.optim.lr_at(epoch, opt.steps as usize));
        let sl = task.loss(model, batch, epoch, &mut rng)?;
        let v = sl.loss.double_value(&[]);
        if !v.is_finite() || sl.terms.iter().any(|(_, t)| !t.is_finite()) {
            bar.abandon();
            let kept = match run.read_state()? {
                Some(s) => format!("the last good checkpoint is {}", s.checkpoint),
                None => "no epoch had finished, so there is no checkpoint".into(),
            };
            bail!(
                "{label}: non-finite loss at epoch {} step {} ({:?}); stopping — {kept}. Lower the learning rate or λ.",
                epoch + 1,
                steps + 1,
                sl.terms
            );
        }
        opt.zero_grad();
        sl.loss.backward();
        opt.clip();
        opt.step(lr);
        if sums.is_empty() {
            sums = sl.terms.iter().map(|(k, _)| (*k, 0.0)).collect();
        }
        for (s, (_, t)) in sums.iter_mut().zip(&sl.terms) {
            s.1 += t;
        }
        steps += 1;
        bar.inc(1);
        let terms: Vec<String> = sl
            .terms
            .iter()
            .map(|(k, t)| format!("{k} {t:.4}"))
            .collect();
        bar.set_message(format!("{} lr {lr:.2e}", terms.join(" ")));
    }
    bar.finish_and_clear();
    let means = sums
        .into_iter()
        .map(|(k, s)| (k, s / steps.max(1) as f64))
        .collect();
    Ok(EpochStats {
        means,
        steps,
        lr,
        wall_s: te.elapsed().as_secs_f64(),
    })
}

/// Makes a finished epoch durable, in the order that keeps the folder
/// consistent at every point: checkpoint, log line, `state.json`; then the
/// final model (and a finished state) after the last epoch.
#[allow(clippy::too_many_arguments)]
fn record_epoch<T: Task>(
    run: &RunDir,
    model: &mut RetrievalModel,
    task: &T,
    opt: &Optimizer,
    spec: &FitSpec,
    epoch: usize,
    stats: &EpochStats,
    val: Option<&Validation>,
    label: &str,
) -> Result<()> {
    let mut rec = json!({
        "epoch": epoch,
        "steps": stats.steps,
        "global_step": opt.steps,
        "lr": stats.lr,
        "wall_s": stats.wall_s,
    });
    for (k, m) in &stats.means {
        rec[*k] = json!(m);
    }
    let prev_state = run.read_state()?;
    let previous = prev_state.as_ref().and_then(|s| s.best.clone());
    let prev_alt = prev_state.map(|s| s.alt_best).unwrap_or_default();
    let mut alt_best = prev_alt.clone();
    let mut best = previous.clone();
    if let Some(v) = val {
        for (k, t) in &v.terms {
            rec[format!("val_{k}")] = json!(t);
        }
        rec["val_score"] = json!(v.score);
        if previous.as_ref().is_none_or(|b| v.score > b.score) {
            // Written before the state that names it (a new file per
            // epoch), so an interruption never leaves a state pointing at
            // other weights.
            let p = run.best_path(epoch);
            epirank_model::weights::save_atomic(&model.vs, &p)?;
            best = Some(Best {
                epoch,
                score: v.score,
                weights: rel(&run.dir, &p),
            });
        }
        for &(name, score) in &v.alt {
            if alt_best.get(name).is_none_or(|b| score > b.score) {
                let p = run.alt_best_path(name, epoch);
                epirank_model::weights::save_atomic(&model.vs, &p)?;
                alt_best.insert(
                    name.to_string(),
                    Best {
                        epoch,
                        score,
                        weights: rel(&run.dir, &p),
                    },
                );
            }
        }
    }
    let ck = run.ckpt(epoch);
    epirank_model::weights::write_named_atomic(&opt.checkpoint_tensors(), &ck)?;
    run.append_log(&rec)?;
    let png =
        crate::curves::learning_curves_png(&run.log()?, label, best.as_ref().map(|b| b.epoch))?;
    write_atomic(&run.dir.join(CURVES), &png)?;
    let finished = epoch + 1 == spec.epochs;
    run.write_state(&State {
        epochs_done: epoch + 1,
        checkpoint: rel(&run.dir, &ck),
        finished: false,
        best: best.clone(),
        alt_best: alt_best.clone(),
    })?;
    // Keep the last two checkpoints and the best validated weights.
    if epoch >= 2 {
        std::fs::remove_file(run.ckpt(epoch - 2)).ok();
    }
    if let (Some(old), Some(new)) = (&previous, &best) {
        if old.weights != new.weights {
            std::fs::remove_file(run.dir.join(&old.weights)).ok();
        }
    }
    for (name, old) in &prev_alt {
        if alt_best
            .get(name)
            .is_some_and(|new| new.weights != old.weights)
        {
            std::fs::remove_file(run.dir.join(&old.weights)).ok();
        }
    }
    let val_text = val.map_or(String::new(), |v| {
        let t: Vec<String> = v.terms.iter().map(|(k, t)| format!("{k} {t:.4}")).collect();
        format!("; val {}", t.join(", "))
    });
    emit(&format!(
        "{label} epoch {}/{}: {}{val_text} ({:.0} s)\n",
        epoch + 1,
        spec.epochs,
        stats
            .means
            .iter()
            .map(|(k, m)| format!("{k} {m:.4}"))
            .collect::<Vec<_>>()
            .join(", "),
        stats.wall_s
    ));
    if finished {
        save_final(run, model, task, spec, best.as_ref(), &alt_best)?;
        run.write_state(&State {
            epochs_done: epoch + 1,
            checkpoint: rel(&run.dir, &ck),
            finished: true,
            best,
            alt_best,
        })?;
    }
    Ok(())
}

/// Writes `model.safetensors`: the best validated epoch's weights when the
/// task validates (loaded into `model` too), else the current ones; first
/// `model-<name>.safetensors` for each alternative selection.
fn save_final<T: Task>(
    run: &RunDir,
    model: &mut RetrievalModel,
    task: &T,
    spec: &FitSpec,
    best: Option<&Best>,
    alt_best: &BTreeMap<String, Best>,
) -> Result<()> {
    let log = run.log()?;
    let line = |epoch: usize| {
        log.iter()
            .find(|r| r["epoch"].as_u64() == Some(epoch as u64))
    };
    // The score each model ranks by, where the task says (omitted if not).
    let with_ranks_by = |mut extra: Value, r: Option<Value>| {
        if let Some(r) = r {
            extra["ranks_by"] = r;
        }
        extra
    };
    for (name, b) in alt_best {
        let p = run.dir.join(&b.weights);
        load_strict(&mut model.vs, &p, "", &LoadOptions::default())
            .with_context(|| format!("loading the best {name} epoch from {}", p.display()))?;
        let selected = json!({"epoch": b.epoch, "score": b.score, "selection": name});
        let extra = json!({"run": run.dir, "epochs": spec.epochs, "selected": selected});
        model.save(
            &run.alt_model_path(name),
            with_ranks_by(extra, task.ranks_by(Some(name), line(b.epoch))),
        )?;
    }
    if let Some(b) = best {
        let p = run.dir.join(&b.weights);
        load_strict(&mut model.vs, &p, "", &LoadOptions::default())
            .with_context(|| format!("loading the best validated epoch from {}", p.display()))?;
    }
    let selected = best.map(|b| json!({"epoch": b.epoch, "score": b.score}));
    let ranks_by = task.ranks_by(None, best.and_then(|b| line(b.epoch)));
    let extra = json!({"run": run.dir, "epochs": spec.epochs, "selected": selected, "log": log});
    model.save(&run.model_path(), with_ranks_by(extra, ranks_by))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::Rule;
    use epirank_model::model::ModelConfig;
    use tch::nn::Module;
    use tch::{Device, Kind};

    /// Regression of the global head on fixed random features; an optional
    /// NaN at a chosen epoch.
    struct Toy {
        x: Tensor,
        y: Tensor,
        nan_at: Option<usize>,
        /// Scripted validation score of each epoch (None: no validation).
        val_scores: Option<Vec<f64>>,
        epoch: usize,
    }

    impl Task for Toy {
        type Batch = Vec<i64>;
        fn validate(&mut self, _m: &RetrievalModel) -> Result<Option<Validation>> {
            Ok(self.val_scores.as_ref().map(|v| Validation {
                terms: vec![("score", v[self.epoch])],
                score: v[self.epoch],
                alt: vec![("alt", -v[self.epoch])],
            }))
        }
        /// Echoes what it was given: which selection, and the val score of
        /// the log line (the selected epoch's).
        fn ranks_by(&self, selection: Option<&str>, rec: Option<&Value>) -> Option<Value> {
            Some(json!({"selection": selection, "val_score": rec.map(|r| r["val_score"].clone())}))
        }
        fn batches(&mut self, e: usize, rng: &mut ChaCha8Rng) -> Result<Vec<Vec<i64>>> {
            use rand::seq::SliceRandom;
            self.epoch = e;
            let mut ix: Vec<i64> = (0..16).collect();
            ix.shuffle(rng);
            Ok(ix.chunks(4).map(|c| c.to_vec()).collect())
        }
        fn loss(
            &mut self,
            m: &RetrievalModel,
            b: Vec<i64>,
            epoch: usize,
            _rng: &mut ChaCha8Rng,
        ) -> Result<StepLoss> {
            let ix = Tensor::from_slice(&b);
            let d = m.remap.forward(&self.x.index_select(0, &ix));
            let mut loss = (d - self.y.index_select(0, &ix))
                .pow_tensor_scalar(2)
                .mean(Kind::Float);
            if self.nan_at == Some(epoch) {
                loss *= f64::NAN;
            }
            let v = loss.double_value(&[]);
            Ok(StepLoss {
                loss,
                terms: vec![("mse", v)],
            })
        }
    }

    fn toy(nan_at: Option<usize>) -> Toy {
        tch::manual_seed(7);
        Toy {
            x: Tensor::randn([16, 320], (Kind::Float, Device::Cpu)),
            y: Tensor::randn([16, 128], (Kind::Float, Device::Cpu)),
            nan_at,
            val_scores: None,
            epoch: 0,
        }
    }

    #[test]
    fn the_model_is_the_best_validated_epoch_across_a_resume() {
        let _g = crate::TORCH_RNG.lock();
        let dir = tempfile::tempdir().unwrap();
        let cfg = json!({"what": "toy-val"});
        let scores = vec![1.0, 5.0, 3.0, 5.0, 4.0];
        let with_val = || Toy {
            val_scores: Some(scores.clone()),
            ..toy(None)
        };
        // The weights after epoch index 1 (the first with the top score):
        // the first two epochs of the same run without validation.
        let mut m = model();
        let two = dir.path().join("two");
        fit(
            &RunDir::open(&two, &json!({"what": "two"})).unwrap(),
            &mut m,
            &mut toy(None),
            &spec(2, None),
            "two",
        )
        .unwrap();
        let best_w = remap_w(&m);
        // Interrupted after 3 epochs, resumed by a fresh process.
        let run = dir.path().join("run");
        let mut m = model();
        fit(
            &RunDir::open(&run, &cfg).unwrap(),
            &mut m,
            &mut with_val(),
            &spec(5, Some(3)),
            "v",
        )
        .unwrap();
        let mut m = model();
        fit(
            &RunDir::open(&run, &cfg).unwrap(),
            &mut m,
            &mut with_val(),
            &spec(5, None),
            "v",
        )
        .unwrap();
        let diff = |a: &Tensor| (a - &best_w).abs().max().double_value(&[]);
        assert_eq!(diff(&remap_w(&m)), 0.0, "in memory");
        let rd = RunDir::open(&run, &cfg).unwrap();
        let best = rd.best().unwrap().unwrap();
        assert_eq!((best.epoch, best.score), (1, 5.0));
        let log = rd.log().unwrap();
        assert_eq!(log.len(), 5);
        assert_eq!(log[2]["val_score"].as_f64(), Some(3.0));
        // Only the best validated weights are kept beside the last checkpoints.
        let bests: Vec<_> = std::fs::read_dir(run.join("ckpt"))
            .unwrap()
            .filter_map(|e| {
                let n = e.unwrap().file_name().to_string_lossy().into_owned();
                n.starts_with("best-").then_some(n)
            })
            .collect();
        let mut bests = bests;
        bests.sort();
        assert_eq!(
            bests,
            vec![
                "best-alt-epoch-0000.safetensors".to_string(),
                "best-epoch-0001.safetensors".to_string()
            ]
        );
        // The alternative selection (scripted −score: best at epoch 0) kept
        // its own epoch across the resume, as model-alt.safetensors.
        assert_eq!(rd.alt_best("alt").unwrap().unwrap().epoch, 0);
        let mut one = model();
        fit(
            &RunDir::open(&dir.path().join("one"), &json!({"what": "one"})).unwrap(),
            &mut one,
            &mut toy(None),
            &spec(1, None),
            "one",
        )
        .unwrap();
        let mut alt = model();
        epirank_model::weights::load_strict(
            &mut alt.vs,
            &rd.alt_model_path("alt"),
            "",
            &LoadOptions::default(),
        )
        .unwrap();
        let d1 = (remap_w(&alt) - remap_w(&one))
            .abs()
            .max()
            .double_value(&[]);
        assert_eq!(d1, 0.0, "model-alt.safetensors");
        // The saved model, and a finished run opened again, are that epoch.
        let mut saved = model();
        epirank_model::weights::load_strict(
            &mut saved.vs,
            &rd.model_path(),
            "",
            &LoadOptions::default(),
        )
        .unwrap();
        assert_eq!(diff(&remap_w(&saved)), 0.0, "model.safetensors");
        // Each model's sidecar records what the task says it ranks by,
        // from its own selected epoch's log line.
        let ranks_by = |p: &Path| {
            let side = epirank_model::model::sidecar_path(p);
            let v: Value = serde_json::from_str(&std::fs::read_to_string(side).unwrap()).unwrap();
            v["extra"]["ranks_by"].clone()
        };
        assert_eq!(
            ranks_by(&rd.model_path()),
            json!({"selection": null, "val_score": 5.0})
        );
        assert_eq!(
            ranks_by(&rd.alt_model_path("alt")),
            json!({"selection": "alt", "val_score": 1.0})
        );
        let mut again = model();
        let o = fit(&rd, &mut again, &mut with_val(), &spec(5, None), "v").unwrap();
        assert!(o.finished);
        assert_eq!(diff(&remap_w(&again)), 0.0, "reopened finished run");
    }

    fn spec(epochs: usize, stop_after: Option<usize>) -> FitSpec {
        FitSpec {
            epochs,
            seed: 3,
            optim: OptimSpec {
                rule: Rule::ADAM,
                lr: 1e-3,
                weight_decay: 0.0,
                warmup_steps: 3,
                decay_every: 2,
                gamma: 0.5,
                smooth_decay: false,
                clip_norm: Some(1.0),
            },
            trainable: vec!["remap.".into()],
            stop_after,
        }
    }

    fn model() -> RetrievalModel {
        tch::manual_seed(11);
        RetrievalModel::new(ModelConfig::default(), Device::Cpu)
    }

    fn remap_w(m: &RetrievalModel) -> Tensor {
        m.vs.variables()["remap.weight"].copy()
    }

    #[test]
    fn resumed_run_equals_uninterrupted_run() {
        let _g = crate::TORCH_RNG.lock();
        let dir = tempfile::tempdir().unwrap();
        let cfg = json!({"what": "toy"});
        // Uninterrupted.
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        let mut m = model();
        fit(
            &RunDir::open(&a, &cfg).unwrap(),
            &mut m,
            &mut toy(None),
            &spec(5, None),
            "a",
        )
        .unwrap();
        let straight = remap_w(&m);
        // Interrupted after 2 epochs, then re-run on the same folder by a
        // fresh process (a fresh model).
        let mut m = model();
        let o = fit(
            &RunDir::open(&b, &cfg).unwrap(),
            &mut m,
            &mut toy(None),
            &spec(5, Some(2)),
            "b",
        )
        .unwrap();
        assert!(!o.finished);
        assert!(!RunDir::open(&b, &cfg).unwrap().finished());
        let mut m = model();
        let o = fit(
            &RunDir::open(&b, &cfg).unwrap(),
            &mut m,
            &mut toy(None),
            &spec(5, None),
            "b",
        )
        .unwrap();
        assert_eq!((o.resumed_from, o.finished), (2, true));
        assert_eq!((remap_w(&m) - &straight).abs().max().double_value(&[]), 0.0);
        // The log has one record per epoch, the same as the straight run's
        // except for times.
        let strip = |v: Vec<Value>| -> Vec<Value> {
            v.into_iter()
                .map(|mut r| {
                    r.as_object_mut().unwrap().remove("wall_s");
                    r
                })
                .collect()
        };
        let (la, lb) = (
            strip(RunDir::open(&a, &cfg).unwrap().log().unwrap()),
            strip(RunDir::open(&b, &cfg).unwrap().log().unwrap()),
        );
        assert_eq!(la.len(), 5);
        assert_eq!(la, lb);
        // A finished run is loaded, not retrained; the final model loads.
        let mut m = model();
        let o = fit(
            &RunDir::open(&b, &cfg).unwrap(),
            &mut m,
            &mut toy(None),
            &spec(5, None),
            "b",
        )
        .unwrap();
        assert_eq!(o.resumed_from, 5);
        assert_eq!((remap_w(&m) - &straight).abs().max().double_value(&[]), 0.0);
        let fin = RetrievalModel::load(&b.join("model.safetensors"), Device::Cpu).unwrap();
        assert_eq!(
            (remap_w(&fin) - &straight).abs().max().double_value(&[]),
            0.0
        );
        // Old checkpoints are pruned to the last two.
        assert_eq!(std::fs::read_dir(b.join("ckpt")).unwrap().count(), 2);
    }

    #[test]
    fn other_config_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        RunDir::open(dir.path(), &json!({"lr": 1, "seed": 0})).unwrap();
        let err = RunDir::open(dir.path(), &json!({"lr": 2, "seed": 0}))
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("lr") && !err.contains("seed"), "{err}");
    }

    #[test]
    fn nan_stops_and_keeps_the_last_good_checkpoint() {
        let _g = crate::TORCH_RNG.lock();
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::open(dir.path(), &json!({})).unwrap();
        let mut m = model();
        let err = fit(&run, &mut m, &mut toy(Some(2)), &spec(5, None), "nan")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("non-finite") && err.contains("epoch 3") && err.contains("epoch-0001"),
            "{err}"
        );
        assert_eq!(run.log().unwrap().len(), 2);
        assert!(!run.finished());
        // The checkpoint of epoch 2 is there and a re-run resumes from it
        // (and stops at the same NaN).
        assert!(dir.path().join("ckpt/epoch-0001.safetensors").is_file());
        let err = fit(&run, &mut model(), &mut toy(Some(2)), &spec(5, None), "nan")
            .unwrap_err()
            .to_string();
        assert!(err.contains("epoch 3"), "{err}");
    }

    /// Hostile run folders (issue #15): `config.json`, `state.json` and
    /// `log.jsonl` of an interrupted run replaced by arbitrary bytes, by
    /// edits of the valid file, or (`state.json`) by valid JSON naming
    /// files outside the run or epochs that cannot be. Resuming must
    /// return an error naming the file, or finish; never panic, and never
    /// read, write or delete a file outside the run folder.
    mod hostile {
        use super::*;
        use crate::fuzz_support;
        use proptest::prelude::*;

        const FILES: [&str; 3] = ["config.json", "state.json", "log.jsonl"];

        /// The toy task with a validation score per epoch (so the run has
        /// a best and an alternative selection).
        fn validated_toy() -> Toy {
            Toy {
                val_scores: Some(vec![1.0, 2.0, 3.0]),
                ..toy(None)
            }
        }

        /// A run of 3 epochs with validation interrupted after 2, in
        /// `root/run`, beside a valid checkpoint `root/outside.safetensors`
        /// that a hostile path could name.
        fn interrupted(root: &Path) -> PathBuf {
            let run = root.join("run");
            let mut t = validated_toy();
            let rd = RunDir::open(&run, &json!({"what": "hostile"})).unwrap();
            fit(&rd, &mut model(), &mut t, &spec(3, Some(2)), "h").unwrap();
            std::fs::copy(
                run.join("ckpt/epoch-0001.safetensors"),
                root.join("outside.safetensors"),
            )
            .unwrap();
            run
        }

        /// Paths and numbers a hostile `state.json` might hold.
        fn hostile_value(i: usize) -> Value {
            let v = [
                json!("/etc/passwd"),
                json!("../outside.safetensors"),
                json!("ckpt/../../outside.safetensors"),
                json!(""),
                json!("ckpt/epoch-0000.safetensors"),
                json!("ckpt/best-epoch-0001.safetensors"),
                json!(0),
                json!(1),
                json!(2),
                json!(99),
                json!(u64::MAX),
                json!(-1),
                json!(1e300),
                json!(null),
                json!({"epoch": 0, "score": 1.0, "weights": "../outside.safetensors"}),
            ];
            v[i % v.len()].clone()
        }

        /// Sets `field` (a key of the state, of its best, or an alternative
        /// selection's name) of a valid state to a hostile value.
        fn edit_state(text: &str, field: usize, value: usize) -> String {
            let mut st: Value = serde_json::from_str(text).unwrap();
            let v = hostile_value(value);
            match field % 7 {
                0 => st["checkpoint"] = v,
                1 => st["epochs_done"] = v,
                2 => st["best"]["weights"] = v,
                3 => st["best"]["epoch"] = v,
                4 => st["alt_best"]["alt"]["weights"] = v,
                5 => st["alt_best"]["alt"]["epoch"] = v,
                _ => {
                    let alt = st["alt_best"]["alt"].take();
                    let name = v.as_str().unwrap_or("../../x").to_string();
                    st["alt_best"] = Value::Object([(name, alt)].into_iter().collect());
                }
            }
            st.to_string()
        }

        /// Byte edits of a valid file: flips, JSON punctuation, deletions,
        /// truncation.
        fn edit_bytes(mut b: Vec<u8>, edits: &[(usize, u8, u8)]) -> Vec<u8> {
            for &(at, op, byte) in edits {
                if b.is_empty() {
                    break;
                }
                let i = at % b.len();
                match op % 4 {
                    0 => b[i] = byte,
                    1 => b.insert(i, b"{}[]\",:0-e"[byte as usize % 10]),
                    2 => {
                        b.remove(i);
                    }
                    _ => b.truncate(i),
                }
            }
            b
        }

        fn listing(root: &Path) -> Vec<(String, u64)> {
            let mut v: Vec<_> = std::fs::read_dir(root)
                .unwrap()
                .map(|e| {
                    let e = e.unwrap();
                    (
                        e.file_name().to_string_lossy().into_owned(),
                        e.metadata().unwrap().len(),
                    )
                })
                .collect();
            v.sort();
            v
        }

        /// One case: `file` of the interrupted run replaced by `bytes`.
        fn case(file: usize, bytes: impl FnOnce(&[u8]) -> Vec<u8>) {
            let _g = crate::TORCH_RNG.lock();
            let root = tempfile::tempdir().unwrap();
            let run = interrupted(root.path());
            let name = FILES[file % FILES.len()];
            let valid = std::fs::read(run.join(name)).unwrap();
            std::fs::write(run.join(name), bytes(&valid)).unwrap();
            let before = listing(root.path());
            let outside = std::fs::read(root.path().join("outside.safetensors")).unwrap();
            let mut t = validated_toy();
            let r = RunDir::open(&run, &json!({"what": "hostile"}))
                .and_then(|rd| fit(&rd, &mut model(), &mut t, &spec(3, None), "h").map(|_| rd));
            match r {
                Ok(rd) => assert!(rd.finished(), "{name}: Ok but not finished"),
                Err(e) => {
                    let e = format!("{e:#}");
                    assert!(
                        FILES.iter().any(|f| e.contains(f)) || e.contains(".safetensors"),
                        "{name}: the error names no file: {e}"
                    );
                }
            }
            assert_eq!(
                listing(root.path()),
                before,
                "{name}: files outside the run changed"
            );
            assert_eq!(
                std::fs::read(root.path().join("outside.safetensors")).unwrap(),
                outside
            );
        }

        fn cases(long: bool) -> ProptestConfig {
            fuzz_support::config(long, 24)
        }

        proptest! {
            #![proptest_config(cases(false))]
            #[test]
            fn run_folders_survive_hostile_files(file in 0usize..3, random in prop::collection::vec(any::<u8>(), 0..128), edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..5), field in 0usize..7, value in 0usize..15) {
                case(file, |_| random.clone());
                case(file, |v| edit_bytes(v.to_vec(), &edits));
                case(1, |v| edit_state(std::str::from_utf8(v).unwrap(), field, value).into_bytes());
            }
        }

        proptest! {
            #![proptest_config(cases(true))]
            #[test]
            #[ignore = "the long fuzz run: cargo test --release -p epirank-train --lib hostile -- --ignored"]
            fn run_folders_survive_hostile_files_long(file in 0usize..3, random in prop::collection::vec(any::<u8>(), 0..1024), edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..5), field in 0usize..7, value in 0usize..15) {
                case(file, |_| random.clone());
                case(file, |v| edit_bytes(v.to_vec(), &edits));
                case(1, |v| edit_state(std::str::from_utf8(v).unwrap(), field, value).into_bytes());
            }
        }

        /// The hostile paths the structure-aware cases draw, each refused
        /// by name (a regression check that does not depend on the draw).
        #[test]
        fn state_naming_files_outside_the_run_is_refused() {
            for (field, value) in [
                (0, 0),
                (0, 1),
                (0, 2),
                (2, 1),
                (4, 2),
                (6, 1),
                (1, 10),
                (3, 9),
            ] {
                let _g = crate::TORCH_RNG.lock();
                let root = tempfile::tempdir().unwrap();
                let run = interrupted(root.path());
                let text = std::fs::read_to_string(run.join("state.json")).unwrap();
                std::fs::write(run.join("state.json"), edit_state(&text, field, value)).unwrap();
                let rd = RunDir::open(&run, &json!({"what": "hostile"})).unwrap();
                let mut t = validated_toy();
                let e = format!(
                    "{:#}",
                    fit(&rd, &mut model(), &mut t, &spec(3, None), "h").unwrap_err()
                );
                assert!(e.contains("state.json"), "field {field} value {value}: {e}");
            }
        }
    }
}
