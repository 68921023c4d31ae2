//! Fundamental matrices estimated from the images alone: the pseudo ground
//! truth of the paper's SOP experiments (Sec. 5.2) and the test-time geometry
//! of its EPE row.
//!
//! The paper matches with LoFTR and estimates `F` with MAGSAC++. LoFTR's
//! weights cannot be had here, so matching is OpenCV's SIFT with Lowe's ratio
//! test and a mutual nearest-neighbour check; the robust estimator is the same
//! MAGSAC++ (`USAC_MAGSAC` in `cv::findFundamentalMat`). The paper's rule
//! decides reliability: a pair with `≤ 20` matches, or with `≤ 0.2 ×` matches
//! inliers, gets no Epipolar Loss.
//!
//! Conventions are the crate's: `x₂ᵀ F x₁ = 0` in the original pixel
//! coordinates of each image (OpenCV's, origin at the centre of the top-left
//! pixel), normalised by [`normalize_fundamental`]. Images arrive grey already
//! ([`GrayImage`]); an image larger than [`EstimatorConfig::max_side`] is
//! downsampled for SIFT and its keypoints mapped back to original pixels
//! before `F` is estimated, so nothing needs undoing in `F` itself.
//!
//! The work splits in two so that a dataset's pairs share their images'
//! SIFT: [`detect`] once per image, [`estimate_from_features`] per pair;
//! [`estimate`] does both.

use nalgebra::{Matrix3, Point2};
use opencv::core::{self as cv, DMatch, KeyPoint, Mat, Point2f, Vector};
use opencv::prelude::*;

use crate::error::{GeometryError, Result};
use crate::fundamental::normalize_fundamental;

/// A grey-scale image: `width × height` bytes, row-major, no padding.
#[derive(Clone, Copy, Debug)]
pub struct GrayImage<'a> {
    pub width: u32,
    pub height: u32,
    pub data: &'a [u8],
}

impl GrayImage<'_> {
    fn check(&self, field: &str) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(GeometryError::BadImageSize {
                field: field.into(),
                width: self.width,
                height: self.height,
            });
        }
        let want = self.width as usize * self.height as usize;
        if self.data.len() != want {
            return Err(GeometryError::BadArgument(format!(
                "{field}: {}×{} image needs {want} bytes, got {}",
                self.width,
                self.height,
                self.data.len()
            )));
        }
        Ok(())
    }
}

/// Settings of the estimator. [`Default`] holds the documented defaults.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EstimatorConfig {
    /// Images whose longer side exceeds this are downsampled (area
    /// interpolation) for SIFT; keypoints return to original pixels. `0`
    /// never resizes. Default 1024.
    pub max_side: u32,
    /// Keep at most this many SIFT keypoints per image, strongest first
    /// (`0`: all). Default 0.
    pub max_features: i32,
    /// SIFT's contrast threshold (OpenCV's default 0.04; lower keeps more
    /// keypoints in faint texture). Default 0.04.
    pub contrast_threshold: f64,
    /// Lowe's ratio: a match is kept when its distance is below `ratio ×`
    /// the second-nearest one. Default 0.8 (Lowe 2004).
    pub ratio: f32,
    /// Also require the match to be image 2's nearest neighbour of its
    /// image-1 point. Default true.
    pub mutual: bool,
    /// MAGSAC++'s inlier threshold in pixels (its σ_max bound). Default 1.0.
    pub threshold: f64,
    /// RANSAC confidence. Default 0.999.
    pub confidence: f64,
    /// Maximum RANSAC iterations. Default 10,000.
    pub max_iters: i32,
    /// Reliable needs strictly more matches than this. Default 20 (the
    /// paper's rule, Sec. 5.2).
    pub min_matches: usize,
    /// Reliable needs strictly more than this fraction of matches as
    /// inliers. Default 0.2 (the paper's rule).
    pub min_inlier_ratio: f64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            max_side: 1024,
            max_features: 0,
            contrast_threshold: 0.04,
            ratio: 0.8,
            mutual: true,
            threshold: 1.0,
            confidence: 0.999,
            max_iters: 10_000,
            min_matches: 20,
            min_inlier_ratio: 0.2,
        }
    }
}

impl EstimatorConfig {
    /// Checks every field's range; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(GeometryError::BadArgument(m));
        if !(self.ratio > 0.0 && self.ratio <= 1.0) {
            return bad(format!("ratio must be in (0, 1], got {}", self.ratio));
        }
        if !(self.threshold > 0.0 && self.threshold.is_finite()) {
            return bad(format!(
                "threshold must be a positive number of pixels, got {}",
                self.threshold
            ));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return bad(format!(
                "confidence must be in (0, 1), got {}",
                self.confidence
            ));
        }
        if self.max_iters < 1 {
            return bad(format!("max_iters must be ≥ 1, got {}", self.max_iters));
        }
        if !(self.contrast_threshold >= 0.0 && self.contrast_threshold.is_finite()) {
            return bad(format!(
                "contrast_threshold must be ≥ 0, got {}",
                self.contrast_threshold
            ));
        }
        if self.max_features < 0 {
            return bad(format!(
                "max_features must be ≥ 0, got {}",
                self.max_features
            ));
        }
        if !(0.0..=1.0).contains(&self.min_inlier_ratio) {
            return bad(format!(
                "min_inlier_ratio must be in [0, 1], got {}",
                self.min_inlier_ratio
            ));
        }
        Ok(())
    }
}

