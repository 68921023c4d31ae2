//! The search report: one self-contained HTML file (every image embedded as
//! a data URI, no script, no network resource) showing, per query, the top
//! results before and after reranking — green borders for matches, red for
//! non-matches where labels exist — and, for a few query–candidate pairs,
//! why the RRT scored them so:
//!
//! - the last layer's cross-attention `A12` (softmax per head over the
//!   candidate's cells, mean over heads) as an s×s grid of s×s patches —
//!   patch (r, c) is where query cell (r, c) attends in the candidate —
//!   beside the ground-truth epipolar guides when both images carry
//!   cameras (paper Fig. 4);
//! - the attention of three query cells upsampled over the candidate image,
//!   with the cell's true epipolar line drawn when cameras exist (Fig. 5);
//! - the same for the best-ranked non-matching candidate, whose attention
//!   has no line to follow (Fig. 6); without labels, the top result is
//!   shown without guides or lines.
//!
//! Images are shown as the network sees them (the test-time resize and
//! central crop), so the grid cells are the tokens' cells.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use base64::Engine as _;
use epirank_data::pipeline::{decode_rgb, test_plan};
use epirank_geometry::{epipolar_guides, fundamental, Camera, GuideRule};
use epirank_model::model::RetrievalModel;
use epirank_model::precision::Precision;
use epirank_model::rrt::HeadReduction;
use image::{imageops::FilterType, Rgb, RgbImage};
use tch::{Device, Kind, Tensor};

use crate::index::Index;
use crate::search::{Hit, Query};

/// One query of the report.
pub struct ReportQuery<'a> {
    pub query: &'a Query,
    /// Its image file.
    pub file: PathBuf,
    /// Its instance, where known (match borders).
    pub label: Option<String>,
    /// Its camera, where known (epipolar lines and guides).
    pub camera: Option<Camera>,
    /// Its results (reranked where a reranker was used).
    pub hits: &'a [Hit],
}

/// What the report shows.
#[derive(Debug, Clone)]
pub struct ReportSpec {
    pub title: String,
    /// Results shown per row.
    pub show_k: usize,
    /// Queries shown.
    pub max_queries: usize,
    /// Queries whose attention figures are drawn (with a reranker).
    pub pairs: usize,
    /// A line describing how the results were made.
    pub subtitle: String,
}

/// Side of the result thumbnails in pixels.
const THUMB: u32 = 96;

/// The network-input view of an image file (test-time plan at `size`) and
/// the camera of that view.
fn network_view(
    file: &Path,
    size: u32,
    camera: Option<&Camera>,
) -> Result<(RgbImage, Option<Camera>)> {
    let (img, _) = decode_rgb(file).with_context(|| format!("reading {}", file.display()))?;
    let (w, h) = img.dimensions();
    let plan = test_plan(w, h, size);
    let view = plan.apply(&img)?;
    let cam = match camera {
        Some(c) if (c.width, c.height) == (w, h) => Some(plan.transform()?.apply_to_camera(c)?),
        _ => None,
    };
    Ok((view, cam))
}

/// The PNG file bytes of an image.
pub fn png_bytes(img: &RgbImage) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .context("encoding PNG")?;
    Ok(bytes)
}

fn png_uri(img: &RgbImage) -> Result<String> {
    let bytes = png_bytes(img)?;
    Ok(format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(&bytes)
    ))
}

/// A perceptual dark-to-bright colour map (approximately inferno).
fn heat(t: f32) -> Rgb<u8> {
    const STOPS: [[f32; 3]; 5] = [
        [0.0, 0.0, 4.0],
        [87.0, 16.0, 110.0],
        [188.0, 55.0, 84.0],
        [249.0, 142.0, 9.0],
        [252.0, 255.0, 164.0],
    ];
    let t = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let i = (t.floor() as usize).min(STOPS.len() - 2);
    let f = t - i as f32;
    let c = |k: usize| (STOPS[i][k] * (1.0 - f) + STOPS[i + 1][k] * f).round() as u8;
    Rgb([c(0), c(1), c(2)])
}

