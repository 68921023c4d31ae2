//! The image-only estimator (SIFT + ratio/mutual matching + MAGSAC++) on
//! ray-cast scenes with known cameras: `F` must agree with the cameras' `F`
//! on true correspondences, in the crate's orientation (`x₂ᵀ F x₁ = 0`, so a
//! transposed result fails), through internal resizing, and fail softly on
//! images with nothing to match.
#![cfg(feature = "estimate")]

mod common;

use common::orbit_camera;
use epirank_geometry::estimate::{detect, estimate, EstimatorConfig, GrayImage};
use epirank_geometry::{fundamental, point_line_distance, Camera};
use nalgebra::{Matrix3, Point2, Point3, Vector3};

/// Axis-aligned boxes (centre, half-size) standing on a ground square.
struct Scene {
    boxes: Vec<(Vector3<f64>, Vector3<f64>)>,
}

fn hash3(i: i64, j: i64, k: i64) -> f64 {
    let mut h = (i.wrapping_mul(73_856_093)
        ^ j.wrapping_mul(19_349_663)
        ^ k.wrapping_mul(83_492_791)) as u64;
    h ^= h >> 33;
    h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
    h ^= h >> 33;
    (h % 10_000) as f64 / 10_000.0
}

/// Trilinear value noise, three octaves, pushed towards black and white so
/// SIFT finds blobs.
fn texture(p: &Vector3<f64>) -> f64 {
    let mut v = 0.0;
    let mut amp = 0.0;
    for (freq, a) in [(5.0, 1.0), (11.0, 0.6), (23.0, 0.35)] {
        let q = p * freq;
        let (fx, fy, fz) = (q.x.floor(), q.y.floor(), q.z.floor());
        let (tx, ty, tz) = (q.x - fx, q.y - fy, q.z - fz);
        let s = |t: f64| t * t * (3.0 - 2.0 * t);
        let (sx, sy, sz) = (s(tx), s(ty), s(tz));
        let (i, j, k) = (fx as i64, fy as i64, fz as i64);
        let mut acc = 0.0;
        for (di, wi) in [(0, 1.0 - sx), (1, sx)] {
            for (dj, wj) in [(0, 1.0 - sy), (1, sy)] {
                for (dk, wk) in [(0, 1.0 - sz), (1, sz)] {
                    acc += wi * wj * wk * hash3(i + di, j + dj, k + dk);
                }
            }
        }
        v += a * acc;
        amp += a;
    }
    let v = v / amp;
    1.0 / (1.0 + (-(v - 0.5) * 14.0).exp())
}

impl Scene {
    fn standard() -> Scene {
        Scene {
            boxes: vec![
                // ground slab
                (Vector3::new(0.0, 0.0, -0.9), Vector3::new(2.5, 2.5, 0.1)),
                (Vector3::new(0.0, 0.0, 0.0), Vector3::new(0.7, 0.5, 0.8)),
                (
                    Vector3::new(0.9, -0.9, -0.45),
                    Vector3::new(0.35, 0.35, 0.35),
                ),
                (Vector3::new(-1.0, 0.8, -0.3), Vector3::new(0.3, 0.45, 0.5)),
            ],
        }
    }

    /// First hit of the ray `o + t d`, `t > 0`.
    fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let mut best: Option<f64> = None;
        for (c, h) in &self.boxes {
            let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
            let mut ok = true;
            for a in 0..3 {
                if d[a].abs() < 1e-12 {
                    if (o[a] - c[a]).abs() > h[a] {
                        ok = false;
                        break;
                    }
                    continue;
                }
                let ta = (c[a] - h[a] - o[a]) / d[a];
                let tb = (c[a] + h[a] - o[a]) / d[a];
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
            if ok && t0 <= t1 && t0 > 1e-6 && best.is_none_or(|b| t0 < b) {
                best = Some(t0);
            }
        }
        best
    }

