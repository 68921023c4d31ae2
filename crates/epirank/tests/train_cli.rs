//! `epirank train global|rerank` and `epirank experiment table1` end to end
//! on a tiny synthetic benchmark: run folders, exact resume after an
//! interruption, refusal of a changed config, the summary.json schema.

mod common;

use std::path::Path;

use common::{fails, fails_owned, json, ok, ok_owned, on_data, run_log, s, tiny_retrieve, untimed};
use serde_json::Value;

/// The tests of this file each run training processes on both cores; one
/// at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The `method` of every row of a `summary.json`, in order.
fn row_methods(summary: &Value) -> Vec<&str> {
    summary["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["method"].as_str().unwrap())
        .collect()
}

#[test]
fn train_resume_and_table1() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let (data, _) = tiny_retrieve(dir.path(), 2, 4, 10, 64);
    let cache = dir.path().join("cache");
    let on = |head: &[&str], out: &Path, extra: &[&str]| on_data(head, &data, out, &cache, extra);
    let global = ["train", "global"];
    let rerank = ["train", "rerank"];

    // Global head: straight, and interrupted after 1 epoch then resumed.
    let (g1, g2) = (dir.path().join("g1"), dir.path().join("g2"));
    ok_owned(&on(&global, &g1, &["--epochs", "4"]));
    let out = ok_owned(&on(
        &global,
        &g2,
        &["--epochs", "4", "--stop-after-epochs", "1"],
    ));
    assert!(out.contains("re-run"), "{out}");
    assert!(!g2.join("metrics.json").exists());
    assert_eq!(run_log(&g2).len(), 1);
    let out = ok_owned(&on(&global, &g2, &["--epochs", "4"]));
    assert!(out.contains("resuming"), "{out}");
    assert_eq!(untimed(run_log(&g1)), untimed(run_log(&g2)));
    let (m1, m2) = (
        json(&g1.join("metrics.json")),
        json(&g2.join("metrics.json")),
    );
    assert_eq!(m1["R@1"], m2["R@1"]);
    assert_eq!(m1["mAP"], m2["mAP"]);
    for f in [
        "config.json",
        "model.safetensors",
        "state.json",
        "curves.png",
    ] {
        assert!(g2.join(f).is_file(), "{f}");
    }
    assert_eq!(json(&g2.join("config.json"))["seed"], 0);
    // A changed configuration on the same folder is refused.
    let err = fails_owned(&on(&global, &g2, &["--epochs", "4", "--lr", "0.5"]));
    assert!(
        err.contains("another configuration") && err.contains("config"),
        "{err}"
    );

    // RRT with the Epipolar Loss and dropout (libtorch's random masks),
    // interrupted and resumed, equals straight.
    let (r1, r2) = (dir.path().join("r1"), dir.path().join("r2"));
    let rr = [
        "--global",
        s(&g1),
        "--epi",
        "epi",
        "--epochs",
        "3",
        "--k",
        "5",
        "--dropout",
        "0.1",
    ];
    ok_owned(&on(&rerank, &r1, &rr));
    ok_owned(&on(
        &rerank,
        &r2,
        &[&rr[..], &["--stop-after-epochs", "2"][..]].concat(),
    ));
    ok_owned(&on(&rerank, &r2, &rr));
    let (l1, l2) = (untimed(run_log(&r1)), untimed(run_log(&r2)));
    assert_eq!(l1.len(), 3);
    assert_eq!(l1, l2);
    assert!(l1[2]["epipolar"].as_f64().unwrap() > 0.0);
    let (a, b) = (
        json(&r1.join("metrics.json")),
        json(&r2.join("metrics.json")),
    );
    assert_eq!(a["method"], "rrt-epi");
    assert_eq!(a["R@1"], b["R@1"]);
    assert!(a["epipolar_agreement"].as_f64().is_some());

    // Augmented views, label smoothing and a hard-negative pool: the views
    // are cached beside the frozen features (once), the run records all
    // three in its config; a pool of 0 and a dropout of 1 are refused
    // before anything is made.
    let r3 = dir.path().join("r3");
    ok_owned(&on(
        &rerank,
        &r3,
        &[
            "--global",
            s(&g1),
            "--epochs",
            "1",
            "--aug-views",
            "2",
            "--label-smoothing",
            "0.1",
            "--hard-negatives",
            "3",
            "--k",
            "5",
        ],
    ));
    let aug: Vec<_> = std::fs::read_dir(&cache)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("aug-"))
        .collect();
    assert_eq!(aug.len(), 1, "one augmentation cache");
    assert!(aug[0].path().join("view-01.safetensors").is_file());
    let c = json(&r3.join("config.json"));
    assert_eq!(c["config"]["aug_views"], 2);
    assert_eq!(c["config"]["label_smoothing"], 0.1);
    assert_eq!(c["config"]["hard_negative_k"], 3);
    assert_eq!(json(&r1.join("config.json"))["config"]["dropout"], 0.1);
    // Dropout 0 (the preset's) is left out of the config, so older runs resume.
    assert!(c["config"].get("dropout").is_none());
    let why = fails_owned(&on(
        &rerank,
        &dir.path().join("r4"),
        &["--global", s(&g1), "--hard-negatives", "0"],
    ));
    assert!(why.contains("--hard-negatives"), "{why}");
    assert!(
        !dir.path().join("r4").exists(),
        "a refused run leaves no folder"
    );
    assert!(json(&r3.join("metrics.json"))["R@1"].as_f64().is_some());
    let why = fails_owned(&on(
        &rerank,
        &dir.path().join("r5"),
        &["--global", s(&g1), "--dropout", "1"],
    ));
    assert!(why.contains("dropout must be in [0, 1)"), "{why}");
    assert!(
        !dir.path().join("r5").exists(),
        "a refused run leaves no folder"
    );

    // Table 1: every row, both settings, one seed; then a re-run reads the
    // rows back.
    let t1 = dir.path().join("t1");
    let v = on(
        &["experiment", "table1"],
        &t1,
        &["--seeds", "1", "--rrt-epochs", "5"],
    );
    let out = ok_owned(&v);
    assert!(out.contains("table1.md"), "{out}");
    let summary = json(&t1.join("summary.json"));
    let rows = summary["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 20);
    for r in rows {
        for k in [
            "method",
            "setting",
            "seed",
            "R@1",
            "R@10",
            "R@50",
            "mAP",
            "epipolar_agreement",
            "chance_agreement",
            "wall_s",
        ] {
            assert!(r.get(k).is_some(), "{k} missing in {r}");
        }
        let rrt = r["method"].as_str().unwrap().starts_with("rrt");
        assert_eq!(r["epipolar_agreement"].is_null(), !rrt, "{r}");
        // The epipolar rows chose λ on validation among the preset's three.
        if ["rrt-epi", "rrt-maxepi", "rrt-fused-epi"].contains(&r["method"].as_str().unwrap()) {
            let tried = r["lambda_val"].as_array().unwrap();
            assert_eq!(tried.len(), 3, "{r}");
            let score = |t: &Value| t["val_score"].as_f64().unwrap_or(f64::NEG_INFINITY);
            let chosen = tried.iter().find(|t| t["lambda"] == r["lambda"]).unwrap();
            assert!(tried.iter().all(|t| score(t) <= score(chosen)), "{r}");
        }
        let path = t1
            .join(r["setting"].as_str().unwrap())
            .join("seed-0")
            .join(r["method"].as_str().unwrap())
            .join("metrics.json");
        assert_eq!(&json(&path), r);
    }
    // rrt-fused-epi reuses rrt-epi's runs and rrt-epe rrt-epe-oracle's:
    // their folders train nothing.
    for row in ["rrt-fused-epi", "rrt-epe"] {
        let mut own: Vec<_> = std::fs::read_dir(t1.join("full/seed-0").join(row))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        own.sort();
        assert_eq!(own, ["metrics.json", "ranks.json"], "{row}");
    }
    // rrt-epe estimated F for every query–candidate pair it reranked.
    for r in rows.iter().filter(|r| r["method"] == "rrt-epe") {
        let est = &r["estimated_f"];
        assert!(est["pairs"].as_u64().unwrap() > 0, "{r}");
        assert!(est["reliable"].as_u64().unwrap() <= est["pairs"].as_u64().unwrap());
    }
    let table = std::fs::read_to_string(t1.join("table1.md")).unwrap();
    for label in [
        "Epipolar Loss",
        "Max-Epipolar",
        "EPE (oracle",
        "EPE (F estimated",
        "finetune",
        "fused with global",
        "full: R@1",
        "masked: R@1",
    ] {
        assert!(table.contains(label), "{label} missing:\n{table}");
    }
    let again = ok_owned(&v);
    assert!(
        !again.contains("epoch"),
        "a finished table re-trained:\n{again}"
    );
    assert_eq!(json(&t1.join("summary.json"))["rows"], summary["rows"]);

    // --first-seed runs a later seed's groups on their own (here the two
    // cheap global rows), beside seed 0's, which it leaves as they are.
    let seed0 = std::fs::read(t1.join("full/seed-0/global-trained/metrics.json")).unwrap();
    let later = ok_owned(&on(
        &["experiment", "table1"],
        &t1,
        &[
            "--seeds",
            "1",
            "--first-seed",
            "1",
            "--rrt-epochs",
            "5",
            "--settings",
            "full",
            "--methods",
            "global-pretrained,global-trained",
        ],
    ));
    assert!(later.contains("seed 1"), "{later}");
    let s1 = json(&t1.join("summary.json"));
    assert_eq!(s1["seed_list"], Value::from(vec![1u64]), "{s1}");
    let rows1 = s1["rows"].as_array().unwrap();
    assert_eq!(rows1.len(), 2, "{s1}");
    for r in rows1 {
        assert_eq!(r["seed"], 1, "{r}");
        let m = r["method"].as_str().unwrap();
        assert_eq!(
            &json(&t1.join("full/seed-1").join(m).join("metrics.json")),
            r
        );
    }
    let t = std::fs::read_to_string(t1.join("table1.md")).unwrap();
    assert!(t.contains("One seed (seed 1; no spread)"), "{t}");
    assert_eq!(
        std::fs::read(t1.join("full/seed-0/global-trained/metrics.json")).unwrap(),
        seed0
    );

    // --val-gallery val-only selects on another validation: refused where
    // the rows were selected on the default gallery, recorded in a folder
    // of its own (and absent from the default's configs, so folders made
    // before the option still resume).
    let args = |out: &Path| {
        on(
            &["experiment", "table1"],
            out,
            &[
                "--seeds",
                "1",
                "--rrt-epochs",
                "5",
                "--settings",
                "full",
                "--methods",
                "global-trained",
                "--val-gallery",
                "val-only",
            ],
        )
    };
    let why = fails_owned(&args(&t1));
    assert!(
        why.contains("another preset") && why.contains("val"),
        "{why}"
    );
    let t2 = dir.path().join("t1-val-only");
    ok_owned(&args(&t2));
    assert_eq!(json(&t2.join("preset.json"))["val"]["gallery"], "val-only");
    let run_val = |t: &Path| {
        json(&t.join("full/seed-0/global-trained/run/config.json"))["data"]["val"].clone()
    };
    assert_eq!(run_val(&t2)["gallery"], "val-only");
    assert!(run_val(&t1).get("gallery").is_none(), "{}", run_val(&t1));
    assert!(json(&t1.join("preset.json"))["val"]
        .get("gallery")
        .is_none());
    assert_eq!(run_val(&t1)["images"], run_val(&t2)["images"]);

    // --val-unit family carves another validation: refused here too, and
    // recorded in its own folder (the tiny generation has no near-duplicate
    // pairs, so every family is one instance, but its synth.json is read).
    let fam = |out: &Path| {
        on(
            &["experiment", "table1"],
            out,
            &[
                "--seeds",
                "1",
                "--settings",
                "full",
                "--methods",
                "global-pretrained",
                "--val-unit",
                "family",
            ],
        )
    };
    let why = fails_owned(&fam(&t1));
    assert!(why.contains("another preset"), "{why}");
    let t3 = dir.path().join("t1-family");
    ok_owned(&fam(&t3));
    assert_eq!(json(&t3.join("preset.json"))["val"]["unit"], "family");
    assert!(json(&t1.join("preset.json"))["val"].get("unit").is_none());
}

