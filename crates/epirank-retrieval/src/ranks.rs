//! Ranks of the positives of each query — the one quantity every metric in
//! this crate is computed from.
//!
//! # Conventions
//!
//! - **Gallery.** In the self-evaluation protocol (paper Sec. 5.1) every
//!   image is a query against all *other* images of its split: the gallery
//!   of query `q` is `{0..N} \ {q}`, so a full ranking has `N − 1` entries.
//!   The split variants ([`descriptor_ranks_split`]) use a separate gallery
//!   and exclude nothing.
//! - **Positives.** Gallery item `j` is a positive of query `q` iff it has
//!   the same instance id.
//! - **Same-category restriction** (paper Appendix D). When categories are
//!   given, the gallery of `q` is restricted to items with `q`'s category;
//!   ranks are positions in that restricted ranking, and positives are the
//!   same-instance items *inside* it (a same-instance item labelled with
//!   another category — an inconsistent labelling — is not in the gallery).
//! - **Order and ties.** Items are ranked by decreasing similarity
//!   (dot product); **equal similarity → lower gallery index ranks first.**
//!   The rank of a positive `p` is therefore
//!   `1 + #{ j in gallery : s_j > s_p, or s_j == s_p and j < p }`.
//!   Ranks are 1-based.
//! - **Exclusion.** A query with no positive in its gallery has an empty
//!   [`QueryRanks::positive_ranks`]; every metric excludes such queries and
//!   reports how many it excluded.

use crate::error::{Result, RetrievalError};
use crate::kernel::{block_sims, check_descriptors, pack_panels, Kernel, MR, NR};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::HashMap;

/// Queries per parallel task of the fast path (a multiple of the micro-tile
/// height). Small enough for load balance, large enough that re-streaming
/// the gallery per task is negligible next to the arithmetic.
const QUERY_TILES_PER_TASK: usize = 16;
/// Bytes of packed gallery kept hot in the per-core L2 cache while every
/// query tile of a task passes over it.
const GALLERY_BLOCK_BYTES: usize = 192 * 1024;

/// Ranks of one query's positives in its (full) ranking.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct QueryRanks {
    /// Index of the query (row of the query set).
    pub query: usize,
    /// Number of items in this query's gallery (the length of its full
    /// ranking): `N − 1` in self-evaluation, fewer under a category
    /// restriction.
    pub gallery_size: usize,
    /// 1-based ranks of all positives, strictly increasing. Empty when the
    /// query has no positive (the query is then excluded from metrics).
    pub positive_ranks: Vec<u32>,
}

impl QueryRanks {
    /// Number of positives of this query.
    pub fn n_positives(&self) -> usize {
        self.positive_ranks.len()
    }

    /// Whether the query has no positive and is excluded from metrics.
    pub fn is_excluded(&self) -> bool {
        self.positive_ranks.is_empty()
    }
}

fn check_len(what: &'static str, expected: usize, got: usize) -> Result<()> {
    if expected == got {
        Ok(())
    } else {
        Err(RetrievalError::LengthMismatch {
            what,
            expected,
            got,
        })
    }
}

/// Gallery indices grouped by a label, each list ascending.
fn group_by(labels: &[u32]) -> HashMap<u32, Vec<u32>> {
    let mut map: HashMap<u32, Vec<u32>> = HashMap::new();
    for (j, &l) in labels.iter().enumerate() {
        // `j < u32::MAX` is checked by the callers (TooManyItems).
        map.entry(l).or_default().push(j as u32);
    }
    map
}

/// Per-query positives and gallery sizes, shared by every fast path.
struct Targets {
    /// Positives of each query (gallery indices, ascending).
    positives: Vec<Vec<u32>>,
    /// Gallery size of each query.
    gallery_size: Vec<usize>,
}

