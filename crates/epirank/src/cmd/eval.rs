//! `epirank eval`: the paper-style table (R@1, R@10, R@50, mAP) of a
//! descriptor store or a ranking file over a manifest, and `metrics.json`.
//!
//! Protocol (paper Sec. 5.1): every image of the evaluated split queries the
//! rest of that split, itself excluded; positives share its instance.
//! A ranking file is JSONL, one line per query:
//! `{"query": "<manifest path>", "ranked": ["<manifest path>", …]}`; the
//! query may appear in its own list (ignored), and gallery items missing
//! from a partial list rank after all listed ones, in manifest order.
//! `metrics.json` holds `{"R@1", "R@10", "R@50", "mAP"}` in percent, plus
//! counts and per-category rows. These formats are a stable interface.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use epirank_data::manifest::Manifest;
use epirank_retrieval::{
    descriptor_ranks, per_category, ranking_ranks, store, Metrics, QueryRanks,
};
use serde_json::{json, Value};

use epirank_train::output::{emit, write_atomic};

#[derive(Args)]
pub struct EvalArgs {
    /// Manifest (JSONL) of the evaluated images.
    #[arg(long)]
    manifest: PathBuf,
    /// Ranking file (JSONL): {"query": path, "ranked": [path, …]} per line.
    #[arg(long, conflicts_with = "store", required_unless_present = "store")]
    ranking: Option<PathBuf>,
    /// Descriptor store (safetensors + sidecar) made from this manifest.
    #[arg(long)]
    store: Option<PathBuf>,
    /// Output directory for metrics.json.
    #[arg(long)]
    out: PathBuf,
    /// Evaluate only this split (required when the manifest holds several).
    #[arg(long)]
    split: Option<String>,
    /// Cut-offs K of R@K.
    #[arg(long, value_delimiter = ',', default_value = "1,10,50")]
    ks: Vec<usize>,
    /// Overwrite an existing metrics.json.
    #[arg(long)]
    force: bool,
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
            let p = r
                .as_str()
                .with_context(|| format!("{}: \"ranked\" must hold strings", at()))?;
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

pub fn run(args: EvalArgs) -> Result<()> {
    let metrics_path = args.out.join("metrics.json");
    if metrics_path.exists() && !args.force {
        bail!(
            "{} exists: pass --force to overwrite it, or choose another --out",
            metrics_path.display()
        );
    }
    let m = Manifest::read(&args.manifest, None)?;
    let idx = split_indices(&m, args.split.as_deref())?;
    let labels = dense(idx.iter().map(|&i| m.records[i].instance.clone()));
    let cat_names: Vec<String> = idx.iter().map(|&i| m.records[i].category.clone()).collect();
    let categories = dense(cat_names.iter().cloned());
    let (ranks, source): (Vec<QueryRanks>, Value) = if let Some(ranking) = &args.ranking {
        let rankings = read_rankings(ranking, &m, &idx)?;
        (
            ranking_ranks(&rankings, &labels, None)?,
            json!({"ranking": ranking}),
        )
    } else {
        let path = args
            .store
            .as_ref()
            .expect("clap requires --store or --ranking");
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
    };
    let overall = Metrics::from_ranks(&ranks, &args.ks)?;
    let per_cat = per_category(&ranks, &categories, &args.ks)?;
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
    out["manifest"] = json!(args.manifest);
    out["manifest_hash"] = json!(m.hash);
    out["split"] = json!(m.records[idx[0]].split);
    out["per_category"] = Value::Object(cat_json);
    emit(&table(&rows));
    if overall.n_excluded > 0 {
        emit(&format!(
            "({} queries without positives excluded)\n",
            overall.n_excluded
        ));
    }
    write_atomic(
        &metrics_path,
        (serde_json::to_string_pretty(&out)? + "\n").as_bytes(),
    )?;
    emit(&format!("wrote {}\n", metrics_path.display()));
    Ok(())
}
