//! CO3D-Retrieve (paper Sec. 4): from each CO3Dv2 video, five frames about
//! 72° apart around the object; instances split into disjoint train/test
//! halves, stratified by category.
//!
//! Works on the real CO3Dv2 layout — `<root>/<category>/frame_annotations.jgz`
//! (and optionally `<root>/<category>/<sequence>/pointcloud.ply`), paths in
//! the annotations relative to `<root>` — and on `epirank synth` output,
//! which is written in that layout.
//!
//! # Frame selection
//!
//! For each sequence, every frame's viewpoint is converted to an OpenCV
//! camera (`epirank-geometry`'s CO3D conversion). The object centre is the
//! median of the point cloud when the sequence has one, else the point of
//! closest approach of the cameras' optical axes (least squares). The orbit
//! axis is the normal of the best-fit plane of the camera centres. Each
//! frame's *azimuth* is the signed angle of its centre about that axis,
//! measured from the sequence's first frame (lowest frame number). The
//! frames nearest to 0°, 72°, 144°, 216° and 288° are selected (ties: lower
//! frame number). A sequence is skipped when some target has no frame within
//! [`AZIMUTH_TOLERANCE_DEG`] — its coverage of the circle is too small.
//!
//! # More training views
//!
//! With [`Co3dRetrieveOptions::train_views`] = `k` (a multiple of five), each
//! *training* sequence also keeps, beside its five standard views, the
//! frames nearest the other targets `j · 360 / k`° (`j` not a multiple of
//! `k / 5`), each a frame not chosen yet ([`select_extra_views`]); they are
//! marked [`ManifestRecord::extra_view`]. Test sequences keep their five, so
//! the test split is unchanged, and so are the training split's instances
//! and standard views: `k = 5` writes the same files as leaving it out.
//!
//! # Overlap Score
//!
//! For every kept instance whose sequence has a point cloud, the Overlap
//! Score of its five views (`epirank_geometry::overlap`) goes into
//! [`OVERLAP_FILE`] beside the manifests (the manifests themselves are
//! unchanged), and `epirank eval` reports R@1 by its bins.
//!
//! # Split
//!
//! Within each category, sequences (one per object instance) are sorted by
//! name and shuffled with a seeded ChaCha8 generator; the first half
//! (rounded up) is `train`, the rest `test`.
//!
//! For data-scaling experiments the test split can instead be fixed to the
//! instances of an existing `test.jsonl` ([`Co3dRetrieveOptions::test_instances`]:
//! every other sequence trains), and the training split capped per category
//! ([`Co3dRetrieveOptions::train_per_category`], taking sequences in the
//! shuffled order, so that smaller caps give nested subsets). `epirank synth`
//! renders instance `i` identically whatever the instance count, so a larger
//! generation with the default's test instances keeps its test split exactly.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use epirank_geometry::Camera;
use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::Serialize;

use crate::co3d::{list_categories, read_frame_annotations, FrameAnnotation};
use crate::error::{DataError, Result};
use crate::fsutil::write_atomic;
use crate::manifest::{
    count, dataset_info_json, to_jsonl, ManifestRecord, SplitCounts, DATASET_INFO,
};

/// Frames kept per video (paper Sec. 4).
pub const VIEWS_PER_INSTANCE: usize = 5;
/// Angular spacing of the kept frames, degrees (360 / 5).
pub const VIEW_SPACING_DEG: f64 = 72.0;
/// A target azimuth must have a frame within this many degrees, else the
/// sequence's coverage is too small and it is skipped (a quarter spacing,
/// so that the chosen frames are always distinct).
pub const AZIMUTH_TOLERANCE_DEG: f64 = 18.0;
/// The most views [`Co3dRetrieveOptions::train_views`] may ask for.
pub const MAX_TRAIN_VIEWS: usize = 60;

/// The per-instance Overlap Scores (Appendix E) beside the manifests, for
/// the instances whose sequence has a point cloud:
/// `{"format": …, "instances": {"<instance>": score, …}}`.
pub const OVERLAP_FILE: &str = "overlap.json";
/// Format tag of [`OVERLAP_FILE`].
pub const OVERLAP_FORMAT: &str = "epirank-overlap/1";

/// Options of [`build_co3d_retrieve`].
#[derive(Debug, Clone, Default, Serialize)]
pub struct Co3dRetrieveOptions {
    /// Seed of the train/test split.
    pub seed: u64,
    /// Restrict to these categories (all when empty).
    pub categories: Vec<String>,
    /// The test split is exactly these instances (`category/sequence`), its
    /// records in this order (so that the instances of an existing
    /// `test.jsonl`, in file order, reproduce it byte for byte); every other
    /// usable sequence trains. `None`: the seeded halves.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub test_instances: Option<Vec<String>>,
    /// At most this many training instances per category (in the seeded
    /// order); the rest are left out (`unused` in the summary).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_per_category: Option<usize>,
    /// Views per training sequence (module docs, "More training views"): a
    /// multiple of five up to [`MAX_TRAIN_VIEWS`]; `None`: the five.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_views: Option<usize>,
}

