//! The image pipeline: decode (EXIF orientation honoured), optional
//! background masking, geometric transform (test-time resize + centre crop,
//! or training RandomResizedCrop + horizontal flip), ImageNet normalisation,
//! and parallel loading behind a bounded queue.
//!
//! Every geometric step returns the [`ImageTransform`] it applied, so the
//! image's camera and the pair's fundamental matrix follow it through
//! `epirank-geometry` (`K' = A K`, `F' = A₂⁻ᵀ F A₁⁻¹`; paper Sec. 5.2).
//!
//! Test-time geometry: the shorter side is resized to `size`, then the
//! central `size × size` window is kept, so a non-square image loses the two
//! ends of its longer side (never distorted, never padded).
//!
//! Masking (Table 1, "masked backgrounds"): pixels whose mask value is below
//! [`MASK_THRESHOLD`] are set to the normalisation's mean colour before resizing,
//! so they become 0 after normalisation (up to 8-bit rounding, < 0.01).
//!
//! Cameras refer to the image as stored in the file. EXIF orientation is
//! applied for display-correct pixels; a record that has a camera *and* an
//! EXIF rotation is refused, since the camera's frame would be ambiguous.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};

use epirank_geometry::ImageTransform;
use image::imageops::FilterType;
use image::{GrayImage, RgbImage};
use rand::Rng;
use rayon::prelude::*;

/// Per-channel input normalisation `(x/255 − mean) / std` (RGB). Each
/// backbone has its own (the model crate states which).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalization {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// ImageNet mean/std, the torchvision convention (ResNet-50).
pub const IMAGENET: Normalization = Normalization {
    mean: [0.485, 0.456, 0.406],
    std: [0.229, 0.224, 0.225],
};

impl Normalization {
    /// The mean as an 8-bit colour: masked backgrounds are filled with it.
    pub fn mean_colour(&self) -> [u8; 3] {
        self.mean
            .map(|m| (m * 255.0).round().clamp(0.0, 255.0) as u8)
    }
}
/// Mask values below this are background.
pub const MASK_THRESHOLD: u8 = 128;
/// RandomResizedCrop area range (fraction of the image).
pub const CROP_SCALE: (f64, f64) = (0.25, 1.0);
/// RandomResizedCrop aspect-ratio range (w / h).
pub const CROP_RATIO: (f64, f64) = (3.0 / 4.0, 4.0 / 3.0);
/// Attempts at a random crop before falling back to a centre crop (torchvision).
const CROP_ATTEMPTS: usize = 10;

/// Errors of the image pipeline; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{path}: cannot read image: {reason}")]
    Decode { path: PathBuf, reason: String },
    #[error("{path}: mask is {mw}×{mh} but the image is {iw}×{ih}")]
    MaskSize {
        path: PathBuf,
        mw: u32,
        mh: u32,
        iw: u32,
        ih: u32,
    },
    #[error("{path}: image has EXIF orientation {orientation} and a camera; re-save it upright or drop the camera")]
    OrientedWithCamera { path: PathBuf, orientation: u32 },
    #[error("{0}")]
    Geometry(#[from] epirank_geometry::GeometryError),
}

type Result<T> = std::result::Result<T, PipelineError>;

/// Reads the EXIF orientation tag (1–8), 1 when absent.
pub fn exif_orientation(path: &Path) -> u32 {
    let Ok(file) = std::fs::File::open(path) else {
        return 1;
    };
    let mut reader = std::io::BufReader::new(file);
    exif::Reader::new()
        .read_from_container(&mut reader)
        .ok()
        .and_then(|e| {
            e.get_field(exif::Tag::Orientation, exif::In::PRIMARY)
                .and_then(|f| f.value.get_uint(0))
        })
        .filter(|o| (1..=8).contains(o))
        .unwrap_or(1)
}

fn orient(img: image::DynamicImage, orientation: u32) -> image::DynamicImage {
    match orientation {
        2 => img.fliph(),
        3 => img.rotate180(),
        4 => img.flipv(),
        5 => img.rotate90().fliph(),
        6 => img.rotate90(),
        7 => img.rotate270().fliph(),
        8 => img.rotate270(),
        _ => img,
    }
}

