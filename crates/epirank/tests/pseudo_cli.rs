//! `epirank geometry estimate`, `geometry accuracy` and `dataset
//! pseudo-geometry` end to end on a tiny synthetic benchmark: the JSON
//! interface, the match picture, resuming from a partial file (a torn last
//! line dropped, finished instances reused), and refusals that name the
//! problem.

mod common;

use std::path::Path;

use common::{fails, ok, s, tiny_retrieve};

fn frame(root: &Path, n: u32) -> String {
    let seq = std::fs::read_dir(root.join("mug"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.join("images").is_dir())
        .min()
        .expect("a mug sequence");
    seq.join(format!("images/frame{n:06}.jpg"))
        .to_str()
        .unwrap()
        .to_string()
}

#[test]
fn estimate_prints_json_draws_matches_and_refuses_bad_files() {
    let dir = tempfile::tempdir().unwrap();
    let (_, _) = tiny_retrieve(dir.path(), 1, 2, 24, 224);
    let root = dir.path().join("synth");
    let (a, b) = (frame(&root, 1), frame(&root, 2));
    let png = dir.path().join("viz.png");
    let text = ok(&[
        "geometry",
        "estimate",
        "--image1",
        &a,
        "--image2",
        &b,
        "--contrast-threshold",
        "0.01",
        "--json",
        "--out",
        s(&png),
    ]);
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    let matches = v["matches"].as_u64().unwrap();
    let inliers = v["inliers"].as_u64().unwrap();
    assert!(inliers <= matches);
    let reliable = v["reliable"].as_bool().unwrap();
    assert_eq!(
        reliable,
        matches > 20 && inliers as f64 > 0.2 * matches as f64
    );
    if reliable {
        let f = v["f"].as_array().expect("F of a reliable pair");
        assert_eq!(f.len(), 3);
        let norm: f64 = f
            .iter()
            .flat_map(|r| r.as_array().unwrap())
            .map(|x| x.as_f64().unwrap().powi(2))
            .sum();
        assert!((norm - 1.0).abs() < 1e-9, "unit Frobenius norm: {norm}");
    }
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height()), (448, 224));

    // A flat image has nothing to match: unreliable, F null, exit 0.
    let flat = dir.path().join("flat.png");
    image::GrayImage::from_pixel(120, 90, image::Luma([128]))
        .save(&flat)
        .unwrap();
    let text = ok(&[
        "geometry",
        "estimate",
        "--image1",
        s(&flat),
        "--image2",
        &b,
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert!(v["f"].is_null() && v["reliable"] == false, "{v}");

    let err = fails(&[
        "geometry",
        "estimate",
        "--image1",
        "/no/such.jpg",
        "--image2",
        &b,
    ]);
    assert!(
        err.contains("/no/such.jpg") && err.contains("no such file"),
        "{err}"
    );
    let not_image = dir.path().join("notes.txt");
    std::fs::write(&not_image, "hello").unwrap();
    let err = fails(&[
        "geometry",
        "estimate",
        "--image1",
        &a,
        "--image2",
        s(&not_image),
    ]);
    assert!(err.contains("notes.txt"), "{err}");
    let err = fails(&[
        "geometry", "estimate", "--image1", &a, "--image2", &b, "--ratio", "2",
    ]);
    assert!(err.contains("ratio"), "{err}");
}

#[test]
fn pseudo_geometry_covers_every_ordered_pair_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let (ret, _) = tiny_retrieve(dir.path(), 2, 4, 24, 224);
    let train = ret.join("train.jsonl");
    let out = dir.path().join("pg.json");
    let text = ok(&pseudo_geometry(&train, &out, &[]));
    assert!(text.contains("reliable"), "{text}");
    assert!(
        !epirank_partial(&out).exists(),
        "the partial file is removed"
    );
    let pg: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(pg["format"], "epirank-pseudo-geometry/1");
    // Every ordered pair of views of each instance, once.
    let manifest = std::fs::read_to_string(&train).unwrap();
    let mut per: std::collections::BTreeMap<String, Vec<String>> = Default::default();
    for line in manifest.lines() {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        per.entry(r["instance"].as_str().unwrap().into())
            .or_default()
            .push(r["path"].as_str().unwrap().into());
    }
    let want: usize = per.values().map(|v| v.len() * (v.len() - 1)).sum();
    let pairs = pg["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), want);
    let mut seen = std::collections::BTreeSet::new();
    for p in pairs {
        let (a, b) = (p["image1"].as_str().unwrap(), p["image2"].as_str().unwrap());
        assert_ne!(a, b);
        assert!(per
            .values()
            .any(|v| v.iter().any(|x| x == a) && v.iter().any(|x| x == b)));
        assert!(seen.insert((a.to_string(), b.to_string())));
        if p["reliable"] == true {
            assert!(p["f"].is_array());
        }
    }
    assert_eq!(pg["summary"]["pairs"].as_u64().unwrap() as usize, want);
    // Re-running on a complete artefact is a no-op.
    let before = std::fs::read(&out).unwrap();
    ok(&pseudo_geometry(&train, &out, &[]));
    assert_eq!(std::fs::read(&out).unwrap(), before);

    // A partial file with one finished instance (marked so that reuse shows)
    // and a torn last line: the resumed run keeps the first, drops the second.
    let first = per.keys().next().unwrap().clone();
    let mut marked: Vec<serde_json::Value> = pairs
        .iter()
        .filter(|p| {
            per[&first]
                .iter()
                .any(|x| x == p["image1"].as_str().unwrap())
        })
        .cloned()
        .collect();
    marked[0]["matches"] = serde_json::json!(999);
    let images: Vec<serde_json::Value> = pg["images"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|i| per[&first].iter().any(|x| x == i["path"].as_str().unwrap()))
        .cloned()
        .collect();
    let header = serde_json::json!({
        "format": pg["format"], "manifest_hash": pg["manifest_hash"], "estimator": pg["estimator"],
    });
    let line =
        serde_json::json!({"instance": first, "images": images, "pairs": marked, "seconds": 0.0});
    let resumed = dir.path().join("resumed.json");
    std::fs::write(
        epirank_partial(&resumed),
        format!("{header}\n{line}\n{{\"instance\": \"torn"),
    )
    .unwrap();
    ok(&pseudo_geometry(&train, &resumed, &[]));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&resumed).unwrap()).unwrap();
    let rp = r["pairs"].as_array().unwrap();
    assert_eq!(rp.len(), want);
    let key = |p: &serde_json::Value| (p["image1"].to_string(), p["image2"].to_string());
    let fresh: std::collections::BTreeMap<_, _> = pairs.iter().map(|p| (key(p), p)).collect();
    for p in rp {
        if key(p) == key(&marked[0]) {
            assert_eq!(p["matches"], 999, "the finished instance was reused");
        } else {
            // Estimated afresh, identically (MAGSAC++ is seeded).
            assert_eq!(p, fresh[&key(p)]);
        }
    }

    // Refusals: a partial file made with other settings, an artefact of other settings.
    let other = dir.path().join("other.json");
    let mut h2 = header.clone();
    h2["estimator"]["ratio"] = serde_json::json!(0.7);
    std::fs::write(epirank_partial(&other), format!("{h2}\n")).unwrap();
    let err = fails(&pseudo_geometry(&train, &other, &[]));
    assert!(
        err.contains("other estimator settings") && err.contains("partial"),
        "{err}"
    );
    let err = fails(&pseudo_geometry(&train, &out, &["--ratio", "0.7"]));
    assert!(
        err.contains("pg.json") && err.contains("other settings"),
        "{err}"
    );
    let err = fails(&pseudo_geometry(Path::new("/no/train.jsonl"), &other, &[]));
    assert!(err.contains("/no/train.jsonl"), "{err}");

    // The accuracy study runs on the same benchmark and prints its table.
    let table = ok(&[
        "geometry",
        "accuracy",
        "--manifest",
        s(&train),
        "--pairs",
        "3",
    ]);
    assert_eq!(
        table
            .lines()
            .filter(|l| l.starts_with("| ") && l.contains('°'))
            .count(),
        4,
        "{table}"
    );
}

