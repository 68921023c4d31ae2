//! Approximate global search for large collections: an HNSW graph
//! (Malkov & Yashunin) over the index's global descriptors, built in memory
//! by the `instant-distance` crate — pure Rust (no C++ toolchain, unlike
//! `usearch`), few dependencies (unlike `hnsw_rs`), seeded and parallel.
//! The candidates it returns are rescored with the exact cosine and ranked
//! by the crate-wide tie rule, so only *which* items come back is
//! approximate; `epirank bench knn` measures its recall against exact search.

use instant_distance::{Builder, HnswMap, Point, Search};

/// A global descriptor as an HNSW point: distance `1 − cos` (descriptors
/// are L2-normalised).
#[derive(Clone)]
struct Desc(Vec<f32>);

impl Point for Desc {
    fn distance(&self, other: &Self) -> f32 {
        1.0 - fast_dot(&self.0, &other.0)
    }
}

/// A dot product with eight independent accumulators, which the compiler
/// vectorises: the graph's distance, called millions of times while
/// building. (Only which candidates come back depends on it; they are
/// rescored with the evaluation's own arithmetic.)
fn fast_dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Build and search parameters.
#[derive(Debug, Clone, Copy)]
pub struct AnnParams {
    /// Candidates kept while building (`efConstruction`).
    pub ef_construction: usize,
    /// Candidates kept while searching (`ef`); at least the results asked for.
    pub ef_search: usize,
    pub seed: u64,
}

impl Default for AnnParams {
    fn default() -> Self {
        Self {
            ef_construction: 200,
            ef_search: 200,
            seed: 0,
        }
    }
}

/// An HNSW graph over `n` descriptors.
pub struct Ann {
    map: HnswMap<Desc, u32>,
    dim: usize,
    ef_search: usize,
}

impl Ann {
    /// Builds the graph of `global` (`[n, dim]` row-major).
    pub fn build(global: &[f32], dim: usize, p: &AnnParams) -> Self {
        let points: Vec<Desc> = global.chunks_exact(dim).map(|c| Desc(c.to_vec())).collect();
        let values: Vec<u32> = (0..points.len() as u32).collect();
        let map = Builder::default()
            .ef_construction(p.ef_construction)
            .ef_search(p.ef_search)
            .seed(p.seed)
            .build(points, values);
        Self {
            map,
            dim,
            ef_search: p.ef_search,
        }
    }

    /// The most similar items to `q` found by the graph (at most `ef_search`,
    /// `exclude` left out), unordered.
    pub fn candidates(&self, q: &[f32], exclude: Option<usize>) -> Vec<u32> {
        debug_assert_eq!(q.len(), self.dim);
        let mut s = Search::default();
        self.map
            .search(&Desc(q.to_vec()), &mut s)
            .map(|item| *item.value)
            .filter(|&j| Some(j as usize) != exclude)
            .collect()
    }

    /// How many candidates a search returns at most.
    pub fn ef_search(&self) -> usize {
        self.ef_search
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_exact_neighbours_of_a_small_set() {
        // 300 unit vectors in 8-d: with ef ≥ n the graph search is exhaustive.
        let mut g = Vec::new();
        for i in 0..300u32 {
            let v: Vec<f32> = (0..8)
                .map(|k| ((i * 7 + k * 13) % 17) as f32 - 8.0)
                .collect();
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
            g.extend(v.iter().map(|x| x / n));
        }
        let ann = Ann::build(
            &g,
            8,
            &AnnParams {
                ef_construction: 100,
                ef_search: 300,
                seed: 1,
            },
        );
        let q = &g[5 * 8..6 * 8];
        let c = ann.candidates(q, Some(5));
        assert!(!c.contains(&5));
        // The best exact neighbour is among the candidates.
        let best = (0..300)
            .filter(|&j| j != 5)
            .max_by(|&a, &b| {
                let s = |j: usize| epirank_retrieval::dot(q, &g[j * 8..(j + 1) * 8]);
                s(a).total_cmp(&s(b)).then(b.cmp(&a))
            })
            .unwrap();
        assert!(c.contains(&(best as u32)));
    }
}
