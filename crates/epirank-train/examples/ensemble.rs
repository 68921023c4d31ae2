//! Diagnostic, not a selection tool: does averaging RRT logits help? For
//! RRT checkpoints trained on the same global model (and so on the same
//! validation split), the validation and test R@1 / mAP of the global
//! ranking, of each RRT alone and of the mean of all their logits, pure
//! and fused (`cos / τ + w · logit`, `w` of `FUSION_WEIGHTS` chosen on
//! validation, as the runs choose it). `--symmetric` adds each pair scored
//! in both orders (`[CLS] q [SEP] r` and `[CLS] r [SEP] q`, the logits
//! averaged), alone and in the ensemble.
//!
//! ```text
//! cargo run --release -p epirank-train --example ensemble -- \
//!     DATA CACHE_DIR GLOBAL_MODEL RRT_MODEL [RRT_MODEL …] [--masked] \
//!     [--symmetric] [--precision fp32|bf16]
//! ```
//! e.g. `runs/co3d-retrieve-500 runs/cache
//! runs/k500/t1/full/seed-0/global-trained/backbone-run/model.safetensors
//! runs/k500/t1/full/seed-0/rrt-frozen/run/model.safetensors
//! runs/ens500/r1/model.safetensors runs/ens500/r2/model.safetensors`.
//! Scoring runs in bf16 unless `--precision fp32` (the runs' own numbers
//! are fp32; bf16 moves R@1 by about 0.1, README "Performance"). The
//! validation split is the `cpu` preset's.
use std::path::PathBuf;

use anyhow::{bail, ensure, Result};
use epirank_model::model::RetrievalModel;
use epirank_model::precision::Precision;
use epirank_train::evaluate::{rescore_as, Order, Rescored, Score};
use epirank_train::experiment::{Globals, PresetName, SettingData, KS};
use tch::Device;

const USAGE: &str = "usage: ensemble DATA CACHE_DIR GLOBAL_MODEL RRT_MODEL [RRT_MODEL …] [--masked] [--symmetric] [--precision fp32|bf16]";

/// The mean of the logits of rescorings of the same queries and top-k.
fn mean_of(parts: &[&Rescored]) -> Result<Rescored> {
    let first = parts.first().expect("at least one rescoring");
    for p in parts {
        ensure!(
            p.queries == first.queries && p.global == first.global,
            "rescorings of different global rankings cannot be averaged"
        );
    }
    let top = (0..first.top.len())
        .map(|q| {
            first.top[q]
                .iter()
                .enumerate()
                .map(|(i, &(j, cos, _))| {
                    let sum: f32 = parts.iter().map(|p| p.top[q][i].2).sum();
                    (j, cos, sum / parts.len() as f32)
                })
                .collect()
        })
        .collect();
    Ok(Rescored {
        n: first.n,
        queries: first.queries.clone(),
        global: first.global.clone(),
        top,
    })
}

/// Validation and test rescorings of one scoring rule.
struct Row {
    name: String,
    val: Rescored,
    test: Rescored,
}