/// What [`build_co3d_retrieve`] wrote.
#[derive(Debug, Clone, Serialize)]
pub struct Co3dRetrieveSummary {
    pub root: PathBuf,
    pub train: SplitCounts,
    pub test: SplitCounts,
    pub sequences_seen: usize,
    /// Training sequences left out by `train_per_category`.
    pub unused: usize,
    /// Sequences skipped, with the reason.
    pub skipped: Vec<(String, String)>,
    pub options: Co3dRetrieveOptions,
}

/// One selected frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SelectedFrame {
    pub frame_number: u32,
    /// Azimuth about the orbit axis from the first frame, degrees in [0, 360).
    pub azimuth_deg: f64,
}

/// Point of closest approach of the cameras' optical axes (least squares).
pub fn closest_approach(cameras: &[Camera]) -> Option<Point3<f64>> {
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for c in cameras {
        let d = (c.r.transpose() * Vector3::z()).normalize();
        let p = Matrix3::identity() - d * d.transpose();
        a += p;
        b += p * c.centre().coords;
    }
    a.try_inverse().map(|inv| Point3::from(inv * b))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Object centre: the point cloud's coordinate-wise median, else the
/// cameras' closest approach.
fn object_centre(points: Option<&[[f64; 3]]>, cameras: &[Camera]) -> Option<Point3<f64>> {
    match points {
        Some(p) if !p.is_empty() => Some(Point3::new(
            median(p.iter().map(|x| x[0]).collect()),
            median(p.iter().map(|x| x[1]).collect()),
            median(p.iter().map(|x| x[2]).collect()),
        )),
        _ => closest_approach(cameras),
    }
}

/// Azimuths (degrees, [0, 360), first camera at 0) of cameras about the
/// orbit axis through `centre`. `None` when the centres do not span a plane.
pub fn orbit_azimuths(cameras: &[Camera], centre: &Point3<f64>) -> Option<Vec<f64>> {
    if cameras.len() < 3 {
        return None;
    }
    let cs: Vec<Vector3<f64>> = cameras.iter().map(|c| c.centre().coords).collect();
    let mean = cs.iter().sum::<Vector3<f64>>() / cs.len() as f64;
    let cov = cs.iter().fold(Matrix3::zeros(), |acc, c| {
        acc + (c - mean) * (c - mean).transpose()
    });
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    if eig.eigenvalues[order[1]] <= 1e-9 * eig.eigenvalues[order[2]].max(1e-300) {
        return None; // collinear centres: no orbit plane
    }
    let axis: Vector3<f64> = eig.eigenvectors.column(order[0]).into_owned();
    let flat = |v: Vector3<f64>| v - axis * v.dot(&axis);
    let u = flat(cs[0] - centre.coords);
    if u.norm() < 1e-12 {
        return None;
    }
    let u = u.normalize();
    let w = axis.cross(&u);
    Some(
        cs.iter()
            .map(|c| {
                let v = flat(c - centre.coords);
                v.dot(&w).atan2(v.dot(&u)).to_degrees().rem_euclid(360.0)
            })
            .collect(),
    )
}

fn circular_gap(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// The frame of `frames` (`(frame_number, azimuth_deg)`) nearest `target`°
/// on the circle, ties going to the lower frame number; `None` when empty.
fn nearest_frame<'a>(
    frames: impl Iterator<Item = &'a (u32, f64)>,
    target: f64,
) -> Option<&'a (u32, f64)> {
    frames.min_by(|a, b| {
        circular_gap(a.1, target)
            .total_cmp(&circular_gap(b.1, target))
            .then(a.0.cmp(&b.0))
    })
}

/// Picks the frames nearest 0/72/144/216/288° (module docs). `frames` are
/// `(frame_number, azimuth_deg)`; returns an error string when coverage is
/// too small.
pub fn select_views(frames: &[(u32, f64)]) -> std::result::Result<Vec<SelectedFrame>, String> {
    let mut out = Vec::with_capacity(VIEWS_PER_INSTANCE);
    for k in 0..VIEWS_PER_INSTANCE {
        let target = k as f64 * VIEW_SPACING_DEG;
        let best = nearest_frame(frames.iter(), target).ok_or("no frames")?;
        let gap = circular_gap(best.1, target);
        if gap > AZIMUTH_TOLERANCE_DEG {
            return Err(format!(
                "no frame within {AZIMUTH_TOLERANCE_DEG}° of {target}° (nearest is {gap:.1}° away): coverage too small"
            ));
        }
        out.push(SelectedFrame {
            frame_number: best.0,
            azimuth_deg: best.1,
        });
    }
    Ok(out)
}

