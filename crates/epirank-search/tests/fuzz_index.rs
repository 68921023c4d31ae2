//! Hostile index folders (issue #15): `index.json` as arbitrary bytes and
//! as a valid file with edits — huge or zero grids, dimensions and counts,
//! segment names that leave the folder, another format, punctuation cut —
//! must make `Index::open` return an error naming the file at fault (the
//! index's own or a segment file it names), never
//! panic, never allocate by what the JSON claims. The long run:
//! `cargo test --release -p epirank-search --test fuzz_index -- --ignored`
//! (`EPIRANK_FUZZ_CASES`, default 20,000).

#[path = "../../fuzz_support.rs"]
mod fuzz_support;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use epirank_search::Index;
use proptest::prelude::*;
use tch::{Kind, Tensor};

const RECORD: &str =
    r#"{"path":"a/a_1/images/frame000001.jpg","instance":"a/a_1","category":"a","split":"test"}"#;

/// A valid two-image index (one segment, grid 2, dimension 4, local
/// tokens) in `dir`; returns its `index.json`.
fn valid(dir: &Path) -> String {
    let rec2 = RECORD.replace("000001", "000002");
    std::fs::write(dir.join("seg-000000.jsonl"), format!("{RECORD}\n{rec2}\n")).unwrap();
    let g = Tensor::from_slice(&[0.5f32, 0.5, 0.5, 0.5, 1.0, 0.0, 0.0, 0.0]).view([2, 4]);
    let l = Tensor::ones([2, 4, 128], (Kind::Float, tch::Device::Cpu));
    Tensor::write_safetensors(
        &[("global", &g), ("local", &l)],
        dir.join("seg-000000.safetensors"),
    )
    .unwrap();
    let info = serde_json::json!({
        "format": "epirank-index/1",
        "model": "m.safetensors",
        "model_hash": "0000",
        "image_size": 64,
        "grid": 2,
        "dim": 4,
        "local": true,
        "root": dir,
        "segments": [{"name": "seg-000000", "n": 2}],
    });
    serde_json::to_string_pretty(&info).unwrap()
}

/// Opens the index folder `dir` with `index.json` = `text`.
fn survives(dir: &Path, text: &[u8]) {
    std::fs::write(dir.join("index.json"), text).unwrap();
    match catch_unwind(AssertUnwindSafe(|| Index::open(dir))) {
        Err(_) => panic!(
            "Index::open panicked on index.json {:?}",
            String::from_utf8_lossy(text)
        ),
        Ok(Err(e)) => {
            // index.json or the segment file it names, inside the folder.
            let e = format!("{e:#}");
            assert!(
                e.contains(&dir.display().to_string()),
                "the error names no file of the index: {e}"
            );
        }
        Ok(Ok(ix)) => assert_eq!(ix.global().len(), ix.len() * ix.info.dim),
    }
}

#[test]
fn the_valid_index_opens() {
    let dir = tempfile::tempdir().unwrap();
    let text = valid(dir.path());
    std::fs::write(dir.path().join("index.json"), &text).unwrap();
    let ix = Index::open(dir.path()).unwrap();
    assert_eq!((ix.len(), ix.info.dim), (2, 4));
}

#[test]
fn lies_in_index_json_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let text = valid(dir.path());
    for (what, from, to) in [
        (
            "a grid whose square overflows",
            "\"grid\": 2",
            "\"grid\": 4294967295",
        ),
        ("a zero grid", "\"grid\": 2", "\"grid\": 0"),
        (
            "a huge dimension",
            "\"dim\": 4",
            "\"dim\": 18446744073709551615",
        ),
        ("a zero dimension", "\"dim\": 4", "\"dim\": 0"),
        ("a huge count", "\"n\": 2", "\"n\": 18446744073709551615"),
        (
            "a segment outside the folder",
            "\"seg-000000\"",
            "\"../seg-000000\"",
        ),
        (
            "an absolute segment path",
            "\"seg-000000\"",
            "\"/etc/seg-000000\"",
        ),
        ("another format", "epirank-index/1", "epirank-index/9"),
    ] {
        let bad = text.replace(from, to);
        assert_ne!(bad, text, "{what}: the edit changed nothing");
        std::fs::write(dir.path().join("index.json"), &bad).unwrap();
        let r = catch_unwind(AssertUnwindSafe(|| Index::open(dir.path())));
        let e = match r {
            Err(_) => panic!("{what}: Index::open panicked"),
            Ok(Ok(_)) => panic!("{what}: accepted"),
            Ok(Err(e)) => format!("{e:#}"),
        };
        assert!(
            e.contains("index.json") || e.contains("seg-000000"),
            "{what}: {e}"
        );
    }
}

fn check(long: bool) -> impl Strategy<Value = (Vec<u8>, Vec<(usize, u8)>, usize)> {
    let max = if long { 2048 } else { 256 };
    (
        prop::collection::vec(any::<u8>(), 0..max),
        prop::collection::vec((any::<usize>(), any::<u8>()), 0..5),
        any::<usize>(),
    )
}

/// Arbitrary bytes, then the valid file with up to five bytes replaced
/// (JSON punctuation and digits among them) and cut at `cut`.
fn run_case(random: &[u8], edits: &[(usize, u8)], cut: usize) {
    let dir = tempfile::tempdir().unwrap();
    let text = valid(dir.path());
    survives(dir.path(), random);
    let mut b = text.into_bytes();
    let n = b.len();
    const BYTES: &[u8] = b"{}[]\":,0123456789e-.9/ ";
    for &(at, byte) in edits {
        b[at % n] = BYTES[byte as usize % BYTES.len()];
    }
    survives(dir.path(), &b);
    b.truncate(cut % (n + 1));
    survives(dir.path(), &b);
}

proptest! {
    #![proptest_config(fuzz_support::config(false, 128))]
    #[test]
    fn index_json_survives_arbitrary_and_mutated_bytes((random, edits, cut) in check(false)) {
        run_case(&random, &edits, cut);
    }
}

proptest! {
    #![proptest_config(fuzz_support::config(true, 128))]
    #[test]
    #[ignore = "the long fuzz run: cargo test --release -p epirank-search --test fuzz_index -- --ignored"]
    fn index_json_survives_arbitrary_and_mutated_bytes_long((random, edits, cut) in check(true)) {
        run_case(&random, &edits, cut);
    }
}
