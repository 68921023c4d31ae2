//! `epirank dataset` + `epirank eval` end to end: synth → CO3D-Retrieve →
//! rankings / stores → metrics.json, and the errors around them.

mod common;

use common::{fails, ok, s, tiny_retrieve};

use std::path::{Path, PathBuf};

use epirank_data::manifest::Manifest;
use epirank_retrieval::store::{write_store, StoreMeta, STORE_FORMAT, STORE_VERSION};

/// A tiny synth dataset and its CO3D-Retrieve manifests.
fn dataset(dir: &Path) -> PathBuf {
    let (out, text) = tiny_retrieve(dir, 2, 4, 15, 48);
    assert!(
        text.contains("CO3D-Retrieve: 40 images of 8 object instances"),
        "{text}"
    );
    out
}

fn json_file(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn metrics(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
}

#[test]
fn rankings_and_stores_evaluate_to_the_expected_metrics() {
    let tmp = tempfile::tempdir().unwrap();
    let out = dataset(tmp.path());
    let test = out.join("test.jsonl");
    let m = Manifest::read(&test, None).unwrap();
    assert_eq!(m.len(), 20);

    // A perfect ranking: each query's own instance first.
    let mut lines = String::new();
    for r in &m.records {
        let mut ranked: Vec<&str> = m
            .records
            .iter()
            .filter(|o| o.instance == r.instance)
            .map(|o| o.path.as_str())
            .collect();
        ranked.extend(
            m.records
                .iter()
                .filter(|o| o.instance != r.instance)
                .map(|o| o.path.as_str()),
        );
        lines += &serde_json::json!({"query": r.path, "ranked": ranked}).to_string();
        lines.push('\n');
    }
    let rk = tmp.path().join("perfect.jsonl");
    std::fs::write(&rk, &lines).unwrap();
    let e1 = tmp.path().join("e1");
    let table = ok(&[
        "eval",
        "--manifest",
        s(&test),
        "--ranking",
        s(&rk),
        "--out",
        s(&e1),
    ]);
    assert!(table.contains("| all"), "{table}");
    let v = metrics(&e1);
    for k in ["R@1", "R@10", "R@50", "mAP"] {
        assert_eq!(v[k], 100.0, "{k}: {v}");
    }
    // Refuses to overwrite without --force.
    let again = fails(&[
        "eval",
        "--manifest",
        s(&test),
        "--ranking",
        s(&rk),
        "--out",
        s(&e1),
    ]);
    assert!(again.contains("--force"), "{again}");

    // A partial, adversarial ranking: every query lists only negatives;
    // positives then follow in manifest order. Each instance has 5 views, so
    // a query's 4 positives rank right after the listed negatives.
    let mut lines = String::new();
    for r in &m.records {
        let neg: Vec<&str> = m
            .records
            .iter()
            .filter(|o| o.instance != r.instance)
            .map(|o| o.path.as_str())
            .collect();
        lines += &serde_json::json!({"query": r.path, "ranked": neg}).to_string();
        lines.push('\n');
    }
    std::fs::write(&rk, &lines).unwrap();
    let e2 = tmp.path().join("e2");
    ok(&[
        "eval",
        "--manifest",
        s(&test),
        "--ranking",
        s(&rk),
        "--out",
        s(&e2),
    ]);
    let v = metrics(&e2);
    assert_eq!(
        (v["R@1"].as_f64().unwrap(), v["R@10"].as_f64().unwrap()),
        (0.0, 0.0)
    );
    assert_eq!(v["R@50"], 100.0);
    // All 15 negatives are listed, so the 4 positives rank 16..19:
    // AP = mean over p = 1..4 of p / (15 + p).
    let ap: f64 = (1..=4).map(|p| p as f64 / (15 + p) as f64).sum::<f64>() / 4.0;
    assert!(
        (v["mAP"].as_f64().unwrap() - 100.0 * ap).abs() < 1e-9,
        "{v}"
    );

    // A store whose descriptors are one-hot per instance: perfect retrieval.
    let labels = m.instance_labels();
    let dim = 8;
    let mut global = vec![0f32; m.len() * dim];
    for (i, &l) in labels.iter().enumerate() {
        global[i * dim + l as usize] = 1.0;
    }
    let meta = |hash: &str| StoreMeta {
        format: STORE_FORMAT.into(),
        version: STORE_VERSION,
        manifest_hash: hash.into(),
        model_hash: "test".into(),
        image_size: 48,
        grid: 7,
        n: m.len(),
        dim,
    };
    let st = tmp.path().join("store.safetensors");
    write_store(&st, &global, None, &meta(&m.hash)).unwrap();
    let e3 = tmp.path().join("e3");
    ok(&[
        "eval",
        "--manifest",
        s(&test),
        "--store",
        s(&st),
        "--out",
        s(&e3),
    ]);
    assert_eq!(metrics(&e3)["mAP"], 100.0);
    // The builder wrote every instance's Overlap Score (Appendix E) beside
    // the manifests; eval reports R@1 by its bins, every query in one.
    let os = json_file(&test.parent().unwrap().join("overlap.json"));
    let scores = os["instances"].as_object().unwrap();
    assert_eq!(scores.len(), 8, "2 categories × 4 instances");
    assert!(scores
        .values()
        .all(|v| (0.0..=1.0).contains(&v.as_f64().unwrap())));
    let by = &metrics(&e3)["r1_by_overlap"];
    let bins = by["bins"].as_array().unwrap();
    assert_eq!(bins.len(), 10);
    let n = |b: &serde_json::Value| b["n_queries"].as_u64().unwrap();
    let total: u64 = bins.iter().map(n).sum::<u64>() + n(&by["below"]) + n(&by["above"]);
    assert_eq!(total as usize, m.len());
    assert!(bins
        .iter()
        .all(|b| b["r_at_1"].is_null() || b["r_at_1"] == 1.0));
    // A store made from another manifest is refused, saying so.
    write_store(&st, &global, None, &meta("0123")).unwrap();
    let err = fails(&[
        "eval",
        "--manifest",
        s(&test),
        "--store",
        s(&st),
        "--out",
        s(&tmp.path().join("e4")),
    ]);
    assert!(err.contains("was made from manifest 0123"), "{err}");
}

#[test]
fn bad_ranking_files_name_the_line() {
    let tmp = tempfile::tempdir().unwrap();
    let out = dataset(tmp.path());
    let test = out.join("test.jsonl");
    let m = Manifest::read(&test, None).unwrap();
    let rk = tmp.path().join("r.jsonl");
    let q = &m.records[0].path;
    for (text, needle) in [
        (
            format!("{{\"query\": \"{q}\", \"ranked\": [\"nope.jpg\"]}}\n"),
            "line 1: ranked item \"nope.jpg\" is not in the evaluated split",
        ),
        (
            format!("{{\"query\": \"{q}\", \"ranked\": []}}\n{{bad\n"),
            "line 2: malformed JSON",
        ),
        (
            format!("{{\"query\": \"{q}\", \"ranked\": []}}\n"),
            "19 of 20 queries have no ranking line",
        ),
    ] {
        std::fs::write(&rk, text).unwrap();
        let err = fails(&[
            "eval",
            "--manifest",
            s(&test),
            "--ranking",
            s(&rk),
            "--out",
            s(&tmp.path().join("x")),
        ]);
        assert!(err.contains(needle), "expected {needle:?} in {err}");
    }
    // A manifest with two splits needs --split.
    let both = tmp.path().join("both.jsonl");
    let text = std::fs::read_to_string(out.join("train.jsonl")).unwrap()
        + &std::fs::read_to_string(&test).unwrap();
    std::fs::write(&both, text).unwrap();
    std::fs::copy(out.join("dataset.json"), tmp.path().join("dataset.json")).unwrap();
    let err = fails(&[
        "eval",
        "--manifest",
        s(&both),
        "--ranking",
        s(&rk),
        "--out",
        s(&tmp.path().join("y")),
    ]);
    assert!(err.contains("pass --split"), "{err}");
    // A missing manifest: named, and the OS's reason said once.
    let missing = tmp.path().join("missing.jsonl");
    let err = fails(&[
        "eval",
        "--manifest",
        s(&missing),
        "--ranking",
        s(&rk),
        "--out",
        s(&tmp.path().join("z")),
    ]);
    assert!(err.contains("missing.jsonl"), "{err}");
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");
}
