//! Descriptor stores (DESIGN.md, "Formats"): a safetensors file holding
//! `global` `[N, D]` f32 (L2-normalised) and optionally `local`
//! `[N, s², C]` f32 or f16, plus a JSON sidecar `<store>.json`:
//!
//! ```text
//! {"format": "epirank-store", "version": 1, "manifest_hash": "<sha256 of the manifest>",
//!  "model_hash": "<sha256 of the checkpoint, or a pretrained model's name>",
//!  "image_size": 224, "grid": 7, "n": N, "dim": D}
//! ```
//!
//! A store used with another manifest or model than the one it was made
//! from is refused with a message saying which.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

/// Format tag of the sidecar.
pub const STORE_FORMAT: &str = "epirank-store";
/// Current sidecar version.
pub const STORE_VERSION: u32 = 1;

/// Errors reading or writing stores.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file is not a valid store or sidecar.
    #[error("{}: {reason}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The store was made from another manifest.
    #[error("{} was made from manifest {store}, but the manifest given is {given}: re-run `epirank extract` for this manifest", path.display())]
    ManifestMismatch {
        /// The store.
        path: PathBuf,
        /// Manifest hash recorded in the store.
        store: String,
        /// Hash of the manifest given.
        given: String,
    },
    /// The store was made by another model.
    #[error("{} was made by model {store}, but the model given is {given}: re-run `epirank extract` with this model", path.display())]
    ModelMismatch {
        /// The store.
        path: PathBuf,
        /// Model hash recorded in the store.
        store: String,
        /// Hash of the model given.
        given: String,
    },
}

type Result<T> = std::result::Result<T, StoreError>;

/// The sidecar of a store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoreMeta {
    /// Always [`STORE_FORMAT`].
    pub format: String,
    /// Always [`STORE_VERSION`].
    pub version: u32,
    /// SHA-256 of the manifest the store was extracted from.
    pub manifest_hash: String,
    /// SHA-256 of the model checkpoint (or a pretrained model's name).
    pub model_hash: String,
    /// Network input size in pixels.
    pub image_size: u32,
    /// Local feature grid size `s`.
    pub grid: u32,
    /// Number of images.
    pub n: usize,
    /// Global descriptor dimension.
    pub dim: usize,
}

/// Global descriptors of a store (local tokens are read by the model code).
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalDescriptors {
    /// `[n, dim]` row-major.
    pub data: Vec<f32>,
    /// Number of images.
    pub n: usize,
    /// Descriptor dimension.
    pub dim: usize,
    /// The sidecar.
    pub meta: StoreMeta,
}

/// Path of a store's sidecar: `<store>.json`.
pub fn sidecar_path(store: &Path) -> PathBuf {
    let mut s = store.as_os_str().to_owned();
    s.push(".json");
    PathBuf::from(s)
}

fn fmt_err(path: &Path, reason: impl Into<String>) -> StoreError {
    StoreError::Format {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Reads the sidecar of a store.
pub fn read_meta(store: &Path) -> Result<StoreMeta> {
    let side = sidecar_path(store);
    let text = std::fs::read_to_string(&side).map_err(|source| StoreError::Io {
        path: side.clone(),
        source,
    })?;
    let meta: StoreMeta = serde_json::from_str(&text)
        .map_err(|e| fmt_err(&side, format!("malformed sidecar: {e}")))?;
    if meta.format != STORE_FORMAT || meta.version != STORE_VERSION {
        return Err(fmt_err(
            &side,
            format!(
                "not an {STORE_FORMAT} v{STORE_VERSION} sidecar (format {:?}, version {})",
                meta.format, meta.version
            ),
        ));
    }
    Ok(meta)
}

/// Checks that a store belongs to a manifest (and, if given, a model).
pub fn check_store(
    store: &Path,
    meta: &StoreMeta,
    manifest_hash: &str,
    model_hash: Option<&str>,
) -> Result<()> {
    if meta.manifest_hash != manifest_hash {
        return Err(StoreError::ManifestMismatch {
            path: store.to_path_buf(),
            store: meta.manifest_hash.clone(),
            given: manifest_hash.to_string(),
        });
    }
    if let Some(m) = model_hash {
        if meta.model_hash != m {
            return Err(StoreError::ModelMismatch {
                path: store.to_path_buf(),
                store: meta.model_hash.clone(),
                given: m.to_string(),
            });
        }
    }
    Ok(())
}

/// Reads the `global` descriptors of a store and its sidecar.
pub fn read_global(store: &Path) -> Result<GlobalDescriptors> {
    let meta = read_meta(store)?;
    let bytes = std::fs::read(store).map_err(|source| StoreError::Io {
        path: store.to_path_buf(),
        source,
    })?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| fmt_err(store, format!("not a safetensors file: {e}")))?;
    let t = st
        .tensor("global")
        .map_err(|_| fmt_err(store, "no tensor named \"global\""))?;
    let shape = t.shape();
    if t.dtype() != Dtype::F32 || shape.len() != 2 {
        return Err(fmt_err(
            store,
            format!(
                "\"global\" must be f32 [N, D], found {:?} {:?}",
                t.dtype(),
                shape
            ),
        ));
    }
    let (n, dim) = (shape[0], shape[1]);
    if (n, dim) != (meta.n, meta.dim) {
        return Err(fmt_err(
            store,
            format!(
                "\"global\" is [{n}, {dim}] but the sidecar says [{}, {}]",
                meta.n, meta.dim
            ),
        ));
    }
    let data: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(fmt_err(
            store,
            format!(
                "\"global\" holds a non-finite value at row {}",
                i / dim.max(1)
            ),
        ));
    }
    Ok(GlobalDescriptors { data, n, dim, meta })
}

/// Writes a store with `global` `[n, dim]` (and optional f32 `local`
/// `[n, s², c]`) and its sidecar, atomically (temporary files + rename).
pub fn write_store(
    store: &Path,
    global: &[f32],
    local: Option<(&[f32], usize, usize)>,
    meta: &StoreMeta,
) -> Result<()> {
    if global.len() != meta.n * meta.dim {
        return Err(fmt_err(
            store,
            format!(
                "global has {} values, expected {}×{}",
                global.len(),
                meta.n,
                meta.dim
            ),
        ));
    }
    let gbytes: Vec<u8> = global.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut views = vec![(
        "global".to_string(),
        TensorView::new(Dtype::F32, vec![meta.n, meta.dim], &gbytes)
            .map_err(|e| fmt_err(store, e.to_string()))?,
    )];
    let lbytes: Vec<u8>;
    if let Some((l, cells, c)) = local {
        lbytes = l.iter().flat_map(|v| v.to_le_bytes()).collect();
        views.push((
            "local".to_string(),
            TensorView::new(Dtype::F32, vec![meta.n, cells, c], &lbytes)
                .map_err(|e| fmt_err(store, e.to_string()))?,
        ));
    }
    let md: HashMap<String, String> = [("format".to_string(), STORE_FORMAT.to_string())].into();
    let bytes =
        safetensors::serialize(views, &Some(md)).map_err(|e| fmt_err(store, e.to_string()))?;
    let side = sidecar_path(store);
    let json = serde_json::to_string_pretty(meta).expect("meta serialises") + "\n";
    for (path, data) in [(store.to_path_buf(), bytes), (side, json.into_bytes())] {
        epirank_fs::write_atomic(&path, &data).map_err(|e| StoreError::Io {
            path: e.path,
            source: e.source,
        })?;
    }
    Ok(())
}
