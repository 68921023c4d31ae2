//! Hostile camera / pair JSON (issue #15): arbitrary bytes and edits of
//! `examples/pair.json` (byte flips, JSON punctuation, huge and tiny
//! numbers, deletions, truncation) must give a parse error or a field error
//! naming the field — never a panic — and whatever parses must go through
//! the fundamental matrix and the guides without panicking either. The long
//! run: `cargo test --release -p epirank-geometry --test fuzz_json --
//! --ignored` (`EPIRANK_FUZZ_CASES`, default 20,000).

#[path = "../../fuzz_support.rs"]
mod fuzz_support;

use std::panic::{catch_unwind, AssertUnwindSafe};

use epirank_geometry::{camera_pair_from_json, epipolar_guides, fundamental, GuideRule};
use proptest::prelude::*;

const PAIR: &str = include_str!("../../../examples/pair.json");

/// Parses `bytes` as pair JSON and, where that works, computes `F` and the
/// 7×7 guides of the pair: nothing may panic, and a field error names a
/// field of the document (`cameras…`).
fn survives(bytes: &[u8]) {
    let r = catch_unwind(AssertUnwindSafe(|| {
        let Ok(v) = serde_json::from_slice::<serde_json::Value>(bytes) else {
            return;
        };
        match camera_pair_from_json(&v) {
            Err(e) => {
                let m = e.to_string();
                assert!(m.contains("cameras") || m.contains('$'), "{m}");
            }
            Ok((c1, c2)) => {
                if let Ok(f) = fundamental(&c1, &c2) {
                    let _ = epipolar_guides(
                        &f,
                        (c1.width, c1.height),
                        (c2.width, c2.height),
                        7,
                        GuideRule::Band,
                    );
                }
            }
        }
    }));
    assert!(
        r.is_ok(),
        "panicked on {:?}",
        String::from_utf8_lossy(bytes)
    );
}

/// `PAIR` with up to five edits at positions `at`: a byte replaced by one of
/// `with`, a number replaced by an extreme one, or a cut.
fn edited(at: &[(usize, u8, u8)]) -> Vec<u8> {
    let mut b = PAIR.as_bytes().to_vec();
    for &(i, op, v) in at {
        let n = b.len().max(1);
        let i = i % n;
        match op % 4 {
            0 => {
                if let Some(x) = b.get_mut(i) {
                    *x = b"{}[],:\"-.e0 \n"[v as usize % 13];
                }
            }
            1 => {
                let (s, e) = number_at(&b, i);
                let extreme: &[u8] = [
                    &b"1e308"[..],
                    b"-1e308",
                    b"1e-320",
                    b"0",
                    b"-0",
                    b"1e999",
                    b"123456789012345678901234567890",
                ][v as usize % 7];
                b.splice(s..e, extreme.iter().copied());
            }
            2 => {
                b.truncate(i);
            }
            _ => {
                let e = (i + v as usize % 32).min(b.len());
                b.drain(i.min(b.len())..e);
            }
        }
    }
    b
}

/// The number around byte `i` (or an empty range there).
fn number_at(b: &[u8], i: usize) -> (usize, usize) {
    let is_num = |c: u8| c.is_ascii_digit() || c == b'.' || c == b'-' || c == b'e';
    let i = i.min(b.len());
    let mut s = i;
    while s > 0 && is_num(b[s - 1]) {
        s -= 1;
    }
    let mut e = i;
    while e < b.len() && is_num(b[e]) {
        e += 1;
    }
    (s, e)
}

fn edits() -> impl Strategy<Value = Vec<(usize, u8, u8)>> {
    prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..6)
}

proptest! {
    #![proptest_config(fuzz_support::config(false, 256))]
    #[test]
    fn pair_json_survives_arbitrary_and_edited_bytes(bytes in prop::collection::vec(any::<u8>(), 0..256), e in edits()) {
        survives(&bytes);
        survives(&edited(&e));
    }
}

proptest! {
    #![proptest_config(fuzz_support::config(true, 256))]
    #[test]
    #[ignore = "the long fuzz run: cargo test --release -p epirank-geometry --test fuzz_json -- --ignored"]
    fn pair_json_survives_arbitrary_and_edited_bytes_long(bytes in prop::collection::vec(any::<u8>(), 0..2048), e in edits()) {
        survives(&bytes);
        survives(&edited(&e));
    }
}

#[test]
fn the_valid_pair_parses() {
    let v: serde_json::Value = serde_json::from_str(PAIR).unwrap();
    let (c1, c2) = camera_pair_from_json(&v).unwrap();
    assert!(fundamental(&c1, &c2).is_ok());
}
