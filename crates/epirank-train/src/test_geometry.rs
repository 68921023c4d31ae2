//! Test-time epipolar geometry from the images alone, for the paper's EPE
//! row (`rrt-epe`, Sec. 3.4 and 5.2): the RRT with the Epipolar Positional
//! Encoding gets, for every query–candidate pair it rescores, the `F`
//! estimated from the two images (SIFT + MAGSAC++, [`epirank_geometry::estimate`])
//! where the estimate is reliable, and a random rank-2 `F` otherwise — as
//! in training for non-matching pairs. No label or camera pose is used; the
//! plane angles still take the candidate's intrinsics from its camera.
//!
//! SIFT runs once per image (in parallel) on the image as the network sees
//! it before resizing — masked in the masked setting — and each pair's
//! estimate is made on first use and kept.

use std::collections::HashMap;
use std::sync::Mutex;

use anyhow::{Context, Result};
use epirank_data::manifest::Manifest;
use epirank_data::pipeline::{decode_grey, test_plan};
use epirank_data::pseudo::gray_view;
use epirank_geometry::estimate::{detect, estimate_from_features, EstimatorConfig, Features};
use epirank_geometry::{transform_fundamental, ImageTransform};
use nalgebra::Matrix3;
use rayon::prelude::*;

/// Reliable estimates (network-input pixels) of the ordered pairs made so far.
type Estimates = HashMap<(usize, usize), Option<Matrix3<f64>>>;

/// Per-image SIFT of a test split and the pair estimates made so far.
pub struct TestGeometry {
    feats: Vec<Features>,
    transforms: Vec<ImageTransform>,
    config: EstimatorConfig,
    done: Mutex<Estimates>,
}

impl TestGeometry {
    /// SIFT of every image of `manifest` (masked with `fill` when `masked`),
    /// and each image's test-time transform to the `size × size` input.
    pub fn new(
        manifest: &Manifest,
        size: u32,
        masked: bool,
        fill: [u8; 3],
        config: &EstimatorConfig,
    ) -> Result<Self> {
        config.validate()?;
        let bar = indicatif::ProgressBar::new(manifest.len() as u64).with_style(
            indicatif::ProgressStyle::with_template(
                "test-time SIFT [{bar:30}] {pos}/{len} images {per_sec}",
            )
            .expect("template"),
        );
        epirank_geometry::estimate::set_opencv_threads(1)?;
        let out = (0..manifest.len())
            .into_par_iter()
            .map(|i| {
                let path = manifest.image_path(i);
                let mask = if masked {
                    Some(manifest.mask_path(i).with_context(|| {
                        format!(
                            "{} line {}: the masked setting needs a mask",
                            manifest.source.display(),
                            i + 1
                        )
                    })?)
                } else {
                    None
                };
                let grey = decode_grey(&path, mask.as_deref().map(|m| (m, fill)))?;
                let f = detect(gray_view(&grey), config, &manifest.records[i].path)
                    .with_context(|| path.display().to_string())?;
                let t = test_plan(grey.width(), grey.height(), size).transform()?;
                bar.inc(1);
                Ok((f, t))
            })
            .collect::<Result<Vec<_>>>()?;
        bar.finish_and_clear();
        let (feats, transforms) = out.into_iter().unzip();
        Ok(Self {
            feats,
            transforms,
            config: config.clone(),
            done: Mutex::new(HashMap::new()),
        })
    }

    /// The reliable estimate of the ordered pair (`x_bᵀ F x_a = 0`) in the
    /// network inputs' pixels, or `None`.
    pub fn f(&self, a: usize, b: usize) -> Result<Option<Matrix3<f64>>> {
        if let Some(f) = self.done.lock().expect("not poisoned").get(&(a, b)) {
            return Ok(*f);
        }
        let e = estimate_from_features(&self.feats[a], &self.feats[b], &self.config)?;
        let f = match (e.f, e.reliable) {
            (Some(f), true) => Some(transform_fundamental(
                &f,
                &self.transforms[a],
                &self.transforms[b],
            )?),
            _ => None,
        };
        self.done.lock().expect("not poisoned").insert((a, b), f);
        Ok(f)
    }

    /// `(pairs estimated, reliable ones)` so far.
    pub fn counts(&self) -> (usize, usize) {
        let d = self.done.lock().expect("not poisoned");
        (d.len(), d.values().filter(|f| f.is_some()).count())
    }
}
