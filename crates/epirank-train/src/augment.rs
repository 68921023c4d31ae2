//! Augmentation caches (issue #10, lever a): several random-resized-crop +
//! flip views of every training image through the frozen backbone, so that
//! the cached fast path no longer sees each image in one fixed crop for the
//! whole run. The official RRT runs the backbone on a fresh augmentation of
//! every image every epoch; with the backbone frozen that is the same as
//! drawing among cached augmented views, up to the number of views.
//!
//! View `v` of image `i` is the training transform
//! ([`epirank_data::pipeline::train_plan`]) drawn from [`view_seed`]`(seed,
//! v, i)`; its camera is the record's camera through that transform, so the
//! epipolar guides of any pair of views stay exact. The cameras are not
//! stored: they are recomputed from the seed and checked against the
//! transform each view was extracted with.
//!
//! # Layout
//!
//! A folder (by default `<cache dir>/aug-<digest of the manifest hash>[-masked]-v<V>-seed<S>`)
//! holding `meta.json` — the manifest's hash and path, the backbone's
//! fingerprint ([`backbone_fingerprint`]), views, seed, image size, masked —
//! and `view-NN.safetensors` with `maps` `[N, C, s, s]` for each view,
//! each written atomically once complete. An interrupted build resumes at
//! the first missing view; a folder made from another manifest or another
//! backbone is refused, naming which.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use epirank_data::manifest::Manifest;
use epirank_data::pipeline::{train_plan, Loader, OnError};
use epirank_geometry::{Camera, ImageTransform};
use epirank_model::model::RetrievalModel;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{Kind, Tensor};

use crate::cache::{load_job, normalization, FeatureCache};
use crate::output::write_json;

/// What an augmentation cache holds, as written in its `meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AugMeta {
    pub format: String,
    pub manifest_hash: String,
    pub manifest: PathBuf,
    pub backbone: String,
    pub views: usize,
    pub seed: u64,
    pub image_size: u32,
    pub masked: bool,
}

const FORMAT: &str = "epirank-aug-cache/1";

/// Seed of the experiments' augmentation caches (data, not model: one cache
/// serves every seed of a row).
pub const AUG_SEED: u64 = 0;

/// The augmentation seed of view `v` of image `i` (SplitMix64 of the three).
pub fn view_seed(seed: u64, v: usize, i: usize) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((v as u64) << 40)
        .wrapping_add(i as u64);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// SHA-256 (first 16 hex digits) of the backbone's tensors, names and
/// values in name order: two models with this fingerprint compute the same
/// maps.
pub fn backbone_fingerprint(model: &RetrievalModel) -> Result<String> {
    let vars = model.vs.variables();
    let mut names: Vec<&String> = vars.keys().filter(|k| k.starts_with("backbone.")).collect();
    names.sort();
    let mut h = Sha256::new();
    for n in names {
        let t = vars[n]
            .to_device(tch::Device::Cpu)
            .to_kind(Kind::Float)
            .contiguous();
        h.update(n.as_bytes());
        h.update(
            Vec::<f32>::try_from(t.flatten(0, -1))?
                .iter()
                .fold(Vec::new(), |mut b, v| {
                    b.extend_from_slice(&v.to_le_bytes());
                    b
                }),
        );
    }
    let d = h.finalize();
    Ok(d.iter().take(8).map(|b| format!("{b:02x}")).collect())
}

/// [`backbone_fingerprint`] of the installed ImageNet Lite0 weights (what
/// every frozen-feature cache comes through unless a finetuned backbone is
/// named).
pub fn lite0_fingerprint() -> Result<String> {
    let mut m = RetrievalModel::new(
        epirank_model::model::ModelConfig::default(),
        tch::Device::Cpu,
    );
    m.load_backbone(&crate::extract::lite0_weights()?)?;
    backbone_fingerprint(&m)
}

