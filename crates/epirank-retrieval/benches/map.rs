//! Benchmark of the fast mAP + R@K path (`evaluate_descriptors`) against a
//! naive per-query full-sort reference.
//!
//! Run: `cargo bench -p epirank-retrieval --bench map -- --n 90000`
//!
//! Options: `--n N` (items, default 90000), `--dim D` (default 128),
//! `--per-instance P` (images per instance, default 5), `--ref-queries R`
//! (queries timed with the naive reference, default 200), `--seed S`.

use epirank_retrieval::{evaluate_descriptors, rank_by_scores, Kernel, DEFAULT_KS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// Default number of items (CO3D-Retrieve test split size, rounded).
const DEFAULT_N: usize = 90_000;
/// Default descriptor dimension (paper: D = 128).
const DEFAULT_DIM: usize = 128;
/// Default images per instance (CO3D-Retrieve has ≈ 5).
const DEFAULT_PER_INSTANCE: usize = 5;
/// Default number of queries timed with the naive reference.
const DEFAULT_REF_QUERIES: usize = 200;
/// Default RNG seed.
const DEFAULT_SEED: u64 = 7;
/// Weight of the per-instance centre in each descriptor (so positives are
/// more similar than negatives and the metrics are not trivial).
const INSTANCE_WEIGHT: f32 = 0.35;

struct Args {
    n: usize,
    dim: usize,
    per_instance: usize,
    ref_queries: usize,
    seed: u64,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        n: DEFAULT_N,
        dim: DEFAULT_DIM,
        per_instance: DEFAULT_PER_INSTANCE,
        ref_queries: DEFAULT_REF_QUERIES,
        seed: DEFAULT_SEED,
    };
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    while i < argv.len() {
        let key = argv[i].as_str();
        let known = ["--n", "--dim", "--per-instance", "--ref-queries", "--seed"];
        if known.contains(&key) {
            let v = argv.get(i + 1).ok_or(format!("{key} needs a value"))?;
            let v: u64 = v.parse().map_err(|e| format!("{key} {v}: {e}"))?;
            match key {
                "--n" => a.n = v as usize,
                "--dim" => a.dim = v as usize,
                "--per-instance" => a.per_instance = (v as usize).max(1),
                "--ref-queries" => a.ref_queries = v as usize,
                _ => a.seed = v,
            }
            i += 2;
        } else {
            // `cargo bench` passes `--bench`; ignore anything unknown.
            i += 1;
        }
    }
    Ok(a)
}

fn normalise(v: &mut [f32]) {
    let n = v
        .iter()
        .map(|x| x * x)
        .sum::<f32>()
        .sqrt()
        .max(f32::MIN_POSITIVE);
    v.iter_mut().for_each(|x| *x /= n);
}

fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    // Box–Muller; `1 - u` keeps the log argument in (0, 1].
    let u: f32 = 1.0 - rng.gen::<f32>();
    let v: f32 = rng.gen();
    (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
}

fn data(a: &Args) -> (Vec<f32>, Vec<u32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let mut desc = vec![0.0f32; a.n * a.dim];
    let mut labels = vec![0u32; a.n];
    let mut centre = vec![0.0f32; a.dim];
    for (i, row) in desc.chunks_exact_mut(a.dim).enumerate() {
        if i % a.per_instance == 0 {
            centre.iter_mut().for_each(|c| *c = gaussian(&mut rng));
            normalise(&mut centre);
        }
        labels[i] = (i / a.per_instance) as u32;
        for (x, c) in row.iter_mut().zip(&centre) {
            *x = INSTANCE_WEIGHT * c
                + (1.0 - INSTANCE_WEIGHT) * gaussian(&mut rng) / (a.dim as f32).sqrt();
        }
        normalise(row);
    }
    (desc, labels)
}

/// Naive reference: per query, all scores, full sort, textbook AP / R@K.
fn naive(desc: &[f32], dim: usize, labels: &[u32], queries: usize) -> (f64, f64) {
    let n = labels.len();
    let kernel = Kernel::detect();
    let (mut ap_sum, mut r1) = (0.0, 0.0);
    for q in 0..queries {
        let qrow = &desc[q * dim..(q + 1) * dim];
        let scores: Vec<f32> = (0..n)
            .map(|j| kernel.dot(qrow, &desc[j * dim..(j + 1) * dim]))
            .collect();
        let order = rank_by_scores(&scores, Some(q as u32)).unwrap_or_default();
        let (mut hits, mut sum) = (0usize, 0.0f64);
        for (pos, &j) in order.iter().enumerate() {
            if labels[j as usize] == labels[q] {
                hits += 1;
                sum += hits as f64 / (pos + 1) as f64;
                if hits == 1 && pos == 0 {
                    r1 += 1.0;
                }
            }
        }
        if hits > 0 {
            ap_sum += sum / hits as f64;
        }
    }
    (ap_sum, r1)
}

fn main() {
    let a = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    println!(
        "map bench: N = {} queries × {} gallery, D = {}, {} images/instance, kernel {:?}, {} threads",
        a.n,
        a.n,
        a.dim,
        a.per_instance,
        Kernel::detect(),
        rayon::current_num_threads()
    );
    let (desc, labels) = data(&a);

    let t = Instant::now();
    let m = match evaluate_descriptors(&desc, a.dim, &labels, &DEFAULT_KS) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let fast_s = t.elapsed().as_secs_f64();
    let fast_per_q = fast_s / a.n as f64;
    println!(
        "fast: {fast_s:.2} s wall, {:.0} queries/s; mAP = {:.4}, R@K = {:?}, excluded = {}",
        a.n as f64 / fast_s,
        m.map,
        m.r_at_k,
        m.n_excluded
    );
    let gflops = 2.0 * (a.n as f64).powi(2) * a.dim as f64 / fast_s / 1e9;
    println!("fast: {gflops:.1} GFLOP/s in the similarity pass (2·N²·D / wall time)");

    let rq = a.ref_queries.min(a.n);
    if rq > 0 {
        let t = Instant::now();
        let (_ap, _r1) = naive(&desc, a.dim, &labels, rq);
        let naive_s = t.elapsed().as_secs_f64();
        let naive_per_q = naive_s / rq as f64;
        println!(
            "naive (1 thread, full sort per query): {rq} queries in {naive_s:.2} s = {:.2} ms/query; \
             extrapolated to {} queries: {:.0} s single-thread",
            naive_per_q * 1e3,
            a.n,
            naive_per_q * a.n as f64
        );
        println!(
            "speed ratio per query: fast (all threads) is {:.1}× the naive single-thread reference",
            naive_per_q / fast_per_q
        );
    }
}
