//! `epirank index` and `epirank search` end to end: a search of an index's
//! own images reproduces `eval` and `train rerank` exactly (global and
//! reranked), an image folder is indexed with its non-images and broken
//! images skipped and counted, appending adds only new images, and an
//! index, reranker or query that does not fit is refused, saying why.

mod common;

use std::path::{Path, PathBuf};

use common::{fails, json, ok, s, tiny_retrieve};
use serde_json::Value;

/// Both tests run libtorch on both cores; one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn lines(p: &Path) -> Vec<Value> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `eval --ranking` of a results file: (R@1, mAP).
fn eval_ranking(manifest: &Path, results: &Path, out: &Path) -> (f64, f64) {
    ok(&[
        "eval",
        "--manifest",
        s(manifest),
        "--ranking",
        s(results),
        "--out",
        s(out),
    ]);
    let m = json(&out.join("metrics.json"));
    (m["R@1"].as_f64().unwrap(), m["mAP"].as_f64().unwrap())
}

#[test]
fn search_of_an_index_reproduces_eval_and_rerank() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (data, _) = tiny_retrieve(d, 2, 4, 10, 64);
    let cache = d.join("cache");
    let (g, r) = (d.join("g"), d.join("r"));
    let common = |out: &Path| {
        vec![
            "--data".to_string(),
            s(&data).into(),
            "--out".into(),
            s(out).into(),
            "--cache-dir".into(),
            s(&cache).into(),
        ]
    };
    let call = |v: Vec<String>| ok(&v.iter().map(String::as_str).collect::<Vec<_>>());
    let mut v = vec!["train".to_string(), "global".into()];
    v.extend(common(&g));
    v.extend(["--epochs".into(), "2".into()]);
    call(v);
    let mut v = vec!["train".to_string(), "rerank".into()];
    v.extend(common(&r));
    v.extend(["--global", s(&g), "--epochs", "1", "--k", "5"].map(String::from));
    call(v);
    let model = r.join("model.safetensors");
    let test = data.join("test.jsonl");
    let n = std::fs::read_to_string(&test).unwrap().lines().count();

    let ix = d.join("ix");
    let out = ok(&[
        "index",
        "--manifest",
        s(&test),
        "--model",
        s(&model),
        "--out",
        s(&ix),
        "--chunk",
        "7",
    ]);
    assert!(out.contains(&format!("indexed {n} new images")), "{out}");
    let info = json(&ix.join("index.json"));
    assert_eq!(info["local"], true);
    assert_eq!(info["segments"].as_array().unwrap().len(), n.div_ceil(7));
    // Again: nothing new.
    let out = ok(&[
        "index",
        "--manifest",
        s(&test),
        "--model",
        s(&model),
        "--out",
        s(&ix),
    ]);
    assert!(
        out.contains("0 new images") && out.contains(&format!("({n} already there)")),
        "{out}"
    );

    // `bench extract`: the fused backbone and the plain eval forward give
    // the same descriptors (issue #13's 1e-4).
    let b: Value = serde_json::from_str(&ok(&[
        "bench",
        "extract",
        "--manifest",
        s(&test),
        "--limit",
        "6",
        "--batch",
        "4",
        "--repeats",
        "1",
        "--json",
    ]))
    .unwrap();
    assert_eq!(b["images"], 6);
    assert!(b["max_diff"].as_f64().unwrap() < 1e-4, "{b}");
    assert!(b["fused_per_s"].as_f64().unwrap() > 0.0, "{b}");

    // The global ranking of every query over the whole index is eval's of
    // the same model, and train rerank's.
    let metrics = json(&r.join("metrics.json"));
    let all = (n - 1).to_string();
    let res = d.join("global.jsonl");
    ok(&[
        "search",
        "--index",
        s(&ix),
        "--queries",
        s(&test),
        "--k",
        &all,
        "--out",
        s(&res),
    ]);
    let results = lines(&res);
    assert_eq!(results.len(), n);
    for q in &results {
        let ranked = q["ranked"].as_array().unwrap();
        assert_eq!(ranked.len(), n - 1);
        assert!(ranked.iter().all(|h| h["path"] != q["query"]), "{q}");
        assert!(ranked.iter().all(|h| h["rerank"].is_null()));
        let g: Vec<f64> = ranked
            .iter()
            .map(|h| h["global"].as_f64().unwrap())
            .collect();
        assert!(g.windows(2).all(|w| w[0] >= w[1]));
    }
    let (r1, map) = eval_ranking(&test, &res, &d.join("e-global"));
    assert_eq!(r1, metrics["global"]["R@1"].as_f64().unwrap());
    assert_eq!(map, metrics["global"]["mAP"].as_f64().unwrap());
    // Reranking the top 5 by the RRT's logit: train rerank's test metrics.
    let res = d.join("rerank.jsonl");
    let args = [
        "search",
        "--index",
        s(&ix),
        "--queries",
        s(&test),
        "--k",
        &all,
        "--rerank-k",
        "5",
        "--rerank",
        s(&model),
        "--score",
        "logit",
        "--out",
        s(&res),
    ];
    ok(&args);
    let (r1, map) = eval_ranking(&test, &res, &d.join("e-rerank"));
    assert_eq!(r1, metrics["R@1"].as_f64().unwrap());
    assert_eq!(map, metrics["mAP"].as_f64().unwrap());
    let first = &lines(&res)[0]["ranked"];
    assert!(
        first[4]["rerank"].is_number() && first[5]["rerank"].is_null(),
        "{first}"
    );
    // Under --score logit the raw logit is the score; under --score fused
    // it is the same logit, and the score is cos / 0.05 + w · logit.
    let by_path = |q: &Value| -> std::collections::BTreeMap<String, Value> {
        q["ranked"]
            .as_array()
            .unwrap()
            .iter()
            .map(|h| (h["path"].to_string(), h.clone()))
            .collect()
    };
    for q in lines(&res) {
        for h in q["ranked"].as_array().unwrap() {
            assert_eq!(h["logit"], h["rerank"], "{h}");
        }
    }
    let fused = d.join("fused.jsonl");
    let mut af: Vec<&str> = args.to_vec();
    let at = af.len() - 1;
    af[at] = s(&fused);
    af[at - 2] = "fused";
    af.extend(["--fusion-w", "0.5", "--precision", "fp32"]);
    ok(&af);
    for (a, b) in lines(&res).iter().zip(lines(&fused)) {
        assert_eq!(a["query"], b["query"]);
        let (pa, pb) = (by_path(a), by_path(&b));
        assert_eq!(pa.keys().collect::<Vec<_>>(), pb.keys().collect::<Vec<_>>());
        let mut reranked = 0;
        for (k, hb) in &pb {
            assert_eq!(hb["logit"], pa[k]["logit"], "{k}");
            assert_eq!(hb["global"], pa[k]["global"], "{k}");
            if let Some(l) = hb["logit"].as_f64() {
                reranked += 1;
                let want = hb["global"].as_f64().unwrap() / 0.05 + 0.5 * l;
                let got = hb["rerank"].as_f64().unwrap();
                assert!(
                    (got - want).abs() < 1e-4 * want.abs().max(1.0),
                    "{k}: {got} vs {want}"
                );
            } else {
                assert!(hb["rerank"].is_null(), "{hb}");
            }
        }
        assert_eq!(reranked, 5, "{b}");
    }
    // The same in bf16: the same five candidates reranked, each logit
    // within bf16's rounding of fp32's; an unknown precision is refused.
    let res16 = d.join("rerank-bf16.jsonl");
    let mut a16: Vec<&str> = args.to_vec();
    let at = a16.len() - 1;
    a16[at] = s(&res16);
    a16.extend(["--precision", "bf16"]);
    let out16 = ok(&a16);
    assert!(out16.contains("bf16"), "{out16}");
    for (a, b) in lines(&res).iter().zip(lines(&res16)) {
        let top = |q: &Value| -> std::collections::BTreeMap<String, f64> {
            q["ranked"].as_array().unwrap()[..5]
                .iter()
                .map(|h| (h["path"].to_string(), h["rerank"].as_f64().unwrap()))
                .collect()
        };
        let (ta, tb) = (top(a), top(&b));
        assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
        for (k, v) in &ta {
            assert!(
                (v - tb[k]).abs() < 0.1 * v.abs().max(1.0),
                "{k}: {v} vs {}",
                tb[k]
            );
        }
    }
    a16[at + 2] = "fp16";
    let err = fails(&a16);
    assert!(err.contains("use fp32 or bf16"), "{err}");
    // `experiment zero-shot` runs these same steps: its global and RRT
    // rows are the numbers above (here the "other" test split is the
    // model's own, so they are also train rerank's); a reranker without a
    // validated fusion weight is refused before anything is indexed.
    let zs = d.join("zs");
    let zargs = [
        "experiment",
        "zero-shot",
        "--model",
        s(&model),
        "--test",
        s(&test),
        "--out",
        s(&zs),
        "--rerank-k",
        "5",
        "--k",
        &all,
    ];
    let err = fails(&zargs);
    assert!(
        err.contains("--fusion-w") && !zs.join("index").exists(),
        "{err}"
    );
    let mut zw = zargs.to_vec();
    zw.extend(["--fusion-w", "0.5"]);
    let out = ok(&zw);
    assert!(out.contains("zero-shot.md"), "{out}");
    let z = json(&zs.join("zero-shot.json"));
    let rows = z["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    assert_eq!(rows[0]["R@1"], metrics["global"]["R@1"]);
    assert_eq!(rows[0]["mAP"], metrics["global"]["mAP"]);
    assert_eq!(rows[1]["R@1"], metrics["R@1"]);
    assert_eq!(rows[1]["mAP"], metrics["mAP"]);
    assert!(rows[2]["R@1"].is_number() && z["fusion_w"] == 0.5, "{z}");
    // Again: every ranking's metrics are kept, nothing recomputed.
    let t = std::fs::metadata(zs.join("fused.jsonl"))
        .unwrap()
        .modified()
        .unwrap();
    ok(&zw);
    assert_eq!(
        std::fs::metadata(zs.join("fused.jsonl"))
            .unwrap()
            .modified()
            .unwrap(),
        t
    );
    // An existing results file is kept unless --force.
    assert!(fails(&args).contains("--force"));
    check_report(d, &ix, &test, &model);

    // Each of the run's models records the score it was validated on, and
    // a search without --score ranks by it: the logit for model.safetensors
    // (the pure selection), the fused score at the weight its own epoch's
    // validation chose for model-fused.safetensors.
    let ranks_by = |p: &Path| {
        json(&PathBuf::from(format!("{}.json", p.display())))["extra"]["ranks_by"].clone()
    };
    assert_eq!(ranks_by(&model), serde_json::json!({"score": "logit"}));
    let mf = r.join("model-fused.safetensors");
    let w = ranks_by(&mf)["w"].as_f64().unwrap();
    let epoch = json(&r.join("state.json"))["alt_best"]["fused"]["epoch"].clone();
    let rec = lines(&r.join("log.jsonl"))
        .into_iter()
        .find(|l| l["epoch"] == epoch)
        .unwrap();
    assert_eq!(rec["val_fused_w"].as_f64(), Some(w), "{rec}");
    let ixf = d.join("ix-fused");
    ok(&[
        "index",
        "--manifest",
        s(&test),
        "--model",
        s(&mf),
        "--out",
        s(&ixf),
    ]);
    let search_fused = |out: &Path, extra: &[&str]| {
        let mut v = vec![
            "search",
            "--index",
            s(&ixf),
            "--queries",
            s(&test),
            "--k",
            &all,
            "--rerank-k",
            "5",
            "--rerank",
            s(&mf),
            "--out",
            s(out),
        ];
        v.extend(extra);
        ok(&v)
    };
    let (dflt, given) = (d.join("f-default.jsonl"), d.join("f-given.jsonl"));
    let o = search_fused(&dflt, &[]);
    assert!(o.contains(&format!("validated on: fused, w {w}")), "{o}");
    let ws = w.to_string();
    search_fused(&given, &["--score", "fused", "--fusion-w", &ws]);
    assert_eq!(lines(&dflt), lines(&given));
    // --score logit still overrides it; zero-shot takes its weight.
    let o = search_fused(&d.join("f-logit.jsonl"), &["--score", "logit"]);
    assert!(!o.contains("validated on"), "{o}");
    let zf = d.join("zs-fused");
    ok(&[
        "experiment",
        "zero-shot",
        "--model",
        s(&mf),
        "--test",
        s(&test),
        "--out",
        s(&zf),
        "--rerank-k",
        "5",
        "--k",
        &all,
    ]);
    assert_eq!(
        json(&zf.join("zero-shot.json"))["fusion_w"].as_f64(),
        Some(w)
    );

    // A reranker other than the index's model is refused, naming both.
    let other = g.join("model.safetensors");
    let err = fails(&[
        "search",
        "--index",
        s(&ix),
        "--queries",
        s(&test),
        "--rerank",
        s(&other),
        "--out",
        s(&d.join("x.jsonl")),
    ]);
    assert!(
        err.contains("another model") && err.contains("r/model.safetensors"),
        "{err}"
    );
    // So is adding images embedded by another model.
    let err = fails(&[
        "index",
        "--manifest",
        s(&test),
        "--model",
        s(&other),
        "--out",
        s(&ix),
    ]);
    assert!(err.contains("was made with the model"), "{err}");
    // A query image from outside the index is embedded with the index's
    // model; one inside never ranks itself.
    let m = epirank_data::manifest::Manifest::read(&test, None).unwrap();
    let q = m.image_path(3);
    let res = d.join("one.jsonl");
    ok(&[
        "search",
        "--index",
        s(&ix),
        "--query",
        s(&q),
        "--k",
        "3",
        "--out",
        s(&res),
    ]);
    let one = &lines(&res)[0];
    assert_eq!(one["query"], s(&q));
    let ranked = one["ranked"].as_array().unwrap();
    assert_eq!(ranked.len(), 3);
    assert!(ranked
        .iter()
        .all(|h| h["path"] != m.records[3].path.as_str()));
    // It is the same list as the stored query's.
    let stored = results
        .iter()
        .find(|r| r["query"] == m.records[3].path.as_str())
        .unwrap();
    for (a, b) in ranked.iter().zip(stored["ranked"].as_array().unwrap()) {
        assert_eq!(a["path"], b["path"]);
    }
    let err = fails(&[
        "search",
        "--index",
        s(&ix),
        "--query",
        s(&d.join("nope.png")),
        "--out",
        s(&d.join("y.jsonl")),
    ]);
    assert!(err.contains("nope.png"), "{err}");
    assert!(!d.join("y.jsonl").exists());
}

