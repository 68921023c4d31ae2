//! Epipolar guides (paper Sec. 3.3, Eq. 1): which feature cells of image 2
//! are geometrically plausible matches for each feature cell of image 1.
//!
//! An `s × s` feature grid lies over each network input (after its crop,
//! resize and flip). Token `i` is the cell at row `i / s`, column `i % s`;
//! it covers the pixel rectangle
//! `[col·W/s − ½, (col+1)·W/s − ½] × [row·H/s − ½, (row+1)·H/s − ½]`
//! and its centre is `((col + ½)·W/s − ½, (row + ½)·H/s − ½)` (DESIGN.md).
//!
//! `G12[i, j] = 1` when cell `j` of image 2 may hold the match of cell `i`
//! of image 1 (uses `F`); `G21[j, i]` likewise from image 2 to image 1
//! (uses `Fᵀ`). Both are `s² × s²`, rows indexed by the source cell.
//!
//! # Inclusion rule
//!
//! [`GuideRule::Band`] (the default) is exact for cells: `G12[i, j] = 1` iff
//! some point `x₁` of cell `i` and some point `x₂` of cell `j` satisfy
//! `x₂ᵀ F x₁ = 0`, i.e. cell `j` meets the *epipolar band* swept by the
//! lines of all the points of cell `i`. A token summarises its whole cell,
//! so this is the set of cells that can hold its match: every 3-D point seen
//! in both images is guaranteed to have its two cells marked. The test is
//! exact and cheap: `x₂ᵀ F x₁` is affine in each argument, so over a pair of
//! rectangles its extremes are reached at corners; the cell pair is marked
//! iff the 16 corner-pair values do not all share one strict sign. The band
//! rule is symmetric, so `G21 = G12ᵀ`.
//!
//! [`GuideRule::CentreLine`] rasterises the line of cell `i`'s centre only,
//! as drawn in the paper's Fig. 7: cell `j` is marked when that line meets
//! its rectangle grown by `margin` cell sizes on each side. It is thinner,
//! but a 3-D point whose projection is off-centre in its cell can fall
//! outside it.
//!
//! Lines that miss the image give an empty row. When the epipole lies inside
//! a cell, every line passes through it: under the band rule that cell's row
//! is full; under the centre-line rule a cell whose centre is the epipole
//! has no line and gets an empty row. Neither panics.

use nalgebra::{Matrix3, Point2, Vector3};

use crate::camera::check_finite_m;
use crate::epipolar::Line;
use crate::error::{GeometryError, Result};

/// The largest grid accepted (s = 64 gives 4096×4096 guides).
pub const MAX_GRID: usize = 64;

/// An `s × s` grid of feature cells over a `width × height` image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FeatureGrid {
    pub s: usize,
    pub width: u32,
    pub height: u32,
}

impl FeatureGrid {
    /// Validates the grid size (1..=[`MAX_GRID`]) and image size.
    pub fn new(s: usize, width: u32, height: u32) -> Result<Self> {
        if s == 0 || s > MAX_GRID {
            return Err(GeometryError::BadArgument(format!(
                "grid size must be in 1..={MAX_GRID}, got {s}"
            )));
        }
        if width == 0 || height == 0 {
            return Err(GeometryError::BadImageSize {
                field: "grid image".into(),
                width,
                height,
            });
        }
        Ok(Self { s, width, height })
    }

    /// Number of cells, `s²`.
    pub fn len(&self) -> usize {
        self.s * self.s
    }

    /// Always false: a grid has at least one cell.
    pub fn is_empty(&self) -> bool {
        false
    }

    fn cell_w(&self) -> f64 {
        self.width as f64 / self.s as f64
    }

    fn cell_h(&self) -> f64 {
        self.height as f64 / self.s as f64
    }

    /// Centre of cell `i` in pixels.
    pub fn centre(&self, i: usize) -> Point2<f64> {
        let (row, col) = ((i / self.s) as f64, (i % self.s) as f64);
        Point2::new(
            (col + 0.5) * self.cell_w() - 0.5,
            (row + 0.5) * self.cell_h() - 0.5,
        )
    }

    /// Corners of cell `i` as homogeneous points.
    fn corners(&self, i: usize) -> [Vector3<f64>; 4] {
        let (row, col) = ((i / self.s) as f64, (i % self.s) as f64);
        let (x0, x1) = (col * self.cell_w() - 0.5, (col + 1.0) * self.cell_w() - 0.5);
        let (y0, y1) = (row * self.cell_h() - 0.5, (row + 1.0) * self.cell_h() - 0.5);
        [
            Vector3::new(x0, y0, 1.0),
            Vector3::new(x1, y0, 1.0),
            Vector3::new(x0, y1, 1.0),
            Vector3::new(x1, y1, 1.0),
        ]
    }

