//! Diagnostic, not a selection tool: does validation tell the test split's
//! story? For each RRT checkpoint given, the R@1 of the global ranking, the
//! pure RRT and the fused score (at the `w` of `FUSION_WEIGHTS` each
//! gallery's validation would choose) on both validation galleries
//! (`split::ValGallery`: `with-fit`, the validation queries against their
//! own images and every fit image, and `val-only`, against their own images
//! alone), and on test at the weight each one chose.
//!
//! ```text
//! cargo run --release -p epirank-train --example val_gallery -- \
//!     DATA CACHE_DIR GLOBAL_MODEL RRT_MODEL [RRT_MODEL …] [--masked] \
//!     [--near-duplicates] [--val-unit instance|family]
//! ```
//! e.g. `runs/co3d-retrieve-8000 runs/cache
//! runs/t1-8000bb/full/seed-0/global-trained/backbone-run/model.safetensors
//! runs/t1-8000bb/full/seed-0/rrt-frozen/run/ckpt/epoch-0018.safetensors`:
//! the arguments of `fusion_sweep`, with any number of RRT checkpoints
//! (a run's selected models and its `ckpt/` epochs). The validation split
//! is the `cpu` preset's; the validation caches are loaded once.
//!
//! `--near-duplicates` adds, per gallery, the R@1 of the queries whose
//! instance has a near-duplicate in that gallery (the same shape and
//! scene, one decal or colour changed: `split::Families`, read from the
//! `synth.json` of the generation each manifest was made from) and of the
//! rest, after the counts of validation queries with a near-duplicate
//! in either gallery under both carves; `DATA CACHE_DIR --near-duplicates`
//! alone prints only those counts. `--val-unit family` carves validation
//! by near-duplicate family (`split::ValUnit`) instead of by instance.
use std::path::PathBuf;

use anyhow::{bail, Result};
use epirank_data::manifest::Manifest;
use epirank_model::model::RetrievalModel;
use epirank_retrieval::{Metrics, QueryRanks};
use epirank_train::evaluate::{rescore, Rescored, Score};
use epirank_train::experiment::{Globals, PresetName, SettingData, KS};
use epirank_train::split::{carve, Families, ValSplit, ValUnit};
use tch::Device;

const USAGE: &str = "usage: val_gallery DATA CACHE_DIR GLOBAL_MODEL RRT_MODEL [RRT_MODEL …] [--masked] [--near-duplicates] [--val-unit instance|family]\n       val_gallery DATA CACHE_DIR --near-duplicates (the validation carves' near-duplicate counts only)";

/// Query positions `(with, without)` a near-duplicate of their instance in
/// the gallery `m` (queries: its first `nq` records).
fn split_queries(m: &Manifest, nq: usize, families: &Families) -> (Vec<usize>, Vec<usize>) {
    let related = families.with_relatives(m.records.iter().map(|r| r.instance.as_str()));
    (0..nq).partition(|&q| related.contains(&m.records[q].instance))
}

/// One breakdown row: the queries of `m` (its first `nq` records) split by
/// near-duplicate, and the R@1 (%) of each part ranked globally, by the
/// RRT and fused at `w` (the global ranking is the fused score at w 0: no
/// candidate rescored).
fn breakdown_row(
    r: &Rescored,
    labels: &[u32],
    m: &Manifest,
    nq: usize,
    families: &Families,
    w: f64,
) -> Result<([usize; 2], [[f64; 2]; 3])> {
    let (with, without) = split_queries(m, nq, families);
    let mut r1 = [[0.0; 2]; 3];
    for (row, score) in
        r1.iter_mut()
            .zip([Score::Fused { w: 0.0 }, Score::Logit, Score::Fused { w }])
    {
        let ranks = r.query_ranks(labels, score)?;
        for (v, ix) in row.iter_mut().zip([&with, &without]) {
            let sub: Vec<QueryRanks> = ix.iter().map(|&i| ranks[i].clone()).collect();
            *v = 100.0 * Metrics::from_ranks(&sub, &KS)?.r_at_k[0].1;
        }
    }
    Ok(([with.len(), without.len()], r1))
}

