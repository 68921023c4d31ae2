//! Exact k-nearest-neighbour search by inner product over a gallery packed
//! once ([`PackedGallery`]): the global stage of `epirank search`.
//!
//! Each similarity is computed by the crate's tile kernel under its
//! arithmetic contract ([`crate::kernel`]: one accumulator per pair, summed
//! over `d` in order), so a score here is bit-identical to [`crate::dot`] and
//! to [`crate::similarity_matrix`] for the same pair, and the top `k` —
//! ordered by score descending, then gallery index ascending — is exactly
//! the first `k` of a full sort of those scores.
//!
//! Cost: the gallery is validated and packed into `NR`-item panels once.
//! A search streams it once per call in chunks that stay in the L2 cache;
//! every query panel (`MR` queries) is multiplied against the chunk and each
//! score is checked against its query's current `k`-th best (one compare
//! for almost every item); the chunks are split over rayon's threads, each
//! keeping its own bounded heaps, merged at the end. No `Q × G` matrix is
//! ever allocated.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rayon::prelude::*;

use crate::error::Result;
use crate::kernel::{check_descriptors, micro, pack_panels, Kernel, MR, NR};

/// Gallery panels per chunk: 64 × 16 items × 128 floats = 512 KiB at
/// d = 128, within a core's L2.
const CHUNK_PANELS: usize = 64;

/// A validated gallery in the tile kernel's panel layout.
#[derive(Debug, Clone)]
pub struct PackedGallery {
    n: usize,
    dim: usize,
    panels: Vec<f32>,
    kernel: Kernel,
}

/// A candidate; `Ord` puts the *worse* one first (lower score, then higher
/// index), so a `BinaryHeap` of them keeps the worst on top.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Worse {
    score: f32,
    index: u32,
}

impl Eq for Worse {}

impl Ord for Worse {
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .score
            .total_cmp(&self.score)
            .then(self.index.cmp(&other.index))
    }
}

impl PartialOrd for Worse {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// The `k` best candidates of one query seen so far.
#[derive(Debug, Clone)]
struct TopK {
    k: usize,
    heap: BinaryHeap<Worse>,
    /// The k-th best score once `k` are held (−∞ before): a score below it
    /// cannot enter, whatever its index.
    thresh: f32,
}

impl TopK {
    fn new(k: usize) -> Self {
        Self {
            k,
            heap: BinaryHeap::with_capacity(k + 1),
            thresh: if k == 0 {
                f32::INFINITY
            } else {
                f32::NEG_INFINITY
            },
        }
    }

    #[inline(always)]
    fn push(&mut self, c: Worse) {
        if self.heap.len() < self.k {
            self.heap.push(c);
        } else if let Some(mut top) = self.heap.peek_mut() {
            // `c` enters only if it is better than the current k-th.
            if c < *top {
                *top = c;
            }
        } else {
            return;
        }
        if self.heap.len() == self.k {
            self.thresh = self.heap.peek().map_or(f32::INFINITY, |t| t.score);
        }
    }

    fn merge(mut self, other: TopK) -> TopK {
        for c in other.heap {
            self.push(c);
        }
        self
    }

    /// Best first.
    fn into_sorted(self) -> Vec<(u32, f32)> {
        let mut v = self.heap.into_vec();
        v.sort();
        v.into_iter().map(|c| (c.index, c.score)).collect()
    }
}

impl PackedGallery {
    /// Validates (finite values, norms that fit `f32`) and packs `gallery`,
    /// `n × dim` row-major.
    pub fn new(gallery: &[f32], dim: usize) -> Result<Self> {
        let n = check_descriptors("gallery descriptors", gallery, dim)?;
        Ok(Self {
            n,
            dim,
            panels: pack_panels(gallery, n, dim, NR),
            kernel: Kernel::detect(),
        })
    }

    /// Items in the gallery.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the gallery holds no item.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The exact top `k` (gallery index, similarity) of every query of
    /// `queries` (`Q × dim` row-major), best first; `exclude[q]` (when
    /// given) never ranks for query `q`. Fewer than `k` where the gallery
    /// is smaller.
    pub fn top_k(
        &self,
        queries: &[f32],
        k: usize,
        exclude: &[Option<usize>],
    ) -> Result<Vec<Vec<(u32, f32)>>> {
        self.top_k_on(queries, k, exclude, has_avx512())
    }

