//! Users' own image collections → a manifest.
//!
//! Either the folder layout `<root>/<instance>/<image>` (JPEG or PNG; every
//! sub-directory is one instance, all in one category named after the root),
//! or a CSV file with a header naming the columns `path,instance` and
//! optionally `category` and `split` (paths relative to the root). An
//! optional cameras JSON maps image paths to cameras in the manifest schema:
//! `{"<path>": {"k": …, "r": …, "t": …, "width": …, "height": …}, …}`.

use std::collections::BTreeMap;
use std::path::Path;

use epirank_geometry::Camera;

use crate::error::{DataError, Result};
use crate::manifest::ManifestRecord;

/// File extensions accepted as images (lower case).
pub const IMAGE_EXTENSIONS: [&str; 3] = ["jpg", "jpeg", "png"];

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

fn sorted_entries(dir: &Path) -> Result<Vec<std::fs::DirEntry>> {
    let mut v = std::fs::read_dir(dir)
        .map_err(|e| DataError::io(dir, e))?
        .collect::<std::io::Result<Vec<_>>>()
        .map_err(|e| DataError::io(dir, e))?;
    v.sort_by_key(|e| e.file_name());
    Ok(v)
}

/// Records of the `<root>/<instance>/<image>` layout, in name order.
pub fn scan_folder(root: &Path, split: &str) -> Result<Vec<ManifestRecord>> {
    let category = root
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "default".into());
    let mut out = Vec::new();
    for inst in sorted_entries(root)? {
        let dir = inst.path();
        if !dir.is_dir() {
            continue;
        }
        let name = inst.file_name().to_string_lossy().into_owned();
        for img in sorted_entries(&dir)? {
            if img.path().is_file() && is_image(&img.path()) {
                out.push(ManifestRecord {
                    path: format!("{name}/{}", img.file_name().to_string_lossy()),
                    instance: name.clone(),
                    category: category.clone(),
                    split: split.into(),
                    mask: None,
                    camera: None,
                    extra_view: false,
                });
            }
        }
    }
    if out.is_empty() {
        return Err(DataError::format(
            root,
            "no images found: expected <root>/<instance>/<image>.jpg|png, or pass --csv",
        ));
    }
    Ok(out)
}

/// Records of a CSV file (module docs); `split` fills a missing column.
pub fn read_csv(csv: &Path, split: &str) -> Result<Vec<ManifestRecord>> {
    let text = std::fs::read_to_string(csv).map_err(|e| DataError::io(csv, e))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let header: Vec<String> = match lines.next() {
        Some((_, h)) => h
            .split(',')
            .map(|c| c.trim().to_ascii_lowercase())
            .collect(),
        None => return Err(DataError::format(csv, "line 1: the file is empty")),
    };
    let col = |name: &str| header.iter().position(|c| c == name);
    let (Some(pc), Some(ic)) = (col("path"), col("instance")) else {
        return Err(DataError::format(
            csv,
            format!("line 1: the header must name the columns path and instance, found {header:?}"),
        ));
    };
    let (cc, sc) = (col("category"), col("split"));
    let mut out = Vec::new();
    for (i, line) in lines {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != header.len() {
            return Err(DataError::format(
                csv,
                format!(
                    "line {}: expected {} fields, found {}",
                    i + 1,
                    header.len(),
                    f.len()
                ),
            ));
        }
        if f[pc].is_empty() || f[ic].is_empty() {
            return Err(DataError::format(
                csv,
                format!("line {}: path and instance must not be empty", i + 1),
            ));
        }
        out.push(ManifestRecord {
            path: f[pc].into(),
            instance: f[ic].into(),
            category: cc.map_or("default", |c| f[c]).into(),
            split: sc.map_or(split, |c| f[c]).into(),
            mask: None,
            camera: None,
            extra_view: false,
        });
    }
    Ok(out)
}

/// Attaches cameras from a JSON map `{path: camera}`; every key must name a
/// record.
pub fn attach_cameras(records: &mut [ManifestRecord], cameras_json: &Path) -> Result<()> {
    let text = std::fs::read_to_string(cameras_json).map_err(|e| DataError::io(cameras_json, e))?;
    let map: BTreeMap<String, serde_json::Value> =
        serde_json::from_str(&text).map_err(|source| DataError::Json {
            path: cameras_json.to_path_buf(),
            source,
        })?;
    let index: BTreeMap<String, usize> = records
        .iter()
        .enumerate()
        .map(|(i, r)| (r.path.clone(), i))
        .collect();
    for (path, v) in map {
        let Some(&i) = index.get(&path) else {
            return Err(DataError::format(
                cameras_json,
                format!("camera for {path:?}, which is not in the dataset"),
            ));
        };
        let cam = Camera::from_json(&v, &path).map_err(|e| DataError::Geometry {
            context: cameras_json.display().to_string(),
            source: e,
        })?;
        records[i].camera = Some(cam);
    }
    Ok(())
}
