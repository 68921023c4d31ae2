//! Training pairs' geometry: the epipolar guides of a matching pair **after
//! the actual augmentation of each image** (paper Sec. 5.2: F follows the
//! random crop). The cameras are updated through each image's
//! [`Plan`](crate::pipeline::Plan) (`K' = A K`) and the guides rasterised
//! from their fundamental matrix, which equals `A₂⁻ᵀ F A₁⁻¹`.

use epirank_geometry::{
    epipolar_guides, fundamental, Camera, EpipolarGuides, GeometryError, GuideRule,
};

use crate::pipeline::{PipelineError, Plan};

/// Guides of a pair of augmented images, or `None` when the pair has no
/// usable epipolar geometry (the cameras share their centre).
///
/// `cam1`, `cam2`: the cameras of the stored images; `plan1`, `plan2`: the
/// augmentations applied to them; `s`: the feature grid of the network input.
pub fn augmented_pair_guides(
    cam1: &Camera,
    cam2: &Camera,
    plan1: &Plan,
    plan2: &Plan,
    s: usize,
    rule: GuideRule,
) -> Result<Option<EpipolarGuides>, PipelineError> {
    let a1 = plan1.transform()?.apply_to_camera(cam1)?;
    let a2 = plan2.transform()?.apply_to_camera(cam2)?;
    let f = match fundamental(&a1, &a2) {
        Ok(f) => f,
        Err(GeometryError::ZeroBaseline { .. }) => return Ok(None),
        Err(e) => return Err(e.into()),
    };
    Ok(Some(epipolar_guides(
        &f,
        (a1.width, a1.height),
        (a2.width, a2.height),
        s,
        rule,
    )?))
}