    /// [`PackedGallery::top_k`] with the AVX-512 tile on or off.
    fn top_k_on(
        &self,
        queries: &[f32],
        k: usize,
        exclude: &[Option<usize>],
        avx512: bool,
    ) -> Result<Vec<Vec<(u32, f32)>>> {
        let nq = check_descriptors("query descriptors", queries, self.dim)?;
        assert!(
            exclude.is_empty() || exclude.len() == nq,
            "one exclusion per query"
        );
        if nq == 0 {
            return Ok(Vec::new());
        }
        let excl: Vec<u32> = (0..nq)
            .map(|q| {
                exclude
                    .get(q)
                    .copied()
                    .flatten()
                    .map_or(u32::MAX, |i| i as u32)
            })
            .collect();
        let qpack = pack_panels(queries, nq, self.dim, MR);
        let chunk = CHUNK_PANELS * self.dim * NR;
        let empty = || (0..nq).map(|_| TopK::new(k)).collect::<Vec<_>>();
        // One contiguous run of chunks per thread, each with its own heaps:
        // a heap that has seen many items rejects almost every row at once
        // (finer splits would restart from empty heaps and push far more).
        let chunks: Vec<&[f32]> = self.panels.chunks(chunk).collect();
        let parts = rayon::current_num_threads().clamp(1, chunks.len().max(1));
        let per = chunks.len().div_ceil(parts);
        let heaps = (0..parts)
            .into_par_iter()
            .map(|t| {
                let mut heaps = empty();
                for (c, gchunk) in chunks.iter().enumerate().skip(t * per).take(per) {
                    let ctx = Chunk {
                        qpack: &qpack,
                        gchunk,
                        dim: self.dim,
                        nq,
                        n: self.n,
                        first: c * CHUNK_PANELS * NR,
                        excl: &excl,
                    };
                    match self.kernel {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: `Kernel::Avx2Fma` comes from `Kernel::detect`,
                        // which checked that the CPU has AVX2 and FMA; the
                        // AVX-512 tile runs only where `has_avx512` found it.
                        Kernel::Avx2Fma if avx512 => unsafe { chunk_avx512(&ctx, &mut heaps) },
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: as above.
                        Kernel::Avx2Fma => unsafe { chunk_avx2(&ctx, &mut heaps) },
                        #[cfg(not(target_arch = "x86_64"))]
                        Kernel::Avx2Fma => chunk_generic::<false>(&ctx, &mut heaps),
                        Kernel::Portable => chunk_generic::<false>(&ctx, &mut heaps),
                    }
                }
                heaps
            })
            .reduce(empty, |a, b| {
                a.into_iter().zip(b).map(|(x, y)| x.merge(y)).collect()
            });
        Ok(heaps.into_iter().map(TopK::into_sorted).collect())
    }
}

/// Whether the AVX-512 tile may run.
fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One gallery chunk against every query panel.
struct Chunk<'a> {
    qpack: &'a [f32],
    gchunk: &'a [f32],
    dim: usize,
    nq: usize,
    n: usize,
    /// Gallery index of the chunk's first item.
    first: usize,
    /// Per query, the excluded gallery index (`u32::MAX`: none).
    excl: &'a [u32],
}

