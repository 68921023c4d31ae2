//! `epirank report --run DIR`: the self-contained HTML page of an
//! `experiment table1` (or `demo`) folder — its table, the
//! precision–recall curves of every row, R@1 by Overlap Score (the paper's
//! Fig. 8) where the dataset has the scores, and every run's learning
//! curves.
//!
//! PR curves and overlap bins come from each row's `ranks.json` (every
//! test query's positive ranks, written when the row was evaluated); a row
//! evaluated by an older epirank has none and is listed as such. A row's
//! PR curve is the mean over its queries (and seeds) of the interpolated
//! precision at recall 0.05, 0.10, …, 1.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use base64::Engine as _;
use epirank_data::manifest::Manifest;
use epirank_retrieval::metrics::{r_at_1_by_overlap, OverlapRecall};
use epirank_retrieval::QueryRanks;
use epirank_train::curves::render_png;
use plotters::prelude::*;
use serde_json::Value;

/// Recall levels of the PR curves.
const LEVELS: usize = 20;

/// One row's queries: its positive ranks, and the test manifest they index.
struct RowRanks {
    manifest: PathBuf,
    ranks: Vec<QueryRanks>,
}

fn read_ranks(path: &Path) -> Result<RowRanks> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: Value = serde_json::from_str(&text)
        .with_context(|| format!("{}: malformed JSON", path.display()))?;
    if v["format"] != epirank_train::experiment::RANKS_FORMAT {
        bail!(
            "{}: format {}, expected {:?}",
            path.display(),
            v["format"],
            epirank_train::experiment::RANKS_FORMAT
        );
    }
    let manifest = PathBuf::from(
        v["manifest"]
            .as_str()
            .with_context(|| format!("{}: no \"manifest\"", path.display()))?,
    );
    let lists = v["positive_ranks"]
        .as_array()
        .with_context(|| format!("{}: no \"positive_ranks\"", path.display()))?;
    let n = lists.len();
    let ranks = lists
        .iter()
        .enumerate()
        .map(|(q, l)| -> Result<QueryRanks> {
            let r: Vec<u32> = l
                .as_array()
                .with_context(|| format!("{}: query {q}: not a list", path.display()))?
                .iter()
                .map(|x| x.as_u64().map(|x| x as u32))
                .collect::<Option<_>>()
                .with_context(|| {
                    format!("{}: query {q}: ranks must be integers", path.display())
                })?;
            Ok(QueryRanks {
                query: q,
                gallery_size: n - 1,
                positive_ranks: r,
            })
        })
        .collect::<Result<_>>()?;
    Ok(RowRanks { manifest, ranks })
}

/// Mean interpolated precision at recall `i / LEVELS`, i = 1..=LEVELS.
fn mean_pr(ranks: &[&QueryRanks]) -> Vec<(f64, f64)> {
    let mut sum = [0.0; LEVELS];
    let mut n = 0usize;
    for r in ranks {
        let pts = epirank_retrieval::metrics::pr_curve(r);
        if pts.is_empty() {
            continue;
        }
        n += 1;
        for (i, s) in sum.iter_mut().enumerate() {
            let level = (i + 1) as f64 / LEVELS as f64;
            *s += pts
                .iter()
                .filter(|p| p.recall >= level - 1e-12)
                .map(|p| p.precision)
                .fold(0.0, f64::max);
        }
    }
    sum.iter()
        .enumerate()
        .map(|(i, s)| ((i + 1) as f64 / LEVELS as f64, s / n.max(1) as f64))
        .collect()
}

fn png_uri(png: &[u8]) -> String {
    format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(png)
    )
}

type Curve = (String, Vec<(f64, f64)>);

/// A line chart of named curves.
fn chart_png(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    curves: &[Curve],
    x: (f64, f64),
) -> Result<Vec<u8>> {
    render_png(720, 420, |root| {
        let e = |e: DrawingAreaErrorKind<_>| anyhow!("drawing: {e}");
        let ys = curves.iter().flat_map(|c| c.1.iter().map(|p| p.1));
        let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
            (a.min(y), b.max(y))
        });
        let (lo, hi) = if lo.is_finite() {
            (
                (lo - 0.05 * (hi - lo + 1e-9)).max(0.0),
                hi + 0.05 * (hi - lo + 1e-9),
            )
        } else {
            (0.0, 1.0)
        };
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(34)
            .y_label_area_size(48)
            .build_cartesian_2d(x.0..x.1, lo..hi)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .light_line_style(WHITE)
            .draw()
            .map_err(e)?;
        let palette = [
            &BLACK,
            &RED,
            &BLUE,
            &GREEN,
            &MAGENTA,
            &CYAN,
            &RGBColor(255, 140, 0),
            &RGBColor(120, 70, 20),
            &RGBColor(128, 128, 128),
        ];
        for (i, (name, pts)) in curves.iter().enumerate() {
            let c = palette[i % palette.len()];
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(e)?
                .label(name.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
                });
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
                .map_err(e)?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::LowerLeft)
            .draw()
            .map_err(e)?;
        Ok(())
    })
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// A markdown table (`| a | b |` lines, the second the rule) as HTML.
fn md_table(md: &str) -> String {
    let mut h = String::from("<table>");
    let mut n = 0;
    for line in md.lines().filter(|l| l.starts_with('|')) {
        n += 1;
        if n == 2 {
            continue;
        }
        let tag = if n == 1 { "th" } else { "td" };
        h += "<tr>";
        for cell in line.trim().trim_matches('|').split('|') {
            let _ = write!(h, "<{tag}>{}</{tag}>", esc(cell.trim()));
        }
        h += "</tr>";
    }
    h += "</table>";
    for line in md
        .lines()
        .filter(|l| !l.starts_with('|') && !l.trim().is_empty())
    {
        let _ = write!(h, "<p class=\"note\">{}</p>", esc(line));
    }
    h
}

