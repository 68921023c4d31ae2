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

use epirank_model::precision::Precision;

/// Warns on stderr when `precision` will be emulated on `device` (bf16 on a
/// CPU without native bf16): slower than fp32, and numbers unlike a bf16
/// machine's.
pub fn warn_precision(precision: Precision, device: tch::Device) {
    if let Some(w) = precision.emulation_warning(device) {
        eprintln!("warning: {w}");
    }
}

/// The precision a command runs in: the one asked for (warned about where
/// it is emulated), else the device's fast one ([`Precision::fast_for`]).
pub fn precision_for(asked: Option<Precision>, device: tch::Device) -> Precision {
    let p = asked.unwrap_or_else(|| Precision::fast_for(device));
    warn_precision(p, device);
    p
}