#[inline(always)]
fn chunk_generic<const FMA: bool>(c: &Chunk, heaps: &mut [TopK]) {
    for (qp, a) in c.qpack.chunks_exact(c.dim * MR).enumerate() {
        for (gp, b) in c.gchunk.chunks_exact(c.dim * NR).enumerate() {
            let acc = micro::<FMA>(a, b);
            let g0 = c.first + gp * NR;
            let lanes = NR.min(c.n.saturating_sub(g0));
            for (i, row) in acc.iter().enumerate() {
                let q = qp * MR + i;
                if q >= c.nq {
                    break;
                }
                let h = &mut heaps[q];
                // Almost every row of a large gallery stops here.
                let best = row[..lanes]
                    .iter()
                    .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
                if best < h.thresh {
                    continue;
                }
                for (lane, &score) in row[..lanes].iter().enumerate() {
                    let index = (g0 + lane) as u32;
                    if index != c.excl[q] {
                        h.push(Worse { score, index });
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chunk_avx2(c: &Chunk, heaps: &mut [TopK]) {
    chunk_generic::<true>(c, heaps);
}

/// [`chunk_generic`] with AVX-512 registers: a 6 × 32 tile (two gallery
/// panels) in twelve accumulators. Each lane still sums its pair's products
/// over `d` in order with one rounding per step, so the scores are the
/// same bits as the AVX2 + FMA path's.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn chunk_avx512(c: &Chunk, heaps: &mut [TopK]) {
    use std::arch::x86_64::*;
    let dim = c.dim;
    let panels = c.gchunk.len() / (dim * NR);
    let mut rows = [[0.0f32; NR]; MR];
    for (qp, a) in c.qpack.chunks_exact(dim * MR).enumerate() {
        let mut gp = 0;
        while gp < panels {
            let two = gp + 1 < panels;
            let b0 = c.gchunk.as_ptr().add(gp * dim * NR);
            let b1 = if two { b0.add(dim * NR) } else { b0 };
            let mut acc = [[_mm512_setzero_ps(); 2]; MR];
            let ap = a.as_ptr();
            for d in 0..dim {
                let v0 = _mm512_loadu_ps(b0.add(d * NR));
                let v1 = _mm512_loadu_ps(b1.add(d * NR));
                for (r, row) in acc.iter_mut().enumerate() {
                    let x = _mm512_set1_ps(*ap.add(d * MR + r));
                    row[0] = _mm512_fmadd_ps(x, v0, row[0]);
                    row[1] = _mm512_fmadd_ps(x, v1, row[1]);
                }
            }
            for half in 0..if two { 2 } else { 1 } {
                let g0 = c.first + (gp + half) * NR;
                let lanes = NR.min(c.n.saturating_sub(g0));
                for (i, acc_row) in acc.iter().enumerate() {
                    let q = qp * MR + i;
                    if q >= c.nq {
                        break;
                    }
                    let h = &mut heaps[q];
                    // The lanes that may enter (≥ the k-th best; ties are
                    // settled by index in `push`); almost always none.
                    let valid: u16 = if lanes == NR {
                        u16::MAX
                    } else {
                        (1u16 << lanes) - 1
                    };
                    let mut m =
                        _mm512_cmp_ps_mask::<_CMP_GE_OQ>(acc_row[half], _mm512_set1_ps(h.thresh))
                            & valid;
                    if m == 0 {
                        continue;
                    }
                    _mm512_storeu_ps(rows[i].as_mut_ptr(), acc_row[half]);
                    while m != 0 {
                        let lane = m.trailing_zeros() as usize;
                        m &= m - 1;
                        let index = (g0 + lane) as u32;
                        if index != c.excl[q] {
                            h.push(Worse {
                                score: rows[i][lane],
                                index,
                            });
                        }
                    }
                }
            }
            gp += 2;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize, dim: usize, seed: u32) -> Vec<f32> {
        // Small integers / 8 so that many similarities tie exactly.
        let mut x = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n * dim)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                ((x % 7) as f32 - 3.0) / 8.0
            })
            .collect()
    }

    /// The reference: every score from `similarity_matrix`, fully sorted.
    fn reference(
        q: &[f32],
        g: &[f32],
        dim: usize,
        k: usize,
        ex: &[Option<usize>],
    ) -> Vec<Vec<(u32, f32)>> {
        let n = g.len() / dim;
        let sims = crate::similarity_matrix(q, g, dim).unwrap();
        sims.chunks(n)
            .enumerate()
            .map(|(qi, row)| {
                let mut v: Vec<(u32, f32)> = (0..n as u32)
                    .filter(|&j| ex.get(qi).copied().flatten() != Some(j as usize))
                    .map(|j| (j, row[j as usize]))
                    .collect();
                v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
                v.truncate(k);
                v
            })
            .collect()
    }

    #[test]
    fn top_k_is_the_full_sort_with_its_ties_and_exclusions() {
        for &(n, nq, dim, k) in &[
            (1000, 13, 24, 10),
            (3000, 7, 128, 100),
            (5, 3, 8, 10),
            (17, 1, 3, 17),
        ] {
            let g = data(n, dim, 1);
            let q = data(nq, dim, 2);
            let ex: Vec<Option<usize>> =
                (0..nq).map(|i| (i % 2 == 0).then_some(i * 3 % n)).collect();
            let p = PackedGallery::new(&g, dim).unwrap();
            let got = p.top_k(&q, k, &ex).unwrap();
            assert_eq!(
                got,
                reference(&q, &g, dim, k, &ex),
                "n {n} nq {nq} dim {dim} k {k}"
            );
            // The AVX2 (or portable) tile gives the same bits as AVX-512.
            assert_eq!(p.top_k_on(&q, k, &ex, false).unwrap(), got);
            assert_eq!(got[0].len(), k.min(n - usize::from(ex[0].is_some())));
            assert!(got.iter().all(|r| r.iter().all(|&(j, _)| (j as usize) < n)));
        }
    }

    #[test]
    fn ties_break_by_index_and_the_excluded_item_is_skipped() {
        let p = PackedGallery::new(&[0.5, 0.9, 0.5, 0.1, 0.9], 1).unwrap();
        let ids = |k, ex| -> Vec<u32> {
            p.top_k(&[1.0], k, &[ex]).unwrap()[0]
                .iter()
                .map(|r| r.0)
                .collect()
        };
        assert_eq!(ids(3, None), [1, 4, 0]);
        assert_eq!(ids(3, Some(1)), [4, 0, 2]);
        assert_eq!(ids(10, Some(4)), [1, 0, 2, 3]);
    }

    #[test]
    fn scores_are_bit_identical_to_dot_and_bad_input_is_refused() {
        let dim = 128;
        let g = data(200, dim, 3);
        let q = data(2, dim, 4);
        let p = PackedGallery::new(&g, dim).unwrap();
        for (qi, row) in p.top_k(&q, 5, &[]).unwrap().iter().enumerate() {
            for &(j, s) in row {
                let want = crate::dot(
                    &q[qi * dim..(qi + 1) * dim],
                    &g[j as usize * dim..(j as usize + 1) * dim],
                );
                assert_eq!(s.to_bits(), want.to_bits());
            }
        }
        let mut bad = g.clone();
        bad[5] = f32::NAN;
        assert!(PackedGallery::new(&bad, dim).is_err());
        assert!(p.top_k(&[f32::INFINITY; 128], 5, &[]).is_err());
        assert!(p.top_k(&[0.0; 127], 5, &[]).is_err());
        assert!(p.top_k(&q, 0, &[]).unwrap().iter().all(Vec::is_empty));
    }
}
