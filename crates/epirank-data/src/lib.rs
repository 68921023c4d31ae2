//! # epirank-data
//!
//! Datasets for epirank (DESIGN.md, "Layout"), without tensors:
//!
//! - [`synth`]: a procedural multi-view object benchmark written in the
//!   CO3Dv2 on-disk layout; [`co3d`], [`ply`]: CO3Dv2's annotation types and
//!   point clouds;
//! - builders that turn a dataset into **manifests** ([`manifest`], one JSONL
//!   record per image: path, instance, category, split, mask, OpenCV
//!   camera): [`co3d_retrieve`] (paper Sec. 4), [`sop`], [`folder`];
//! - the image [`pipeline`]: decoding, the test-time and training (random
//!   resized crop + flip) transforms, each returning the pixel map it
//!   applied so that `K` and `F` follow, masking, a parallel loader;
//!   [`pairs`]: guides of augmented training pairs;
//! - [`pseudo`]: pseudo ground-truth `F` from the images alone (SIFT +
//!   MAGSAC++) for every pair of views of an instance.
//!
//! Data comes from disk (CO3Dv2, SOP lists, image folders, or `synth`);
//! cameras go through `epirank-geometry`. Manifests and decoded images go on
//! to `epirank-train` (extraction, training) and the CLI's `eval`.

pub mod co3d;
pub mod co3d_retrieve;
pub mod error;
pub mod folder;
pub mod fsutil;
pub mod manifest;
pub mod pairs;
pub mod pipeline;
pub mod ply;
pub mod pseudo;
pub mod sop;
pub mod synth;

pub use error::{DataError, Result};
