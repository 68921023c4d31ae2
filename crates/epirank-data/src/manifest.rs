//! Manifests: one JSON object per image (DESIGN.md, "Formats").
//!
//! ```text
//! {"path": "mug/mug_003/images/frame000012.jpg", "instance": "mug_003",
//!  "category": "mug", "split": "test", "mask": "mug/mug_003/masks/frame000012.png",
//!  "camera": {"k": [[…]], "r": [[…]], "t": […], "width": 224, "height": 224}}
//! ```
//!
//! `path` and `mask` are relative to the dataset root; `camera` is in the
//! OpenCV convention of `epirank-geometry`. Every dataset builder writes this
//! format and everything downstream reads only this.
//!
//! The dataset root of a manifest is, in order: an explicit override; the
//! `"root"` field of `dataset.json` beside the manifest (builders write it);
//! the manifest's own directory.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};

use epirank_geometry::Camera;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Name of the file beside a manifest that records the dataset root.
pub const DATASET_INFO: &str = "dataset.json";

/// Errors reading or writing manifests.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} line {line}: {reason}")]
    Line {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{path}: the manifest is empty")]
    Empty { path: PathBuf },
    #[error("{0}")]
    Invalid(String),
}

type Result<T> = std::result::Result<T, ManifestError>;

/// One image of a dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestRecord {
    /// Image path relative to the dataset root.
    pub path: String,
    /// Object-instance id; images of one instance are each other's positives.
    pub instance: String,
    /// Category (shape family, product super-class, …).
    pub category: String,
    /// `"train"` or `"test"` (or any user-chosen split name).
    pub split: String,
    /// Foreground mask relative to the dataset root (255 = object).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<String>,
    /// Camera of the image, OpenCV convention.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        with = "camera_serde"
    )]
    pub camera: Option<Camera>,
    /// A training view beyond an instance's five standard ones
    /// (`epirank dataset co3d-retrieve --train-views`): more pairs to train
    /// on. The validation split leaves such views out, so that its queries
    /// look like the test split's (`epirank_train::split`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub extra_view: bool,
}

mod camera_serde {
    use epirank_geometry::Camera;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(c: &Option<Camera>, s: S) -> Result<S::Ok, S::Error> {
        c.as_ref().map(Camera::to_json).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Camera>, D::Error> {
        let v = Option::<serde_json::Value>::deserialize(d)?;
        match v {
            None | Some(serde_json::Value::Null) => Ok(None),
            Some(v) => Camera::from_json(&v, "camera")
                .map(Some)
                .map_err(serde::de::Error::custom),
        }
    }
}

/// A parsed manifest with the dataset root its paths are relative to.
#[derive(Debug, Clone, PartialEq)]
pub struct Manifest {
    /// Where the manifest was read from (empty for in-memory manifests).
    pub source: PathBuf,
    /// Dataset root that `path`/`mask` are relative to.
    pub root: PathBuf,
    pub records: Vec<ManifestRecord>,
    /// SHA-256 (hex) of the manifest file's bytes: identifies it in stores.
    pub hash: String,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ManifestError + '_ {
    move |source| ManifestError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The dataset root recorded beside a manifest, if any.
fn recorded_root(manifest: &Path) -> Result<Option<PathBuf>> {
    let dir = manifest.parent().unwrap_or_else(|| Path::new("."));
    let info = dir.join(DATASET_INFO);
    if !info.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&info).map_err(io_err(&info))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| ManifestError::Line {
        path: info.clone(),
        line: e.line(),
        reason: format!("malformed JSON: {e}"),
    })?;
    match v.get("root").and_then(|r| r.as_str()) {
        Some(r) => {
            let r = PathBuf::from(r);
            Ok(Some(if r.is_relative() { dir.join(r) } else { r }))
        }
        None => Err(ManifestError::Line {
            path: info,
            line: 1,
            reason: "missing string field \"root\"".into(),
        }),
    }
}

