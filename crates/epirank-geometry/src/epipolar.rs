//! Epipolar lines and the distances used to score correspondences.

use nalgebra::{Matrix3, Point2, Vector3};

/// A 2-D line `a x + b y + c = 0`, scaled so that `a² + b² = 1`; then
/// `a x + b y + c` is the signed distance of `(x, y)` to the line in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line {
    pub a: f64,
    pub b: f64,
    pub c: f64,
}

/// Relative size of `(a, b)` against `|l|` under which a homogeneous line is
/// treated as the line at infinity (the point was the epipole).
const LINE_AT_INFINITY: f64 = 1e-12;

impl Line {
    /// Normalises a homogeneous line; `None` for the line at infinity or the
    /// zero vector (the point was the epipole, or `F` is degenerate there).
    pub fn from_homogeneous(l: &Vector3<f64>) -> Option<Self> {
        let n = (l.x * l.x + l.y * l.y).sqrt();
        if !n.is_finite() || n <= LINE_AT_INFINITY * l.norm() || n == 0.0 {
            return None;
        }
        Some(Self {
            a: l.x / n,
            b: l.y / n,
            c: l.z / n,
        })
    }

    /// Signed distance of a point to the line, pixels.
    pub fn signed_distance(&self, p: &Point2<f64>) -> f64 {
        self.a * p.x + self.b * p.y + self.c
    }
}

fn h(p: &Point2<f64>) -> Vector3<f64> {
    Vector3::new(p.x, p.y, 1.0)
}

/// Epipolar line in image 2 of a point of image 1: `l₂ = F x₁`.
pub fn epipolar_line(f: &Matrix3<f64>, x1: &Point2<f64>) -> Option<Line> {
    Line::from_homogeneous(&(f * h(x1)))
}

/// Epipolar line in image 1 of a point of image 2: `l₁ = Fᵀ x₂`.
pub fn epipolar_line_in_first(f: &Matrix3<f64>, x2: &Point2<f64>) -> Option<Line> {
    Line::from_homogeneous(&(f.transpose() * h(x2)))
}

/// Distance (pixels) from `x₂` to the epipolar line of `x₁`; `∞` when the
/// line is undefined.
pub fn point_line_distance(f: &Matrix3<f64>, x1: &Point2<f64>, x2: &Point2<f64>) -> f64 {
    epipolar_line(f, x1).map_or(f64::INFINITY, |l| l.signed_distance(x2).abs())
}

/// Symmetric epipolar distance: the mean of the distances of `x₂` to the
/// line of `x₁` and of `x₁` to the line of `x₂`, pixels.
pub fn symmetric_epipolar_distance(f: &Matrix3<f64>, x1: &Point2<f64>, x2: &Point2<f64>) -> f64 {
    let d2 = point_line_distance(f, x1, x2);
    let d1 = epipolar_line_in_first(f, x2).map_or(f64::INFINITY, |l| l.signed_distance(x1).abs());
    0.5 * (d1 + d2)
}

/// Sampson distance, the first-order approximation of the squared
/// reprojection error (H&Z eq. 11.9), in squared pixels — the same quantity
/// as OpenCV's `cv::sampsonDistance`:
/// `(x₂ᵀFx₁)² / ((Fx₁)₀² + (Fx₁)₁² + (Fᵀx₂)₀² + (Fᵀx₂)₁²)`.
pub fn sampson_distance(f: &Matrix3<f64>, x1: &Point2<f64>, x2: &Point2<f64>) -> f64 {
    let (p1, p2) = (h(x1), h(x2));
    let fx1 = f * p1;
    let ftx2 = f.transpose() * p2;
    let num = p2.dot(&fx1);
    let den = fx1.x * fx1.x + fx1.y * fx1.y + ftx2.x * ftx2.x + ftx2.y * ftx2.y;
    if den == 0.0 {
        return if num == 0.0 { 0.0 } else { f64::INFINITY };
    }
    num * num / den
}
