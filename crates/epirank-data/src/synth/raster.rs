//! A z-buffer triangle rasteriser with deferred Lambertian shading.
//!
//! Pass 1 rasterises every triangle (clipped against the near plane) into
//! a G-buffer of depth, triangle index and perspective-correct barycentric
//! weights; pass 2 shades each pixel once: albedo from the material at the
//! interpolated `uv`, Lambertian + ambient light with normals flipped
//! towards the camera (two-sided), fog on ground and clutter, the backdrop
//! where nothing is hit, and a little sensor noise.
//!
//! Pixel convention: OpenCV (DESIGN.md): pixel `(x, y)` has its centre at
//! integer coordinates; a pixel is covered when its centre is inside the
//! projected triangle.

use epirank_geometry::Camera;
use nalgebra::{Matrix3, Vector3};
use rand::Rng;

use super::mesh::V3;
use super::scene::Scene;

/// Near clipping plane, camera z in scene units.
const NEAR: f32 = 0.02;
/// Tolerance on the edge functions (pixels²·area-normalised) so that
/// pixels exactly on a shared edge are covered by one of its triangles.
const EDGE_EPS: f32 = -1e-6;
/// Peak-to-peak amplitude of the uniform sensor noise, in 8-bit levels.
const NOISE_LEVELS: f32 = 6.0;
/// Smallest |cos| of the viewing angle used for pixel footprints (caps the
/// stretch at grazing angles).
const MIN_GRAZING_COS: f32 = 0.05;
/// No triangle covers the pixel.
const NO_TRIANGLE: u32 = u32::MAX;

/// A rendered frame: `rgb` is `[H, W, 3]` row-major, `mask` is `[H, W]`
/// with 255 on object pixels, `mass` the number of object pixels.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// RGB bytes, `[H, W, 3]`.
    pub rgb: Vec<u8>,
    /// Mask bytes, `[H, W]`, 255 = object.
    pub mask: Vec<u8>,
    /// Number of object pixels.
    pub mass: u64,
}

/// A vertex after clipping: camera-space position and barycentric weights
/// with respect to the original triangle.
#[derive(Clone, Copy)]
struct ClipVertex {
    p: V3,
    bary: [f32; 3],
}

struct GBuffer {
    width: usize,
    height: usize,
    depth: Vec<f32>,
    triangle: Vec<u32>,
    bary: Vec<[f32; 2]>,
}

/// Camera in `f32`: `x_pix = K (R X + t)`.
struct CamF {
    r: Matrix3<f32>,
    t: V3,
    fx: f32,
    fy: f32,
    skew: f32,
    cx: f32,
    cy: f32,
}

impl CamF {
    fn new(cam: &Camera) -> Self {
        Self {
            r: cam.r.cast::<f32>(),
            t: cam.t.cast::<f32>(),
            fx: cam.k[(0, 0)] as f32,
            fy: cam.k[(1, 1)] as f32,
            skew: cam.k[(0, 1)] as f32,
            cx: cam.k[(0, 2)] as f32,
            cy: cam.k[(1, 2)] as f32,
        }
    }

    fn project(&self, p: V3) -> (f32, f32) {
        let (x, y) = (p.x / p.z, p.y / p.z);
        (self.fx * x + self.skew * y + self.cx, self.fy * y + self.cy)
    }

    /// Camera-space ray through pixel `(x, y)` with `z = 1`.
    fn ray(&self, x: f32, y: f32) -> V3 {
        let yn = (y - self.cy) / self.fy;
        let xn = (x - self.cx - self.skew * yn) / self.fx;
        V3::new(xn, yn, 1.0)
    }
}

/// Clips a camera-space triangle against `z ≥ NEAR` (Sutherland–Hodgman);
/// returns up to four vertices.
fn clip_near(tri: [ClipVertex; 3], out: &mut Vec<ClipVertex>) {
    out.clear();
    for i in 0..3 {
        let a = tri[i];
        let b = tri[(i + 1) % 3];
        let (ina, inb) = (a.p.z >= NEAR, b.p.z >= NEAR);
        if ina {
            out.push(a);
        }
        if ina != inb {
            let s = (NEAR - a.p.z) / (b.p.z - a.p.z);
            out.push(ClipVertex {
                p: a.p + (b.p - a.p) * s,
                bary: [0, 1, 2].map(|k| a.bary[k] + (b.bary[k] - a.bary[k]) * s),
            });
        }
    }
}

