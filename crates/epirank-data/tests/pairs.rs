//! Training-time geometry end to end on synth output read as CO3Dv2: two
//! views of an instance, each randomly augmented; the augmented cameras
//! project the instance's point cloud onto the augmented masks, and the
//! guides built from them contain every re-projected point's cell pair.

use epirank_data::co3d::read_frame_annotations;
use epirank_data::pairs::augmented_pair_guides;
use epirank_data::pipeline::{decode_mask, train_plan};
use epirank_data::ply::read_ply_points;
use epirank_data::synth::{generate, NoProgress, SynthParams};
use epirank_geometry::{FeatureGrid, GuideRule};
use nalgebra::Point3;
use rand::SeedableRng;

#[test]
fn augmented_guides_contain_reprojected_points() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("synth");
    let params = SynthParams {
        categories: 2,
        instances_per_category: 1,
        frames: 10,
        width: 160,
        height: 120,
        ..SynthParams::default()
    };
    generate(&params, &root, &NoProgress).unwrap();
    let category = params.category_names()[1];
    let frames = read_frame_annotations(&root, category).unwrap();
    let seq = &frames[0].sequence_name;
    let points = read_ply_points(&root.join(category).join(seq).join("pointcloud.ply")).unwrap();
    let pts: Vec<Point3<f64>> = points
        .iter()
        .map(|p| Point3::new(p[0], p[1], p[2]))
        .collect();
    let (f1, f2) = (&frames[0], &frames[2]); // 72° apart on a 10-frame orbit
    let cam = |f: &epirank_data::co3d::FrameAnnotation| {
        f.viewpoint
            .to_camera(f.image.size[0], f.image.size[1])
            .unwrap()
    };
    let (c1, c2) = (cam(f1), cam(f2));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let s = 7;
    let mut pairs_checked = 0;
    let mut mask_trials = 0;
    for trial in 0..12 {
        let p1 = train_plan(&mut rng, c1.width, c1.height, 112);
        let p2 = train_plan(&mut rng, c2.width, c2.height, 112);
        let g = augmented_pair_guides(&c1, &c2, &p1, &p2, s, GuideRule::Band)
            .unwrap()
            .expect("distinct centres");
        let a1 = p1.transform().unwrap().apply_to_camera(&c1).unwrap();
        let a2 = p2.transform().unwrap().apply_to_camera(&c2).unwrap();
        // The augmented masks hold the re-projected points (pixels and cameras agree).
        let m1 = p1
            .apply(&decode_mask(&root.join(&f1.mask.as_ref().unwrap().path)).unwrap())
            .unwrap();
        let grid = FeatureGrid::new(s, 112, 112).unwrap();
        let (mut inside, mut total) = (0, 0);
        for p in &pts {
            let (Some((x1, _)), Some((x2, _))) = (a1.project(p), a2.project(p)) else {
                continue;
            };
            if a1.contains(&x1) {
                total += 1;
                let (u, v) = (
                    x1.x.round().clamp(0.0, 111.0) as u32,
                    x1.y.round().clamp(0.0, 111.0) as u32,
                );
                let near = (u.saturating_sub(1)..=(u + 1).min(111)).any(|uu| {
                    (v.saturating_sub(1)..=(v + 1).min(111))
                        .any(|vv| m1.get_pixel(uu, vv).0[0] >= 128)
                });
                inside += usize::from(near);
            }
            if a1.contains(&x1) && a2.contains(&x2) {
                let (i, j) = (grid.cell_of(&x1).unwrap(), grid.cell_of(&x2).unwrap());
                assert_eq!(g.g12[i * 49 + j], 1, "trial {trial}: G12[{i},{j}] missing");
                assert_eq!(g.g21[j * 49 + i], 1, "trial {trial}: G21[{j},{i}] missing");
                pairs_checked += 1;
            }
        }
        if total > 50 {
            mask_trials += 1;
            assert!(
                inside as f64 >= 0.98 * total as f64,
                "trial {trial}: only {inside}/{total} points on the augmented mask"
            );
        }
    }
    assert!(
        pairs_checked > 500,
        "only {pairs_checked} correspondences checked"
    );
    assert!(
        mask_trials >= 6,
        "the mask check ran in only {mask_trials} trials"
    );
}