/// `dataset pseudo-geometry --manifest M --out OUT EXTRA…` as arguments.
fn pseudo_geometry<'a>(manifest: &'a Path, out: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec![
        "dataset",
        "pseudo-geometry",
        "--manifest",
        s(manifest),
        "--out",
        s(out),
    ];
    v.extend_from_slice(extra);
    v
}

fn epirank_partial(out: &Path) -> std::path::PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".partial.jsonl");
    s.into()
}

/// The SOP path end to end, without a single camera: SOP-layout lists over
/// synthetic images → `dataset sop` → `dataset pseudo-geometry` → `train
/// rerank --epi epi --pseudo-geometry` → index, search with the reranker,
/// `eval`.
#[test]
fn sop_layout_trains_the_epipolar_loss_on_pseudo_geometry() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("synth");
    ok(&[
        "synth",
        "--out",
        s(&root),
        "--categories",
        "2",
        "--instances-per-category",
        "4",
        "--frames",
        "24",
    ]);
    // Five frames 15° apart per sequence; instances 0–1 train, 2–3 test.
    let (mut train, mut test) = (
        String::from("image_id class_id super_class_id path\n"),
        String::from("image_id class_id super_class_id path\n"),
    );
    let mut id = 0;
    let mut cats: Vec<_> = std::fs::read_dir(&root)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    cats.sort();
    for (ci, cat) in cats.iter().enumerate() {
        let mut seqs: Vec<_> = std::fs::read_dir(cat)
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.join("images").is_dir())
            .collect();
        seqs.sort();
        for (k, seq) in seqs.iter().enumerate() {
            for f in 1..=5 {
                id += 1;
                let rel = seq
                    .join(format!("images/frame{f:06}.jpg"))
                    .strip_prefix(&root)
                    .unwrap()
                    .to_str()
                    .unwrap()
                    .to_string();
                let class = ci * 4 + k + 1;
                let line = format!("{id} {class} {} {rel}\n", ci + 1);
                if k < 2 {
                    train += &line;
                } else {
                    test += &line;
                }
            }
        }
    }
    std::fs::write(root.join("Ebay_train.txt"), train).unwrap();
    std::fs::write(root.join("Ebay_test.txt"), test).unwrap();
    let sop = dir.path().join("sop");
    ok(&["dataset", "sop", "--root", s(&root), "--out", s(&sop)]);
    let manifest = std::fs::read_to_string(sop.join("train.jsonl")).unwrap();
    assert!(!manifest.contains("\"camera\""), "SOP has no cameras");

    let pg = dir.path().join("pg.json");
    ok(&pseudo_geometry(
        &sop.join("train.jsonl"),
        &pg,
        &["--contrast-threshold", "0.01"],
    ));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&pg).unwrap()).unwrap();
    assert_eq!(v["summary"]["pairs"], 4 * 5 * 4);
    assert!(
        v["summary"]["reliable"].as_u64().unwrap() > 0,
        "{}",
        v["summary"]
    );

    let cache = dir.path().join("cache");
    let (g, r) = (dir.path().join("g"), dir.path().join("r"));
    let data = s(&sop);
    ok(&[
        "train",
        "global",
        "--data",
        data,
        "--out",
        s(&g),
        "--cache-dir",
        s(&cache),
        "--epochs",
        "2",
    ]);
    let rerank = [
        "train",
        "rerank",
        "--data",
        data,
        "--global",
        s(&g),
        "--out",
        s(&r),
        "--cache-dir",
        s(&cache),
        "--epi",
        "epi",
        "--epochs",
        "2",
        "--k",
        "5",
    ];
    // Without cameras or pseudo-geometry the Epipolar Loss is refused, saying what to do.
    let err = fails(&rerank);
    assert!(err.contains("pseudo-geometry"), "{err}");
    assert!(!r.exists(), "a refused run leaves no folder behind");
    ok(&[&rerank[..], &["--pseudo-geometry", s(&pg)]].concat());
    let log: Vec<serde_json::Value> = std::fs::read_to_string(r.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(log.len(), 2);
    // The epipolar term ran on the reliable pairs (finite every epoch).
    assert!(
        log.iter()
            .all(|l| l["epipolar"].as_f64().is_some_and(f64::is_finite)),
        "{log:?}"
    );
    assert!(
        log.iter().any(|l| l["epipolar"].as_f64().unwrap() > 0.0),
        "{log:?}"
    );

    let ix = dir.path().join("index");
    let model = r.join("model.safetensors");
    let test = sop.join("test.jsonl");
    ok(&[
        "index",
        "--manifest",
        s(&test),
        "--model",
        s(&model),
        "--out",
        s(&ix),
    ]);
    let res = dir.path().join("results.jsonl");
    ok(&[
        "search",
        "--index",
        s(&ix),
        "--queries",
        s(&test),
        "--k",
        "10",
        "--rerank-k",
        "5",
        "--rerank",
        s(&model),
        "--out",
        s(&res),
    ]);
    let ev = dir.path().join("eval");
    ok(&[
        "eval",
        "--manifest",
        s(&test),
        "--ranking",
        s(&res),
        "--out",
        s(&ev),
    ]);
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ev.join("metrics.json")).unwrap()).unwrap();
    let r1 = m["R@1"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&r1), "{m}");
}

