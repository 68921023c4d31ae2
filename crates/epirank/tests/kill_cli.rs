//! Issue #15's kill tests: each long command — `synth`, `extract`,
//! `train`, `experiment` — killed hard (SIGKILL) once it has committed
//! some work and not all, then re-run, ends with what an uninterrupted run
//! makes: byte-identical files where the command is deterministic, the
//! same metrics otherwise; and nothing half-written is ever read back as
//! complete (the final artefact does not exist until the run finishes).
//! (`index` and `dataset pseudo-geometry` have theirs beside their other
//! tests.)

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{json, ok_owned, on_data, run_log, s, tiny_retrieve, untimed};

/// The tests run libtorch on both cores; one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Starts `epirank args`, waits until `ready()` (some work committed),
/// kills it with SIGKILL and reaps it. Fails if the command finished
/// before it could be killed, or made no progress in two minutes.
fn kill_when(args: &[&str], ready: impl Fn() -> bool) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_epirank"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while !ready() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "{args:?} finished before it could be killed: give it more work"
        );
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "{args:?}: no progress"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
}

/// Runs `args(straight)` uninterrupted; runs `args(killed)` until
/// `ready()`, kills it, checks that `finished` (the file a complete run
/// writes last) is absent, and re-runs it to the end.
fn straight_then_killed(
    args: impl Fn(&Path) -> Vec<String>,
    straight: &Path,
    killed: &Path,
    finished: &Path,
    ready: impl Fn() -> bool,
) {
    ok_owned(&args(straight));
    let a = args(killed);
    kill_when(&a.iter().map(String::as_str).collect::<Vec<_>>(), ready);
    assert!(
        !finished.exists(),
        "a killed run left {} (it looks finished)",
        finished.display()
    );
    ok_owned(&a);
}

/// Every file under `root` by relative path, with its bytes.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_path_buf();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

/// Entries of a folder (0 when it does not exist).
fn entries(d: &Path) -> usize {
    std::fs::read_dir(d).map(|r| r.count()).unwrap_or(0)
}

fn partial(p: &Path) -> PathBuf {
    PathBuf::from(format!("{}.partial", p.display()))
}

