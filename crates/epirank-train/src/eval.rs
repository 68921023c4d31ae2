//! Evaluation of a manifest's split from a descriptor store or a ranking
//! file (`epirank eval`): the paper-style table (R@1, R@10, R@50, mAP),
//! overall and per category, and the `metrics.json` document.
//!
//! Protocol (paper Sec. 5.1): every image of the evaluated split queries the
//! rest of that split, itself excluded; positives share its instance.
//! A ranking file is JSONL, one line per query:
//! `{"query": "<manifest path>", "ranked": ["<manifest path>", …]}` (or the
//! result objects `{"path": …, …}` of `epirank search`); the query may
//! appear in its own list (ignored), and gallery items missing from a
//! partial list rank after all listed ones, in manifest order.
//! `metrics.json` holds `{"R@1", "R@10", "R@50", "mAP"}` in percent, plus
//! counts and per-category rows, and — where the dataset folder has the
//! instances' Overlap Scores (`overlap.json`, Appendix E) — R@1 by
//! overlap bin (`r1_by_overlap`). These formats are a stable interface.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use epirank_data::manifest::Manifest;
use epirank_retrieval::metrics::{r_at_1_by_overlap, OverlapBins, OverlapRecall};
use epirank_retrieval::{
    descriptor_ranks, per_category, ranking_ranks, store, Metrics, QueryRanks,
};
use serde_json::{json, Value};

/// What is ranked: a descriptor store of the manifest, or a ranking file.
#[derive(Debug, Clone)]
pub enum Ranked {
    Store(PathBuf),
    RankingFile(PathBuf),
}

/// The evaluation of one split.
pub struct Evaluation {
    /// The `metrics.json` document.
    pub json: Value,
    /// The markdown table, overall then per category.
    pub table: String,
    /// Queries without a positive (excluded from every metric).
    pub excluded: usize,
}

/// Evaluates the split `split` of `manifest_path` (the only one when
/// `None`) ranked by `ranked`, at the cut-offs `ks`.
pub fn evaluate(
    manifest_path: &Path,
    ranked: &Ranked,
    split: Option<&str>,
    ks: &[usize],
) -> Result<Evaluation> {
    let m = Manifest::read(manifest_path, None)?;
    let idx = split_indices(&m, split)?;
    let labels = dense(idx.iter().map(|&i| m.records[i].instance.clone()));
    let cat_names: Vec<String> = idx.iter().map(|&i| m.records[i].category.clone()).collect();
    let categories = dense(cat_names.iter().cloned());
    let (ranks, source): (Vec<QueryRanks>, Value) = match ranked {
        Ranked::RankingFile(ranking) => {
            let rankings = read_rankings(ranking, &m, &idx)?;
            (
                ranking_ranks(&rankings, &labels, None)?,
                json!({"ranking": ranking}),
            )
        }
        Ranked::Store(path) => {
            let meta = store::read_meta(path)?;
            store::check_store(path, &meta, &m.hash, None)?;
            let g = store::read_global(path)?;
            if g.n != m.len() {
                bail!(
                    "{}: {} descriptors for {} manifest records",
                    path.display(),
                    g.n,
                    m.len()
                );
            }
            let desc: Vec<f32> = idx
                .iter()
                .flat_map(|&i| g.data[i * g.dim..(i + 1) * g.dim].iter().copied())
                .collect();
            (
                descriptor_ranks(&desc, g.dim, &labels, None)?,
                json!({"store": path, "model": meta.model_hash}),
            )
        }
    };
    let overall = Metrics::from_ranks(&ranks, ks)?;
    let per_cat = per_category(&ranks, &categories, ks)?;
    let mut cat_label: BTreeMap<u32, &str> = BTreeMap::new();
    for (c, n) in categories.iter().zip(&cat_names) {
        cat_label.entry(*c).or_insert(n);
    }
    let mut rows = vec![("all".to_string(), &overall)];
    let mut cat_json = serde_json::Map::new();
    for c in &per_cat {
        if let Some(mm) = &c.metrics {
            rows.push((cat_label[&c.category].to_string(), mm));
            cat_json.insert(cat_label[&c.category].to_string(), mm.to_json());
        }
    }
    let by_overlap = overlap_recall(manifest_path, &m, &idx, &ranks)?;
    let mut out = overall.to_json();
    out["source"] = source;
    out["manifest"] = json!(manifest_path);
    out["manifest_hash"] = json!(m.hash);
    out["split"] = json!(m.records[idx[0]].split);
    out["per_category"] = Value::Object(cat_json);
    let mut text = table(&rows);
    if let Some(o) = &by_overlap {
        out["r1_by_overlap"] = serde_json::to_value(o)?;
        text += &overlap_table(o);
    }
    Ok(Evaluation {
        json: out,
        table: text,
        excluded: overall.n_excluded,
    })
}

