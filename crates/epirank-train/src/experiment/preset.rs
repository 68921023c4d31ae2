//! Training presets: the paper's recipes (Appendix C; the official RRT SOP
//! config) and the `cpu` preset sized for 2 CPU cores.

use serde::Serialize;

use crate::global::GlobalConfig;
use crate::optim::{OptimSpec, Rule};
use crate::rerank::{EpiLoss, RerankConfig, Selection, Stage};
use crate::split::ValSplit;
use epirank_geometry::GuideRule;
use epirank_model::precision::Precision;

/// Everything a Table 1 run trains with.
#[derive(Debug, Clone, Serialize)]
pub struct Preset {
    pub name: String,
    pub global: GlobalConfig,
    /// The backbone finetuned with the global head's loss on augmented
    /// images, from the trained head (`train global --finetune-backbone`,
    /// issue #10's lever d).
    pub global_backbone: GlobalConfig,
    /// Whether Table 1's `global-trained` row finetunes the backbone after
    /// the head (with `global_backbone`, as the paper's "R50 (trained)"
    /// trains the whole network) and every RRT row caches its frozen maps
    /// through that backbone.
    pub train_backbone: bool,
    /// The frozen-backbone RRT (no epipolar term; the rows set it).
    pub rrt: RerankConfig,
    /// The finetune stage from the frozen RRT.
    pub finetune: RerankConfig,
    /// Candidates reranked per query.
    pub k: usize,
    /// Held-out matching pairs for the attention–epipolar agreement.
    pub agreement_pairs: usize,
    /// Validation instances carved from the training split (model
    /// selection, fusion weight).
    pub val: ValSplit,
    /// The values of λ the epipolar rows (`rrt-epi`, `rrt-maxepi`) train
    /// with; each row keeps the one with the best validation score. One
    /// value: no sweep.
    pub lambdas: Vec<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum PresetName {
    /// Appendix C: global Adam 1e-4 ×0.1/20 epochs, 50 epochs; RRT SGD 5e-5
    /// ×0.1 over 40 epochs; with L_EPI 20 + 20 epochs at 1e-6.
    PaperCo3d,
    /// The RRT recipe for SOP: SGD Nesterov 0.9, lr 1e-3, wd 4e-4; L_EPI 40
    /// epochs at a constant 1e-4.
    PaperSop,
    /// Sized for 2 CPU cores: Adam 3e-4 with warm-up and clipping, 20 RRT
    /// epochs of 16 anchors (the README's Table 1; the demo runs 5).
    Cpu,
}

/// The cpu preset's global-head epochs; its learning rate decays ×0.1
/// smoothly over them. Chosen on validation (500 training instances, 3
/// seeds, best-validation score): 60 epochs at a constant 1e-3 (the old
/// preset) selected its last epoch on two seeds, still rising, and scored
/// 70.6; decayed over 150, 300 and 600 epochs 72.3, 74.2 and 74.2. 300
/// costs about 15 s on 2 cores.
const GLOBAL_EPOCHS: usize = 300;

/// The token grid the presets' epipolar weights are given for (224 px).
pub const REFERENCE_GRID: i64 = 7;

/// What a preset's λ is multiplied by on a `grid`×`grid` token grid: L_EPI
/// and L_MaxEPI are sums over the `grid⁴` attention cells of each
/// direction, so `(REFERENCE_GRID / grid)⁴` keeps each cell's weight
/// against the match loss (1/16 at 448 px).
pub fn lambda_grid_factor(grid: i64) -> f64 {
    (REFERENCE_GRID as f64 / grid as f64).powi(4)
}

fn sgd(lr: f64, wd: f64, decay_every: usize) -> OptimSpec {
    OptimSpec {
        rule: Rule::SGD_NESTEROV,
        lr,
        weight_decay: wd,
        warmup_steps: 0,
        decay_every,
        gamma: if decay_every > 0 { 0.1 } else { 1.0 },
        smooth_decay: true,
        clip_norm: None,
    }
}

fn rrt_base(epochs: usize, batch: usize, optim: OptimSpec) -> RerankConfig {
    RerankConfig {
        stage: Stage::Frozen,
        epochs,
        batch,
        optim,
        hard_negative_k: 100,
        epi: EpiLoss::None,
        lambda: 1.0,
        epi_from_epoch: 0,
        epi_lr: None,
        epe: false,
        guide: GuideRule::Band,
        max_steps_per_epoch: None,
        select: Selection::Reranked,
        label_smoothing: 0.0,
        aug_views: 0,
        pseudo_geometry: None,
        precision: Precision::Fp32,
        residual: false,
        dropout: 0.0,
    }
}

impl Preset {
    /// Rescales the epipolar weights (the rows' λ and the sweep) from the
    /// 7×7 token grid they are given for to `grid`×`grid` tokens
    /// ([`lambda_grid_factor`]). Returns the factor.
    pub fn scale_lambdas_to_grid(&mut self, grid: i64) -> f64 {
        let f = lambda_grid_factor(grid);
        if f != 1.0 {
            for c in [&mut self.rrt, &mut self.finetune] {
                c.lambda *= f;
            }
            for l in &mut self.lambdas {
                *l *= f;
            }
        }
        f
    }

