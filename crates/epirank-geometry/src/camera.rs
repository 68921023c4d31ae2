//! Pinhole cameras in the OpenCV convention (DESIGN.md, "Conventions").
//!
//! A world point `X` maps to the pixel `x ~ K (R X + t)`; camera axes are
//! +x right, +y down, +z forward; pixel `(0, 0)` is the *centre* of the
//! top-left pixel, so an image of width `W` spans `[-0.5, W - 0.5]`.

use nalgebra::{Matrix3, Point2, Point3, Vector3};

use crate::error::{GeometryError, Result};

/// Tolerance on `RᵀR = I` and `det R = 1` when validating rotations.
const ROTATION_TOLERANCE: f64 = 1e-6;

/// A calibrated pinhole camera with its image size, OpenCV convention.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Intrinsics `[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`, pixels.
    pub k: Matrix3<f64>,
    /// World-to-camera rotation.
    pub r: Matrix3<f64>,
    /// World-to-camera translation: `X_cam = R X + t`.
    pub t: Vector3<f64>,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
}

pub(crate) fn check_finite_m(m: &Matrix3<f64>, field: &str) -> Result<()> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(GeometryError::NonFinite {
            field: field.to_string(),
        })
    }
}

pub(crate) fn check_finite_v(v: &Vector3<f64>, field: &str) -> Result<()> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(GeometryError::NonFinite {
            field: field.to_string(),
        })
    }
}

/// Checks that `k` is an upper-triangular intrinsic matrix with a non-zero
/// focal length on each axis and `k[2][2] = 1`.
pub(crate) fn check_intrinsics(k: &Matrix3<f64>, field: &str) -> Result<()> {
    check_finite_m(k, field)?;
    let bad = |reason: String| GeometryError::BadIntrinsics {
        field: field.to_string(),
        reason,
    };
    if k[(1, 0)] != 0.0 || k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 {
        return Err(bad(format!(
            "intrinsic matrix must be upper triangular, got lower entries ({}, {}, {})",
            k[(1, 0)],
            k[(2, 0)],
            k[(2, 1)]
        )));
    }
    if (k[(2, 2)] - 1.0).abs() > 1e-12 {
        return Err(bad(format!(
            "intrinsic matrix must have k[2][2] = 1, got {}",
            k[(2, 2)]
        )));
    }
    // Negative focal lengths are legal: a horizontal flip maps K to A·K with
    // fx < 0. A zero focal length makes K singular.
    let scale = k[(0, 0)].abs().max(k[(1, 1)].abs()).max(1.0);
    if k[(0, 0)].abs() < 1e-9 * scale || k[(1, 1)].abs() < 1e-9 * scale {
        return Err(bad(format!(
            "intrinsic matrix is singular (fx = {}, fy = {})",
            k[(0, 0)],
            k[(1, 1)]
        )));
    }
    Ok(())
}

pub(crate) fn check_rotation(r: &Matrix3<f64>, field: &str) -> Result<()> {
    check_finite_m(r, field)?;
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > ROTATION_TOLERANCE {
        return Err(GeometryError::NotARotation {
            field: field.to_string(),
            reason: format!("RᵀR differs from the identity by {err:.2e}"),
        });
    }
    let det = r.determinant();
    if (det - 1.0).abs() > ROTATION_TOLERANCE {
        return Err(GeometryError::NotARotation {
            field: field.to_string(),
            reason: format!("determinant is {det:.6}, expected +1"),
        });
    }
    Ok(())
}

/// World-to-camera rotation (OpenCV axes: +x right, +y down, +z forward)
/// of a camera at `eye` looking at `target` with world +z up, then rolled by
/// `roll` radians about its optical axis. Looking straight along the world
/// z axis, where "up" gives no horizon, the image x axis falls back to the
/// world +x. Orthonormal by construction.
pub fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>, roll: f64) -> Matrix3<f64> {
    let z = (target - eye).normalize();
    let x = z
        .cross(&Vector3::z())
        .try_normalize(1e-12)
        .unwrap_or_else(Vector3::x);
    let y = z.cross(&x);
    let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    let (s, c) = roll.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0) * r
}