/// R@1 by Overlap-Score bin (Appendix E; bins: [`overlap_bins`]) where
/// the dataset folder has the scores (`overlap.json` beside the manifest,
/// written by `epirank dataset co3d-retrieve`); queries of instances
/// without a score are left out.
fn overlap_recall(
    manifest_path: &Path,
    m: &Manifest,
    idx: &[usize],
    ranks: &[QueryRanks],
) -> Result<Option<OverlapRecall>> {
    let Some(scores) = read_overlap(manifest_path)? else {
        return Ok(None);
    };
    let (mut r, mut os) = (Vec::new(), Vec::new());
    for (k, &i) in idx.iter().enumerate() {
        if let Some(&x) = scores.get(&m.records[i].instance) {
            r.push(ranks[k].clone());
            os.push(x);
        }
    }
    if r.is_empty() {
        return Ok(None);
    }
    let all: Vec<f64> = scores.values().copied().collect();
    Ok(Some(r_at_1_by_overlap(&r, &os, &overlap_bins(&all))?))
}

/// The instances' Overlap Scores of the dataset folder of `manifest_path`
/// (`overlap.json` beside it), if it has them.
pub fn read_overlap(manifest_path: &Path) -> Result<Option<BTreeMap<String, f64>>> {
    let file = manifest_path
        .parent()
        .unwrap_or_else(|| Path::new("."))
        .join(epirank_data::co3d_retrieve::OVERLAP_FILE);
    if !file.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let v: Value = serde_json::from_str(&text)
        .with_context(|| format!("{}: malformed JSON", file.display()))?;
    if v["format"] != epirank_data::co3d_retrieve::OVERLAP_FORMAT {
        bail!(
            "{}: format {}, expected {:?}",
            file.display(),
            v["format"],
            epirank_data::co3d_retrieve::OVERLAP_FORMAT
        );
    }
    let scores = v["instances"]
        .as_object()
        .with_context(|| format!("{}: missing object field \"instances\"", file.display()))?;
    let mut out = BTreeMap::new();
    for (k, x) in scores {
        let x = x
            .as_f64()
            .filter(|x| x.is_finite())
            .with_context(|| format!("{}: the score of {k:?} is not a number", file.display()))?;
        out.insert(k.clone(), x);
    }
    Ok(Some(out))
}

/// Appendix E's rule for the bins: 10 uniform bins between limits outside
/// which fewer than 1 % of the instances fall — [0.2, 0.8] on CO3D; here
/// the 1st and 99th percentiles of the dataset's scores (to 0.01), since a
/// synthetic benchmark's views overlap differently. The paper's own bins
/// when the percentiles do not give a range.
pub fn overlap_bins(scores: &[f64]) -> OverlapBins {
    let mut v: Vec<f64> = scores.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    if v.len() < 2 {
        return OverlapBins::default();
    }
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    let (lo, hi) = (
        (q(0.01) * 100.0).floor() / 100.0,
        (q(0.99) * 100.0).ceil() / 100.0,
    );
    OverlapBins::uniform(lo, hi, 10).unwrap_or_default()
}

fn overlap_table(o: &OverlapRecall) -> String {
    let mut s = String::from("\n| Overlap Score | queries |    R@1 |\n|---|---|---|\n");
    let row = |b: &epirank_retrieval::metrics::BinRecall, name: String| {
        format!(
            "| {name} | {} | {} |\n",
            b.n_queries,
            b.r_at_1
                .map_or("–".to_string(), |r| format!("{:>6.2}", 100.0 * r))
        )
    };
    s += &row(&o.below, format!("< {:.2}", o.below.hi));
    for b in &o.bins {
        s += &row(b, format!("{:.2}–{:.2}", b.lo, b.hi));
    }
    s += &row(&o.above, format!("> {:.2}", o.above.lo));
    s
}