/// The report of a reranked search is self-contained (every image a data
/// URI, no script, nothing to fetch), holds the attention figures, and
/// renders in a real browser to a picture that is not blank.
fn check_report(d: &Path, ix: &Path, test: &Path, model: &Path) {
    let report = d.join("report.html");
    let out = ok(&[
        "search",
        "--index",
        s(ix),
        "--queries",
        s(test),
        "--k",
        "10",
        "--rerank-k",
        "5",
        "--rerank",
        s(model),
        "--score",
        "logit",
        "--out",
        s(&d.join("rep.jsonl")),
        "--report",
        s(&report),
        "--report-queries",
        "3",
    ]);
    assert!(out.contains("report.html"), "{out}");
    let html = std::fs::read_to_string(&report).unwrap();
    for attr in ["src=", "href=", "url(", "@import"] {
        for (at, _) in html.match_indices(attr) {
            let rest = html[at + attr.len()..].trim_start_matches(['"', '\'']);
            assert!(
                rest.starts_with("data:"),
                "{attr} at {at}: {}",
                &rest[..40.min(rest.len())]
            );
        }
    }
    assert!(
        !html.contains("<script") && !html.contains("<link"),
        "no scripts, no links"
    );
    assert_eq!(html.matches("<h2>").count(), 3);
    for part in [
        "global ranking",
        "reranked",
        "predicted cross-attention",
        "ground-truth epipolar guides",
        "its true epipolar line",
        "non-matching pair",
        "class=\"match\"",
        "class=\"non\"",
    ] {
        assert!(html.contains(part), "{part} missing");
    }
    let shot = d.join("shot.png");
    let profile = d.join("chromium-profile");
    let st = std::process::Command::new("chromium")
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--window-size=1200,1600",
            &format!("--user-data-dir={}", s(&profile)),
            &format!("--screenshot={}", s(&shot)),
            &format!("file://{}", s(&report)),
        ])
        .output()
        .expect("chromium is missing: run scripts/setup.sh, which installs it");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let img = image::open(&shot).unwrap().to_rgb8();
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    let inked = img.pixels().filter(|p| p.0 != [250, 250, 250]).count();
    assert!(colours.len() > 200, "{} colours: blank?", colours.len());
    let pixels = (img.width() * img.height()) as usize;
    assert!(
        inked * 10 > pixels,
        "{inked} of {pixels} pixels off the background: blank?"
    );
}

