//! Dataset builders on `epirank synth` output (read as CO3Dv2) and on
//! small SOP / folder fixtures written here.

use std::path::Path;

use epirank_data::co3d_retrieve::{
    build_co3d_retrieve, select_extra_views, select_views, Co3dRetrieveOptions, VIEWS_PER_INSTANCE,
};
use epirank_data::manifest::Manifest;
use epirank_data::synth::{generate, NoProgress, SynthParams};

fn tiny_synth(dir: &Path) -> std::path::PathBuf {
    synth_with(dir, "synth", 4)
}

fn synth_with(dir: &Path, name: &str, instances: usize) -> std::path::PathBuf {
    let root = dir.join(name);
    let params = SynthParams {
        categories: 3,
        instances_per_category: instances,
        frames: 20,
        width: 64,
        height: 64,
        ..SynthParams::default()
    };
    generate(&params, &root, &NoProgress).unwrap();
    root
}

#[test]
fn co3d_retrieve_on_synth() {
    let dir = tempfile::tempdir().unwrap();
    let root = tiny_synth(dir.path());
    let out = dir.path().join("retrieve");
    let opts = Co3dRetrieveOptions::default();
    let mut calls = 0;
    let s = build_co3d_retrieve(&root, &out, &opts, &mut |_, _| calls += 1).unwrap();
    assert!(calls >= 2);
    assert_eq!(s.sequences_seen, 12);
    assert!(s.skipped.is_empty(), "{:?}", s.skipped);
    // Halves by instance, stratified: 2 + 2 per category.
    assert_eq!((s.train.instances, s.test.instances), (6, 6));
    assert_eq!((s.train.categories, s.test.categories), (3, 3));
    assert_eq!(s.train.images, 6 * VIEWS_PER_INSTANCE);
    let train = Manifest::read(&out.join("train.jsonl"), None).unwrap();
    let test = Manifest::read(&out.join("test.jsonl"), None).unwrap();
    assert_eq!(train.root, std::fs::canonicalize(&root).unwrap());
    let tr: std::collections::BTreeSet<_> = train.records.iter().map(|r| &r.instance).collect();
    assert!(
        test.records.iter().all(|r| !tr.contains(&r.instance)),
        "instances leak across splits"
    );
    // Every record's image and mask exist and its camera came through.
    for (m, i) in test.records.iter().enumerate().map(|(i, r)| (r, i)) {
        assert!(test.image_path(i).is_file());
        assert!(test.mask_path(i).unwrap().is_file());
        assert!(m.camera.is_some());
    }
    // The five views of an instance are ≈ 72° apart around the object.
    let cams: Vec<_> = test.records[..5]
        .iter()
        .map(|r| r.camera.clone().unwrap())
        .collect();
    let c = epirank_data::co3d_retrieve::closest_approach(&cams).unwrap();
    let mut az = epirank_data::co3d_retrieve::orbit_azimuths(&cams, &c).unwrap();
    az.sort_by(f64::total_cmp);
    for w in az.windows(2) {
        let gap = w[1] - w[0];
        assert!(
            (gap - 72.0).abs() <= 2.0 * epirank_data::co3d_retrieve::AZIMUTH_TOLERANCE_DEG,
            "gap {gap:.1}° in {az:?}"
        );
    }
    // Deterministic.
    let out2 = dir.path().join("retrieve2");
    build_co3d_retrieve(&root, &out2, &opts, &mut |_, _| {}).unwrap();
    assert_eq!(
        std::fs::read(out.join("test.jsonl")).unwrap(),
        std::fs::read(out2.join("test.jsonl")).unwrap()
    );
    // Unknown category is an error naming it.
    let bad = Co3dRetrieveOptions {
        categories: vec!["teapot".into()],
        ..Default::default()
    };
    let e = build_co3d_retrieve(&root, &dir.path().join("x"), &bad, &mut |_, _| {}).unwrap_err();
    assert!(e.to_string().contains("\"teapot\""), "{e}");
}

