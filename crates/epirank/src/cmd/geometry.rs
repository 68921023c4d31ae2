//! `epirank geometry …`: the fundamental matrix and epipolar guides of a
//! camera pair given as `pair.json` (`{"cameras": [cam1, cam2]}`, the
//! manifest camera schema of DESIGN.md).
//!
//! Output formats are a stable interface:
//! - `fundamental` prints `{"f": [[…],[…],[…]]}` (row-major, `x₂ᵀ F x₁ = 0`,
//!   unit Frobenius norm, largest entry positive);
//! - `guide --json` prints `{"grid": s, "rule": …, "g12": [[0|1 …] …], "g21": …}`,
//!   rows indexed by the source cell (row-major cell index);
//! - `estimate --json` prints `{"f": [[…],[…],[…]] | null, "matches": n,
//!   "inliers": m, "reliable": bool}` (`F` from the images alone: SIFT,
//!   ratio + mutual matching, MAGSAC++; original pixels of each image).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use epirank_data::pseudo::gray_view;
use epirank_geometry::estimate::{estimate, Estimate, EstimatorConfig};
use epirank_geometry::{
    camera_pair_from_json, epipolar_guides, fundamental, json::matrix3_to_json, EpipolarGuides,
    GuideRule,
};
use image::{Rgb, RgbImage};
use serde_json::json;

use epirank_train::output::{emit, write_atomic};

#[derive(Args)]
pub struct GeometryArgs {
    #[command(subcommand)]
    command: GeometryCommand,
}

#[derive(Subcommand)]
enum GeometryCommand {
    /// Print the fundamental matrix F (x₂ᵀ F x₁ = 0) of a camera pair as JSON.
    Fundamental {
        /// Camera pair: {"cameras": [cam1, cam2]}.
        #[arg(long)]
        cameras: PathBuf,
    },
    /// Rasterise the epipolar guides G12 and G21 of a camera pair.
    Guide {
        /// Camera pair: {"cameras": [cam1, cam2]}.
        #[arg(long)]
        cameras: PathBuf,
        /// Feature grid size s (7 at 224 px, 14 at 448 px).
        #[arg(long, default_value_t = 7)]
        grid: usize,
        /// Inclusion rule: `band` (exact for cells) or `centre-line`.
        #[arg(long, value_enum, default_value_t = Rule::Band)]
        rule: Rule,
        /// Margin in cell sizes for `--rule centre-line`.
        #[arg(long, default_value_t = 0.0)]
        margin: f64,
        /// Write a PNG laid out as the paper's Fig. 7: an s×s grid of s×s patches.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the guides as JSON instead of a text picture.
        #[arg(long)]
        json: bool,
    },
    /// Estimate F (x₂ᵀ F x₁ = 0) from two images alone: SIFT, ratio + mutual
    /// matching, MAGSAC++. Reliable as in the paper: > 20 matches and
    /// > 0.2 × matches inliers.
    Estimate {
        /// First image (F maps its points to lines in the second).
        #[arg(long)]
        image1: PathBuf,
        /// Second image.
        #[arg(long)]
        image2: PathBuf,
        /// Print one JSON object instead of a summary.
        #[arg(long)]
        json: bool,
        /// Write a PNG of both images side by side with the inlier matches
        /// and a few epipolar lines.
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        opts: EstimateOpts,
    },
    /// Measure the image-only estimator against the cameras: for the instances of a
    /// CO3D-Retrieve manifest, frame pairs of their sequences near each baseline, reliable
    /// fraction, epipolar distance of the point cloud's visible points, guide coverage.
    Accuracy {
        /// Manifest whose instances to use (its dataset root must hold the CO3Dv2-layout
        /// sequences with point clouds, as `dataset co3d-retrieve` records).
        #[arg(long)]
        manifest: PathBuf,
        /// Target baselines in degrees (angle at the object between the camera centres).
        #[arg(long, value_delimiter = ',', default_value = "15,30,45,75")]
        baselines: Vec<f64>,
        /// A pair counts for a target within this many degrees.
        #[arg(long, default_value_t = 5.0)]
        tolerance: f64,
        /// Pairs per baseline (one per instance).
        #[arg(long, default_value_t = 50)]
        pairs: usize,
        /// The masked setting: background blacked out with the masks.
        #[arg(long)]
        masked: bool,
        /// Grid side of the guide-coverage measure.
        #[arg(long, default_value_t = 7)]
        grid: usize,
        /// Print JSON rows instead of a table.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        opts: EstimateOpts,
    },
}

