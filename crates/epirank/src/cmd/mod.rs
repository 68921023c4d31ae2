//! One module per subcommand.

pub mod bench;
pub mod dataset;
pub mod demo;
pub mod eval;
pub mod experiment;
pub mod extract;
pub mod geometry;
pub mod index;
pub mod model;
pub mod report;
pub mod search;
pub mod synth;
pub mod train;
pub mod zero_shot;

/// Warns on stderr when `precision` will be emulated on `device` (bf16 on a
/// CPU without native bf16): slower than fp32, and numbers unlike a bf16
/// machine's.
pub fn warn_precision(precision: epirank_model::precision::Precision, device: tch::Device) {
    if let Some(w) = precision.emulation_warning(device) {
        eprintln!("warning: {w}");
    }
}