fn main() -> Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let masked = args.iter().any(|a| a == "--masked");
    args.retain(|a| a != "--masked");
    let near = args.iter().any(|a| a == "--near-duplicates");
    args.retain(|a| a != "--near-duplicates");
    let mut preset = PresetName::Cpu.preset();
    if let Some(i) = args.iter().position(|a| a == "--val-unit") {
        let v = args.get(i + 1).cloned().unwrap_or_default();
        preset.val.unit = match v.as_str() {
            "instance" => ValUnit::Instance,
            "family" => ValUnit::Family,
            _ => bail!("--val-unit needs instance or family, not {v:?}\n{USAGE}"),
        };
        args.drain(i..i + 2);
    }
    let paths: Vec<PathBuf> = args.iter().map(PathBuf::from).collect();
    let [data, cache, rest @ ..] = paths.as_slice() else {
        bail!(USAGE);
    };
    // With --near-duplicates and no model, only the counts are printed.
    let near_only = rest.is_empty() && near;
    let (gpath, rrts) = match rest {
        [g, r @ ..] if !r.is_empty() => (g, r),
        _ if near_only => (data, rest),
        _ => bail!(USAGE),
    };
    // The training generation's families (the validation galleries are
    // made of its records), read once.
    let train_families = if near {
        let m = Manifest::read(&data.join("train.jsonl"), None)?;
        Some((Families::of_synth(&m.root)?, m))
    } else {
        None
    };
    if let Some((fam, m)) = &train_families {
        // Counted from the manifests alone, before anything is loaded.
        for unit in [ValUnit::Instance, ValUnit::Family] {
            let split = ValSplit { unit, ..preset.val };
            let none = Families::default();
            let by = if unit == ValUnit::Family { fam } else { &none };
            let (fit, val) = carve(m, split, by);
            let inst = |ix: &[usize]| {
                ix.iter()
                    .map(|&i| m.records[i].instance.as_str())
                    .collect::<Vec<_>>()
            };
            let own = fam.with_relatives(inst(&val));
            let with = fam.with_relatives(inst(&val).into_iter().chain(inst(&fit)));
            let n = |set: &std::collections::BTreeSet<String>| {
                val.iter()
                    .filter(|&&i| set.contains(&m.records[i].instance))
                    .count()
            };
            println!(
                "carved by {}: {} validation queries, {} with a near-duplicate among the validation images, {} among validation and fit",
                unit.name(),
                val.len(),
                n(&own),
                n(&with)
            );
        }
        if near_only {
            return Ok(());
        }
    }
    let gm = RetrievalModel::load(gpath, Device::Cpu)?;
    let sd = SettingData::for_global(data, cache, masked, preset.val, &gm, gpath, Device::Cpu)?;
    if sd.val_queries == 0 {
        bail!(
            "{}: too few training instances to carve a validation split",
            data.display()
        );
    }
    let g = Globals::of(&gm, &sd);
    // The validation images come first in the with-fit gallery: the
    // val-only gallery is that prefix.
    let nq = sd.val_queries;
    let own: Vec<usize> = (0..nq).collect();
    let own_cache = sd.val.subset(&own);
    let own_global = g.val.narrow(0, 0, nq as i64);
    println!(
        "validation: {nq} queries; with-fit gallery {} images, val-only {nq}; test {} images",
        sd.val.len(),
        sd.test.len()
    );
    println!("| checkpoint | gallery | val global | val RRT | val fused (w) | test global | test RRT | test fused at that w |");
    println!("|---|---|---|---|---|---|---|---|");
    let pct = |m: &Metrics| 100.0 * m.r_at_k[0].1;
    let own_manifest = Manifest {
        records: sd.val_manifest.records[..nq].to_vec(),
        ..sd.val_manifest.clone()
    };
    let families = match train_families {
        Some((train, _)) => Some((train, Families::of_synth(&sd.test_manifest.root)?)),
        None => None,
    };
    let mut breakdown = Vec::new();
    for rpath in rrts {
        let m = RetrievalModel::load(rpath, Device::Cpu)?;
        let test = rescore(&m, &sd.test, &g.test, preset.k, None, false, 0)?;
        let tg = test.global_metrics(&sd.test.labels, &KS)?;
        let tr = test.metrics(&sd.test.labels, &KS, Score::Logit)?;
        for (name, cache, global, queries) in [
            ("with-fit", &sd.val, &g.val, Some(nq)),
            ("val-only", &own_cache, &own_global, None),
        ] {
            let v = rescore(&m, cache, global, preset.k, queries, false, 0)?;
            let vg = v.global_metrics(&cache.labels, &KS)?;
            let vr = v.metrics(&cache.labels, &KS, Score::Logit)?;
            let (w, vf) = v.best_fusion(&cache.labels, &KS)?;
            let tf = test.metrics(&sd.test.labels, &KS, Score::Fused { w })?;
            if let Some((nd, test_nd)) = &families {
                let m = if queries.is_some() {
                    &sd.val_manifest
                } else {
                    &own_manifest
                };
                let (n, r1) = breakdown_row(&v, &cache.labels, m, nq, nd, w)?;
                breakdown.push((rpath.clone(), name, w, n, r1));
                if name == "val-only" {
                    let (n, r1) = breakdown_row(
                        &test,
                        &sd.test.labels,
                        &sd.test_manifest,
                        sd.test.len(),
                        test_nd,
                        w,
                    )?;
                    breakdown.push((rpath.clone(), "test", w, n, r1));
                }
            }
            println!(
                "| {} | {name} | {:.2} | {:.2} | {:.2} ({w}) | {:.1} | {:.1} | {:.1} |",
                rpath.display(),
                pct(&vg),
                pct(&vr),
                pct(&vf),
                pct(&tg),
                pct(&tr),
                pct(&tf)
            );
        }
    }
    if !breakdown.is_empty() {
        println!("\nR@1 of the queries whose instance has a near-duplicate in the gallery, and of the rest (fused at the w the row's validation gallery chose; test at val-only's):");
        println!("| checkpoint | gallery | queries with / without | global with / without | RRT with / without | fused with / without |");
        println!("|---|---|---|---|---|---|");
        for (p, name, w, n, [g, r, f]) in breakdown {
            println!(
                "| {} | {name} | {} / {} | {:.1} / {:.1} | {:.1} / {:.1} | {:.1} / {:.1} (w {w}) |",
                p.display(),
                n[0],
                n[1],
                g[0],
                g[1],
                r[0],
                r[1],
                f[0],
                f[1]
            );
        }
    }
    Ok(())
}