/// An s×s grid of s×s patches (`rows[i * n + j]`, patch i, cell j), each
/// patch scaled by its own maximum.
fn grid_image(rows: &[f32], s: usize, cell: u32) -> RgbImage {
    let n = s * s;
    let gap = 2;
    let side = s as u32 * (s as u32 * cell + gap) + gap;
    let mut img = RgbImage::from_pixel(side, side, Rgb([255, 255, 255]));
    for i in 0..n {
        let row = &rows[i * n..(i + 1) * n];
        let max = row.iter().cloned().fold(0.0f32, f32::max).max(1e-12);
        let (pr, pc) = ((i / s) as u32, (i % s) as u32);
        for (j, &v) in row.iter().enumerate() {
            let (yr, xc) = ((j / s) as u32, (j % s) as u32);
            let x0 = gap + pc * (s as u32 * cell + gap) + xc * cell;
            let y0 = gap + pr * (s as u32 * cell + gap) + yr * cell;
            let colour = heat(v / max);
            for y in y0..y0 + cell {
                for x in x0..x0 + cell {
                    img.put_pixel(x, y, colour);
                }
            }
        }
    }
    img
}

/// Draws the line `a x + b y + c = 0` over `img`.
pub fn draw_line(img: &mut RgbImage, l: [f64; 3], colour: Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let [a, b, c] = l;
    let mut put = |x: i64, y: i64| {
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
            let (px, py) = (x + dx, y + dy);
            if (0..w).contains(&px) && (0..h).contains(&py) {
                img.put_pixel(px as u32, py as u32, colour);
            }
        }
    };
    if b.abs() >= a.abs() {
        for x in 0..w {
            let y = -(a * x as f64 + c) / b;
            if y.is_finite() {
                put(x, y.round() as i64);
            }
        }
    } else {
        for y in 0..h {
            let x = -(b * y as f64 + c) / a;
            if x.is_finite() {
                put(x.round() as i64, y);
            }
        }
    }
}

/// Outlines cell `i` of an s×s grid over `img`.
fn draw_cell(img: &mut RgbImage, i: usize, s: usize, colour: Rgb<u8>) {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let (r, c) = ((i / s) as f64, (i % s) as f64);
    let (x0, x1) = (
        (c * w / s as f64) as u32,
        ((c + 1.0) * w / s as f64) as u32 - 1,
    );
    let (y0, y1) = (
        (r * h / s as f64) as u32,
        ((r + 1.0) * h / s as f64) as u32 - 1,
    );
    for t in 0..2 {
        for x in x0..=x1 {
            img.put_pixel(x, (y0 + t).min(y1), colour);
            img.put_pixel(x, y1.saturating_sub(t).max(y0), colour);
        }
        for y in y0..=y1 {
            img.put_pixel((x0 + t).min(x1), y, colour);
            img.put_pixel(x1.saturating_sub(t).max(x0), y, colour);
        }
    }
}

/// `img` darkened where the s×s attention `att` is low (bilinear upsampling).
fn overlay(img: &RgbImage, att: &[f32], s: usize) -> RgbImage {
    let max = att.iter().cloned().fold(0.0f32, f32::max).max(1e-12);
    let small = RgbImage::from_fn(s as u32, s as u32, |x, y| {
        let v = (255.0 * att[y as usize * s + x as usize] / max).round() as u8;
        Rgb([v, v, v])
    });
    let up = image::imageops::resize(&small, img.width(), img.height(), FilterType::Triangle);
    RgbImage::from_fn(img.width(), img.height(), |x, y| {
        let a = up.get_pixel(x, y)[0] as f32 / 255.0;
        let p = img.get_pixel(x, y);
        let h = heat(a);
        let mix = |k: usize| (p[k] as f32 * (0.25 + 0.35 * a) + h[k] as f32 * 0.4 * a) as u8;
        Rgb([mix(0), mix(1), mix(2)])
    })
}

/// The cell centre of token `i` in an `w × h` network input (DESIGN.md).
fn cell_centre(i: usize, s: usize, w: u32, h: u32) -> [f64; 3] {
    let (r, c) = ((i / s) as f64, (i % s) as f64);
    [
        (c + 0.5) * w as f64 / s as f64 - 0.5,
        (r + 0.5) * h as f64 / s as f64 - 0.5,
        1.0,
    ]
}

/// Softmaxed last-layer attention `A12` `[s², s²]` of a pair of token maps.
fn attention(model: &RetrievalModel, q: &Tensor, c: &Tensor, s: i64) -> Result<Vec<f32>> {
    let device = model.vs.device();
    let grid = |t: &Tensor| -> Tensor {
        let d = t.size()[1];
        t.view([1, s, s, d])
            .permute([0, 3, 1, 2])
            .contiguous()
            .to_device(device)
    };
    let out = tch::no_grad(|| {
        model
            .matcher
            .forward(&grid(q), &grid(c), None, Some(HeadReduction::PerHead))
    });
    let a = out
        .a12
        .context("attention requested")?
        .softmax(-1, Kind::Float)
        .mean_dim(1, false, Kind::Float)
        .squeeze_dim(0);
    Ok(Vec::<f32>::try_from(
        a.to_device(Device::Cpu).flatten(0, -1),
    )?)
}

