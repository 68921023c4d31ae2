//! Fundamental matrix, epipolar lines and distances on asymmetric scenes.

mod common;

use approx::assert_relative_eq;
use common::*;
use epirank_geometry::*;
use nalgebra::{Matrix3, Point2, Point3, Vector3};

fn mean_line_distance(f: &Matrix3<f64>, pairs: &[(Point2<f64>, Point2<f64>)]) -> f64 {
    pairs
        .iter()
        .map(|(a, b)| point_line_distance(f, a, b))
        .sum::<f64>()
        / pairs.len() as f64
}

#[test]
fn scene_is_wide_baseline_and_asymmetric() {
    let (c1, c2) = asymmetric_pair();
    let (a, b) = (c1.centre().coords, c2.centre().coords);
    let angle = (a.dot(&b) / (a.norm() * b.norm())).acos().to_degrees();
    assert!(angle >= 72.0, "orbit separation {angle:.1}° < 72°");
    assert_ne!(c1.k, c2.k);
    assert_ne!(c1.width, c1.height);
    // The relative rotation is not about camera 1's optical axis.
    let (r, _) = relative_pose(&c1, &c2);
    let axis = nalgebra::Rotation3::from_matrix(&r).axis().unwrap();
    assert!(
        axis.z.abs() < 0.95,
        "relative rotation axis {axis:?} too close to the optical axis"
    );
}

#[test]
fn projected_points_satisfy_the_epipolar_constraint() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let pairs = visible_pairs(&c1, &c2, &object_points(500, 1));
    assert!(
        pairs.len() > 300,
        "only {} points visible in both views",
        pairs.len()
    );
    for (x1, x2) in &pairs {
        let r = Vector3::new(x2.x, x2.y, 1.0).dot(&(f * Vector3::new(x1.x, x1.y, 1.0)));
        assert!(r.abs() < 1e-9, "x2ᵀ F x1 = {r:e}");
        assert!(point_line_distance(&f, x1, x2) < 1e-6);
        assert!(
            epipolar_line_in_first(&f, x2)
                .unwrap()
                .signed_distance(x1)
                .abs()
                < 1e-6
        );
        assert!(sampson_distance(&f, x1, x2) < 1e-12);
    }
}

#[test]
fn transposed_f_or_k_fails_on_this_scene() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let pairs = visible_pairs(&c1, &c2, &object_points(500, 2));
    assert!(mean_line_distance(&f, &pairs) < 1e-6);
    let d_ft = mean_line_distance(&f.transpose(), &pairs);
    assert!(
        d_ft > 5.0,
        "using Fᵀ only gives a mean error of {d_ft:.3} px"
    );
    // Kᵀ instead of K⁻¹-side misuse: F = K2⁻¹ E K1⁻ᵀ.
    let e = essential(&c1, &c2).unwrap();
    let wrong = c2.k_inv() * e * c1.k_inv().transpose();
    let d_kt = mean_line_distance(&wrong, &pairs);
    assert!(
        d_kt > 5.0,
        "a transposed K only gives a mean error of {d_kt:.3} px"
    );
}

#[test]
fn f_agrees_with_the_projection_matrix_construction() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let g = fundamental_from_projections(&c1.projection_matrix(), &c2.projection_matrix()).unwrap();
    assert_relative_eq!(f, g, epsilon = 1e-9);
    // Both are rank 2 and normalised.
    let sv = f.singular_values();
    assert!(sv.min() < 1e-10 * sv.max());
    assert_relative_eq!(f.norm(), 1.0, epsilon = 1e-12);
}

#[test]
fn epipoles_are_the_other_camera_centres() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let (e1, e2) = epipoles(&f).unwrap();
    let p1 = c1.k * c1.to_camera(&c2.centre());
    let p2 = c2.k * c2.to_camera(&c1.centre());
    assert_relative_eq!(e1.cross(&p1.normalize()).norm(), 0.0, epsilon = 1e-9);
    assert_relative_eq!(e2.cross(&p2.normalize()).norm(), 0.0, epsilon = 1e-9);
    assert!((f * e1).norm() < 1e-10 && (f.transpose() * e2).norm() < 1e-10);
}

