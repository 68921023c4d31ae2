//! End-to-end check of a CO3Dv2-layout dataset: for every frame, the
//! sequence's point cloud is projected with the camera obtained from the
//! stored viewpoint by `Co3dViewpoint::to_camera(H, W)` (the CO3Dv2 code
//! path), and the projections that land inside the image must fall on the
//! mask.
//!
//! Occlusion: the cloud lies on the object's surface and a silhouette
//! contains the projection of every surface point, hidden or not, so the
//! fraction is measured over *all* in-image projections; no depth test is
//! needed. (Synthetic scenes never occlude the object, so the mask is its
//! silhouette.) A wrong convention (transposed `R`, flipped principal
//! point, swapped `H`/`W`) moves projections off the silhouette and fails.

use std::path::{Path, PathBuf};

use epirank_geometry::Camera;
use rayon::prelude::*;

use crate::co3d::{self, FrameAnnotation};
use crate::error::{DataError, Result};
use crate::ply::read_ply_points;

/// Fraction of in-image projections that must land on the mask (per frame).
pub const MIN_INSIDE_FRACTION: f64 = 0.98;
/// A projection within this many pixels (Chebyshev) of a mask pixel counts
/// as on the mask: tolerance for rasterisation at the silhouette boundary.
pub const BOUNDARY_TOLERANCE_PX: i64 = 1;
/// Fraction of the cloud that must project in front of the camera and
/// inside the image; fewer means the camera does not look at the object.
pub const MIN_IN_IMAGE_FRACTION: f64 = 0.5;
/// Mask values at or above this are object.
const MASK_THRESHOLD: u8 = 128;

/// Result of checking one sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceCheck {
    /// Sequence name.
    pub sequence: String,
    /// Frames checked.
    pub frames: usize,
    /// Smallest per-frame fraction of in-image projections on the mask.
    pub min_fraction: f64,
    /// Mean of the per-frame fractions.
    pub mean_fraction: f64,
    /// Why the sequence fails; empty when it passes.
    pub failures: Vec<String>,
}

impl SequenceCheck {
    /// Whether every frame passed.
    pub fn passed(&self) -> bool {
        self.failures.is_empty()
    }
}

/// Result of checking one category.
#[derive(Debug, Clone, PartialEq)]
pub struct CategoryCheck {
    /// Category name.
    pub category: String,
    /// One entry per sequence.
    pub sequences: Vec<SequenceCheck>,
}

/// Result of [`check_dataset`].
#[derive(Debug, Clone, PartialEq)]
pub struct CheckReport {
    /// The dataset root.
    pub root: PathBuf,
    /// One entry per category.
    pub categories: Vec<CategoryCheck>,
}

impl CheckReport {
    /// Whether every sequence passed.
    pub fn passed(&self) -> bool {
        self.categories
            .iter()
            .all(|c| c.sequences.iter().all(SequenceCheck::passed))
    }

    /// `(category, sequence check)` of every failing sequence.
    pub fn failing(&self) -> Vec<(&str, &SequenceCheck)> {
        self.categories
            .iter()
            .flat_map(|c| {
                c.sequences
                    .iter()
                    .filter(|s| !s.passed())
                    .map(move |s| (c.category.as_str(), s))
            })
            .collect()
    }

    /// A human-readable per-category summary followed by the failures.
    pub fn summary(&self) -> String {
        let mut out = format!(
            "{:<12} {:>9} {:>7} {:>8} {:>8} {:>7}\n",
            "category", "sequences", "frames", "mean%", "min%", "failed"
        );
        for c in &self.categories {
            let frames: usize = c.sequences.iter().map(|s| s.frames).sum();
            let mean = if frames == 0 {
                0.0
            } else {
                c.sequences
                    .iter()
                    .map(|s| s.mean_fraction * s.frames as f64)
                    .sum::<f64>()
                    / frames as f64
            };
            let min = c
                .sequences
                .iter()
                .map(|s| s.min_fraction)
                .fold(1.0f64, f64::min);
            let failed = c.sequences.iter().filter(|s| !s.passed()).count();
            out += &format!(
                "{:<12} {:>9} {:>7} {:>8.2} {:>8.2} {:>7}\n",
                c.category,
                c.sequences.len(),
                frames,
                100.0 * mean,
                100.0 * min,
                failed
            );
        }
        let failing = self.failing();
        if failing.is_empty() {
            out += &format!(
                "PASS: in every frame ≥ {:.0}% of the projected point cloud lands on the mask\n",
                100.0 * MIN_INSIDE_FRACTION
            );
        } else {
            out += &format!("FAIL: {} sequence(s):\n", failing.len());
            for (cat, s) in failing {
                out += &format!("  {cat}/{}: {}\n", s.sequence, s.failures.join("; "));
            }
        }
        out
    }
}