#[test]
fn demo_runs_and_reruns_from_what_is_done() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let args = [
        "demo",
        "--out",
        s(&out),
        "--instances-per-category",
        "2",
        "--rrt-epochs",
        "1",
    ];
    let text = ok(&args);
    assert!(
        text.contains("summary.json") && text.contains("RRT w/ Epipolar Loss"),
        "{text}"
    );
    // It ends with the report of its reranker (the live RRT here: the
    // shipped one is for another test split).
    assert!(text.contains("report.html"), "{text}");
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(
        html.contains("rrt-frozen/run/model.safetensors")
            && html.contains("predicted cross-attention")
    );
    // The run's own report: every live row's test ranks are kept, so it
    // has their PR curves and R@1 by Overlap Score, and the learning curves.
    let rep = ok(&["report", "--run", s(&out)]);
    assert!(rep.contains("4 evaluated rows with stored ranks"), "{rep}");
    let run_html = std::fs::read_to_string(out.join("report-run.html")).unwrap();
    for part in [
        "Precision–recall",
        "R@1 by Overlap Score",
        "Learning curves",
        "<table>",
    ] {
        assert!(run_html.contains(part), "{part} missing");
    }
    assert!(run_html.matches("data:image/png;base64,").count() >= 5);
    let ranks = json(&out.join("rows/seed-0/rrt-frozen/ranks.json"));
    let summary = json(&out.join("summary.json"));
    assert_eq!(
        ranks["positive_ranks"].as_array().unwrap().len() as u64,
        summary["rows"][2]["n_queries"].as_u64().unwrap()
    );
    assert!(fails(&["report", "--run", s(&out)]).contains("--force"));
    let methods = row_methods(&summary);
    assert_eq!(
        methods,
        [
            "global-pretrained",
            "global-trained",
            "rrt-frozen",
            "rrt-epi"
        ]
    );
    // The shipped reranker was trained on the default benchmark's
    // instances: on another test split it is not evaluated, and says why
    // (or, in a tree without one, that it is not there).
    let why = if epirank_train::experiment::default_shipped().is_file() {
        "not this test split"
    } else {
        "not found"
    };
    assert!(
        text.contains("shipped reranker skipped") && text.contains(why),
        "{text}"
    );
    for r in summary["rows"].as_array().unwrap() {
        let r1 = r["R@1"].as_f64().unwrap();
        assert!((0.0..=100.0).contains(&r1), "{r}");
    }
    // A re-run trains nothing and reports the same rows.
    let again = ok(&args);
    assert!(!again.contains("epoch 1/"), "{again}");
    let rows = |v: &Value| {
        v["rows"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| (r["method"].clone(), r["R@1"].clone(), r["mAP"].clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(rows(&json(&out.join("summary.json"))), rows(&summary));

    // A reranker trained on this data, exported and shipped to the demo:
    // evaluated on the same test split as three more rows.
    let run = dir.path().join("r");
    let data = out.join("retrieve");
    let global = out.join("rows/seed-0/global-trained/run");
    ok(&[
        "train",
        "rerank",
        "--data",
        s(&data),
        "--global",
        s(&global),
        "--out",
        s(&run),
        "--epochs",
        "1",
        "--cache-dir",
        s(&out.join("cache")),
    ]);
    let ship = dir.path().join("ship.safetensors");
    let text = ok(&[
        "model",
        "export-reranker",
        "--run",
        s(&run),
        "--out",
        s(&ship),
        "--made-by",
        "epirank train rerank …",
    ]);
    assert!(text.contains("fusion w"), "{text}");
    let side = json(&dir.path().join("ship.safetensors.json"));
    assert_eq!(side["provenance"]["commands"][0], "epirank train rerank …");
    assert!(side["provenance"]["validation"]["val_fused_R@1"].is_number());
    // No backbone in it.
    let names = epirank_model::weights::read_tensors(&ship).unwrap();
    assert!(names.keys().all(|k| !k.starts_with("backbone.")));
    assert!(names.keys().any(|k| k.starts_with("matcher.")));
    let mut with = args.to_vec();
    with.extend(["--shipped", s(&ship)]);
    ok(&with);
    let summary = json(&out.join("summary.json"));
    let methods = row_methods(&summary);
    assert_eq!(
        methods[4..],
        ["global-shipped", "rrt-shipped", "rrt-fused-shipped"]
    );
    // Its global row is the trained global head's (the shipped run kept
    // that head frozen) and the table labels the rows.
    assert_eq!(summary["rows"][4]["R@1"], summary["rows"][1]["R@1"]);
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(table.contains("Shipped RRT fused with global"), "{table}");
    // A reranker trained on another backbone than the installed one is
    // refused, naming both fingerprints.
    let mut side = side;
    side["backbone"] = serde_json::json!("0000000000000000");
    std::fs::write(
        dir.path().join("ship.safetensors.json"),
        serde_json::to_string(&side).unwrap(),
    )
    .unwrap();
    let err = fails(&with);
    assert!(err.contains("fingerprint 0000000000000000"), "{err}");
    // A shipped reranker named explicitly but made for another test split
    // is an error, not a skip.
    let other = dir.path().join("other");
    let mut bad = vec![
        "demo",
        "--out",
        s(&other),
        "--instances-per-category",
        "3",
        "--rrt-epochs",
        "1",
    ];
    bad.extend(["--shipped", s(&ship)]);
    let err = fails(&bad);
    assert!(err.contains("not this test split"), "{err}");
}

/// The appendix's high-resolution variant: `train global --image-size 448`
/// caches 14×14 token maps, and `train rerank` on that head follows it —
/// 14×14 tokens, 196×196 epipolar guides for L_EPI and the agreement.
#[test]
fn a_448_px_global_head_gives_a_14_by_14_rrt_with_the_epipolar_loss() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let (data, _) = tiny_retrieve(dir.path(), 2, 4, 10, 64);
    let cache = dir.path().join("cache");
    let g = dir.path().join("g448");
    let (d, c) = (s(&data), s(&cache));
    ok(&[
        "train",
        "global",
        "--data",
        d,
        "--out",
        s(&g),
        "--cache-dir",
        c,
        "--epochs",
        "2",
        "--image-size",
        "448",
    ]);
    let caches: Vec<String> = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with("-448px.safetensors"))
        .collect();
    assert_eq!(caches.len(), 2, "train and test caches at 448 px");
    let meta = json(&cache.join(format!("{}.json", caches[0])));
    assert_eq!(
        (meta["image_size"].as_u64(), meta["grid"].as_u64()),
        (Some(448), Some(14))
    );
    assert_eq!(json(&g.join("config.json"))["data"]["image_size"], 448);
    let r = dir.path().join("r448");
    ok(&[
        "train",
        "rerank",
        "--data",
        d,
        "--out",
        s(&r),
        "--cache-dir",
        c,
        "--global",
        s(&g),
        "--epochs",
        "1",
        "--k",
        "5",
        "--epi",
        "epi",
        "--precision",
        "fp32",
    ]);
    let m = json(&r.join("metrics.json"));
    assert_eq!(m["method"], "rrt-epi");
    let (agree, chance) = (
        m["epipolar_agreement"].as_f64().unwrap(),
        m["chance_agreement"].as_f64().unwrap(),
    );
    assert!(agree > 0.0 && chance > 0.0 && chance < 100.0, "{m}");
    let model = json(&r.join("model.safetensors.json"));
    assert_eq!(model["config"]["image_size"], 448, "{model}");
    // The preset's λ (2e-4, for 7×7 tokens) keeps its per-cell weight on
    // the 16× as many cells of 14×14.
    let lambda = json(&r.join("config.json"))["config"]["lambda"]
        .as_f64()
        .unwrap();
    assert!((lambda - 2e-4 / 16.0).abs() < 1e-12, "λ {lambda}");
    // Sizes the backbone's stride does not divide are refused, naming the rule.
    let err = fails(&[
        "train",
        "global",
        "--data",
        s(&data),
        "--out",
        s(&g),
        "--image-size",
        "300",
    ]);
    assert!(err.contains("multiple of 32"), "{err}");
}

