//! PyTorch3D / CO3Dv2 viewpoint conversion, checked against a literal
//! PyTorch3D-convention projection written here from PyTorch3D's docs.

mod common;

use approx::assert_relative_eq;
use common::*;
use epirank_geometry::*;
use nalgebra::{Point2, Point3};

/// PyTorch3D's `PerspectiveCameras` + NDC, literally: row vectors
/// `X_cam = X · R + T`; `x_ndc = fx · X/Z + px`; NDC +X left, +Y up; NDC ±1
/// on the image edges of each axis (`ndc_norm_image_bounds`) or of the
/// shorter axis (`ndc_isotropic`); pixel `i`'s centre at edge coordinate
/// `i + ½`. Returns the OpenCV pixel (origin at the top-left pixel centre).
fn pytorch3d_project(vp: &Co3dViewpoint, h: u32, w: u32, x: &Point3<f64>) -> Option<Point2<f64>> {
    let xw = [x.x, x.y, x.z];
    let mut xc = [0.0; 3];
    for (j, out) in xc.iter_mut().enumerate() {
        *out = (0..3).map(|k| xw[k] * vp.r[k][j]).sum::<f64>() + vp.t[j];
    }
    if xc[2] <= 0.0 {
        return None;
    }
    let ndc_x = vp.focal_length[0] * xc[0] / xc[2] + vp.principal_point[0];
    let ndc_y = vp.focal_length[1] * xc[1] / xc[2] + vp.principal_point[1];
    let (half_w, half_h) = (w as f64 / 2.0, h as f64 / 2.0);
    let (ux, uy) = match vp.intrinsics_format.as_str() {
        "ndc_norm_image_bounds" => (half_w, half_h),
        "ndc_isotropic" => (half_w.min(half_h), half_w.min(half_h)),
        other => panic!("format {other}"),
    };
    // NDC +1 is the left/top edge; edge coordinates grow right/down.
    let u_edge = half_w - ndc_x * ux;
    let v_edge = half_h - ndc_y * uy;
    Some(Point2::new(u_edge - 0.5, v_edge - 0.5))
}

