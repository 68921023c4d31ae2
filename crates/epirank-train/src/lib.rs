//! `epirank-train`: training and experiments of epirank (Bhalgat,
//! Henriques, Zisserman, "A Light Touch Approach to Teaching Transformers
//! Multi-view Geometry", CVPR 2023), as a library. The `epirank` binary's
//! `extract`, `train`, `experiment` and `demo` commands only parse their
//! arguments into the config structs here, call, and print.
//!
//! What it owns, in the order data flows through it:
//!
//! | module | owns | reads | hands on to |
//! |---|---|---|---|
//! | [`extract`] | descriptor stores of a manifest (resumable) | manifests, images, a model | [`cache`], `epirank eval` |
//! | [`split`] | the validation split carved from the training instances | a training manifest | every stage's model selection |
//! | [`augment`] | random-resized-crop + flip views of a split through the frozen backbone (resumable) | a manifest, a model | the frozen RRT stage |
//! | [`cache`] | frozen backbone maps + labels + network-input cameras of a split | a store with local tokens | the stages, [`evaluate`] |
//! | [`global`] | the global head's contrastive stage | a cache | descriptors for ranking and hard negatives |
//! | [`rerank`] | the RRT stage (frozen / finetune / EPE, L_EPI, L_MaxEPI) | a cache (or images), global descriptors | a trained RRT |
//! | [`run`], [`optim`] | run folders with exact resume; optimisers and schedules | a [`run::Task`] | `model.safetensors`, `log.jsonl` |
//! | [`bench`] | timings of the training step (against PyTorch in `benches/`) | – | `epirank bench` |
//! | [`curves`] | a run's learning curves | `log.jsonl` | `curves.png` |
//! | [`eval`] | a split's metrics from a store or a ranking file (`epirank eval`) | manifests, stores, ranking files | `metrics.json` |
//! | [`evaluate`] | reranked metrics, attention–epipolar agreement | a model, a cache | the rows' `metrics.json` |
//! | [`shipped`] | rerankers the repository ships (heads + RRT without the backbone, with provenance) | a finished RRT run | the demo |
//! | [`experiment`] | presets, Table 1 rows and runner, the demo, the tables | a CO3D-Retrieve folder | `summary.json`, `table1.md` |
//!
//! Below it: `epirank-geometry` (cameras, F, guides), `epirank-data`
//! (manifests, image pipeline, synthetic benchmark), `epirank-model`
//! (networks, losses), `epirank-retrieval` (metrics, stores).
//!
//! Errors are `anyhow` errors with context naming the file, line or option
//! concerned: this crate orchestrates the typed errors of the crates below.
//!
//! # Example
//!
//! Train a global head on the frozen caches of a CO3D-Retrieve folder and
//! evaluate it, as `epirank train global --data RET --out runs/g` does:
//!
//! ```no_run
//! use std::path::Path;
//! use epirank_train::experiment::{global_model, PresetName, SettingData, KS};
//! use epirank_train::global::global_descriptors;
//!
//! # fn main() -> anyhow::Result<()> {
//! let device = tch::Device::Cpu;
//! let preset = PresetName::Cpu.preset();
//! let sd = SettingData::load(Path::new("RET"), Path::new("runs/cache"), false, preset.val, 224, device)?;
//! let (model, _run) = global_model(&sd, &preset, &preset.global, 0, Path::new("runs/g"), None)?;
//! let g = global_descriptors(&model, &sd.test);
//! let g = Vec::<f32>::try_from(g.flatten(0, -1))?;
//! let metrics = epirank_retrieval::evaluate_descriptors(&g, 128, &sd.test.labels, &KS)?;
//! println!("R@1 {:.2}", 100.0 * metrics.r_at_k[0].1);
//! # Ok(())
//! # }
//! ```
//!
//! The whole Table 1 is [`experiment::table1`]; the demo is
//! [`experiment::demo`].

#[cfg(test)]
#[path = "../../fuzz_support.rs"]
mod fuzz_support;

pub mod augment;
pub mod bench;
pub mod cache;
pub mod curves;
pub mod eval;
pub mod evaluate;
pub mod experiment;
pub mod extract;
pub mod global;
pub mod optim;
pub mod output;
pub mod rerank;
pub mod run;
pub mod shipped;
pub mod split;
pub mod test_geometry;

#[cfg(test)]
mod testutil;

/// Tests that seed libtorch's global generator hold this lock, so parallel
/// tests cannot interleave their draws.
#[cfg(test)]
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
