//! The fast paths against brute-force references (sort everything per
//! query with the same tie rule, textbook AP / R@K) on random data: float
//! descriptors, quantised descriptors with many exact ties, category
//! restriction, split galleries, full and partial explicit rankings.

use epirank_retrieval::*;
use proptest::prelude::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const TOL: f64 = 1e-12;
const KS: [usize; 4] = [1, 3, 10, 50];
/// Images per instance are drawn from 1..=MAX_PER_INSTANCE.
const MAX_PER_INSTANCE: usize = 5;
/// Quantised descriptor values are integers in -QUANT..=QUANT (exact sums).
const QUANT: i32 = 2;
/// Number of categories in random data.
const N_CATEGORIES: u32 = 3;

/// Textbook reference result of one query.
struct Ref {
    ap: Option<f64>,
    first_positive: Option<usize>,
    ranks: Vec<u32>,
}

/// Brute force for one query: `scores` over the gallery, `eligible(j)`
/// says whether `j` is in the gallery, ties → lower index first.
fn brute_query(
    scores: &[f32],
    eligible: impl Fn(usize) -> bool,
    positive: impl Fn(usize) -> bool,
) -> Ref {
    let mut order: Vec<usize> = (0..scores.len()).filter(|&j| eligible(j)).collect();
    order.sort_by(|&a, &b| match scores[b].partial_cmp(&scores[a]) {
        Some(std::cmp::Ordering::Equal) | None => a.cmp(&b),
        Some(o) => o,
    });
    textbook(&order, positive)
}

fn textbook(order: &[usize], positive: impl Fn(usize) -> bool) -> Ref {
    let (mut hits, mut sum, mut first, mut ranks) = (0usize, 0.0f64, None, Vec::new());
    for (pos, &j) in order.iter().enumerate() {
        if positive(j) {
            hits += 1;
            sum += hits as f64 / (pos + 1) as f64;
            first.get_or_insert(pos + 1);
            ranks.push((pos + 1) as u32);
        }
    }
    Ref {
        ap: (hits > 0).then(|| sum / hits as f64),
        first_positive: first,
        ranks,
    }
}

fn aggregate(refs: &[Ref], ks: &[usize]) -> (f64, Vec<f64>, usize) {
    let eval: Vec<&Ref> = refs.iter().filter(|r| r.ap.is_some()).collect();
    let n = eval.len() as f64;
    let map = eval.iter().map(|r| r.ap.unwrap_or(0.0)).sum::<f64>() / n;
    let rk = ks
        .iter()
        .map(|&k| {
            eval.iter()
                .filter(|r| r.first_positive.is_some_and(|f| f <= k))
                .count() as f64
                / n
        })
        .collect();
    (map, rk, refs.len() - eval.len())
}

fn check(fast: &[QueryRanks], refs: &[Ref], ks: &[usize]) {
    assert_eq!(fast.len(), refs.len());
    for (f, r) in fast.iter().zip(refs) {
        assert_eq!(f.positive_ranks, r.ranks, "query {}", f.query);
        match r.ap {
            Some(ap) => assert!((average_precision(f) - ap).abs() < TOL),
            None => assert!(f.is_excluded()),
        }
    }
    let (map, rk, excl) = aggregate(refs, ks);
    match Metrics::from_ranks(fast, ks) {
        Ok(m) => {
            assert!((m.map - map).abs() < TOL, "mAP {} vs {}", m.map, map);
            for ((_, a), b) in m.r_at_k.iter().zip(&rk) {
                assert!((a - b).abs() < TOL);
            }
            assert_eq!(m.n_excluded, excl);
        }
        Err(RetrievalError::NoEvaluableQueries { n_excluded }) => {
            assert_eq!(n_excluded, refs.len())
        }
        Err(e) => panic!("{e}"),
    }
}

