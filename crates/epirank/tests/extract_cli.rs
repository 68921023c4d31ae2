//! `epirank extract` with the pretrained Lite0 on synth output: store
//! contents, resume after an interruption, refusal of mismatched stores.

mod common;

use common::{fails, ok, s, tiny_retrieve};
use epirank_retrieval::store::{read_global, read_meta};

#[test]
fn extract_resume_and_refuse() {
    let tmp = tempfile::tempdir().unwrap();
    let (ret, _) = tiny_retrieve(tmp.path(), 2, 4, 15, 64);
    let test = ret.join("test.jsonl");
    let common = [
        "--manifest",
        s(&test),
        "--device",
        "cpu",
        "--size",
        "64",
        "--batch",
        "4",
        "--chunk",
        "6",
        "--local",
    ];

    // Uninterrupted reference run.
    let a = tmp.path().join("a.safetensors");
    let text = ok(&[&["extract", "--out", s(&a)], &common[..]].concat());
    assert!(text.contains("extracted 20 images (20 now)"), "{text}");
    let ga = read_global(&a).unwrap();
    let meta = read_meta(&a).unwrap();
    assert_eq!((ga.n, ga.dim, meta.grid), (20, 320, 2));
    for row in ga.data.chunks(ga.dim) {
        let n: f32 = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4, "global descriptor norm {n}");
    }

    // Interrupted after 2 of 4 chunks, then resumed: identical store.
    let b = tmp.path().join("b.safetensors");
    let text = ok(&[
        &["extract", "--out", s(&b), "--stop-after-chunks", "2"],
        &common[..],
    ]
    .concat());
    assert!(text.contains("stopped after 2 chunks"), "{text}");
    assert!(!b.exists() && tmp.path().join("b.safetensors.partial").is_dir());
    let text = ok(&[&["extract", "--out", s(&b)], &common[..]].concat());
    assert!(
        text.contains("(8 now)"),
        "resumed run should only do the last 8 images: {text}"
    );
    assert_eq!(read_global(&b).unwrap().data, ga.data);
    assert_eq!(
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        "local tokens differ after resume"
    );
    assert!(!tmp.path().join("b.safetensors.partial").exists());

    // Same settings again: reported as done. Another model (masked input): refused.
    assert!(ok(&[&["extract", "--out", s(&a)], &common[..]].concat()).contains("already extracted"));
    let err = fails(&[&["extract", "--out", s(&a), "--masked"], &common[..]].concat());
    assert!(err.contains("was made by model"), "{err}");

    // The store evaluates.
    let ev = tmp.path().join("ev");
    let table = ok(&[
        "eval",
        "--manifest",
        s(&test),
        "--store",
        s(&a),
        "--out",
        s(&ev),
    ]);
    assert!(table.contains("| all"), "{table}");
}

#[test]
fn extract_with_a_torchvision_resnet50() {
    let tmp = tempfile::tempdir().unwrap();
    let (ret, _) = tiny_retrieve(tmp.path(), 1, 2, 10, 64);
    // Random weights with torchvision's names stand in for resnet50-0676ba61.pth.
    let w = tmp.path().join("resnet50.safetensors");
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let _net = epirank_model::backbone::Backbone::new(
        vs.root(),
        epirank_model::backbone::BackboneKind::ResNet50,
    );
    epirank_model::weights::save_atomic(&vs, &w).unwrap();
    let st = tmp.path().join("r50.safetensors");
    let model = format!("resnet50:{}", s(&w));
    let text = ok(&[
        "extract",
        "--manifest",
        s(&ret.join("test.jsonl")),
        "--model",
        &model,
        "--out",
        s(&st),
        "--size",
        "64",
        "--device",
        "cpu",
    ]);
    assert!(text.contains("extracted 5 images"), "{text}");
    let g = read_global(&st).unwrap();
    assert_eq!(g.dim, 2048);
    assert!(read_meta(&st)
        .unwrap()
        .model_hash
        .starts_with("pretrained-resnet50-"));
    // A missing weights file is an error naming it.
    let err = fails(&[
        "extract",
        "--manifest",
        s(&ret.join("test.jsonl")),
        "--model",
        "resnet50:/nonexistent.safetensors",
        "--out",
        s(&tmp.path().join("x.safetensors")),
        "--device",
        "cpu",
    ]);
    assert!(err.contains("/nonexistent.safetensors"), "{err}");
}