/// Decodes an RGB image, upright per its EXIF orientation. Returns the
/// image and the orientation that was applied.
pub fn decode_rgb(path: &Path) -> Result<(RgbImage, u32)> {
    let img = image::ImageReader::open(path)
        .map_err(|e| PipelineError::Decode {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?
        .with_guessed_format()
        .map_err(|e| PipelineError::Decode {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?
        .decode()
        .map_err(|e| PipelineError::Decode {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
    let o = exif_orientation(path);
    Ok((orient(img, o).to_rgb8(), o))
}

/// Decodes an image upright, fills its background with `fill` where a
/// `mask` is given (the masked setting), and converts it to grey: what the
/// image-only `F` estimator sees.
pub fn decode_grey(path: &Path, mask: Option<(&Path, [u8; 3])>) -> Result<GrayImage> {
    let (mut rgb, _) = decode_rgb(path)?;
    if let Some((mp, fill)) = mask {
        mask_background(&mut rgb, &decode_mask(mp)?, mp, fill)?;
    }
    Ok(image::DynamicImage::ImageRgb8(rgb).to_luma8())
}

/// Decodes a mask as 8-bit grayscale.
pub fn decode_mask(path: &Path) -> Result<GrayImage> {
    image::open(path)
        .map(|m| m.to_luma8())
        .map_err(|e| PipelineError::Decode {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
}

/// Sets background pixels (mask < [`MASK_THRESHOLD`]) to `fill`.
pub fn mask_background(
    img: &mut RgbImage,
    mask: &GrayImage,
    mask_path: &Path,
    fill: [u8; 3],
) -> Result<()> {
    if img.dimensions() != mask.dimensions() {
        return Err(PipelineError::MaskSize {
            path: mask_path.to_path_buf(),
            mw: mask.width(),
            mh: mask.height(),
            iw: img.width(),
            ih: img.height(),
        });
    }
    for (p, m) in img.pixels_mut().zip(mask.pixels()) {
        if m.0[0] < MASK_THRESHOLD {
            p.0 = fill;
        }
    }
    Ok(())
}

/// One geometric step, applied literally to pixels and mirrored exactly by
/// the [`ImageTransform`] of `epirank-geometry` (the `image` crate's
/// resampling uses the same pixel-centre convention).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Op {
    /// Keep the `w × h` window whose top-left pixel is `(x0, y0)`.
    Crop { x0: u32, y0: u32, w: u32, h: u32 },
    /// Resample to `w × h` (triangle filter, antialiased when shrinking).
    Resize { w: u32, h: u32 },
    /// Mirror left to right.
    HFlip,
}

/// A sequence of [`Op`]s from an image of a given size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plan {
    pub in_width: u32,
    pub in_height: u32,
    pub ops: Vec<Op>,
}

impl Plan {
    /// The pixel map of the whole plan.
    pub fn transform(&self) -> Result<ImageTransform> {
        let mut t = ImageTransform::identity(self.in_width, self.in_height)?;
        for op in &self.ops {
            let (w, h) = (t.out_width, t.out_height);
            let step = match *op {
                Op::Crop {
                    x0,
                    y0,
                    w: cw,
                    h: ch,
                } => ImageTransform::crop(w, h, x0, y0, cw, ch)?,
                Op::Resize { w: rw, h: rh } => ImageTransform::resize(w, h, rw, rh)?,
                Op::HFlip => ImageTransform::hflip(w, h)?,
            };
            t = t.then(&step)?;
        }
        Ok(t)
    }

    /// Applies the plan to an image of the plan's input size.
    pub fn apply<P>(
        &self,
        img: &image::ImageBuffer<P, Vec<P::Subpixel>>,
    ) -> Result<image::ImageBuffer<P, Vec<P::Subpixel>>>
    where
        P: image::Pixel + 'static,
    {
        if img.dimensions() != (self.in_width, self.in_height) {
            return Err(epirank_geometry::GeometryError::SizeMismatch {
                expected_w: self.in_width,
                expected_h: self.in_height,
                got_w: img.width(),
                got_h: img.height(),
            }
            .into());
        }
        self.transform()?; // validates every window against the running size
        let mut cur = img.clone();
        for op in &self.ops {
            cur = match *op {
                Op::Crop { x0, y0, w, h } => {
                    image::imageops::crop_imm(&cur, x0, y0, w, h).to_image()
                }
                Op::Resize { w, h } if (w, h) == cur.dimensions() => cur,
                Op::Resize { w, h } => image::imageops::resize(&cur, w, h, FilterType::Triangle),
                Op::HFlip => image::imageops::flip_horizontal(&cur),
            };
        }
        Ok(cur)
    }
}

/// The test-time plan of a `w × h` image: shorter side → `size`, then the
/// central `size × size` window.
pub fn test_plan(w: u32, h: u32, size: u32) -> Plan {
    let scale = size as f64 / w.min(h) as f64;
    let rw = ((w as f64 * scale).round() as u32).max(size);
    let rh = ((h as f64 * scale).round() as u32).max(size);
    Plan {
        in_width: w,
        in_height: h,
        ops: vec![
            Op::Resize { w: rw, h: rh },
            Op::Crop {
                x0: (rw - size) / 2,
                y0: (rh - size) / 2,
                w: size,
                h: size,
            },
        ],
    }
}

/// A crop window `(x0, y0, w, h)` drawn as torchvision's RandomResizedCrop.
pub fn random_crop_window<R: Rng>(rng: &mut R, w: u32, h: u32) -> (u32, u32, u32, u32) {
    let area = w as f64 * h as f64;
    let (lr0, lr1) = (CROP_RATIO.0.ln(), CROP_RATIO.1.ln());
    for _ in 0..CROP_ATTEMPTS {
        let target = area * rng.gen_range(CROP_SCALE.0..=CROP_SCALE.1);
        let ratio = rng.gen_range(lr0..=lr1).exp();
        let cw = (target * ratio).sqrt().round() as u32;
        let ch = (target / ratio).sqrt().round() as u32;
        if cw > 0 && ch > 0 && cw <= w && ch <= h {
            return (rng.gen_range(0..=w - cw), rng.gen_range(0..=h - ch), cw, ch);
        }
    }
    // Fallback: the largest centred window within the ratio range.
    let r = w as f64 / h as f64;
    let (cw, ch) = if r < CROP_RATIO.0 {
        (w, ((w as f64 / CROP_RATIO.0).round() as u32).clamp(1, h))
    } else if r > CROP_RATIO.1 {
        (((h as f64 * CROP_RATIO.1).round() as u32).clamp(1, w), h)
    } else {
        (w, h)
    };
    ((w - cw) / 2, (h - ch) / 2, cw, ch)
}

/// A training plan: random resized crop to `size × size`, then a
/// horizontal flip with probability ½.
pub fn train_plan<R: Rng>(rng: &mut R, w: u32, h: u32, size: u32) -> Plan {
    let (x0, y0, cw, ch) = random_crop_window(rng, w, h);
    let mut ops = vec![
        Op::Crop {
            x0,
            y0,
            w: cw,
            h: ch,
        },
        Op::Resize { w: size, h: size },
    ];
    if rng.gen_bool(0.5) {
        ops.push(Op::HFlip);
    }
    Plan {
        in_width: w,
        in_height: h,
        ops,
    }
}

/// Normalises an RGB image to a CHW `f32` buffer.
pub fn to_chw_normalised(img: &RgbImage, norm: &Normalization) -> Vec<f32> {
    let (w, h) = img.dimensions();
    let plane = (w * h) as usize;
    let mut out = vec![0f32; 3 * plane];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = (p.0[c] as f32 / 255.0 - norm.mean[c]) / norm.std[c];
        }
    }
    out
}

/// What to load for one sample.
#[derive(Debug, Clone)]
pub struct LoadJob {
    pub image: PathBuf,
    /// Mask to black out the background with, for the masked setting.
    pub mask: Option<PathBuf>,
    /// Whether the record carries a camera (EXIF rotations are then refused).
    pub has_camera: bool,
    /// `None`: the test-time transform; `Some(seed)`: a training transform
    /// drawn from this seed (so a sample's augmentation is reproducible).
    pub augment_seed: Option<u64>,
}

/// A loaded, transformed, normalised sample.
#[derive(Debug, Clone)]
pub struct Sample {
    /// CHW, `3 × size × size`, normalised.
    pub pixels: Vec<f32>,
    /// The geometric transform applied (from the file's pixels).
    pub transform: ImageTransform,
}

/// Loads one sample.
pub fn load_sample(job: &LoadJob, size: u32, norm: &Normalization) -> Result<Sample> {
    use rand::SeedableRng;
    let (mut img, orientation) = decode_rgb(&job.image)?;
    if orientation != 1 && job.has_camera {
        return Err(PipelineError::OrientedWithCamera {
            path: job.image.clone(),
            orientation,
        });
    }
    if let Some(m) = &job.mask {
        let mask = decode_mask(m)?;
        mask_background(&mut img, &mask, m, norm.mean_colour())?;
    }
    let (w, h) = img.dimensions();
    let plan = match job.augment_seed {
        None => test_plan(w, h, size),
        Some(seed) => train_plan(
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed),
            w,
            h,
            size,
        ),
    };
    let out = plan.apply(&img)?;
    Ok(Sample {
        pixels: to_chw_normalised(&out, norm),
        transform: plan.transform()?,
    })
}

/// What to do with a missing or corrupt file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnError {
    /// Stop with the error (default): never a silently shorter dataset.
    Fail,
    /// Skip the sample; the batch reports it in `skipped`.
    Skip,
}

/// One batch from [`Loader`]: samples with their job indices, in order.
#[derive(Debug)]
pub struct Batch {
    pub indices: Vec<usize>,
    pub samples: Vec<Sample>,
    /// Jobs skipped under [`OnError::Skip`], with their errors.
    pub skipped: Vec<(usize, String)>,
}

/// Loads jobs in batches on a background thread (samples of a batch decode
/// in parallel with rayon) and hands them over through a bounded queue of
/// `queue` batches, in job order.
pub struct Loader {
    rx: Receiver<Result<Batch>>,
}

impl Loader {
    /// Starts loading `jobs` in batches of `batch_size` at `size` px.
    pub fn start(
        jobs: Vec<LoadJob>,
        size: u32,
        norm: Normalization,
        batch_size: usize,
        queue: usize,
        on_error: OnError,
    ) -> Self {
        let (tx, rx) = sync_channel(queue.max(1));
        let batch_size = batch_size.max(1);
        std::thread::spawn(move || {
            for (b, chunk) in jobs.chunks(batch_size).enumerate() {
                let base = b * batch_size;
                let results: Vec<Result<Sample>> = chunk
                    .par_iter()
                    .map(|j| load_sample(j, size, &norm))
                    .collect();
                let mut batch = Batch {
                    indices: Vec::new(),
                    samples: Vec::new(),
                    skipped: Vec::new(),
                };
                let mut failure = None;
                for (k, r) in results.into_iter().enumerate() {
                    match r {
                        Ok(s) => {
                            batch.indices.push(base + k);
                            batch.samples.push(s);
                        }
                        Err(e) if on_error == OnError::Skip => {
                            batch.skipped.push((base + k, e.to_string()))
                        }
                        Err(e) => {
                            failure = Some(e);
                            break;
                        }
                    }
                }
                let msg = match failure {
                    Some(e) => Err(e),
                    None => Ok(batch),
                };
                let stop = msg.is_err();
                if tx.send(msg).is_err() || stop {
                    return; // receiver gone, or an error ends the stream
                }
            }
        });
        Self { rx }
    }
}

impl Iterator for Loader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Self::Item> {
        self.rx.recv().ok()
    }
}
