//! Metrics computed from positive ranks ([`QueryRanks`]): `R@K`, AP/mAP,
//! PR-curve points, per-category tables and `R@1` by overlap-score bins.
//!
//! All values are **fractions in `[0, 1]`** (the CLI multiplies by 100 for
//! display). Accumulation is in `f64`. Queries without a positive are
//! excluded from every metric and counted in `n_excluded`.

use crate::error::{Result, RetrievalError};
use crate::ranks::QueryRanks;
use serde::Serialize;
use std::collections::BTreeMap;

/// The paper's default `R@K` cut-offs (Tables 1–3).
pub const DEFAULT_KS: [usize; 3] = [1, 10, 50];
/// Default lower edge of the overlap-score bins (Appendix E).
pub const DEFAULT_OVERLAP_MIN: f64 = 0.2;
/// Default upper edge of the overlap-score bins (Appendix E).
pub const DEFAULT_OVERLAP_MAX: f64 = 0.8;
/// Default number of uniform overlap-score bins (Appendix E).
pub const DEFAULT_OVERLAP_BINS: usize = 10;

/// Aggregate retrieval metrics over the evaluated queries.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    /// `(K, R@K)` in the order the cut-offs were requested; `R@K` is the
    /// fraction of evaluated queries with at least one positive among their
    /// first `K` results, in `[0, 1]`.
    pub r_at_k: Vec<(usize, f64)>,
    /// Mean over evaluated queries of the average precision over the full
    /// ranking, in `[0, 1]`.
    pub map: f64,
    /// Number of evaluated queries (those with ≥ 1 positive).
    pub n_queries: usize,
    /// Number of queries excluded because they have no positive.
    pub n_excluded: usize,
    /// Total number of positives over the evaluated queries.
    pub n_positives: usize,
}

impl Metrics {
    /// The `metrics.json` form (a stable interface): `"R@K"` for each
    /// cut-off and `"mAP"` in percent, plus `n_queries` and `n_excluded`.
    pub fn to_json(&self) -> serde_json::Value {
        let mut o = serde_json::Map::new();
        for &(k, r) in &self.r_at_k {
            o.insert(format!("R@{k}"), serde_json::json!(100.0 * r));
        }
        o.insert("mAP".into(), serde_json::json!(100.0 * self.map));
        o.insert("n_queries".into(), serde_json::json!(self.n_queries));
        o.insert("n_excluded".into(), serde_json::json!(self.n_excluded));
        serde_json::Value::Object(o)
    }

    /// `R@K` for cut-off `k`, if it was requested.
    pub fn recall_at(&self, k: usize) -> Option<f64> {
        self.r_at_k.iter().find(|(kk, _)| *kk == k).map(|&(_, r)| r)
    }

    /// Aggregates per-query positive ranks.
    ///
    /// Errors: a `K = 0` in `ks`; no query with a positive
    /// ([`RetrievalError::NoEvaluableQueries`]).
    pub fn from_ranks(ranks: &[QueryRanks], ks: &[usize]) -> Result<Metrics> {
        check_ks(ks)?;
        let mut hits = vec![0usize; ks.len()];
        let mut ap_sum = 0.0f64;
        let mut n_queries = 0usize;
        let mut n_positives = 0usize;
        for r in ranks.iter().filter(|r| !r.is_excluded()) {
            n_queries += 1;
            n_positives += r.n_positives();
            ap_sum += average_precision(r);
            let first = r.positive_ranks[0] as usize;
            for (h, &k) in hits.iter_mut().zip(ks) {
                *h += usize::from(first <= k);
            }
        }
        let n_excluded = ranks.len() - n_queries;
        if n_queries == 0 {
            return Err(RetrievalError::NoEvaluableQueries { n_excluded });
        }
        let nq = n_queries as f64;
        Ok(Metrics {
            r_at_k: ks
                .iter()
                .zip(&hits)
                .map(|(&k, &h)| (k, h as f64 / nq))
                .collect(),
            map: ap_sum / nq,
            n_queries,
            n_excluded,
            n_positives,
        })
    }
}

fn check_ks(ks: &[usize]) -> Result<()> {
    if ks.contains(&0) {
        Err(RetrievalError::ZeroK)
    } else {
        Ok(())
    }
}

