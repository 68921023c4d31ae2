//! One sequence's world: the object placed in the world, a textured ground
//! with contact shadow and rugs, clutter objects, a patterned backdrop, a
//! light, and the orbiting camera trajectory (CO3D-style: 360° of azimuth
//! with smooth elevation, distance and roll variation plus jitter).
//!
//! World frame: +z up, scene units. Clutter stays outside the ball that
//! contains every camera centre, and the ground lies just below the object,
//! so nothing ever occludes the object: its mask is its full silhouette.

use std::f32::consts::{PI, TAU};

use epirank_geometry::Camera;
use nalgebra::Vector3;
use rand::Rng;

use super::mesh::{cuboid, cylinder, revolve, rot_z, sphere, Mesh, Vertex, REVOLVE_SEGMENTS, V3};
use super::shapes::Part;
use super::texture::{
    random_colour, random_pattern, value_noise, Decal, DecalInner, DecalShape, Material, Pattern,
    Rgb,
};
use super::DifficultyParams;

/// Half side of the ground square, scene units.
const GROUND_HALF: f32 = 40.0;
/// Gap between the object's base and the ground (avoids z-fighting).
const GROUND_GAP: f32 = 0.004;
/// NDC focal length range (`f / (W/2)`): horizontal field of view ≈ 42°–64°.
const FOCAL_NDC: (f64, f64) = (1.6, 2.6);
/// Fraction of the half image the object's bounding sphere spans.
const FILL: (f64, f64) = (0.5, 0.75);
/// Principal point offset from the image centre, fraction of the image
/// size (both signs). Large enough that a sign error is detectable.
const PRINCIPAL_OFFSET: (f64, f64) = (0.03, 0.08);
/// Relative difference between `fy` and `fx` (non-square pixels, small).
const FOCAL_ASPECT: f64 = 0.02;
/// Mean camera elevation range, radians.
const ELEVATION: (f64, f64) = (0.2, 0.65);
/// Camera elevation is kept in this range, radians (always above ground).
const ELEVATION_CLAMP: (f64, f64) = (0.08, 1.1);
/// Per-frame angular jitter (azimuth, elevation, roll), radians.
const ANGLE_JITTER: f64 = 0.03;
/// Amplitude of the look-at offset, fraction of the object radius.
const LOOK_OFFSET: f64 = 0.15;
/// Radius of the clutter-free zone, as a multiple of the farthest camera distance.
const CLUTTER_CLEARANCE: f32 = 1.15;
/// Fog distance of ground and clutter, scene units.
const FOG_DISTANCE: f32 = 30.0;

/// The backdrop: a sky-to-horizon gradient with patches, a function of the
/// world ray direction only (so it is consistent across views).
#[derive(Debug, Clone)]
pub struct Backdrop {
    /// Colour at the zenith.
    pub top: Rgb,
    /// Colour at the horizon.
    pub horizon: Rgb,
    /// Patches with `u` = azimuth, `v` = elevation (radians).
    pub patches: Vec<Decal>,
}

impl Backdrop {
    /// Colour seen along the unit world direction `d`.
    pub fn colour(&self, d: V3) -> Rgb {
        let el = d.z.clamp(-1.0, 1.0).asin();
        let az = d.y.atan2(d.x);
        for p in self.patches.iter().rev() {
            if let Some(c) = p.eval(az, el, Some(TAU)) {
                return c;
            }
        }
        let t = (el / (PI / 2.0)).clamp(0.0, 1.0);
        let n = 0.92 + 0.16 * value_noise(az * 6.0, el * 6.0);
        [0, 1, 2].map(|i| (self.horizon[i] + (self.top[i] - self.horizon[i]) * t) * n)
    }
}

