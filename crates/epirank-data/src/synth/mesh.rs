//! Triangle meshes and the primitives the shape families are built from.
//!
//! Units are scene units (an object is about 1 unit tall); object
//! coordinates have +z up with the object standing on `z = 0`. Every vertex
//! carries a surface coordinate `uv` in scene units (arc lengths), so
//! textures evaluated in `uv` are metric and stay attached to the surface.

use nalgebra::{Matrix3, Vector3};
use rand::Rng;

/// 3-vector of `f32`, scene units.
pub type V3 = Vector3<f32>;

/// A mesh vertex: position, unit normal, surface coordinate (scene units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vertex {
    /// Position.
    pub p: V3,
    /// Unit normal (pointing outwards for closed surfaces).
    pub n: V3,
    /// Surface coordinate `(u, v)` in scene units.
    pub uv: [f32; 2],
}

/// An axis-aligned rectangle in `uv` where decals may be placed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UvRect {
    /// Lower corner `(u, v)`.
    pub min: [f32; 2],
    /// Upper corner `(u, v)`.
    pub max: [f32; 2],
}

impl UvRect {
    /// Area in squared scene units.
    pub fn area(&self) -> f32 {
        (self.max[0] - self.min[0]).max(0.0) * (self.max[1] - self.min[1]).max(0.0)
    }
}

/// An indexed triangle mesh with the `uv` regions suited to decals and the
/// period of `u` for surfaces that wrap around (revolutions, tubes).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertices.
    pub vertices: Vec<Vertex>,
    /// Triangles as vertex indices.
    pub triangles: Vec<[u32; 3]>,
    /// Regions of `uv` on the visible outside of the surface.
    pub decal_regions: Vec<UvRect>,
    /// Period of `u` (the circumference) for wrapped surfaces.
    pub u_wrap: Option<f32>,
}

/// Number of segments around a surface of revolution.
pub const REVOLVE_SEGMENTS: usize = 40;
/// Number of segments around a tube.
pub const TUBE_SEGMENTS: usize = 14;

impl Mesh {
    /// Applies `p ↦ A p + b` (normals by the inverse transpose of `A`,
    /// renormalised). `A` must be invertible; `uv` is unchanged.
    pub fn transformed(mut self, a: Matrix3<f32>, b: V3) -> Mesh {
        let n_map = a
            .try_inverse()
            .unwrap_or_else(Matrix3::identity)
            .transpose();
        for v in &mut self.vertices {
            v.p = a * v.p + b;
            v.n = (n_map * v.n).try_normalize(1e-12).unwrap_or(v.n);
        }
        self
    }

    /// Translates by `b`.
    pub fn translated(self, b: V3) -> Mesh {
        self.transformed(Matrix3::identity(), b)
    }

    /// Total surface area.
    pub fn area(&self) -> f32 {
        self.triangles.iter().map(|t| self.triangle_area(t)).sum()
    }

    fn triangle_area(&self, t: &[u32; 3]) -> f32 {
        let [a, b, c] = t.map(|i| self.vertices[i as usize].p);
        (b - a).cross(&(c - a)).norm() * 0.5
    }

    /// Samples `n` points uniformly by area: `(triangle index, barycentric
    /// weights of its three vertices)`.
    pub fn sample_surface(&self, n: usize, rng: &mut impl Rng) -> Vec<(usize, [f32; 3])> {
        let mut cumulative = Vec::with_capacity(self.triangles.len());
        let mut total = 0.0f64;
        for t in &self.triangles {
            total += self.triangle_area(t) as f64;
            cumulative.push(total);
        }
        if total <= 0.0 {
            return Vec::new();
        }
        (0..n)
            .map(|_| {
                let x = rng.gen::<f64>() * total;
                let tri = cumulative
                    .partition_point(|&c| c < x)
                    .min(self.triangles.len() - 1);
                let (mut r1, mut r2) = (rng.gen::<f32>(), rng.gen::<f32>());
                if r1 + r2 > 1.0 {
                    r1 = 1.0 - r1;
                    r2 = 1.0 - r2;
                }
                (tri, [1.0 - r1 - r2, r1, r2])
            })
            .collect()
    }
}

fn point_is_repeated(profile: &[[f32; 2]], i: usize, j: usize) -> bool {
    j < profile.len()
        && (profile[i][0] - profile[j][0]).abs() < 1e-7
        && (profile[i][1] - profile[j][1]).abs() < 1e-7
}