/// Data scaling: a larger generation with the default's test instances
/// keeps the test split byte for byte; capped training splits are nested.
#[test]
fn fixed_test_split_and_capped_training_instances() {
    let dir = tempfile::tempdir().unwrap();
    let small = tiny_synth(dir.path());
    let base = dir.path().join("base");
    build_co3d_retrieve(&small, &base, &Default::default(), &mut |_, _| {}).unwrap();
    let test = Manifest::read(&base.join("test.jsonl"), None).unwrap();
    let fixed: Vec<String> = test.records.iter().map(|r| r.instance.clone()).collect();
    let fixed_set: std::collections::BTreeSet<String> = fixed.iter().cloned().collect();
    let big = synth_with(dir.path(), "big", 7);
    let instances = |p: &Path| -> std::collections::BTreeSet<String> {
        let m = Manifest::read(p, None).unwrap();
        m.records.iter().map(|r| r.instance.clone()).collect()
    };
    let mut trains = Vec::new();
    for cap in [Some(2), Some(3), None] {
        let out = dir.path().join(format!("scaled-{cap:?}"));
        let s = build_co3d_retrieve(
            &big,
            &out,
            &Co3dRetrieveOptions {
                test_instances: Some(fixed.clone()),
                train_per_category: cap,
                ..Default::default()
            },
            &mut |_, _| {},
        )
        .unwrap();
        assert!(
            std::fs::read(out.join("test.jsonl")).unwrap()
                == std::fs::read(base.join("test.jsonl")).unwrap(),
            "the fixed test split changed"
        );
        // 7 per category, 2 of them test: 5 train unless capped.
        assert_eq!(s.train.instances, 3 * cap.unwrap_or(5));
        assert_eq!(s.unused, 3 * (5 - cap.unwrap_or(5)));
        let tr = instances(&out.join("train.jsonl"));
        assert!(tr.is_disjoint(&fixed_set));
        trains.push(tr);
    }
    assert!(trains[0].is_subset(&trains[1]) && trains[1].is_subset(&trains[2]));
    // A test instance the generation lacks is an error naming it.
    let mut missing = fixed.clone();
    missing.push("mug/not_a_sequence".into());
    let e = build_co3d_retrieve(
        &big,
        &dir.path().join("bad"),
        &Co3dRetrieveOptions {
            test_instances: Some(missing),
            ..Default::default()
        },
        &mut |_, _| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("mug/not_a_sequence"), "{e}");
}

/// `--train-views`: more views per training sequence, the test split and
/// the standard training views untouched, the extras marked.
#[test]
fn more_training_views() {
    let dir = tempfile::tempdir().unwrap();
    let root = tiny_synth(dir.path());
    let base = dir.path().join("base");
    build_co3d_retrieve(&root, &base, &Default::default(), &mut |_, _| {}).unwrap();
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    // Five is the default, file for file.
    let five = dir.path().join("five");
    let opts = |k| Co3dRetrieveOptions {
        train_views: Some(k),
        ..Default::default()
    };
    build_co3d_retrieve(&root, &five, &opts(5), &mut |_, _| {}).unwrap();
    assert_eq!(read(&base, "train.jsonl"), read(&five, "train.jsonl"));
    assert_eq!(read(&base, "test.jsonl"), read(&five, "test.jsonl"));
    let ten = dir.path().join("ten");
    let s = build_co3d_retrieve(&root, &ten, &opts(10), &mut |_, _| {}).unwrap();
    assert_eq!(read(&base, "test.jsonl"), read(&ten, "test.jsonl"));
    assert_eq!((s.train.instances, s.train.images), (6, 60));
    let train = Manifest::read(&ten.join("train.jsonl"), None).unwrap();
    let plain = Manifest::read(&base.join("train.jsonl"), None).unwrap();
    let standard: Vec<_> = train
        .records
        .iter()
        .filter(|r| !r.extra_view)
        .cloned()
        .collect();
    assert_eq!(
        standard, plain.records,
        "the standard training views changed"
    );
    let mut paths: Vec<&str> = train.records.iter().map(|r| r.path.as_str()).collect();
    paths.sort_unstable();
    paths.dedup();
    assert_eq!(paths.len(), 60, "a frame chosen twice");
    assert!(train
        .records
        .iter()
        .filter(|r| r.extra_view)
        .all(|r| r.camera.is_some()));
    // Not a multiple of five: refused, saying what to give.
    let e =
        build_co3d_retrieve(&root, &dir.path().join("x"), &opts(7), &mut |_, _| {}).unwrap_err();
    assert!(e.to_string().contains("multiple of 5"), "{e}");
    assert!(!dir.path().join("x").exists());
}