/// Random instance labels with 1..=5 images each, shuffled; a category per
/// instance.
fn labels(rng: &mut ChaCha8Rng, n: usize) -> (Vec<u32>, Vec<u32>) {
    let mut inst = Vec::with_capacity(n);
    let mut id = 0u32;
    while inst.len() < n {
        let k = rng.gen_range(1..=MAX_PER_INSTANCE).min(n - inst.len());
        inst.extend(std::iter::repeat_n(id, k));
        id += 1;
    }
    inst.shuffle(rng);
    let cat_of: Vec<u32> = (0..id).map(|_| rng.gen_range(0..N_CATEGORIES)).collect();
    let cats = inst.iter().map(|&i| cat_of[i as usize]).collect();
    (inst, cats)
}

fn descriptors(rng: &mut ChaCha8Rng, n: usize, dim: usize, quantised: bool) -> Vec<f32> {
    let mut d: Vec<f32> = (0..n * dim)
        .map(|_| {
            if quantised {
                rng.gen_range(-QUANT..=QUANT) as f32
            } else {
                rng.gen_range(-1.0f32..1.0)
            }
        })
        .collect();
    if !quantised {
        for row in d.chunks_exact_mut(dim) {
            let norm = row
                .iter()
                .map(|x| x * x)
                .sum::<f32>()
                .sqrt()
                .max(f32::MIN_POSITIVE);
            row.iter_mut().for_each(|x| *x /= norm);
        }
    }
    d
}

fn self_refs(sims: &[f32], n: usize, inst: &[u32], cats: Option<&[u32]>) -> Vec<Ref> {
    (0..n)
        .map(|q| {
            let row = &sims[q * n..(q + 1) * n];
            brute_query(
                row,
                |j| j != q && cats.is_none_or(|c| c[j] == c[q]),
                |j| inst[j] == inst[q],
            )
        })
        .collect()
}

fn run_self_case(seed: u64, n: usize, dim: usize, quantised: bool) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (inst, cats) = labels(&mut rng, n);
    let desc = descriptors(&mut rng, n, dim, quantised);
    let sims = similarity_matrix(&desc, &desc, dim).unwrap();

    let refs = self_refs(&sims, n, &inst, None);
    check(
        &descriptor_ranks(&desc, dim, &inst, None).unwrap(),
        &refs,
        &KS,
    );

    let refs_cat = self_refs(&sims, n, &inst, Some(&cats));
    check(
        &descriptor_ranks(&desc, dim, &inst, Some(&cats)).unwrap(),
        &refs_cat,
        &KS,
    );

    // Explicit full rankings from the same scores give the same ranks.
    let full: Vec<Vec<u32>> = (0..n)
        .map(|q| rank_by_scores(&sims[q * n..(q + 1) * n], Some(q as u32)).unwrap())
        .collect();
    check(&ranking_ranks(&full, &inst, None).unwrap(), &refs, &KS);
    check(
        &ranking_ranks(&full, &inst, Some(&cats)).unwrap(),
        &refs_cat,
        &KS,
    );

    // Partial rankings: a random-length prefix, shuffled (a "reranked"
    // top-K), optionally containing the query itself; the reference appends
    // the missing items in index order.
    let partial: Vec<Vec<u32>> = full
        .iter()
        .enumerate()
        .map(|(q, r)| {
            let k = rng.gen_range(0..=r.len());
            let mut top = r[..k].to_vec();
            top.shuffle(&mut rng);
            if rng.gen_bool(0.5) {
                let at = rng.gen_range(0..=top.len());
                top.insert(at, q as u32);
            }
            top
        })
        .collect();
    for cat_filter in [None, Some(&cats[..])] {
        let refs_partial: Vec<Ref> = partial
            .iter()
            .enumerate()
            .map(|(q, top)| {
                let eligible = |j: usize| j != q && cat_filter.is_none_or(|c| c[j] == c[q]);
                let mut order: Vec<usize> = top
                    .iter()
                    .map(|&j| j as usize)
                    .filter(|&j| eligible(j))
                    .collect();
                order.extend((0..n).filter(|&j| eligible(j) && !top.contains(&(j as u32))));
                textbook(&order, |j| inst[j] == inst[q])
            })
            .collect();
        check(
            &ranking_ranks(&partial, &inst, cat_filter).unwrap(),
            &refs_partial,
            &KS,
        );
    }

    // Merging a reranked top-K reproduces the merged order the reference
    // uses: reranked items first, then the rest in global order.
    for (q, top) in partial.iter().enumerate().take(5) {
        let top: Vec<u32> = top.iter().copied().filter(|&j| j != q as u32).collect();
        let merged = merge_reranked(&full[q], &top).unwrap();
        assert_eq!(merged.len(), full[q].len());
        assert_eq!(&merged[..top.len()], &top[..]);
        let rest: Vec<u32> = full[q]
            .iter()
            .copied()
            .filter(|j| !top.contains(j))
            .collect();
        assert_eq!(&merged[top.len()..], &rest[..]);
    }
}