impl Camera {
    /// A camera at `eye` looking at `target` ([`look_at`]'s rotation, world
    /// +z up, rolled by `roll` radians), validated like [`Camera::new`].
    pub fn looking_at(
        k: Matrix3<f64>,
        eye: &Point3<f64>,
        target: &Point3<f64>,
        roll: f64,
        width: u32,
        height: u32,
    ) -> Result<Self> {
        let r = look_at(&eye.coords, &target.coords, roll);
        Self::new(k, r, -(r * eye.coords), width, height)
    }

    /// Builds a camera, validating every field (finite values, invertible
    /// upper-triangular `K`, proper rotation `R`, positive image size).
    pub fn new(
        k: Matrix3<f64>,
        r: Matrix3<f64>,
        t: Vector3<f64>,
        width: u32,
        height: u32,
    ) -> Result<Self> {
        check_intrinsics(&k, "k")?;
        check_rotation(&r, "r")?;
        check_finite_v(&t, "t")?;
        if width == 0 || height == 0 {
            return Err(GeometryError::BadImageSize {
                field: "width/height".into(),
                width,
                height,
            });
        }
        Ok(Self {
            k,
            r,
            t,
            width,
            height,
        })
    }

    /// Builds the intrinsic matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    pub fn intrinsics(fx: f64, fy: f64, cx: f64, cy: f64) -> Matrix3<f64> {
        Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0)
    }

    /// Inverse of `K` (always exists for a validated camera).
    pub fn k_inv(&self) -> Matrix3<f64> {
        // K is upper triangular with non-zero diagonal: invert in closed form.
        let k = &self.k;
        let (fx, s, cx, fy, cy) = (k[(0, 0)], k[(0, 1)], k[(0, 2)], k[(1, 1)], k[(1, 2)]);
        Matrix3::new(
            1.0 / fx,
            -s / (fx * fy),
            (s * cy - cx * fy) / (fx * fy),
            0.0,
            1.0 / fy,
            -cy / fy,
            0.0,
            0.0,
            1.0,
        )
    }

    /// Camera centre in world coordinates, `C = -Rᵀ t`.
    pub fn centre(&self) -> Point3<f64> {
        Point3::from(-(self.r.transpose() * self.t))
    }

    /// World point → camera coordinates `R X + t`.
    pub fn to_camera(&self, x: &Point3<f64>) -> Vector3<f64> {
        self.r * x.coords + self.t
    }

    /// Projects a world point. Returns the pixel and the depth (z in camera
    /// coordinates), or `None` when the point is not strictly in front of
    /// the camera.
    pub fn project(&self, x: &Point3<f64>) -> Option<(Point2<f64>, f64)> {
        let xc = self.to_camera(x);
        if xc.z <= 0.0 || !xc.z.is_finite() {
            return None;
        }
        let p = self.k * xc;
        Some((Point2::new(p.x / p.z, p.y / p.z), xc.z))
    }

    /// Whether a pixel lies inside the image `[-0.5, W-0.5] × [-0.5, H-0.5]`.
    pub fn contains(&self, p: &Point2<f64>) -> bool {
        p.x >= -0.5
            && p.y >= -0.5
            && p.x <= self.width as f64 - 0.5
            && p.y <= self.height as f64 - 0.5
    }

    /// Back-projects a pixel at a given depth (camera z) to a world point.
    pub fn backproject(&self, p: &Point2<f64>, depth: f64) -> Point3<f64> {
        let ray = self.k_inv() * Vector3::new(p.x, p.y, 1.0);
        let xc = ray * depth; // ray.z == 1, so xc.z == depth
        Point3::from(self.r.transpose() * (xc - self.t))
    }

    /// Direction in world coordinates of the ray through a pixel, pointing
    /// into the scene (positive depth); not normalised.
    pub fn ray_direction(&self, p: &Point2<f64>) -> Vector3<f64> {
        self.r.transpose() * (self.k_inv() * Vector3::new(p.x, p.y, 1.0))
    }

    /// The 3×4 projection matrix `K [R | t]`.
    pub fn projection_matrix(&self) -> nalgebra::Matrix3x4<f64> {
        let mut rt = nalgebra::Matrix3x4::zeros();
        rt.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.r);
        rt.set_column(3, &self.t);
        self.k * rt
    }
}
