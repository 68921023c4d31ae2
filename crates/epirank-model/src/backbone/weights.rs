//! Strict loading of a safetensors checkpoint into a [`tch::nn::VarStore`].
//!
//! `tch`'s own `VarStore::load` / `read_safetensors` fail on a missing tensor but
//! silently ignore extra ones and report a shape mismatch as an opaque libtorch
//! error. A checkpoint with a renamed layer then loads "fine" and gives a model
//! that is half random (STYLE.md §5). [`load_safetensors_strict`] refuses that:
//! every variable of the store must be in the file, every tensor of the file
//! must be a variable, and shapes must agree — each failure names the tensor.
//!
//! BatchNorm running statistics are loaded too: `tch::nn::batch_norm2d`
//! registers `running_mean` / `running_var` as non-trainable variables of the
//! store, so they take part in the same checks. PyTorch's
//! `num_batches_tracked` counters have no counterpart in tch and are skipped
//! by default ([`LoadOptions::skip_num_batches_tracked`]).

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use tch::{nn::VarStore, TchError, Tensor};

/// How many names an error message lists before saying "and N more".
const MAX_NAMES_SHOWN: usize = 8;

/// Suffix of PyTorch's BatchNorm step counter, a buffer tch does not have.
pub const NUM_BATCHES_TRACKED: &str = "num_batches_tracked";

/// Errors from [`load_safetensors_strict`]; each names the file and the tensors at fault.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// The file could not be read or is not a valid safetensors file.
    #[error("cannot read weights {path}: {source}. If these are the pretrained backbone weights, run `bash scripts/setup.sh` to (re)create them")]
    Read {
        /// The checkpoint path.
        path: PathBuf,
        /// The underlying tch / safetensors error.
        #[source]
        source: TchError,
    },
    /// Variables of the model with no tensor in the file.
    #[error("{path}: {} tensor(s) the model needs are missing from the file: {}. Is this checkpoint for a different architecture?", names.len(), list(names))]
    Missing {
        /// The checkpoint path.
        path: PathBuf,
        /// Sorted variable names (e.g. `layer1.0.conv1.weight`).
        names: Vec<String>,
    },
    /// Tensors in the file that the model does not have.
    #[error("{path}: {} tensor(s) in the file are not part of the model: {}. Skip a prefix with LoadOptions::skip_prefix if they are not needed (e.g. the classifier `fc.`)", names.len(), list(names))]
    Unexpected {
        /// The checkpoint path.
        path: PathBuf,
        /// Sorted tensor names.
        names: Vec<String>,
    },
    /// A tensor whose shape differs from the model's variable.
    #[error("{path}: tensor `{name}` has shape {found:?} in the file but the model expects {expected:?}")]
    Shape {
        /// The checkpoint path.
        path: PathBuf,
        /// The tensor name.
        name: String,
        /// Shape of the model's variable.
        expected: Vec<i64>,
        /// Shape of the tensor in the file.
        found: Vec<i64>,
    },
    /// Copying a tensor into the variable failed (e.g. a dtype libtorch cannot convert).
    #[error("{path}: cannot copy tensor `{name}` into the model: {source}")]
    Copy {
        /// The checkpoint path.
        path: PathBuf,
        /// The tensor name.
        name: String,
        /// The underlying libtorch error.
        #[source]
        source: TchError,
    },
}

fn list(names: &[String]) -> String {
    let shown: Vec<&str> = names
        .iter()
        .take(MAX_NAMES_SHOWN)
        .map(String::as_str)
        .collect();
    let mut s = format!("`{}`", shown.join("`, `"));
    if names.len() > MAX_NAMES_SHOWN {
        s.push_str(&format!(" and {} more", names.len() - MAX_NAMES_SHOWN));
    }
    s
}