struct Thumbs<'a> {
    index: &'a Index,
    cache: HashMap<usize, String>,
}

impl Thumbs<'_> {
    fn of(&mut self, i: usize) -> Result<String> {
        if let Some(u) = self.cache.get(&i) {
            return Ok(u.clone());
        }
        let file = self.index.info.root.join(&self.index.records[i].path);
        let (v, _) = network_view(&file, self.index.info.image_size, None)?;
        let u = png_uri(&image::imageops::resize(
            &v,
            THUMB,
            THUMB,
            FilterType::Triangle,
        ))?;
        self.cache.insert(i, u.clone());
        Ok(u)
    }
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

const STYLE: &str = "body{font-family:sans-serif;margin:24px;color:#222;background:#fafafa}\
h1{font-size:22px}h2{font-size:17px;margin-top:28px}h3{font-size:14px;margin:10px 0 4px}\
.row{display:flex;gap:6px;align-items:flex-start;flex-wrap:wrap}\
figure{margin:0;text-align:center;font-size:11px}\
figure img{display:block;border:4px solid #bbb}\
.match img{border-color:#2a2}.non img{border-color:#d22}.query img{border-color:#36c}\
.label{width:110px;font-size:12px;padding-top:30px}\
.pair{display:flex;gap:16px;flex-wrap:wrap;align-items:flex-start}\
.note{color:#666;font-size:12px}";

/// Writes the report (module docs) to `out`.
pub fn write_report(
    out: &Path,
    index: &Index,
    queries: &[ReportQuery],
    model: Option<&RetrievalModel>,
    spec: &ReportSpec,
) -> Result<()> {
    let mut thumbs = Thumbs {
        index,
        cache: HashMap::new(),
    };
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{}</title><style>{STYLE}</style></head><body><h1>{}</h1><p class=\"note\">{}</p>",
        esc(&spec.title),
        esc(&spec.title),
        esc(&spec.subtitle)
    );
    h += "<p class=\"note\">Blue: the query. Green border: same instance as the query; red: another instance; grey: unknown. Images as the network sees them (resize + central crop).</p>";
    let reranked = queries
        .iter()
        .any(|q| q.hits.iter().any(|x| x.rerank.is_some()));
    let mut figures = 0;
    for q in queries.iter().take(spec.max_queries) {
        let (qv, qcam) = network_view(&q.file, index.info.image_size, q.camera.as_ref())
            .with_context(|| format!("the query {}", q.query.name))?;
        let _ = write!(h, "<h2>{}</h2><div class=\"row\">", esc(&q.query.name));
        let _ = write!(
            h,
            "<figure class=\"query\"><img src=\"{}\" width=\"{THUMB}\" height=\"{THUMB}\"><figcaption>query</figcaption></figure></div>",
            png_uri(&image::imageops::resize(&qv, THUMB, THUMB, FilterType::Triangle))?
        );
        let class = |i: usize| match &q.label {
            Some(l) if *l == index.records[i].instance => "match",
            Some(_) => "non",
            None => "",
        };
        let mut before: Vec<&Hit> = q.hits.iter().collect();
        before.sort_by(|a, b| b.global.total_cmp(&a.global).then(a.index.cmp(&b.index)));
        let mut rows: Vec<(&str, Vec<&Hit>)> = vec![("global ranking", before)];
        if reranked {
            rows.push(("reranked", q.hits.iter().collect()));
        }
        for (name, list) in rows {
            let _ = write!(h, "<div class=\"row\"><div class=\"label\">{name}</div>");
            for (r, hit) in list.iter().take(spec.show_k).enumerate() {
                let score = match hit.rerank {
                    Some(v) if name == "reranked" => format!("{v:.2}"),
                    _ => format!("cos {:.3}", hit.global),
                };
                let _ = write!(
                    h,
                    "<figure class=\"{}\"><img src=\"{}\" width=\"{THUMB}\" height=\"{THUMB}\" title=\"{}\"><figcaption>{} · {score}</figcaption></figure>",
                    class(hit.index),
                    thumbs.of(hit.index)?,
                    esc(&index.records[hit.index].path),
                    r + 1
                );
            }
            h += "</div>";
        }
        if let (Some(m), Some(ql), Some(local)) = (model, &q.query.local, &index.local) {
            if figures < spec.pairs {
                figures += 1;
                // The best-ranked match (or the top result without labels)
                // and the best-ranked non-match.
                let top = q
                    .hits
                    .iter()
                    .find(|x| class(x.index) == "match")
                    .or(q.hits.first().filter(|_| q.label.is_none()));
                let non = q.hits.iter().find(|x| class(x.index) == "non");
                for (what, hit, matching) in [
                    ("matching pair", top, q.label.is_some()),
                    ("non-matching pair", non, false),
                ] {
                    let Some(hit) = hit else { continue };
                    h +=
                        &pair_figure(index, m, &qv, qcam.as_ref(), ql, local, hit, what, matching)?;
                }
            }
        }
    }
    h += "</body></html>\n";
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    epirank_fs::write_atomic(out, h.as_bytes())?;
    Ok(())
}

