//! Losses of the paper as pure functions of tensors (STYLE.md §10).
//!
//! - [`epipolar_loss`]: L_EPI (Sec. 3.3, Eq. 1), BCE between σ(A) and the
//!   epipolar guide, summed over all `s² × s²` cells and both directions;
//! - [`max_epipolar_loss`]: L_MaxEPI (Eq. 2) = L_zero + L_max;
//! - [`match_loss`]: BCE on the RRT's match logit ([`smoothed_match_loss`]
//!   with label smoothing);
//! - [`contrastive_loss`]: the batch-wise contrastive loss of the global
//!   descriptors (RRT's recipe, temperature 0.05).
//!
//! All take raw logits and use log-sigmoid forms, which are exact and stable
//! (`BCE(σ(a), 1) = softplus(−a)`, `BCE(σ(a), 0) = softplus(a)`). The
//! epipolar losses are applied only to pairs marked valid (matching pairs
//! with usable geometry); the per-pair sums are averaged over valid pairs.

use tch::{Kind, Reduction, Tensor};

/// Averages per-pair losses `[B]` over the valid pairs (`valid`: `[B]` bool
/// or 0/1); zero (with gradient) when none is valid.
fn mean_over_valid(per_pair: &Tensor, valid: &Tensor) -> Tensor {
    let v = valid.to_kind(Kind::Float);
    (per_pair * &v).sum(Kind::Float) / v.sum(Kind::Float).clamp_min(1.0)
}

/// L_EPI (Eq. 1): `Σᵢⱼ BCE(σ(A12ᵢⱼ), G12ᵢⱼ) + BCE(σ(A21ᵢⱼ), G21ᵢⱼ)` per pair.
///
/// `a12`, `a21`: raw logits `[B, s², s²]`; `g12`, `g21`: guides `[B, s², s²]`
/// (0/1); `valid`: `[B]`. → scalar.
pub fn epipolar_loss(
    a12: &Tensor,
    a21: &Tensor,
    g12: &Tensor,
    g21: &Tensor,
    valid: &Tensor,
) -> Tensor {
    let term = |a: &Tensor, g: &Tensor| {
        a.binary_cross_entropy_with_logits::<Tensor>(
            &g.to_kind(Kind::Float),
            None,
            None,
            Reduction::None,
        )
        .sum_dim_intlist([1i64, 2].as_slice(), false, Kind::Float)
    };
    mean_over_valid(&(term(a12, g12) + term(a21, g21)), valid)
}

/// The two terms of L_MaxEPI for one direction, per pair `[B]`:
/// `L_zero = Σ_{G=0} softplus(A)` and `L_max = Σᵢ softplus(−maxⱼ∈eᵢ Aᵢⱼ)`
/// over rows with a non-empty epipolar set eᵢ.
pub fn max_epipolar_terms(a: &Tensor, g: &Tensor) -> (Tensor, Tensor) {
    let on = g.to_kind(Kind::Bool);
    let zero = (a.softplus() * on.logical_not().to_kind(Kind::Float)).sum_dim_intlist(
        [1i64, 2].as_slice(),
        false,
        Kind::Float,
    );
    let masked = a.masked_fill(&on.logical_not(), f64::NEG_INFINITY);
    let (row_max, _) = masked.max_dim(2, false); // [B, s²]
    let has = on.any_dim(2, false); // rows with epipolar cells
    let safe_max = row_max.where_self(&has, &Tensor::zeros_like(&row_max));
    let max = ((-safe_max).softplus() * has.to_kind(Kind::Float)).sum_dim_intlist(
        [1i64].as_slice(),
        false,
        Kind::Float,
    );
    (zero, max)
}

/// L_MaxEPI (Eq. 2) over both directions, averaged over valid pairs → scalar.
pub fn max_epipolar_loss(
    a12: &Tensor,
    a21: &Tensor,
    g12: &Tensor,
    g21: &Tensor,
    valid: &Tensor,
) -> Tensor {
    let (z12, m12) = max_epipolar_terms(a12, g12);
    let (z21, m21) = max_epipolar_terms(a21, g21);
    mean_over_valid(&(z12 + m12 + z21 + m21), valid)
}

/// BCE on match logits `[B]` against labels `[B]` (1 = same instance) → scalar mean.
pub fn match_loss(logits: &Tensor, labels: &Tensor) -> Tensor {
    logits.binary_cross_entropy_with_logits::<Tensor>(
        &labels.to_kind(Kind::Float),
        None,
        None,
        Reduction::Mean,
    )
}

/// [`match_loss`] with label smoothing ε: targets `1 − ε/2` for matches and
/// `ε/2` for non-matches (ε = 0 is `match_loss`).
pub fn smoothed_match_loss(logits: &Tensor, labels: &Tensor, eps: f64) -> Tensor {
    let y = labels.to_kind(Kind::Float) * (1.0 - eps) + eps / 2.0;
    match_loss(logits, &y)
}

/// Temperature of the batch-wise contrastive loss (RRT's recipe).
pub const CONTRASTIVE_TEMPERATURE: f64 = 0.05;

/// Batch-wise contrastive (InfoNCE-style) loss on L2-normalised global
/// descriptors `[N, D]` with instance labels `[N]` (int64): for each
/// anchor, −log of the softmax mass (at temperature τ) on its positives
/// among all other items, averaged over anchors with a positive → scalar.
pub fn contrastive_loss(desc: &Tensor, labels: &Tensor, temperature: f64) -> Tensor {
    let n = desc.size()[0];
    let sim = desc.matmul(&desc.transpose(0, 1)) / temperature;
    let eye = Tensor::eye(n, (Kind::Bool, desc.device()));
    let sim = sim.masked_fill(&eye, f64::NEG_INFINITY);
    let pos = labels
        .unsqueeze(0)
        .eq_tensor(&labels.unsqueeze(1))
        .logical_and(&eye.logical_not());
    let log_all = sim.logsumexp([1i64].as_slice(), false);
    let log_pos = sim
        .masked_fill(&pos.logical_not(), f64::NEG_INFINITY)
        .logsumexp([1i64].as_slice(), false);
    let has = pos.any_dim(1, false);
    let per =
        (log_all - log_pos).where_self(&has, &Tensor::zeros([n], (Kind::Float, desc.device())));
    per.sum(Kind::Float) / has.to_kind(Kind::Float).sum(Kind::Float).clamp_min(1.0)
}