fn main() -> Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let masked = args.iter().any(|a| a == "--masked");
    let symmetric = args.iter().any(|a| a == "--symmetric");
    args.retain(|a| a != "--masked" && a != "--symmetric");
    let mut precision = Precision::Bf16;
    if let Some(i) = args.iter().position(|a| a == "--precision") {
        precision = match args.get(i + 1).map(String::as_str) {
            Some("fp32") => Precision::Fp32,
            Some("bf16") => Precision::Bf16,
            _ => bail!("--precision takes fp32 or bf16\n{USAGE}"),
        };
        args.drain(i..i + 2);
    }
    if let Some(a) = args.iter().find(|a| a.starts_with("--")) {
        bail!("unknown option {a}\n{USAGE}");
    }
    let paths: Vec<PathBuf> = args.iter().map(PathBuf::from).collect();
    let [data, cache, gpath, rrts @ ..] = paths.as_slice() else {
        bail!("{USAGE}");
    };
    if rrts.is_empty() {
        bail!("{USAGE}");
    }
    let preset = PresetName::Cpu.preset();
    let gm = RetrievalModel::load(gpath, Device::Cpu)?;
    let sd = SettingData::for_global(data, cache, masked, preset.val, &gm, gpath, Device::Cpu)?;
    let g = Globals::of(&gm, &sd);
    let orders: &[Order] = if symmetric {
        &[Order::QueryFirst, Order::CandidateFirst]
    } else {
        &[Order::QueryFirst]
    };
    // Per checkpoint, per order: (val, test).
    let mut scored: Vec<Vec<(Rescored, Rescored)>> = Vec::new();
    for (i, p) in rrts.iter().enumerate() {
        let m = RetrievalModel::load(p, Device::Cpu)?;
        let mut per = Vec::new();
        for &o in orders {
            eprintln!("RRT {} of {} ({}), {o:?}", i + 1, rrts.len(), p.display());
            let val = rescore_as(
                &m,
                &sd.val,
                &g.val,
                preset.k,
                Some(sd.val_queries),
                false,
                0,
                precision,
                o,
            )?;
            let test = rescore_as(
                &m, &sd.test, &g.test, preset.k, None, false, 0, precision, o,
            )?;
            per.push((val, test));
        }
        scored.push(per);
    }
    // Averages the (val, test) rescorings of the given checkpoint/order cells.
    let avg = |cells: Vec<&(Rescored, Rescored)>| -> Result<(Rescored, Rescored)> {
        let v: Vec<&Rescored> = cells.iter().map(|c| &c.0).collect();
        let t: Vec<&Rescored> = cells.iter().map(|c| &c.1).collect();
        Ok((mean_of(&v)?, mean_of(&t)?))
    };
    let mut rules: Vec<(String, Vec<&(Rescored, Rescored)>)> = Vec::new();
    for (i, per) in scored.iter().enumerate() {
        rules.push((format!("RRT {}", i + 1), vec![&per[0]]));
        if symmetric {
            rules.push((format!("RRT {}, both orders", i + 1), per.iter().collect()));
        }
    }
    if rrts.len() > 1 {
        let n = rrts.len();
        rules.push((
            format!("mean of {n} RRTs"),
            scored.iter().map(|per| &per[0]).collect(),
        ));
        if symmetric {
            rules.push((
                format!("mean of {n} RRTs, both orders"),
                scored.iter().flatten().collect(),
            ));
        }
    }
    let mut rows = Vec::new();
    for (name, cells) in rules {
        let (val, test) = avg(cells)?;
        rows.push(Row { name, val, test });
    }
    println!("precision {precision:?}; R@1 and mAP in percent; w chosen on validation");
    println!();
    println!("| score | val R@1 | val mAP | test R@1 | test mAP | fused w | fused val R@1 | fused test R@1 | fused test mAP |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let gl = Score::Fused { w: 0.0 };
    let (gv, gt) = (
        rows[0].val.metrics(&sd.val.labels, &KS, gl)?,
        rows[0].test.metrics(&sd.test.labels, &KS, gl)?,
    );
    println!(
        "| global | {:.1} | {:.2} | {:.1} | {:.2} | – | – | – | – |",
        100.0 * gv.r_at_k[0].1,
        100.0 * gv.map,
        100.0 * gt.r_at_k[0].1,
        100.0 * gt.map
    );
    for r in &rows {
        let v = r.val.metrics(&sd.val.labels, &KS, Score::Logit)?;
        let t = r.test.metrics(&sd.test.labels, &KS, Score::Logit)?;
        let (w, fv) = r.val.best_fusion(&sd.val.labels, &KS)?;
        let ft = r.test.metrics(&sd.test.labels, &KS, Score::Fused { w })?;
        println!(
            "| {} | {:.1} | {:.2} | {:.1} | {:.2} | {w} | {:.1} | {:.1} | {:.2} |",
            r.name,
            100.0 * v.r_at_k[0].1,
            100.0 * v.map,
            100.0 * t.r_at_k[0].1,
            100.0 * t.map,
            100.0 * fv.r_at_k[0].1,
            100.0 * ft.r_at_k[0].1,
            100.0 * ft.map
        );
    }
    Ok(())
}