/// SIFT keypoints (original pixels) and their 128-d descriptors.
#[derive(Clone, Debug, Default)]
pub struct Features {
    pub points: Vec<Point2<f64>>,
    /// `points.len() × 128`, row-major.
    pub descriptors: Vec<f32>,
}

impl Features {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// The result for one ordered pair (image 1 → image 2).
#[derive(Clone, Debug, PartialEq)]
pub struct Estimate {
    /// `x₂ᵀ F x₁ = 0`, normalised; `None` when too few matches were found
    /// to estimate any `F` (fewer than 8) or MAGSAC++ found none.
    pub f: Option<Matrix3<f64>>,
    /// Matches that passed the ratio (and mutual) test.
    pub matches: usize,
    /// Matches MAGSAC++ kept as inliers of `f`.
    pub inliers: usize,
    /// The paper's rule: `matches > min_matches` and
    /// `inliers > min_inlier_ratio × matches` (and an `f` exists).
    pub reliable: bool,
    /// The inlier correspondences `(x₁, x₂)` in original pixels.
    pub correspondences: Vec<(Point2<f64>, Point2<f64>)>,
}

fn cv_err(what: &str, e: opencv::Error) -> GeometryError {
    GeometryError::BadArgument(format!("OpenCV {what}: {e}"))
}

/// SIFT on one image. `field` names the image in errors.
pub fn detect(image: GrayImage<'_>, config: &EstimatorConfig, field: &str) -> Result<Features> {
    image.check(field)?;
    config.validate()?;
    let (w, h) = (image.width as i32, image.height as i32);
    let full = Mat::new_rows_cols_with_data(h, w, image.data).map_err(|e| cv_err("image", e))?;
    let longer = image.width.max(image.height);
    let (work, scale) = if config.max_side > 0 && longer > config.max_side {
        let s = config.max_side as f64 / longer as f64;
        let size = cv::Size::new(
            ((w as f64 * s).round() as i32).max(1),
            ((h as f64 * s).round() as i32).max(1),
        );
        let mut small = Mat::default();
        opencv::imgproc::resize(
            &full,
            &mut small,
            size,
            0.0,
            0.0,
            opencv::imgproc::INTER_AREA,
        )
        .map_err(|e| cv_err("resize", e))?;
        // Per-axis factors from the integer sizes actually produced.
        let sx = w as f64 / size.width as f64;
        let sy = h as f64 / size.height as f64;
        (small, Some((sx, sy)))
    } else {
        (full.try_clone().map_err(|e| cv_err("image", e))?, None)
    };
    let mut sift = opencv::features2d::SIFT::create(
        config.max_features,
        3,
        config.contrast_threshold,
        10.0,
        1.6,
    )
    .map_err(|e| cv_err("SIFT", e))?;
    let mut keypoints = Vector::<KeyPoint>::new();
    let mut descriptors = Mat::default();
    sift.detect_and_compute(
        &work,
        &cv::no_array(),
        &mut keypoints,
        &mut descriptors,
        false,
    )
    .map_err(|e| cv_err("SIFT", e))?;
    let points = keypoints
        .iter()
        .map(|k| {
            let p = k.pt();
            let (x, y) = (p.x as f64, p.y as f64);
            match scale {
                // Pixel centres: x_orig + ½ = s · (x_small + ½).
                Some((sx, sy)) => Point2::new((x + 0.5) * sx - 0.5, (y + 0.5) * sy - 0.5),
                None => Point2::new(x, y),
            }
        })
        .collect::<Vec<_>>();
    let descriptors = if points.is_empty() {
        Vec::new()
    } else {
        descriptors
            .data_typed::<f32>()
            .map_err(|e| cv_err("SIFT descriptors", e))?
            .to_vec()
    };
    if descriptors.len() != points.len() * 128 {
        return Err(GeometryError::BadArgument(format!(
            "{field}: SIFT returned {} descriptor values for {} keypoints",
            descriptors.len(),
            points.len()
        )));
    }
    Ok(Features {
        points,
        descriptors,
    })
}

fn descriptor_mat(f: &Features) -> Result<opencv::boxed_ref::BoxedRef<'_, Mat>> {
    Mat::new_rows_cols_with_data(f.len() as i32, 128, &f.descriptors)
        .map_err(|e| cv_err("descriptors", e))
}

