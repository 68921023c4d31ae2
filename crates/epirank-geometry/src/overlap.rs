//! The Overlap Score of an object instance (paper Appendix E): how much of
//! the object its views see in common. The paper computes it from CO3D's
//! point clouds without giving a formula; here it is the mean, over every
//! pair of the instance's views, of the intersection over union of the
//! sets of points each view sees. Large pose changes give low scores.
//!
//! A point is *seen* by a camera when it projects inside the image in
//! front of the camera and is not hidden by the cloud itself: the image is
//! divided into [`VISIBILITY_GRID`]² cells, each keeping its nearest depth,
//! and a point counts when its depth is within [`VISIBILITY_TOLERANCE`] ×
//! the cloud's bounding-box diagonal of its cell's nearest.

use nalgebra::Point3;

use crate::Camera;

/// Cells per image side of the visibility z-buffer.
pub const VISIBILITY_GRID: usize = 32;
/// Depth tolerance of the z-buffer, as a fraction of the point cloud's
/// bounding-box diagonal.
pub const VISIBILITY_TOLERANCE: f64 = 0.05;

/// The diagonal of the axis-aligned bounding box of `points`.
pub fn diameter(points: &[Point3<f64>]) -> f64 {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f64>().sqrt()
}

/// Which of `points` the camera sees (module docs); `tol` is the absolute
/// depth tolerance.
pub fn visible_points(points: &[Point3<f64>], cam: &Camera, tol: f64) -> Vec<bool> {
    let g = VISIBILITY_GRID;
    let cell = |x: f64, y: f64| -> usize {
        let cx = (((x + 0.5) / cam.width as f64) * g as f64).floor() as usize;
        let cy = (((y + 0.5) / cam.height as f64) * g as f64).floor() as usize;
        cy.min(g - 1) * g + cx.min(g - 1)
    };
    let projected: Vec<Option<(usize, f64)>> = points
        .iter()
        .map(|p| {
            cam.project(p)
                .filter(|(px, _)| cam.contains(px))
                .map(|(px, z)| (cell(px.x, px.y), z))
        })
        .collect();
    let mut nearest = vec![f64::INFINITY; g * g];
    for &(c, z) in projected.iter().flatten() {
        nearest[c] = nearest[c].min(z);
    }
    projected
        .iter()
        .map(|p| p.is_some_and(|(c, z)| z <= nearest[c] + tol))
        .collect()
}

/// The Overlap Score of an instance seen by `cameras` (at least two), with
/// its point cloud `points`: mean pairwise IoU of the visible sets, in
/// `[0, 1]`. `None` with fewer than two cameras or no point seen by any.
pub fn overlap_score(points: &[Point3<f64>], cameras: &[Camera]) -> Option<f64> {
    if cameras.len() < 2 || points.is_empty() {
        return None;
    }
    let tol = VISIBILITY_TOLERANCE * diameter(points);
    let seen: Vec<Vec<bool>> = cameras
        .iter()
        .map(|c| visible_points(points, c, tol))
        .collect();
    let (mut sum, mut pairs) = (0.0, 0usize);
    for a in 0..seen.len() {
        for b in a + 1..seen.len() {
            let (mut inter, mut union) = (0usize, 0usize);
            for (x, y) in seen[a].iter().zip(&seen[b]) {
                inter += usize::from(*x && *y);
                union += usize::from(*x || *y);
            }
            if union > 0 {
                sum += inter as f64 / union as f64;
                pairs += 1;
            }
        }
    }
    (pairs > 0).then(|| sum / pairs as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Rotation3, Vector3};

    /// A unit sphere of points (Fibonacci lattice).
    fn sphere(n: usize) -> Vec<Point3<f64>> {
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - y * y).sqrt();
                let t = golden * i as f64;
                Point3::new(r * t.cos(), y, r * t.sin())
            })
            .collect()
    }

    /// A camera at distance 4 looking at the origin from azimuth `deg`
    /// about the y axis (non-square image, off-centre principal point).
    fn orbit(deg: f64) -> Camera {
        let rot = Rotation3::from_axis_angle(&Vector3::y_axis(), deg.to_radians());
        let r = rot.matrix().transpose();
        let c = rot * Vector3::new(0.0, 0.0, -4.0);
        let t = -(r * c);
        let k = Matrix3::new(300.0, 0.0, 150.0, 0.0, 310.0, 110.0, 0.0, 0.0, 1.0);
        Camera::new(k, r, t, 320, 240).unwrap()
    }

    #[test]
    fn a_view_sees_the_front_half_only() {
        let pts = sphere(4000);
        let tol = VISIBILITY_TOLERANCE * diameter(&pts);
        let v = visible_points(&pts, &orbit(0.0), tol);
        let frac = v.iter().filter(|&&b| b).count() as f64 / pts.len() as f64;
        // From distance 4 a sphere shows a cap of (1 - 1/4)/2 = 37.5 % of
        // its surface; the z-buffer keeps roughly that, not all of it.
        assert!((0.3..0.5).contains(&frac), "{frac}");
        // Every seen point faces the camera (z < 0 side, the camera at z = -4).
        assert!(pts.iter().zip(&v).all(|(p, &s)| !s || p.z < 0.3));
    }

    #[test]
    fn overlap_falls_with_the_angle_between_views() {
        let pts = sphere(4000);
        let same = overlap_score(&pts, &[orbit(10.0), orbit(10.0)]).unwrap();
        assert!((same - 1.0).abs() < 1e-12);
        let near = overlap_score(&pts, &[orbit(0.0), orbit(30.0)]).unwrap();
        let far = overlap_score(&pts, &[orbit(0.0), orbit(90.0)]).unwrap();
        let opposite = overlap_score(&pts, &[orbit(0.0), orbit(180.0)]).unwrap();
        assert!(
            1.0 > near && near > far && far > opposite,
            "{near} {far} {opposite}"
        );
        // Opposite views share (almost) nothing: occlusion is modelled.
        assert!(opposite < 0.05, "{opposite}");
        // Five views 72° apart (CO3D-Retrieve) lie in between.
        let five: Vec<Camera> = (0..5).map(|i| orbit(72.0 * i as f64)).collect();
        let os = overlap_score(&pts, &five).unwrap();
        assert!(opposite < os && os < near, "{os}");
        assert!(overlap_score(&pts, &five[..1]).is_none());
    }
}
