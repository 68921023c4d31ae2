//! Pseudo ground-truth epipolar geometry (paper Sec. 5.2): `F` estimated
//! from the images alone for every ordered pair of views of the same
//! instance in a manifest, for datasets without camera poses (SOP) or to
//! test how far estimated geometry can stand in for the true one.
//!
//! # Artefact (`epirank-pseudo-geometry/1`)
//!
//! One JSON file, written atomically when every pair is done:
//!
//! ```text
//! {"format": "epirank-pseudo-geometry/1",
//!  "manifest": "runs/co3d-retrieve/train.jsonl", "manifest_hash": "<sha256>",
//!  "estimator": {…EstimatorConfig…},
//!  "images": [{"path": "mug/mug_000/images/frame000001.jpg", "width": 224, "height": 224, "keypoints": 143}, …],
//!  "pairs": [{"image1": "<path>", "image2": "<path>", "f": [[…],[…],[…]] | null,
//!             "matches": 41, "inliers": 23, "reliable": true}, …],
//!  "summary": {"instances": …, "images": …, "pairs": …, "reliable": …,
//!              "seconds": <one core's time>, "ms_per_pair": …}}
//! ```
//!
//! Paths are the manifest's (relative to its dataset root), so a
//! sub-manifest (the training part left after validation is carved) finds
//! its pairs. `f` maps points of `image1` (its original, EXIF-upright
//! pixels) to lines in `image2`: `x₂ᵀ F x₁ = 0`. Only `reliable` pairs are
//! meant to train the Epipolar Loss.
//!
//! While it runs, finished instances are appended to `<out>.partial.jsonl`
//! (first line: the settings); an interrupted run resumes from it, dropping
//! a torn last line, and refuses a partial file made with other settings.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use epirank_geometry::estimate::{detect, estimate_from_features, EstimatorConfig, GrayImage};
use epirank_geometry::json::{matrix3_from_json, matrix3_to_json};
use nalgebra::Matrix3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{DataError, Result};
use crate::manifest::Manifest;

/// The artefact's format tag.
pub const FORMAT: &str = "epirank-pseudo-geometry/1";

/// One image's original size and SIFT keypoint count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PseudoImage {
    pub path: String,
    pub width: u32,
    pub height: u32,
    pub keypoints: usize,
}

/// One ordered pair's estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PseudoPair {
    pub image1: String,
    pub image2: String,
    /// Row-major `F`, or `null`.
    pub f: Option<Value>,
    pub matches: usize,
    pub inliers: usize,
    pub reliable: bool,
}

/// Totals of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PseudoSummary {
    pub instances: usize,
    pub images: usize,
    pub pairs: usize,
    pub reliable: usize,
    /// Worker time of the estimation summed over workers (this run and any
    /// it resumed): what one core spends.
    pub seconds: f64,
    /// One core's time per pair, the images' SIFT shared among their pairs.
    pub ms_per_pair: f64,
}

impl PseudoSummary {
    pub fn reliable_fraction(&self) -> f64 {
        if self.pairs == 0 {
            0.0
        } else {
            self.reliable as f64 / self.pairs as f64
        }
    }
}

/// The whole artefact (module docs).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PseudoGeometry {
    pub format: String,
    pub manifest: PathBuf,
    pub manifest_hash: String,
    pub estimator: EstimatorConfig,
    pub images: Vec<PseudoImage>,
    pub pairs: Vec<PseudoPair>,
    pub summary: PseudoSummary,
}

/// The first line of the partial file: what the run was started with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct PartialHeader {
    format: String,
    manifest_hash: String,
    estimator: EstimatorConfig,
}

/// One finished instance in the partial file.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct InstanceResult {
    instance: String,
    images: Vec<PseudoImage>,
    pairs: Vec<PseudoPair>,
    seconds: f64,
}

