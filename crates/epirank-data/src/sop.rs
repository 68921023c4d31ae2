//! Stanford Online Products (Oh Song et al., CVPR 2016) → manifests.
//!
//! `Ebay_train.txt` and `Ebay_test.txt` under the root have the header
//! `image_id class_id super_class_id path` and one image per line, e.g.
//! `1 1 1 bicycle_final/111085122871_0.JPG`. The instance is `class_id`,
//! the category is `super_class_id`, named after the path's first directory
//! without its `_final` suffix (`bicycle`).

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{DataError, Result};
use crate::manifest::{
    count, dataset_info_json, to_jsonl, ManifestRecord, SplitCounts, DATASET_INFO,
};

/// The two list files and the split names they become.
pub const SOP_LISTS: [(&str, &str); 2] = [("Ebay_train.txt", "train"), ("Ebay_test.txt", "test")];
const SOP_HEADER: [&str; 4] = ["image_id", "class_id", "super_class_id", "path"];

/// Counts of a built SOP manifest pair.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SopSummary {
    pub train: SplitCounts,
    pub test: SplitCounts,
}

/// Parses one SOP list file into records of `split`.
pub fn parse_sop_list(path: &Path, split: &str) -> Result<Vec<ManifestRecord>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let mut lines = text.lines().enumerate();
    let bad =
        |line: usize, reason: String| DataError::format(path, format!("line {line}: {reason}"));
    match lines.next() {
        Some((_, h)) if h.split_whitespace().eq(SOP_HEADER.iter().copied()) => {}
        Some((_, h)) => {
            return Err(bad(
                1,
                format!(
                    "expected the header {:?}, found {h:?}",
                    SOP_HEADER.join(" ")
                ),
            ))
        }
        None => return Err(bad(1, "the file is empty".into())),
    }
    let mut names: BTreeMap<String, String> = BTreeMap::new();
    let mut out = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() != 4 {
            return Err(bad(
                i + 1,
                format!(
                    "expected 4 fields ({}), found {}",
                    SOP_HEADER.join(" "),
                    f.len()
                ),
            ));
        }
        for (k, name) in SOP_HEADER.iter().enumerate().take(3) {
            if f[k].parse::<u64>().is_err() {
                return Err(bad(
                    i + 1,
                    format!("{name} must be an integer, found {:?}", f[k]),
                ));
            }
        }
        let dir = f[3].split('/').next().unwrap_or(f[3]);
        let name = dir.strip_suffix("_final").unwrap_or(dir).to_string();
        if let Some(prev) = names.insert(f[2].to_string(), name.clone()) {
            if prev != name {
                return Err(bad(
                    i + 1,
                    format!("super_class_id {} is both {prev:?} and {name:?}", f[2]),
                ));
            }
        }
        out.push(ManifestRecord {
            path: f[3].to_string(),
            instance: f[1].to_string(),
            category: name,
            split: split.to_string(),
            mask: None,
            camera: None,
            extra_view: false,
        });
    }
    Ok(out)
}

/// Builds `train.jsonl`, `test.jsonl` and `dataset.json` in `out` from an
/// SOP root. With `check_files`, every listed image must exist.
pub fn build_sop(root: &Path, out: &Path, check_files: bool) -> Result<SopSummary> {
    let mut splits = Vec::new();
    for (file, split) in SOP_LISTS {
        let recs = parse_sop_list(&root.join(file), split)?;
        if check_files {
            let missing: Vec<&str> = recs
                .iter()
                .filter(|r| !root.join(&r.path).is_file())
                .map(|r| r.path.as_str())
                .collect();
            if !missing.is_empty() {
                return Err(DataError::format(
                    root.join(file),
                    format!(
                        "{} listed images are missing under {}, e.g. {:?}; pass the dataset root that holds them",
                        missing.len(),
                        root.display(),
                        &missing[..missing.len().min(3)]
                    ),
                ));
            }
        }
        splits.push(recs);
    }
    let root_abs = std::fs::canonicalize(root).map_err(|e| DataError::io(root, e))?;
    std::fs::create_dir_all(out).map_err(|e| DataError::io(out, e))?;
    crate::fsutil::write_atomic(&out.join("train.jsonl"), to_jsonl(&splits[0]).as_bytes())?;
    crate::fsutil::write_atomic(&out.join("test.jsonl"), to_jsonl(&splits[1]).as_bytes())?;
    crate::fsutil::write_atomic(
        &out.join(DATASET_INFO),
        dataset_info_json(&root_abs).as_bytes(),
    )?;
    Ok(SopSummary {
        train: count(&splits[0]),
        test: count(&splits[1]),
    })
}
