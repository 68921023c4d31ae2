//! Forward time of the backbones, batch 8, 224 px, 2 intra-op threads, eval
//! mode (random weights: the time does not depend on them).
//!
//! Run: `cargo bench -p epirank-model --bench backbones [-- REPS]` and compare with
//! `.venv/bin/python scripts/parity/backbones.py --bench [--reps REPS]`.

use std::time::Instant;

use epirank_model::backbone::{Backbone, BackboneKind, Lite0Tap};
use tch::{nn::VarStore, Device, Kind, Tensor};

/// Batch size of the measurement.
const BATCH: i64 = 8;
/// Input side in pixels.
const SIDE: i64 = 224;
/// Intra-op threads, as on the 2-core reference machine.
const THREADS: i32 = 2;
/// Timed repetitions unless given on the command line.
const DEFAULT_REPS: usize = 10;

fn main() {
    let reps = std::env::args()
        .skip(1)
        .find_map(|a| a.parse::<usize>().ok())
        .unwrap_or(DEFAULT_REPS)
        .max(1);
    tch::set_num_threads(THREADS);
    tch::manual_seed(0);
    let x = Tensor::randn([BATCH, 3, SIDE, SIDE], (Kind::Float, Device::Cpu));
    for (name, kind) in [
        (
            "lite0",
            BackboneKind::Lite0 {
                tap: Lite0Tap::Head,
            },
        ),
        ("resnet50", BackboneKind::ResNet50),
    ] {
        let vs = VarStore::new(Device::Cpu);
        let model = Backbone::new(vs.root(), kind);
        let mut times = tch::no_grad(|| {
            let _ = model.features(&x, false); // warm-up
            (0..reps)
                .map(|_| {
                    let t0 = Instant::now();
                    let _ = model.features(&x, false);
                    t0.elapsed().as_secs_f64() * 1e3
                })
                .collect::<Vec<f64>>()
        });
        times.sort_by(f64::total_cmp);
        println!(
            "tch     {name:9} B={BATCH} {SIDE}px {THREADS} threads: median {:.1} ms (min {:.1}, {reps} reps)",
            times[times.len() / 2],
            times[0]
        );
    }
}
