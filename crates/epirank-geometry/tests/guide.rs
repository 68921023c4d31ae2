//! Epipolar guides: containment of true correspondences (also after
//! crops, resizes and flips), sparsity, symmetry, degenerate cases.

mod common;

use common::*;
use epirank_geometry::*;
use nalgebra::{Matrix3, Point2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Asserts that every visible point's cell pair is marked in both guides.
fn assert_contains_correspondences(
    c1: &Camera,
    c2: &Camera,
    s: usize,
    seed: u64,
) -> EpipolarGuides {
    let f = fundamental(c1, c2).unwrap();
    let g = epipolar_guides(
        &f,
        (c1.width, c1.height),
        (c2.width, c2.height),
        s,
        GuideRule::Band,
    )
    .unwrap();
    let grid1 = FeatureGrid::new(s, c1.width, c1.height).unwrap();
    let grid2 = FeatureGrid::new(s, c2.width, c2.height).unwrap();
    let pairs = visible_pairs(c1, c2, &object_points(2000, seed));
    assert!(pairs.len() > 50, "only {} visible points", pairs.len());
    let n = s * s;
    for (x1, x2) in &pairs {
        let (i, j) = (grid1.cell_of(x1).unwrap(), grid2.cell_of(x2).unwrap());
        assert_eq!(g.g12[i * n + j], 1, "G12[{i}, {j}] missing for {x1} ↔ {x2}");
        assert_eq!(g.g21[j * n + i], 1, "G21[{j}, {i}] missing for {x2} ↔ {x1}");
    }
    g
}

#[test]
fn guides_contain_every_correspondence_and_are_sparse() {
    let (c1, c2) = asymmetric_pair();
    for s in [7, 14] {
        let g = assert_contains_correspondences(&c1, &c2, s, 10);
        assert_eq!(g.g12.len(), s.pow(4));
        let density = g.density();
        eprintln!("s = {s}: band-rule guide density {:.3}", density);
        assert!(
            density < 1.0 / 3.0,
            "s = {s}: density {density:.3} is not well under a third"
        );
        assert!(density > 0.0);
        // Almost every row has a line through the image at this baseline.
        let nonempty = (0..s * s).filter(|&i| g.row12(i).contains(&1)).count();
        assert!(nonempty > s * s / 2);
    }
}

#[test]
fn using_f_transposed_breaks_the_guide() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let s = 7;
    let wrong = epipolar_guides(
        &f.transpose(),
        (c1.width, c1.height),
        (c2.width, c2.height),
        s,
        GuideRule::Band,
    )
    .unwrap();
    let grid1 = FeatureGrid::new(s, c1.width, c1.height).unwrap();
    let grid2 = FeatureGrid::new(s, c2.width, c2.height).unwrap();
    let pairs = visible_pairs(&c1, &c2, &object_points(2000, 11));
    let missed = pairs
        .iter()
        .filter(|(x1, x2)| {
            let (i, j) = (grid1.cell_of(x1).unwrap(), grid2.cell_of(x2).unwrap());
            wrong.g12[i * 49 + j] == 0
        })
        .count();
    assert!(
        missed * 4 > pairs.len(),
        "Fᵀ only misses {missed}/{} correspondences",
        pairs.len()
    );
}

#[test]
fn band_rule_is_symmetric_and_contains_the_centre_line() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let (s1, s2) = ((c1.width, c1.height), (c2.width, c2.height));
    let band = epipolar_guides(&f, s1, s2, 7, GuideRule::Band).unwrap();
    let n = 49;
    for i in 0..n {
        for j in 0..n {
            assert_eq!(band.g12[i * n + j], band.g21[j * n + i]);
        }
    }
    let thin = epipolar_guides(&f, s1, s2, 7, GuideRule::CentreLine { margin: 0.0 }).unwrap();
    for (b, t) in band
        .g12
        .iter()
        .zip(&thin.g12)
        .chain(band.g21.iter().zip(&thin.g21))
    {
        assert!(b >= t, "a centre-line cell is outside the band");
    }
    let wide = epipolar_guides(&f, s1, s2, 7, GuideRule::CentreLine { margin: 0.5 }).unwrap();
    eprintln!(
        "densities: centre-line {:.3}, centre-line+0.5 {:.3}, band {:.3}",
        thin.density(),
        wide.density(),
        band.density()
    );
    assert!(thin.density() < wide.density());
    assert!(thin.density() > 0.0);
}

