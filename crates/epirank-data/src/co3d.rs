//! CO3Dv2 on-disk annotation records (`frame_annotations.jgz`,
//! `sequence_annotations.jgz`, `set_lists/*.json`), field for field, and
//! their gzip-JSON reading and writing.
//!
//! All paths inside the records are relative to the dataset root and start
//! with the category, as in CO3Dv2 (`apple/110_13051_23361/images/frame000001.jpg`).

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use epirank_geometry::Co3dViewpoint;
use flate2::{read::GzDecoder, write::GzEncoder, Compression};
use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::error::{DataError, Result};

/// File name of a category's frame annotations.
pub const FRAME_ANNOTATIONS: &str = "frame_annotations.jgz";
/// File name of a category's sequence annotations.
pub const SEQUENCE_ANNOTATIONS: &str = "sequence_annotations.jgz";
/// Directory of a category's set lists.
pub const SET_LISTS_DIR: &str = "set_lists";

/// `image` of a frame annotation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageAnnotation {
    /// Path relative to the dataset root.
    pub path: String,
    /// `[H, W]` in pixels.
    pub size: [u32; 2],
}

/// `mask` of a frame annotation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MaskAnnotation {
    /// Path relative to the dataset root (8-bit grayscale PNG, 255 = object).
    pub path: String,
    /// Number of object pixels.
    pub mass: f64,
}

/// `depth` of a frame annotation (CO3Dv2 fields; synthetic data writes `null`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthAnnotation {
    /// Path relative to the dataset root.
    pub path: String,
    /// Depth scale factor.
    pub scale_adjustment: f64,
    /// Path of the depth validity mask.
    pub mask_path: Option<String>,
}

/// One record of `frame_annotations.jgz`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameAnnotation {
    /// Sequence (video) the frame belongs to.
    pub sequence_name: String,
    /// 0-based frame index; the image file is `frame{frame_number + 1:06}.jpg`.
    pub frame_number: u32,
    /// Seconds since the start of the video.
    pub frame_timestamp: f64,
    /// The RGB image.
    pub image: ImageAnnotation,
    /// Depth map, if any.
    pub depth: Option<DepthAnnotation>,
    /// Foreground mask, if any.
    pub mask: Option<MaskAnnotation>,
    /// PyTorch3D camera (see `epirank_geometry::co3d`).
    pub viewpoint: Co3dViewpoint,
    /// Free-form metadata; CO3Dv2 stores `frame_type` here.
    #[serde(default)]
    pub meta: BTreeMap<String, serde_json::Value>,
}

/// `point_cloud` of a sequence annotation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointCloudAnnotation {
    /// Path relative to the dataset root (PLY, world coordinates).
    pub path: String,
    /// Reconstruction quality in `[0, 1]`.
    pub quality_score: f64,
    /// Number of points.
    pub n_points: u64,
}

/// One record of `sequence_annotations.jgz`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceAnnotation {
    /// Sequence (video) name, unique within the category.
    pub sequence_name: String,
    /// Category name (the top-level directory).
    pub category: String,
    /// Source video, if any.
    pub video: Option<serde_json::Value>,
    /// The sequence's point cloud, if any.
    pub point_cloud: Option<PointCloudAnnotation>,
    /// Camera-trajectory quality in `[0, 1]`.
    pub viewpoint_quality_score: Option<f64>,
}

/// One entry of a set list: `[sequence_name, frame_number, image_path]`.
pub type SetListEntry = (String, u32, String);

/// `set_lists/set_lists_*.json`: frames per split (`train`, `val`, `test`).
pub type SetList = BTreeMap<String, Vec<SetListEntry>>;

/// Image path of a frame, relative to the dataset root, as CO3Dv2 names it.
pub fn image_path(category: &str, sequence: &str, frame_number: u32) -> String {
    format!(
        "{category}/{sequence}/images/frame{:06}.jpg",
        frame_number + 1
    )
}

/// Mask path of a frame, relative to the dataset root, as CO3Dv2 names it.
pub fn mask_path(category: &str, sequence: &str, frame_number: u32) -> String {
    format!(
        "{category}/{sequence}/masks/frame{:06}.png",
        frame_number + 1
    )
}

/// Serialises `value` as gzip-compressed JSON (gzip header without a
/// timestamp, so equal values give equal bytes).
pub fn to_jgz<T: Serialize>(value: &T) -> std::result::Result<Vec<u8>, std::io::Error> {
    let json = serde_json::to_vec(value).map_err(std::io::Error::other)?;
    let mut enc = GzEncoder::new(Vec::new(), Compression::default());
    enc.write_all(&json)?;
    enc.finish()
}

/// The most a `*.jgz` file may inflate to: 4 GiB, several times CO3Dv2's
/// largest annotation file, so a gzip bomb cannot exhaust memory.
pub const JGZ_LIMIT: u64 = 4 << 30;

/// Reads a gzip-compressed JSON file (`*.jgz`), inflating at most
/// [`JGZ_LIMIT`] bytes.
pub fn read_jgz<T: DeserializeOwned>(path: &Path) -> Result<T> {
    read_jgz_limited(path, JGZ_LIMIT)
}

/// [`read_jgz`] with another inflation limit (bytes): a file that inflates
/// beyond it is an error naming the file and the limit.
pub fn read_jgz_limited<T: DeserializeOwned>(path: &Path, limit: u64) -> Result<T> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut text = Vec::new();
    GzDecoder::new(file)
        .take(limit.saturating_add(1))
        .read_to_end(&mut text)
        .map_err(|e| {
            DataError::format(path, format!("not a valid gzip file ({e}); regenerate it"))
        })?;
    if text.len() as u64 > limit {
        return Err(DataError::format(
            path,
            format!("inflates beyond the limit of {limit} bytes: not an annotation file"),
        ));
    }
    serde_json::from_slice(&text).map_err(|source| DataError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a plain JSON file.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    serde_json::from_slice(&text).map_err(|source| DataError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a category's frame annotations (`<root>/<category>/frame_annotations.jgz`).
pub fn read_frame_annotations(root: &Path, category: &str) -> Result<Vec<FrameAnnotation>> {
    read_jgz(&root.join(category).join(FRAME_ANNOTATIONS))
}

/// Reads a category's sequence annotations (`<root>/<category>/sequence_annotations.jgz`).
pub fn read_sequence_annotations(root: &Path, category: &str) -> Result<Vec<SequenceAnnotation>> {
    read_jgz(&root.join(category).join(SEQUENCE_ANNOTATIONS))
}

/// Categories of a CO3Dv2-layout root: sub-directories holding a
/// `frame_annotations.jgz`, sorted by name.
pub fn list_categories(root: &Path) -> Result<Vec<String>> {
    let entries = std::fs::read_dir(root).map_err(|e| DataError::io(root, e))?;
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io(root, e))?;
        let path: PathBuf = entry.path();
        if path.join(FRAME_ANNOTATIONS).is_file() {
            out.push(entry.file_name().to_string_lossy().into_owned());
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(DataError::format(
            root,
            format!("no category directory with a {FRAME_ANNOTATIONS} found; is this a CO3Dv2-layout dataset root?"),
        ));
    }
    Ok(out)
}