    /// Replaces the frozen RRT's epochs (its schedule stretched to them)
    /// and the RRT's training precision (both stages) where given.
    pub fn override_rrt(&mut self, epochs: Option<usize>, precision: Option<Precision>) {
        // (`train_backbone` is set by its own option.)
        if let Some(e) = epochs {
            self.rrt.set_epochs(e);
        }
        if let Some(p) = precision {
            self.rrt.precision = p;
            self.finetune.precision = p;
        }
    }
}

/// The paper's recipes train the whole network with the global head's own
/// schedule: the backbone stage is the head's config with the backbone on.
fn whole_network(global: &GlobalConfig) -> GlobalConfig {
    GlobalConfig {
        finetune_backbone: true,
        ..global.clone()
    }
}

impl PresetName {
    pub fn preset(self) -> Preset {
        match self {
            PresetName::PaperCo3d => {
                let rrt = RerankConfig {
                    epi_from_epoch: 20,
                    epi_lr: Some(1e-6),
                    ..rrt_base(40, 32, sgd(5e-5, 4e-4, 40))
                };
                let global = GlobalConfig {
                    epochs: 50,
                    instances_per_batch: 400,
                    optim: OptimSpec {
                        rule: Rule::ADAM,
                        lr: 1e-4,
                        weight_decay: 0.0,
                        warmup_steps: 0,
                        decay_every: 20,
                        gamma: 0.1,
                        smooth_decay: true,
                        clip_norm: None,
                    },
                    finetune_backbone: false,
                };
                Preset {
                    name: "paper-co3d".into(),
                    global_backbone: whole_network(&global),
                    global,
                    // "R50 (trained)": the whole network trains.
                    train_backbone: true,
                    finetune: RerankConfig {
                        stage: Stage::Finetune,
                        ..rrt.clone()
                    },
                    rrt,
                    k: 100,
                    agreement_pairs: 500,
                    val: ValSplit::default(),
                    lambdas: vec![1.0],
                }
            }
            PresetName::PaperSop => {
                let rrt = RerankConfig {
                    epi_from_epoch: 0,
                    epi_lr: Some(1e-4),
                    ..rrt_base(100, 32, sgd(1e-3, 4e-4, 0))
                };
                let global = GlobalConfig {
                    epochs: 100,
                    instances_per_batch: 400,
                    optim: sgd(1e-3, 4e-4, 0),
                    finetune_backbone: false,
                };
                Preset {
                    name: "paper-sop".into(),
                    global_backbone: whole_network(&global),
                    global,
                    // "R50 (trained)": the whole network trains.
                    train_backbone: true,
                    finetune: RerankConfig {
                        stage: Stage::Finetune,
                        ..rrt.clone()
                    },
                    rrt,
                    k: 100,
                    agreement_pairs: 500,
                    val: ValSplit::default(),
                    lambdas: vec![1.0],
                }
            }
            PresetName::Cpu => {
                // Found by a probe on the demo's caches: post-norm RRT needs a
                // short warm-up and clipping (Adam 1e-3 without them
                // collapses to a constant logit; 3e-4 without warm-up stalls
                // at chance for most of the budget).
                let adam = |lr: f64, warmup: usize, decay_every: usize| OptimSpec {
                    rule: Rule::ADAM,
                    lr,
                    weight_decay: 0.0,
                    warmup_steps: warmup,
                    decay_every,
                    gamma: if decay_every > 0 { 0.1 } else { 1.0 },
                    smooth_decay: true,
                    clip_norm: Some(1.0),
                };
                // 20 epochs: the data-scaling runs (README, issue #10) found
                // the RRT still improving on validation at 5 and selecting
                // epochs 5–17 of 20; the demo keeps 5 (`DEMO_RRT_EPOCHS`).
                let rrt = RerankConfig {
                    lambda: 2e-4,
                    ..rrt_base(20, 16, adam(3e-4, 40, 20))
                };
                Preset {
                    name: "cpu".into(),
                    global: GlobalConfig {
                        epochs: GLOBAL_EPOCHS,
                        instances_per_batch: 32,
                        optim: OptimSpec {
                            clip_norm: None,
                            ..adam(1e-3, 0, GLOBAL_EPOCHS)
                        },
                        finetune_backbone: false,
                    },
                    // The paper's global training rate (Adam 1e-4, decaying
                    // by 10 every 20 epochs) on the backbone, for a CPU
                    // budget of 10 epochs (≈ 2 min each at 500 instances),
                    // with the head's batch.
                    global_backbone: GlobalConfig {
                        epochs: 10,
                        instances_per_batch: 32,
                        optim: OptimSpec {
                            clip_norm: None,
                            ..adam(1e-4, 0, 20)
                        },
                        finetune_backbone: true,
                    },
                    // Lever d wins on validation in both settings (README, Table 1
                    // with the trained backbone): the `global-trained` row
                    // trains the backbone after the head.
                    train_backbone: true,
                    finetune: RerankConfig {
                        stage: Stage::Finetune,
                        epochs: 1,
                        batch: 8,
                        max_steps_per_epoch: Some(20),
                        optim: adam(1e-5, 0, 0),
                        ..rrt.clone()
                    },
                    rrt,
                    k: 10,
                    agreement_pairs: 200,
                    val: ValSplit::default(),
                    // The L_EPI sum runs over 2 × 49 × 49 cells: λ = 2e-4
                    // barely moves the attention, 2e-3 moves it well above
                    // chance (README, Table 1 follow-up).
                    lambdas: vec![2e-4, 2e-3, 2e-2],
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lambdas_keep_their_per_cell_weight_on_a_finer_grid() {
        let base = PresetName::Cpu.preset();
        let mut same = base.clone();
        assert_eq!(same.scale_lambdas_to_grid(REFERENCE_GRID), 1.0);
        assert_eq!(same.lambdas, base.lambdas);
        let mut fine = base.clone();
        // 14×14 tokens: 16× the cells of each direction's sum.
        assert_eq!(fine.scale_lambdas_to_grid(14), 1.0 / 16.0);
        for (a, b) in fine.lambdas.iter().zip(&base.lambdas) {
            assert!((a * 16.0 - b).abs() < 1e-12 * b, "{a} vs {b}");
        }
        assert!((fine.rrt.lambda * 16.0 - base.rrt.lambda).abs() < 1e-12);
        assert!((fine.finetune.lambda * 16.0 - base.finetune.lambda).abs() < 1e-12);
    }
}