/// Ratio-test (and mutual) matches as index pairs `(i₁, i₂)`.
pub fn match_features(
    f1: &Features,
    f2: &Features,
    config: &EstimatorConfig,
) -> Result<Vec<(usize, usize)>> {
    config.validate()?;
    if f1.len() < 2 || f2.len() < 2 {
        return Ok(Vec::new());
    }
    let d1 = descriptor_mat(f1)?;
    let d2 = descriptor_mat(f2)?;
    let matcher =
        opencv::features2d::BFMatcher::new(cv::NORM_L2, false).map_err(|e| cv_err("matcher", e))?;
    let mut knn = Vector::<Vector<DMatch>>::new();
    matcher
        .knn_train_match(&d1, &d2, &mut knn, 2, &cv::no_array(), false)
        .map_err(|e| cv_err("matcher", e))?;
    let back = if config.mutual {
        let mut b = Vector::<Vector<DMatch>>::new();
        matcher
            .knn_train_match(&d2, &d1, &mut b, 1, &cv::no_array(), false)
            .map_err(|e| cv_err("matcher", e))?;
        let mut best = vec![usize::MAX; f2.len()];
        for m in b.iter() {
            if let Ok(m0) = m.get(0) {
                best[m0.query_idx as usize] = m0.train_idx as usize;
            }
        }
        Some(best)
    } else {
        None
    };
    let mut out = Vec::new();
    for m in knn.iter() {
        if m.len() < 2 {
            continue;
        }
        let (a, b) = (m.get(0).unwrap(), m.get(1).unwrap());
        if a.distance >= config.ratio * b.distance {
            continue;
        }
        let (i1, i2) = (a.query_idx as usize, a.train_idx as usize);
        if let Some(best) = &back {
            if best[i2] != i1 {
                continue;
            }
        }
        out.push((i1, i2));
    }
    Ok(out)
}

/// `F` of the ordered pair (image 1 → image 2) from SIFT features.
pub fn estimate_from_features(
    f1: &Features,
    f2: &Features,
    config: &EstimatorConfig,
) -> Result<Estimate> {
    let matches = match_features(f1, f2, config)?;
    let mut est = Estimate {
        f: None,
        matches: matches.len(),
        inliers: 0,
        reliable: false,
        correspondences: Vec::new(),
    };
    // MAGSAC++ needs a minimal sample (7) and a little more to score it.
    if matches.len() < 8 {
        return Ok(est);
    }
    let to_cv = |p: &Point2<f64>| Point2f::new(p.x as f32, p.y as f32);
    let p1: Vector<Point2f> = matches.iter().map(|&(i, _)| to_cv(&f1.points[i])).collect();
    let p2: Vector<Point2f> = matches.iter().map(|&(_, j)| to_cv(&f2.points[j])).collect();
    let mut mask = Mat::default();
    let fm = opencv::calib3d::find_fundamental_mat(
        &p1,
        &p2,
        opencv::calib3d::USAC_MAGSAC,
        config.threshold,
        config.confidence,
        config.max_iters,
        &mut mask,
    )
    .map_err(|e| cv_err("findFundamentalMat", e))?;
    if fm.rows() != 3 || fm.cols() != 3 {
        return Ok(est);
    }
    let mut f = Matrix3::zeros();
    for r in 0..3 {
        for c in 0..3 {
            f[(r, c)] = *fm
                .at_2d::<f64>(r as i32, c as i32)
                .map_err(|e| cv_err("F", e))?;
        }
    }
    let Ok(f) = normalize_fundamental(&f) else {
        return Ok(est);
    };
    let keep: Vec<bool> = if mask.empty() {
        vec![false; matches.len()]
    } else {
        mask.data_bytes()
            .map_err(|e| cv_err("inlier mask", e))?
            .iter()
            .map(|&b| b != 0)
            .collect()
    };
    est.correspondences = matches
        .iter()
        .zip(&keep)
        .filter(|(_, &k)| k)
        .map(|(&(i, j), _)| (f1.points[i], f2.points[j]))
        .collect();
    est.inliers = est.correspondences.len();
    est.reliable = est.matches > config.min_matches
        && est.inliers as f64 > config.min_inlier_ratio * est.matches as f64;
    est.f = Some(f);
    Ok(est)
}

/// SIFT on both images, then [`estimate_from_features`].
pub fn estimate(
    image1: GrayImage<'_>,
    image2: GrayImage<'_>,
    config: &EstimatorConfig,
) -> Result<Estimate> {
    let f1 = detect(image1, config, "image 1")?;
    let f2 = detect(image2, config, "image 2")?;
    estimate_from_features(&f1, &f2, config)
}

/// Limits OpenCV's own thread pool (`cv::setNumThreads`); callers that run
/// many estimates in parallel set it to 1.
pub fn set_opencv_threads(n: i32) -> Result<()> {
    cv::set_num_threads(n).map_err(|e| cv_err("setNumThreads", e))
}