/// Average precision of one query over its full ranking:
/// `AP = (1/P) Σ_{i=1..P} i / rank_i`, the mean over the `P` positives of the
/// precision at each positive's rank (`rank_i` ascending, 1-based).
/// Returns 0 for a query without positives (which metrics exclude anyway).
pub fn average_precision(ranks: &QueryRanks) -> f64 {
    let p = ranks.n_positives();
    if p == 0 {
        return 0.0;
    }
    let sum: f64 = ranks
        .positive_ranks
        .iter()
        .enumerate()
        .map(|(i, &r)| (i + 1) as f64 / f64::from(r))
        .sum();
    sum / p as f64
}

/// One point of a precision–recall curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PrPoint {
    /// Recall `i / P` after the `i`-th positive, in `(0, 1]`.
    pub recall: f64,
    /// Precision `i / rank_i` at the `i`-th positive, in `(0, 1]`.
    pub precision: f64,
}

/// PR-curve points of one query: one `(recall, precision)` at each
/// positive, in rank order. Empty for a query without positives. The mean
/// of the precisions is [`average_precision`].
pub fn pr_curve(ranks: &QueryRanks) -> Vec<PrPoint> {
    let p = ranks.n_positives() as f64;
    ranks
        .positive_ranks
        .iter()
        .enumerate()
        .map(|(i, &r)| PrPoint {
            recall: (i + 1) as f64 / p,
            precision: (i + 1) as f64 / f64::from(r),
        })
        .collect()
}

/// Metrics of the queries of one category.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CategoryMetrics {
    /// Category id of the queries.
    pub category: u32,
    /// Number of queries of this category (evaluated + excluded).
    pub n_total: usize,
    /// Metrics over this category's queries; `None` when all of them were
    /// excluded (no positives).
    pub metrics: Option<Metrics>,
}

/// Per-category table: `R@K` and mAP over the queries of each query
/// category, sorted by category id.
///
/// `query_categories[i]` is the category of the query of `ranks[i]`
/// (same length as `ranks`). Note that ranks are whatever `ranks` holds:
/// full-gallery ranks give the paper's per-category breakdown, ranks from a
/// same-category restriction give Appendix D's per-category numbers.
pub fn per_category(
    ranks: &[QueryRanks],
    query_categories: &[u32],
    ks: &[usize],
) -> Result<Vec<CategoryMetrics>> {
    check_ks(ks)?;
    if ranks.len() != query_categories.len() {
        return Err(RetrievalError::LengthMismatch {
            what: "query categories",
            expected: ranks.len(),
            got: query_categories.len(),
        });
    }
    let mut groups: BTreeMap<u32, Vec<QueryRanks>> = BTreeMap::new();
    for (r, &c) in ranks.iter().zip(query_categories) {
        groups.entry(c).or_default().push(r.clone());
    }
    groups
        .into_iter()
        .map(|(category, group)| {
            let metrics = match Metrics::from_ranks(&group, ks) {
                Ok(m) => Some(m),
                Err(RetrievalError::NoEvaluableQueries { .. }) => None,
                Err(e) => return Err(e),
            };
            Ok(CategoryMetrics {
                category,
                n_total: group.len(),
                metrics,
            })
        })
        .collect()
}

/// Bin edges for overlap scores: bin `i` is `[edges[i], edges[i+1])`, the
/// last bin closed `[edges[n-1], edges[n]]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OverlapBins {
    edges: Vec<f64>,
}

impl OverlapBins {
    /// Bins with explicit edges (at least two, finite, strictly increasing).
    pub fn new(edges: Vec<f64>) -> Result<Self> {
        let ok = edges.len() >= 2
            && edges.iter().all(|e| e.is_finite())
            && edges.windows(2).all(|w| w[0] < w[1]);
        if ok {
            Ok(OverlapBins { edges })
        } else {
            Err(RetrievalError::BadBinEdges { got: edges })
        }
    }

    /// `n` uniform bins over `[lo, hi]`; edge `i` is `lo + (hi − lo)·i/n`
    /// (the last edge is exactly `hi`).
    pub fn uniform(lo: f64, hi: f64, n: usize) -> Result<Self> {
        let edges = (0..=n)
            .map(|i| {
                if i == n {
                    hi
                } else {
                    lo + (hi - lo) * i as f64 / n as f64
                }
            })
            .collect();
        Self::new(edges)
    }

    /// The edges.
    pub fn edges(&self) -> &[f64] {
        &self.edges
    }