/// Checks every category of the dataset at `root` (see the module doc).
/// Missing or corrupt annotation files are errors; frames that fail the
/// projection test are reported in the [`CheckReport`].
pub fn check_dataset(root: &Path) -> Result<CheckReport> {
    let categories = co3d::list_categories(root)?;
    let mut out = Vec::new();
    for category in categories {
        let frames = co3d::read_frame_annotations(root, &category)?;
        let sequences = co3d::read_sequence_annotations(root, &category)?;
        let checks: Vec<SequenceCheck> = sequences
            .par_iter()
            .map(|s| {
                let own: Vec<&FrameAnnotation> = frames
                    .iter()
                    .filter(|f| f.sequence_name == s.sequence_name)
                    .collect();
                check_sequence(root, s, &own)
            })
            .collect::<Result<_>>()?;
        out.push(CategoryCheck {
            category,
            sequences: checks,
        });
    }
    Ok(CheckReport {
        root: root.to_path_buf(),
        categories: out,
    })
}

fn check_sequence(
    root: &Path,
    seq: &co3d::SequenceAnnotation,
    frames: &[&FrameAnnotation],
) -> Result<SequenceCheck> {
    let mut check = SequenceCheck {
        sequence: seq.sequence_name.clone(),
        frames: frames.len(),
        min_fraction: 1.0,
        mean_fraction: 0.0,
        failures: Vec::new(),
    };
    let Some(pc) = &seq.point_cloud else {
        check
            .failures
            .push("sequence annotation has no point_cloud".into());
        return Ok(check);
    };
    let points = read_ply_points(&root.join(&pc.path))?;
    if points.is_empty() {
        check.failures.push(format!("{} has no points", pc.path));
        return Ok(check);
    }
    if frames.is_empty() {
        check.failures.push("no frame annotations".into());
        return Ok(check);
    }
    let mut sum = 0.0;
    for fa in frames {
        match check_frame(root, fa, &points)? {
            Ok(fraction) => {
                sum += fraction;
                check.min_fraction = check.min_fraction.min(fraction);
                if fraction < MIN_INSIDE_FRACTION {
                    check.failures.push(format!(
                        "frame {}: {:.1}% of projections on the mask (< {:.0}%)",
                        fa.frame_number,
                        100.0 * fraction,
                        100.0 * MIN_INSIDE_FRACTION
                    ));
                }
            }
            Err(reason) => {
                check.min_fraction = 0.0;
                check
                    .failures
                    .push(format!("frame {}: {reason}", fa.frame_number));
            }
        }
    }
    check.mean_fraction = sum / frames.len() as f64;
    Ok(check)
}

/// Fraction of in-image projections on the mask, or why the frame fails.
fn check_frame(
    root: &Path,
    fa: &FrameAnnotation,
    points: &[[f64; 3]],
) -> Result<std::result::Result<f64, String>> {
    let [h, w] = fa.image.size;
    let image_path = root.join(&fa.image.path);
    let (iw, ih) = image::image_dimensions(&image_path).map_err(|source| DataError::Image {
        path: image_path.clone(),
        source,
    })?;
    if (iw, ih) != (w, h) {
        return Ok(Err(format!(
            "image is {iw}×{ih} (W×H) but image.size says [H, W] = [{h}, {w}]"
        )));
    }
    let Some(mask) = &fa.mask else {
        return Ok(Err("no mask annotation".into()));
    };
    let mask_path = root.join(&mask.path);
    let mask_img = image::open(&mask_path)
        .map_err(|source| DataError::Image {
            path: mask_path.clone(),
            source,
        })?
        .to_luma8();
    if mask_img.dimensions() != (w, h) {
        return Ok(Err(format!(
            "mask is {}×{} but the image is {w}×{h}",
            mask_img.width(),
            mask_img.height()
        )));
    }
    let cam: Camera = match fa.viewpoint.to_camera(h, w) {
        Ok(c) => c,
        Err(e) => return Ok(Err(format!("invalid viewpoint: {e}"))),
    };
    let on = |x: i64, y: i64| {
        x >= 0
            && y >= 0
            && x < w as i64
            && y < h as i64
            && mask_img.get_pixel(x as u32, y as u32)[0] >= MASK_THRESHOLD
    };
    let (mut in_image, mut hits) = (0usize, 0usize);
    for p in points {
        let pc = cam.r * nalgebra::Vector3::from(*p) + cam.t;
        if pc.z <= 0.0 {
            continue;
        }
        let q = cam.k * pc;
        let (x, y) = ((q.x / q.z).round() as i64, (q.y / q.z).round() as i64);
        if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
            continue;
        }
        in_image += 1;
        let t = BOUNDARY_TOLERANCE_PX;
        if (-t..=t).any(|dy| (-t..=t).any(|dx| on(x + dx, y + dy))) {
            hits += 1;
        }
    }
    if (in_image as f64) < MIN_IN_IMAGE_FRACTION * points.len() as f64 {
        return Ok(Err(format!(
            "only {in_image} of {} points project into the image: the camera does not look at the object",
            points.len()
        )));
    }
    Ok(Ok(hits as f64 / in_image as f64))
}