/// Lines of a run's `log.jsonl` (0 before the first epoch ends).
fn log_lines(run: &Path) -> usize {
    std::fs::read_to_string(run.join("log.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

#[test]
fn synth_killed_hard_resumes_to_the_same_bytes() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let args = |out: &Path| -> Vec<String> {
        [
            "synth",
            "--out",
            s(out),
            "--categories",
            "4",
            "--instances-per-category",
            "3",
            "--frames",
            "8",
            "--size",
            "96",
        ]
        .map(String::from)
        .to_vec()
    };
    let (killed, straight) = (dir.path().join("killed"), dir.path().join("straight"));
    // Killed once the first category folder is in the partial tree.
    let part = partial(&killed);
    straight_then_killed(args, &straight, &killed, &killed, || entries(&part) >= 2);
    assert!(!part.exists());
    let (k, st) = (tree(&killed), tree(&straight));
    assert_eq!(
        k.keys().collect::<Vec<_>>(),
        st.keys().collect::<Vec<_>>(),
        "the resumed dataset has other files"
    );
    for (p, bytes) in &k {
        assert!(bytes == &st[p], "{} differs after the resume", p.display());
    }
}

#[test]
fn extract_killed_hard_resumes_to_the_same_store() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let (data, _) = tiny_retrieve(dir.path(), 2, 4, 10, 64);
    let test = data.join("test.jsonl");
    let args = |out: &Path| -> Vec<String> {
        [
            "extract",
            "--manifest",
            s(&test),
            "--out",
            s(out),
            "--local",
            "--chunk",
            "2",
            "--batch",
            "2",
            "--threads",
            "1",
        ]
        .map(String::from)
        .to_vec()
    };
    let (killed, straight) = (
        dir.path().join("killed.safetensors"),
        dir.path().join("straight.safetensors"),
    );
    // meta.json and at least one finished chunk.
    let part = partial(&killed);
    straight_then_killed(args, &straight, &killed, &killed, || entries(&part) >= 2);
    assert!(!part.exists());
    assert!(
        std::fs::read(&killed).unwrap() == std::fs::read(&straight).unwrap(),
        "the resumed store differs from the uninterrupted one"
    );
    let side = |p: &Path| {
        let mut v = json(&PathBuf::from(format!("{}.json", p.display())));
        v.as_object_mut().unwrap().remove("provenance");
        v
    };
    assert_eq!(side(&killed), side(&straight));
}

#[test]
fn train_killed_hard_resumes_exactly() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let (data, _) = tiny_retrieve(dir.path(), 2, 4, 10, 64);
    let cache = dir.path().join("cache");
    let (g1, g2) = (dir.path().join("g-straight"), dir.path().join("g-killed"));
    straight_then_killed(
        |out| {
            on_data(
                &["train", "global"],
                &data,
                out,
                &cache,
                &["--epochs", "40"],
            )
        },
        &g1,
        &g2,
        &g2.join("metrics.json"),
        || log_lines(&g2) >= 3,
    );
    assert_eq!(untimed(run_log(&g1)), untimed(run_log(&g2)));
    assert!(
        std::fs::read(g1.join("model.safetensors")).unwrap()
            == std::fs::read(g2.join("model.safetensors")).unwrap(),
        "the resumed global model differs"
    );
    assert_eq!(
        json(&g1.join("metrics.json"))["R@1"],
        json(&g2.join("metrics.json"))["R@1"]
    );

    // The RRT, best-val selection included.
    let (r1, r2) = (dir.path().join("r-straight"), dir.path().join("r-killed"));
    let extra = ["--global", s(&g1), "--epochs", "6", "--k", "5"];
    straight_then_killed(
        |out| on_data(&["train", "rerank"], &data, out, &cache, &extra),
        &r1,
        &r2,
        &r2.join("metrics.json"),
        || log_lines(&r2) >= 2,
    );
    assert_eq!(untimed(run_log(&r1)), untimed(run_log(&r2)));
    for f in ["model.safetensors", "model-fused.safetensors"] {
        let (x, y) = (r1.join(f), r2.join(f));
        assert_eq!(x.exists(), y.exists(), "{f}");
        if x.exists() {
            assert!(
                std::fs::read(&x).unwrap() == std::fs::read(&y).unwrap(),
                "{f} differs after the resume"
            );
        }
    }
    let (m1, m2) = (
        json(&r1.join("metrics.json")),
        json(&r2.join("metrics.json")),
    );
    for k in ["R@1", "mAP", "selected_epoch"] {
        assert_eq!(m1[k], m2[k], "{k}");
    }
}

#[test]
fn experiment_killed_hard_resumes_to_the_same_rows() {
    let _g = SERIAL.lock();
    let dir = tempfile::tempdir().unwrap();
    let (data, _) = tiny_retrieve(dir.path(), 2, 4, 10, 64);
    let cache = dir.path().join("cache");
    let (t1, t2) = (dir.path().join("straight"), dir.path().join("killed"));
    let extra = [
        "--seeds",
        "1",
        "--settings",
        "full",
        "--methods",
        "global-pretrained,global-trained,rrt-frozen,rrt-fused",
        "--rrt-epochs",
        "4",
    ];
    // Killed inside the RRT row, after its first epoch.
    let rrt = t2.join("full/seed-0/rrt-frozen/run");
    straight_then_killed(
        |out| on_data(&["experiment", "table1"], &data, out, &cache, &extra),
        &t1,
        &t2,
        &t2.join("full/seed-0/rrt-frozen/metrics.json"),
        || log_lines(&rrt) >= 1,
    );
    assert!(t2.join("summary.json").exists());
    let rows = |t: &Path| {
        untimed(
            json(&t.join("summary.json"))["rows"]
                .as_array()
                .unwrap()
                .clone(),
        )
    };
    let (a1, a2) = (rows(&t1), rows(&t2));
    assert_eq!(a1.len(), 4);
    assert_eq!(a1, a2);
}
