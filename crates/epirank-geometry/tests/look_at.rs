//! `camera::look_at` / `Camera::looking_at`: the target lands on the
//! principal point, world up points up in the image, roll turns the image,
//! and looking straight down still gives a proper rotation.

use epirank_geometry::camera::look_at;
use epirank_geometry::Camera;
use nalgebra::{Point3, Vector3};

fn k() -> nalgebra::Matrix3<f64> {
    Camera::intrinsics(300.0, 310.0, 150.0, 110.0)
}

fn assert_rotation(r: &nalgebra::Matrix3<f64>) {
    assert!((r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-12);
    assert!((r.determinant() - 1.0).abs() < 1e-12);
}

#[test]
fn the_target_projects_to_the_principal_point_in_front_of_the_camera() {
    let eye = Point3::new(3.0, -2.0, 1.5);
    let target = Point3::new(0.2, 0.1, -0.3);
    let cam = Camera::looking_at(k(), &eye, &target, 0.3, 320, 240).unwrap();
    assert_rotation(&cam.r);
    assert!((cam.centre() - eye).norm() < 1e-12);
    let (p, depth) = cam.project(&target).unwrap();
    assert!(
        (p.x - 150.0).abs() < 1e-9 && (p.y - 110.0).abs() < 1e-9,
        "{p}"
    );
    assert!((depth - (target - eye).norm()).abs() < 1e-12);
}

#[test]
fn world_up_is_image_up_without_roll_and_roll_turns_the_image() {
    let eye = Point3::new(4.0, 0.0, 0.0);
    let origin = Point3::origin();
    let above = Point3::new(0.0, 0.0, 0.5);
    let cam = Camera::looking_at(k(), &eye, &origin, 0.0, 320, 240).unwrap();
    let (p, _) = cam.project(&above).unwrap();
    // OpenCV image y points down: a point above the target has a smaller y.
    assert!((p.x - 150.0).abs() < 1e-9 && p.y < 110.0 - 1.0, "{p}");
    let rolled =
        Camera::looking_at(k(), &eye, &origin, std::f64::consts::FRAC_PI_2, 320, 240).unwrap();
    let (q, _) = rolled.project(&above).unwrap();
    // A quarter turn about the optical axis moves "up" onto the x axis.
    assert!(
        (q.y - 110.0).abs() < 1e-9 && (q.x - 150.0).abs() > 1.0,
        "{q}"
    );
}

#[test]
fn looking_straight_down_falls_back_to_world_x() {
    let r = look_at(&Vector3::new(0.0, 0.0, 5.0), &Vector3::zeros(), 0.0);
    assert_rotation(&r);
    assert_eq!(r.row(0).transpose(), Vector3::x());
    assert_eq!(r.row(2).transpose(), -Vector3::z());
}