    fn point_at(&self, cam: &Camera, px: &Point2<f64>) -> Option<Point3<f64>> {
        let o = cam.centre().coords;
        let d = cam.ray_direction(px).normalize();
        self.hit(&o, &d).map(|t| Point3::from(o + d * t))
    }

    /// Grey image, 2×2 supersampled; background a flat 128.
    fn render(&self, cam: &Camera) -> Vec<u8> {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut out = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for (ox, oy) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                    let p = Point2::new(x as f64 + ox, y as f64 + oy);
                    acc += match self.point_at(cam, &p) {
                        Some(q) => texture(&q.coords) * 255.0,
                        None => 128.0,
                    };
                }
                out[y * w + x] = (acc / 4.0).round().clamp(0.0, 255.0) as u8;
            }
        }
        out
    }

    /// Surface points seen by camera 1 on a pixel grid that project into camera 2.
    fn correspondences(&self, c1: &Camera, c2: &Camera) -> Vec<(Point2<f64>, Point2<f64>)> {
        let mut out = Vec::new();
        for y in (4..c1.height).step_by(9) {
            for x in (4..c1.width).step_by(9) {
                let x1 = Point2::new(x as f64, y as f64);
                if let Some(p) = self.point_at(c1, &x1) {
                    if let Some((x2, _)) = c2.project(&p) {
                        if c2.contains(&x2) {
                            out.push((x1, x2));
                        }
                    }
                }
            }
        }
        out
    }
}

/// A pair 25° apart with different intrinsics, sizes, elevations and rolls,
/// so that `F` is far from its transpose.
fn pair(scale: f64) -> (Camera, Camera) {
    let (w1, h1) = ((320.0 * scale) as u32, (240.0 * scale) as u32);
    let (w2, h2) = ((280.0 * scale) as u32, (300.0 * scale) as u32);
    let k1 = Camera::intrinsics(300.0 * scale, 305.0 * scale, 165.0 * scale, 118.0 * scale);
    let k2 = Camera::intrinsics(340.0 * scale, 330.0 * scale, 128.0 * scale, 160.0 * scale);
    let c1 = orbit_camera(
        0.3,
        0.45,
        4.2,
        0.12,
        Point3::new(0.0, 0.0, -0.2),
        k1,
        w1,
        h1,
    );
    let c2 = orbit_camera(
        0.3 + 25f64.to_radians(),
        0.62,
        4.0,
        -0.2,
        Point3::new(0.1, -0.05, -0.1),
        k2,
        w2,
        h2,
    );
    (c1, c2)
}

fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn errors(f: &Matrix3<f64>, corr: &[(Point2<f64>, Point2<f64>)]) -> (f64, f64) {
    let d: Vec<f64> = corr
        .iter()
        .map(|(a, b)| point_line_distance(f, a, b))
        .collect();
    (percentile(d.clone(), 0.5), percentile(d, 0.9))
}

fn gray<'a>(cam: &Camera, data: &'a [u8]) -> GrayImage<'a> {
    GrayImage {
        width: cam.width,
        height: cam.height,
        data,
    }
}