/// Everything needed to render one sequence's frames.
#[derive(Debug, Clone)]
pub struct Scene {
    /// World-space vertices of every triangle.
    pub vertices: Vec<Vertex>,
    /// Triangles; the first `n_object_triangles` belong to the object.
    pub triangles: Vec<[u32; 3]>,
    /// Material index of each triangle.
    pub triangle_material: Vec<u16>,
    /// Materials.
    pub materials: Vec<Material>,
    /// Number of leading triangles that form the object (the mask).
    pub n_object_triangles: usize,
    /// Background seen where no triangle is hit.
    pub backdrop: Backdrop,
    /// Unit direction towards the light, world frame.
    pub light_dir: V3,
    /// Light colour (multiplies the albedo).
    pub light_colour: Rgb,
    /// Ambient fraction of the light.
    pub ambient: f32,
    /// Fog colour.
    pub fog_colour: Rgb,
    /// Fog distance, scene units.
    pub fog_distance: f32,
}

/// An object placed in the world: its parts, world transform, bounding sphere.
#[derive(Debug, Clone)]
pub struct PlacedObject {
    /// Parts, world coordinates.
    pub parts: Vec<Part>,
    /// Centre of the bounding sphere, world.
    pub centre: V3,
    /// Radius of the bounding sphere.
    pub radius: f32,
    /// World z of the object's base.
    pub base_z: f32,
}

/// Places `parts` (object coordinates) in the world by a random yaw and offset.
pub fn place_object(parts: Vec<Part>, rng: &mut impl Rng) -> PlacedObject {
    let yaw = rng.gen_range(0.0..TAU);
    let offset = V3::new(
        rng.gen_range(-0.5..0.5),
        rng.gen_range(-0.5..0.5),
        rng.gen_range(-0.3..0.3),
    );
    let parts: Vec<Part> = parts
        .into_iter()
        .map(|p| Part {
            mesh: p.mesh.transformed(rot_z(yaw), offset),
            ..p
        })
        .collect();
    let (mut lo, mut hi) = (V3::repeat(f32::INFINITY), V3::repeat(f32::NEG_INFINITY));
    for v in parts.iter().flat_map(|p| &p.mesh.vertices) {
        lo = lo.inf(&v.p);
        hi = hi.sup(&v.p);
    }
    let centre = (lo + hi) * 0.5;
    let radius = parts
        .iter()
        .flat_map(|p| &p.mesh.vertices)
        .map(|v| (v.p - centre).norm())
        .fold(0.0f32, f32::max);
    PlacedObject {
        parts,
        centre,
        radius,
        base_z: offset.z,
    }
}

