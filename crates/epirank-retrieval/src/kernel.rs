//! Blocked `f32` dot-product kernel: similarities of a block of queries
//! against a block of gallery items.
//!
//! # Arithmetic contract (why ties are exact)
//!
//! Every similarity `s(q, g)` is computed with **one accumulator per pair,
//! summed over `d = 0..D` in order**, starting from `0.0`:
//! `acc = q[d]·g[d] + acc` (fused into one rounding when the CPU has FMA).
//! Vectorisation runs across *pairs* (8 or 16 gallery items in lanes),
//! never across `d`, so the value of a pair does not depend on where it sits
//! in a tile, on the block sizes, or on the thread that computed it. The
//! scalar [`dot`] follows the same recipe, so a similarity computed by the
//! tile kernel and by [`dot`] are bit-identical — which is what lets the
//! fast evaluation compare a positive's score against every other score
//! exactly, and lets [`similarity_matrix`] serve as the score source of a
//! brute-force reference with identical ties.
//!
//! The kernel flavour ([`Kernel`]) is detected once per call; both flavours
//! obey the contract but may round differently from each other (FMA rounds
//! once, the portable path twice), so compare results only within one
//! flavour (i.e. on the same machine).

use crate::error::{Result, RetrievalError};
use rayon::prelude::*;

/// Queries per micro-tile (rows of the register tile).
pub(crate) const MR: usize = 6;
/// Gallery items per micro-tile (columns of the register tile; two 8-lane
/// AVX vectors).
pub(crate) const NR: usize = 16;

/// Environment variable that forces [`Kernel::Portable`] when set to
/// `portable`.
pub const KERNEL_ENV: &str = "EPIRANK_RETRIEVAL_KERNEL";

/// Which arithmetic the kernel uses; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// AVX2 + FMA code path (x86-64 only): `acc = fma(q, g, acc)`.
    Avx2Fma,
    /// Portable code path: `acc = q * g + acc` with two roundings.
    Portable,
}

impl Kernel {
    /// The fastest kernel the running CPU supports, unless the environment
    /// variable [`KERNEL_ENV`] is set to `portable` (used to test the
    /// portable path on AVX2 machines).
    pub fn detect() -> Self {
        if std::env::var(KERNEL_ENV).is_ok_and(|v| v.eq_ignore_ascii_case("portable")) {
            return Kernel::Portable;
        }
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                return Kernel::Avx2Fma;
            }
        }
        Kernel::Portable
    }

    /// Scalar dot product with this kernel's arithmetic (bit-identical to
    /// the tile kernel for the same pair).
    pub fn dot(self, a: &[f32], b: &[f32]) -> f32 {
        match self {
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2Fma => {
                // SAFETY: `Kernel::Avx2Fma` is only produced by
                // `Kernel::detect` after checking for AVX2 and FMA.
                unsafe { dot_avx2(a, b) }
            }
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Avx2Fma => dot_generic::<true>(a, b),
            Kernel::Portable => dot_generic::<false>(a, b),
        }
    }
}

#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, acc: f32) -> f32 {
    if FMA {
        a.mul_add(b, acc)
    } else {
        a * b + acc
    }
}

#[inline(always)]
fn dot_generic<const FMA: bool>(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .fold(0.0f32, |acc, (&x, &y)| madd::<FMA>(x, y, acc))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    dot_generic::<true>(a, b)
}

/// Dot product of two equal-length slices with the arithmetic of
/// [`Kernel::detect`]: the similarity the evaluation uses for this pair.
/// The kernel is detected on the first call and kept for the process (the
/// environment is read once, not per pair).
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    static KERNEL: std::sync::OnceLock<Kernel> = std::sync::OnceLock::new();
    KERNEL.get_or_init(Kernel::detect).dot(a, b)
}

/// Packs `n` row-major descriptors of dimension `dim` into panels of
/// `width` items, each panel laid out `[d][width]`; the last panel is padded
/// with zeros. Returns `ceil(n / width) * dim * width` values.
pub(crate) fn pack_panels(desc: &[f32], n: usize, dim: usize, width: usize) -> Vec<f32> {
    let n_panels = n.div_ceil(width);
    let mut out = vec![0.0f32; n_panels * dim * width];
    for (p, panel) in out.chunks_exact_mut(dim * width).enumerate() {
        for lane in 0..width {
            let item = p * width + lane;
            if item >= n {
                break;
            }
            let row = &desc[item * dim..(item + 1) * dim];
            for (d, &v) in row.iter().enumerate() {
                panel[d * width + lane] = v;
            }
        }
    }
    out
}

