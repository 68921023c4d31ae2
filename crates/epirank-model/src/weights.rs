//! Strict weight loading and atomic saving (DESIGN.md, "Checkpoints";
//! STYLE.md §5).
//!
//! `tch`'s own `VarStore::load` / `read_safetensors` fail on a missing tensor
//! but silently ignore extra ones and report a shape mismatch as an opaque
//! libtorch error. A checkpoint with a renamed layer then loads "fine" and
//! gives a model that is half random. [`load_strict`] and
//! [`load_tensors_strict`] refuse that: every variable of the store must be
//! in the file, every tensor of the file must be a variable, and shapes must
//! agree — each failure names the tensors at fault. Nothing is half-loaded:
//! every check (dtype conversion included) passes before any variable is
//! overwritten.
//!
//! BatchNorm running statistics are loaded too: `tch::nn::batch_norm2d`
//! registers `running_mean` / `running_var` as non-trainable variables of the
//! store, so they take part in the same checks. PyTorch's
//! `num_batches_tracked` counters have no counterpart in tch and are skipped
//! by default ([`LoadOptions::skip_num_batches_tracked`]).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use tch::nn::VarStore;
use tch::Tensor;

/// How many names an error message lists before saying how many there are.
const MAX_NAMES_SHOWN: usize = 8;

/// Suffix of PyTorch's BatchNorm step counter, a buffer tch does not have.
pub const NUM_BATCHES_TRACKED: &str = "num_batches_tracked";

/// Errors of weight loading and saving; each names the file and the tensors at fault.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// The file could not be read or is not a valid safetensors file.
    #[error("{}: cannot read weights: {reason}. If these are the pretrained backbone weights, run `bash scripts/setup.sh` to (re)create them", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why (the tch / safetensors error).
        reason: String,
    },
    /// The model needs tensors the file lacks.
    #[error("{}: missing tensor{} {} (is this checkpoint for a different architecture?)", path.display(), plural(names), list(names))]
    Missing {
        /// The file.
        path: PathBuf,
        /// The missing variable names, sorted (e.g. `layer1.0.conv1.weight`).
        names: Vec<String>,
    },
    /// The file holds tensors the model does not have.
    #[error("{}: unexpected tensor{} {} (not part of this model; wrong checkpoint or architecture?). To ignore `{}`{}, pass a prefix to LoadOptions::skip_prefix (e.g. the classifier's `fc.`)", path.display(), plural(names), list(names), names.first().map_or("", String::as_str), if names.len() > 1 { " and the others" } else { "" })]
    Unexpected {
        /// The file.
        path: PathBuf,
        /// The unexpected names (as the model would name them), sorted.
        names: Vec<String>,
    },
    /// A tensor has the wrong shape.
    #[error("{}: tensor {name} has shape {found:?} in the file but {expected:?} in the model", path.display())]
    Shape {
        /// The file.
        path: PathBuf,
        /// Tensor name.
        name: String,
        /// Shape of the model's variable.
        expected: Vec<i64>,
        /// Shape of the tensor in the file.
        found: Vec<i64>,
    },
    /// Converting a tensor to its variable's dtype or device failed.
    #[error("{}: cannot copy tensor {name} into the model: {reason}", path.display())]
    Copy {
        /// The file.
        path: PathBuf,
        /// Tensor name.
        name: String,
        /// Why (the libtorch error).
        reason: String,
    },
    /// Writing failed.
    #[error("{}: {reason}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

fn plural(names: &[String]) -> &'static str {
    if names.len() > 1 {
        "s"
    } else {
        ""
    }
}

fn list(names: &[String]) -> String {
    let mut s = names
        .iter()
        .take(MAX_NAMES_SHOWN)
        .cloned()
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > MAX_NAMES_SHOWN {
        s += &format!(" … ({} in all)", names.len());
    }
    s
}

/// What [`load_strict`] / [`load_tensors_strict`] may leave out. The default
/// skips only PyTorch's `num_batches_tracked` buffers.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// File tensors whose name (as stored in the file, before any `prefix`
    /// of [`load_strict`]) starts with one of these are ignored, and the
    /// model variables they would have filled keep their initialisation
    /// (e.g. `"fc."` / `"_fc."` when the ImageNet classifier is not used).
    /// See [`LoadOptions::skip_prefix`].
    pub ignore_file_prefixes: Vec<String>,
    /// Model variables starting with one of these may be absent from the
    /// file and keep their initialisation (e.g. new heads on a pretrained
    /// backbone); when the file has them, they are loaded and checked.
    pub allow_missing_prefixes: Vec<String>,
    /// Ignore tensors whose name ends in [`NUM_BATCHES_TRACKED`], on both sides.
    pub skip_num_batches_tracked: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            ignore_file_prefixes: Vec::new(),
            allow_missing_prefixes: Vec::new(),
            skip_num_batches_tracked: true,
        }
    }
}

impl LoadOptions {
    /// Exempts a name prefix (in the file's names) from all checks, on both
    /// sides: adds it to [`LoadOptions::ignore_file_prefixes`].
    pub fn skip_prefix(mut self, prefix: impl Into<String>) -> Self {
        self.ignore_file_prefixes.push(prefix.into());
        self
    }

    /// Whether `name` is a `num_batches_tracked` counter that is skipped.
    fn skips_counter(&self, name: &str) -> bool {
        self.skip_num_batches_tracked && name.ends_with(NUM_BATCHES_TRACKED)
    }

    /// Whether a tensor named `name` in the file (before any prefix) is ignored.
    fn ignores(&self, name: &str) -> bool {
        self.skips_counter(name)
            || self
                .ignore_file_prefixes
                .iter()
                .any(|p| name.starts_with(p.as_str()))
    }
}

