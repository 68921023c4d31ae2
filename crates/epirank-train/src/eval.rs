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
//! counts and per-category rows. These formats are a stable interface.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use epirank_data::manifest::Manifest;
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
    let mut out = overall.to_json();
    out["source"] = source;
    out["manifest"] = json!(manifest_path);
    out["manifest_hash"] = json!(m.hash);
    out["split"] = json!(m.records[idx[0]].split);
    out["per_category"] = Value::Object(cat_json);
    Ok(Evaluation {
        json: out,
        table: table(&rows),
        excluded: overall.n_excluded,
    })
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
