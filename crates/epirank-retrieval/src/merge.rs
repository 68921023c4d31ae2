//! Turning scores into rankings, and merging a reranked top-K back into the
//! global ranking (paper Sec. 5.1: the RRT reranks the global top-K; the
//! evaluation needs the full ranking).

use crate::error::{Result, RetrievalError};
use std::collections::HashSet;

/// Full ranking of gallery items by decreasing score: **equal score →
/// lower gallery index first** (the crate-wide tie rule). `exclude` (e.g.
/// the query itself) is left out.
///
/// Errors: a NaN/inf score, more than `u32::MAX` items.
pub fn rank_by_scores(scores: &[f32], exclude: Option<u32>) -> Result<Vec<u32>> {
    if u32::try_from(scores.len()).is_err() {
        return Err(RetrievalError::TooManyItems { n: scores.len() });
    }
    if let Some(index) = scores.iter().position(|s| !s.is_finite()) {
        return Err(RetrievalError::NonFiniteScore {
            what: "scores",
            index,
        });
    }
    let mut order: Vec<u32> = (0..scores.len() as u32)
        .filter(|&j| Some(j) != exclude)
        .collect();
    // Stable sort by decreasing score keeps ascending index among ties.
    order.sort_by(|&a, &b| scores[b as usize].total_cmp(&scores[a as usize]));
    Ok(order)
}

/// Merges a reranked top-K into the global ranking: the reranked items
/// first, in the given order, then every other item of `global` in its
/// global order. The result is a permutation of `global`.
///
/// `reranked` may hold any subset of `global` (normally its first `K`).
/// Errors: a reranked item missing from `global`, or listed twice.
pub fn merge_reranked(global: &[u32], reranked: &[u32]) -> Result<Vec<u32>> {
    let global_set: HashSet<u32> = global.iter().copied().collect();
    let mut taken: HashSet<u32> = HashSet::with_capacity(reranked.len());
    for &j in reranked {
        if !global_set.contains(&j) {
            return Err(RetrievalError::RerankedNotInGlobal { index: j });
        }
        if !taken.insert(j) {
            return Err(RetrievalError::DuplicateReranked { index: j });
        }
    }
    let mut out = Vec::with_capacity(global.len());
    out.extend_from_slice(reranked);
    out.extend(global.iter().copied().filter(|j| !taken.contains(j)));
    Ok(out)
}

/// [`merge_reranked`] for reranked items given with new scores
/// `(gallery index, score)`: they are ordered by decreasing new score;
/// **equal new scores keep their global order** (the item ranked higher by
/// the global ranking stays first), then the rest of `global` follows.
///
/// Errors: those of [`merge_reranked`], and a non-finite score.
pub fn merge_reranked_scored(global: &[u32], reranked: &[(u32, f32)]) -> Result<Vec<u32>> {
    if let Some(index) = reranked.iter().position(|(_, s)| !s.is_finite()) {
        return Err(RetrievalError::NonFiniteScore {
            what: "reranked scores",
            index,
        });
    }
    let position: std::collections::HashMap<u32, usize> =
        global.iter().enumerate().map(|(i, &j)| (j, i)).collect();
    let mut items: Vec<(u32, f32, usize)> = Vec::with_capacity(reranked.len());
    for &(j, s) in reranked {
        let Some(&pos) = position.get(&j) else {
            return Err(RetrievalError::RerankedNotInGlobal { index: j });
        };
        items.push((j, s, pos));
    }
    items.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.2.cmp(&b.2)));
    let order: Vec<u32> = items.into_iter().map(|(j, _, _)| j).collect();
    merge_reranked(global, &order)
}