/// Surface of revolution about the z axis of a profile of `(radius, z)`
/// points. A point given twice in a row makes a crease (one-sided normals on
/// each side). `u = angle · r_max`, `v` = arc length along the profile.
/// `decal_v`, if given, is the `v` range suited to decals.
pub fn revolve(profile: &[[f32; 2]], segments: usize, decal_v: Option<(f32, f32)>) -> Mesh {
    let r_max = profile.iter().map(|p| p[0]).fold(1e-3f32, f32::max);
    let circumference = std::f32::consts::TAU * r_max;
    let mut arc = vec![0.0f32; profile.len()];
    for i in 1..profile.len() {
        let d = ((profile[i][0] - profile[i - 1][0]).powi(2)
            + (profile[i][1] - profile[i - 1][1]).powi(2))
        .sqrt();
        arc[i] = arc[i - 1] + d;
    }
    let mut mesh = Mesh {
        u_wrap: Some(circumference),
        ..Mesh::default()
    };
    let ring = segments + 1;
    for (i, p) in profile.iter().enumerate() {
        // Tangent of the profile: one-sided at creases and ends.
        let prev = if i == 0 || point_is_repeated(profile, i, i - 1) {
            i
        } else {
            i - 1
        };
        let next = if i + 1 >= profile.len() || point_is_repeated(profile, i, i + 1) {
            i
        } else {
            i + 1
        };
        let (dr, dz) = if next != prev {
            (
                profile[next][0] - profile[prev][0],
                profile[next][1] - profile[prev][1],
            )
        } else {
            (1.0, 0.0)
        };
        let len = (dr * dr + dz * dz).sqrt().max(1e-9);
        let (nr, nz) = (dz / len, -dr / len);
        for s in 0..ring {
            let a = std::f32::consts::TAU * s as f32 / segments as f32;
            let (sa, ca) = a.sin_cos();
            mesh.vertices.push(Vertex {
                p: V3::new(p[0] * ca, p[0] * sa, p[1]),
                n: V3::new(nr * ca, nr * sa, nz),
                uv: [circumference * s as f32 / segments as f32, arc[i]],
            });
        }
    }
    for i in 0..profile.len().saturating_sub(1) {
        if point_is_repeated(profile, i, i + 1) {
            continue;
        }
        for s in 0..segments {
            let a = (i * ring + s) as u32;
            let b = a + 1;
            let c = a + ring as u32;
            let d = c + 1;
            mesh.triangles.push([a, c, b]);
            mesh.triangles.push([b, c, d]);
        }
    }
    if let Some((v0, v1)) = decal_v {
        mesh.decal_regions.push(UvRect {
            min: [0.0, v0],
            max: [circumference, v1],
        });
    }
    mesh
}

/// Axis-aligned box of full extents `size` centred at `centre`, flat-shaded.
/// Each face gets its own `uv` patch (faces are laid side by side in `u`,
/// [`BOX_FACE_STRIDE`] apart) and is a decal region, in the order
/// `+x, −x, +y, −y, +z, −z`.
pub fn cuboid(size: V3, centre: V3) -> Mesh {
    let h = size * 0.5;
    let mut mesh = Mesh::default();
    // (normal axis, sign, u axis, v axis)
    let faces: [(usize, f32, usize, usize); 6] = [
        (0, 1.0, 1, 2),
        (0, -1.0, 1, 2),
        (1, 1.0, 0, 2),
        (1, -1.0, 0, 2),
        (2, 1.0, 0, 1),
        (2, -1.0, 0, 1),
    ];
    for (f, &(axis, sign, ua, va)) in faces.iter().enumerate() {
        let base = mesh.vertices.len() as u32;
        let mut n = V3::zeros();
        n[axis] = sign;
        let u0 = f as f32 * BOX_FACE_STRIDE;
        for (cu, cv) in [(-1.0f32, -1.0f32), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let mut p = centre;
            p[axis] += sign * h[axis];
            p[ua] += cu * h[ua];
            p[va] += cv * h[va];
            mesh.vertices.push(Vertex {
                p,
                n,
                uv: [u0 + (cu + 1.0) * h[ua], (cv + 1.0) * h[va]],
            });
        }
        mesh.triangles.push([base, base + 1, base + 2]);
        mesh.triangles.push([base, base + 2, base + 3]);
        mesh.decal_regions.push(UvRect {
            min: [u0, 0.0],
            max: [u0 + size[ua], size[va]],
        });
    }
    mesh
}

/// Distance in `u` between the patches of two faces of a [`cuboid`].
pub const BOX_FACE_STRIDE: f32 = 10.0;