/// The estimator's view of a decoded grey image.
pub fn gray_view(g: &image::GrayImage) -> GrayImage<'_> {
    GrayImage {
        width: g.width(),
        height: g.height(),
        data: g.as_raw(),
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DataError + '_ {
    move |source| DataError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The partial file of `out`.
pub fn partial_path(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".partial.jsonl");
    PathBuf::from(s)
}

/// Instances of `manifest` with at least two views, in manifest order of
/// first appearance: `(instance, record indices)`.
fn instances(manifest: &Manifest) -> Vec<(String, Vec<usize>)> {
    let mut order: Vec<String> = Vec::new();
    let mut by: HashMap<&str, Vec<usize>> = HashMap::new();
    for (i, r) in manifest.records.iter().enumerate() {
        let e = by.entry(r.instance.as_str()).or_default();
        if e.is_empty() {
            order.push(r.instance.clone());
        }
        e.push(i);
    }
    order
        .into_iter()
        .filter_map(|name| {
            let ix = by.remove(name.as_str())?;
            (ix.len() >= 2).then_some((name, ix))
        })
        .collect()
}

/// SIFT of each view, then every ordered pair.
fn run_instance(
    manifest: &Manifest,
    name: &str,
    ix: &[usize],
    config: &EstimatorConfig,
) -> Result<InstanceResult> {
    let t = Instant::now();
    let mut images = Vec::with_capacity(ix.len());
    let mut feats = Vec::with_capacity(ix.len());
    for &i in ix {
        let path = manifest.image_path(i);
        let grey = crate::pipeline::decode_grey(&path, None).map_err(|e| DataError::Format {
            path: path.clone(),
            reason: format!("{e}; fix or remove the image in the manifest"),
        })?;
        let f = detect(gray_view(&grey), config, &manifest.records[i].path).map_err(|e| {
            DataError::Geometry {
                context: path.display().to_string(),
                source: e,
            }
        })?;
        images.push(PseudoImage {
            path: manifest.records[i].path.clone(),
            width: grey.width(),
            height: grey.height(),
            keypoints: f.len(),
        });
        feats.push(f);
    }
    let mut pairs = Vec::with_capacity(ix.len() * (ix.len() - 1));
    for a in 0..ix.len() {
        for b in 0..ix.len() {
            if a == b {
                continue;
            }
            let e = estimate_from_features(&feats[a], &feats[b], config).map_err(|e| {
                DataError::Geometry {
                    context: format!("{} → {}", images[a].path, images[b].path),
                    source: e,
                }
            })?;
            pairs.push(PseudoPair {
                image1: images[a].path.clone(),
                image2: images[b].path.clone(),
                f: e.f.as_ref().map(matrix3_to_json),
                matches: e.matches,
                inliers: e.inliers,
                reliable: e.reliable,
            });
        }
    }
    Ok(InstanceResult {
        instance: name.to_string(),
        images,
        pairs,
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// Reads the finished instances of a partial file, dropping a torn last
/// line; `None` when there is no partial file.
fn read_partial(path: &Path, header: &PartialHeader) -> Result<Option<Vec<InstanceResult>>> {
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let mut lines = text.split_inclusive('\n');
    let first = lines.next().unwrap_or("");
    let found: PartialHeader =
        serde_json::from_str(first.trim()).map_err(|_| DataError::Format {
            path: path.to_path_buf(),
            reason: "not a pseudo-geometry partial file (bad first line); delete it to start over"
                .into(),
        })?;
    if found.manifest_hash != header.manifest_hash {
        return Err(DataError::Format {
            path: path.to_path_buf(),
            reason: format!(
                "started from another manifest (hash {}); delete it or choose another --out",
                &found.manifest_hash[..12.min(found.manifest_hash.len())]
            ),
        });
    }
    if found != *header {
        return Err(DataError::Format {
            path: path.to_path_buf(),
            reason: format!(
                "started with other estimator settings ({}); delete it or re-run with them",
                serde_json::to_string(&found.estimator).unwrap_or_default()
            ),
        });
    }
    let mut done = Vec::new();
    for line in lines {
        // A line without its newline was torn by an interrupted write.
        if !line.ends_with('\n') {
            break;
        }
        match serde_json::from_str::<InstanceResult>(line.trim()) {
            Ok(r) => done.push(r),
            Err(_) => break,
        }
    }
    Ok(Some(done))
}

fn partial_text(header: &PartialHeader, done: &[InstanceResult]) -> String {
    let mut s = serde_json::to_string(header).expect("header serialises") + "\n";
    for r in done {
        s += &(serde_json::to_string(r).expect("result serialises") + "\n");
    }
    s
}

/// Estimates `F` for every ordered pair of views of each instance of
/// `manifest` (with `threads` workers; 0: rayon's default) into `out`
/// (module docs), resuming from `<out>.partial.jsonl`. `progress(done,
/// total)` counts pairs. An existing complete `out` made with the same
/// manifest and settings is returned as is.
pub fn build_pseudo_geometry(
    manifest: &Manifest,
    config: &EstimatorConfig,
    out: &Path,
    threads: usize,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<PseudoGeometry> {
    config
        .validate()
        .map_err(|e| DataError::InvalidArgument(e.to_string()))?;
    let header = PartialHeader {
        format: FORMAT.into(),
        manifest_hash: manifest.hash.clone(),
        estimator: config.clone(),
    };
    if out.is_file() {
        let pg = read_pseudo_geometry(out)?;
        if pg.manifest_hash == manifest.hash && pg.estimator == *config {
            return Ok(pg);
        }
        return Err(DataError::Format {
            path: out.to_path_buf(),
            reason: "exists and was made from another manifest or with other settings; choose another --out or delete it".into(),
        });
    }
    let todo_all = instances(manifest);
    if todo_all.is_empty() {
        return Err(DataError::InvalidArgument(format!(
            "{}: no instance has two or more views, so there is no pair to estimate",
            manifest.source.display()
        )));
    }
    let total: usize = todo_all
        .iter()
        .map(|(_, ix)| ix.len() * (ix.len() - 1))
        .sum();
    let partial = partial_path(out);
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let mut done = read_partial(&partial, &header)?.unwrap_or_default();
    // Rewrite the partial file without any torn line before appending.
    crate::fsutil::write_atomic(&partial, partial_text(&header, &done).as_bytes())?;
    let finished: std::collections::HashSet<String> =
        done.iter().map(|r| r.instance.clone()).collect();
    let todo: Vec<&(String, Vec<usize>)> = todo_all
        .iter()
        .filter(|(n, _)| !finished.contains(n))
        .collect();
    let mut count: usize = done.iter().map(|r| r.pairs.len()).sum();
    progress(count, total);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| DataError::InvalidArgument(format!("thread pool: {e}")))?;
    // OpenCV's own pool would fight rayon's.
    epirank_geometry::estimate::set_opencv_threads(1)
        .map_err(|e| DataError::InvalidArgument(e.to_string()))?;
    let chunk = 4 * pool.current_num_threads().max(1);
    let mut file = std::fs::OpenOptions::new()
        .append(true)
        .open(&partial)
        .map_err(io(&partial))?;
    for part in todo.chunks(chunk) {
        let results: Vec<InstanceResult> = pool.install(|| {
            part.par_iter()
                .map(|(name, ix)| run_instance(manifest, name, ix, config))
                .collect::<Result<Vec<_>>>()
        })?;
        let mut text = String::new();
        for r in &results {
            text += &(serde_json::to_string(r).expect("result serialises") + "\n");
            count += r.pairs.len();
        }
        file.write_all(text.as_bytes()).map_err(io(&partial))?;
        file.flush().map_err(io(&partial))?;
        done.extend(results);
        progress(count, total);
    }
    drop(file);
    // Manifest order, whatever order the instances finished in.
    let rank: HashMap<&str, usize> = todo_all
        .iter()
        .enumerate()
        .map(|(k, (n, _))| (n.as_str(), k))
        .collect();
    done.sort_by_key(|r| rank.get(r.instance.as_str()).copied().unwrap_or(usize::MAX));
    let seconds: f64 = done.iter().map(|r| r.seconds).sum::<f64>();
    let pairs: Vec<PseudoPair> = done.iter().flat_map(|r| r.pairs.clone()).collect();
    let images: Vec<PseudoImage> = done.iter().flat_map(|r| r.images.clone()).collect();
    let reliable = pairs.iter().filter(|p| p.reliable).count();
    let summary = PseudoSummary {
        instances: done.len(),
        images: images.len(),
        pairs: pairs.len(),
        reliable,
        seconds,
        ms_per_pair: if pairs.is_empty() {
            0.0
        } else {
            1e3 * seconds / pairs.len() as f64
        },
    };
    let pg = PseudoGeometry {
        format: FORMAT.into(),
        manifest: manifest.source.clone(),
        manifest_hash: manifest.hash.clone(),
        estimator: config.clone(),
        images,
        pairs,
        summary,
    };
    let text = serde_json::to_string(&pg).expect("artefact serialises") + "\n";
    crate::fsutil::write_atomic(out, text.as_bytes())?;
    std::fs::remove_file(&partial).map_err(io(&partial))?;
    Ok(pg)
}

/// Reads and checks an artefact; errors name the file.
pub fn read_pseudo_geometry(path: &Path) -> Result<PseudoGeometry> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let pg: PseudoGeometry = serde_json::from_str(&text).map_err(|e| DataError::Format {
        path: path.to_path_buf(),
        reason: format!(
            "not a pseudo-geometry file ({e}); make one with `epirank dataset pseudo-geometry`"
        ),
    })?;
    if pg.format != FORMAT {
        return Err(DataError::Format {
            path: path.to_path_buf(),
            reason: format!("format {:?}, expected {FORMAT:?}", pg.format),
        });
    }
    for (k, p) in pg.pairs.iter().enumerate() {
        if let Some(f) = &p.f {
            matrix3_from_json(f, &format!("pairs[{k}].f")).map_err(|e| DataError::Format {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })?;
        }
    }
    Ok(pg)
}

/// Fast lookup of an artefact's reliable `F`s and image sizes.
#[derive(Debug, Clone)]
pub struct PseudoLookup {
    f: HashMap<(String, String), Matrix3<f64>>,
    sizes: BTreeMap<String, (u32, u32)>,
    /// The artefact's manifest hash.
    pub manifest_hash: String,
    pub pairs: usize,
    pub reliable: usize,
}

impl PseudoLookup {
    pub fn new(pg: &PseudoGeometry) -> PseudoLookup {
        let mut f = HashMap::new();
        for p in pg.pairs.iter().filter(|p| p.reliable) {
            if let Some(m) = p.f.as_ref().and_then(|v| matrix3_from_json(v, "f").ok()) {
                f.insert((p.image1.clone(), p.image2.clone()), m);
            }
        }
        PseudoLookup {
            f,
            sizes: pg
                .images
                .iter()
                .map(|i| (i.path.clone(), (i.width, i.height)))
                .collect(),
            manifest_hash: pg.manifest_hash.clone(),
            pairs: pg.pairs.len(),
            reliable: pg.pairs.iter().filter(|p| p.reliable).count(),
        }
    }

    /// The reliable `F` of the ordered pair (`x₂ᵀ F x₁ = 0`), if any.
    pub fn reliable_f(&self, image1: &str, image2: &str) -> Option<&Matrix3<f64>> {
        self.f.get(&(image1.to_string(), image2.to_string()))
    }

    /// Original (upright) size of an image of the artefact.
    pub fn size(&self, image: &str) -> Option<(u32, u32)> {
        self.sizes.get(image).copied()
    }

    /// Whether the artefact was made from `manifest` or the manifest it was
    /// carved from (a sub-manifest's hash is `<parent>:<part>`).
    pub fn covers(&self, manifest: &Manifest) -> bool {
        manifest.hash == self.manifest_hash
            || manifest
                .hash
                .strip_prefix(self.manifest_hash.as_str())
                .is_some_and(|rest| rest.starts_with(':'))
    }
}

/// Settings of [`accuracy`].
#[derive(Debug, Clone)]
pub struct AccuracyOptions {
    /// Target baselines in degrees: the angle at the object centre between
    /// the two camera centres.
    pub baselines: Vec<f64>,
    /// A pair counts for a target when its baseline is within this many
    /// degrees of it.
    pub tolerance: f64,
    /// At most this many pairs per target (one per instance, in manifest order).
    pub pairs: usize,
    /// Fill the background with the ImageNet mean colour through the masks
    /// (the masked setting, as in the image pipeline).
    pub masked: bool,
    /// Guide grid side for the guide-coverage measure.
    pub grid: usize,
}

/// One row of [`accuracy`]: the estimator against the cameras at one baseline.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyRow {
    pub baseline: f64,
    /// Mean baseline of the pairs actually used.
    pub mean_baseline: f64,
    pub pairs: usize,
    pub reliable: usize,
    /// Ground-truth correspondences (visible point-cloud points of reliable
    /// pairs): median and 90th percentile of their distance in pixels to
    /// the estimated epipolar line (`F x₁` in image 2).
    pub median_px: f64,
    pub p90_px: f64,
    /// Share of those correspondences whose cell pair the estimated `F`'s
    /// guide `G12` marks (the true guide marks all of them, up to the grid).
    pub guide_hit: f64,
    /// Chance level of `guide_hit`: the share of all cell pairs those
    /// guides mark.
    pub guide_density: f64,
    pub correspondences: usize,
    /// One core's time per pair (SIFT of both images included).
    pub ms_per_pair: f64,
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Estimator accuracy against ground truth on the sequences of a
/// CO3Dv2-layout dataset: for each instance of `manifest` (whose dataset
/// root holds the sequences, as CO3D-Retrieve's manifests record), a pair of
/// its sequence's frames near each target baseline, estimated from the
/// images and compared with the cameras on the point cloud's visible points.
pub fn accuracy(
    manifest: &Manifest,
    config: &EstimatorConfig,
    options: &AccuracyOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<AccuracyRow>> {
    use crate::co3d::{read_frame_annotations, FrameAnnotation};
    use epirank_geometry::{epipolar_guides, point_line_distance, GuideRule};
    use nalgebra::Point3;
    let root = &manifest.root;
    let mut seen = std::collections::BTreeSet::new();
    let mut names: Vec<(String, String)> = Vec::new();
    for r in &manifest.records {
        if seen.insert(r.instance.clone()) {
            names.push((r.category.clone(), r.instance.clone()));
        }
    }
    let mut frames_of: HashMap<String, Vec<FrameAnnotation>> = HashMap::new();
    struct Acc {
        base: Vec<f64>,
        pairs: usize,
        reliable: usize,
        d: Vec<f64>,
        hit: usize,
        density: Vec<f64>,
        secs: f64,
    }
    let mut acc: Vec<Acc> = options
        .baselines
        .iter()
        .map(|_| Acc {
            base: Vec::new(),
            pairs: 0,
            reliable: 0,
            d: Vec::new(),
            hit: 0,
            density: Vec::new(),
            secs: 0.0,
        })
        .collect();
    let norm_fill = crate::pipeline::IMAGENET.mean_colour();
    let load = |seq: &str, category: &str, f: &FrameAnnotation| -> Result<image::GrayImage> {
        let path = root.join(&f.image.path);
        let mask = if options.masked {
            let m = f.mask.as_ref().ok_or_else(|| DataError::Format {
                path: root.join(category),
                reason: format!(
                    "frame {} of {seq} has no mask for the masked setting",
                    f.frame_number
                ),
            })?;
            Some(root.join(&m.path))
        } else {
            None
        };
        crate::pipeline::decode_grey(&path, mask.as_deref().map(|m| (m, norm_fill))).map_err(|e| {
            DataError::Format {
                path: path.clone(),
                reason: e.to_string(),
            }
        })
    };
    for (done, (category, instance)) in names.iter().enumerate() {
        progress(done, names.len());
        if acc.iter().all(|a| a.pairs >= options.pairs) {
            break;
        }
        if !frames_of.contains_key(category) {
            frames_of.insert(category.clone(), read_frame_annotations(root, category)?);
        }
        let seq = instance.rsplit('/').next().unwrap_or(instance);
        let mut frames: Vec<&FrameAnnotation> = frames_of[category]
            .iter()
            .filter(|f| f.sequence_name == seq)
            .collect();
        frames.sort_by_key(|f| f.frame_number);
        if frames.len() < 2 {
            continue;
        }
        let cams = frames
            .iter()
            .map(|f| crate::co3d_retrieve::camera_of(root, category, f))
            .collect::<Result<Vec<_>>>()?;
        let ply = root.join(category).join(seq).join("pointcloud.ply");
        if !ply.is_file() {
            continue;
        }
        let pts: Vec<Point3<f64>> = crate::ply::read_ply_points(&ply)?
            .iter()
            .map(|p| Point3::new(p[0], p[1], p[2]))
            .collect();
        let centre = Point3::from(
            pts.iter()
                .fold(nalgebra::Vector3::zeros(), |a, p| a + p.coords)
                / pts.len() as f64,
        );
        let tol = epirank_geometry::overlap::VISIBILITY_TOLERANCE
            * epirank_geometry::overlap::diameter(&pts);
        let angle = |a: usize, b: usize| {
            let (u, v) = (cams[a].centre() - centre, cams[b].centre() - centre);
            (u.dot(&v) / (u.norm() * v.norm()))
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        };
        // Frame 0 is one side of every target's pair: decode it and find
        // the points it sees once per instance, when first needed.
        let mut first_image: Option<image::GrayImage> = None;
        let mut first_seen: Option<Vec<bool>> = None;
        for (k, &target) in options.baselines.iter().enumerate() {
            if acc[k].pairs >= options.pairs {
                continue;
            }
            // From the first frame, the frame nearest the target baseline.
            let Some((b, ang)) = (1..frames.len())
                .map(|b| (b, angle(0, b)))
                .min_by(|x, y| (x.1 - target).abs().total_cmp(&(y.1 - target).abs()))
            else {
                continue;
            };
            if (ang - target).abs() > options.tolerance {
                continue;
            }
            if first_image.is_none() {
                first_image = Some(load(seq, category, frames[0])?);
            }
            let g1 = first_image.as_ref().expect("decoded above");
            let g2 = load(seq, category, frames[b])?;
            let t = Instant::now();
            let est = epirank_geometry::estimate::estimate(gray_view(g1), gray_view(&g2), config)
                .map_err(|e| DataError::Geometry {
                context: format!(
                    "{instance}: frames {} and {}",
                    frames[0].frame_number, frames[b].frame_number
                ),
                source: e,
            })?;
            let a = &mut acc[k];
            a.secs += t.elapsed().as_secs_f64();
            a.pairs += 1;
            a.base.push(ang);
            let (Some(f), true) = (est.f, est.reliable) else {
                continue;
            };
            a.reliable += 1;
            let (c1, c2) = (&cams[0], &cams[b]);
            let v1 =
                first_seen.get_or_insert_with(|| epirank_geometry::visible_points(&pts, c1, tol));
            let v2 = epirank_geometry::visible_points(&pts, c2, tol);
            let guide = epipolar_guides(
                &f,
                (c1.width, c1.height),
                (c2.width, c2.height),
                options.grid,
                GuideRule::Band,
            )
            .ok();
            if let Some(g) = &guide {
                a.density
                    .push(g.g12.iter().filter(|&&v| v == 1).count() as f64 / g.g12.len() as f64);
            }
            let s = options.grid;
            let cell = |p: &nalgebra::Point2<f64>, w: u32, h: u32| {
                let cx = (((p.x + 0.5) / w as f64) * s as f64)
                    .floor()
                    .clamp(0.0, (s - 1) as f64);
                let cy = (((p.y + 0.5) / h as f64) * s as f64)
                    .floor()
                    .clamp(0.0, (s - 1) as f64);
                cy as usize * s + cx as usize
            };
            for (i, p) in pts.iter().enumerate() {
                if !(v1[i] && v2[i]) {
                    continue;
                }
                let (Some((x1, _)), Some((x2, _))) = (c1.project(p), c2.project(p)) else {
                    continue;
                };
                a.d.push(point_line_distance(&f, &x1, &x2));
                if let Some(g) = &guide {
                    let n = s * s;
                    if g.g12[cell(&x1, c1.width, c1.height) * n + cell(&x2, c2.width, c2.height)]
                        == 1
                    {
                        a.hit += 1;
                    }
                }
            }
        }
    }
    progress(names.len(), names.len());
    Ok(options
        .baselines
        .iter()
        .zip(acc)
        .map(|(&baseline, mut a)| {
            let n = a.d.len();
            AccuracyRow {
                baseline,
                mean_baseline: a.base.iter().sum::<f64>() / a.base.len().max(1) as f64,
                pairs: a.pairs,
                reliable: a.reliable,
                median_px: percentile(&mut a.d, 0.5),
                p90_px: percentile(&mut a.d, 0.9),
                guide_hit: if n == 0 {
                    f64::NAN
                } else {
                    a.hit as f64 / n as f64
                },
                guide_density: if a.density.is_empty() {
                    f64::NAN
                } else {
                    a.density.iter().sum::<f64>() / a.density.len() as f64
                },
                correspondences: n,
                ms_per_pair: 1e3 * a.secs / a.pairs.max(1) as f64,
            }
        })
        .collect())
}

/// How well an artefact's reliable pairs agree with the cameras, where the
/// manifest has them: the mean intersection-over-union of each reliable
/// pair's guide `G12` (from its estimated `F`, on the original images, an
/// `s × s` grid) with the guide of the cameras' `F` — the Epipolar Loss's
/// target with and without poses — next to the same IoU for a random
/// rank-2 `F` through the pair's intrinsics (chance).
#[derive(Debug, Clone, Serialize)]
pub struct GuideAgreement {
    /// Reliable pairs whose two images have cameras.
    pub pairs: usize,
    pub mean_iou: f64,
    pub chance_iou: f64,
    /// Share of those pairs whose IoU is at least 0.5.
    pub good_fraction: f64,
}

/// [`GuideAgreement`] of `pg`'s reliable pairs (`None` without cameras).
pub fn guide_agreement(
    pg: &PseudoGeometry,
    manifest: &Manifest,
    grid: usize,
    seed: u64,
) -> Option<GuideAgreement> {
    use epirank_geometry::{epipolar_guides, fundamental, random_fundamental, GuideRule};
    use rand::SeedableRng;
    let by_path = manifest.index_by_path();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let iou = |a: &[u8], b: &[u8]| {
        let (mut i, mut u) = (0usize, 0usize);
        for (&x, &y) in a.iter().zip(b) {
            i += usize::from(x == 1 && y == 1);
            u += usize::from(x == 1 || y == 1);
        }
        if u == 0 {
            1.0
        } else {
            i as f64 / u as f64
        }
    };
    let (mut sum, mut chance, mut good, mut n) = (0.0, 0.0, 0usize, 0usize);
    for p in pg.pairs.iter().filter(|p| p.reliable) {
        let (Some(&a), Some(&b)) = (
            by_path.get(p.image1.as_str()),
            by_path.get(p.image2.as_str()),
        ) else {
            continue;
        };
        let (Some(c1), Some(c2)) = (&manifest.records[a].camera, &manifest.records[b].camera)
        else {
            continue;
        };
        let Some(fe) = p.f.as_ref().and_then(|v| matrix3_from_json(v, "f").ok()) else {
            continue;
        };
        let (s1, s2) = ((c1.width, c1.height), (c2.width, c2.height));
        let guide = |f: &Matrix3<f64>| epipolar_guides(f, s1, s2, grid, GuideRule::Band).ok();
        let (Some(ft), Ok(fr)) = (
            fundamental(c1, c2).ok(),
            random_fundamental(&mut rng, &c1.k, &c2.k),
        ) else {
            continue;
        };
        let (Some(ge), Some(gt), Some(gr)) = (guide(&fe), guide(&ft), guide(&fr)) else {
            continue;
        };
        let v = iou(&ge.g12, &gt.g12);
        sum += v;
        chance += iou(&gr.g12, &gt.g12);
        good += usize::from(v >= 0.5);
        n += 1;
    }
    (n > 0).then(|| GuideAgreement {
        pairs: n,
        mean_iou: sum / n as f64,
        chance_iou: chance / n as f64,
        good_fraction: good as f64 / n as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::ManifestRecord;
    use epirank_geometry::Camera;
    use nalgebra::{Matrix3, Point3};

    fn cam(az: f64) -> Camera {
        let eye = Point3::new(4.0 * az.cos(), 4.0 * az.sin(), 1.0);
        let k = Camera::intrinsics(250.0, 250.0, 111.5, 111.5);
        Camera::looking_at(k, &eye, &Point3::origin(), 0.0, 224, 224).unwrap()
    }

    /// Guide agreement is 1 for the cameras' own F, below 1 for its
    /// transpose, near chance for a random F; unreliable pairs do not count.
    #[test]
    fn guide_agreement_scores_true_transposed_and_unreliable_pairs() {
        let cams = [cam(0.0), cam(0.5), cam(1.1)];
        let manifest = Manifest {
            source: "m.jsonl".into(),
            root: ".".into(),
            records: (0..3)
                .map(|i| ManifestRecord {
                    path: format!("{i}.jpg"),
                    instance: "a".into(),
                    category: "c".into(),
                    split: "train".into(),
                    mask: None,
                    camera: Some(cams[i].clone()),
                    extra_view: false,
                })
                .collect(),
            hash: "h".into(),
        };
        let pair = |a: usize, b: usize, f: Matrix3<f64>, reliable: bool| PseudoPair {
            image1: format!("{a}.jpg"),
            image2: format!("{b}.jpg"),
            f: Some(matrix3_to_json(&f)),
            matches: 50,
            inliers: 40,
            reliable,
        };
        let f = |a: usize, b: usize| epirank_geometry::fundamental(&cams[a], &cams[b]).unwrap();
        let mut pg = PseudoGeometry {
            format: FORMAT.into(),
            manifest: "m.jsonl".into(),
            manifest_hash: "h".into(),
            estimator: EstimatorConfig::default(),
            images: Vec::new(),
            pairs: vec![pair(0, 1, f(0, 1), true), pair(1, 2, f(1, 2), true)],
            summary: PseudoSummary {
                instances: 1,
                images: 3,
                pairs: 2,
                reliable: 2,
                seconds: 0.0,
                ms_per_pair: 0.0,
            },
        };
        let g = guide_agreement(&pg, &manifest, 7, 0).unwrap();
        assert_eq!(g.pairs, 2);
        assert!(
            (g.mean_iou - 1.0).abs() < 1e-12 && g.good_fraction == 1.0,
            "{g:?}"
        );
        assert!(g.chance_iou < 0.6, "{g:?}");
        // The transpose (a wrong orientation) scores below the truth.
        pg.pairs = vec![pair(0, 2, f(0, 2).transpose(), true)];
        let g = guide_agreement(&pg, &manifest, 7, 0).unwrap();
        assert!(g.mean_iou < 0.9, "{g:?}");
        // Unreliable pairs are not scored.
        pg.pairs = vec![pair(0, 1, f(0, 1), false)];
        assert!(guide_agreement(&pg, &manifest, 7, 0).is_none());
    }
}