/// What a successful [`load_strict_report`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadReport {
    /// Number of variables overwritten from the file.
    pub loaded: usize,
    /// Names that the options exempted, sorted: file tensors that were
    /// ignored (with the load prefix prepended) and model variables left at
    /// their initial value.
    pub skipped: Vec<String>,
}

/// Reads every tensor of a safetensors file.
pub fn read_tensors(path: &Path) -> Result<BTreeMap<String, Tensor>, WeightsError> {
    Tensor::read_safetensors(path)
        .map(|v| v.into_iter().collect())
        .map_err(|e| WeightsError::Read {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
}

/// Loads `path` into `vs`, strictly (module docs). `prefix` is prepended to
/// the file's names before matching (e.g. `"backbone."`); pass `""` for none.
pub fn load_strict(
    vs: &mut VarStore,
    path: &Path,
    prefix: &str,
    opts: &LoadOptions,
) -> Result<(), WeightsError> {
    load_strict_report(vs, path, prefix, opts).map(drop)
}

/// [`load_strict`], returning what was loaded and what was skipped.
pub fn load_strict_report(
    vs: &mut VarStore,
    path: &Path,
    prefix: &str,
    opts: &LoadOptions,
) -> Result<LoadReport, WeightsError> {
    let file = read_tensors(path)?;
    load_checked(vs, &file, prefix, path, opts)
}

/// Loads named tensors into `vs`, strictly (module docs); `origin` names
/// their source in errors.
pub fn load_tensors_strict(
    vs: &mut VarStore,
    file: &BTreeMap<String, Tensor>,
    origin: &Path,
    opts: &LoadOptions,
) -> Result<(), WeightsError> {
    load_checked(vs, file, "", origin, opts).map(drop)
}

/// The loader behind [`load_strict_report`] and [`load_tensors_strict`]:
/// `file` holds the tensors under their names in the file, matched against
/// the variables of `vs` with `prefix` prepended.
fn load_checked(
    vs: &VarStore,
    file: &BTreeMap<String, Tensor>,
    prefix: &str,
    origin: &Path,
    opts: &LoadOptions,
) -> Result<LoadReport, WeightsError> {
    let path = || origin.to_path_buf();
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let mut skipped = BTreeSet::new();
    let mut kept: BTreeMap<String, &Tensor> = BTreeMap::new();
    for (name, t) in file {
        let name_in_model = format!("{prefix}{name}");
        if opts.ignores(name) {
            skipped.insert(name_in_model);
        } else {
            kept.insert(name_in_model, t);
        }
    }
    let mut missing = Vec::new();
    for name in vars.keys().filter(|n| !kept.contains_key(*n)) {
        // A variable under an ignored file prefix keeps its value too.
        let allowed = opts
            .allow_missing_prefixes
            .iter()
            .any(|p| name.starts_with(p.as_str()))
            || opts.skips_counter(name)
            || name.strip_prefix(prefix).is_some_and(|n| opts.ignores(n));
        if allowed {
            skipped.insert(name.clone());
        } else {
            missing.push(name.clone());
        }
    }
    if !missing.is_empty() {
        return Err(WeightsError::Missing {
            path: path(),
            names: missing,
        });
    }
    let unexpected: Vec<String> = kept
        .keys()
        .filter(|n| !vars.contains_key(*n))
        .cloned()
        .collect();
    if !unexpected.is_empty() {
        return Err(WeightsError::Unexpected {
            path: path(),
            names: unexpected,
        });
    }
    let mut todo = Vec::with_capacity(kept.len());
    for (name, src) in &kept {
        let var = &vars[name];
        if var.size() != src.size() {
            return Err(WeightsError::Shape {
                path: path(),
                name: name.clone(),
                expected: var.size(),
                found: src.size(),
            });
        }
        let copy_err = |e: tch::TchError| WeightsError::Copy {
            path: path(),
            name: name.clone(),
            reason: e.to_string(),
        };
        // The dtype conversion, the one that can fail, happens before any write.
        let converted = src.f_to_kind(var.kind()).map_err(copy_err)?;
        todo.push((name, var, converted));
    }
    tch::no_grad(|| {
        for (name, var, src) in &todo {
            var.shallow_clone()
                .f_copy_(src)
                .map_err(|e| WeightsError::Copy {
                    path: path(),
                    name: (*name).clone(),
                    reason: e.to_string(),
                })?;
        }
        Ok::<(), WeightsError>(())
    })?;
    Ok(LoadReport {
        loaded: todo.len(),
        skipped: skipped.into_iter().collect(),
    })
}

/// Saves every variable of `vs` (sorted by name) to a safetensors file,
/// atomically: a temporary file in the same directory is renamed over `path`.
pub fn save_atomic(vs: &VarStore, path: &Path) -> Result<(), WeightsError> {
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let named: Vec<(String, Tensor)> = vars
        .into_iter()
        .map(|(k, v)| (k, v.to_device(tch::Device::Cpu)))
        .collect();
    write_named_atomic(&named, path)
}

/// Writes named tensors to a safetensors file atomically.
pub fn write_named_atomic(named: &[(String, Tensor)], path: &Path) -> Result<(), WeightsError> {
    let err = |reason: String| WeightsError::Write {
        path: path.to_path_buf(),
        reason,
    };
    let named: Vec<(&str, Tensor)> = named
        .iter()
        .map(|(k, v)| (k.as_str(), v.contiguous()))
        .collect();
    epirank_fs::write_atomic_with(path, |tmp| {
        Tensor::write_safetensors(&named, tmp).map_err(std::io::Error::other)
    })
    .map_err(|e| err(e.source.to_string()))
}