fn run_split_case(seed: u64, nq: usize, ng: usize, dim: usize, quantised: bool) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (g_inst, g_cats) = labels(&mut rng, ng);
    let q_inst: Vec<u32> = (0..nq)
        .map(|_| g_inst[rng.gen_range(0..ng)] + u32::from(rng.gen_bool(0.1)))
        .collect();
    let q_cats: Vec<u32> = (0..nq).map(|_| rng.gen_range(0..N_CATEGORIES)).collect();
    let queries = descriptors(&mut rng, nq, dim, quantised);
    let gallery = descriptors(&mut rng, ng, dim, quantised);
    let sims = similarity_matrix(&queries, &gallery, dim).unwrap();
    for cats in [None, Some((&q_cats[..], &g_cats[..]))] {
        let refs: Vec<Ref> = (0..nq)
            .map(|q| {
                brute_query(
                    &sims[q * ng..(q + 1) * ng],
                    |j| cats.is_none_or(|(qc, gc)| gc[j] == qc[q]),
                    |j| g_inst[j] == q_inst[q],
                )
            })
            .collect();
        let fast = descriptor_ranks_split(&queries, &gallery, dim, &q_inst, &g_inst, cats).unwrap();
        check(&fast, &refs, &KS);
    }
}

#[test]
fn seeded_float_descriptors() {
    for (seed, (n, dim)) in [(40, 3), (97, 8), (130, 16), (211, 33), (64, 128)]
        .into_iter()
        .enumerate()
    {
        run_self_case(seed as u64, n, dim, false);
    }
}

#[test]
fn seeded_quantised_descriptors_with_ties() {
    for (seed, (n, dim)) in [(50, 1), (120, 2), (150, 3), (200, 5)]
        .into_iter()
        .enumerate()
    {
        run_self_case(100 + seed as u64, n, dim, true);
    }
}

/// Large enough to span several gallery blocks and query tasks.
#[test]
fn seeded_multi_block() {
    run_self_case(7, 900, 128, true);
    run_self_case(8, 700, 64, false);
}

#[test]
fn seeded_split_gallery() {
    run_split_case(200, 37, 120, 4, true);
    run_split_case(201, 150, 500, 128, false);
    run_split_case(202, 10, 3, 2, true);
}

#[test]
fn dot_matches_similarity_matrix_bitwise() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (n, dim) = (23, 37);
    let d = descriptors(&mut rng, n, dim, false);
    let sims = similarity_matrix(&d, &d, dim).unwrap();
    for q in 0..n {
        for j in 0..n {
            let s = dot(&d[q * dim..(q + 1) * dim], &d[j * dim..(j + 1) * dim]);
            assert_eq!(s.to_bits(), sims[q * n + j].to_bits());
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn prop_fast_matches_brute_force(seed in any::<u64>(), n in 1usize..40, dim in 1usize..5, quantised in any::<bool>()) {
        run_self_case(seed, n, dim, quantised);
    }
}
