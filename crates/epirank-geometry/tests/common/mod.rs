//! Synthetic two-camera scenes shared by the geometry tests.
//!
//! Every scene is deliberately asymmetric (DESIGN.md, "Conventions"):
//! K₁ ≠ K₂, non-square images, a roll about the optical axis combined with
//! an orbit so the relative rotation is off the optical axis, and a wide
//! baseline (≥ 72° about the object), so that `Fᵀ` for `F` or `Kᵀ` for `K`
//! fails the checks.
#![allow(dead_code)]

use epirank_geometry::Camera;
use nalgebra::{Matrix3, Point2, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A camera on a sphere of `radius` about the origin at the given azimuth
/// and elevation (radians), aimed at `target`.
#[allow(clippy::too_many_arguments)]
pub fn orbit_camera(
    azimuth: f64,
    elevation: f64,
    radius: f64,
    roll: f64,
    target: Point3<f64>,
    k: Matrix3<f64>,
    width: u32,
    height: u32,
) -> Camera {
    let c = Point3::new(
        radius * elevation.cos() * azimuth.cos(),
        radius * elevation.cos() * azimuth.sin(),
        radius * elevation.sin(),
    );
    Camera::looking_at(k, &c, &target, roll, width, height).expect("valid synthetic camera")
}

/// The reference scene: 80° apart in azimuth, different elevations, rolls,
/// intrinsics and image sizes.
pub fn asymmetric_pair() -> (Camera, Camera) {
    let k1 = Camera::intrinsics(300.0, 310.0, 165.0, 118.0);
    let k2 = Camera::intrinsics(420.0, 400.0, 95.0, 150.0);
    let c1 = orbit_camera(
        0.1,
        0.25,
        4.0,
        0.2,
        Point3::new(0.05, -0.1, 0.0),
        k1,
        320,
        240,
    );
    let c2 = orbit_camera(
        0.1 + 80f64.to_radians(),
        0.6,
        3.5,
        -0.35,
        Point3::new(-0.1, 0.05, 0.1),
        k2,
        200,
        280,
    );
    (c1, c2)
}

/// Random points in a ball of radius 1 about the origin (the "object").
pub fn object_points(n: usize, seed: u64) -> Vec<Point3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pts = Vec::with_capacity(n);
    while pts.len() < n {
        let p = Vector3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
        );
        if p.norm() <= 1.0 {
            pts.push(Point3::from(p));
        }
    }
    pts
}

/// Projections of the points visible (in front, inside the image) in both cameras.
pub fn visible_pairs(
    c1: &Camera,
    c2: &Camera,
    pts: &[Point3<f64>],
) -> Vec<(Point2<f64>, Point2<f64>)> {
    pts.iter()
        .filter_map(|p| {
            let (x1, _) = c1.project(p)?;
            let (x2, _) = c2.project(p)?;
            (c1.contains(&x1) && c2.contains(&x2)).then_some((x1, x2))
        })
        .collect()
}

/// A random camera pair for property tests: random intrinsics, sizes,
/// orbit positions at least 72° apart, elevations, rolls and aim points.
pub fn random_pair(seed: u64) -> (Camera, Camera) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cam = |rng: &mut ChaCha8Rng, az: f64| {
        let w = rng.gen_range(96..400);
        let h = rng.gen_range(96..400);
        let f = rng.gen_range(0.8..2.0) * w.max(h) as f64;
        let k = Camera::intrinsics(
            f,
            f * rng.gen_range(0.9..1.1),
            w as f64 * rng.gen_range(0.35..0.65),
            h as f64 * rng.gen_range(0.35..0.65),
        );
        let target = Point3::new(
            rng.gen_range(-0.2..0.2),
            rng.gen_range(-0.2..0.2),
            rng.gen_range(-0.2..0.2),
        );
        orbit_camera(
            az,
            rng.gen_range(-0.6..0.9),
            rng.gen_range(3.0..6.0),
            rng.gen_range(-0.5..0.5),
            target,
            k,
            w,
            h,
        )
    };
    let az1 = rng.gen_range(0.0..std::f64::consts::TAU);
    let sep = rng.gen_range(72f64.to_radians()..150f64.to_radians());
    let c1 = cam(&mut rng, az1);
    let c2 = cam(&mut rng, az1 + sep);
    (c1, c2)
}
