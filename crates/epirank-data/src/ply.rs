//! Minimal PLY point clouds: writes binary little-endian `x y z` floats with
//! `red green blue` bytes (the layout of CO3Dv2's `pointcloud.ply`), reads
//! the vertex positions of ASCII and binary little-endian files whose first
//! element is `vertex`.

use std::path::Path;

use crate::error::{DataError, Result};

/// Encodes points (world coordinates) and their colours as a binary
/// little-endian PLY file.
pub fn encode_ply(points: &[[f32; 3]], colours: &[[u8; 3]]) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    let mut out = Vec::with_capacity(header.len() + points.len() * 15);
    out.extend_from_slice(header.as_bytes());
    for (i, p) in points.iter().enumerate() {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
        out.extend_from_slice(&colours.get(i).copied().unwrap_or([255, 255, 255]));
    }
    out
}

/// Size in bytes of a PLY scalar type, `None` for unknown names.
fn scalar_size(ty: &str) -> Option<usize> {
    Some(match ty {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

fn read_scalar_le(ty: &str, b: &[u8]) -> f64 {
    match ty {
        "char" | "int8" => b[0] as i8 as f64,
        "uchar" | "uint8" => b[0] as f64,
        "short" | "int16" => i16::from_le_bytes([b[0], b[1]]) as f64,
        "ushort" | "uint16" => u16::from_le_bytes([b[0], b[1]]) as f64,
        "int" | "int32" => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        "uint" | "uint32" => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        "float" | "float32" => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        _ => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
    }
}

/// Reads the `x, y, z` vertex positions of a PLY file.
pub fn read_ply_points(path: &Path) -> Result<Vec<[f64; 3]>> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_ply_points(&bytes).map_err(|reason| DataError::format(path, reason))
}

/// Decodes the `x, y, z` vertex positions of PLY bytes; the error says what
/// is unsupported or malformed.
pub fn decode_ply_points(bytes: &[u8]) -> std::result::Result<Vec<[f64; 3]>, String> {
    const END: &[u8] = b"end_header";
    let end = bytes
        .windows(END.len())
        .position(|w| w == END)
        .ok_or("no end_header line: not a PLY file")?;
    let mut body = end + END.len();
    while body < bytes.len() && (bytes[body] == b'\r' || bytes[body] == b' ') {
        body += 1;
    }
    if body < bytes.len() && bytes[body] == b'\n' {
        body += 1;
    }
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| "header is not text")?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err("file does not start with 'ply'".into());
    }
    let mut format = None;
    let mut n_vertices = None;
    let mut props: Vec<(String, String)> = Vec::new();
    let mut in_vertex = false;
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", f, _] => format = Some(f.to_string()),
            ["element", name, n] => {
                if n_vertices.is_none() && *name != "vertex" {
                    return Err(format!("first element is '{name}', expected 'vertex'"));
                }
                in_vertex = *name == "vertex";
                if in_vertex {
                    n_vertices = Some(
                        n.parse::<usize>()
                            .map_err(|_| format!("bad vertex count '{n}'"))?,
                    );
                }
            }
            ["property", "list", ..] if in_vertex => {
                return Err("list properties on vertices are not supported".into())
            }
            ["property", ty, name] if in_vertex => {
                if scalar_size(ty).is_none() {
                    return Err(format!("unknown property type '{ty}'"));
                }
                props.push((ty.to_string(), name.to_string()));
            }
            _ => {}
        }
    }
    let n = n_vertices.ok_or("no 'element vertex' in header")?;
    let index = |name: &str| {
        props
            .iter()
            .position(|(_, p)| p == name)
            .ok_or(format!("vertex has no '{name}' property"))
    };
    let (ix, iy, iz) = (index("x")?, index("y")?, index("z")?);
    // The header's count sizes nothing: every vertex needs at least one
    // byte of body (ASCII: two), so capacity is bounded by the file.
    let body_len = bytes.len().saturating_sub(body);
    let mut points = Vec::with_capacity(n.min(body_len / 2));
    match format.as_deref() {
        Some("binary_little_endian") => {
            let offsets: Vec<usize> = props
                .iter()
                .scan(0, |acc, (ty, _)| {
                    let o = *acc;
                    *acc += scalar_size(ty).unwrap_or(0);
                    Some(o)
                })
                .collect();
            let stride: usize = props
                .iter()
                .map(|(ty, _)| scalar_size(ty).unwrap_or(0))
                .sum();
            let data = &bytes[body..];
            let need = n.checked_mul(stride);
            if need.is_none_or(|need| data.len() < need) {
                return Err(format!(
                    "truncated: {n} vertices of {stride} bytes need {}, found {} bytes",
                    need.map_or("more than memory holds".into(), |b| b.to_string()),
                    data.len()
                ));
            }
            for v in 0..n {
                let rec = &data[v * stride..];
                let get = |i: usize| read_scalar_le(&props[i].0, &rec[offsets[i]..]);
                points.push([get(ix), get(iy), get(iz)]);
            }
        }
        Some("ascii") => {
            let text = std::str::from_utf8(&bytes[body..]).map_err(|_| "ASCII body is not text")?;
            let mut rows = text.lines().filter(|l| !l.trim().is_empty());
            for v in 0..n {
                let row = rows
                    .next()
                    .ok_or(format!("truncated: vertex {v} of {n} missing"))?;
                let vals: Vec<f64> = row
                    .split_whitespace()
                    .map(|w| w.parse::<f64>())
                    .collect::<std::result::Result<_, _>>()
                    .map_err(|_| format!("vertex {v}: non-numeric value"))?;
                if vals.len() < props.len() {
                    return Err(format!(
                        "vertex {v}: {} values, expected {}",
                        vals.len(),
                        props.len()
                    ));
                }
                points.push([vals[ix], vals[iy], vals[iz]]);
            }
        }
        other => {
            return Err(format!(
                "unsupported PLY format {other:?} (binary_little_endian and ascii are)"
            ))
        }
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binary_round_trip() {
        let pts = [[1.0f32, -2.0, 3.5], [0.25, 0.5, -0.75]];
        let bytes = encode_ply(&pts, &[[1, 2, 3], [4, 5, 6]]);
        let back = decode_ply_points(&bytes).unwrap();
        assert_eq!(back, vec![[1.0, -2.0, 3.5], [0.25, 0.5, -0.75]]);
    }

    #[test]
    fn ascii_is_read() {
        let text = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n";
        assert_eq!(
            decode_ply_points(text).unwrap(),
            vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
        );
    }

    #[test]
    fn truncated_is_an_error() {
        let bytes = encode_ply(&[[1.0, 2.0, 3.0]], &[]);
        assert!(decode_ply_points(&bytes[..bytes.len() - 4]).is_err());
    }
}