/// A few of a synthetic benchmark's frames copied into `<dir>/<instance>/`.
fn image_folder(src: &Path, dir: &Path, per: usize) -> Vec<PathBuf> {
    let mut out = Vec::new();
    // The first category's first two sequences.
    let mut cats: Vec<_> = std::fs::read_dir(src)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    cats.sort();
    let mut seqs: Vec<_> = std::fs::read_dir(&cats[0])
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("images").is_dir())
        .collect();
    seqs.sort();
    for (k, seq) in seqs.iter().take(2).enumerate() {
        let inst = format!("obj{k}");
        let frames = seq.join("images");
        let mut f: Vec<_> = std::fs::read_dir(&frames)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        f.sort();
        let to = dir.join(&inst);
        std::fs::create_dir_all(&to).unwrap();
        for p in f.into_iter().take(per) {
            let t = to.join(p.file_name().unwrap());
            std::fs::copy(&p, &t).unwrap();
            out.push(t);
        }
    }
    out
}

#[test]
fn index_a_folder_append_and_refusals() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let synth = d.join("synth");
    ok(&[
        "synth",
        "--out",
        s(&synth),
        "--categories",
        "1",
        "--instances-per-category",
        "2",
        "--frames",
        "4",
        "--size",
        "64",
    ]);
    let folder = d.join("photos");
    let imgs = image_folder(&synth, &folder, 3);
    std::fs::write(folder.join("notes.txt"), "not an image").unwrap();
    std::fs::write(folder.join("obj0/broken.png"), b"\x89PNG garbage").unwrap();
    let ix = d.join("ix");
    let index = |extra: &[&str]| {
        let mut v = vec![
            "index",
            "--images",
            s(&folder),
            "--model",
            "pretrained",
            "--out",
            s(&ix),
        ];
        v.extend(extra);
        ok(&v)
    };
    let out = index(&["--chunk", "2"]);
    assert!(out.contains("indexed 6 new images"), "{out}");
    assert!(out.contains("skipped 1 files that are not images"), "{out}");
    assert!(
        out.contains("skipped 1 unreadable images") && out.contains("broken.png"),
        "{out}"
    );
    let recs = std::fs::read_to_string(ix.join("seg-000000.jsonl")).unwrap();
    assert!(recs.contains("\"instance\":\"obj0\""), "{recs}");
    // Re-run: nothing new; a new image: just that one.
    let out = index(&[]);
    assert!(
        out.contains("indexed 0 new images") && out.contains("(6 already there)"),
        "{out}"
    );
    std::fs::copy(&imgs[0], folder.join("obj1/extra.png")).unwrap();
    let out = index(&[]);
    assert!(
        out.contains("indexed 1 new images") && out.contains("7 in the index"),
        "{out}"
    );

    // A query from the folder does not rank itself; its copy ranks first.
    let res = d.join("res.jsonl");
    ok(&[
        "search",
        "--index",
        s(&ix),
        "--query",
        s(&imgs[0]),
        "--k",
        "6",
        "--out",
        s(&res),
    ]);
    let ranked = lines(&res)[0]["ranked"].as_array().unwrap().clone();
    assert_eq!(ranked.len(), 6);
    assert_eq!(ranked[0]["path"], "obj1/extra.png");
    assert!((ranked[0]["global"].as_f64().unwrap() - 1.0).abs() < 1e-5);
    let own = format!("obj0/{}", imgs[0].file_name().unwrap().to_str().unwrap());
    assert!(
        ranked.iter().all(|h| h["path"] != own.as_str()),
        "{ranked:?}"
    );
    // Seven images in chunks of 2 (the broken one shares the first), then
    // the appended one: five segments.
    let segs = json(&ix.join("index.json"))["segments"].clone();
    assert_eq!(segs.as_array().unwrap().len(), 5, "{segs}");
    // A query of another size (and aspect) is resized like any image.
    let odd = d.join("odd.png");
    image::open(&imgs[0])
        .unwrap()
        .resize_exact(100, 70, image::imageops::FilterType::Triangle)
        .save(&odd)
        .unwrap();
    let res2 = d.join("odd.jsonl");
    ok(&[
        "search",
        "--index",
        s(&ix),
        "--query",
        s(&odd),
        "--k",
        "3",
        "--out",
        s(&res2),
    ]);
    assert_eq!(lines(&res2)[0]["ranked"].as_array().unwrap().len(), 3);
    // An index with nothing committed (what a kill before the first
    // segment leaves) is empty, and search says so.
    let empty_ix = d.join("empty-ix");
    std::fs::create_dir_all(&empty_ix).unwrap();
    let mut info = json(&ix.join("index.json"));
    info["segments"] = serde_json::json!([]);
    std::fs::write(empty_ix.join("index.json"), info.to_string()).unwrap();
    let err = fails(&[
        "search",
        "--index",
        s(&empty_ix),
        "--query",
        s(&odd),
        "--out",
        s(&d.join("e.jsonl")),
    ]);
    assert!(err.contains("is empty"), "{err}");
    // A folder that is not an index is refused as such.
    let err = fails(&[
        "search",
        "--index",
        s(&synth),
        "--query",
        s(&odd),
        "--out",
        s(&d.join("e.jsonl")),
    ]);
    assert!(err.contains("not an epirank index"), "{err}");
    // The pretrained backbone has no local head: no reranking.
    let err = fails(&[
        "search",
        "--index",
        s(&ix),
        "--query",
        s(&imgs[0]),
        "--rerank",
        "pretrained",
        "--out",
        s(&d.join("x.jsonl")),
    ]);
    assert!(err.contains("pretrained"), "{err}");
    // Another folder into this index: refused, naming both roots.
    let other = d.join("other");
    image_folder(&synth, &other, 1);
    let err = fails(&[
        "index",
        "--images",
        s(&other),
        "--model",
        "pretrained",
        "--out",
        s(&ix),
    ]);
    assert!(err.contains("make another index"), "{err}");
    // A folder without images: an error, and no index left behind.
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("a.txt"), "x").unwrap();
    let e_ix = d.join("e-ix");
    let err = fails(&[
        "index",
        "--images",
        s(&empty),
        "--model",
        "pretrained",
        "--out",
        s(&e_ix),
    ]);
    assert!(err.contains("no images"), "{err}");
    assert!(!e_ix.exists());
    // Only broken images: an error, and no index left behind.
    std::fs::write(empty.join("b.jpg"), b"not a jpeg").unwrap();
    let err = fails(&[
        "index",
        "--images",
        s(&empty),
        "--model",
        "pretrained",
        "--out",
        s(&e_ix),
    ]);
    assert!(
        err.contains("could be read") && err.contains("b.jpg"),
        "{err}"
    );
    assert!(!e_ix.exists());
    // A folder that is not an index is not written into.
    let err = fails(&[
        "index",
        "--images",
        s(&folder),
        "--model",
        "pretrained",
        "--out",
        s(&empty),
    ]);
    assert!(err.contains("not an epirank index"), "{err}");
}