/// Every `curves.png` under `dir`, in path order.
fn curve_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<PathBuf> = rd.filter_map(|e| e.ok().map(|e| e.path())).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            curve_files(&p, out);
        } else if p.file_name().is_some_and(|n| n == "curves.png") {
            out.push(p);
        }
    }
}

const STYLE: &str = "body{font-family:sans-serif;margin:24px;color:#222;background:#fafafa}\
h1{font-size:22px}h2{font-size:17px;margin-top:28px}table{border-collapse:collapse;font-size:13px}\
td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}td:first-child,th:first-child{text-align:left}\
.note{color:#666;font-size:12px}figure{margin:8px 0}figcaption{font-size:12px;color:#444}";

/// Writes the report of the experiment folder `run` to `out`; returns the
/// number of rows with stored ranks.
pub fn write_run_report(run: &Path, out: &Path) -> Result<usize> {
    let sp = run.join("summary.json");
    let text = std::fs::read_to_string(&sp).with_context(|| {
        format!(
            "reading {} (is {} an `experiment table1` or `demo` folder?)",
            sp.display(),
            run.display()
        )
    })?;
    let summary: Value =
        serde_json::from_str(&text).with_context(|| format!("{}: malformed JSON", sp.display()))?;
    let rows = summary["rows"]
        .as_array()
        .with_context(|| format!("{}: no \"rows\"", sp.display()))?;
    let table = ["table1.md", "table.md"]
        .iter()
        .find_map(|t| std::fs::read_to_string(run.join(t)).ok())
        .unwrap_or_default();
    let mut h = format!(
        "<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>epirank report: {0}</title><style>{STYLE}</style></head><body><h1>epirank report: {0}</h1>",
        esc(&run.display().to_string())
    );
    h += "<h2>Table</h2>";
    h += &md_table(&table);
    // (setting, label) → every seed's ranks.
    let mut by: BTreeMap<(String, String), Vec<RowRanks>> = BTreeMap::new();
    let mut order: Vec<(String, String)> = Vec::new();
    let mut missing = Vec::new();
    for r in rows {
        let (Some(method), Some(setting)) = (r["method"].as_str(), r["setting"].as_str()) else {
            continue;
        };
        let seed = r["seed"].as_u64().unwrap_or(0);
        let label = r["label"].as_str().unwrap_or(method).to_string();
        let candidates = [
            run.join(setting)
                .join(format!("seed-{seed}"))
                .join(method)
                .join("ranks.json"),
            run.join("rows")
                .join(format!("seed-{seed}"))
                .join(method)
                .join("ranks.json"),
        ];
        match candidates.iter().find(|p| p.is_file()) {
            Some(p) => {
                let key = (setting.to_string(), label);
                if !order.contains(&key) {
                    order.push(key.clone());
                }
                by.entry(key).or_default().push(read_ranks(p)?);
            }
            None => missing.push(format!("{method} ({setting}, seed {seed})")),
        }
    }
    let settings: Vec<String> = {
        let mut s: Vec<String> = order.iter().map(|k| k.0.clone()).collect();
        s.dedup();
        s
    };
    h += "<h2>Precision–recall</h2><p class=\"note\">Mean interpolated precision over every test query (and seed) at recall 0.05 … 1.</p>";
    for st in &settings {
        let curves: Vec<Curve> = order
            .iter()
            .filter(|k| &k.0 == st)
            .map(|k| {
                let all: Vec<&QueryRanks> = by[k].iter().flat_map(|r| r.ranks.iter()).collect();
                (k.1.clone(), mean_pr(&all))
            })
            .collect();
        let png = chart_png(
            &format!("PR curves, {st}"),
            "recall",
            "precision",
            &curves,
            (0.0, 1.0),
        )?;
        let _ = write!(h, "<figure><img src=\"{}\"></figure>", png_uri(&png));
    }
    // R@1 by Overlap Score, from the dataset's scores.
    let mut overlap_html = String::new();
    for st in &settings {
        let mut curves: Vec<Curve> = Vec::new();
        let mut rows_html = String::new();
        let mut header = String::new();
        for k in order.iter().filter(|k| &k.0 == st) {
            let mut pooled: Option<OverlapRecall> = None;
            let (mut r_all, mut s_all, mut all_scores) = (Vec::new(), Vec::new(), Vec::new());
            for rr in &by[k] {
                let Some(scores) = epirank_train::eval::read_overlap(&rr.manifest)? else {
                    continue;
                };
                let m = Manifest::read(&rr.manifest, None)?;
                if m.len() != rr.ranks.len() {
                    bail!(
                        "{}: {} queries ranked, the manifest has {}",
                        rr.manifest.display(),
                        rr.ranks.len(),
                        m.len()
                    );
                }
                for (q, rec) in rr.ranks.iter().zip(&m.records) {
                    if let Some(&x) = scores.get(&rec.instance) {
                        r_all.push(q.clone());
                        s_all.push(x);
                    }
                }
                all_scores = scores.values().copied().collect();
            }
            if !r_all.is_empty() {
                let bins = epirank_train::eval::overlap_bins(&all_scores);
                pooled = Some(r_at_1_by_overlap(&r_all, &s_all, &bins)?);
            }
            let Some(o) = pooled else { continue };
            if header.is_empty() {
                header = o
                    .bins
                    .iter()
                    .map(|b| format!("<th>{:.2}–{:.2}<br>({})</th>", b.lo, b.hi, b.n_queries))
                    .collect();
            }
            let _ = write!(rows_html, "<tr><td>{}</td>", esc(&k.1));
            for b in &o.bins {
                let _ = write!(
                    rows_html,
                    "<td>{}</td>",
                    b.r_at_1.map_or("–".into(), |r| format!("{:.1}", 100.0 * r))
                );
            }
            rows_html += "</tr>";
            curves.push((
                k.1.clone(),
                o.bins
                    .iter()
                    .filter_map(|b| b.r_at_1.map(|r| ((b.lo + b.hi) / 2.0, 100.0 * r)))
                    .collect(),
            ));
        }
        if curves.is_empty() {
            continue;
        }
        let x0 = curves
            .iter()
            .flat_map(|c| c.1.iter().map(|p| p.0))
            .fold(f64::INFINITY, f64::min);
        let x1 = curves
            .iter()
            .flat_map(|c| c.1.iter().map(|p| p.0))
            .fold(f64::NEG_INFINITY, f64::max);
        let png = chart_png(
            &format!("R@1 by Overlap Score, {st}"),
            "Overlap Score (bin centre)",
            "R@1 (%)",
            &curves,
            (x0 - 0.01, x1 + 0.01),
        )?;
        let _ = write!(
            overlap_html,
            "<figure><img src=\"{}\"></figure><table><tr><th>{st}: R@1 by bin (queries)</th>{header}</tr>{rows_html}</table>",
            png_uri(&png)
        );
    }
    if !overlap_html.is_empty() {
        h += "<h2>R@1 by Overlap Score (Fig. 8)</h2><p class=\"note\">Queries binned by their instance's Overlap Score (overlap.json of the dataset), pooled over seeds.</p>";
        h += &overlap_html;
    }
    if !missing.is_empty() {
        let _ = write!(
            h,
            "<p class=\"note\">No stored ranks (evaluated by an older epirank; delete their metrics.json to re-evaluate): {}</p>",
            esc(&missing.join(", "))
        );
    }
    let mut files = Vec::new();
    curve_files(run, &mut files);
    if !files.is_empty() {
        h += "<h2>Learning curves</h2>";
        for f in &files {
            let png = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
            let rel = f.strip_prefix(run).unwrap_or(f);
            let _ = write!(
                h,
                "<figure><img src=\"{}\" width=\"900\"><figcaption>{}</figcaption></figure>",
                png_uri(&png),
                esc(&rel.display().to_string())
            );
        }
    }
    h += "</body></html>\n";
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    epirank_fs::write_atomic(out, h.as_bytes())?;
    Ok(by.values().map(Vec::len).sum())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pr_is_interpolated_and_averaged() {
        // Positives at ranks 1 and 4: precision 1 at recall 0.5, 0.5 at 1.
        let q = QueryRanks {
            query: 0,
            gallery_size: 9,
            positive_ranks: vec![1, 4],
        };
        let c = mean_pr(&[&q]);
        assert_eq!(c.len(), LEVELS);
        assert_eq!(c[LEVELS / 2 - 1], (0.5, 1.0));
        assert_eq!(c[LEVELS - 1], (1.0, 0.5));
        // A perfect query averages in.
        let p = QueryRanks {
            query: 1,
            gallery_size: 9,
            positive_ranks: vec![1, 2],
        };
        assert_eq!(mean_pr(&[&q, &p])[LEVELS - 1], (1.0, 0.75));
    }

    #[test]
    fn markdown_tables_become_html() {
        let h = md_table("| A | B |\n|---|---|\n| x & y | 1.0 |\n\nNote.\n");
        assert!(
            h.contains("<th>A</th><th>B</th>") && h.contains("<td>x &amp; y</td><td>1.0</td>"),
            "{h}"
        );
        assert!(h.contains("Note."));
        assert!(!h.contains("---"));
    }
}