#[test]
fn view_selection_and_coverage() {
    // 24 frames evenly over 360°: picks 1, 6 (75°), 11 (150°), 15 (210°), 20 (285°).
    let frames: Vec<(u32, f64)> = (0..24).map(|i| (i + 1, i as f64 * 15.0)).collect();
    let sel = select_views(&frames).unwrap();
    let nums: Vec<u32> = sel.iter().map(|s| s.frame_number).collect();
    assert_eq!(nums, vec![1, 6, 11, 15, 20]);
    // Only half an orbit: refused.
    let half: Vec<(u32, f64)> = (0..12).map(|i| (i + 1, i as f64 * 15.0)).collect();
    let e = select_views(&half).unwrap_err();
    assert!(e.contains("coverage too small"), "{e}");
    // Ten views: the frames nearest 36°, 108°, 180°, 252°, 324°.
    let extra = select_extra_views(&frames, &sel, 10);
    let nums: Vec<u32> = extra.iter().map(|s| s.frame_number).collect();
    assert_eq!(nums, vec![3, 8, 13, 18, 23]);
    // More views than frames: each frame once, then no more.
    let few: Vec<(u32, f64)> = (0..8).map(|i| (i + 1, i as f64 * 45.0)).collect();
    let sel = select_views(&few).unwrap();
    let extra = select_extra_views(&few, &sel, 20);
    assert_eq!(sel.len() + extra.len(), 8);
}

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

#[test]
fn sop_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    write(
        &root.join("Ebay_train.txt"),
        "image_id class_id super_class_id path\n1 1 1 bicycle_final/111_0.JPG\n2 1 1 bicycle_final/111_1.JPG\n3 2 2 chair_final/222_0.JPG\n",
    );
    write(
        &root.join("Ebay_test.txt"),
        "image_id class_id super_class_id path\n4 3 1 bicycle_final/333_0.JPG\n5 3 1 bicycle_final/333_1.JPG\n",
    );
    for p in [
        "bicycle_final/111_0.JPG",
        "bicycle_final/111_1.JPG",
        "chair_final/222_0.JPG",
        "bicycle_final/333_0.JPG",
        "bicycle_final/333_1.JPG",
    ] {
        write(&root.join(p), "x");
    }
    let out = root.join("m");
    let s = epirank_data::sop::build_sop(root, &out, true).unwrap();
    assert_eq!(
        (s.train.images, s.train.instances, s.train.categories),
        (3, 2, 2)
    );
    assert_eq!((s.test.images, s.test.instances), (2, 1));
    let m = Manifest::read(&out.join("train.jsonl"), None).unwrap();
    assert_eq!(m.records[2].category, "chair");
    assert_eq!(m.records[2].instance, "2");
    assert_eq!(m.instance_labels(), vec![0, 0, 1]);
    // Missing image, bad header, short line: errors naming file and line.
    std::fs::remove_file(root.join("chair_final/222_0.JPG")).unwrap();
    let e = epirank_data::sop::build_sop(root, &out, true)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("1 listed images are missing") && e.contains("chair_final/222_0.JPG"),
        "{e}"
    );
    write(&root.join("Ebay_train.txt"), "id class super path\n");
    let e = epirank_data::sop::build_sop(root, &out, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("Ebay_train.txt") && e.contains("line 1: expected the header"),
        "{e}"
    );
    write(
        &root.join("Ebay_train.txt"),
        "image_id class_id super_class_id path\n1 1 bicycle_final/a.JPG\n",
    );
    let e = epirank_data::sop::build_sop(root, &out, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("line 2: expected 4 fields"), "{e}");
}

