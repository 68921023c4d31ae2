//! Datasets for epirank (DESIGN.md, "Layout"): CO3Dv2 on-disk annotation
//! types, PLY point clouds, and `synth`, a procedural multi-view object
//! benchmark written in the CO3Dv2 layout.

pub mod co3d;
pub mod co3d_retrieve;
pub mod error;
pub mod folder;
pub mod fsutil;
pub mod manifest;
pub mod pairs;
pub mod pipeline;
pub mod ply;
pub mod sop;
pub mod synth;

pub use error::{DataError, Result};
