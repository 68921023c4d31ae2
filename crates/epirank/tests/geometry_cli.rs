//! End-to-end tests of `epirank geometry` on the shipped example pair and
//! on malformed inputs.

mod common;

use std::path::PathBuf;
use std::process::Output;

use common::{fails, run};

fn example_pair() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../examples/pair.json")
}

fn stdout_json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

#[test]
fn fundamental_of_the_example_pair() {
    let pair = example_pair();
    let v = stdout_json(&run(&[
        "geometry",
        "fundamental",
        "--cameras",
        pair.to_str().unwrap(),
    ]));
    let rows = v["f"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    let f = nalgebra::Matrix3::from_fn(|i, j| rows[i][j].as_f64().unwrap());
    // Same as the library, and the example cameras' points satisfy it.
    let text = std::fs::read_to_string(&pair).unwrap();
    let (c1, c2) =
        epirank_geometry::camera_pair_from_json(&serde_json::from_str(&text).unwrap()).unwrap();
    assert!((f - epirank_geometry::fundamental(&c1, &c2).unwrap()).norm() < 1e-12);
    let x = nalgebra::Point3::new(0.2, -0.1, 0.3);
    let (x1, _) = c1.project(&x).unwrap();
    let (x2, _) = c2.project(&x).unwrap();
    assert!(epirank_geometry::point_line_distance(&f, &x1, &x2) < 1e-6);
}

#[test]
fn guide_json_and_png() {
    let pair = example_pair();
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("sub/guide.png");
    let v = stdout_json(&run(&[
        "geometry",
        "guide",
        "--cameras",
        pair.to_str().unwrap(),
        "--grid",
        "7",
        "--json",
        "--out",
        png.to_str().unwrap(),
    ]));
    assert_eq!(v["grid"], 7);
    for key in ["g12", "g21"] {
        let g = v[key].as_array().unwrap();
        assert_eq!(g.len(), 49);
        assert!(g.iter().all(|r| r.as_array().unwrap().len() == 49));
        let ones: u64 = g
            .iter()
            .flat_map(|r| r.as_array().unwrap())
            .map(|x| x.as_u64().unwrap())
            .sum();
        assert!(ones > 0 && ones < 49 * 49 / 2, "{key}: {ones} ones");
    }
    let img = image::open(&png).unwrap();
    assert_eq!(img.height(), 49 * 6 + 8 * 2);
    assert_eq!(img.width(), 2 * img.height() + 16);
    // No temporary files left beside the PNG.
    let names: Vec<_> = std::fs::read_dir(png.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    // Text mode prints the Fig. 7 picture.
    let out = run(&["geometry", "guide", "--cameras", pair.to_str().unwrap()]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.starts_with("G12 (image 1 → image 2): 49×49"), "{text}");
    assert!(text.contains('#') && text.contains('.'));
    // s = 14 works too.
    let v = stdout_json(&run(&[
        "geometry",
        "guide",
        "--cameras",
        pair.to_str().unwrap(),
        "--grid",
        "14",
        "--json",
    ]));
    assert_eq!(v["g12"].as_array().unwrap().len(), 196);
}

fn fails_with(args: &[&str], needle: &str) {
    let err = fails(args);
    assert!(
        err.contains(needle),
        "{args:?}: expected {needle:?} in {err:?}"
    );
}

#[test]
fn bad_inputs_fail_with_a_message_naming_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    let text = std::fs::read_to_string(example_pair()).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();

    let p = write("trunc.json", &text[..text.len() / 2]);
    fails_with(
        &["geometry", "fundamental", "--cameras", &p],
        "malformed JSON",
    );

    v["cameras"][1]["k"] = serde_json::json!([[1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
    let p = write("shape.json", &v.to_string());
    fails_with(
        &["geometry", "fundamental", "--cameras", &p],
        "cameras[1].k[0]: expected 3 numbers, found 2",
    );

    v["cameras"][1]["k"] = serde_json::json!([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]);
    let p = write("singular.json", &v.to_string());
    fails_with(
        &["geometry", "guide", "--cameras", &p],
        "cameras[1].k: intrinsic matrix is singular",
    );

    fails_with(
        &[
            "geometry",
            "fundamental",
            "--cameras",
            "/nonexistent/pair.json",
        ],
        "reading /nonexistent/pair.json",
    );
    let pair = example_pair();
    fails_with(
        &[
            "geometry",
            "guide",
            "--cameras",
            pair.to_str().unwrap(),
            "--grid",
            "0",
        ],
        "grid size must be in 1..=64",
    );
}