    /// The cell holding a pixel, or `None` outside the image. A point on a
    /// shared edge belongs to the cell below/right of it.
    pub fn cell_of(&self, p: &Point2<f64>) -> Option<usize> {
        let col = ((p.x + 0.5) / self.cell_w()).floor();
        let row = ((p.y + 0.5) / self.cell_h()).floor();
        if !(col >= 0.0 && row >= 0.0 && col < self.s as f64 && row < self.s as f64) {
            return None;
        }
        Some(row as usize * self.s + col as usize)
    }
}

/// How a cell pair is judged to lie on an epipolar line (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GuideRule {
    /// Exact: some point of the source cell has a line through the target cell.
    #[default]
    Band,
    /// The source cell centre's line meets the target cell grown by
    /// `margin` cell sizes on each side.
    CentreLine { margin: f64 },
}

/// The pair of guides `G12`, `G21`, each `s² × s²`, row-major, 0 or 1.
#[derive(Debug, Clone, PartialEq)]
pub struct EpipolarGuides {
    pub s: usize,
    /// `g12[i * s² + j]`: cell `j` of image 2 is on cell `i`'s line.
    pub g12: Vec<u8>,
    /// `g21[j * s² + i]`: cell `i` of image 1 is on cell `j`'s line.
    pub g21: Vec<u8>,
}

impl EpipolarGuides {
    /// Number of cells per image, `s²`.
    pub fn cells(&self) -> usize {
        self.s * self.s
    }

    /// Fraction of ones over both guides.
    pub fn density(&self) -> f64 {
        let ones: usize = self.g12.iter().chain(&self.g21).map(|&v| v as usize).sum();
        ones as f64 / (self.g12.len() + self.g21.len()) as f64
    }

    /// Row `i` of `G12`.
    pub fn row12(&self, i: usize) -> &[u8] {
        let n = self.cells();
        &self.g12[i * n..(i + 1) * n]
    }

    /// Row `j` of `G21`.
    pub fn row21(&self, j: usize) -> &[u8] {
        let n = self.cells();
        &self.g21[j * n..(j + 1) * n]
    }
}

/// One direction of a guide: rows are cells of `src`, columns cells of `dst`,
/// for the map `l_dst = f · x_src`.
fn guide_one_way(
    f: &Matrix3<f64>,
    src: &FeatureGrid,
    dst: &FeatureGrid,
    rule: GuideRule,
) -> Vec<u8> {
    let n_src = src.len();
    let n_dst = dst.len();
    let mut g = vec![0u8; n_src * n_dst];
    match rule {
        GuideRule::Band => {
            let dst_corners: Vec<[Vector3<f64>; 4]> = (0..n_dst).map(|j| dst.corners(j)).collect();
            for i in 0..n_src {
                let lines = src.corners(i).map(|c| f * c);
                for (j, corners) in dst_corners.iter().enumerate() {
                    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                    for l in &lines {
                        for c in corners {
                            let v = l.dot(c);
                            lo = lo.min(v);
                            hi = hi.max(v);
                        }
                    }
                    g[i * n_dst + j] = u8::from(lo <= 0.0 && hi >= 0.0);
                }
            }
        }
        GuideRule::CentreLine { margin } => {
            let half_w = (0.5 + margin) * dst.cell_w();
            let half_h = (0.5 + margin) * dst.cell_h();
            for i in 0..n_src {
                let c = src.centre(i);
                let Some(line) = Line::from_homogeneous(&(f * Vector3::new(c.x, c.y, 1.0))) else {
                    continue;
                };
                let reach = line.a.abs() * half_w + line.b.abs() * half_h;
                for j in 0..n_dst {
                    let d = line.signed_distance(&dst.centre(j)).abs();
                    g[i * n_dst + j] = u8::from(d <= reach);
                }
            }
        }
    }
    g
}

/// Rasterises the epipolar guides of a pair: `f` relates the two network
/// inputs (`x₂ᵀ F x₁ = 0`, already updated for their augmentations),
/// `size1`/`size2` are their `(width, height)`, `s` the feature grid.
pub fn epipolar_guides(
    f: &Matrix3<f64>,
    size1: (u32, u32),
    size2: (u32, u32),
    s: usize,
    rule: GuideRule,
) -> Result<EpipolarGuides> {
    check_finite_m(f, "fundamental matrix")?;
    if f.norm() == 0.0 {
        return Err(GeometryError::DegenerateFundamental(
            "matrix is zero".into(),
        ));
    }
    if let GuideRule::CentreLine { margin } = rule {
        if !(margin.is_finite() && margin >= 0.0) {
            return Err(GeometryError::BadArgument(format!(
                "guide margin must be a finite number ≥ 0, got {margin}"
            )));
        }
    }
    let g1 = FeatureGrid::new(s, size1.0, size1.1)?;
    let g2 = FeatureGrid::new(s, size2.0, size2.1)?;
    // Scale F so that the bilinear form is O(1) over the images; the sign
    // tests above are scale-invariant, this only keeps magnitudes tame.
    let f = f / f.norm();
    Ok(EpipolarGuides {
        s,
        g12: guide_one_way(&f, &g1, &g2, rule),
        g21: guide_one_way(&f.transpose(), &g2, &g1, rule),
    })
}