#[test]
fn estimated_f_matches_the_cameras_and_is_not_transposed() {
    let scene = Scene::standard();
    let (c1, c2) = pair(1.0);
    let (i1, i2) = (scene.render(&c1), scene.render(&c2));
    let est = estimate(gray(&c1, &i1), gray(&c2, &i2), &EstimatorConfig::default()).unwrap();
    assert!(
        est.reliable,
        "{} matches, {} inliers",
        est.matches, est.inliers
    );
    assert_eq!(est.inliers, est.correspondences.len());
    let f = est.f.expect("an F for a reliable pair");
    let corr = scene.correspondences(&c1, &c2);
    assert!(corr.len() > 200, "only {} correspondences", corr.len());
    let truth = fundamental(&c1, &c2).unwrap();
    let (t50, _) = errors(&truth, &corr);
    assert!(t50 < 1e-6, "the ground-truth F itself: median {t50}");
    let (m50, m90) = errors(&f, &corr);
    assert!(
        m50 < 1.0 && m90 < 3.0,
        "median {m50:.3} px, 90th {m90:.3} px"
    );
    let (w50, _) = errors(&f.transpose(), &corr);
    eprintln!(
        "{} matches, {} inliers; median {m50:.3} px, 90th {m90:.3} px; transposed median {w50:.1} px",
        est.matches, est.inliers
    );
    assert!(w50 > 10.0, "the transposed F fits too: median {w50:.3} px");
    // The swapped pair gives the transpose (up to scale and sign).
    let back = estimate(gray(&c2, &i2), gray(&c1, &i1), &EstimatorConfig::default()).unwrap();
    let swapped: Vec<_> = corr.iter().map(|(a, b)| (*b, *a)).collect();
    let (s50, _) = errors(&back.f.unwrap(), &swapped);
    assert!(s50 < 1.0, "swapped pair: median {s50:.3} px");
    // Inlier correspondences satisfy the estimated F.
    for (a, b) in est.correspondences.iter().take(50) {
        assert!(point_line_distance(&f, a, b) < 5.0);
    }
}

#[test]
fn internal_resizing_is_undone_in_f() {
    let scene = Scene::standard();
    let (c1, c2) = pair(2.0);
    let (i1, i2) = (scene.render(&c1), scene.render(&c2));
    let cfg = EstimatorConfig {
        max_side: 320,
        ..EstimatorConfig::default()
    };
    let feats = detect(gray(&c1, &i1), &cfg, "image 1").unwrap();
    // Keypoints are reported in original pixels, across the whole image.
    let max_x = feats.points.iter().map(|p| p.x).fold(0.0, f64::max);
    assert!(max_x > 320.0 && max_x < c1.width as f64, "max x {max_x}");
    let est = estimate(gray(&c1, &i1), gray(&c2, &i2), &cfg).unwrap();
    assert!(
        est.reliable,
        "{} matches, {} inliers",
        est.matches, est.inliers
    );
    let (m50, m90) = errors(&est.f.unwrap(), &scene.correspondences(&c1, &c2));
    eprintln!(
        "resized: {} matches, {} inliers; median {m50:.3} px, 90th {m90:.3} px",
        est.matches, est.inliers
    );
    // Pixels here are half the size of those SIFT saw.
    assert!(
        m50 < 2.0 && m90 < 6.0,
        "median {m50:.3} px, 90th {m90:.3} px"
    );
}

#[test]
fn featureless_images_are_unreliable_not_an_error() {
    let flat = vec![128u8; 160 * 120];
    let img = GrayImage {
        width: 160,
        height: 120,
        data: &flat,
    };
    let est = estimate(img, img, &EstimatorConfig::default()).unwrap();
    assert_eq!(est.f, None);
    assert!(!est.reliable);
    assert_eq!(est.matches, 0);
    // A one-pixel image is no error either.
    let one = GrayImage {
        width: 1,
        height: 1,
        data: &[7],
    };
    let est = estimate(one, img, &EstimatorConfig::default()).unwrap();
    assert!(!est.reliable && est.f.is_none());
}

#[test]
fn bad_inputs_are_errors_naming_the_image() {
    let data = vec![0u8; 10];
    let short = GrayImage {
        width: 4,
        height: 4,
        data: &data,
    };
    let ok = GrayImage {
        width: 2,
        height: 5,
        data: &data,
    };
    let e = estimate(ok, short, &EstimatorConfig::default()).unwrap_err();
    assert!(e.to_string().contains("image 2"), "{e}");
    let empty = GrayImage {
        width: 0,
        height: 3,
        data: &[],
    };
    let e = estimate(empty, ok, &EstimatorConfig::default()).unwrap_err();
    assert!(e.to_string().contains("image 1"), "{e}");
    let cfg = EstimatorConfig {
        ratio: 1.5,
        ..EstimatorConfig::default()
    };
    let e = estimate(ok, ok, &cfg).unwrap_err();
    assert!(e.to_string().contains("ratio"), "{e}");
}