/// Lever d: `train global --finetune-backbone --init G` trains the backbone
/// with the head from the trained head G; an RRT on that global model
/// caches its frozen maps through the finetuned backbone (named by its
/// fingerprint) and records which backbone in its config.
#[test]
fn a_finetuned_backbone_gives_the_rrt_its_own_frozen_caches() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let (data, _) = tiny_retrieve(dir.path(), 2, 4, 10, 64);
    let cache = dir.path().join("cache");
    let (d, c) = (s(&data), s(&cache));
    let (g, ft, r) = (
        dir.path().join("g"),
        dir.path().join("ft"),
        dir.path().join("r"),
    );
    ok(&[
        "train",
        "global",
        "--data",
        d,
        "--out",
        s(&g),
        "--cache-dir",
        c,
        "--epochs",
        "2",
    ]);
    let plain_caches = std::fs::read_dir(&cache).unwrap().count();
    // Without --init the backbone stage is refused, naming what it needs.
    let err = fails(&[
        "train",
        "global",
        "--data",
        d,
        "--out",
        s(&ft),
        "--cache-dir",
        c,
        "--finetune-backbone",
    ]);
    assert!(err.contains("--init"), "{err}");
    let err = fails(&[
        "train",
        "global",
        "--data",
        d,
        "--out",
        s(&ft),
        "--cache-dir",
        c,
        "--init",
        s(&g),
    ]);
    assert!(err.contains("--finetune-backbone"), "{err}");
    let ft_args = [
        "train",
        "global",
        "--data",
        d,
        "--out",
        s(&ft),
        "--cache-dir",
        c,
        "--finetune-backbone",
        "--init",
        s(&g),
        "--epochs",
        "2",
    ];
    let out = ok(&ft_args);
    assert!(out.contains("global-backbone"), "{out}");
    let m = json(&ft.join("metrics.json"));
    assert_eq!(m["method"], "global-backbone");
    let fp = m["backbone"].as_str().unwrap().to_string();
    let log = run_log(&ft);
    assert_eq!(log.len(), 2);
    assert!(
        log[1]["contrastive"].as_f64().unwrap() > 0.0 && log[1]["val_R@1"].is_number(),
        "{log:?}"
    );
    let cfg = json(&ft.join("config.json"));
    assert_eq!(cfg["config"]["finetune_backbone"], true, "{cfg}");
    // The head-only run's config has no such key (old run folders resume).
    assert!(json(&g.join("config.json"))["config"]
        .get("finetune_backbone")
        .is_none());
    // Re-running reports the finished run.
    assert!(ok(&ft_args).contains("global-backbone"));

    ok(&[
        "train",
        "rerank",
        "--data",
        d,
        "--out",
        s(&r),
        "--cache-dir",
        c,
        "--global",
        s(&ft),
        "--epochs",
        "1",
        "--k",
        "5",
        "--precision",
        "fp32",
    ]);
    let through: Vec<String> = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(&format!("-bb{fp}.safetensors")))
        .collect();
    assert_eq!(
        through.len(),
        2,
        "train and test caches through the finetuned backbone"
    );
    let meta = json(&cache.join(format!("{}.json", through[0])));
    assert_eq!(meta["model_hash"], format!("backbone-{fp}"), "{meta}");
    assert_eq!(
        json(&r.join("config.json"))["data"]["backbone"],
        fp.as_str()
    );
    let rm = json(&r.join("metrics.json"));
    assert_eq!(rm["method"], "rrt-frozen");
    // The RRT's global ranking is the finetuned model's.
    assert_eq!(rm["global"]["R@1"], m["R@1"], "{rm} vs {m}");
    // The ImageNet caches are untouched; the RRT on the head-only model
    // would still use them.
    let after = std::fs::read_dir(&cache).unwrap().count();
    assert!(after > plain_caches);
}

