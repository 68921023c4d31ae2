//! The camera JSON schema shared by manifests and `pair.json` files:
//! `{"k": [[…],[…],[…]], "r": [[…],[…],[…]], "t": [x, y, z], "width": W, "height": H}`
//! (row-major nested arrays, OpenCV convention). Parsing reports the exact
//! field that is wrong, e.g. `cameras[1].k[2]: expected 3 numbers, found 2`.

use nalgebra::{Matrix3, Vector3};
use serde_json::{json, Value};

use crate::camera::{check_intrinsics, check_rotation, Camera};
use crate::error::{GeometryError, Result};

fn json_err(field: &str, reason: impl Into<String>) -> GeometryError {
    GeometryError::Json {
        field: field.to_string(),
        reason: reason.into(),
    }
}

fn get<'a>(obj: &'a Value, key: &str, path: &str) -> Result<&'a Value> {
    let map = obj
        .as_object()
        .ok_or_else(|| json_err(path, "expected a JSON object"))?;
    map.get(key)
        .ok_or_else(|| json_err(&format!("{path}.{key}"), "missing field"))
}

fn number(v: &Value, path: &str) -> Result<f64> {
    let x = v
        .as_f64()
        .ok_or_else(|| json_err(path, format!("expected a number, found {v}")))?;
    if x.is_finite() {
        Ok(x)
    } else {
        Err(GeometryError::NonFinite {
            field: path.to_string(),
        })
    }
}

fn vec3(v: &Value, path: &str) -> Result<Vector3<f64>> {
    let arr = v
        .as_array()
        .ok_or_else(|| json_err(path, "expected an array of 3 numbers"))?;
    if arr.len() != 3 {
        return Err(json_err(
            path,
            format!("expected 3 numbers, found {}", arr.len()),
        ));
    }
    Ok(Vector3::new(
        number(&arr[0], &format!("{path}[0]"))?,
        number(&arr[1], &format!("{path}[1]"))?,
        number(&arr[2], &format!("{path}[2]"))?,
    ))
}

/// Parses a 3×3 matrix written as three rows of three numbers.
pub fn matrix3_from_json(v: &Value, path: &str) -> Result<Matrix3<f64>> {
    let rows = v
        .as_array()
        .ok_or_else(|| json_err(path, "expected a 3×3 matrix (array of 3 rows)"))?;
    if rows.len() != 3 {
        return Err(json_err(
            path,
            format!("expected a 3×3 matrix, found {} rows", rows.len()),
        ));
    }
    let mut m = Matrix3::zeros();
    for (i, row) in rows.iter().enumerate() {
        let r = vec3(row, &format!("{path}[{i}]"))?;
        m.set_row(i, &r.transpose());
    }
    Ok(m)
}

/// Writes a 3×3 matrix as three rows of three numbers.
pub fn matrix3_to_json(m: &Matrix3<f64>) -> Value {
    json!([
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ])
}

fn dimension(v: &Value, path: &str) -> Result<u32> {
    let n = v
        .as_u64()
        .ok_or_else(|| json_err(path, format!("expected a positive integer, found {v}")))?;
    if n == 0 || n > u32::MAX as u64 {
        return Err(json_err(path, format!("must be in 1..=2^32-1, found {n}")));
    }
    Ok(n as u32)
}

impl Camera {
    /// Parses a camera from the manifest schema; `path` prefixes field names
    /// in errors (e.g. `"cameras[0]"`).
    pub fn from_json(v: &Value, path: &str) -> Result<Self> {
        let kp = format!("{path}.k");
        let rp = format!("{path}.r");
        let k = matrix3_from_json(get(v, "k", path)?, &kp)?;
        let r = matrix3_from_json(get(v, "r", path)?, &rp)?;
        let t = vec3(get(v, "t", path)?, &format!("{path}.t"))?;
        let width = dimension(get(v, "width", path)?, &format!("{path}.width"))?;
        let height = dimension(get(v, "height", path)?, &format!("{path}.height"))?;
        check_intrinsics(&k, &kp)?;
        check_rotation(&r, &rp)?;
        Camera::new(k, r, t, width, height)
    }

    /// Writes the camera in the manifest schema.
    pub fn to_json(&self) -> Value {
        json!({
            "k": matrix3_to_json(&self.k),
            "r": matrix3_to_json(&self.r),
            "t": [self.t.x, self.t.y, self.t.z],
            "width": self.width,
            "height": self.height,
        })
    }
}

/// Parses a `pair.json` document, `{"cameras": [cam1, cam2]}`.
pub fn camera_pair_from_json(v: &Value) -> Result<(Camera, Camera)> {
    let cams = get(v, "cameras", "$")?
        .as_array()
        .ok_or_else(|| json_err("cameras", "expected an array of two cameras"))?;
    if cams.len() != 2 {
        return Err(json_err(
            "cameras",
            format!("expected exactly 2 cameras, found {}", cams.len()),
        ));
    }
    Ok((
        Camera::from_json(&cams[0], "cameras[0]")?,
        Camera::from_json(&cams[1], "cameras[1]")?,
    ))
}