#[derive(Args)]
pub struct EstimateOpts {
    /// Lowe's ratio test threshold.
    #[arg(long, default_value_t = 0.8)]
    pub ratio: f32,
    /// Drop the mutual nearest-neighbour check.
    #[arg(long)]
    pub no_mutual: bool,
    /// MAGSAC++ inlier threshold in pixels.
    #[arg(long, default_value_t = 1.0)]
    pub threshold: f64,
    /// RANSAC confidence.
    #[arg(long, default_value_t = 0.999)]
    pub confidence: f64,
    /// Maximum RANSAC iterations.
    #[arg(long, default_value_t = 10_000)]
    pub max_iters: i32,
    /// SIFT's contrast threshold (lower: more keypoints in faint texture).
    #[arg(long, default_value_t = 0.04)]
    pub contrast_threshold: f64,
    /// Downsample images whose longer side exceeds this for SIFT (0: never).
    #[arg(long, default_value_t = 1024)]
    pub max_side: u32,
}

impl EstimateOpts {
    pub fn config(&self) -> EstimatorConfig {
        EstimatorConfig {
            ratio: self.ratio,
            mutual: !self.no_mutual,
            threshold: self.threshold,
            confidence: self.confidence,
            max_iters: self.max_iters,
            max_side: self.max_side,
            contrast_threshold: self.contrast_threshold,
            ..EstimatorConfig::default()
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum Rule {
    Band,
    CentreLine,
}

fn load_pair(path: &Path) -> Result<(epirank_geometry::Camera, epirank_geometry::Camera)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{}: malformed JSON", path.display()))?;
    camera_pair_from_json(&value)
        .with_context(|| format!("{}: invalid camera pair", path.display()))
}

/// Decodes an image (upright per EXIF, as the data pipeline does) to RGB
/// and grey; the error names the file.
pub fn load_image(path: &Path) -> Result<(RgbImage, image::GrayImage)> {
    if !path.is_file() {
        anyhow::bail!("{}: no such file", path.display());
    }
    let (rgb, _) = epirank_data::pipeline::decode_rgb(path)
        .map_err(|e| anyhow::anyhow!("{e} (expected a PNG or JPEG image)"))?;
    let grey = image::DynamicImage::ImageRgb8(rgb.clone()).to_luma8();
    Ok((rgb, grey))
}

/// The stable JSON of one estimate.
pub fn estimate_json(e: &Estimate) -> serde_json::Value {
    json!({
        "f": e.f.as_ref().map(matrix3_to_json),
        "matches": e.matches,
        "inliers": e.inliers,
        "reliable": e.reliable,
    })
}

pub fn run(args: GeometryArgs) -> Result<()> {
    match args.command {
        GeometryCommand::Accuracy {
            manifest,
            baselines,
            tolerance,
            pairs,
            masked,
            grid,
            json,
            opts,
        } => {
            let m = epirank_data::manifest::Manifest::read(&manifest, None)?;
            let options = epirank_data::pseudo::AccuracyOptions {
                baselines,
                tolerance,
                pairs,
                masked,
                grid,
            };
            let bar = indicatif::ProgressBar::new(0).with_style(
                indicatif::ProgressStyle::with_template(
                    "accuracy [{bar:30}] {pos}/{len} instances {elapsed}",
                )
                .expect("valid template"),
            );
            let rows =
                epirank_data::pseudo::accuracy(&m, &opts.config(), &options, &mut |d, t| {
                    bar.set_length(t as u64);
                    bar.set_position(d as u64);
                })?;
            bar.finish_and_clear();
            if json {
                for r in &rows {
                    emit(&format!("{}\n", serde_json::to_string(r)?));
                }
            } else {
                emit("| baseline (mean) | pairs | reliable | median px | 90th px | guide hit (chance) | ms/pair |\n|---|---|---|---|---|---|---|\n");
                for r in &rows {
                    emit(&format!(
                        "| {:.0}° ({:.1}°) | {} | {} ({:.0} %) | {:.2} | {:.2} | {:.1} % ({:.1} %) | {:.1} |\n",
                        r.baseline,
                        r.mean_baseline,
                        r.pairs,
                        r.reliable,
                        100.0 * r.reliable as f64 / r.pairs.max(1) as f64,
                        r.median_px,
                        r.p90_px,
                        100.0 * r.guide_hit,
                        100.0 * r.guide_density,
                        r.ms_per_pair
                    ));
                }
            }
            Ok(())
        }
        GeometryCommand::Estimate {
            image1,
            image2,
            json,
            out,
            opts,
        } => {
            let (rgb1, g1) = load_image(&image1)?;
            let (rgb2, g2) = load_image(&image2)?;
            let cfg = opts.config();
            let t = std::time::Instant::now();
            let est = estimate(gray_view(&g1), gray_view(&g2), &cfg)?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            if let Some(path) = &out {
                let png = render_estimate_png(&rgb1, &rgb2, &est)?;
                write_atomic(path, &png)?;
            }
            if json {
                emit(&format!("{}\n", estimate_json(&est)));
            } else {
                emit(&format!(
                    "{} matches, {} inliers: {} ({ms:.0} ms)\n",
                    est.matches,
                    est.inliers,
                    if est.reliable {
                        "reliable"
                    } else {
                        "unreliable (needs > 20 matches and > 0.2 × matches inliers)"
                    }
                ));
                match &est.f {
                    Some(f) => emit(&format!("F = {}\n", matrix3_to_json(f))),
                    None => emit("F: none (too few matches)\n"),
                }
                if let Some(path) = &out {
                    emit(&format!("wrote {}\n", path.display()));
                }
            }
            Ok(())
        }
        GeometryCommand::Fundamental { cameras } => {
            let (c1, c2) = load_pair(&cameras)?;
            let f = fundamental(&c1, &c2).with_context(|| format!("{}", cameras.display()))?;
            emit(&format!("{}\n", json!({ "f": matrix3_to_json(&f) })));
            Ok(())
        }
        GeometryCommand::Guide {
            cameras,
            grid,
            rule,
            margin,
            out,
            json,
        } => {
            let (c1, c2) = load_pair(&cameras)?;
            let f = fundamental(&c1, &c2).with_context(|| format!("{}", cameras.display()))?;
            let rule = match rule {
                Rule::Band => GuideRule::Band,
                Rule::CentreLine => GuideRule::CentreLine { margin },
            };
            let g = epipolar_guides(&f, (c1.width, c1.height), (c2.width, c2.height), grid, rule)?;
            if let Some(path) = &out {
                let png = render_guides_png(&g)?;
                write_atomic(path, &png)?;
            }
            if json {
                emit(&format!("{}\n", guides_json(&g, rule)));
            } else {
                emit(&guides_text(&g));
                if let Some(path) = &out {
                    emit(&format!("wrote {}\n", path.display()));
                }
            }
            Ok(())
        }
    }
}

fn rows(g: &[u8], n: usize) -> Vec<Vec<u8>> {
    g.chunks(n).map(<[u8]>::to_vec).collect()
}

fn guides_json(g: &EpipolarGuides, rule: GuideRule) -> serde_json::Value {
    let n = g.cells();
    let rule = match rule {
        GuideRule::Band => json!({"name": "band"}),
        GuideRule::CentreLine { margin } => json!({"name": "centre-line", "margin": margin}),
    };
    json!({ "grid": g.s, "rule": rule, "g12": rows(&g.g12, n), "g21": rows(&g.g21, n) })
}

/// The Fig. 7 layout as text: patch (r, c) of the grid shows the row of
/// source cell `r·s + c`, itself an s×s picture of the other image.
fn guides_text(g: &EpipolarGuides) -> String {
    let (s, n) = (g.s, g.cells());
    let mut out = String::new();
    for (name, guide) in [
        ("G12 (image 1 → image 2)", &g.g12),
        ("G21 (image 2 → image 1)", &g.g21),
    ] {
        let ones = guide.iter().filter(|&&v| v == 1).count();
        out += &format!(
            "{name}: {}×{}, {:.1}% ones\n",
            n,
            n,
            100.0 * ones as f64 / guide.len() as f64
        );
        if s > 8 {
            continue; // too wide for a terminal; use --out or --json
        }
        for pr in 0..s {
            for yr in 0..s {
                let mut line = String::new();
                for pc in 0..s {
                    let src = pr * s + pc;
                    for xc in 0..s {
                        line.push(if guide[src * n + yr * s + xc] == 1 {
                            '#'
                        } else {
                            '.'
                        });
                    }
                    line.push(' ');
                }
                out += line.trim_end();
                out.push('\n');
            }
            out.push('\n');
        }
    }
    out
}

/// Pixels per guide cell in the PNG.
const CELL_PX: u32 = 6;
/// Gap between patches, and between the two panels.
const PATCH_GAP: u32 = 2;
const PANEL_GAP: u32 = 16;

/// Renders G12 (left) and G21 (right), each an s×s grid of s×s patches as
/// in the paper's Fig. 7 (second row); ones are drawn bright.
pub fn render_guides_png(g: &EpipolarGuides) -> Result<Vec<u8>> {
    let s = g.s as u32;
    let cell = if s > 10 { 2 } else { CELL_PX };
    let panel = s * s * cell + (s + 1) * PATCH_GAP;
    let (w, h) = (2 * panel + PANEL_GAP, panel);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let n = g.cells();
    for (p, guide) in [&g.g12, &g.g21].into_iter().enumerate() {
        let x_off = p as u32 * (panel + PANEL_GAP);
        for src in 0..n {
            let (pr, pc) = ((src / g.s) as u32, (src % g.s) as u32);
            for dst in 0..n {
                let (yr, xc) = ((dst / g.s) as u32, (dst % g.s) as u32);
                let on = guide[src * n + dst] == 1;
                let color = if on {
                    Rgb([250, 210, 40])
                } else {
                    Rgb([30, 40, 90])
                };
                let x0 = x_off + PATCH_GAP + pc * (s * cell + PATCH_GAP) + xc * cell;
                let y0 = PATCH_GAP + pr * (s * cell + PATCH_GAP) + yr * cell;
                for y in y0..y0 + cell {
                    for x in x0..x0 + cell {
                        img.put_pixel(x, y, color);
                    }
                }
            }
        }
    }
    epirank_search::report::png_bytes(&img)
}

/// Both images side by side (image 2 to the right, tops aligned): up to 60
/// inlier matches as segments, and for 4 of them the epipolar line of the
/// point in the other image (`F x₁` in image 2, `Fᵀ x₂` in image 1).
pub fn render_estimate_png(a: &RgbImage, b: &RgbImage, est: &Estimate) -> Result<Vec<u8>> {
    let (w1, h1) = a.dimensions();
    let (w2, h2) = b.dimensions();
    let mut left = a.clone();
    let mut right = b.clone();
    let colours = [
        Rgb([255, 64, 64]),
        Rgb([64, 200, 255]),
        Rgb([255, 200, 0]),
        Rgb([160, 255, 80]),
    ];
    if let Some(f) = &est.f {
        let step = (est.correspondences.len() / 4).max(1);
        for (k, (x1, x2)) in est.correspondences.iter().step_by(step).take(4).enumerate() {
            let c = colours[k % colours.len()];
            let l2 = f * nalgebra::Vector3::new(x1.x, x1.y, 1.0);
            let l1 = f.transpose() * nalgebra::Vector3::new(x2.x, x2.y, 1.0);
            epirank_search::report::draw_line(&mut right, [l2.x, l2.y, l2.z], c);
            epirank_search::report::draw_line(&mut left, [l1.x, l1.y, l1.z], c);
        }
    }
    let mut img = RgbImage::from_pixel(w1 + w2, h1.max(h2), Rgb([0, 0, 0]));
    image::imageops::replace(&mut img, &left, 0, 0);
    image::imageops::replace(&mut img, &right, w1 as i64, 0);
    let step = (est.correspondences.len() / 60).max(1);
    for (x1, x2) in est.correspondences.iter().step_by(step) {
        segment(
            &mut img,
            (x1.x, x1.y),
            (x2.x + w1 as f64, x2.y),
            Rgb([0, 255, 120]),
        );
    }
    epirank_search::report::png_bytes(&img)
}

/// A one-pixel segment between two points, clipped to the image.
fn segment(img: &mut RgbImage, p: (f64, f64), q: (f64, f64), colour: Rgb<u8>) {
    let n = (q.0 - p.0).abs().max((q.1 - p.1).abs()).ceil().max(1.0) as usize;
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (p.0 + t * (q.0 - p.0), p.1 + t * (q.1 - p.1));
        let (x, y) = (x.round() as i64, y.round() as i64);
        if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, colour);
        }
    }
}