/// `dataset pseudo-geometry` killed hard (SIGKILL) once its partial file
/// holds finished instances: nothing is read back as complete, and the
/// re-run ends with exactly the pairs of an uninterrupted run.
#[test]
fn pseudo_geometry_killed_hard_resumes_to_the_same_pairs() {
    let dir = tempfile::tempdir().unwrap();
    let (ret, _) = tiny_retrieve(dir.path(), 4, 8, 24, 224);
    let train = ret.join("train.jsonl");
    let (straight, killed) = (
        dir.path().join("straight.json"),
        dir.path().join("killed.json"),
    );
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_epirank"))
        .args(pseudo_geometry(&train, &killed, &["--threads", "1"]))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let partial = epirank_partial(&killed);
    let t = std::time::Instant::now();
    loop {
        let lines = std::fs::read_to_string(&partial)
            .map(|t| t.lines().count())
            .unwrap_or(0);
        // The header and at least one finished chunk of instances.
        if lines >= 2 {
            break;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before it could be killed"
        );
        assert!(
            t.elapsed().as_secs() < 120,
            "no progress in the partial file"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !killed.exists(),
        "a killed run left a complete-looking artefact"
    );
    let kept = std::fs::read_to_string(&partial).unwrap().lines().count() - 1;
    for out in [&killed, &straight] {
        ok(&pseudo_geometry(&train, out, &["--threads", "1"]));
    }
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let (k, st) = (read(&killed), read(&straight));
    assert!(
        kept >= 1 && kept < st["summary"]["instances"].as_u64().unwrap() as usize,
        "{kept}"
    );
    assert_eq!(k["pairs"], st["pairs"]);
    assert_eq!(k["images"], st["images"]);
    assert_eq!(k["summary"]["reliable"], st["summary"]["reliable"]);
}