/// Indexes the images of `manifest` with `model` into `index_dir`
/// (resumable) and writes the report of `queries` of its images (spread
/// evenly over the manifest) searched against it, the global top
/// `rerank_k` rescored by `model` with `score`: what the demo shows of its
/// reranker.
#[allow(clippy::too_many_arguments)]
pub fn index_and_report(
    manifest: &Path,
    model: &Path,
    index_dir: &Path,
    report: &Path,
    queries: usize,
    rerank_k: usize,
    score: epirank_train::evaluate::Score,
    device: Device,
) -> Result<()> {
    use crate::index::{build_index, IndexConfig, Source};
    use crate::search::{search, Reranker, SearchOptions};
    let name = model.to_string_lossy().into_owned();
    build_index(&IndexConfig::new(
        Source::Manifest(manifest.to_path_buf()),
        name.clone(),
        index_dir.to_path_buf(),
        device,
    ))?;
    let index = Index::open(index_dir)?;
    let ex = epirank_train::extract::Extractor::new(&name, index.info.image_size, device)?;
    let n = index.len();
    let step = (n / queries.max(1)).max(1);
    let picked: Vec<usize> = (0..n).step_by(step).take(queries).collect();
    let qs: Vec<Query> = picked
        .iter()
        .map(|&i| Query::from_index(&index, i, index.records[i].path.clone()))
        .collect();
    let rr = Reranker::new(&ex.model, score, Precision::Fp32);
    let opt = SearchOptions {
        k: rerank_k.max(8),
        rerank_k,
    };
    let results = search(&index, &qs, Some(&rr), &opt)?;
    let rq: Vec<ReportQuery> = qs
        .iter()
        .zip(&results)
        .zip(&picked)
        .map(|((q, hits), &i)| ReportQuery {
            query: q,
            file: index.info.root.join(&index.records[i].path),
            label: Some(index.records[i].instance.clone()),
            camera: index.records[i].camera.clone(),
            hits,
        })
        .collect();
    let spec = ReportSpec {
        title: format!("epirank: the reranker {}", model.display()),
        subtitle: format!(
            "{} queries of {} against its {} images; the global top {rerank_k} reranked ({})",
            qs.len(),
            manifest.display(),
            n,
            match score {
                epirank_train::evaluate::Score::Logit => "match logit".to_string(),
                epirank_train::evaluate::Score::Fused { w } => format!("cos / 0.05 + {w} · logit"),
            }
        ),
        show_k: 8,
        max_queries: queries,
        pairs: 2,
    };
    write_report(report, &index, &rq, Some(&ex.model), &spec)
}