/// The default folder of the augmentation cache of `manifest` through the
/// backbone whose [`backbone_fingerprint`] is `backbone`: keyed on the
/// backbone like the feature caches, so runs on different backbones (the
/// seeds of a trained backbone) each get their own instead of being refused.
pub fn aug_cache_dir(
    cache_dir: &Path,
    manifest: &Manifest,
    masked: bool,
    backbone: &str,
    views: usize,
    seed: u64,
) -> PathBuf {
    // The hash of a sub-manifest (the training part after validation is
    // carved) is its parent's with a suffix: digest the whole of it.
    let digest = Sha256::digest(manifest.hash.as_bytes());
    let short: String = digest.iter().take(6).map(|b| format!("{b:02x}")).collect();
    cache_dir.join(format!(
        "aug-{short}{}-bb{backbone}-v{views}-seed{seed}",
        if masked { "-masked" } else { "" }
    ))
}

/// The pixel map of view `v` of image `i` (original `w × h` pixels to the
/// `size × size` network input): what its camera, or its pseudo-geometry,
/// follows.
pub fn view_transform(
    seed: u64,
    v: usize,
    i: usize,
    w: u32,
    h: u32,
    size: u32,
) -> Result<ImageTransform> {
    let mut rng = ChaCha8Rng::seed_from_u64(view_seed(seed, v, i));
    Ok(train_plan(&mut rng, w, h, size).transform()?)
}

/// The network-input camera of view `v` of record `i` (module docs).
fn view_camera(m: &Manifest, i: usize, seed: u64, v: usize, size: u32) -> Result<Option<Camera>> {
    let Some(cam) = &m.records[i].camera else {
        return Ok(None);
    };
    let t = view_transform(seed, v, i, cam.width, cam.height, size)?;
    Ok(Some(t.apply_to_camera(cam)?))
}

/// Opens (building what is missing) the augmentation cache of `manifest`
/// through `model`'s backbone in its folder under `cache_dir`
/// ([`aug_cache_dir`]): `views` views per image, as a [`FeatureCache`] of
/// `views × N` maps, view-major (entry `v·N + i` is view `v` of image `i`),
/// labels and cameras alike.
pub fn aug_cache(
    model: &RetrievalModel,
    manifest: &Manifest,
    masked: bool,
    views: usize,
    seed: u64,
    cache_dir: &Path,
) -> Result<FeatureCache> {
    let backbone = backbone_fingerprint(model)?;
    let dir = aug_cache_dir(cache_dir, manifest, masked, &backbone, views, seed);
    open_aug_cache(model, &backbone, manifest, masked, views, seed, &dir)
}

/// [`aug_cache`] in folder `dir`, with `backbone` the
/// [`backbone_fingerprint`] of `model`: refuses a folder made from another
/// manifest, backbone or setting.
fn open_aug_cache(
    model: &RetrievalModel,
    backbone: &str,
    manifest: &Manifest,
    masked: bool,
    views: usize,
    seed: u64,
    dir: &Path,
) -> Result<FeatureCache> {
    if views == 0 {
        bail!("an augmentation cache needs at least one view");
    }
    let size = model.config.image_size;
    let meta = AugMeta {
        format: FORMAT.into(),
        manifest_hash: manifest.hash.clone(),
        manifest: manifest.source.clone(),
        backbone: backbone.to_owned(),
        views,
        seed,
        image_size: size,
        masked,
    };
    let meta_path = dir.join("meta.json");
    if meta_path.is_file() {
        let text = std::fs::read_to_string(&meta_path)
            .with_context(|| format!("reading {}", meta_path.display()))?;
        let found: AugMeta = serde_json::from_str(&text).with_context(|| {
            format!(
                "{}: not an augmentation cache's meta.json; delete the folder to rebuild it",
                meta_path.display()
            )
        })?;
        check_meta(dir, &found, &meta)?;
    } else {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        write_json(&meta_path, &serde_json::to_value(&meta)?)?;
    }
    let n = manifest.len();
    let missing: Vec<usize> = (0..views)
        .filter(|v| !view_path(dir, *v).is_file())
        .collect();
    let bar = indicatif::ProgressBar::new((missing.len() * n) as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "augmented views [{bar:30}] {pos}/{len} images {per_sec} eta {eta}",
        )
        .expect("template"),
    );
    if missing.is_empty() {
        bar.finish_and_clear();
    }
    let device = model.vs.device();
    let mut maps = Vec::with_capacity(views);
    let mut cameras = Vec::with_capacity(views * n);
    for v in 0..views {
        let path = view_path(dir, v);
        let cams = (0..n)
            .map(|i| view_camera(manifest, i, seed, v, size))
            .collect::<Result<Vec<_>>>()?;
        let t = if path.is_file() {
            let t = epirank_model::weights::read_tensors(&path)?;
            let t = t
                .get("maps")
                .with_context(|| format!("{}: no `maps` tensor", path.display()))?
                .shallow_clone();
            if t.size().first() != Some(&(n as i64)) {
                bail!(
                    "{}: {:?} maps for {n} images; delete it to rebuild the view",
                    path.display(),
                    t.size()
                );
            }
            t.to_device(device)
        } else {
            let t = extract_view(model, manifest, masked, seed, v, &cams, &bar)?;
            epirank_model::weights::write_named_atomic(
                &[("maps".into(), t.shallow_clone())],
                &path,
            )?;
            t
        };
        maps.push(t);
        cameras.extend(cams);
    }
    bar.finish_and_clear();
    let maps = Tensor::cat(&maps, 0);
    let s = maps.size()[2] as usize;
    let labels = manifest.instance_labels();
    Ok(FeatureCache {
        maps,
        labels: (0..views).flat_map(|_| labels.iter().copied()).collect(),
        cameras,
        s,
    })
}