fn viewpoints() -> Vec<(Co3dViewpoint, u32, u32)> {
    let r = nalgebra::Rotation3::from_euler_angles(0.3, -0.7, 1.1).into_inner();
    let mk = |fl: [f64; 2], pp: [f64; 2], fmt: &str| Co3dViewpoint {
        r: [
            [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
            [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
            [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
        ],
        t: [0.2, -0.3, 6.0],
        focal_length: fl,
        principal_point: pp,
        intrinsics_format: fmt.into(),
    };
    vec![
        (
            mk([2.1, 1.6], [0.05, -0.08], "ndc_norm_image_bounds"),
            300,
            200,
        ),
        (mk([1.8, 1.8], [-0.1, 0.12], "ndc_isotropic"), 180, 320),
        (
            mk([2.5, 2.2], [0.0, 0.0], "ndc_norm_image_bounds"),
            256,
            256,
        ),
    ]
}

#[test]
fn conversion_matches_a_literal_pytorch3d_projection() {
    for (vp, h, w) in viewpoints() {
        let cam = vp.to_camera(h, w).unwrap();
        assert_eq!((cam.width, cam.height), (w, h));
        let mut checked = 0;
        for p in object_points(300, 5) {
            let ours = cam.project(&p).map(|(x, _)| x);
            let theirs = pytorch3d_project(&vp, h, w, &p);
            match (ours, theirs) {
                (Some(a), Some(b)) => {
                    assert!(
                        (a - b).norm() < 1e-9,
                        "{a} vs {b} ({})",
                        vp.intrinsics_format
                    );
                    checked += 1;
                }
                (None, None) => {}
                other => panic!("visibility differs: {other:?}"),
            }
        }
        assert!(checked > 250);
    }
}

#[test]
fn hand_computed_viewpoint() {
    // R = I, T = (0, 0, 5), focal (2, 2), principal point 0, 100×100 image.
    let vp = Co3dViewpoint {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0, 0.0, 5.0],
        focal_length: [2.0, 2.0],
        principal_point: [0.0, 0.0],
        intrinsics_format: "ndc_norm_image_bounds".into(),
    };
    let cam = vp.to_camera(100, 100).unwrap();
    // World +X is PyTorch3D's "left": x_ndc = 0.4 → edge coordinate 30 → pixel 29.5.
    let (p, depth) = cam.project(&Point3::new(1.0, 0.0, 0.0)).unwrap();
    assert_relative_eq!(p, Point2::new(29.5, 49.5), epsilon = 1e-12);
    assert_relative_eq!(depth, 5.0);
    // World +Y is "up": it lands above the centre (smaller row).
    let (q, _) = cam.project(&Point3::new(0.0, 1.0, 0.0)).unwrap();
    assert_relative_eq!(q, Point2::new(49.5, 29.5), epsilon = 1e-12);
    assert_relative_eq!(cam.k[(0, 0)], 100.0);
}

#[test]
fn conversion_round_trips() {
    for (vp, h, w) in viewpoints() {
        let cam = vp.to_camera(h, w).unwrap();
        let fmt = IntrinsicsFormat::parse(&vp.intrinsics_format).unwrap();
        let back = Co3dViewpoint::from_camera(&cam, fmt).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                assert_relative_eq!(back.r[i][j], vp.r[i][j], epsilon = 1e-12);
            }
            assert_relative_eq!(back.t[i], vp.t[i], epsilon = 1e-12);
        }
        for i in 0..2 {
            assert_relative_eq!(back.focal_length[i], vp.focal_length[i], epsilon = 1e-12);
            assert_relative_eq!(
                back.principal_point[i],
                vp.principal_point[i],
                epsilon = 1e-12
            );
        }
        assert_eq!(back.intrinsics_format, vp.intrinsics_format);
        // And camera → viewpoint → camera.
        let again = back.to_camera(h, w).unwrap();
        assert_relative_eq!(again.k, cam.k, epsilon = 1e-9);
        assert_relative_eq!(again.r, cam.r, epsilon = 1e-12);
    }
    // OpenCV cameras of a synthetic pair survive both formats.
    let (c1, _) = asymmetric_pair();
    for fmt in [
        IntrinsicsFormat::NdcNormImageBounds,
        IntrinsicsFormat::NdcIsotropic,
    ] {
        let vp = Co3dViewpoint::from_camera(&c1, fmt).unwrap();
        let back = vp.to_camera(c1.height, c1.width).unwrap();
        assert_relative_eq!(back.k, c1.k, epsilon = 1e-9);
        assert_relative_eq!(back.r, c1.r, epsilon = 1e-12);
        assert_relative_eq!(back.t, c1.t, epsilon = 1e-12);
        let json = serde_json::to_value(&vp).unwrap();
        assert!(json.get("R").is_some() && json.get("T").is_some());
        let parsed: Co3dViewpoint = serde_json::from_value(json).unwrap();
        assert_eq!(parsed, vp);
    }
}

#[test]
fn bad_viewpoints_are_errors() {
    let (mut vp, h, w) = viewpoints().remove(0);
    vp.intrinsics_format = "screen".into();
    assert!(matches!(
        vp.to_camera(h, w),
        Err(GeometryError::UnknownIntrinsicsFormat(_))
    ));
    let (mut vp, h, w) = viewpoints().remove(0);
    vp.r[0][0] += 0.5;
    assert!(matches!(
        vp.to_camera(h, w),
        Err(GeometryError::NotARotation { .. })
    ));
    let (mut vp, h, w) = viewpoints().remove(0);
    vp.focal_length = [0.0, 1.0];
    assert!(vp.to_camera(h, w).is_err());
    let (mut vp, _, _) = viewpoints().remove(0);
    vp.t[1] = f64::NAN;
    assert!(vp.to_camera(10, 10).is_err());
    let (vp, _, _) = viewpoints().remove(0);
    assert!(vp.to_camera(0, 10).is_err());
    let (c1, _) = asymmetric_pair();
    let mut skewed = c1.clone();
    skewed.k[(0, 1)] = 3.0;
    assert!(Co3dViewpoint::from_camera(&skewed, IntrinsicsFormat::NdcIsotropic).is_err());
}
