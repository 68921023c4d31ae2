//! The one error type of `epirank-geometry`.
//!
//! Every variant names the field or argument that was wrong, so that a
//! command-line tool can pass the message straight to the user.

/// Errors raised by the geometry crate. Nothing a user can pass in panics;
/// it ends up here instead.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum GeometryError {
    /// A matrix or vector holds NaN or ±∞.
    #[error("{field}: contains a non-finite value (NaN or infinity)")]
    NonFinite { field: String },

    /// The intrinsic matrix cannot be inverted, or is not of the form
    /// `[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`.
    #[error("{field}: {reason}")]
    BadIntrinsics { field: String, reason: String },

    /// A rotation matrix is not orthonormal with determinant +1.
    #[error("{field}: not a rotation matrix ({reason})")]
    NotARotation { field: String, reason: String },

    /// Width or height is zero.
    #[error("{field}: image size must be positive, got {width}×{height}")]
    BadImageSize {
        field: String,
        width: u32,
        height: u32,
    },

    /// A JSON value had the wrong shape or type.
    #[error("{field}: {reason}")]
    Json { field: String, reason: String },

    /// The fundamental matrix is unusable (zero, non-finite, …).
    #[error("fundamental matrix: {0}")]
    DegenerateFundamental(String),

    /// The two cameras share their centre, so no epipolar geometry exists.
    #[error("the two cameras have the same centre (baseline {baseline:.3e}): epipolar geometry is undefined")]
    ZeroBaseline { baseline: f64 },

    /// An image transform was chained onto an image of another size.
    #[error(
        "image transform expects a {expected_w}×{expected_h} input but was given {got_w}×{got_h}"
    )]
    SizeMismatch {
        expected_w: u32,
        expected_h: u32,
        got_w: u32,
        got_h: u32,
    },

    /// A crop, resize or grid argument is out of range.
    #[error("{0}")]
    BadArgument(String),

    /// Unknown `intrinsics_format` in a CO3D viewpoint.
    #[error("viewpoint.intrinsics_format: unknown format {0:?} (expected \"ndc_norm_image_bounds\" or \"ndc_isotropic\")")]
    UnknownIntrinsicsFormat(String),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, GeometryError>;
