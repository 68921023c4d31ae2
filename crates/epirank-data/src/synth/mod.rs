//! `synth`: a procedural multi-view object benchmark in the CO3Dv2 layout.
//!
//! Each category is a shape family ([`shapes::FAMILIES`]); each instance is
//! one textured object, filmed as one sequence (a CO3D "video"): the camera
//! orbits the object once. Output, under the dataset root `DIR`:
//!
//! ```text
//! DIR/synth.json                                generation parameters, format version
//! DIR/<cat>/<seq>/images/frameNNNNNN.jpg        RGB, NNNNNN = frame_number + 1
//! DIR/<cat>/<seq>/masks/frameNNNNNN.png         8-bit gray, 255 = object
//! DIR/<cat>/<seq>/pointcloud.ply                binary LE: x y z float, red green blue uchar
//! DIR/<cat>/frame_annotations.jgz               CO3Dv2 frame records
//! DIR/<cat>/sequence_annotations.jgz            CO3Dv2 sequence records
//! DIR/<cat>/set_lists/set_lists_fewview_dev.json
//! ```
//!
//! **Set lists** are instance-disjoint, as in CO3D-Retrieve (paper Sec. 4):
//! instance `i` goes to `train` when `i mod 4 ∈ {0, 2}`, to `val` when
//! `i mod 4 = 1` and to `test` when `i mod 4 = 3` (every frame of the
//! sequence). `val ∪ test` is the paper's held-out half.
//!
//! **Near-duplicates** (hard negatives): instance `i ≥ 4` is, with the
//! difficulty's probability, a copy of instance `i − 4` (same split) with
//! one decal or one pattern colour changed; `synth.json` lists them.
//!
//! **Scenes**: at `medium` and `hard` each sequence's surroundings (backdrop,
//! ground, clutter) come from a small per-category pool
//! ([`DifficultyParams::scenes_per_category`]), so that the background does
//! not identify the instance; lighting is each sequence's own, and a
//! near-duplicate is filmed in its source's scene. At `easy`, as in CO3D,
//! every sequence has its own scene.
//!
//! Generation writes into `DIR.partial` and renames it to `DIR` when every
//! category is done; an interrupted run resumes category by category.
//! Everything is seeded from `--seed` through ChaCha8 streams keyed by
//! (category, instance, frame, purpose), so rendering in parallel is still
//! byte-for-byte deterministic.

pub mod check;
mod mesh;
mod raster;
mod scene;
pub mod shapes;
pub mod sheet;
mod texture;

use std::path::{Path, PathBuf};

use epirank_geometry::{Co3dViewpoint, IntrinsicsFormat};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::co3d::{
    self, FrameAnnotation, ImageAnnotation, MaskAnnotation, PointCloudAnnotation,
    SequenceAnnotation, SetList,
};
use crate::error::{DataError, Result};
use crate::ply::encode_ply;

/// Version of the on-disk output; bump when files change meaning.
/// 2: retuned difficulty presets (pooled scenes, per-sequence lighting), so
/// an output of version 1 is not taken for one of the same parameters.
pub const FORMAT_VERSION: u32 = 2;
/// Name of the format, recorded in `synth.json`.
pub const FORMAT_NAME: &str = "epirank-synth-co3dv2";
/// File at the dataset root recording how it was generated.
pub const SYNTH_JSON: &str = "synth.json";
/// Set list file written per category (CO3Dv2 name).
pub const SET_LIST_FILE: &str = "set_lists_fewview_dev.json";
/// Points sampled on each object's surface for `pointcloud.ply`.
pub const POINTS_PER_CLOUD: usize = 4000;
/// Frame rate of the synthetic videos (for `frame_timestamp`).
pub const FPS: f64 = 30.0;
/// JPEG quality of the images.
pub const JPEG_QUALITY: u8 = 92;
/// Instance `i` may be a near-duplicate of instance `i − NEAR_DUPLICATE_STRIDE`
/// (equal to the set-list period, so both land in the same split).
pub const NEAR_DUPLICATE_STRIDE: usize = 4;
/// Largest accepted image side, pixels.
pub const MAX_SIZE: u32 = 4096;
/// Smallest accepted image side, pixels.
pub const MIN_SIZE: u32 = 16;