fn targets(
    q_inst: &[u32],
    g_inst: &[u32],
    cats: Option<(&[u32], &[u32])>,
    self_mode: bool,
) -> Targets {
    let by_inst = group_by(g_inst);
    let cat_sizes: Option<HashMap<u32, usize>> = cats.map(|(_, gc)| {
        let mut m = HashMap::new();
        for &c in gc {
            *m.entry(c).or_insert(0usize) += 1;
        }
        m
    });
    let mut positives = Vec::with_capacity(q_inst.len());
    let mut gallery_size = Vec::with_capacity(q_inst.len());
    let self_count = usize::from(self_mode);
    for (q, inst) in q_inst.iter().enumerate() {
        let list = by_inst.get(inst).map(Vec::as_slice).unwrap_or(&[]);
        let keep = |&&j: &&u32| {
            (!self_mode || j as usize != q) && cats.is_none_or(|(qc, gc)| gc[j as usize] == qc[q])
        };
        positives.push(list.iter().filter(keep).copied().collect());
        let size = match (cats, &cat_sizes) {
            (Some((qc, _)), Some(sizes)) => sizes.get(&qc[q]).copied().unwrap_or(0),
            _ => g_inst.len(),
        };
        gallery_size.push(size.saturating_sub(self_count));
    }
    Targets {
        positives,
        gallery_size,
    }
}

/// Counts `row[..split]` values `>= t` plus `row[split..]` values `> t`:
/// the items beating a positive of score `t` whose index sits at `split`.
#[inline]
fn count_beating(row: &[f32], split: usize, t: f32) -> u32 {
    let (lo, hi) = row.split_at(split);
    let ge: u32 = lo.iter().map(|&s| u32::from(s >= t)).sum();
    let gt: u32 = hi.iter().map(|&s| u32::from(s > t)).sum();
    ge + gt
}

/// [`count_beating`] restricted to items whose category equals `c`.
#[inline]
fn count_beating_cat(row: &[f32], cats: &[u32], split: usize, t: f32, c: u32) -> u32 {
    let (lo, hi) = row.split_at(split);
    let (clo, chi) = cats.split_at(split);
    let ge: u32 = lo
        .iter()
        .zip(clo)
        .map(|(&s, &k)| u32::from(s >= t) & u32::from(k == c))
        .sum();
    let gt: u32 = hi
        .iter()
        .zip(chi)
        .map(|(&s, &k)| u32::from(s > t) & u32::from(k == c))
        .sum();
    ge + gt
}

/// Does item (score `s`, index `j`) beat item (score `t`, index `p`)?
#[inline]
fn beats(s: f32, j: usize, t: f32, p: usize) -> bool {
    s > t || (s == t && j < p)
}

struct FastInput<'a> {
    queries: &'a [f32],
    gallery: &'a [f32],
    dim: usize,
    nq: usize,
    ng: usize,
    cats: Option<(&'a [u32], &'a [u32])>,
    self_mode: bool,
}