/// Indices of the manifest records in the evaluated split.
fn split_indices(m: &Manifest, split: Option<&str>) -> Result<Vec<usize>> {
    let splits: std::collections::BTreeSet<&str> =
        m.records.iter().map(|r| r.split.as_str()).collect();
    let chosen = match split {
        Some(s) if splits.contains(s) => s.to_string(),
        Some(s) => bail!(
            "{}: no records of split {s:?} (splits: {splits:?})",
            m.source.display()
        ),
        None if splits.len() == 1 => splits.iter().next().expect("one split").to_string(),
        None => bail!(
            "{} holds the splits {splits:?}: pass --split",
            m.source.display()
        ),
    };
    Ok((0..m.len())
        .filter(|&i| m.records[i].split == chosen)
        .collect())
}

fn dense(values: impl Iterator<Item = String>) -> Vec<u32> {
    let mut ids = BTreeMap::new();
    values
        .map(|v| {
            let n = ids.len() as u32;
            *ids.entry(v).or_insert(n)
        })
        .collect()
}

/// Reads a ranking file into per-query rankings over the evaluated items
/// (indices into `idx`).
fn read_rankings(path: &Path, m: &Manifest, idx: &[usize]) -> Result<Vec<Vec<u32>>> {
    let pos: BTreeMap<&str, u32> = idx
        .iter()
        .enumerate()
        .map(|(k, &i)| (m.records[i].path.as_str(), k as u32))
        .collect();
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out: Vec<Option<Vec<u32>>> = vec![None; idx.len()];
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let at = || format!("{} line {}", path.display(), n + 1);
        let v: Value =
            serde_json::from_str(line).with_context(|| format!("{}: malformed JSON", at()))?;
        let q = v["query"]
            .as_str()
            .with_context(|| format!("{}: missing string field \"query\"", at()))?;
        let &qi = pos.get(q).with_context(|| {
            format!(
                "{}: query {q:?} is not in the evaluated split of {}",
                at(),
                m.source.display()
            )
        })?;
        let ranked = v["ranked"]
            .as_array()
            .with_context(|| format!("{}: missing array field \"ranked\"", at()))?;
        let mut list = Vec::with_capacity(ranked.len());
        let mut seen = std::collections::BTreeSet::new();
        for r in ranked {
            // A path, or a result object of `epirank search` ({"path": …, …}).
            let p = r.as_str().or_else(|| r["path"].as_str()).with_context(|| {
                format!(
                    "{}: \"ranked\" must hold paths or {{\"path\": …}} objects",
                    at()
                )
            })?;
            let &g = pos.get(p).with_context(|| {
                format!("{}: ranked item {p:?} is not in the evaluated split", at())
            })?;
            if !seen.insert(g) {
                bail!("{}: {p:?} is ranked twice", at());
            }
            list.push(g);
        }
        if out[qi as usize].replace(list).is_some() {
            bail!("{}: query {q:?} appears twice", at());
        }
    }
    let missing: Vec<&str> = out
        .iter()
        .enumerate()
        .filter(|(_, r)| r.is_none())
        .map(|(k, _)| m.records[idx[k]].path.as_str())
        .collect();
    if !missing.is_empty() {
        bail!(
            "{}: {} of {} queries have no ranking line, e.g. {:?}",
            path.display(),
            missing.len(),
            idx.len(),
            &missing[..missing.len().min(3)]
        );
    }
    Ok(out.into_iter().map(|r| r.expect("checked above")).collect())
}

fn table(rows: &[(String, &Metrics)]) -> String {
    let ks: Vec<usize> = rows
        .first()
        .map(|(_, m)| m.r_at_k.iter().map(|&(k, _)| k).collect())
        .unwrap_or_default();
    let mut s = format!("| {:<20} |", "");
    for k in &ks {
        s += &format!(" {:>6} |", format!("R@{k}"));
    }
    s += "    mAP |\n|";
    s += &"-".repeat(22);
    s += "|";
    for _ in 0..=ks.len() {
        s += "--------|";
    }
    s.push('\n');
    for (name, m) in rows {
        s += &format!("| {name:<20} |");
        for &(_, r) in &m.r_at_k {
            s += &format!(" {:>6.2} |", 100.0 * r);
        }
        s += &format!(" {:>6.2} |\n", 100.0 * m.map);
    }
    s
}