/// How hard the benchmark is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Difficulty {
    /// Few near-duplicates, little clutter, large details.
    Easy,
    /// The default.
    Medium,
    /// Many near-duplicates, heavy clutter, small details.
    Hard,
}

/// The knobs a [`Difficulty`] sets.
#[derive(Debug, Clone, PartialEq)]
pub struct DifficultyParams {
    /// Probability that an instance (index ≥ stride) is a near-duplicate.
    pub near_duplicate_fraction: f64,
    /// Clutter objects around each scene.
    pub clutter_objects: usize,
    /// Patches (rugs, papers) on the ground near the object.
    pub ground_patches: usize,
    /// Patches on the backdrop.
    pub backdrop_patches: usize,
    /// Range of the number of decals per instance.
    pub decals: (usize, usize),
    /// Typical decal half size, scene units (objects are ≈ 1 unit tall).
    pub decal_half_size: f32,
    /// Surroundings (backdrop, ground, clutter) each category's sequences
    /// draw theirs from; 0: every sequence has its own. In CO3D every video
    /// has its own scene, a strong cue of the instance in full images; a
    /// small pool makes retrieval depend on the object. Lighting stays per
    /// sequence, and a near-duplicate shares its source's scene.
    pub scenes_per_category: usize,
}

impl Difficulty {
    /// The knobs of this difficulty.
    pub fn params(self) -> DifficultyParams {
        match self {
            Difficulty::Easy => DifficultyParams {
                near_duplicate_fraction: 0.1,
                clutter_objects: 4,
                ground_patches: 3,
                backdrop_patches: 6,
                decals: (1, 2),
                decal_half_size: 0.09,
                scenes_per_category: 0,
            },
            Difficulty::Medium => DifficultyParams {
                near_duplicate_fraction: 0.3,
                clutter_objects: 8,
                ground_patches: 6,
                backdrop_patches: 12,
                decals: (2, 3),
                decal_half_size: 0.055,
                scenes_per_category: 4,
            },
            Difficulty::Hard => DifficultyParams {
                near_duplicate_fraction: 0.45,
                clutter_objects: 14,
                ground_patches: 10,
                backdrop_patches: 20,
                decals: (3, 4),
                decal_half_size: 0.045,
                scenes_per_category: 2,
            },
        }
    }

    /// The lowercase name (`easy`, `medium`, `hard`).
    pub fn as_str(self) -> &'static str {
        match self {
            Difficulty::Easy => "easy",
            Difficulty::Medium => "medium",
            Difficulty::Hard => "hard",
        }
    }
}

/// Generation parameters; recorded in `synth.json` and compared on re-runs.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SynthParams {
    /// Number of categories (the first N of [`shapes::FAMILIES`]).
    pub categories: usize,
    /// Instances (sequences) per category.
    pub instances_per_category: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Seed of every random choice.
    pub seed: u64,
    /// Difficulty preset.
    pub difficulty: Difficulty,
}

impl Default for SynthParams {
    fn default() -> Self {
        Self {
            categories: shapes::FAMILIES.len(),
            instances_per_category: 40,
            frames: 24,
            width: 224,
            height: 224,
            seed: 0,
            difficulty: Difficulty::Medium,
        }
    }
}

impl SynthParams {
    /// Checks every parameter's range; the error says which and why.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(DataError::InvalidArgument(m));
        if self.categories == 0 || self.categories > shapes::FAMILIES.len() {
            return bad(format!(
                "--categories must be between 1 and {} (the shape families: {}), got {}",
                shapes::FAMILIES.len(),
                shapes::FAMILIES.join(", "),
                self.categories
            ));
        }
        if self.instances_per_category == 0 || self.instances_per_category > 9999 {
            return bad(format!(
                "--instances-per-category must be between 1 and 9999, got {}",
                self.instances_per_category
            ));
        }
        if self.frames == 0 || self.frames > 999_999 {
            return bad(format!(
                "--frames must be between 1 and 999999, got {}",
                self.frames
            ));
        }
        for (name, v) in [("width", self.width), ("height", self.height)] {
            if !(MIN_SIZE..=MAX_SIZE).contains(&v) {
                return bad(format!(
                    "image {name} must be between {MIN_SIZE} and {MAX_SIZE} pixels, got {v}"
                ));
            }
        }
        Ok(())
    }

    /// Category names of this generation.
    pub fn category_names(&self) -> Vec<&'static str> {
        shapes::FAMILIES[..self.categories.min(shapes::FAMILIES.len())].to_vec()
    }

    /// Total number of images.
    pub fn total_frames(&self) -> u64 {
        (self.categories * self.instances_per_category * self.frames) as u64
    }
}