/// The fast path: blocked similarities, then one counting pass per positive.
fn fast_ranks(input: &FastInput<'_>, t: &Targets) -> Vec<QueryRanks> {
    let FastInput {
        queries,
        gallery,
        dim,
        nq,
        ng,
        cats,
        self_mode,
    } = *input;
    let kernel = Kernel::detect();
    let gpack = pack_panels(gallery, ng, dim, NR);
    let panels_per_block = (GALLERY_BLOCK_BYTES / (dim * NR * std::mem::size_of::<f32>())).max(1);
    let block_items = panels_per_block * NR;
    let task_queries = QUERY_TILES_PER_TASK * MR;
    let n_tasks = nq.div_ceil(task_queries);

    let per_task: Vec<Vec<QueryRanks>> = (0..n_tasks)
        .into_par_iter()
        .map(|task| {
            let q0 = task * task_queries;
            let q1 = (q0 + task_queries).min(nq);
            // Thresholds: score and index of every positive of every query.
            let mut pos_off = Vec::with_capacity(q1 - q0 + 1);
            let mut pos_idx: Vec<u32> = Vec::new();
            let mut pos_score: Vec<f32> = Vec::new();
            pos_off.push(0usize);
            for q in q0..q1 {
                let qrow = &queries[q * dim..(q + 1) * dim];
                for &p in &t.positives[q] {
                    let p = p as usize;
                    pos_idx.push(p as u32);
                    pos_score.push(kernel.dot(qrow, &gallery[p * dim..(p + 1) * dim]));
                }
                pos_off.push(pos_idx.len());
            }
            let mut counts = vec![0u32; pos_idx.len()];
            let any_positive = !pos_idx.is_empty();

            if any_positive {
                let tiles: Vec<(usize, Vec<f32>)> = (q0..q1)
                    .step_by(MR)
                    .map(|a| {
                        let b = (a + MR).min(q1);
                        (a, pack_panels(&queries[a * dim..b * dim], b - a, dim, MR))
                    })
                    .collect();
                let mut strip = vec![0.0f32; MR * block_items];
                for g0 in (0..ng).step_by(block_items) {
                    let g1 = (g0 + block_items).min(ng);
                    let len = g1 - g0;
                    let gp = &gpack[(g0 / NR) * dim * NR..g1.div_ceil(NR) * dim * NR];
                    let gcats = cats.map(|(_, gc)| &gc[g0..g1]);
                    for (a, qpack) in &tiles {
                        let a = *a;
                        let rows = (q1 - a).min(MR);
                        let has_pos = (a..a + rows).any(|q| pos_off[q + 1 - q0] > pos_off[q - q0]);
                        if !has_pos {
                            continue;
                        }
                        block_sims(kernel, qpack, gp, dim, &mut strip, block_items);
                        for i in 0..rows {
                            let q = a + i;
                            let row = &strip[i * block_items..i * block_items + len];
                            let (s, e) = (pos_off[q - q0], pos_off[q + 1 - q0]);
                            for k in s..e {
                                let split = (pos_idx[k] as usize).clamp(g0, g1) - g0;
                                counts[k] += match (gcats, cats) {
                                    (Some(gc), Some((qc, _))) => {
                                        count_beating_cat(row, gc, split, pos_score[k], qc[q])
                                    }
                                    _ => count_beating(row, split, pos_score[k]),
                                };
                            }
                        }
                    }
                }
            }

            (q0..q1)
                .map(|q| {
                    let (s, e) = (pos_off[q - q0], pos_off[q + 1 - q0]);
                    if self_mode && e > s {
                        // The query itself was counted like any gallery item
                        // (it has its own category); take it back out.
                        let qrow = &queries[q * dim..(q + 1) * dim];
                        let self_score = kernel.dot(qrow, qrow);
                        for k in s..e {
                            if beats(self_score, q, pos_score[k], pos_idx[k] as usize) {
                                // Bit-identical scores (kernel contract)
                                // guarantee it was counted; saturate anyway.
                                counts[k] = counts[k].saturating_sub(1);
                            }
                        }
                    }
                    let mut positive_ranks: Vec<u32> =
                        counts[s..e].iter().map(|&c| c + 1).collect();
                    positive_ranks.sort_unstable();
                    QueryRanks {
                        query: q,
                        gallery_size: t.gallery_size[q],
                        positive_ranks,
                    }
                })
                .collect()
        })
        .collect();
    per_task.into_iter().flatten().collect()
}

/// Positive ranks of every query in the self-evaluation protocol, from
/// descriptors, **without sorting** (the fast path).
///
/// - `desc`: row-major `N×D` (`dim = D`), expected L2-normalised;
///   similarity is the dot product (normalisation is not checked).
/// - `labels`: `N` instance ids.
/// - `same_category`: `Some(N category ids)` restricts each query's gallery
///   to its own category (Appendix D); `None` uses all `N − 1` items.
///
/// Cost: `N²·D` multiply-adds (blocked, parallel over query blocks) plus one
/// pass over the similarities per positive. Ties and exclusion follow the
/// module conventions exactly. Returns one entry per query, in query order.
pub fn descriptor_ranks(
    desc: &[f32],
    dim: usize,
    labels: &[u32],
    same_category: Option<&[u32]>,
) -> Result<Vec<QueryRanks>> {
    let n = check_descriptors("descriptors", desc, dim)?;
    check_len("labels", n, labels.len())?;
    if let Some(c) = same_category {
        check_len("categories", n, c.len())?;
    }
    let cats = same_category.map(|c| (c, c));
    let t = targets(labels, labels, cats, true);
    let input = FastInput {
        queries: desc,
        gallery: desc,
        dim,
        nq: n,
        ng: n,
        cats,
        self_mode: true,
    };
    Ok(fast_ranks(&input, &t))
}

