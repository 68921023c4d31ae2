//! Epipolar-plane angles and random fundamental matrices.

mod common;

use common::*;
use epirank_geometry::*;
use nalgebra::{Point2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Distance between two angles modulo π.
fn angle_gap(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(PI);
    d.min(PI - d)
}

#[test]
fn corresponding_pixels_share_their_plane_angle() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let reference = random_pixel(&mut rng, c1.width, c1.height);
    let frame = PlaneAngleFrame::new(&f, &c2.k, &reference).unwrap();
    let pairs = visible_pairs(&c1, &c2, &object_points(400, 4));
    let mut spread = (f64::INFINITY, f64::NEG_INFINITY);
    for (x1, x2) in &pairs {
        let (a1, a2) = (frame.angle_in_first(x1), frame.angle_in_second(x2));
        assert!((0.0..PI).contains(&a1) && (0.0..PI).contains(&a2));
        assert!(angle_gap(a1, a2) < 1e-8, "{a1} vs {a2}");
        spread = (spread.0.min(a1), spread.1.max(a1));
    }
    assert!(spread.1 - spread.0 > 0.1, "angles barely vary: {spread:?}");
    assert!(
        frame.angle_in_first(&reference) < 1e-9 || PI - frame.angle_in_first(&reference) < 1e-9
    );
}

#[test]
fn angles_equal_the_metric_3d_plane_angles() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let reference = Point2::new(40.0, 200.0);
    let frame = PlaneAngleFrame::new(&f, &c2.k, &reference).unwrap();
    // Direct 3-D computation: plane through C1, C2 and the ray of a pixel.
    let b = (c2.centre() - c1.centre()).normalize();
    let normal = |x1: &Point2<f64>| {
        let n = b.cross(&c1.ray_direction(x1));
        n.normalize()
    };
    let n_ref = normal(&reference);
    let angle3d = |x1: &Point2<f64>| {
        let n = normal(x1);
        b.dot(&n_ref.cross(&n)).atan2(n_ref.dot(&n)).rem_euclid(PI)
    };
    let pts: Vec<Point2<f64>> = (0..40)
        .map(|i| Point2::new(8.0 * i as f64, 5.0 + 5.5 * i as f64))
        .collect();
    // The pencil's orientation (sign of the baseline) is a convention: the
    // two must agree up to one global reflection θ → −θ.
    let same = pts
        .iter()
        .all(|p| angle_gap(frame.angle_in_first(p), angle3d(p)) < 1e-8);
    let mirrored = pts
        .iter()
        .all(|p| angle_gap(frame.angle_in_first(p), -angle3d(p)) < 1e-8);
    assert!(
        same || mirrored,
        "F-based angles are not the 3-D plane angles"
    );
}

#[test]
fn grid_angles_and_errors() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let a = epipolar_plane_angles(
        &f,
        &c2.k,
        (224, 224),
        (224, 224),
        7,
        &Point2::new(100.0, 100.0),
    )
    .unwrap();
    assert_eq!((a.image1.len(), a.image2.len()), (49, 49));
    // Reference pixel at the epipole is refused, not a NaN.
    let (e1, _) = epipoles(&f).unwrap();
    let e1 = Point2::new(e1.x / e1.z, e1.y / e1.z);
    assert!(PlaneAngleFrame::new(&f, &c2.k, &e1).is_err());
    assert!(
        epipolar_plane_angles(&f, &c2.k, (224, 224), (224, 224), 0, &Point2::new(1.0, 1.0))
            .is_err()
    );
}

#[test]
fn random_fundamental_is_rank2_seeded_and_varied() {
    let (c1, c2) = asymmetric_pair();
    let draw =
        |seed| random_fundamental(&mut ChaCha8Rng::seed_from_u64(seed), &c1.k, &c2.k).unwrap();
    let f = draw(1);
    let sv = f.singular_values();
    assert!(sv.min() < 1e-12 * sv.max(), "not rank 2: {sv:?}");
    assert!(sv.max() > 0.0);
    assert_eq!(draw(1), f, "not deterministic for a seed");
    assert!((draw(2) - f).norm() > 1e-3);
    // Its angles are well defined on a grid.
    let a = epipolar_plane_angles(&f, &c2.k, (224, 224), (224, 224), 7, &Point2::new(3.0, 4.0))
        .unwrap();
    assert!(a
        .image1
        .iter()
        .chain(&a.image2)
        .all(|v| v.is_finite() && (0.0..PI).contains(v)));
    let v = Vector3::new(1.0, 2.0, 3.0);
    assert!((skew(&v) * v).norm() == 0.0);
}
