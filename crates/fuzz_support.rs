//! What the fuzz targets of issue #15 share, included by each crate's fuzz
//! test with `#[path = "../../fuzz_support.rs"] mod fuzz_support;` (test
//! files of different crates cannot share a module otherwise): the case
//! counts of the short (CI) and long (`--ignored`) runs, and the rewrite of
//! a safetensors header for the "headers that lie" cases.

#![allow(dead_code)] // each target uses a part

use proptest::prelude::ProptestConfig;

/// `short` cases in the normal test run; in the long `--ignored` run
/// `EPIRANK_FUZZ_CASES` (default 20,000). No regression files are written.
pub fn config(long: bool, short: u32) -> ProptestConfig {
    let cases = if long {
        std::env::var("EPIRANK_FUZZ_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(20_000)
    } else {
        short
    };
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// The safetensors file `bytes` with its JSON header rewritten by `edit`
/// (offsets, shapes, dtypes that lie), the data left as it was.
pub fn rewrite_safetensors_header(bytes: &[u8], edit: impl Fn(&str) -> String) -> Vec<u8> {
    let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + len]).unwrap();
    let new = edit(header);
    assert_ne!(new, header, "the edit must change the header");
    let mut out = (new.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(new.as_bytes());
    out.extend_from_slice(&bytes[8 + len..]);
    out
}
