//! Strict weight loading and atomic saving (DESIGN.md, "Checkpoints";
//! STYLE.md §5): a missing or unexpected tensor is an error naming it, a
//! shape mismatch names both shapes. Nothing is half-loaded: every check
//! passes before any variable is overwritten.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use tch::nn::VarStore;
use tch::Tensor;

/// Errors of weight loading and saving.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// The file could not be read as safetensors.
    #[error("{}: {reason}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The model needs tensors the file lacks.
    #[error("{}: missing tensor{} {}", path.display(), if names.len() > 1 { "s" } else { "" }, list(names))]
    Missing {
        /// The file.
        path: PathBuf,
        /// The missing names.
        names: Vec<String>,
    },
    /// The file holds tensors the model does not have.
    #[error("{}: unexpected tensor{} {} (not part of this model; wrong checkpoint or architecture?)", path.display(), if names.len() > 1 { "s" } else { "" }, list(names))]
    Unexpected {
        /// The file.
        path: PathBuf,
        /// The unexpected names.
        names: Vec<String>,
    },
    /// A tensor has the wrong shape.
    #[error("{}: tensor {name} has shape {file:?} in the file but {model:?} in the model", path.display())]
    Shape {
        /// The file.
        path: PathBuf,
        /// Tensor name.
        name: String,
        /// Shape in the file.
        file: Vec<i64>,
        /// Shape in the model.
        model: Vec<i64>,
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

fn list(names: &[String]) -> String {
    const SHOWN: usize = 8;
    let mut s = names
        .iter()
        .take(SHOWN)
        .cloned()
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > SHOWN {
        s += &format!(" … ({} in all)", names.len());
    }
    s
}

/// What [`load_strict`] may skip.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// File tensors starting with one of these are ignored (e.g. a
    /// classifier head the model does not use).
    pub ignore_file_prefixes: Vec<String>,
    /// Model variables starting with one of these may be absent from the
    /// file and keep their initialisation (e.g. new heads on a pretrained
    /// backbone).
    pub allow_missing_prefixes: Vec<String>,
}

/// Names of tensors that carry no weights (BatchNorm's step counter).
fn is_bookkeeping(name: &str) -> bool {
    name.ends_with("num_batches_tracked")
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
    let file: BTreeMap<String, Tensor> = read_tensors(path)?
        .into_iter()
        .filter(|(k, _)| {
            !is_bookkeeping(k) && !opts.ignore_file_prefixes.iter().any(|p| k.starts_with(p))
        })
        .map(|(k, v)| (format!("{prefix}{k}"), v))
        .collect();
    load_tensors_strict(vs, &file, path, opts)
}

/// Loads named tensors into `vs`, strictly; `origin` names their source in errors.
pub fn load_tensors_strict(
    vs: &mut VarStore,
    file: &BTreeMap<String, Tensor>,
    origin: &Path,
    opts: &LoadOptions,
) -> Result<(), WeightsError> {
    let vars = vs.variables();
    let model: BTreeSet<&String> = vars.keys().filter(|k| !is_bookkeeping(k)).collect();
    let missing: Vec<String> = model
        .iter()
        .filter(|k| {
            !file.contains_key(k.as_str())
                && !opts.allow_missing_prefixes.iter().any(|p| k.starts_with(p))
        })
        .map(|k| k.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(WeightsError::Missing {
            path: origin.to_path_buf(),
            names: missing,
        });
    }
    let unexpected: Vec<String> = file
        .keys()
        .filter(|k| !vars.contains_key(k.as_str()))
        .cloned()
        .collect();
    if !unexpected.is_empty() {
        return Err(WeightsError::Unexpected {
            path: origin.to_path_buf(),
            names: unexpected,
        });
    }
    for (name, t) in file {
        let v = &vars[name];
        if v.size() != t.size() {
            return Err(WeightsError::Shape {
                path: origin.to_path_buf(),
                name: name.clone(),
                file: t.size(),
                model: v.size(),
            });
        }
    }
    tch::no_grad(|| {
        for (name, t) in file {
            let mut v = vars[name].shallow_clone();
            v.copy_(&t.to_kind(v.kind()).to_device(v.device()));
        }
    });
    Ok(())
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
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    let named: Vec<(&str, Tensor)> = named
        .iter()
        .map(|(k, v)| (k.as_str(), v.contiguous()))
        .collect();
    Tensor::write_safetensors(&named, &tmp).map_err(|e| err(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))
}