    /// Bin of `x`: `Ok(i)` inside, `Err(Ordering::Less)` below the first
    /// edge, `Err(Ordering::Greater)` above the last. Assignment compares
    /// against the stored edges, so it agrees with the reported edges.
    fn locate(&self, x: f64) -> std::result::Result<usize, std::cmp::Ordering> {
        let n = self.edges.len() - 1;
        if x < self.edges[0] {
            Err(std::cmp::Ordering::Less)
        } else if x > self.edges[n] {
            Err(std::cmp::Ordering::Greater)
        } else {
            // Number of edges ≤ x, minus one, capped to the last bin.
            Ok((self.edges.partition_point(|&e| e <= x) - 1).min(n - 1))
        }
    }
}

impl Default for OverlapBins {
    /// Appendix E: 10 uniform bins over `[0.2, 0.8]`.
    fn default() -> Self {
        let step = (DEFAULT_OVERLAP_MAX - DEFAULT_OVERLAP_MIN) / DEFAULT_OVERLAP_BINS as f64;
        let edges = (0..=DEFAULT_OVERLAP_BINS)
            .map(|i| {
                if i == DEFAULT_OVERLAP_BINS {
                    DEFAULT_OVERLAP_MAX
                } else {
                    DEFAULT_OVERLAP_MIN + step * i as f64
                }
            })
            .collect();
        OverlapBins { edges }
    }
}

/// `R@1` of the queries falling in one range of overlap scores.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BinRecall {
    /// Lower edge (`-inf` for the below-range group).
    pub lo: f64,
    /// Upper edge (`+inf` for the above-range group).
    pub hi: f64,
    /// Evaluated queries in this range.
    pub n_queries: usize,
    /// `R@1` in `[0, 1]`; `None` when the range holds no evaluated query.
    pub r_at_1: Option<f64>,
}

/// `R@1` by overlap-score bin (Appendix E).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OverlapRecall {
    /// One entry per bin, in edge order.
    pub bins: Vec<BinRecall>,
    /// Queries scoring below the first edge.
    pub below: BinRecall,
    /// Queries scoring above the last edge.
    pub above: BinRecall,
    /// Queries excluded because they have no positive (not in any bin).
    pub n_excluded: usize,
}

/// `R@1` per overlap-score bin: `scores[i]` (in `[0, 1]`, e.g. the
/// overlap between query `ranks[i]` and its positives) assigns the query to
/// a bin; queries outside the edges are counted in `below` / `above`.
///
/// Errors: `scores.len() != ranks.len()`, a non-finite score.
pub fn r_at_1_by_overlap(
    ranks: &[QueryRanks],
    scores: &[f64],
    bins: &OverlapBins,
) -> Result<OverlapRecall> {
    if ranks.len() != scores.len() {
        return Err(RetrievalError::LengthMismatch {
            what: "overlap scores",
            expected: ranks.len(),
            got: scores.len(),
        });
    }
    if let Some(index) = scores.iter().position(|s| !s.is_finite()) {
        return Err(RetrievalError::NonFiniteScore {
            what: "overlap scores",
            index,
        });
    }
    let nb = bins.edges.len() - 1;
    // (evaluated, hits) per bin, then below, then above.
    let mut tally = vec![(0usize, 0usize); nb + 2];
    let mut n_excluded = 0usize;
    for (r, &s) in ranks.iter().zip(scores) {
        if r.is_excluded() {
            n_excluded += 1;
            continue;
        }
        let slot = match bins.locate(s) {
            Ok(i) => i,
            Err(std::cmp::Ordering::Less) => nb,
            Err(_) => nb + 1,
        };
        tally[slot].0 += 1;
        tally[slot].1 += usize::from(r.positive_ranks[0] == 1);
    }
    let make = |lo: f64, hi: f64, (n, h): (usize, usize)| BinRecall {
        lo,
        hi,
        n_queries: n,
        r_at_1: (n > 0).then(|| h as f64 / n as f64),
    };
    let e = &bins.edges;
    Ok(OverlapRecall {
        bins: (0..nb).map(|i| make(e[i], e[i + 1], tally[i])).collect(),
        below: make(f64::NEG_INFINITY, e[0], tally[nb]),
        above: make(e[nb], f64::INFINITY, tally[nb + 1]),
        n_excluded,
    })
}