/// The attention figures (Fig. 4–6) of the query and one candidate.
#[allow(clippy::too_many_arguments)]
fn pair_figure(
    index: &Index,
    model: &RetrievalModel,
    qv: &RgbImage,
    qcam: Option<&Camera>,
    ql: &Tensor,
    local: &Tensor,
    hit: &Hit,
    what: &str,
    matching: bool,
) -> Result<String> {
    let s = index.info.grid as usize;
    let n = s * s;
    let rec = &index.records[hit.index];
    let (cv, ccam) = network_view(
        &index.info.root.join(&rec.path),
        index.info.image_size,
        rec.camera.as_ref(),
    )?;
    let att = attention(model, ql, &local.get(hit.index as i64), s as i64)?;
    // Epipolar geometry only relates views of one object: a non-matching
    // pair's cameras are of different scenes.
    let f = match (qcam, &ccam) {
        (Some(a), Some(b)) if matching => fundamental(a, b).ok(),
        _ => None,
    };
    let guides = f.as_ref().and_then(|f| {
        epipolar_guides(f, qv.dimensions(), cv.dimensions(), s, GuideRule::Band).ok()
    });
    let cell = if s > 10 { 2 } else { 5 };
    let mut h = format!(
        "<h3>{what}: {} (RRT score {})</h3><div class=\"pair\">",
        esc(&rec.path),
        hit.rerank.map_or("–".to_string(), |v| format!("{v:.2}"))
    );
    let _ = write!(
        h,
        "<figure><img src=\"{}\"><figcaption>predicted cross-attention A12 (query cell → candidate cells)</figcaption></figure>",
        png_uri(&grid_image(&att, s, cell))?
    );
    if let Some(g) = &guides {
        let gt: Vec<f32> = g.g12.iter().map(|&v| v as f32).collect();
        let _ = write!(
            h,
            "<figure><img src=\"{}\"><figcaption>ground-truth epipolar guides G12</figcaption></figure>",
            png_uri(&grid_image(&gt, s, cell))?
        );
    }
    h += "</div><div class=\"pair\">";
    let picks = [n / 2, (s / 4) * s + s / 4, (3 * s / 4) * s + 3 * s / 4];
    let colours = [
        Rgb([60, 200, 255]),
        Rgb([120, 255, 120]),
        Rgb([255, 120, 220]),
    ];
    let mut qmark = qv.clone();
    for (&i, &c) in picks.iter().zip(&colours) {
        draw_cell(&mut qmark, i, s, c);
    }
    let _ = write!(
        h,
        "<figure><img src=\"{}\"><figcaption>query cells</figcaption></figure>",
        png_uri(&qmark)?
    );
    for (&i, &c) in picks.iter().zip(&colours) {
        let mut o = overlay(&cv, &att[i * n..(i + 1) * n], s);
        if let Some(f) = &f {
            let x = cell_centre(i, s, qv.width(), qv.height());
            let l = [
                f[(0, 0)] * x[0] + f[(0, 1)] * x[1] + f[(0, 2)],
                f[(1, 0)] * x[0] + f[(1, 1)] * x[1] + f[(1, 2)],
                f[(2, 0)] * x[0] + f[(2, 1)] * x[1] + f[(2, 2)],
            ];
            draw_line(&mut o, l, c);
        }
        let _ = write!(
            h,
            "<figure><img src=\"{}\"><figcaption>attention of the {} cell{}</figcaption></figure>",
            png_uri(&o)?,
            match c.0 {
                [60, 200, 255] => "blue",
                [120, 255, 120] => "green",
                _ => "pink",
            },
            if f.is_some() {
                ", its true epipolar line"
            } else {
                ""
            }
        );
    }
    h += "</div>";
    Ok(h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heat_spans_dark_to_bright() {
        let (a, b) = (heat(0.0), heat(1.0));
        assert!(a.0.iter().map(|&v| v as u32).sum::<u32>() < 10);
        assert!(b.0.iter().map(|&v| v as u32).sum::<u32>() > 600);
        assert_eq!(heat(2.0), b);
    }

    #[test]
    fn grid_patch_order_is_query_cell_then_candidate_cell() {
        // s = 2: only query cell 1 attends, to candidate cell 2.
        let mut rows = vec![0.0f32; 16];
        rows[4 + 2] = 1.0;
        let img = grid_image(&rows, 2, 3);
        // Patch (0, 1), cell (1, 0): x = 2 + 1 * (2*3 + 2) + 0, y = 2 + 0 + 3.
        let bright = heat(1.0);
        assert_eq!(*img.get_pixel(2 + 8, 2 + 3), bright);
        // Query cell 0's patch stays dark (its row is all zero).
        assert_ne!(*img.get_pixel(2, 2), bright);
    }

    #[test]
    fn line_is_drawn_where_it_crosses() {
        let mut img = RgbImage::new(20, 10);
        // y = 4
        draw_line(&mut img, [0.0, 1.0, -4.0], Rgb([255, 0, 0]));
        assert_eq!(*img.get_pixel(7, 4), Rgb([255, 0, 0]));
        assert_eq!(*img.get_pixel(7, 8), Rgb([0, 0, 0]));
        // x = 3 (steep)
        draw_line(&mut img, [1.0, 0.0, -3.0], Rgb([0, 255, 0]));
        assert_eq!(*img.get_pixel(3, 9), Rgb([0, 255, 0]));
    }
}