impl Manifest {
    /// Reads a JSONL manifest. Errors name the file and line: `train.jsonl
    /// line 17: camera.k[2]: expected 3 numbers, found 2`. Blank lines are
    /// skipped. `root` overrides the recorded dataset root.
    pub fn read(path: &Path, root: Option<&Path>) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        let hash = hex(&Sha256::digest(&bytes));
        let mut records = Vec::new();
        for (i, line) in bytes.lines().enumerate() {
            let line = line.map_err(io_err(path))?;
            if line.trim().is_empty() {
                continue;
            }
            let rec: ManifestRecord =
                serde_json::from_str(&line).map_err(|e| ManifestError::Line {
                    path: path.to_path_buf(),
                    line: i + 1,
                    reason: e.to_string(),
                })?;
            validate(&rec).map_err(|reason| ManifestError::Line {
                path: path.to_path_buf(),
                line: i + 1,
                reason,
            })?;
            records.push(rec);
        }
        if records.is_empty() {
            return Err(ManifestError::Empty {
                path: path.to_path_buf(),
            });
        }
        let root = match root {
            Some(r) => r.to_path_buf(),
            None => recorded_root(path)?.unwrap_or_else(|| {
                path.parent()
                    .unwrap_or_else(|| Path::new("."))
                    .to_path_buf()
            }),
        };
        Ok(Self {
            source: path.to_path_buf(),
            root,
            records,
            hash,
        })
    }

    /// Absolute (root-joined) path of record `i`'s image.
    pub fn image_path(&self, i: usize) -> PathBuf {
        self.root.join(&self.records[i].path)
    }

    /// Absolute path of record `i`'s mask, if it has one.
    pub fn mask_path(&self, i: usize) -> Option<PathBuf> {
        self.records[i].mask.as_ref().map(|m| self.root.join(m))
    }

    /// Number of records.
    pub fn len(&self) -> usize {
        self.records.len()
    }

    /// Whether there are no records (never true for a manifest read from disk).
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Dense instance labels `0..n_instances` in order of first appearance.
    pub fn instance_labels(&self) -> Vec<u32> {
        dense_labels(self.records.iter().map(|r| r.instance.as_str()))
    }

    /// Dense category labels `0..n_categories` in order of first appearance.
    pub fn category_labels(&self) -> Vec<u32> {
        dense_labels(self.records.iter().map(|r| r.category.as_str()))
    }

    /// Index of a record by its `path`.
    pub fn index_by_path(&self) -> BTreeMap<&str, usize> {
        self.records
            .iter()
            .enumerate()
            .map(|(i, r)| (r.path.as_str(), i))
            .collect()
    }
}

fn dense_labels<'a>(names: impl Iterator<Item = &'a str>) -> Vec<u32> {
    let mut ids: BTreeMap<&str, u32> = BTreeMap::new();
    names
        .map(|n| {
            let next = ids.len() as u32;
            *ids.entry(n).or_insert(next)
        })
        .collect()
}

fn validate(r: &ManifestRecord) -> std::result::Result<(), String> {
    for (name, v) in [
        ("path", &r.path),
        ("instance", &r.instance),
        ("category", &r.category),
        ("split", &r.split),
    ] {
        if v.is_empty() {
            return Err(format!("field \"{name}\" is empty"));
        }
    }
    if Path::new(&r.path).is_absolute() {
        return Err(format!(
            "path {:?} is absolute; manifest paths are relative to the dataset root",
            r.path
        ));
    }
    Ok(())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Serialises records as JSONL (one object per line).
pub fn to_jsonl(records: &[ManifestRecord]) -> String {
    let mut out = String::new();
    for r in records {
        out += &serde_json::to_string(r).expect("manifest records always serialise");
        out.push('\n');
    }
    out
}

/// Writes `DATASET_INFO` recording `root` into `dir` (as given: absolute
/// stays absolute).
pub fn dataset_info_json(root: &Path) -> String {
    serde_json::json!({ "root": root.to_string_lossy() }).to_string() + "\n"
}

/// Per-split and per-category counts of images and instances.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SplitCounts {
    pub images: usize,
    pub instances: usize,
    pub categories: usize,
}

/// Counts images, distinct instances and categories of some records.
pub fn count(records: &[ManifestRecord]) -> SplitCounts {
    let inst: std::collections::BTreeSet<_> = records.iter().map(|r| &r.instance).collect();
    let cat: std::collections::BTreeSet<_> = records.iter().map(|r| &r.category).collect();
    SplitCounts {
        images: records.len(),
        instances: inst.len(),
        categories: cat.len(),
    }
}