#[test]
fn rank2_enforcement_and_normalisation() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let noisy = f + Matrix3::new(1e-3, -2e-3, 0.0, 0.0, 5e-4, 1e-3, -1e-3, 0.0, 2e-3);
    assert!(noisy.singular_values().min() > 1e-5);
    let g = enforce_rank2(&noisy).unwrap();
    let sv = g.singular_values();
    assert!(sv.min() < 1e-12, "smallest singular value {}", sv.min());
    assert_relative_eq!(g.norm(), 1.0, epsilon = 1e-12);
    // Normalisation is scale- and sign-invariant.
    assert_relative_eq!(
        normalize_fundamental(&(-7.5 * f)).unwrap(),
        f,
        epsilon = 1e-12
    );
    assert!(normalize_fundamental(&Matrix3::zeros()).is_err());
    assert!(normalize_fundamental(&Matrix3::from_element(f64::NAN)).is_err());
}

#[test]
fn identical_centres_are_an_error_not_a_panic() {
    let (c1, _) = asymmetric_pair();
    // Same centre, different orientation: a pure rotation has no epipolar geometry.
    let r = nalgebra::Rotation3::from_euler_angles(0.1, 0.2, 0.3).into_inner() * c1.r;
    let c = c1.centre();
    let c2 = Camera::new(c1.k, r, -(r * c.coords), 200, 100).unwrap();
    assert!(matches!(
        fundamental(&c1, &c2),
        Err(GeometryError::ZeroBaseline { .. })
    ));
}

#[test]
fn sampson_distance_hand_computed() {
    // F for a pure horizontal translation with K = I: lines are rows y = y1.
    // F = [t]ₓ with t = (1, 0, 0) → F = [[0,0,0],[0,0,-1],[0,1,0]].
    let f = Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
    let x1 = Point2::new(3.0, 2.0);
    let x2 = Point2::new(7.0, 5.0);
    // x2ᵀ F x1 = y1 − y2 = −3; Fx1 = (0, −1, 2), Fᵀx2 = (0, 1, −5) → den = 2.
    assert_relative_eq!(sampson_distance(&f, &x1, &x2), 9.0 / 2.0, epsilon = 1e-12);
    // The line of x1 in image 2 is y = 2: distance 3.
    assert_relative_eq!(point_line_distance(&f, &x1, &x2), 3.0, epsilon = 1e-12);
    assert_relative_eq!(
        symmetric_epipolar_distance(&f, &x1, &x2),
        3.0,
        epsilon = 1e-12
    );
}

#[test]
fn sampson_approximates_the_squared_distance_to_the_line() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let (x1, x2) = visible_pairs(&c1, &c2, &object_points(50, 3))[0];
    let line = epipolar_line(&f, &x1).unwrap();
    let moved = Point2::new(x2.x + 2.0 * line.a, x2.y + 2.0 * line.b); // 2 px off the line
    assert_relative_eq!(point_line_distance(&f, &x1, &moved), 2.0, epsilon = 1e-9);
    let s = sampson_distance(&f, &x1, &moved);
    // The error is split over both images, so Sampson ≤ d² and of the same order.
    assert!(s > 0.5 && s <= 4.0 + 1e-9, "Sampson {s}");
}

#[test]
fn backprojection_inverts_projection() {
    let (c1, _) = asymmetric_pair();
    let x = Point3::new(0.3, -0.2, 0.4);
    let (p, depth) = c1.project(&x).unwrap();
    let y = c1.backproject(&p, depth);
    assert_relative_eq!(x, y, epsilon = 1e-12);
    let dir = c1.ray_direction(&p).normalize();
    assert_relative_eq!(dir, (x - c1.centre()).normalize(), epsilon = 1e-12);
    // Behind the camera → None.
    let behind = c1.centre() + (c1.centre() - x);
    assert!(c1.project(&behind).is_none());
}