/// Split of instance `instance` (see the module doc).
pub fn split_of(instance: usize) -> &'static str {
    match instance % 4 {
        0 | 2 => "train",
        1 => "val",
        _ => "test",
    }
}

/// CO3D `frame_type` of a frame of instance `instance`.
fn frame_type(instance: usize) -> &'static str {
    if split_of(instance) == "train" {
        "train_known"
    } else {
        "test_unseen"
    }
}

/// Sequence name of instance `instance` of `category`.
pub fn sequence_name(category: &str, instance: usize) -> String {
    format!("{category}_{instance:03}")
}

/// Purposes of the random streams.
#[derive(Clone, Copy)]
enum Stream {
    Shape = 1,
    Decals = 2,
    NearDuplicate = 3,
    NearDuplicateEdit = 4,
    Placement = 5,
    Camera = 6,
    Scene = 7,
    Points = 8,
    Frame = 9,
    SceneChoice = 10,
    Light = 11,
}

/// SplitMix64 finaliser.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The random stream for `(seed, category, instance, frame, purpose)`.
fn stream(
    seed: u64,
    category: usize,
    instance: usize,
    frame: usize,
    purpose: Stream,
) -> ChaCha8Rng {
    let mut h = mix(seed);
    for k in [
        category as u64,
        instance as u64,
        frame as u64,
        purpose as u64,
    ] {
        h = mix(h ^ k);
    }
    ChaCha8Rng::seed_from_u64(h)
}

/// Source instance if `instance` is a near-duplicate.
pub fn near_duplicate_source(
    params: &SynthParams,
    category: usize,
    instance: usize,
) -> Option<usize> {
    if instance < NEAR_DUPLICATE_STRIDE {
        return None;
    }
    let p = params.difficulty.params().near_duplicate_fraction;
    stream(params.seed, category, instance, 0, Stream::NearDuplicate)
        .gen_bool(p)
        .then(|| instance - NEAR_DUPLICATE_STRIDE)
}

/// Key of the scene stream of `instance`: the instance itself, or an index
/// into its category's pool of scenes (inherited by a near-duplicate).
fn scene_key(params: &SynthParams, category: usize, instance: usize) -> usize {
    let pool = params.difficulty.params().scenes_per_category;
    if pool == 0 {
        return instance;
    }
    if let Some(source) = near_duplicate_source(params, category, instance) {
        return scene_key(params, category, source);
    }
    stream(params.seed, category, instance, 0, Stream::SceneChoice).gen_range(0..pool)
}

/// The parts of an instance, object coordinates (recursing into the source
/// of a near-duplicate).
fn instance_parts(params: &SynthParams, category: usize, instance: usize) -> Vec<shapes::Part> {
    if let Some(source) = near_duplicate_source(params, category, instance) {
        let mut parts = instance_parts(params, category, source);
        shapes::near_duplicate(
            &mut parts,
            &mut stream(
                params.seed,
                category,
                instance,
                0,
                Stream::NearDuplicateEdit,
            ),
        );
        return parts;
    }
    let d = params.difficulty.params();
    let mut parts = shapes::build_family(
        category,
        &mut stream(params.seed, category, instance, 0, Stream::Shape),
    );
    let mut rng = stream(params.seed, category, instance, 0, Stream::Decals);
    let n = rng.gen_range(d.decals.0..=d.decals.1);
    shapes::add_decals(&mut parts, &mut rng, n, d.decal_half_size);
    parts
}

/// A sequence ready to render.
struct Sequence {
    name: String,
    scene: scene::Scene,
    cameras: Vec<epirank_geometry::Camera>,
    points: (Vec<[f32; 3]>, Vec<[u8; 3]>),
}