#[test]
fn centre_line_rule_hand_checked() {
    // Pure horizontal translation, K = I on a 7×7 image with s = 7: the line
    // of a cell centre (x, y) is the row y, so G12 is block-diagonal by rows.
    let f = Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
    let g = epipolar_guides(&f, (7, 7), (7, 7), 7, GuideRule::CentreLine { margin: 0.0 }).unwrap();
    for i in 0..49 {
        for j in 0..49 {
            let expect = u8::from(i / 7 == j / 7);
            assert_eq!(g.g12[i * 49 + j], expect, "G12[{i}, {j}]");
            assert_eq!(g.g21[i * 49 + j], expect, "G21[{i}, {j}]");
        }
    }
    // Under the band rule a cell's lines are the rows y ∈ [y₀−½, y₀+½]; they
    // reach the shared edges of the rows above and below, and no further.
    let b = epipolar_guides(&f, (7, 7), (7, 7), 7, GuideRule::Band).unwrap();
    let cell = 3 * 7 + 2; // row 3, column 2
    for j in 0..49 {
        let expect = u8::from((2..=4).contains(&(j / 7)));
        assert_eq!(b.g12[cell * 49 + j], expect, "band G12[{cell}, {j}]");
    }
}

#[test]
fn guides_follow_random_crops_resizes_and_flips() {
    let (c1, c2) = asymmetric_pair();
    let f = fundamental(&c1, &c2).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    for trial in 0..25 {
        let mut random_aug = |cam: &Camera| {
            let (w, h) = (cam.width, cam.height);
            let cw = rng.gen_range(w / 2..=w);
            let ch = rng.gen_range(h / 2..=h);
            let x0 = rng.gen_range(0..=w - cw);
            let y0 = rng.gen_range(0..=h - ch);
            let out = [224, 112, 160][rng.gen_range(0..3)];
            ImageTransform::resized_crop(w, h, x0, y0, cw, ch, out, out, rng.gen_bool(0.5)).unwrap()
        };
        let (t1, t2) = (random_aug(&c1), random_aug(&c2));
        let (a1, a2) = (
            t1.apply_to_camera(&c1).unwrap(),
            t2.apply_to_camera(&c2).unwrap(),
        );
        // F updated through the transforms equals F of the transformed cameras.
        let f_t = transform_fundamental(&f, &t1, &t2).unwrap();
        let f_direct = fundamental(&a1, &a2).unwrap();
        assert!((f_t - f_direct).norm() < 1e-9, "trial {trial}: F' mismatch");
        let pts = object_points(3000, 100 + trial);
        let pairs = visible_pairs(&a1, &a2, &pts);
        // A transformed camera projects where the transform sends the original projection.
        for p in pts.iter().take(20) {
            if let (Some((x, _)), Some((y, _))) = (c1.project(p), a1.project(p)) {
                assert!((t1.apply(&x) - y).norm() < 1e-9);
            }
        }
        let s = 7;
        let g = epipolar_guides(
            &f_t,
            (a1.width, a1.height),
            (a2.width, a2.height),
            s,
            GuideRule::Band,
        )
        .unwrap();
        let grid1 = FeatureGrid::new(s, a1.width, a1.height).unwrap();
        let grid2 = FeatureGrid::new(s, a2.width, a2.height).unwrap();
        for (x1, x2) in &pairs {
            let (i, j) = (grid1.cell_of(x1).unwrap(), grid2.cell_of(x2).unwrap());
            assert_eq!(g.g12[i * 49 + j], 1, "trial {trial}: G12[{i},{j}]");
            assert_eq!(g.g21[j * 49 + i], 1, "trial {trial}: G21[{j},{i}]");
        }
    }
}

#[test]
fn lines_that_miss_the_image_give_empty_rows() {
    // Every line is y = 10⁴ x.z: far below any image.
    let f = Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1e4);
    for rule in [GuideRule::Band, GuideRule::CentreLine { margin: 0.25 }] {
        let g = epipolar_guides(&f, (224, 224), (224, 224), 7, rule).unwrap();
        assert!(g.g12.iter().all(|&v| v == 0), "{rule:?}");
    }
}

