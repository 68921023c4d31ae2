//! Epipolar-plane angles for the Epipolar Positional Encoding baseline
//! (paper Sec. 3.4), and random fundamental matrices for non-matching pairs
//! (Sec. 5.2, "a *random* rank-2 matrix as the Fundamental Matrix").
//!
//! The epipolar planes of a pair form a pencil about the baseline. Each
//! pixel of either image lies on exactly one of them (except the epipoles),
//! and a pair of corresponding pixels lies on the same one. We give each
//! plane its rotation angle about the baseline relative to the plane of a
//! reference pixel of image 1, in `[0, π)` (a plane turned by π is the same
//! plane).
//!
//! The angle is computed from `F` and camera 2's intrinsics `K₂` alone, so
//! the same function serves ground-truth, estimated and random `F`: in
//! camera 2's frame the baseline points along `K₂⁻¹ e₂`, and the plane that
//! projects to the epipolar line `l` of image 2 has normal `K₂ᵀ l`. For a
//! pixel `x₁` of image 1, `l = F x₁`; for a pixel `x₂` of image 2, `l = e₂ × x₂`.
//! With the true `K₂` this is the metric angle between the 3-D planes.

use nalgebra::{Matrix3, Point2, Quaternion, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr_free::standard_normal;

use crate::camera::check_intrinsics;
use crate::error::{GeometryError, Result};
use crate::fundamental::{epipoles, normalize_fundamental, skew};
use crate::guide::FeatureGrid;

/// `|F x| / |x|` below this marks `x` as the epipole (F has unit norm).
const AT_EPIPOLE: f64 = 1e-9;

/// Per-cell epipolar-plane angles of both images, radians in `[0, π)`.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneAngles {
    /// Angle of cell `i` of image 1 (row-major).
    pub image1: Vec<f64>,
    /// Angle of cell `j` of image 2 (row-major).
    pub image2: Vec<f64>,
}

/// Computes epipolar-plane angles (module docs) of a single pixel set.
pub struct PlaneAngleFrame {
    f: Matrix3<f64>,
    k2t: Matrix3<f64>,
    e2: Vector3<f64>,
    axis: Vector3<f64>,
    reference: Vector3<f64>,
}

/// Makes the sign of a direction canonical: its largest-magnitude
/// component is positive (the epipole's sign from an SVD is arbitrary).
fn canonical_sign(v: Vector3<f64>) -> Vector3<f64> {
    let largest = v
        .iter()
        .copied()
        .fold(0.0_f64, |acc, x| if x.abs() > acc.abs() { x } else { acc });
    if largest < 0.0 {
        -v
    } else {
        v
    }
}

impl PlaneAngleFrame {
    /// Sets up the pencil of `f` with camera 2's intrinsics `k2`, using the
    /// plane of `reference_pixel` (a pixel of image 1) as angle 0.
    pub fn new(f: &Matrix3<f64>, k2: &Matrix3<f64>, reference_pixel: &Point2<f64>) -> Result<Self> {
        let f = normalize_fundamental(f)?;
        check_intrinsics(k2, "k2")?;
        let k2_inv = k2
            .try_inverse()
            .ok_or_else(|| GeometryError::BadIntrinsics {
                field: "k2".into(),
                reason: "not invertible".into(),
            })?;
        let (_, e2) = epipoles(&f)?;
        let axis = canonical_sign((k2_inv * e2).normalize());
        let mut frame = Self {
            f,
            k2t: k2.transpose(),
            e2,
            axis,
            reference: Vector3::zeros(),
        };
        let r = Vector3::new(reference_pixel.x, reference_pixel.y, 1.0);
        frame.reference = frame.plane_normal(&(frame.f * r), &r).ok_or_else(|| {
            GeometryError::BadArgument(format!(
                "reference pixel ({:.2}, {:.2}) is the epipole: it defines no epipolar plane",
                reference_pixel.x, reference_pixel.y
            ))
        })?;
        Ok(frame)
    }

    /// Unit normal, perpendicular to the baseline, of the plane through
    /// camera 2 that projects to line `l` of image 2; `l` was computed from
    /// the homogeneous pixel `x` with the unit-norm `F` or `e₂`, so
    /// `|l| ≪ |x|` means `x` is the epipole and lies on every plane.
    fn plane_normal(&self, l: &Vector3<f64>, x: &Vector3<f64>) -> Option<Vector3<f64>> {
        // Written so that a NaN norm also counts as "at the epipole".
        let off_epipole = l.norm() > AT_EPIPOLE * x.norm();
        if !off_epipole {
            return None;
        }
        let n = self.k2t * l;
        let n = n - self.axis * n.dot(&self.axis);
        let norm = n.norm();
        (norm > 0.0 && norm.is_finite()).then(|| n / norm)
    }

