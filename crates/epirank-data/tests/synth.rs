//! End-to-end tests of `synth`: a tiny generation passes the projection
//! check, corrupted annotations fail it, output is deterministic, and the
//! CO3Dv2 records parse back and match the files.

use std::path::{Path, PathBuf};

use epirank_data::co3d::{self, FrameAnnotation};
use epirank_data::synth::{self, check::check_dataset, Difficulty, NoProgress, SynthParams};
use epirank_data::DataError;

/// 2 categories × 2 instances × 6 frames at 96 px (non-square variants below).
fn tiny(seed: u64) -> SynthParams {
    SynthParams {
        categories: 2,
        instances_per_category: 2,
        frames: 6,
        width: 96,
        height: 96,
        seed,
        difficulty: Difficulty::Medium,
    }
}

fn generate(params: &SynthParams, dir: &Path) -> PathBuf {
    let root = dir.join("synth");
    let report = synth::generate(params, &root, &NoProgress).unwrap();
    assert!(!report.already_generated);
    assert_eq!(report.images_rendered, params.total_frames());
    root
}

fn rewrite_frames(root: &Path, category: &str, edit: impl Fn(&mut FrameAnnotation)) {
    let mut frames = co3d::read_frame_annotations(root, category).unwrap();
    frames.iter_mut().for_each(edit);
    let path = root.join(category).join(co3d::FRAME_ANNOTATIONS);
    std::fs::write(path, co3d::to_jgz(&frames).unwrap()).unwrap();
}

#[test]
fn tiny_generation_passes_check_and_corruptions_fail() {
    let tmp = tempfile::tempdir().unwrap();
    let root = generate(&tiny(0), tmp.path());
    assert!(
        !synth::partial_dir(&root).exists(),
        "partial dir must be renamed away"
    );
    let report = check_dataset(&root).unwrap();
    assert!(report.passed(), "{}", report.summary());
    assert_eq!(report.categories.len(), 2);

    // Transposed R (still a rotation, so only the check can catch it).
    rewrite_frames(&root, "mug", |f| {
        let r = f.viewpoint.r;
        f.viewpoint.r = [0, 1, 2].map(|i| [0, 1, 2].map(|j| r[j][i]));
    });
    let report = check_dataset(&root).unwrap();
    assert!(!report.passed());
    assert_eq!(
        report.failing().iter().filter(|(c, _)| *c == "mug").count(),
        2,
        "{}",
        report.summary()
    );
    assert!(
        report.failing().iter().all(|(c, _)| *c == "mug"),
        "bottle must still pass"
    );

    // Flipped principal-point sign.
    rewrite_frames(&root, "mug", |f| {
        let r = f.viewpoint.r;
        f.viewpoint.r = [0, 1, 2].map(|i| [0, 1, 2].map(|j| r[j][i]));
        f.viewpoint.principal_point = f.viewpoint.principal_point.map(|p| -p);
    });
    assert!(!check_dataset(&root).unwrap().passed());

    // Swapped image size: H and W differ only in non-square images, tested below.
    rewrite_frames(&root, "mug", |f| {
        f.viewpoint.principal_point = f.viewpoint.principal_point.map(|p| -p)
    });
    assert!(
        check_dataset(&root).unwrap().passed(),
        "undoing the corruption must pass again"
    );
}

