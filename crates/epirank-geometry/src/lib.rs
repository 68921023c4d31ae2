//! # epirank-geometry
//!
//! Exact multi-view epipolar geometry for epirank, in `f64` over `nalgebra`:
//! the ground truth the Epipolar Loss (paper Sec. 3.3) and the Epipolar
//! Positional Encoding (Sec. 3.4) are computed from.
//!
//! - [`Camera`]: pinhole cameras in the OpenCV convention (DESIGN.md);
//! - [`co3d`]: PyTorch3D / CO3Dv2 NDC viewpoints ↔ OpenCV cameras;
//! - [`fundamental`]: relative pose, `E`, `F` (`x₂ᵀ F x₁ = 0`), rank 2, epipoles;
//! - [`transform`]: resize / crop / flip as 3×3 pixel maps, `K' = A K`,
//!   `F' = A₂⁻ᵀ F A₁⁻¹`;
//! - [`epipolar`]: epipolar lines, point–line and Sampson distances;
//! - [`guide`]: the `s² × s²` epipolar guides `G12`, `G21`;
//! - [`plane`]: epipolar-plane angles and random fundamental matrices;
//! - [`json`]: the camera JSON schema of manifests and `pair.json`;
//! - `estimate` (cargo feature `estimate`, on by default): `F` from the
//!   images alone — SIFT, ratio + mutual matching, MAGSAC++ through OpenCV.
//!
//! Try it: `cargo run -p epirank -- geometry guide --cameras examples/pair.json --grid 7`.
//!
//! Cameras come from manifests (`epirank-data` converts CO3D viewpoints once,
//! at the dataset builder); `F`, guides and plane angles go on to
//! `epirank-train`, which turns them into the tensors of the Epipolar Loss
//! and the EPE.

pub mod camera;
pub mod co3d;
pub mod epipolar;
pub mod error;
#[cfg(feature = "estimate")]
pub mod estimate;
pub mod fundamental;
pub mod guide;
pub mod json;
pub mod overlap;
pub mod plane;
pub mod transform;

pub use camera::Camera;
pub use co3d::{Co3dViewpoint, IntrinsicsFormat};
pub use epipolar::{
    epipolar_line, epipolar_line_in_first, point_line_distance, sampson_distance,
    symmetric_epipolar_distance, Line,
};
pub use error::{GeometryError, Result};
pub use fundamental::{
    enforce_rank2, epipoles, essential, fundamental, fundamental_from_projections,
    normalize_fundamental, relative_pose, skew,
};
pub use guide::{epipolar_guides, EpipolarGuides, FeatureGrid, GuideRule};
pub use json::camera_pair_from_json;
pub use overlap::{overlap_score, visible_points};
pub use plane::{
    epipolar_plane_angles, random_fundamental, random_pixel, PlaneAngleFrame, PlaneAngles,
};
pub use transform::{transform_fundamental, ImageTransform};