/// The extra training views of `train_views = k` (module docs): for each
/// target `j · 360 / k`° that is not one of the five standard ones, in order,
/// the nearest frame (ties: lower frame number) not among `standard` or the
/// extras before it. Fewer than `k − 5` when the sequence runs out of frames.
pub fn select_extra_views(
    frames: &[(u32, f64)],
    standard: &[SelectedFrame],
    k: usize,
) -> Vec<SelectedFrame> {
    let step = (k / VIEWS_PER_INSTANCE).max(1);
    let mut taken: BTreeSet<u32> = standard.iter().map(|s| s.frame_number).collect();
    let mut out = Vec::new();
    for j in (0..k).filter(|j| j % step != 0) {
        let target = j as f64 * 360.0 / k as f64;
        let best = nearest_frame(frames.iter().filter(|f| !taken.contains(&f.0)), target);
        let Some(&(frame_number, azimuth_deg)) = best else {
            break;
        };
        taken.insert(frame_number);
        out.push(SelectedFrame {
            frame_number,
            azimuth_deg,
        });
    }
    out
}

pub(crate) fn camera_of(root: &Path, category: &str, f: &FrameAnnotation) -> Result<Camera> {
    let [h, w] = f.image.size;
    f.viewpoint
        .to_camera(h, w)
        .map_err(|e| DataError::Geometry {
            context: format!(
                "{}: frame {} of {}",
                root.join(category)
                    .join(crate::co3d::FRAME_ANNOTATIONS)
                    .display(),
                f.frame_number,
                f.sequence_name
            ),
            source: e,
        })
}