/// Camera trajectory of a sequence: `frames` cameras of `width × height`
/// orbiting `object` once. Returns the cameras and the farthest camera
/// distance from the object centre.
pub fn trajectory(
    object: &PlacedObject,
    frames: usize,
    width: u32,
    height: u32,
    rng: &mut impl Rng,
) -> (Vec<Camera>, f32) {
    let (w, h) = (width as f64, height as f64);
    let f_ndc = rng.gen_range(FOCAL_NDC.0..FOCAL_NDC.1);
    let fx = f_ndc * w / 2.0;
    let fy = fx * (1.0 + rng.gen_range(-FOCAL_ASPECT..FOCAL_ASPECT));
    let signed = |rng: &mut dyn rand::RngCore| {
        let m = rng.gen_range(PRINCIPAL_OFFSET.0..PRINCIPAL_OFFSET.1);
        if rng.gen_bool(0.5) {
            m
        } else {
            -m
        }
    };
    let cx = (w - 1.0) / 2.0 + signed(rng) * w;
    let cy = (h - 1.0) / 2.0 + signed(rng) * h;
    let k = Camera::intrinsics(fx, fy, cx, cy);
    // Distance so the bounding sphere fills FILL of the shorter half-size
    // (accounting for the principal point offset).
    let short = (w.min(h) / 2.0) * (1.0 - 2.0 * PRINCIPAL_OFFSET.1);
    let fill = rng.gen_range(FILL.0..FILL.1);
    let rho = object.radius as f64;
    let d0 = fx.min(fy) * rho / (fill * short);
    let dist_amp = rng.gen_range(0.04..0.12);
    let dist_phase = rng.gen_range(0.0..std::f64::consts::TAU);
    let elev0 = rng.gen_range(ELEVATION.0..ELEVATION.1);
    let elev_amp = rng.gen_range(0.05..0.2);
    let elev_freq = rng.gen_range(1..=2) as f64;
    let elev_phase = rng.gen_range(0.0..std::f64::consts::TAU);
    let roll_amp = rng.gen_range(0.03..0.15);
    let roll_phase = rng.gen_range(0.0..std::f64::consts::TAU);
    let az0 = rng.gen_range(0.0..std::f64::consts::TAU);
    let direction = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
    let look_phase: [f64; 3] = [
        rng.gen_range(0.0..6.3),
        rng.gen_range(0.0..6.3),
        rng.gen_range(0.0..6.3),
    ];
    let centre = object.centre.cast::<f64>();
    let mut max_dist = 0.0f32;
    let mut cams = Vec::with_capacity(frames);
    for f in 0..frames {
        let phase = std::f64::consts::TAU * f as f64 / frames as f64;
        let jitter = |rng: &mut dyn rand::RngCore| rng.gen_range(-ANGLE_JITTER..ANGLE_JITTER);
        let az = az0 + direction * phase + jitter(rng);
        let el = (elev0 + elev_amp * (elev_freq * phase + elev_phase).sin() + jitter(rng))
            .clamp(ELEVATION_CLAMP.0, ELEVATION_CLAMP.1);
        let dist = d0 * (1.0 + dist_amp * (phase + dist_phase).sin()) * (1.0 + 0.2 * jitter(rng));
        let roll = roll_amp * (phase + roll_phase).sin() + jitter(rng);
        let eye = centre + Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * dist;
        let look = centre
            + Vector3::from_fn(|i, _| (phase * (i as f64 + 1.0) + look_phase[i]).sin())
                * (LOOK_OFFSET * rho);
        max_dist = max_dist.max((eye - centre).norm() as f32);
        // A look-at rotation is orthonormal by construction.
        if let Ok(cam) = Camera::looking_at(k, &eye.into(), &look.into(), roll, width, height) {
            cams.push(cam);
        }
    }
    (cams, max_dist)
}

/// A muted random colour (ground, backdrop, clutter).
fn muted(rng: &mut impl Rng) -> Rgb {
    random_colour(rng, (0.0, 1.0), (0.05, 0.45), (0.3, 0.85))
}