/// Like [`descriptor_ranks`] for a separate query set and gallery: nothing
/// is excluded from the gallery (a query's own image is expected not to be
/// in it).
///
/// - `queries`: `Q×D`, `gallery`: `G×D`, both row-major.
/// - `query_labels` (`Q`), `gallery_labels` (`G`): instance ids.
/// - `same_category`: `Some((Q query categories, G gallery categories))`
///   restricts each query's gallery to its category.
pub fn descriptor_ranks_split(
    queries: &[f32],
    gallery: &[f32],
    dim: usize,
    query_labels: &[u32],
    gallery_labels: &[u32],
    same_category: Option<(&[u32], &[u32])>,
) -> Result<Vec<QueryRanks>> {
    let nq = check_descriptors("query descriptors", queries, dim)?;
    let ng = check_descriptors("gallery descriptors", gallery, dim)?;
    check_len("query labels", nq, query_labels.len())?;
    check_len("gallery labels", ng, gallery_labels.len())?;
    if let Some((qc, gc)) = same_category {
        check_len("query categories", nq, qc.len())?;
        check_len("gallery categories", ng, gc.len())?;
    }
    let t = targets(query_labels, gallery_labels, same_category, false);
    let input = FastInput {
        queries,
        gallery,
        dim,
        nq,
        ng,
        cats: same_category,
        self_mode: false,
    };
    Ok(fast_ranks(&input, &t))
}

/// Positive ranks of every query from explicit, possibly partial rankings
/// (self-evaluation protocol: the gallery is the same `N` items).
///
/// - `rankings[q]`: gallery indices for query `q`, best first. It may be
///   partial (e.g. a reranked top-K): **items missing from it count as
///   ranked after all listed ones, in increasing gallery-index order.** The
///   query itself, if listed, is ignored (it does not take a position).
///   Under a category restriction, listed items of another category are
///   ignored likewise.
/// - `labels`: `N` instance ids; `same_category`: optional `N` category ids
///   (see [`descriptor_ranks`]).
///
/// Errors: `rankings.len() != N`, an index `≥ N`, an index listed twice.
pub fn ranking_ranks<R: AsRef<[u32]> + Sync>(
    rankings: &[R],
    labels: &[u32],
    same_category: Option<&[u32]>,
) -> Result<Vec<QueryRanks>> {
    let n = labels.len();
    if u32::try_from(n).is_err() {
        return Err(RetrievalError::TooManyItems { n });
    }
    check_len("rankings", n, rankings.len())?;
    if let Some(c) = same_category {
        check_len("categories", n, c.len())?;
    }
    let cats = same_category.map(|c| (c, c));
    let t = targets(labels, labels, cats, true);
    let by_cat = same_category.map(group_by);

    rankings
        .par_iter()
        .enumerate()
        .map_init(
            || vec![usize::MAX; n],
            |seen, (q, ranking)| {
                let eligible = |j: usize| j != q && same_category.is_none_or(|c| c[j] == c[q]);
                let mut listed: Vec<u32> = Vec::new();
                let mut positive_ranks = Vec::with_capacity(t.positives[q].len());
                for &j in ranking.as_ref() {
                    let ju = j as usize;
                    if ju >= n {
                        return Err(RetrievalError::IndexOutOfRange {
                            query: q,
                            index: j,
                            gallery_size: n,
                        });
                    }
                    if seen[ju] == q {
                        return Err(RetrievalError::DuplicateIndex { query: q, index: j });
                    }
                    seen[ju] = q;
                    if !eligible(ju) {
                        continue;
                    }
                    listed.push(j);
                    if labels[ju] == labels[q] {
                        positive_ranks.push(listed.len() as u32);
                    }
                }
                let missing: Vec<u32> = t.positives[q]
                    .iter()
                    .copied()
                    .filter(|&p| seen[p as usize] != q)
                    .collect();
                if !missing.is_empty() {
                    listed.sort_unstable();
                    let base = listed.len();
                    let peers = by_cat
                        .as_ref()
                        .and_then(|m| same_category.and_then(|c| m.get(&c[q])));
                    for p in missing {
                        // Eligible items with a lower index than p …
                        let below = match peers {
                            Some(list) => list.partition_point(|&j| j < p),
                            None => p as usize,
                        } - usize::from(q < p as usize);
                        // … minus those already listed.
                        let listed_below = listed.partition_point(|&j| j < p);
                        positive_ranks.push((base + 1 + below - listed_below) as u32);
                    }
                }
                positive_ranks.sort_unstable();
                Ok(QueryRanks {
                    query: q,
                    gallery_size: t.gallery_size[q],
                    positive_ranks,
                })
            },
        )
        .collect()
}
