//! # epirank-model
//!
//! The networks of the paper (Sec. 3.1–3.4) on libtorch through `tch`:
//! CNN backbones ([`backbone`]), the Reranking Transformer with raw
//! cross-attention logits ([`rrt`]), and strict weight loading.
//! The same code runs on CPU and CUDA.

pub mod backbone;
pub mod loss;
pub mod model;
pub mod rrt;
pub mod weights;
