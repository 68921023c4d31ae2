//! PyTorch3D / CO3Dv2 viewpoints ↔ OpenCV cameras.
//!
//! CO3Dv2 stores each frame's camera as a PyTorch3D `PerspectiveCameras`
//! viewpoint: fields `R`, `T`, `focal_length`, `principal_point` and
//! `intrinsics_format`, with the image size `(H, W)` stored beside it.
//! PyTorch3D's conventions differ from ours (DESIGN.md) in three ways:
//!
//! 1. **Row vectors**: `X_cam = X_world · R + T`, so the OpenCV rotation
//!    uses `Rᵀ`.
//! 2. **Axes**: camera and NDC axes are +X left, +Y up, +Z forward; OpenCV's
//!    are +x right, +y down, +z forward. Both x and y flip sign.
//! 3. **NDC intrinsics**: `x_ndc = fx · X/Z + px`. The NDC box is
//!    `[-1, 1]` along each image axis for `ndc_norm_image_bounds` (CO3Dv2's
//!    format), and `[-1, 1]` along the *shorter* side for `ndc_isotropic`
//!    (PyTorch3D's own). NDC ±1 lies on the outer *edges* of the image, so
//!    pixel centres sit at ±(1 − 1/W); our pixel origin is the centre of the
//!    top-left pixel, hence the −0.5 below.
//!
//! With `s = (W/2, H/2)` (norm bounds) or `s = (m/2, m/2)`, `m = min(W, H)`
//! (isotropic), and `D = diag(-1, -1, 1)`:
//!
//! ```text
//! fx_px = fx · s_x          cx_px = W/2 − px · s_x − 0.5
//! fy_px = fy · s_y          cy_px = H/2 − py · s_y − 0.5
//! R_cv  = D · Rᵀ            t_cv  = D · T
//! ```
//!
//! This matches the CO3Dv2 loader (`_get_pytorch3d_camera`) followed by
//! PyTorch3D's `opencv_from_cameras_projection`, except that PyTorch3D's
//! helper omits the half-pixel shift between edge-origin and centre-origin
//! pixel coordinates; we keep it, so that projected points land on the
//! exact pixel PyTorch3D's rasteriser would draw them at.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::{check_finite_m, check_finite_v, Camera};
use crate::error::{GeometryError, Result};

/// How CO3D's NDC focal length and principal point are normalised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IntrinsicsFormat {
    /// NDC spans `[-1, 1]` along both axes (CO3Dv2's stored format).
    NdcNormImageBounds,
    /// NDC spans `[-1, 1]` along the shorter axis (PyTorch3D's default).
    NdcIsotropic,
}

impl IntrinsicsFormat {
    /// Parses the string CO3Dv2 stores (`"ndc_norm_image_bounds"`, `"ndc_isotropic"`).
    pub fn parse(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "ndc_norm_image_bounds" => Ok(Self::NdcNormImageBounds),
            "ndc_isotropic" => Ok(Self::NdcIsotropic),
            _ => Err(GeometryError::UnknownIntrinsicsFormat(s.to_string())),
        }
    }

    /// The string CO3Dv2 stores for this format.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::NdcNormImageBounds => "ndc_norm_image_bounds",
            Self::NdcIsotropic => "ndc_isotropic",
        }
    }

    /// NDC → pixel scale `(s_x, s_y)` for an image of `width × height`.
    pub fn rescale(self, width: u32, height: u32) -> (f64, f64) {
        let (w2, h2) = (width as f64 / 2.0, height as f64 / 2.0);
        match self {
            Self::NdcNormImageBounds => (w2, h2),
            Self::NdcIsotropic => {
                let m = w2.min(h2);
                (m, m)
            }
        }
    }
}

/// A CO3Dv2 frame viewpoint, field for field (`R` is stored row-major as
/// nested lists, exactly as in `frame_annotations.jgz`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Co3dViewpoint {
    #[serde(rename = "R")]
    pub r: [[f64; 3]; 3],
    #[serde(rename = "T")]
    pub t: [f64; 3],
    pub focal_length: [f64; 2],
    pub principal_point: [f64; 2],
    pub intrinsics_format: String,
}

