//! Image transforms: hand-checked maps, composition, K and F updates.

mod common;

use approx::assert_relative_eq;
use common::*;
use epirank_geometry::*;
use nalgebra::Point2;

#[test]
fn hand_checked_maps() {
    // Halving 100 px: pixel 0 spans [−½, ½] → [−½, 0], centre −¼.
    let r = ImageTransform::resize(100, 80, 50, 40).unwrap();
    assert_relative_eq!(r.apply(&Point2::new(0.0, 0.0)), Point2::new(-0.25, -0.25));
    // The image's outer edge maps to the new outer edge.
    assert_relative_eq!(r.apply(&Point2::new(99.5, 79.5)), Point2::new(49.5, 39.5));
    let c = ImageTransform::crop(100, 80, 10, 20, 30, 40).unwrap();
    assert_relative_eq!(c.apply(&Point2::new(10.0, 20.0)), Point2::new(0.0, 0.0));
    let f = ImageTransform::hflip(100, 80).unwrap();
    assert_relative_eq!(f.apply(&Point2::new(0.0, 5.0)), Point2::new(99.0, 5.0));
    assert_relative_eq!(f.apply(&Point2::new(49.5, 5.0)), Point2::new(49.5, 5.0));
}

#[test]
fn composition_order_matters_and_is_checked() {
    let crop = ImageTransform::crop(200, 100, 20, 10, 100, 80).unwrap();
    let resize = ImageTransform::resize(100, 80, 224, 224).unwrap();
    let t = crop.then(&resize).unwrap();
    assert_eq!(
        (t.in_width, t.in_height, t.out_width, t.out_height),
        (200, 100, 224, 224)
    );
    let p = Point2::new(57.0, 33.0);
    assert_relative_eq!(t.apply(&p), resize.apply(&crop.apply(&p)), epsilon = 1e-12);
    // Resize(100×80 → 224²) cannot follow a 200×100 identity.
    let id = ImageTransform::identity(200, 100).unwrap();
    assert!(matches!(
        id.then(&resize),
        Err(GeometryError::SizeMismatch { .. })
    ));
    // resized_crop = crop → resize → flip.
    let rc = ImageTransform::resized_crop(200, 100, 20, 10, 100, 80, 224, 224, true).unwrap();
    let manual = t.then(&ImageTransform::hflip(224, 224).unwrap()).unwrap();
    assert_relative_eq!(rc.a, manual.a, epsilon = 1e-12);
}

#[test]
fn bad_transforms_are_errors() {
    assert!(ImageTransform::crop(100, 100, 50, 0, 60, 10).is_err());
    assert!(ImageTransform::crop(100, 100, 0, 0, 0, 10).is_err());
    assert!(ImageTransform::resize(0, 100, 10, 10).is_err());
    assert!(ImageTransform::hflip(0, 1).is_err());
    let (c1, _) = asymmetric_pair();
    let t = ImageTransform::resize(10, 10, 5, 5).unwrap();
    assert!(matches!(
        t.apply_to_camera(&c1),
        Err(GeometryError::SizeMismatch { .. })
    ));
}

#[test]
fn cameras_and_f_follow_the_transforms() {
    let (c1, c2) = asymmetric_pair();
    let t1 = ImageTransform::resized_crop(c1.width, c1.height, 40, 12, 200, 190, 224, 224, true)
        .unwrap();
    let t2 = ImageTransform::resized_crop(c2.width, c2.height, 3, 50, 180, 160, 112, 112, false)
        .unwrap();
    let (a1, a2) = (
        t1.apply_to_camera(&c1).unwrap(),
        t2.apply_to_camera(&c2).unwrap(),
    );
    let f = transform_fundamental(&fundamental(&c1, &c2).unwrap(), &t1, &t2).unwrap();
    let pairs = visible_pairs(&a1, &a2, &object_points(800, 7));
    assert!(pairs.len() > 100);
    for (x1, x2) in &pairs {
        assert!(point_line_distance(&f, x1, x2) < 1e-6);
    }
    // The flipped camera has a negative focal length and still projects correctly.
    assert!(a1.k[(0, 0)] < 0.0);
    // Forgetting the update breaks the constraint.
    let stale = fundamental(&c1, &c2).unwrap();
    let err: f64 = pairs
        .iter()
        .map(|(a, b)| point_line_distance(&stale, a, b))
        .sum::<f64>()
        / pairs.len() as f64;
    assert!(err > 5.0, "an un-updated F is off by only {err:.2} px");
}
