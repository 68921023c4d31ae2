//! # epirank-retrieval
//!
//! Retrieval metrics for epirank as pure functions (paper Sec. 5.1,
//! Appendices D and E): `R@K`, per-query AP and mAP over the full ranking,
//! same-category-only mAP, per-category tables, `R@1` by overlap-score
//! bins, PR-curve points, and the merge of a reranked top-K into the global
//! ranking.
//!
//! ## Shapes and conventions
//!
//! - Descriptors: row-major `&[f32]`, `N×D` with `dim = D`, L2-normalised;
//!   similarity = dot product ([`kernel`] states the exact arithmetic).
//! - Labels: `&[u32]` instance ids, one per item; optional `&[u32]`
//!   category ids.
//! - A ranking for one query: gallery indices (`u32`), best first.
//! - Protocol: every query is evaluated against the rest of its split, the
//!   query itself excluded; positives share the query's instance id.
//! - Ties: equal similarity → lower gallery index ranks first, in the fast
//!   path and in [`rank_by_scores`] alike.
//! - Queries with no positive are excluded from every metric;
//!   [`Metrics::n_excluded`] says how many.
//! - Values are fractions in `[0, 1]`; the CLI multiplies by 100.
//!
//! Everything is computed from [`QueryRanks`] (the 1-based ranks of each
//! query's positives), which the fast path obtains without sorting: one
//! blocked similarity pass and one counting pass per positive. 90,000 ×
//! 90,000 descriptors of dimension 128 take well under a minute on 2 cores;
//! `cargo bench -p epirank-retrieval --bench map -- --n 90000` measures it.
//!
//! Data comes in as descriptors (a [`store`] written by `epirank-train`'s
//! extraction), rankings (ranking files, or a reranked top-K) and labels
//! from manifests; [`Metrics`] go out as `metrics.json`
//! ([`Metrics::to_json`]) and the tables of the CLI and the experiments.

#![warn(missing_docs)]

pub mod error;
pub mod kernel;
pub mod knn;
pub mod merge;
pub mod metrics;
pub mod ranks;
pub mod store;

pub use error::{Result, RetrievalError};
pub use kernel::{dot, similarity_matrix, Kernel};
pub use knn::PackedGallery;
pub use merge::{merge_reranked, merge_reranked_scored, rank_by_scores};
pub use metrics::{
    average_precision, per_category, pr_curve, r_at_1_by_overlap, BinRecall, CategoryMetrics,
    Metrics, OverlapBins, OverlapRecall, PrPoint, DEFAULT_KS, DEFAULT_OVERLAP_BINS,
    DEFAULT_OVERLAP_MAX, DEFAULT_OVERLAP_MIN,
};
pub use ranks::{descriptor_ranks, descriptor_ranks_split, ranking_ranks, QueryRanks};

/// `R@K` (for each `K` in `ks`) and mAP of descriptors in the
/// self-evaluation protocol (each of the `N` items queries the other
/// `N − 1`). `desc` is `N×D` row-major, `labels` has `N` instance ids.
///
/// Errors: mismatched lengths, `dim == 0`, non-finite descriptors,
/// `K = 0`, no query with a positive.
pub fn evaluate_descriptors(
    desc: &[f32],
    dim: usize,
    labels: &[u32],
    ks: &[usize],
) -> Result<Metrics> {
    if ks.contains(&0) {
        return Err(RetrievalError::ZeroK);
    }
    Metrics::from_ranks(&descriptor_ranks(desc, dim, labels, None)?, ks)
}

/// [`evaluate_descriptors`] for a separate query set (`Q×D`,
/// `query_labels`) and gallery (`G×D`, `gallery_labels`); nothing is
/// excluded from the gallery.
pub fn evaluate_descriptors_split(
    queries: &[f32],
    query_labels: &[u32],
    gallery: &[f32],
    gallery_labels: &[u32],
    dim: usize,
    ks: &[usize],
) -> Result<Metrics> {
    if ks.contains(&0) {
        return Err(RetrievalError::ZeroK);
    }
    let ranks = descriptor_ranks_split(queries, gallery, dim, query_labels, gallery_labels, None)?;
    Metrics::from_ranks(&ranks, ks)
}

/// `R@K` and mAP of explicit, possibly partial, rankings in the
/// self-evaluation protocol; see [`ranking_ranks`] for how missing items
/// and the query itself are handled.
pub fn evaluate_rankings<R: AsRef<[u32]> + Sync>(
    rankings: &[R],
    labels: &[u32],
    ks: &[usize],
) -> Result<Metrics> {
    if ks.contains(&0) {
        return Err(RetrievalError::ZeroK);
    }
    Metrics::from_ranks(&ranking_ranks(rankings, labels, None)?, ks)
}

/// Same-category-only metrics (Appendix D): each query's ranking is
/// restricted to the gallery items of its own category before `R@K` and mAP
/// are computed. `categories` has `N` category ids.
pub fn same_category_metrics(
    desc: &[f32],
    dim: usize,
    labels: &[u32],
    categories: &[u32],
    ks: &[usize],
) -> Result<Metrics> {
    if ks.contains(&0) {
        return Err(RetrievalError::ZeroK);
    }
    Metrics::from_ranks(&descriptor_ranks(desc, dim, labels, Some(categories))?, ks)
}