/// Builds the scene of a sequence around `object`, keeping clutter out of
/// the ball of radius `camera_reach` around the object centre. `rng`
/// draws the surroundings (backdrop, ground, clutter), which sequences of a
/// category may share (see [`DifficultyParams::scenes_per_category`]);
/// `light_rng` draws the lighting, which is the sequence's own.
pub fn build_scene(
    object: &PlacedObject,
    camera_reach: f32,
    difficulty: &DifficultyParams,
    rng: &mut impl Rng,
    light_rng: &mut impl Rng,
) -> Scene {
    let mut scene = Scene {
        vertices: Vec::new(),
        triangles: Vec::new(),
        triangle_material: Vec::new(),
        materials: Vec::new(),
        n_object_triangles: 0,
        backdrop: Backdrop {
            top: muted(rng),
            horizon: muted(rng),
            patches: Vec::new(),
        },
        light_dir: V3::z(),
        light_colour: [1.0; 3],
        ambient: light_rng.gen_range(0.3..0.45),
        fog_colour: [0.0; 3],
        fog_distance: FOG_DISTANCE,
    };
    for part in &object.parts {
        add_mesh(&mut scene, &part.mesh, part.material.clone());
    }
    scene.n_object_triangles = scene.triangles.len();
    let light_el = light_rng.gen_range(0.5..1.2f32);
    let light_az = light_rng.gen_range(0.0..TAU);
    scene.light_dir = V3::new(
        light_el.cos() * light_az.cos(),
        light_el.cos() * light_az.sin(),
        light_el.sin(),
    );
    let tint = light_rng.gen_range(-0.08..0.08f32);
    scene.light_colour = [1.0 + tint, 1.0, 1.0 - tint];
    scene.fog_colour = scene.backdrop.horizon;

    // Ground: a large textured square just below the object.
    let gz = object.base_z - GROUND_GAP;
    let (ox, oy) = (object.centre.x, object.centre.y);
    let mut ground = Mesh::default();
    for (x, y) in [(-1.0f32, -1.0f32), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
        let p = V3::new(ox + x * GROUND_HALF, oy + y * GROUND_HALF, gz);
        ground.vertices.push(Vertex {
            p,
            n: V3::z(),
            uv: [p.x - ox, p.y - oy],
        });
    }
    ground.triangles = vec![[0, 1, 2], [0, 2, 3]];
    let ground_base = muted(rng);
    let ground_accent = muted(rng);
    let ground_pattern = match rng.gen_range(0..3) {
        0 => Pattern::Checks {
            period_u: rng.gen_range(0.3..1.0),
            period_v: rng.gen_range(0.3..1.0),
        },
        1 => Pattern::StripesU {
            period: rng.gen_range(0.15..0.4),
            duty: rng.gen_range(0.1..0.5),
        },
        _ => Pattern::Plain,
    };
    let mut ground_mat = Material::plain(ground_base).with_pattern(ground_pattern, ground_accent);
    ground_mat.grain = rng.gen_range(0.1..0.3);
    ground_mat.grain_cell = rng.gen_range(0.05..0.3);
    ground_mat.fog = true;
    ground_mat.shadow = Some(([0.0, 0.0], object.radius * 0.8));
    for _ in 0..difficulty.ground_patches {
        let r = rng.gen_range(object.radius * 1.2..object.radius * 6.0);
        let a = rng.gen_range(0.0..TAU);
        let s = rng.gen_range(0.1..0.5);
        ground_mat.decals.push(Decal {
            centre: [r * a.cos(), r * a.sin()],
            half: [s * rng.gen_range(0.6..1.6), s * rng.gen_range(0.6..1.6)],
            shape: Decal::random_shape(rng),
            inner: Decal::random_inner(rng),
            colours: [
                random_colour(rng, (0.0, 1.0), (0.2, 0.9), (0.2, 0.95)),
                random_colour(rng, (0.0, 1.0), (0.2, 0.9), (0.2, 0.95)),
            ],
        });
    }
    add_mesh(&mut scene, &ground, ground_mat);

    // Clutter on the ground outside the cameras' ball.
    let clear = camera_reach * CLUTTER_CLEARANCE;
    for _ in 0..difficulty.clutter_objects {
        let size = rng.gen_range(0.3..1.0f32);
        let r = rng.gen_range(clear + size..clear * 2.5 + size);
        let a = rng.gen_range(0.0..TAU);
        let at = V3::new(ox + r * a.cos(), oy + r * a.sin(), gz);
        let mesh = match rng.gen_range(0..4) {
            0 => cuboid(
                V3::new(
                    size,
                    size * rng.gen_range(0.5..1.5),
                    size * rng.gen_range(0.5..2.0),
                ),
                V3::zeros(),
            )
            .translated(V3::new(0.0, 0.0, 0.0)),
            1 => cylinder(
                size * 0.5,
                size * rng.gen_range(0.5..2.5),
                REVOLVE_SEGMENTS / 2,
            ),
            2 => sphere(size * 0.5, 10, REVOLVE_SEGMENTS / 2).translated(V3::new(
                0.0,
                0.0,
                size * 0.5,
            )),
            _ => revolve(
                &[
                    [0.0, 0.0],
                    [size * 0.6, 0.0],
                    [size * 0.6, 0.0],
                    [0.0, size * 1.5],
                ],
                REVOLVE_SEGMENTS / 2,
                None,
            ),
        };
        // Cuboids are built centred: lift them onto the ground.
        let lift = mesh
            .vertices
            .iter()
            .map(|v| v.p.z)
            .fold(f32::INFINITY, f32::min);
        let mesh = mesh.transformed(rot_z(rng.gen_range(0.0..TAU)), at - V3::new(0.0, 0.0, lift));
        let mut mat = Material {
            u_wrap: mesh.u_wrap,
            ..Material::plain(random_colour(rng, (0.0, 1.0), (0.1, 0.9), (0.2, 0.95)))
        }
        .with_pattern(
            random_pattern(rng, 0.15),
            random_colour(rng, (0.0, 1.0), (0.1, 0.9), (0.2, 0.95)),
        );
        mat.fog = true;
        mat.grain = 0.1;
        mat.grain_cell = 0.1;
        add_mesh(&mut scene, &mesh, mat);
    }

    // Backdrop patches (posters, shapes) above the horizon.
    for _ in 0..difficulty.backdrop_patches {
        let half = [rng.gen_range(0.05..0.4), rng.gen_range(0.04..0.25)];
        scene.backdrop.patches.push(Decal {
            centre: [rng.gen_range(-PI..PI), rng.gen_range(0.0..0.9)],
            half,
            shape: if rng.gen_bool(0.6) {
                DecalShape::Square
            } else {
                Decal::random_shape(rng)
            },
            inner: match rng.gen_range(0..3) {
                0 => DecalInner::Solid,
                _ => Decal::random_inner(rng),
            },
            colours: [
                random_colour(rng, (0.0, 1.0), (0.1, 0.8), (0.2, 0.95)),
                random_colour(rng, (0.0, 1.0), (0.1, 0.8), (0.2, 0.95)),
            ],
        });
    }
    scene
}