/// Tube of radius `radius` swept along the polyline `path` (at least two
/// points), with flat end caps. `u = angle · radius`, `v` = arc length.
pub fn tube(path: &[V3], radius: f32, segments: usize) -> Mesh {
    let mut mesh = Mesh {
        u_wrap: Some(std::f32::consts::TAU * radius),
        ..Mesh::default()
    };
    if path.len() < 2 {
        return mesh;
    }
    let tangent = |i: usize| {
        let a = path[i.saturating_sub(1)];
        let b = path[(i + 1).min(path.len() - 1)];
        (b - a).try_normalize(1e-12).unwrap_or(V3::z())
    };
    // Parallel-transported frame.
    let t0 = tangent(0);
    let helper = if t0.z.abs() < 0.9 { V3::z() } else { V3::x() };
    let mut normal = t0.cross(&helper).normalize();
    let ring = segments + 1;
    let mut arc = 0.0f32;
    for i in 0..path.len() {
        let t = tangent(i);
        normal = (normal - t * normal.dot(&t))
            .try_normalize(1e-12)
            .unwrap_or(normal);
        let binormal = t.cross(&normal);
        if i > 0 {
            arc += (path[i] - path[i - 1]).norm();
        }
        for s in 0..ring {
            let a = std::f32::consts::TAU * s as f32 / segments as f32;
            let n = normal * a.cos() + binormal * a.sin();
            mesh.vertices.push(Vertex {
                p: path[i] + n * radius,
                n,
                uv: [radius * a, arc],
            });
        }
    }
    for i in 0..path.len() - 1 {
        for s in 0..segments {
            let a = (i * ring + s) as u32;
            let b = a + 1;
            let c = a + ring as u32;
            let d = c + 1;
            mesh.triangles.push([a, b, c]);
            mesh.triangles.push([b, d, c]);
        }
    }
    mesh.decal_regions.push(UvRect {
        min: [0.0, 0.0],
        max: [std::f32::consts::TAU * radius, arc],
    });
    // End caps: fans around the end centres.
    for (end, sign) in [(0usize, -1.0f32), (path.len() - 1, 1.0)] {
        let n = tangent(end) * sign;
        let centre = mesh.vertices.len() as u32;
        mesh.vertices.push(Vertex {
            p: path[end],
            n,
            uv: [0.0, 0.0],
        });
        let first = mesh.vertices.len() as u32;
        for s in 0..ring {
            let mut v = mesh.vertices[end * ring + s];
            v.n = n;
            v.uv = [(v.p - path[end]).x, (v.p - path[end]).y];
            mesh.vertices.push(v);
        }
        for s in 0..segments as u32 {
            mesh.triangles.push([centre, first + s, first + s + 1]);
        }
    }
    mesh
}

/// Closed cylinder of radius `r` from `z = 0` to `z = h` about the z axis.
pub fn cylinder(r: f32, h: f32, segments: usize) -> Mesh {
    revolve(
        &[[0.0, 0.0], [r, 0.0], [r, 0.0], [r, h], [r, h], [0.0, h]],
        segments,
        Some((r, r + h)),
    )
}

/// Sphere of radius `r` centred at the origin (poles on the z axis).
pub fn sphere(r: f32, rings: usize, segments: usize) -> Mesh {
    let profile: Vec<[f32; 2]> = (0..=rings)
        .map(|i| {
            let a = std::f32::consts::PI * (i as f32 / rings as f32) - std::f32::consts::FRAC_PI_2;
            [r * a.cos(), r * a.sin()]
        })
        .collect();
    let quarter = std::f32::consts::FRAC_PI_2 * r;
    revolve(&profile, segments, Some((quarter * 0.35, quarter * 1.65)))
}

/// Rotation by `angle` radians about the z axis.
pub fn rot_z(angle: f32) -> Matrix3<f32> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Rotation by `angle` radians about the x axis.
pub fn rot_x(angle: f32) -> Matrix3<f32> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cylinder_area_matches_formula() {
        let m = cylinder(0.5, 1.0, 200);
        let expected = std::f32::consts::TAU * 0.5 * 1.0 + 2.0 * std::f32::consts::PI * 0.25;
        assert!(
            (m.area() - expected).abs() / expected < 0.01,
            "{} vs {expected}",
            m.area()
        );
    }

    #[test]
    fn cuboid_normals_point_outwards() {
        let m = cuboid(V3::new(1.0, 2.0, 3.0), V3::new(0.0, 0.0, 0.0));
        for v in &m.vertices {
            assert!(v.p.dot(&v.n) > 0.0);
        }
    }
}
