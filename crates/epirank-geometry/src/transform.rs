//! Image transforms as 3×3 pixel maps, and how `K` and `F` follow them.
//!
//! A transform maps a pixel `x` of its input image to `x' = A x`
//! (homogeneous, OpenCV pixel-centre convention). Then a camera's
//! intrinsics become `K' = A K` and a pair's fundamental matrix becomes
//! `F' = A₂⁻ᵀ F A₁⁻¹`, since `x₂'ᵀ F' x₁' = x₂ᵀ A₂ᵀ A₂⁻ᵀ F A₁⁻¹ A₁ x₁ = 0`.
//!
//! The training augmentation (RandomResizedCrop + horizontal flip, paper
//! Sec. 5.2) is `crop → resize → flip`, built with [`ImageTransform::then`].

use nalgebra::{Matrix3, Point2, Vector3};

use crate::camera::Camera;
use crate::error::{GeometryError, Result};

/// An image-to-image pixel map with the sizes of its input and output.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageTransform {
    /// `x_out = a · x_in` (homogeneous pixel coordinates).
    pub a: Matrix3<f64>,
    pub in_width: u32,
    pub in_height: u32,
    pub out_width: u32,
    pub out_height: u32,
}

fn check_size(w: u32, h: u32, what: &str) -> Result<()> {
    if w == 0 || h == 0 {
        return Err(GeometryError::BadArgument(format!(
            "{what}: size must be positive, got {w}×{h}"
        )));
    }
    Ok(())
}

impl ImageTransform {
    /// The identity on a `width × height` image.
    pub fn identity(width: u32, height: u32) -> Result<Self> {
        check_size(width, height, "identity")?;
        Ok(Self {
            a: Matrix3::identity(),
            in_width: width,
            in_height: height,
            out_width: width,
            out_height: height,
        })
    }

    /// Resizes `in_w × in_h` to `out_w × out_h`. Pixel *edges* scale, so
    /// `u' + ½ = (out_w / in_w)(u + ½)`.
    pub fn resize(in_w: u32, in_h: u32, out_w: u32, out_h: u32) -> Result<Self> {
        check_size(in_w, in_h, "resize input")?;
        check_size(out_w, out_h, "resize output")?;
        let sx = out_w as f64 / in_w as f64;
        let sy = out_h as f64 / in_h as f64;
        Ok(Self {
            a: Matrix3::new(
                sx,
                0.0,
                0.5 * sx - 0.5,
                0.0,
                sy,
                0.5 * sy - 0.5,
                0.0,
                0.0,
                1.0,
            ),
            in_width: in_w,
            in_height: in_h,
            out_width: out_w,
            out_height: out_h,
        })
    }

    /// Crops the `w × h` window whose top-left pixel is `(x0, y0)` out of an
    /// `in_w × in_h` image; the window must lie inside the image.
    pub fn crop(in_w: u32, in_h: u32, x0: u32, y0: u32, w: u32, h: u32) -> Result<Self> {
        check_size(in_w, in_h, "crop input")?;
        check_size(w, h, "crop window")?;
        if x0 as u64 + w as u64 > in_w as u64 || y0 as u64 + h as u64 > in_h as u64 {
            return Err(GeometryError::BadArgument(format!(
                "crop window {w}×{h} at ({x0}, {y0}) does not fit in a {in_w}×{in_h} image"
            )));
        }
        Ok(Self {
            a: Matrix3::new(
                1.0,
                0.0,
                -(x0 as f64),
                0.0,
                1.0,
                -(y0 as f64),
                0.0,
                0.0,
                1.0,
            ),
            in_width: in_w,
            in_height: in_h,
            out_width: w,
            out_height: h,
        })
    }

    /// Mirrors a `width × height` image left to right: `u' = W − 1 − u`.
    pub fn hflip(width: u32, height: u32) -> Result<Self> {
        check_size(width, height, "hflip")?;
        Ok(Self {
            a: Matrix3::new(-1.0, 0.0, width as f64 - 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
            in_width: width,
            in_height: height,
            out_width: width,
            out_height: height,
        })
    }

    /// Crop of a window, resized to `out_w × out_h`, optionally mirrored:
    /// torchvision's `RandomResizedCrop` followed by `RandomHorizontalFlip`.
    #[allow(clippy::too_many_arguments)]
    pub fn resized_crop(
        in_w: u32,
        in_h: u32,
        x0: u32,
        y0: u32,
        w: u32,
        h: u32,
        out_w: u32,
        out_h: u32,
        flip: bool,
    ) -> Result<Self> {
        let t = Self::crop(in_w, in_h, x0, y0, w, h)?.then(&Self::resize(w, h, out_w, out_h)?)?;
        if flip {
            t.then(&Self::hflip(out_w, out_h)?)
        } else {
            Ok(t)
        }
    }

    /// `self` followed by `next`; `next`'s input size must equal `self`'s
    /// output size.
    pub fn then(&self, next: &ImageTransform) -> Result<Self> {
        if (next.in_width, next.in_height) != (self.out_width, self.out_height) {
            return Err(GeometryError::SizeMismatch {
                expected_w: next.in_width,
                expected_h: next.in_height,
                got_w: self.out_width,
                got_h: self.out_height,
            });
        }
        Ok(Self {
            a: next.a * self.a,
            in_width: self.in_width,
            in_height: self.in_height,
            out_width: next.out_width,
            out_height: next.out_height,
        })
    }

    /// Maps a pixel of the input image to the output image.
    pub fn apply(&self, p: &Point2<f64>) -> Point2<f64> {
        let q = self.a * Vector3::new(p.x, p.y, 1.0);
        Point2::new(q.x / q.z, q.y / q.z)
    }

    /// The camera that sees the transformed image: `K' = A K`, new size.
    pub fn apply_to_camera(&self, cam: &Camera) -> Result<Camera> {
        if (cam.width, cam.height) != (self.in_width, self.in_height) {
            return Err(GeometryError::SizeMismatch {
                expected_w: self.in_width,
                expected_h: self.in_height,
                got_w: cam.width,
                got_h: cam.height,
            });
        }
        Camera::new(
            self.a * cam.k,
            cam.r,
            cam.t,
            self.out_width,
            self.out_height,
        )
    }

    /// Inverse of the pixel map.
    pub fn a_inv(&self) -> Result<Matrix3<f64>> {
        self.a
            .try_inverse()
            .ok_or_else(|| GeometryError::BadArgument("image transform is not invertible".into()))
    }
}

/// Updates a fundamental matrix for transforms of both images:
/// `F' = A₂⁻ᵀ F A₁⁻¹`, normalised.
pub fn transform_fundamental(
    f: &Matrix3<f64>,
    t1: &ImageTransform,
    t2: &ImageTransform,
) -> Result<Matrix3<f64>> {
    crate::fundamental::normalize_fundamental(&(t2.a_inv()?.transpose() * f * t1.a_inv()?))
}
