//! The full retrieval model: shapes at 224 and 448 px (s = 7, 14; paper
//! Appendix F), unit global descriptors, checkpoint round trip with its
//! sidecar, and strict loading of a checkpoint into another architecture.

use epirank_model::backbone::BackboneKind;
use epirank_model::model::{pretrained_embedding, ModelConfig, RetrievalModel, EMBED_DIM};
use tch::{Device, Kind, Tensor};

#[test]
fn shapes_at_224_and_448() {
    tch::manual_seed(0);
    for (size, s) in [(224u32, 7i64), (448, 14)] {
        let cfg = ModelConfig {
            image_size: size,
            ..ModelConfig::default()
        };
        assert_eq!(cfg.grid(), s);
        let m = RetrievalModel::new(cfg, Device::Cpu);
        let x = Tensor::randn([2, 3, size as i64, size as i64], (Kind::Float, Device::Cpu));
        let e = tch::no_grad(|| m.embed(&x, false));
        assert_eq!(e.global.size(), vec![2, EMBED_DIM]);
        assert_eq!(e.local.size(), vec![2, EMBED_DIM, s, s]);
        let norms = e.global.norm_scalaropt_dim(2.0, [1i64].as_slice(), false);
        assert!((norms - 1.0).abs().max().double_value(&[]) < 1e-5);
        let p = tch::no_grad(|| pretrained_embedding(&m.features(&x, false)));
        assert_eq!(p.global.size(), vec![2, 320]);
    }
}

#[test]
fn checkpoint_round_trip_and_strictness() {
    tch::manual_seed(1);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ckpt.safetensors");
    let m = RetrievalModel::new(ModelConfig::default(), Device::Cpu);
    m.save(&path, serde_json::json!({"note": "test"})).unwrap();
    let back = RetrievalModel::load(&path, Device::Cpu).unwrap();
    assert_eq!(back.config, m.config);
    let x = Tensor::randn([1, 3, 224, 224], (Kind::Float, Device::Cpu));
    let (a, b) = tch::no_grad(|| (m.embed(&x, false), back.embed(&x, false)));
    assert_eq!((a.global - b.global).abs().max().double_value(&[]), 0.0);
    // A ResNet-50 sidecar over Lite0 weights: strict loading names the problem.
    let side = epirank_model::model::sidecar_path(&path);
    let text = std::fs::read_to_string(&side).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut v2 = v.clone();
    v2["config"]["backbone"] = serde_json::to_value(BackboneKind::ResNet50).unwrap();
    std::fs::write(&side, v2.to_string()).unwrap();
    let e = RetrievalModel::load(&path, Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("missing tensor") && e.contains("backbone."),
        "{e}"
    );
    // No sidecar: the error says every checkpoint has one.
    std::fs::remove_file(&side).unwrap();
    let e = RetrievalModel::load(&path, Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("sidecar") && e.contains("ckpt.safetensors.json"),
        "{e}"
    );
    // The one sidecar reader every caller shares: damaged JSON and a
    // missing field each name the file and what is wrong.
    std::fs::write(&side, "{\"config\": ").unwrap();
    let e = epirank_model::model::read_sidecar(&path)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ckpt.safetensors.json") && e.contains("malformed JSON"),
        "{e}"
    );
    std::fs::write(&side, "{\"extra\": {}}").unwrap();
    assert_eq!(
        epirank_model::model::read_sidecar(&path).unwrap(),
        serde_json::json!({"extra": {}})
    );
    let e = RetrievalModel::read_config(&path).unwrap_err().to_string();
    assert!(
        e.contains("ckpt.safetensors.json") && e.contains("\"config\""),
        "{e}"
    );
}