/// `experiment table1 --train-backbone true`: the `global-trained` row
/// finetunes the backbone after the head, and the RRT rows train and
/// rerank on that backbone's frozen maps (and start from it).
#[test]
fn table1_with_a_trained_backbone_runs_the_rrt_on_it() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let (data, _) = tiny_retrieve(dir.path(), 2, 4, 10, 64);
    let cache = dir.path().join("cache");
    let out = dir.path().join("t1");
    ok(&[
        "experiment",
        "table1",
        "--data",
        s(&data),
        "--out",
        s(&out),
        "--cache-dir",
        s(&cache),
        "--seeds",
        "1",
        "--settings",
        "full",
        "--methods",
        "global-trained,rrt-frozen",
        "--rrt-epochs",
        "1",
        "--train-backbone",
        "true",
        "--precision",
        "fp32",
    ]);
    let group = out.join("full/seed-0");
    let g = json(&group.join("global-trained/metrics.json"));
    let fp = g["backbone"]
        .as_str()
        .expect("the row names its backbone")
        .to_string();
    assert!(group
        .join("global-trained/backbone-run/model.safetensors")
        .is_file());
    let rcfg = json(&group.join("rrt-frozen/run/config.json"));
    assert_eq!(rcfg["data"]["backbone"], fp.as_str(), "{rcfg}");
    assert!(
        rcfg["init"].as_str().unwrap().contains("backbone-run"),
        "the RRT starts from the finetuned model: {rcfg}"
    );
    let r = json(&group.join("rrt-frozen/metrics.json"));
    assert_eq!(r["global"]["R@1"], g["R@1"], "{r} vs {g}");
    assert_eq!(json(&out.join("preset.json"))["train_backbone"], true);
    // A row's time is within the invocation that made it (the row once
    // counted its backbone's training twice).
    let invocation = json(&out.join("summary.json"))["invocation_s"]
        .as_f64()
        .unwrap();
    let wall = g["wall_s"].as_f64().unwrap();
    assert!(
        wall <= invocation,
        "row {wall} s > invocation {invocation} s"
    );
}
