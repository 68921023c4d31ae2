//! The camera JSON schema: round trip and errors that name the field.

mod common;

use common::*;
use epirank_geometry::*;
use serde_json::{json, Value};

fn pair_json() -> Value {
    let (c1, c2) = asymmetric_pair();
    json!({"cameras": [c1.to_json(), c2.to_json()]})
}

fn err_of(v: &Value) -> String {
    camera_pair_from_json(v).unwrap_err().to_string()
}

#[test]
fn round_trip() {
    let (c1, c2) = asymmetric_pair();
    let (a, b) = camera_pair_from_json(&pair_json()).unwrap();
    assert_eq!((a, b), (c1, c2));
}

#[test]
fn errors_name_the_field() {
    let mut v = pair_json();
    v["cameras"][1]["k"][2] = json!([0.0, 1.0]);
    assert_eq!(err_of(&v), "cameras[1].k[2]: expected 3 numbers, found 2");

    let mut v = pair_json();
    v["cameras"][0].as_object_mut().unwrap().remove("t");
    assert_eq!(err_of(&v), "cameras[0].t: missing field");

    let mut v = pair_json();
    v["cameras"][0]["k"] = json!([[0.0, 0.0, 10.0], [0.0, 300.0, 10.0], [0.0, 0.0, 1.0]]);
    let e = err_of(&v);
    assert!(
        e.starts_with("cameras[0].k: intrinsic matrix is singular"),
        "{e}"
    );

    let mut v = pair_json();
    v["cameras"][1]["r"] = json!([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]);
    let e = err_of(&v);
    assert!(
        e.starts_with("cameras[1].r: not a rotation matrix (determinant"),
        "{e}"
    );

    let mut v = pair_json();
    v["cameras"][1]["width"] = json!(0);
    assert!(err_of(&v).starts_with("cameras[1].width:"));

    let mut v = pair_json();
    v["cameras"][0]["t"][1] = json!("1.0");
    assert!(err_of(&v).starts_with("cameras[0].t[1]: expected a number"));

    assert!(err_of(&json!({"cameras": [1]})).starts_with("cameras: expected exactly 2"));
    assert!(err_of(&json!({"camera": []})).contains("cameras: missing field"));
    assert!(err_of(&json!([])).contains("expected a JSON object"));
}