/// What [`load_safetensors_strict`] may leave out. The default skips only
/// PyTorch's `num_batches_tracked` buffers.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Name prefixes exempt from all checks, on both sides: a model variable
    /// under such a prefix keeps its initial value, a file tensor under it is
    /// ignored (e.g. `"fc."` / `"_fc."` when the ImageNet classifier is not used).
    pub skip_prefixes: Vec<String>,
    /// Ignore file tensors whose name ends in [`NUM_BATCHES_TRACKED`].
    pub skip_num_batches_tracked: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            skip_prefixes: Vec::new(),
            skip_num_batches_tracked: true,
        }
    }
}

impl LoadOptions {
    /// Adds a prefix to [`LoadOptions::skip_prefixes`].
    pub fn skip_prefix(mut self, prefix: impl Into<String>) -> Self {
        self.skip_prefixes.push(prefix.into());
        self
    }

    fn skips(&self, name: &str) -> bool {
        self.skip_prefixes
            .iter()
            .any(|p| name.starts_with(p.as_str()))
    }
}

/// What a successful [`load_safetensors_strict`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadReport {
    /// Number of variables overwritten from the file.
    pub loaded: usize,
    /// Names (file or model side) that the options exempted, sorted.
    pub skipped: Vec<String>,
}

/// Loads the safetensors file at `path` into every variable of `vs`
/// (trainable or not, BatchNorm running stats included), converting dtype and
/// device as needed. Nothing is written unless all checks pass.
///
/// Fails with [`WeightsError::Missing`], [`WeightsError::Unexpected`] or
/// [`WeightsError::Shape`] naming the tensors at fault.
pub fn load_safetensors_strict(
    vs: &VarStore,
    path: impl AsRef<Path>,
    opts: &LoadOptions,
) -> Result<LoadReport, WeightsError> {
    let path = path.as_ref();
    let file: HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .map_err(|source| WeightsError::Read {
            path: path.to_owned(),
            source,
        })?
        .into_iter()
        .collect();
    load_tensors_strict(vs, file, path, opts)
}

/// Like [`load_safetensors_strict`] for tensors already in memory; `origin`
/// only names the source in error messages.
pub fn load_tensors_strict(
    vs: &VarStore,
    tensors: HashMap<String, Tensor>,
    origin: &Path,
    opts: &LoadOptions,
) -> Result<LoadReport, WeightsError> {
    let vars = vs.variables();
    let mut skipped = BTreeSet::new();
    let mut missing = Vec::new();
    for name in vars.keys() {
        if opts.skips(name) {
            skipped.insert(name.clone());
        } else if !tensors.contains_key(name) {
            missing.push(name.clone());
        }
    }
    let mut unexpected = Vec::new();
    for name in tensors.keys() {
        let counter = opts.skip_num_batches_tracked && name.ends_with(NUM_BATCHES_TRACKED);
        if opts.skips(name) || counter {
            skipped.insert(name.clone());
        } else if !vars.contains_key(name) {
            unexpected.push(name.clone());
        }
    }
    missing.sort();
    unexpected.sort();
    if !missing.is_empty() {
        return Err(WeightsError::Missing {
            path: origin.to_owned(),
            names: missing,
        });
    }
    if !unexpected.is_empty() {
        return Err(WeightsError::Unexpected {
            path: origin.to_owned(),
            names: unexpected,
        });
    }
    let mut todo: Vec<(&String, &Tensor, &Tensor)> = Vec::new();
    for (name, var) in vars.iter().filter(|(n, _)| !opts.skips(n)) {
        // Presence was checked above.
        let Some(src) = tensors.get(name) else {
            continue;
        };
        if var.size() != src.size() {
            return Err(WeightsError::Shape {
                path: origin.to_owned(),
                name: name.clone(),
                expected: var.size(),
                found: src.size(),
            });
        }
        todo.push((name, var, src));
    }
    tch::no_grad(|| {
        for (name, var, src) in &todo {
            let mut dst = var.shallow_clone();
            dst.f_copy_(src).map_err(|source| WeightsError::Copy {
                path: origin.to_owned(),
                name: (*name).clone(),
                source,
            })?;
        }
        Ok::<(), WeightsError>(())
    })?;
    Ok(LoadReport {
        loaded: todo.len(),
        skipped: skipped.into_iter().collect(),
    })
}