fn build_sequence(params: &SynthParams, category: usize, instance: usize) -> Sequence {
    let name = sequence_name(shapes::FAMILIES[category], instance);
    let parts = instance_parts(params, category, instance);
    let object = scene::place_object(
        parts,
        &mut stream(params.seed, category, instance, 0, Stream::Placement),
    );
    let (cameras, reach) = scene::trajectory(
        &object,
        params.frames,
        params.width,
        params.height,
        &mut stream(params.seed, category, instance, 0, Stream::Camera),
    );
    let scene = scene::build_scene(
        &object,
        reach,
        &params.difficulty.params(),
        &mut stream(
            params.seed,
            category,
            scene_key(params, category, instance),
            0,
            Stream::Scene,
        ),
        &mut stream(params.seed, category, instance, 0, Stream::Light),
    );
    let points = scene::sample_object_points(
        &object,
        POINTS_PER_CLOUD,
        &mut stream(params.seed, category, instance, 0, Stream::Points),
    );
    Sequence {
        name,
        scene,
        cameras,
        points,
    }
}

/// Receives progress of long operations (the CLI shows a progress bar).
pub trait Progress: Sync {
    /// The total amount of work is `total` units (frames).
    fn start(&self, total: u64);
    /// `n` more units are done.
    fn advance(&self, n: u64);
}

/// Ignores progress.
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&self, _: u64) {}
    fn advance(&self, _: u64) {}
}

/// What [`generate`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateReport {
    /// The dataset root.
    pub root: PathBuf,
    /// The root was already complete with the same parameters; nothing was done.
    pub already_generated: bool,
    /// Images rendered by this call.
    pub images_rendered: u64,
    /// Categories found complete in `DIR.partial` and skipped.
    pub categories_resumed: usize,
}

/// Contents of `synth.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SynthManifest {
    /// [`FORMAT_NAME`].
    pub format: String,
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Generation parameters.
    pub params: SynthParams,
    /// Category names, in order.
    pub categories: Vec<String>,
    /// How frames are assigned to the set lists.
    pub set_list_rule: String,
    /// Near-duplicate instances: `[category, sequence, source sequence]`.
    pub near_duplicates: Vec<[String; 3]>,
}

impl SynthManifest {
    /// The manifest of a generation with `params`.
    pub fn new(params: &SynthParams) -> Self {
        let mut near_duplicates = Vec::new();
        for (c, cat) in params.category_names().iter().enumerate() {
            for i in 0..params.instances_per_category {
                if let Some(s) = near_duplicate_source(params, c, i) {
                    near_duplicates.push([
                        cat.to_string(),
                        sequence_name(cat, i),
                        sequence_name(cat, s),
                    ]);
                }
            }
        }
        Self {
            format: FORMAT_NAME.to_string(),
            format_version: FORMAT_VERSION,
            params: params.clone(),
            categories: params.category_names().iter().map(|s| s.to_string()).collect(),
            set_list_rule: "instance i: train if i%4 in {0,2}, val if i%4 == 1, test if i%4 == 3; all frames of a sequence share its split".into(),
            near_duplicates,
        }
    }
}

/// Reads `synth.json` of a dataset root.
pub fn read_manifest(root: &Path) -> Result<SynthManifest> {
    let path = root.join(SYNTH_JSON);
    if !path.is_file() {
        return Err(DataError::format(
            root,
            format!("exists but has no {SYNTH_JSON}: it is not an `epirank synth` output; choose another --out or remove it"),
        ));
    }
    let m: SynthManifest = co3d::read_json(&path)?;
    if m.format != FORMAT_NAME {
        return Err(DataError::format(
            &path,
            format!("format is '{}', expected '{FORMAT_NAME}'", m.format),
        ));
    }
    Ok(m)
}

pub(crate) use crate::fsutil::write_atomic;

/// The sibling directory generation writes into before renaming to `root`.
pub fn partial_dir(root: &Path) -> PathBuf {
    let mut name = root
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_else(|| "synth".into());
    name.push(".partial");
    root.with_file_name(name)
}

fn check_same(dir: &Path, existing: &SynthManifest, params: &SynthParams) -> Result<()> {
    if existing.format_version == FORMAT_VERSION && existing.params == *params {
        return Ok(());
    }
    let show = |v: u32, p: &SynthParams| {
        format!(
            "format_version {v}, {}",
            serde_json::to_string(p).unwrap_or_default()
        )
    };
    Err(DataError::ParamsMismatch {
        dir: dir.to_path_buf(),
        existing: show(existing.format_version, &existing.params),
        requested: show(FORMAT_VERSION, params),
    })
}