#[test]
fn non_square_images_pass_and_swapped_size_fails() {
    let tmp = tempfile::tempdir().unwrap();
    let params = SynthParams {
        categories: 1,
        instances_per_category: 1,
        width: 120,
        height: 80,
        ..tiny(3)
    };
    let root = generate(&params, tmp.path());
    let report = check_dataset(&root).unwrap();
    assert!(report.passed(), "{}", report.summary());
    let frames = co3d::read_frame_annotations(&root, "mug").unwrap();
    assert_eq!(frames[0].image.size, [80, 120], "image.size is [H, W]");
    rewrite_frames(&root, "mug", |f| {
        f.image.size = [f.image.size[1], f.image.size[0]]
    });
    assert!(!check_dataset(&root).unwrap().passed());
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let a = generate(&tiny(7), &tmp.path().join("a"));
    let b = generate(&tiny(7), &tmp.path().join("b"));
    let c = generate(&tiny(8), &tmp.path().join("c"));
    let files = [
        "mug/mug_001/images/frame000004.jpg",
        "mug/mug_001/masks/frame000004.png",
        "bottle/bottle_000/pointcloud.ply",
        "bottle/frame_annotations.jgz",
        "bottle/sequence_annotations.jgz",
        "bottle/set_lists/set_lists_fewview_dev.json",
    ];
    for f in files {
        let (fa, fb) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        assert!(fa == fb, "{f} differs between two runs with the same seed");
    }
    for f in &files[..4] {
        assert_ne!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(c.join(f)).unwrap(),
            "{f} equal across seeds"
        );
    }
    // synth.json records the seed, so it differs only by parameters.
    assert_eq!(
        std::fs::read(a.join("synth.json")).unwrap(),
        std::fs::read(b.join("synth.json")).unwrap()
    );
}

#[test]
fn annotations_parse_back_and_match_files() {
    let tmp = tempfile::tempdir().unwrap();
    let params = tiny(1);
    let root = generate(&params, tmp.path());
    assert_eq!(co3d::list_categories(&root).unwrap(), vec!["bottle", "mug"]);
    for cat in ["mug", "bottle"] {
        let frames = co3d::read_frame_annotations(&root, cat).unwrap();
        assert_eq!(frames.len(), 12);
        for f in &frames {
            assert_eq!(f.viewpoint.intrinsics_format, "ndc_norm_image_bounds");
            assert_eq!(
                f.image.path,
                format!(
                    "{cat}/{}/images/frame{:06}.jpg",
                    f.sequence_name,
                    f.frame_number + 1
                )
            );
            let (w, h) = image::image_dimensions(root.join(&f.image.path)).unwrap();
            assert_eq!([h, w], f.image.size);
            let cam = f.viewpoint.to_camera(h, w).unwrap();
            assert_eq!((cam.width, cam.height), (w, h));
            let mask = f.mask.as_ref().unwrap();
            let m = image::open(root.join(&mask.path)).unwrap().to_luma8();
            let count = m.pixels().filter(|p| p[0] == 255).count();
            assert!(m.pixels().all(|p| p[0] == 0 || p[0] == 255));
            assert_eq!(count as f64, mask.mass);
            assert!(count > 100, "object too small: {count} px");
            assert!(f.meta.contains_key("frame_type"));
        }
        // Raw JSON carries CO3Dv2's field names.
        let raw: serde_json::Value = serde_json::from_slice(&{
            use std::io::Read;
            let mut s = Vec::new();
            flate2::read::GzDecoder::new(
                std::fs::File::open(root.join(cat).join(co3d::FRAME_ANNOTATIONS)).unwrap(),
            )
            .read_to_end(&mut s)
            .unwrap();
            s
        })
        .unwrap();
        let first = &raw[0];
        for key in [
            "sequence_name",
            "frame_number",
            "frame_timestamp",
            "image",
            "depth",
            "mask",
            "viewpoint",
            "meta",
        ] {
            assert!(first.get(key).is_some(), "missing {key}");
        }
        for key in [
            "R",
            "T",
            "focal_length",
            "principal_point",
            "intrinsics_format",
        ] {
            assert!(
                first["viewpoint"].get(key).is_some(),
                "missing viewpoint.{key}"
            );
        }
        let seqs = co3d::read_sequence_annotations(&root, cat).unwrap();
        assert_eq!(seqs.len(), 2);
        for s in &seqs {
            let pc = s.point_cloud.as_ref().unwrap();
            let pts = epirank_data::ply::read_ply_points(&root.join(&pc.path)).unwrap();
            assert_eq!(pts.len() as u64, pc.n_points);
        }
        let sets: co3d::SetList =
            co3d::read_json(&root.join(cat).join("set_lists/set_lists_fewview_dev.json")).unwrap();
        assert_eq!(sets["train"].len(), 6, "instance 0 → train");
        assert_eq!(sets["val"].len(), 6, "instance 1 → val");
        assert!(sets["test"].is_empty());
        for (seq, n, path) in &sets["train"] {
            assert_eq!(path, &co3d::image_path(cat, seq, *n));
        }
    }
}