    fn angle_of(&self, n: Option<Vector3<f64>>) -> f64 {
        let Some(n) = n else {
            return 0.0; // the epipole lies on every plane: no angle
        };
        let sin = self.axis.dot(&self.reference.cross(&n));
        let cos = self.reference.dot(&n);
        sin.atan2(cos).rem_euclid(std::f64::consts::PI) % std::f64::consts::PI
    }

    /// Angle of the epipolar plane through pixel `x1` of image 1 (0 at the epipole).
    pub fn angle_in_first(&self, x1: &Point2<f64>) -> f64 {
        let x = Vector3::new(x1.x, x1.y, 1.0);
        self.angle_of(self.plane_normal(&(self.f * x), &x))
    }

    /// Angle of the epipolar plane through pixel `x2` of image 2 (0 at the epipole).
    pub fn angle_in_second(&self, x2: &Point2<f64>) -> f64 {
        let x = Vector3::new(x2.x, x2.y, 1.0);
        self.angle_of(self.plane_normal(&self.e2.cross(&x), &x))
    }
}

/// Angles of every cell centre of both images' `s × s` grids.
pub fn epipolar_plane_angles(
    f: &Matrix3<f64>,
    k2: &Matrix3<f64>,
    size1: (u32, u32),
    size2: (u32, u32),
    s: usize,
    reference_pixel: &Point2<f64>,
) -> Result<PlaneAngles> {
    let frame = PlaneAngleFrame::new(f, k2, reference_pixel)?;
    let g1 = FeatureGrid::new(s, size1.0, size1.1)?;
    let g2 = FeatureGrid::new(s, size2.0, size2.1)?;
    Ok(PlaneAngles {
        image1: (0..g1.len())
            .map(|i| frame.angle_in_first(&g1.centre(i)))
            .collect(),
        image2: (0..g2.len())
            .map(|j| frame.angle_in_second(&g2.centre(j)))
            .collect(),
    })
}

/// A uniformly random pixel of a `width × height` image (the paper's
/// "randomly chosen pixel location" for the reference plane).
pub fn random_pixel<R: Rng>(rng: &mut R, width: u32, height: u32) -> Point2<f64> {
    Point2::new(
        rng.gen_range(-0.5..width as f64 - 0.5),
        rng.gen_range(-0.5..height as f64 - 0.5),
    )
}

/// A random fundamental matrix for a non-matching pair: a uniformly random
/// rotation and baseline direction, mapped through the pair's intrinsics,
/// `F = K₂⁻ᵀ [t]ₓ R K₁⁻¹`. It is exactly rank 2 and has the structure of a
/// real camera pair, so an encoding built from it cannot be told from a
/// real one by its form alone.
pub fn random_fundamental<R: Rng>(
    rng: &mut R,
    k1: &Matrix3<f64>,
    k2: &Matrix3<f64>,
) -> Result<Matrix3<f64>> {
    check_intrinsics(k1, "k1")?;
    check_intrinsics(k2, "k2")?;
    let inv = |k: &Matrix3<f64>, field: &str| {
        k.try_inverse().ok_or_else(|| GeometryError::BadIntrinsics {
            field: field.into(),
            reason: "not invertible".into(),
        })
    };
    let (k1_inv, k2_inv) = (inv(k1, "k1")?, inv(k2, "k2")?);
    let q = loop {
        let q = Quaternion::new(
            standard_normal(rng),
            standard_normal(rng),
            standard_normal(rng),
            standard_normal(rng),
        );
        if q.norm() > 1e-6 {
            break UnitQuaternion::from_quaternion(q);
        }
    };
    let t = loop {
        let t = Vector3::new(
            standard_normal(rng),
            standard_normal(rng),
            standard_normal(rng),
        );
        if t.norm() > 1e-6 {
            break t.normalize();
        }
    };
    let r = q.to_rotation_matrix().into_inner();
    normalize_fundamental(&(k2_inv.transpose() * skew(&t) * r * k1_inv))
}

/// Standard normal samples without an extra dependency (Box–Muller).
mod rand_distr_free {
    use rand::Rng;

    pub fn standard_normal<R: Rng>(rng: &mut R) -> f64 {
        let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
        let u2: f64 = rng.gen::<f64>();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}
