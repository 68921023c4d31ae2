//! Property tests over random wide-baseline camera pairs (≥ 72° apart,
//! random intrinsics, image sizes, elevations, rolls and aim points).

mod common;

use common::*;
use epirank_geometry::*;
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn epipolar_constraint_and_construction_agree(seed in any::<u64>()) {
        let (c1, c2) = random_pair(seed);
        let f = fundamental(&c1, &c2).unwrap();
        let g = fundamental_from_projections(&c1.projection_matrix(), &c2.projection_matrix()).unwrap();
        prop_assert!((f - g).norm() < 1e-8, "F differs from [e2]x P2 P1+ by {}", (f - g).norm());
        for (x1, x2) in visible_pairs(&c1, &c2, &object_points(200, seed)) {
            prop_assert!(point_line_distance(&f, &x1, &x2) < 1e-5);
        }
    }

    #[test]
    fn guides_contain_correspondences_after_augmentation(seed in any::<u64>(), x0 in 0u32..40, y0 in 0u32..40, flip in any::<bool>()) {
        let (c1, c2) = random_pair(seed);
        let (w, h) = (c1.width, c1.height);
        let (cw, ch) = ((w - x0.min(w / 3)).max(16), (h - y0.min(h / 3)).max(16));
        let t1 = ImageTransform::resized_crop(w, h, x0.min(w / 3), y0.min(h / 3), cw.min(w - x0.min(w / 3)), ch.min(h - y0.min(h / 3)), 224, 224, flip).unwrap();
        let t2 = ImageTransform::resize(c2.width, c2.height, 224, 224).unwrap();
        let f = transform_fundamental(&fundamental(&c1, &c2).unwrap(), &t1, &t2).unwrap();
        let (a1, a2) = (t1.apply_to_camera(&c1).unwrap(), t2.apply_to_camera(&c2).unwrap());
        let s = 7;
        let g = epipolar_guides(&f, (224, 224), (224, 224), s, GuideRule::Band).unwrap();
        let grid = FeatureGrid::new(s, 224, 224).unwrap();
        for (x1, x2) in visible_pairs(&a1, &a2, &object_points(400, seed ^ 1)) {
            let (i, j) = (grid.cell_of(&x1).unwrap(), grid.cell_of(&x2).unwrap());
            prop_assert_eq!(g.g12[i * 49 + j], 1);
            prop_assert_eq!(g.g21[j * 49 + i], 1);
        }
    }

    #[test]
    fn co3d_round_trip(seed in any::<u64>(), iso in any::<bool>()) {
        let (c1, _) = random_pair(seed);
        let fmt = if iso { IntrinsicsFormat::NdcIsotropic } else { IntrinsicsFormat::NdcNormImageBounds };
        let back = Co3dViewpoint::from_camera(&c1, fmt).unwrap().to_camera(c1.height, c1.width).unwrap();
        prop_assert!((back.k - c1.k).norm() < 1e-9 * c1.k.norm());
        prop_assert!((back.r - c1.r).norm() < 1e-12);
        prop_assert!((back.t - c1.t).norm() < 1e-12);
    }

    #[test]
    fn plane_angles_agree_across_views(seed in any::<u64>()) {
        let (c1, c2) = random_pair(seed);
        let f = fundamental(&c1, &c2).unwrap();
        let reference = nalgebra::Point2::new(c1.width as f64 * 0.3, c1.height as f64 * 0.6);
        let Ok(frame) = PlaneAngleFrame::new(&f, &c2.k, &reference) else {
            return Ok(()); // reference pixel at the epipole: refused, fine
        };
        for (x1, x2) in visible_pairs(&c1, &c2, &object_points(100, seed)) {
            let d = (frame.angle_in_first(&x1) - frame.angle_in_second(&x2)).rem_euclid(std::f64::consts::PI);
            prop_assert!(d.min(std::f64::consts::PI - d) < 1e-6);
        }
    }

    #[test]
    fn arbitrary_matrices_never_panic(v in proptest::collection::vec(-1e6f64..1e6, 9), s in 1usize..16) {
        let f = nalgebra::Matrix3::from_row_slice(&v);
        let _ = epipolar_guides(&f, (97, 53), (64, 128), s, GuideRule::Band);
        let _ = epipolar_guides(&f, (97, 53), (64, 128), s, GuideRule::CentreLine { margin: 0.3 });
        let _ = enforce_rank2(&f);
        let _ = epipoles(&f);
        let _ = PlaneAngleFrame::new(&f, &Camera::intrinsics(100.0, 100.0, 50.0, 50.0), &nalgebra::Point2::new(1.0, 2.0));
    }
}