fn view_path(dir: &Path, v: usize) -> PathBuf {
    dir.join(format!("view-{v:02}.safetensors"))
}

/// Refuses a cache made from another manifest, backbone or setting.
fn check_meta(dir: &Path, found: &AugMeta, want: &AugMeta) -> Result<()> {
    let d = dir.display();
    if found.format != want.format {
        bail!(
            "{d}: format {:?}, expected {FORMAT:?}; delete the folder to rebuild it",
            found.format
        );
    }
    if found.manifest_hash != want.manifest_hash {
        bail!(
            "{d}: this augmentation cache was made from another manifest ({}, hash {}), not {} (hash {}); delete the folder or choose another cache folder",
            found.manifest.display(),
            &found.manifest_hash[..12.min(found.manifest_hash.len())],
            want.manifest.display(),
            &want.manifest_hash[..12]
        );
    }
    if found.backbone != want.backbone {
        bail!(
            "{d}: this augmentation cache was made with another backbone (fingerprint {}), not this model's ({}); delete the folder or choose another cache folder",
            found.backbone,
            want.backbone
        );
    }
    let (a, b) = (
        (found.views, found.seed, found.image_size, found.masked),
        (want.views, want.seed, want.image_size, want.masked),
    );
    if a != b {
        bail!(
            "{d}: made with (views, seed, image size, masked) = {a:?}, not {b:?}; delete the folder or choose another cache folder"
        );
    }
    Ok(())
}

