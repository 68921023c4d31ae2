//! # epirank-model
//!
//! The networks of the paper (Sec. 3.1–3.4) on libtorch through `tch`:
//! CNN backbones ([`backbone`]), the Reranking Transformer with raw
//! cross-attention logits ([`rrt`]), and strict weight loading.
//! The same code runs on CPU and CUDA.
//!
//! Data comes in as normalised image tensors (from `epirank-data`'s
//! pipeline, batched by `epirank-train`) or as cached backbone maps, plus
//! guides and epipolar-plane angles computed by `epirank-geometry`; the
//! losses ([`loss`]) take the RRT's raw attention logits. Models go on to
//! `epirank-train` (training stages, evaluation) as checkpoints:
//! safetensors with the official parameter names and a JSON sidecar.

pub mod backbone;
pub mod loss;
pub mod model;
pub mod precision;
pub mod rrt;
pub mod weights;