/// Appends `mesh` with material `material` to the scene.
fn add_mesh(scene: &mut Scene, mesh: &Mesh, material: Material) {
    let base = scene.vertices.len() as u32;
    let m = scene.materials.len() as u16;
    scene.materials.push(material);
    scene.vertices.extend_from_slice(&mesh.vertices);
    for t in &mesh.triangles {
        scene.triangles.push(t.map(|i| i + base));
        scene.triangle_material.push(m);
    }
}

/// Samples `n` points on the object's surface: world positions and albedo colours.
pub fn sample_object_points(
    object: &PlacedObject,
    n: usize,
    rng: &mut impl Rng,
) -> (Vec<[f32; 3]>, Vec<[u8; 3]>) {
    let mut all = Mesh::default();
    let mut owner = Vec::new();
    for (pi, part) in object.parts.iter().enumerate() {
        let base = all.vertices.len() as u32;
        all.vertices.extend_from_slice(&part.mesh.vertices);
        for t in &part.mesh.triangles {
            all.triangles.push(t.map(|i| i + base));
            owner.push(pi);
        }
    }
    let samples = all.sample_surface(n, rng);
    let mut points = Vec::with_capacity(samples.len());
    let mut colours = Vec::with_capacity(samples.len());
    for (tri, b) in samples {
        let vs = all.triangles[tri].map(|i| all.vertices[i as usize]);
        let p = vs[0].p * b[0] + vs[1].p * b[1] + vs[2].p * b[2];
        let u = vs[0].uv[0] * b[0] + vs[1].uv[0] * b[1] + vs[2].uv[0] * b[2];
        let v = vs[0].uv[1] * b[0] + vs[1].uv[1] * b[1] + vs[2].uv[1] * b[2];
        let c = object.parts[owner[tri]].material.albedo(u, v);
        points.push([p.x, p.y, p.z]);
        colours.push(c.map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8));
    }
    (points, colours)
}
