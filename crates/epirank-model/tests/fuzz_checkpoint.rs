//! Hostile checkpoints (issue #15): arbitrary bytes, one-byte edits and
//! truncations of a valid safetensors checkpoint, and headers that lie
//! (offsets past the end, a shape larger than the data, another dtype, a
//! header length past the file). Reading and strictly loading them must
//! return an error naming the file — never a panic. The long run:
//! `cargo test --release -p epirank-model --test fuzz_checkpoint --
//! --ignored` (`EPIRANK_FUZZ_CASES`, default 20,000).

#[path = "../../fuzz_support.rs"]
mod fuzz_support;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use epirank_model::weights::{load_strict, read_tensors, LoadOptions};
use proptest::prelude::*;
use tch::nn::{self, VarStore};
use tch::{Device, Kind, Tensor};

fn model() -> (VarStore, nn::Linear) {
    let vs = VarStore::new(Device::Cpu);
    let l = nn::linear(vs.root() / "fc", 3, 2, Default::default());
    (vs, l)
}

fn valid() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("model.safetensors");
    let w = Tensor::arange(6, (Kind::Float, Device::Cpu)).view([2, 3]);
    let b = Tensor::from_slice(&[0.5f32, -0.5]);
    Tensor::write_safetensors(&[("fc.weight", &w), ("fc.bias", &b)], &p).unwrap();
    std::fs::read(&p).unwrap()
}

fn survives(bytes: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("model.safetensors");
    std::fs::write(&p, bytes).unwrap();
    let r = catch_unwind(AssertUnwindSafe(|| check(&p)));
    assert!(r.is_ok(), "panicked on {} bytes", bytes.len());
}

fn check(p: &Path) {
    if let Err(e) = read_tensors(p) {
        assert!(e.to_string().contains("model.safetensors"), "{e}");
        return;
    }
    let (mut vs, _l) = model();
    if let Err(e) = load_strict(&mut vs, p, "", &LoadOptions::default()) {
        assert!(e.to_string().contains("model.safetensors"), "{e}");
    }
}

fn case(random: &[u8], at: usize, byte: u8) {
    survives(random);
    let mut b = valid();
    let n = b.len();
    b[at % n] = byte;
    survives(&b);
    b.truncate(at % (n + 1));
    survives(&b);
}

proptest! {
    #![proptest_config(fuzz_support::config(false, 128))]
    #[test]
    fn checkpoints_survive_arbitrary_and_mutated_bytes(random in prop::collection::vec(any::<u8>(), 0..256), at in any::<usize>(), byte in any::<u8>()) {
        case(&random, at, byte);
    }
}

proptest! {
    #![proptest_config(fuzz_support::config(true, 128))]
    #[test]
    #[ignore = "the long fuzz run: cargo test --release -p epirank-model --test fuzz_checkpoint -- --ignored"]
    fn checkpoints_survive_arbitrary_and_mutated_bytes_long(random in prop::collection::vec(any::<u8>(), 0..2048), at in any::<usize>(), byte in any::<u8>()) {
        case(&random, at, byte);
    }
}

/// The valid checkpoint with its JSON header rewritten by `edit`.
fn with_header(edit: impl Fn(&str) -> String) -> Vec<u8> {
    fuzz_support::rewrite_safetensors_header(&valid(), edit)
}

#[test]
fn checkpoint_headers_that_lie_are_refused() {
    let lies = [
        (
            "offsets past the end",
            with_header(|h| {
                h.replacen("[0,8]", "[0,8000000000]", 1)
                    .replacen("[8,32]", "[8,8000000000]", 1)
            }),
        ),
        (
            "a shape larger than the data",
            with_header(|h| h.replace("[2,3]", "[2000000,3000000]")),
        ),
        (
            "another dtype",
            with_header(|h| h.replace("\"F32\"", "\"F64\"")),
        ),
        ("a header length past the file", {
            let mut b = valid();
            b[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
            b
        }),
    ];
    for (what, bytes) in lies {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("model.safetensors");
        std::fs::write(&p, &bytes).unwrap();
        let r = catch_unwind(AssertUnwindSafe(|| {
            let (mut vs, _l) = model();
            load_strict(&mut vs, &p, "", &LoadOptions::default()).map_err(|e| e.to_string())
        }));
        let e = r
            .unwrap_or_else(|_| panic!("{what}: panicked"))
            .expect_err(what);
        assert!(e.contains("model.safetensors"), "{what}: {e}");
    }
}