/// `D = diag(-1, -1, 1)`: PyTorch3D camera axes → OpenCV camera axes.
fn flip_xy() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0))
}

impl Co3dViewpoint {
    /// Converts to an OpenCV camera for an image of `height × width`
    /// (CO3D stores `image.size` as `[H, W]`).
    pub fn to_camera(&self, height: u32, width: u32) -> Result<Camera> {
        let format = IntrinsicsFormat::parse(&self.intrinsics_format)?;
        if width == 0 || height == 0 {
            return Err(GeometryError::BadImageSize {
                field: "image.size".into(),
                width,
                height,
            });
        }
        let r_p3d = Matrix3::from_fn(|i, j| self.r[i][j]);
        check_finite_m(&r_p3d, "viewpoint.R")?;
        let t_p3d = Vector3::from(self.t);
        check_finite_v(&t_p3d, "viewpoint.T")?;
        let intr = [
            self.focal_length[0],
            self.focal_length[1],
            self.principal_point[0],
            self.principal_point[1],
        ];
        if intr.iter().any(|v| !v.is_finite()) {
            return Err(GeometryError::NonFinite {
                field: "viewpoint.focal_length/principal_point".into(),
            });
        }
        let (sx, sy) = format.rescale(width, height);
        let k = Camera::intrinsics(
            self.focal_length[0] * sx,
            self.focal_length[1] * sy,
            width as f64 / 2.0 - self.principal_point[0] * sx - 0.5,
            height as f64 / 2.0 - self.principal_point[1] * sy - 0.5,
        );
        let d = flip_xy();
        let r = d * r_p3d.transpose();
        let t = d * t_p3d;
        Camera::new(k, r, t, width, height).map_err(|e| prefix_field(e, "viewpoint"))
    }

    /// Converts an OpenCV camera back to a CO3D viewpoint. Fails when `K`
    /// has skew, which PyTorch3D's `PerspectiveCameras` cannot express.
    pub fn from_camera(camera: &Camera, format: IntrinsicsFormat) -> Result<Self> {
        let k = &camera.k;
        if k[(0, 1)].abs() > 1e-12 * k[(0, 0)].abs().max(1.0) {
            return Err(GeometryError::BadIntrinsics {
                field: "k".into(),
                reason: format!(
                    "skew {} cannot be expressed as a PyTorch3D viewpoint",
                    k[(0, 1)]
                ),
            });
        }
        let (sx, sy) = format.rescale(camera.width, camera.height);
        let (w, h) = (camera.width as f64, camera.height as f64);
        let d = flip_xy();
        let r_p3d = (d * camera.r).transpose();
        let t_p3d = d * camera.t;
        Ok(Self {
            r: [
                [r_p3d[(0, 0)], r_p3d[(0, 1)], r_p3d[(0, 2)]],
                [r_p3d[(1, 0)], r_p3d[(1, 1)], r_p3d[(1, 2)]],
                [r_p3d[(2, 0)], r_p3d[(2, 1)], r_p3d[(2, 2)]],
            ],
            t: [t_p3d.x, t_p3d.y, t_p3d.z],
            focal_length: [k[(0, 0)] / sx, k[(1, 1)] / sy],
            principal_point: [
                (w / 2.0 - (k[(0, 2)] + 0.5)) / sx,
                (h / 2.0 - (k[(1, 2)] + 0.5)) / sy,
            ],
            intrinsics_format: format.as_str().to_string(),
        })
    }
}

fn prefix_field(e: GeometryError, prefix: &str) -> GeometryError {
    match e {
        GeometryError::NotARotation { reason, .. } => GeometryError::NotARotation {
            field: format!("{prefix}.R"),
            reason,
        },
        GeometryError::BadIntrinsics { reason, .. } => GeometryError::BadIntrinsics {
            field: format!("{prefix}.focal_length"),
            reason,
        },
        other => other,
    }
}