/// Generates the benchmark at `root` (see the module doc) and returns what
/// was done. A complete `root` with the same parameters is left as is
/// (`already_generated`); one with other parameters is refused.
pub fn generate(
    params: &SynthParams,
    root: &Path,
    progress: &dyn Progress,
) -> Result<GenerateReport> {
    params.validate()?;
    if root.exists() {
        let existing = read_manifest(root)?;
        check_same(root, &existing, params)?;
        return Ok(GenerateReport {
            root: root.to_path_buf(),
            already_generated: true,
            images_rendered: 0,
            categories_resumed: 0,
        });
    }
    let partial = partial_dir(root);
    if partial.exists() {
        let existing = read_manifest(&partial)?;
        check_same(&partial, &existing, params).map_err(|e| match e {
            DataError::ParamsMismatch { dir, existing, requested } => DataError::ParamsMismatch {
                dir,
                existing,
                requested: format!("{requested}\n(an interrupted run left this directory; delete it to start over)"),
            },
            other => other,
        })?;
    } else {
        std::fs::create_dir_all(&partial).map_err(|e| DataError::io(&partial, e))?;
        let manifest =
            serde_json::to_vec_pretty(&SynthManifest::new(params)).map_err(|source| {
                DataError::Json {
                    path: partial.join(SYNTH_JSON),
                    source,
                }
            })?;
        write_atomic(&partial.join(SYNTH_JSON), &manifest)?;
    }
    progress.start(params.total_frames());
    let per_category = (params.instances_per_category * params.frames) as u64;
    let mut report = GenerateReport {
        root: root.to_path_buf(),
        already_generated: false,
        images_rendered: 0,
        categories_resumed: 0,
    };
    for (c, cat) in params.category_names().iter().enumerate() {
        if partial.join(cat).join(co3d::FRAME_ANNOTATIONS).is_file() {
            report.categories_resumed += 1;
            progress.advance(per_category);
            continue;
        }
        generate_category(params, &partial, c, progress)?;
        report.images_rendered += per_category;
    }
    std::fs::rename(&partial, root).map_err(|e| DataError::io(root, e))?;
    Ok(report)
}

fn encode_jpeg(frame: &raster::Frame, path: &Path) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY)
        .encode(
            &frame.rgb,
            frame.width,
            frame.height,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|source| DataError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    Ok(out)
}

fn encode_mask(frame: &raster::Frame, path: &Path) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(
            &frame.mask,
            frame.width,
            frame.height,
            image::ExtendedColorType::L8,
        )
        .map_err(|source| DataError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    Ok(out)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    std::fs::write(path, bytes).map_err(|e| DataError::io(path, e))
}

