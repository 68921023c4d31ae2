//! Contact sheet: a PNG grid of a few instances (rows, taken round-robin
//! over the categories) × views (columns, evenly spaced over each
//! sequence's frames), read back from a CO3Dv2-layout dataset.

use std::path::{Path, PathBuf};

use image::{imageops, Rgb, RgbImage};

use crate::co3d;
use crate::error::{DataError, Result};

/// Gap between tiles, pixels.
const GAP: u32 = 2;
/// Background colour between tiles.
const BACKGROUND: [u8; 3] = [24, 24, 24];

/// What goes on a contact sheet.
#[derive(Debug, Clone, PartialEq)]
pub struct SheetOptions {
    /// Rows: instances, round-robin over categories.
    pub instances: usize,
    /// Columns: views per instance, evenly spaced in frame number.
    pub views: usize,
    /// Tile width in pixels (height follows the image aspect).
    pub tile: u32,
}

impl Default for SheetOptions {
    fn default() -> Self {
        Self {
            instances: 6,
            views: 5,
            tile: 128,
        }
    }
}

/// Writes the contact sheet of the dataset at `root` to `out` (PNG) and
/// returns `out`.
pub fn contact_sheet(root: &Path, out: &Path, opts: &SheetOptions) -> Result<PathBuf> {
    if opts.instances == 0 || opts.views == 0 || opts.tile == 0 {
        return Err(DataError::InvalidArgument(
            "--instances, --views and --tile must be at least 1".into(),
        ));
    }
    let categories = co3d::list_categories(root)?;
    // Frames of each sequence, per category, in sequence order.
    let mut per_category: Vec<Vec<Vec<co3d::FrameAnnotation>>> = Vec::new();
    for cat in &categories {
        let mut frames = co3d::read_frame_annotations(root, cat)?;
        frames.sort_by(|a, b| {
            (&a.sequence_name, a.frame_number).cmp(&(&b.sequence_name, b.frame_number))
        });
        let mut seqs: Vec<Vec<co3d::FrameAnnotation>> = Vec::new();
        for f in frames {
            match seqs.last_mut() {
                Some(s) if s[0].sequence_name == f.sequence_name => s.push(f),
                _ => seqs.push(vec![f]),
            }
        }
        per_category.push(seqs);
    }
    let mut rows: Vec<&Vec<co3d::FrameAnnotation>> = Vec::new();
    let deepest = per_category.iter().map(Vec::len).max().unwrap_or(0);
    'fill: for k in 0..deepest {
        for seqs in &per_category {
            if let Some(s) = seqs.get(k) {
                rows.push(s);
                if rows.len() == opts.instances {
                    break 'fill;
                }
            }
        }
    }
    let Some(first) = rows.first().and_then(|r| r.first()) else {
        return Err(DataError::format(root, "no frames to show"));
    };
    let [h0, w0] = first.image.size;
    let tile_w = opts.tile;
    let tile_h = ((opts.tile as f64 * h0 as f64 / w0.max(1) as f64).round() as u32).max(1);
    let sheet_w = GAP + opts.views as u32 * (tile_w + GAP);
    let sheet_h = GAP + rows.len() as u32 * (tile_h + GAP);
    let mut sheet = RgbImage::from_pixel(sheet_w, sheet_h, Rgb(BACKGROUND));
    for (r, seq) in rows.iter().enumerate() {
        for v in 0..opts.views {
            let Some(fa) = seq.get(v * seq.len() / opts.views) else {
                continue;
            };
            let path = root.join(&fa.image.path);
            let img = image::open(&path)
                .map_err(|source| DataError::Image {
                    path: path.clone(),
                    source,
                })?
                .to_rgb8();
            let tile = imageops::resize(&img, tile_w, tile_h, imageops::FilterType::Triangle);
            let x = GAP + v as u32 * (tile_w + GAP);
            let y = GAP + r as u32 * (tile_h + GAP);
            imageops::replace(&mut sheet, &tile, x as i64, y as i64);
        }
    }
    let mut bytes = Vec::new();
    sheet
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|source| DataError::Image {
            path: out.to_path_buf(),
            source,
        })?;
    super::write_atomic(out, &bytes)?;
    Ok(out.to_path_buf())
}
