//! `epirank geometry …`: the fundamental matrix and epipolar guides of a
//! camera pair given as `pair.json` (`{"cameras": [cam1, cam2]}`, the
//! manifest camera schema of DESIGN.md).
//!
//! Output formats are a stable interface:
//! - `fundamental` prints `{"f": [[…],[…],[…]]}` (row-major, `x₂ᵀ F x₁ = 0`,
//!   unit Frobenius norm, largest entry positive);
//! - `guide --json` prints `{"grid": s, "rule": …, "g12": [[0|1 …] …], "g21": …}`,
//!   rows indexed by the source cell (row-major cell index).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};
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

pub fn run(args: GeometryArgs) -> Result<()> {
    match args.command {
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
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .context("encoding PNG")?;
    Ok(bytes)
}