#[test]
fn epipole_inside_the_image_does_not_panic() {
    // Camera 2 straight behind camera 1 on its optical axis: both epipoles
    // are near the image centres.
    let (c1, _) = asymmetric_pair();
    let c = c1.centre() - 1.5 * (c1.r.transpose() * nalgebra::Vector3::z());
    let k2 = Camera::intrinsics(250.0, 250.0, 111.0, 90.0);
    let c2 = Camera::new(k2, c1.r, -(c1.r * c.coords), 224, 180).unwrap();
    let f = fundamental(&c1, &c2).unwrap();
    let (e1, _) = epipoles(&f).unwrap();
    let e1 = Point2::new(e1.x / e1.z, e1.y / e1.z);
    assert!(c1.contains(&e1));
    let grid1 = FeatureGrid::new(7, c1.width, c1.height).unwrap();
    let cell = grid1.cell_of(&e1).unwrap();
    let band = epipolar_guides(&f, (c1.width, c1.height), (224, 180), 7, GuideRule::Band).unwrap();
    assert!(
        band.row12(cell).iter().all(|&v| v == 1),
        "the epipole's band covers the image"
    );
    // Centre-line rule exactly at the epipole: an empty row, no panic.
    let tiny = Matrix3::new(0.0, -1.0, 3.0, 1.0, 0.0, -3.0, -3.0, 3.0, 0.0); // [e]ₓ, e = (3, 3, 1)
    let g = epipolar_guides(
        &tiny,
        (7, 7),
        (7, 7),
        7,
        GuideRule::CentreLine { margin: 0.0 },
    )
    .unwrap();
    assert!(
        g.row12(24).iter().all(|&v| v == 0),
        "cell 24's centre (3, 3) is the epipole"
    );
    assert!(g.row12(0).contains(&1));
}

#[test]
fn bad_arguments_are_errors() {
    let f = Matrix3::identity();
    assert!(epipolar_guides(&f, (224, 224), (224, 224), 0, GuideRule::Band).is_err());
    assert!(epipolar_guides(&f, (224, 224), (224, 224), 65, GuideRule::Band).is_err());
    assert!(epipolar_guides(&f, (0, 224), (224, 224), 7, GuideRule::Band).is_err());
    assert!(epipolar_guides(
        &Matrix3::zeros(),
        (224, 224),
        (224, 224),
        7,
        GuideRule::Band
    )
    .is_err());
    assert!(epipolar_guides(
        &Matrix3::from_element(f64::INFINITY),
        (9, 9),
        (9, 9),
        7,
        GuideRule::Band
    )
    .is_err());
    assert!(epipolar_guides(
        &f,
        (9, 9),
        (9, 9),
        7,
        GuideRule::CentreLine { margin: -1.0 }
    )
    .is_err());
}

#[test]
fn cell_indexing_follows_the_design_convention() {
    let g = FeatureGrid::new(7, 224, 112).unwrap();
    // Token i ↔ (row = i / s, col = i % s); centre ((col+½)W/s − ½, (row+½)H/s − ½).
    let c = g.centre(7 * 2 + 5);
    assert_eq!((c.x, c.y), (5.5 * 32.0 - 0.5, 2.5 * 16.0 - 0.5));
    assert_eq!(g.cell_of(&c), Some(19));
    assert_eq!(g.cell_of(&Point2::new(-0.5, -0.5)), Some(0));
    assert_eq!(g.cell_of(&Point2::new(223.49, 111.49)), Some(48));
    assert_eq!(g.cell_of(&Point2::new(223.6, 5.0)), None);
    assert_eq!(g.cell_of(&Point2::new(f64::NAN, 5.0)), None);
}

#[test]
fn density_over_random_network_input_pairs() {
    // Guides as training sees them: random wide-baseline pairs resized to
    // 224², s = 7. Reports the distribution; bounds what the loss sees.
    let mut band = Vec::new();
    let mut centre = Vec::new();
    for seed in 0..60 {
        let (c1, c2) = random_pair(seed);
        let t1 = ImageTransform::resize(c1.width, c1.height, 224, 224).unwrap();
        let t2 = ImageTransform::resize(c2.width, c2.height, 224, 224).unwrap();
        let f = transform_fundamental(&fundamental(&c1, &c2).unwrap(), &t1, &t2).unwrap();
        let sz = (224, 224);
        band.push(
            epipolar_guides(&f, sz, sz, 7, GuideRule::Band)
                .unwrap()
                .density(),
        );
        centre.push(
            epipolar_guides(&f, sz, sz, 7, GuideRule::CentreLine { margin: 0.0 })
                .unwrap()
                .density(),
        );
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    let (mb, mc) = (median(&mut band), median(&mut centre));
    eprintln!("s = 7 at 224²: median density band {mb:.3}, centre-line {mc:.3}");
    assert!(mb < 1.0 / 3.0, "band median density {mb:.3}");
    assert!(mc < 0.2, "centre-line median density {mc:.3}");
    assert!(mc > 0.05 && mb > mc);
}