#[test]
fn folder_and_csv() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("mine");
    for p in ["a/1.jpg", "a/2.PNG", "b/x.jpeg", "b/notes.txt"] {
        write(&root.join(p), "x");
    }
    let recs = epirank_data::folder::scan_folder(&root, "test").unwrap();
    let paths: Vec<&str> = recs.iter().map(|r| r.path.as_str()).collect();
    assert_eq!(paths, vec!["a/1.jpg", "a/2.PNG", "b/x.jpeg"]);
    assert_eq!(recs[2].instance, "b");
    let csv = dir.path().join("list.csv");
    write(
        &csv,
        "path,instance,split\na/1.jpg,cup,train\nb/x.jpeg,cup,test\n",
    );
    let recs = epirank_data::folder::read_csv(&csv, "test").unwrap();
    assert_eq!(
        (recs[0].split.as_str(), recs[1].split.as_str()),
        ("train", "test")
    );
    write(&csv, "path,instance\na/1.jpg\n");
    let e = epirank_data::folder::read_csv(&csv, "test")
        .unwrap_err()
        .to_string();
    assert!(e.contains("line 2: expected 2 fields, found 1"), "{e}");
    // Cameras attach by path; an unknown path is an error.
    let mut recs = epirank_data::folder::scan_folder(&root, "test").unwrap();
    let cam = r#"{"k": [[100,0,50],[0,100,50],[0,0,1]], "r": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,1], "width": 100, "height": 100}"#;
    let cams = dir.path().join("cams.json");
    write(&cams, &format!("{{\"a/1.jpg\": {cam}}}"));
    epirank_data::folder::attach_cameras(&mut recs, &cams).unwrap();
    assert!(recs[0].camera.is_some() && recs[1].camera.is_none());
    write(&cams, &format!("{{\"zzz.jpg\": {cam}}}"));
    assert!(epirank_data::folder::attach_cameras(&mut recs, &cams).is_err());
}

#[test]
fn manifest_errors_name_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.jsonl");
    let good = r#"{"path": "a.jpg", "instance": "i", "category": "c", "split": "test"}"#;
    write(
        &p,
        &format!(
            "{good}\n{}\n",
            r#"{"path": "b.jpg", "instance": "i", "category": "c", "split": "test", "camera": {"k": [[1,0,0],[0,1,0]], "r": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,0], "width": 2, "height": 2}}"#
        ),
    );
    let e = Manifest::read(&p, None).unwrap_err().to_string();
    assert!(
        e.contains("m.jsonl line 2") && e.contains("camera.k: expected a 3×3 matrix, found 2 rows"),
        "{e}"
    );
    write(&p, &format!("{good}\n{{\"path\": \"/abs.jpg\", \"instance\": \"i\", \"category\": \"c\", \"split\": \"t\"}}\n"));
    let e = Manifest::read(&p, None).unwrap_err().to_string();
    assert!(e.contains("line 2") && e.contains("absolute"), "{e}");
    write(&p, &format!("{good}\n{{\"path\": \"x\"}}\n"));
    assert!(Manifest::read(&p, None)
        .unwrap_err()
        .to_string()
        .contains("line 2: missing field"));
    write(&p, "\n");
    assert!(Manifest::read(&p, None)
        .unwrap_err()
        .to_string()
        .contains("empty"));
    // Without dataset.json the root is the manifest's directory; with it, the recorded root.
    write(&p, &format!("{good}\n"));
    assert_eq!(Manifest::read(&p, None).unwrap().root, dir.path());
    write(&dir.path().join("dataset.json"), "{\"root\": \"/data/x\"}");
    assert_eq!(Manifest::read(&p, None).unwrap().root, Path::new("/data/x"));
}