/// Builds CO3D-Retrieve from a CO3Dv2-layout `root` into `out`:
/// `train.jsonl`, `test.jsonl`, `dataset.json` (the root) and
/// `summary.json`. `progress(done, total)` is called per category.
/// Returns the summary. Everything is written atomically at the end.
pub fn build_co3d_retrieve(
    root: &Path,
    out: &Path,
    options: &Co3dRetrieveOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Co3dRetrieveSummary> {
    if let Some(k) = options.train_views {
        if k < VIEWS_PER_INSTANCE || k % VIEWS_PER_INSTANCE != 0 || k > MAX_TRAIN_VIEWS {
            return Err(DataError::InvalidArgument(format!(
                "train views {k}: give a multiple of {VIEWS_PER_INSTANCE} from {VIEWS_PER_INSTANCE} to {MAX_TRAIN_VIEWS} (the five standard views ≈72° apart are always kept)"
            )));
        }
    }
    let mut categories = list_categories(root)?;
    if !options.categories.is_empty() {
        for c in &options.categories {
            if !categories.contains(c) {
                return Err(DataError::InvalidArgument(format!(
                    "category {c:?} not found under {}",
                    root.display()
                )));
            }
        }
        categories.retain(|c| options.categories.contains(c));
    }
    let mut records = Vec::new();
    let mut skipped = Vec::new();
    let mut seen = 0;
    let mut unused = 0;
    let mut found = BTreeSet::new();
    let mut overlap: BTreeMap<String, f64> = BTreeMap::new();
    let test_rank: Option<BTreeMap<&str, usize>> = options.test_instances.as_ref().map(|t| {
        let mut m = BTreeMap::new();
        for i in t {
            let next = m.len();
            m.entry(i.as_str()).or_insert(next);
        }
        m
    });
    for (ci, category) in categories.iter().enumerate() {
        progress(ci, categories.len());
        let frames = read_frame_annotations(root, category)?;
        let mut by_seq: BTreeMap<&str, Vec<&FrameAnnotation>> = BTreeMap::new();
        for f in &frames {
            by_seq.entry(f.sequence_name.as_str()).or_default().push(f);
        }
        let mut names: Vec<&str> = by_seq.keys().copied().collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(options.seed ^ fnv1a(category));
        names.shuffle(&mut rng);
        let n_train = names.len().div_ceil(2);
        let mut trained = 0;
        for (rank, name) in names.iter().enumerate() {
            seen += 1;
            let instance = format!("{category}/{name}");
            let split = match &test_rank {
                Some(t) if t.contains_key(instance.as_str()) => "test",
                Some(_) => "train",
                None if rank < n_train => "train",
                None => "test",
            };
            if split == "train" && options.train_per_category.is_some_and(|n| trained >= n) {
                unused += 1;
                continue;
            }
            let mut seq = by_seq[name].clone();
            seq.sort_by_key(|f| f.frame_number);
            let cams = seq
                .iter()
                .map(|f| camera_of(root, category, f))
                .collect::<Result<Vec<_>>>()?;
            let ply = root.join(category).join(name).join("pointcloud.ply");
            let points = if ply.is_file() {
                Some(crate::ply::read_ply_points(&ply)?)
            } else {
                None
            };
            let selected = object_centre(points.as_deref(), &cams)
                .and_then(|c| orbit_azimuths(&cams, &c))
                .ok_or_else(|| "camera centres do not orbit the object".to_string())
                .and_then(|az| {
                    let pairs: Vec<(u32, f64)> =
                        seq.iter().map(|f| f.frame_number).zip(az).collect();
                    let standard = select_views(&pairs)?;
                    let extra = match options.train_views {
                        Some(k) if split == "train" => select_extra_views(&pairs, &standard, k),
                        _ => Vec::new(),
                    };
                    Ok((standard, extra))
                });
            let (selected, extra) = match selected {
                Ok(s) => s,
                Err(reason) => {
                    skipped.push((format!("{category}/{name}"), reason));
                    continue;
                }
            };
            if split == "train" {
                trained += 1;
            }
            found.insert(instance.clone());
            if let Some(pts) = &points {
                let views: Vec<Camera> = selected
                    .iter()
                    .filter_map(|s| {
                        seq.iter()
                            .position(|f| f.frame_number == s.frame_number)
                            .map(|k| cams[k].clone())
                    })
                    .collect();
                let pts: Vec<Point3<f64>> =
                    pts.iter().map(|p| Point3::new(p[0], p[1], p[2])).collect();
                if let Some(os) = epirank_geometry::overlap_score(&pts, &views) {
                    overlap.insert(instance.clone(), os);
                }
            }
            let views = selected.iter().map(|s| (s, false));
            for (s, extra_view) in views.chain(extra.iter().map(|s| (s, true))) {
                let (k, f) = seq
                    .iter()
                    .enumerate()
                    .find(|(_, f)| f.frame_number == s.frame_number)
                    .expect("selected frames come from the sequence");
                records.push(ManifestRecord {
                    path: f.image.path.clone(),
                    instance: instance.clone(),
                    category: category.clone(),
                    split: split.into(),
                    mask: f.mask.as_ref().map(|m| m.path.clone()),
                    camera: Some(cams[k].clone()),
                    extra_view,
                });
            }
        }
    }
    progress(categories.len(), categories.len());
    if let Some(t) = &test_rank {
        if let Some(missing) = t.keys().find(|i| !found.contains(**i)) {
            return Err(DataError::InvalidArgument(format!(
                "test instance {missing:?} (of {} given) is not a usable sequence under {}: the fixed test split must come from the same generation (same synth seed, at least as many instances per category)",
                t.len(),
                root.display()
            )));
        }
        // Stable: an instance's views keep their order.
        records.sort_by_key(|r| {
            if r.split == "test" {
                t[r.instance.as_str()]
            } else {
                0
            }
        });
    }
    let (train, test): (Vec<_>, Vec<_>) = records.into_iter().partition(|r| r.split == "train");
    if train.is_empty() || test.is_empty() {
        return Err(DataError::format(
            root,
            format!(
                "too few usable sequences ({} seen, {} skipped) to make both a train and a test split",
                seen,
                skipped.len()
            ),
        ));
    }
    let root_abs = std::fs::canonicalize(root).map_err(|e| DataError::io(root, e))?;
    let summary = Co3dRetrieveSummary {
        root: root_abs.clone(),
        train: count(&train),
        test: count(&test),
        sequences_seen: seen,
        unused,
        skipped,
        options: options.clone(),
    };
    std::fs::create_dir_all(out).map_err(|e| DataError::io(out, e))?;
    let summary_json = serde_json::to_string_pretty(&summary).expect("summary serialises") + "\n";
    let mut files = vec![
        ("train.jsonl", to_jsonl(&train)),
        ("test.jsonl", to_jsonl(&test)),
        (DATASET_INFO, dataset_info_json(&root_abs)),
        ("summary.json", summary_json),
    ];
    if !overlap.is_empty() {
        let doc = serde_json::json!({
            "format": OVERLAP_FORMAT,
            "definition": "mean pairwise IoU of the point-cloud points the instance's views see (epirank_geometry::overlap)",
            "instances": overlap,
        });
        files.push((
            OVERLAP_FILE,
            serde_json::to_string_pretty(&doc).expect("overlap serialises") + "\n",
        ));
    }
    for (name, text) in files {
        write_atomic(&out.join(name), text.as_bytes())?;
    }
    Ok(summary)
}

/// FNV-1a of a string: a stable per-category seed offset.
pub(crate) fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}