fn generate_category(
    params: &SynthParams,
    root: &Path,
    c: usize,
    progress: &dyn Progress,
) -> Result<()> {
    let cat = shapes::FAMILIES[c];
    let sequences: Vec<Sequence> = (0..params.instances_per_category)
        .into_par_iter()
        .map(|i| build_sequence(params, c, i))
        .collect();
    let mut seq_annotations = Vec::with_capacity(sequences.len());
    for seq in &sequences {
        let rel = format!("{cat}/{}/pointcloud.ply", seq.name);
        write_file(&root.join(&rel), &encode_ply(&seq.points.0, &seq.points.1))?;
        seq_annotations.push(SequenceAnnotation {
            sequence_name: seq.name.clone(),
            category: cat.to_string(),
            video: None,
            point_cloud: Some(PointCloudAnnotation {
                path: rel,
                quality_score: 1.0,
                n_points: seq.points.0.len() as u64,
            }),
            viewpoint_quality_score: Some(1.0),
        });
    }
    let jobs: Vec<(usize, usize)> = (0..sequences.len())
        .flat_map(|i| (0..sequences[i].cameras.len()).map(move |f| (i, f)))
        .collect();
    let frames: Vec<FrameAnnotation> = jobs
        .into_par_iter()
        .map(|(i, f)| {
            let seq = &sequences[i];
            let cam = &seq.cameras[f];
            let frame = raster::render(
                &seq.scene,
                cam,
                &mut stream(params.seed, c, i, f, Stream::Frame),
            );
            let image_rel = co3d::image_path(cat, &seq.name, f as u32);
            let mask_rel = co3d::mask_path(cat, &seq.name, f as u32);
            let (image_path, mask_path) = (root.join(&image_rel), root.join(&mask_rel));
            write_file(&image_path, &encode_jpeg(&frame, &image_path)?)?;
            write_file(&mask_path, &encode_mask(&frame, &mask_path)?)?;
            let viewpoint = Co3dViewpoint::from_camera(cam, IntrinsicsFormat::NdcNormImageBounds)
                .map_err(|source| DataError::Geometry {
                context: format!("{image_rel}: camera"),
                source,
            })?;
            progress.advance(1);
            Ok(FrameAnnotation {
                sequence_name: seq.name.clone(),
                frame_number: f as u32,
                frame_timestamp: f as f64 / FPS,
                image: ImageAnnotation {
                    path: image_rel,
                    size: [frame.height, frame.width],
                },
                depth: None,
                mask: Some(MaskAnnotation {
                    path: mask_rel,
                    mass: frame.mass as f64,
                }),
                viewpoint,
                meta: [(
                    "frame_type".to_string(),
                    serde_json::Value::from(frame_type(i)),
                )]
                .into_iter()
                .collect(),
            })
        })
        .collect::<Result<_>>()?;
    let mut set_list = SetList::new();
    for split in ["train", "val", "test"] {
        set_list.insert(split.to_string(), Vec::new());
    }
    for fa in &frames {
        let instance = sequences
            .iter()
            .position(|s| s.name == fa.sequence_name)
            .unwrap_or(0);
        if let Some(list) = set_list.get_mut(split_of(instance)) {
            list.push((
                fa.sequence_name.clone(),
                fa.frame_number,
                fa.image.path.clone(),
            ));
        }
    }
    let cat_dir = root.join(cat);
    let json_err = |path: PathBuf| move |source| DataError::Json { path, source };
    let set_path = cat_dir.join(co3d::SET_LISTS_DIR).join(SET_LIST_FILE);
    write_atomic(
        &set_path,
        &serde_json::to_vec(&set_list).map_err(json_err(set_path.clone()))?,
    )?;
    let seq_path = cat_dir.join(co3d::SEQUENCE_ANNOTATIONS);
    write_atomic(
        &seq_path,
        &co3d::to_jgz(&seq_annotations).map_err(|e| DataError::io(&seq_path, e))?,
    )?;
    // Frame annotations last: their presence marks the category complete.
    let frame_path = cat_dir.join(co3d::FRAME_ANNOTATIONS);
    write_atomic(
        &frame_path,
        &co3d::to_jgz(&frames).map_err(|e| DataError::io(&frame_path, e))?,
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_get_harder_in_order() {
        let [e, m, h] =
            [Difficulty::Easy, Difficulty::Medium, Difficulty::Hard].map(|d| d.params());
        assert!(e.near_duplicate_fraction < m.near_duplicate_fraction);
        assert!(m.near_duplicate_fraction < h.near_duplicate_fraction);
        assert!(e.decal_half_size > m.decal_half_size && m.decal_half_size > h.decal_half_size);
        // Fewer shared scenes is harder; 0 means one scene per sequence.
        assert_eq!(e.scenes_per_category, 0);
        assert!(m.scenes_per_category > h.scenes_per_category && h.scenes_per_category > 0);
    }

    #[test]
    fn scenes_come_from_the_pool_and_near_duplicates_share_their_source_scene() {
        for difficulty in [Difficulty::Easy, Difficulty::Medium, Difficulty::Hard] {
            let params = SynthParams {
                difficulty,
                ..SynthParams::default()
            };
            let pool = difficulty.params().scenes_per_category;
            let mut near_duplicates = 0;
            for c in 0..params.categories {
                for i in 0..params.instances_per_category {
                    let key = scene_key(&params, c, i);
                    if pool == 0 {
                        assert_eq!(key, i);
                    } else {
                        assert!(key < pool);
                    }
                    if let Some(s) = near_duplicate_source(&params, c, i) {
                        near_duplicates += 1;
                        if pool > 0 {
                            assert_eq!(key, scene_key(&params, c, s));
                        }
                    }
                }
            }
            assert!(near_duplicates > 0, "{difficulty:?}");
        }
    }
}