#[test]
fn rerun_is_skipped_or_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let params = tiny(2);
    let root = generate(&params, tmp.path());
    let again = synth::generate(&params, &root, &NoProgress).unwrap();
    assert!(again.already_generated);
    let other = SynthParams {
        seed: 3,
        ..params.clone()
    };
    let err = synth::generate(&other, &root, &NoProgress).unwrap_err();
    assert!(matches!(err, DataError::ParamsMismatch { .. }), "{err}");
    assert!(err.to_string().contains("different parameters"));

    // A directory that is not a synth output is refused, not overwritten.
    let foreign = tmp.path().join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    let err = synth::generate(&params, &foreign, &NoProgress).unwrap_err();
    assert!(err.to_string().contains("synth.json"), "{err}");

    let too_many = SynthParams {
        categories: 11,
        ..params
    };
    let err = synth::generate(&too_many, &tmp.path().join("x"), &NoProgress).unwrap_err();
    assert!(err.to_string().contains("--categories"), "{err}");
}

#[test]
fn interrupted_run_resumes_from_partial() {
    let tmp = tempfile::tempdir().unwrap();
    let params = tiny(4);
    let reference = generate(&params, &tmp.path().join("ref"));
    // Simulate an interruption after the first category: a partial dir
    // holding synth.json and the completed category (mug, alphabetically
    // after bottle but first in generation order).
    let root = tmp.path().join("resumed");
    let partial = synth::partial_dir(&root);
    std::fs::create_dir_all(&partial).unwrap();
    std::fs::copy(reference.join("synth.json"), partial.join("synth.json")).unwrap();
    copy_dir(&reference.join("mug"), &partial.join("mug"));
    let report = synth::generate(&params, &root, &NoProgress).unwrap();
    assert_eq!(report.categories_resumed, 1);
    assert_eq!(report.images_rendered, 12);
    let f = "bottle/bottle_001/images/frame000002.jpg";
    assert_eq!(
        std::fs::read(root.join(f)).unwrap(),
        std::fs::read(reference.join(f)).unwrap()
    );
    assert!(check_dataset(&root).unwrap().passed());
}

#[test]
fn contact_sheet_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let root = generate(&tiny(5), tmp.path());
    let out = tmp.path().join("sheet.png");
    let opts = synth::sheet::SheetOptions {
        instances: 3,
        views: 4,
        tile: 32,
    };
    assert_eq!(
        synth::sheet::contact_sheet(&root, &out, &opts).unwrap(),
        out
    );
    let (w, h) = image::image_dimensions(&out).unwrap();
    assert_eq!((w, h), (2 + 4 * 34, 2 + 3 * 34));
}

#[test]
fn check_names_missing_files() {
    let tmp = tempfile::tempdir().unwrap();
    let err = check_dataset(tmp.path()).unwrap_err();
    assert!(err.to_string().contains("frame_annotations.jgz"), "{err}");
    let root = generate(&tiny(6), tmp.path());
    std::fs::write(
        root.join("mug").join(co3d::SEQUENCE_ANNOTATIONS),
        b"not gzip",
    )
    .unwrap();
    let err = check_dataset(&root).unwrap_err();
    assert!(
        err.to_string().contains("sequence_annotations.jgz"),
        "{err}"
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}