/// Backbone maps `[N, C, s, s]` of view `v` of every image, checking that
/// each image's transform is the one its camera was computed with.
fn extract_view(
    model: &RetrievalModel,
    manifest: &Manifest,
    masked: bool,
    seed: u64,
    v: usize,
    cams: &[Option<Camera>],
    bar: &indicatif::ProgressBar,
) -> Result<Tensor> {
    let size = model.config.image_size;
    let norm = normalization(model.config.backbone);
    let jobs = (0..manifest.len())
        .map(|i| load_job(manifest, i, masked, Some(view_seed(seed, v, i))))
        .collect::<Result<Vec<_>>>()?;
    let device = model.vs.device();
    let mut maps = Vec::new();
    let forward = crate::cache::frozen_backbone(model);
    for batch in Loader::start(jobs, size, norm, 32, 2, OnError::Fail) {
        let batch = batch?;
        for (&i, s) in batch.indices.iter().zip(&batch.samples) {
            if let Some(cam) = &manifest.records[i].camera {
                if cams[i].as_ref() != Some(&s.transform.apply_to_camera(cam)?) {
                    bail!(
                        "{}: its camera is {}×{} but the image is not; the augmented camera would not follow the crop",
                        manifest.image_path(i).display(),
                        cam.width,
                        cam.height
                    );
                }
            }
        }
        maps.push(forward(&crate::cache::batch_tensor(
            &batch.samples,
            size,
            device,
        )));
        bar.inc(batch.samples.len() as u64);
    }
    Ok(Tensor::cat(&maps, 0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::small_rrt;
    use epirank_data::co3d_retrieve::build_co3d_retrieve;
    use epirank_data::pipeline::load_sample;
    use epirank_data::synth::{generate, NoProgress, SynthParams};

    /// Train and test manifests of a tiny synthetic CO3D-Retrieve.
    fn tiny(dir: &Path) -> (Manifest, Manifest) {
        let root = dir.join("synth");
        let params = SynthParams {
            categories: 2,
            instances_per_category: 2,
            frames: 20,
            width: 64,
            height: 64,
            ..SynthParams::default()
        };
        generate(&params, &root, &NoProgress).unwrap();
        let out = dir.join("ret");
        build_co3d_retrieve(&root, &out, &Default::default(), &mut |_, _| {}).unwrap();
        (
            Manifest::read(&out.join("train.jsonl"), None).unwrap(),
            Manifest::read(&out.join("test.jsonl"), None).unwrap(),
        )
    }

    #[test]
    fn views_follow_their_crops_resume_and_refuse_other_sources() {
        let _g = crate::TORCH_RNG.lock();
        let tmp = tempfile::tempdir().unwrap();
        let (train, test) = tiny(tmp.path());
        tch::manual_seed(0);
        let model = small_rrt();
        let fp = backbone_fingerprint(&model).unwrap();
        let dir = aug_cache_dir(tmp.path(), &train, false, &fp, 2, 7);
        // The cache in `dir`, whatever the model's own folder would be.
        let open = |m: &RetrievalModel, man: &Manifest, views: usize| {
            open_aug_cache(
                m,
                &backbone_fingerprint(m).unwrap(),
                man,
                false,
                views,
                7,
                &dir,
            )
        };
        let n = train.len();
        let c = aug_cache(&model, &train, false, 2, 7, tmp.path()).unwrap();
        assert!(
            dir.join("meta.json").is_file(),
            "made in its default folder"
        );
        assert_eq!((c.len(), c.maps.size()[0]), (2 * n, 2 * n as i64));
        assert_eq!(c.labels[..n], c.labels[n..]);
        // Entry v·N + i is view v of image i: the map of that augmented
        // sample, and its camera through that sample's transform.
        let (v, i) = (1, 3);
        let job = load_job(&train, i, false, Some(view_seed(7, v, i))).unwrap();
        let s = load_sample(&job, 224, &normalization(model.config.backbone)).unwrap();
        let x = Tensor::from_slice(&s.pixels).view([1, 3, 224, 224]);
        let direct = tch::no_grad(|| model.features(&x, false));
        let cached = c.maps.narrow(0, (v * n + i) as i64, 1);
        assert!((direct - &cached).abs().max().double_value(&[]) < 1e-4);
        let cam = train.records[i].camera.as_ref().unwrap();
        assert_eq!(
            c.cameras[v * n + i].as_ref(),
            Some(&s.transform.apply_to_camera(cam).unwrap())
        );
        // Views differ from each other (another crop).
        let other = c.maps.narrow(0, i as i64, 1);
        assert!((other - cached).abs().max().double_value(&[]) > 1e-3);
        // Reopened from disk, and rebuilt after losing a view: the same.
        let again = aug_cache(&model, &train, false, 2, 7, tmp.path()).unwrap();
        assert_eq!((&again.maps - &c.maps).abs().max().double_value(&[]), 0.0);
        std::fs::remove_file(view_path(&dir, 1)).unwrap();
        let rebuilt = aug_cache(&model, &train, false, 2, 7, tmp.path()).unwrap();
        assert!((&rebuilt.maps - &c.maps).abs().max().double_value(&[]) < 1e-5);
        // Another manifest or another backbone in this folder is refused.
        let e = open(&model, &test, 2).err().expect("refused");
        assert!(e.to_string().contains("another manifest"), "{e}");
        tch::manual_seed(1);
        let other_model = small_rrt();
        let e = open(&other_model, &train, 2).err().expect("refused");
        assert!(e.to_string().contains("another backbone"), "{e}");
        // ... while its default folder is its own.
        let other_fp = backbone_fingerprint(&other_model).unwrap();
        assert_ne!(
            aug_cache_dir(tmp.path(), &train, false, &other_fp, 2, 7),
            dir
        );
        let e = open(&model, &train, 3).err().expect("refused");
        assert!(e.to_string().contains("views, seed"), "{e}");
    }
}