/// Register-tile product of one `MR`-query panel and one `NR`-item panel.
#[inline(always)]
pub(crate) fn micro<const FMA: bool>(a: &[f32], b: &[f32]) -> [[f32; NR]; MR] {
    let mut acc = [[0.0f32; NR]; MR];
    for (ad, bd) in a.chunks_exact(MR).zip(b.chunks_exact(NR)) {
        for (row, &x) in acc.iter_mut().zip(ad) {
            for (c, &y) in row.iter_mut().zip(bd) {
                *c = madd::<FMA>(x, y, *c);
            }
        }
    }
    acc
}

/// Similarities of packed query panels × packed gallery panels, written to
/// `out` as rows of `stride` values (`n_qpanels * MR` rows; columns
/// `0..n_gpanels * NR`).
#[inline(always)]
pub(crate) fn block_sims_generic<const FMA: bool>(
    qpack: &[f32],
    gpack: &[f32],
    dim: usize,
    out: &mut [f32],
    stride: usize,
) {
    for (gp, b) in gpack.chunks_exact(dim * NR).enumerate() {
        for (qp, a) in qpack.chunks_exact(dim * MR).enumerate() {
            let acc = micro::<FMA>(a, b);
            for (i, row) in acc.iter().enumerate() {
                let start = (qp * MR + i) * stride + gp * NR;
                out[start..start + NR].copy_from_slice(row);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_sims_avx2(
    qpack: &[f32],
    gpack: &[f32],
    dim: usize,
    out: &mut [f32],
    stride: usize,
) {
    block_sims_generic::<true>(qpack, gpack, dim, out, stride);
}

/// Dispatches [`block_sims_generic`] to the kernel flavour.
pub(crate) fn block_sims(
    kernel: Kernel,
    qpack: &[f32],
    gpack: &[f32],
    dim: usize,
    out: &mut [f32],
    stride: usize,
) {
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => {
            // SAFETY: `Kernel::Avx2Fma` is only produced by `Kernel::detect`
            // after checking that the CPU supports AVX2 and FMA.
            unsafe { block_sims_avx2(qpack, gpack, dim, out, stride) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Kernel::Avx2Fma => block_sims_generic::<false>(qpack, gpack, dim, out, stride),
        Kernel::Portable => block_sims_generic::<false>(qpack, gpack, dim, out, stride),
    }
}

/// Validates a row-major `N×D` descriptor buffer and returns `N`.
///
/// Errors: `dim == 0`, a length that is not a multiple of `dim`, a NaN/inf
/// value or a squared norm that overflows `f32`, more than `u32::MAX` rows.
pub(crate) fn check_descriptors(what: &'static str, desc: &[f32], dim: usize) -> Result<usize> {
    if dim == 0 {
        return Err(RetrievalError::ZeroDim);
    }
    if !desc.len().is_multiple_of(dim) {
        return Err(RetrievalError::RaggedDescriptors {
            what,
            len: desc.len(),
            dim,
        });
    }
    let n = desc.len() / dim;
    if u32::try_from(n).is_err() {
        return Err(RetrievalError::TooManyItems { n });
    }
    let bad = desc.par_chunks(dim).position_first(|row| {
        let norm2: f64 = row.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
        !(row.iter().all(|v| v.is_finite()) && norm2 <= f64::from(f32::MAX))
    });
    match bad {
        Some(index) => Err(RetrievalError::NonFiniteDescriptor { what, index }),
        None => Ok(n),
    }
}

/// Full `Q×G` similarity matrix (row-major, row = query) with exactly the
/// arithmetic the fast evaluation uses (see the module docs).
///
/// `queries` is `Q×D`, `gallery` is `G×D`, both row-major. Meant for tests,
/// small galleries and brute-force references: it allocates `Q·G` floats.
pub fn similarity_matrix(queries: &[f32], gallery: &[f32], dim: usize) -> Result<Vec<f32>> {
    let nq = check_descriptors("query descriptors", queries, dim)?;
    let ng = check_descriptors("gallery descriptors", gallery, dim)?;
    let kernel = Kernel::detect();
    let gpack = pack_panels(gallery, ng, dim, NR);
    let stride = ng.div_ceil(NR) * NR;
    let mut out = vec![0.0f32; nq * ng];
    if ng == 0 {
        return Ok(out);
    }
    out.par_chunks_mut(MR * ng)
        .enumerate()
        .for_each(|(t, dst)| {
            let q0 = t * MR;
            let rows = dst.len() / ng;
            let qpack = pack_panels(&queries[q0 * dim..(q0 + rows) * dim], rows, dim, MR);
            let mut buf = vec![0.0f32; MR * stride];
            block_sims(kernel, &qpack, &gpack, dim, &mut buf, stride);
            for (i, d) in dst.chunks_exact_mut(ng).enumerate() {
                d.copy_from_slice(&buf[i * stride..i * stride + ng]);
            }
        });
    Ok(out)
}
