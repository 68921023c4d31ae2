//! Hostile descriptor stores (issue #15): truncated safetensors, headers
//! that lie about offsets, shapes or dtypes, arbitrary bytes, and a damaged
//! sidecar. `read_global` must return an error naming the store or its
//! sidecar — never panic. The long run:
//! `cargo test --release -p epirank-retrieval --test fuzz_store -- --ignored`
//! (`EPIRANK_FUZZ_CASES`, default 20,000).

#[path = "../../fuzz_support.rs"]
mod fuzz_support;

use std::panic::{catch_unwind, AssertUnwindSafe};

use epirank_retrieval::store::{
    read_global, sidecar_path, write_store, StoreMeta, STORE_FORMAT, STORE_VERSION,
};
use proptest::prelude::*;

fn meta(n: usize, dim: usize) -> StoreMeta {
    StoreMeta {
        format: STORE_FORMAT.into(),
        version: STORE_VERSION,
        manifest_hash: "m".into(),
        model_hash: "pretrained".into(),
        image_size: 224,
        grid: 7,
        n,
        dim,
    }
}

/// A valid store's bytes and sidecar text.
fn valid() -> (Vec<u8>, String) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("store.safetensors");
    let g: Vec<f32> = (0..12).map(|i| i as f32 / 12.0).collect();
    write_store(&p, &g, None, &meta(3, 4)).unwrap();
    (
        std::fs::read(&p).unwrap(),
        std::fs::read_to_string(sidecar_path(&p)).unwrap(),
    )
}

fn survives(store: &[u8], sidecar: &str) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("store.safetensors");
    std::fs::write(&p, store).unwrap();
    std::fs::write(sidecar_path(&p), sidecar).unwrap();
    match catch_unwind(AssertUnwindSafe(|| read_global(&p))) {
        Err(_) => panic!("read_global panicked on {} bytes", store.len()),
        Ok(Err(e)) => assert!(e.to_string().contains("store.safetensors"), "{e}"),
        Ok(Ok(g)) => assert_eq!(g.data.len(), g.n * g.dim),
    }
}

/// The valid store with its JSON header rewritten by `edit`.
fn with_header(edit: impl Fn(&str) -> String) -> Vec<u8> {
    fuzz_support::rewrite_safetensors_header(&valid().0, edit)
}

fn check(long: bool) -> impl Strategy<Value = (Vec<u8>, usize, u8, Vec<u8>)> {
    let max = if long { 4096 } else { 256 };
    (
        prop::collection::vec(any::<u8>(), 0..max),
        any::<usize>(),
        any::<u8>(),
        prop::collection::vec(any::<u8>(), 0..64),
    )
}

fn run_case(random: &[u8], at: usize, byte: u8, side_noise: &[u8]) {
    let (good, side) = valid();
    survives(random, &side);
    // One byte changed, then truncated at `at`.
    let mut b = good.clone();
    let n = b.len();
    b[at % n] = byte;
    survives(&b, &side);
    b.truncate(at % (n + 1));
    survives(&b, &side);
    // A damaged sidecar beside a good store.
    let mut s = side.into_bytes();
    let k = s.len();
    s.splice(
        at % k..(at % k + side_noise.len()).min(k),
        side_noise.iter().copied(),
    );
    survives(&good, &String::from_utf8_lossy(&s));
}

proptest! {
    #![proptest_config(fuzz_support::config(false, 256))]
    #[test]
    fn stores_survive_arbitrary_and_mutated_bytes((random, at, byte, noise) in check(false)) {
        run_case(&random, at, byte, &noise);
    }
}

proptest! {
    #![proptest_config(fuzz_support::config(true, 256))]
    #[test]
    #[ignore = "the long fuzz run: cargo test --release -p epirank-retrieval --test fuzz_store -- --ignored"]
    fn stores_survive_arbitrary_and_mutated_bytes_long((random, at, byte, noise) in check(true)) {
        run_case(&random, at, byte, &noise);
    }
}

#[test]
fn headers_that_lie_are_refused() {
    let (_, side) = valid();
    let lies: Vec<(&str, Vec<u8>)> = vec![
        (
            "offsets past the end",
            with_header(|h| h.replace("[0,48]", "[0,4800000000]")),
        ),
        (
            "offsets that overlap",
            with_header(|h| h.replace("[0,48]", "[8,48]")),
        ),
        (
            "a shape larger than the data",
            with_header(|h| h.replace("[3,4]", "[3000000,4000000]")),
        ),
        (
            "a shape the sidecar does not say",
            with_header(|h| h.replace("[3,4]", "[4,3]")),
        ),
        (
            "another dtype",
            with_header(|h| h.replace("\"F32\"", "\"I32\"")),
        ),
        ("a header length past the file", {
            let mut b = valid().0;
            b[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
            b
        }),
    ];
    for (what, bytes) in lies {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("store.safetensors");
        std::fs::write(&p, &bytes).unwrap();
        std::fs::write(sidecar_path(&p), &side).unwrap();
        let e = read_global(&p).expect_err(what).to_string();
        assert!(e.contains("store.safetensors"), "{what}: {e}");
    }
}
