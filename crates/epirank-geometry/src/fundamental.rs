//! Relative pose, essential and fundamental matrices (Hartley & Zisserman,
//! Ch. 9).
//!
//! Convention (DESIGN.md): `F` maps a point of image 1 to its epipolar line
//! in image 2, `l₂ = F x₁`, and `x₂ᵀ F x₁ = 0` for corresponding points.
//!
//! # Pitfalls
//!
//! Using `Fᵀ` for `F`, or `Kᵀ` for `K`, is silent: with identical cameras or
//! symmetric scenes the epipolar residuals can still vanish. The tests use
//! K₁ ≠ K₂, non-square images and rotations off the optical axis so that
//! such a transposition fails.

use nalgebra::{Matrix3, Matrix3x4, Matrix4x3, Vector3, Vector4, SVD};

use crate::camera::{check_finite_m, Camera};
use crate::error::{GeometryError, Result};

/// Baselines shorter than this (in world units) are treated as zero.
const MIN_BASELINE: f64 = 1e-12;

/// The cross-product matrix `[v]ₓ`, with `[v]ₓ w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Relative pose of camera 2 with respect to camera 1: `X₂ = R X₁ + t`,
/// where `X₁`, `X₂` are camera coordinates.
pub fn relative_pose(cam1: &Camera, cam2: &Camera) -> (Matrix3<f64>, Vector3<f64>) {
    let r = cam2.r * cam1.r.transpose();
    let t = cam2.t - r * cam1.t;
    (r, t)
}

/// Essential matrix `E = [t]ₓ R` of the relative pose (normalised image
/// coordinates, `x̂₂ᵀ E x̂₁ = 0`).
pub fn essential(cam1: &Camera, cam2: &Camera) -> Result<Matrix3<f64>> {
    let baseline = (cam1.centre() - cam2.centre()).norm();
    if baseline < MIN_BASELINE {
        return Err(GeometryError::ZeroBaseline { baseline });
    }
    let (r, t) = relative_pose(cam1, cam2);
    Ok(skew(&t) * r)
}

/// Fundamental matrix `F = K₂⁻ᵀ [t]ₓ R K₁⁻¹` with `x₂ᵀ F x₁ = 0`, normalised
/// by [`normalize_fundamental`].
pub fn fundamental(cam1: &Camera, cam2: &Camera) -> Result<Matrix3<f64>> {
    let e = essential(cam1, cam2)?;
    normalize_fundamental(&(cam2.k_inv().transpose() * e * cam1.k_inv()))
}

/// Fundamental matrix from two projection matrices, `F = [e₂]ₓ P₂ P₁⁺`
/// (H&Z eq. 9.1), where `e₂ = P₂ C₁` and `C₁` is the centre of `P₁`
/// (its right null vector). An independent construction used to
/// cross-check [`fundamental`]. Normalised like it.
pub fn fundamental_from_projections(
    p1: &Matrix3x4<f64>,
    p2: &Matrix3x4<f64>,
) -> Result<Matrix3<f64>> {
    // Camera centre: the null vector of P1, from the SVD of P1ᵀ P1 (4×4).
    let m = p1.transpose() * p1;
    let svd = SVD::new(m, false, true);
    let v_t = svd
        .v_t
        .ok_or_else(|| GeometryError::DegenerateFundamental("SVD of P1 failed".into()))?;
    let (imin, _) =
        svd.singular_values
            .iter()
            .enumerate()
            .fold(
                (0, f64::INFINITY),
                |acc, (i, &s)| if s < acc.1 { (i, s) } else { acc },
            );
    let c1: Vector4<f64> = v_t.row(imin).transpose();
    let e2 = p2 * c1;
    let pinv: Matrix4x3<f64> = p1.transpose()
        * (p1 * p1.transpose())
            .try_inverse()
            .ok_or_else(|| GeometryError::DegenerateFundamental("P1 has rank < 3".into()))?;
    normalize_fundamental(&(skew(&e2) * p2 * pinv))
}

/// Scales `F` to unit Frobenius norm and fixes its sign so that the entry of
/// largest magnitude is positive. Two fundamental matrices of the same pair
/// are then equal entry for entry.
pub fn normalize_fundamental(f: &Matrix3<f64>) -> Result<Matrix3<f64>> {
    check_finite_m(f, "fundamental matrix")?;
    let n = f.norm();
    if n < 1e-300 || !n.is_finite() {
        return Err(GeometryError::DegenerateFundamental(
            "matrix is zero".into(),
        ));
    }
    let g = f / n;
    let largest = g
        .iter()
        .copied()
        .fold(0.0_f64, |acc, v| if v.abs() > acc.abs() { v } else { acc });
    Ok(if largest < 0.0 { -g } else { g })
}

/// Projects `F` onto the nearest rank-2 matrix (Frobenius norm) by zeroing
/// its smallest singular value, then normalises it.
pub fn enforce_rank2(f: &Matrix3<f64>) -> Result<Matrix3<f64>> {
    check_finite_m(f, "fundamental matrix")?;
    let mut svd = SVD::new(*f, true, true);
    svd.singular_values[2] = 0.0; // nalgebra sorts singular values descending
    let g = svd
        .recompose()
        .map_err(|e| GeometryError::DegenerateFundamental(e.to_string()))?;
    normalize_fundamental(&g)
}

/// Epipoles `(e₁, e₂)` of `F`, homogeneous and of unit norm: `F e₁ = 0`,
/// `Fᵀ e₂ = 0`. `e₁` is camera 2's centre seen in image 1; `e₂` is camera
/// 1's centre seen in image 2. An epipole at infinity has a zero third
/// coordinate.
pub fn epipoles(f: &Matrix3<f64>) -> Result<(Vector3<f64>, Vector3<f64>)> {
    check_finite_m(f, "fundamental matrix")?;
    let svd = SVD::new(*f, true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => {
            return Err(GeometryError::DegenerateFundamental(
                "SVD did not converge".into(),
            ))
        }
    };
    let e1: Vector3<f64> = v_t.row(2).transpose();
    let e2: Vector3<f64> = u.column(2).into_owned();
    Ok((e1, e2))
}
