//! Experiment runners: the paper's Table 1 and the demo's rows, on the
//! same code. `epirank experiment table1`, `epirank train global|rerank`
//! and `epirank demo` are thin wrappers over this module.
//!
//! Rows (paper Table 1; `summary.json` names):
//! - `global-pretrained`: the frozen ImageNet backbone's pooled map;
//! - `global-trained`: the global head trained with the contrastive loss;
//! - `rrt-frozen`: RRT + local head on the frozen backbone (cached maps);
//! - `rrt-finetune`: from `rrt-frozen`, backbone + local head + RRT on
//!   augmented images, guides following each crop and flip;
//! - `rrt-epe-oracle`: RRT with the Epipolar Positional Encoding of the true
//!   F for matching pairs and a random F otherwise, at training and at test
//!   time — an oracle upper bound;
//! - `rrt-epe`: the paper's EPE row — `rrt-epe-oracle`'s training (the same
//!   run), tested with `F` estimated from each query–candidate image pair
//!   (SIFT + MAGSAC++, [`crate::test_geometry`]) where reliable and a random
//!   `F` otherwise, so no pose or label is used at test time;
//! - `rrt-epi`, `rrt-maxepi`: RRT with λ·L_EPI or λ·L_MaxEPI;
//! - `rrt-fused` (beyond the paper): `rrt-frozen`'s training (same config
//!   and seed, so the same trajectory) scoring `cos / τ + w · logit`, the
//!   global similarity fused with the RRT's logit; its epoch and `w` are
//!   chosen on the fused validation ranking;
//! - `rrt-fused-epi`: the same for `rrt-epi`'s runs, λ chosen on the fused
//!   validation ranking too.
//!
//! Validation instances are carved from the training split
//! ([`crate::split`]); every trained row's model is its best validated
//! epoch, and nothing is chosen on the test split.
//!
//! Every RRT row reranks the same candidate lists (the global top-K of the
//! row group's `global-trained` model) and the frozen-backbone RRT rows
//! have equal budgets (epochs, batch, optimiser).
//!
//! Data flow: a CO3D-Retrieve folder ([`SettingData`]: manifests and their
//! frozen caches) → one run folder per row ([`run_row`]: trained model,
//! `metrics.json`) → `summary.json` and `table1.md` ([`table1`],
//! [`table1_markdown`]).

mod data;
mod demo;
mod preset;
mod rows;
mod stage;
mod table;

pub use data::{FrozenBackbone, SettingData};
pub use demo::{default_shipped, demo, DemoConfig};
pub use preset::{lambda_grid_factor, Preset, PresetName};
pub use rows::{
    global_backbone_model, global_model, rrt_model, run_row, Globals, Groups, Method, RANKS_FORMAT,
};
pub use stage::{
    method_name, model_of, rerank_config, train_global, train_rerank, StageOutcome, StageRun,
};
pub use table::{table1, table1_markdown, Setting, Table1Config};

/// Recall levels of every table.
pub const KS: [usize; 3] = [1, 10, 50];