fn rasterise(scene: &Scene, cam: &CamF, width: usize, height: usize) -> GBuffer {
    let n = width * height;
    let mut g = GBuffer {
        width,
        height,
        depth: vec![f32::INFINITY; n],
        triangle: vec![NO_TRIANGLE; n],
        bary: vec![[0.0; 2]; n],
    };
    let cam_pts: Vec<V3> = scene.vertices.iter().map(|v| cam.r * v.p + cam.t).collect();
    let mut poly = Vec::with_capacity(4);
    const E: [[f32; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for (ti, tri) in scene.triangles.iter().enumerate() {
        let p = tri.map(|i| cam_pts[i as usize]);
        if p.iter().all(|q| q.z < NEAR) {
            continue;
        }
        let verts = [0, 1, 2].map(|k| ClipVertex {
            p: p[k],
            bary: E[k],
        });
        if p.iter().all(|q| q.z >= NEAR) {
            poly.clear();
            poly.extend_from_slice(&verts);
        } else {
            clip_near(verts, &mut poly);
        }
        let projected: Vec<(f32, f32, f32, [f32; 3])> = poly
            .iter()
            .map(|v| {
                let (x, y) = cam.project(v.p);
                (x, y, 1.0 / v.p.z, v.bary)
            })
            .collect();
        for k in 1..projected.len().saturating_sub(1) {
            raster_triangle(
                &mut g,
                ti as u32,
                [projected[0], projected[k], projected[k + 1]],
            );
        }
    }
    g
}

/// Rasterises one projected triangle `(x, y, 1/z, bary)` into the G-buffer.
fn raster_triangle(g: &mut GBuffer, id: u32, v: [(f32, f32, f32, [f32; 3]); 3]) {
    let area = (v[1].0 - v[0].0) * (v[2].1 - v[0].1) - (v[2].0 - v[0].0) * (v[1].1 - v[0].1);
    if area.abs() < 1e-9 || !area.is_finite() {
        return;
    }
    let inv_area = 1.0 / area;
    let min_x = v
        .iter()
        .map(|q| q.0)
        .fold(f32::INFINITY, f32::min)
        .ceil()
        .max(0.0);
    let max_x = v
        .iter()
        .map(|q| q.0)
        .fold(f32::NEG_INFINITY, f32::max)
        .floor()
        .min(g.width as f32 - 1.0);
    let min_y = v
        .iter()
        .map(|q| q.1)
        .fold(f32::INFINITY, f32::min)
        .ceil()
        .max(0.0);
    let max_y = v
        .iter()
        .map(|q| q.1)
        .fold(f32::NEG_INFINITY, f32::max)
        .floor()
        .min(g.height as f32 - 1.0);
    if min_x > max_x || min_y > max_y {
        return;
    }
    // Edge function of edge (a, b) at point p, normalised by the area:
    // λ_c = ((b - a) × (p - a)) / area, affine in p.
    let edge = |a: usize, b: usize| {
        let (ax, ay, bx, by) = (v[a].0, v[a].1, v[b].0, v[b].1);
        // λ(p) = (bx - ax)(py - ay) - (by - ay)(px - ax), over area.
        let dx = -(by - ay) * inv_area;
        let dy = (bx - ax) * inv_area;
        let c = ((by - ay) * ax - (bx - ax) * ay) * inv_area;
        (dx, dy, c)
    };
    let e0 = edge(1, 2); // weight of vertex 0
    let e1 = edge(2, 0); // weight of vertex 1
    let e2 = edge(0, 1); // weight of vertex 2
    for y in min_y as usize..=max_y as usize {
        let yf = y as f32;
        let row = y * g.width;
        for x in min_x as usize..=max_x as usize {
            let xf = x as f32;
            let l0 = e0.0 * xf + e0.1 * yf + e0.2;
            let l1 = e1.0 * xf + e1.1 * yf + e1.2;
            let l2 = e2.0 * xf + e2.1 * yf + e2.2;
            if l0 < EDGE_EPS || l1 < EDGE_EPS || l2 < EDGE_EPS {
                continue;
            }
            let iz = l0 * v[0].2 + l1 * v[1].2 + l2 * v[2].2;
            if iz <= 0.0 {
                continue;
            }
            let z = 1.0 / iz;
            let idx = row + x;
            if z < g.depth[idx] {
                g.depth[idx] = z;
                g.triangle[idx] = id;
                let (a0, a1, a2) = (l0 * v[0].2 * z, l1 * v[1].2 * z, l2 * v[2].2 * z);
                g.bary[idx] = [
                    a0 * v[0].3[0] + a1 * v[1].3[0] + a2 * v[2].3[0],
                    a0 * v[0].3[1] + a1 * v[1].3[1] + a2 * v[2].3[1],
                ];
            }
        }
    }
}

/// Renders `scene` seen by `cam`; `rng` drives the sensor noise.
pub fn render(scene: &Scene, cam: &Camera, rng: &mut impl Rng) -> Frame {
    let (width, height) = (cam.width as usize, cam.height as usize);
    let c = CamF::new(cam);
    let g = rasterise(scene, &c, width, height);
    let rt = c.r.transpose();
    let light_cam: Vector3<f32> = c.r * scene.light_dir;
    let mut rgb = vec![0u8; width * height * 3];
    let mut mask = vec![0u8; width * height];
    let mut mass = 0u64;
    let focal = c.fx.abs().min(c.fy.abs());
    for y in 0..height {
        for x in 0..width {
            let idx = y * width + x;
            let ray = c.ray(x as f32, y as f32);
            let tri = g.triangle[idx];
            let colour = if tri == NO_TRIANGLE {
                scene.backdrop.colour((rt * ray).normalize())
            } else {
                let t = tri as usize;
                if t < scene.n_object_triangles {
                    mask[idx] = u8::MAX;
                    mass += 1;
                }
                let [b0, b1] = g.bary[idx];
                let b2 = 1.0 - b0 - b1;
                let vs = scene.triangles[t].map(|i| &scene.vertices[i as usize]);
                let n_world = vs[0].n * b0 + vs[1].n * b1 + vs[2].n * b2;
                let u = vs[0].uv[0] * b0 + vs[1].uv[0] * b1 + vs[2].uv[0] * b2;
                let v = vs[0].uv[1] * b0 + vs[1].uv[1] * b1 + vs[2].uv[1] * b2;
                let material = &scene.materials[scene.triangle_material[t] as usize];
                let mut n_cam = (c.r * n_world).try_normalize(1e-12).unwrap_or(-ray);
                let depth = g.depth[idx];
                // Size of the pixel on the surface: depth / focal, stretched
                // by the grazing angle.
                let cos_view = n_cam.dot(&ray).abs() / ray.norm();
                let footprint = depth * ray.norm() / (focal * cos_view.max(MIN_GRAZING_COS));
                let albedo = material.albedo_filtered(u, v, footprint);
                if n_cam.dot(&ray) > 0.0 {
                    n_cam = -n_cam;
                }
                let diffuse = n_cam.dot(&light_cam).max(0.0);
                let shade = scene.ambient + (1.0 - scene.ambient) * diffuse;
                let mut out = [0, 1, 2].map(|i| albedo[i] * shade * scene.light_colour[i]);
                if material.fog {
                    let f = 1.0 - (-depth / scene.fog_distance).exp();
                    out = [0, 1, 2].map(|i| out[i] + (scene.fog_colour[i] - out[i]) * f);
                }
                out
            };
            // One random word gives the three channels' noise (8 bits each).
            let bits: u32 = rng.gen();
            for (ch, value) in colour.iter().enumerate() {
                let noise = (((bits >> (8 * ch)) & 0xFF) as f32 / 255.0 - 0.5) * NOISE_LEVELS;
                // Adding 0.5 and truncating rounds (the value is clamped ≥ 0).
                rgb[idx * 3 + ch] = (value * 255.0 + noise + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
    }
    Frame {
        width: cam.width,
        height: cam.height,
        rgb,
        mask,
        mass,
    }
}
