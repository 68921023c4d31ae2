//! Shape families (the categories): procedural grammars of textured parts.
//!
//! Every family builds an object about one scene unit tall, standing on
//! `z = 0` and centred on the z axis. Instances of a family share its
//! grammar and palette style but differ in proportions, small parts,
//! patterns and decals; [`near_duplicate`] derives a hard negative that
//! differs from its source by one decal or one pattern colour.

use std::f32::consts::{FRAC_PI_2, PI, TAU};

use rand::Rng;

use super::mesh::{
    cuboid, cylinder, revolve, rot_x, sphere, tube, Mesh, REVOLVE_SEGMENTS, TUBE_SEGMENTS, V3,
};
use super::texture::{random_colour, random_pattern, vivid_colour, Decal, Material, Pattern, Rgb};

/// Category names, in the order `--categories N` takes them.
pub const FAMILIES: [&str; 10] = [
    "mug",
    "bottle",
    "box",
    "chair",
    "toy_car",
    "vase",
    "bent_tube",
    "ball",
    "lamp",
    "shoe",
];

/// Typical period of base patterns, scene units.
const PATTERN_SCALE: f32 = 0.12;
/// Height of chair armrests above the seat, scene units.
const ARM_HEIGHT: f32 = 0.2;
/// Sphere tessellation: rings from pole to pole.
const SPHERE_RINGS: usize = 20;

/// One textured part of an object.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// Geometry, object coordinates.
    pub mesh: Mesh,
    /// Appearance.
    pub material: Material,
    /// Relative likelihood that a decal is placed on this part.
    pub decal_weight: f32,
}

/// A material for `mesh`: `base` colour, `pattern` in `accent` (snapped to the mesh's wrap).
fn material_for(mesh: &Mesh, base: Rgb, pattern: Pattern, accent: Rgb) -> Material {
    Material {
        u_wrap: mesh.u_wrap,
        ..Material::plain(base)
    }
    .with_pattern(pattern, accent)
}

fn part(mesh: Mesh, base: Rgb, pattern: Pattern, accent: Rgb, decal_weight: f32) -> Part {
    let material = material_for(&mesh, base, pattern, accent);
    Part {
        mesh,
        material,
        decal_weight,
    }
}

fn plain_part(mesh: Mesh, base: Rgb, decal_weight: f32) -> Part {
    part(mesh, base, Pattern::Plain, base, decal_weight)
}

/// Builds an instance of family `family` (index into [`FAMILIES`]) without decals.
pub fn build_family(family: usize, rng: &mut impl Rng) -> Vec<Part> {
    match family {
        0 => mug(rng),
        1 => bottle(rng),
        2 => gift_box(rng),
        3 => chair(rng),
        4 => toy_car(rng),
        5 => vase(rng),
        6 => bent_tube(rng),
        7 => ball(rng),
        8 => lamp(rng),
        _ => shoe(rng),
    }
}

fn mug(rng: &mut impl Rng) -> Vec<Part> {
    let r = rng.gen_range(0.28..0.4);
    let h = rng.gen_range(0.7..1.0);
    let rt = r * (1.0 + rng.gen_range(-0.1..0.15));
    let wall = 0.035;
    let floor = 0.06;
    let profile = [
        [0.0, 0.0],
        [r, 0.0],
        [r, 0.0],
        [rt, h],
        [rt, h],
        [rt - wall, h],
        [rt - wall, h],
        [r - wall, floor],
        [r - wall, floor],
        [0.0, floor],
    ];
    let side = (r, r + h);
    let body = revolve(
        &profile,
        REVOLVE_SEGMENTS,
        Some((side.0 + 0.1 * h, side.0 + 0.85 * h)),
    );
    let base = random_colour(rng, (0.0, 1.0), (0.25, 0.9), (0.55, 1.0));
    let accent = vivid_colour(rng);
    let pattern = if rng.gen_bool(0.35) {
        Pattern::Plain
    } else {
        random_pattern(rng, PATTERN_SCALE)
    };
    // Handle: a (super-)elliptic arc on the +x side.
    let reach = rng.gen_range(0.12..0.22);
    let half_h = h * rng.gen_range(0.2..0.32);
    let centre_z = h * rng.gen_range(0.45..0.6);
    let squareness = if rng.gen_bool(0.5) { 1.0 } else { 0.45 };
    let attach = (r + rt) * 0.5 - 0.01;
    let path: Vec<V3> = (0..=16)
        .map(|i| {
            let a = FRAC_PI_2 - PI * i as f32 / 16.0;
            let (s, c) = a.sin_cos();
            V3::new(
                attach + reach * c.abs().powf(squareness),
                0.0,
                centre_z + half_h * s.signum() * s.abs().powf(squareness),
            )
        })
        .collect();
    let handle = tube(&path, rng.gen_range(0.025..0.045), TUBE_SEGMENTS);
    let handle_colour = if rng.gen_bool(0.5) { base } else { accent };
    vec![
        part(body, base, pattern, accent, 1.0),
        plain_part(handle, handle_colour, 0.0),
    ]
}

fn bottle(rng: &mut impl Rng) -> Vec<Part> {
    let radius = rng.gen_range(0.16..0.24);
    let body_h = rng.gen_range(0.45..0.65);
    let shoulder = rng.gen_range(0.1..0.2);
    let neck_r = rng.gen_range(0.055..0.085);
    let neck_len = rng.gen_range(0.1..0.2);
    let mut profile = vec![
        [0.0, 0.0],
        [radius * 0.92, 0.0],
        [radius, 0.03],
        [radius, body_h],
    ];
    for k in 1..=6 {
        let t = k as f32 / 6.0 * FRAC_PI_2;
        profile.push([
            neck_r + (radius - neck_r) * t.cos(),
            body_h + shoulder * t.sin(),
        ]);
    }
    let top = body_h + shoulder + neck_len;
    profile.extend([[neck_r, top], [neck_r, top], [0.0, top]]);
    let body = revolve(
        &profile,
        REVOLVE_SEGMENTS,
        Some((radius + 0.05, radius + body_h - 0.05)),
    );
    let glass_hues = [(0.25, 0.42), (0.05, 0.11), (0.55, 0.64), (0.0, 1.0)];
    let hue = glass_hues[rng.gen_range(0..glass_hues.len())];
    let glass = random_colour(rng, hue, (0.3, 0.9), (0.3, 0.75));
    let mut body_part = plain_part(body, glass, 1.0);
    // The label: a large patch under the small decals.
    let label_colour = random_colour(rng, (0.0, 1.0), (0.0, 0.5), (0.75, 1.0));
    let label_v = radius + body_h * 0.5;
    body_part.material.decals.push(Decal {
        centre: [rng.gen_range(0.0..TAU * radius), label_v],
        half: [
            TAU * radius * rng.gen_range(0.2..0.5),
            body_h * rng.gen_range(0.2..0.35),
        ],
        shape: super::texture::DecalShape::Square,
        inner: if rng.gen_bool(0.5) {
            super::texture::DecalInner::Solid
        } else {
            super::texture::DecalInner::Stripes(rng.gen_range(2..=4))
        },
        colours: [label_colour, vivid_colour(rng)],
    });
    let cap_r = neck_r * 1.15;
    let cap_h = rng.gen_range(0.05..0.1);
    let cap_colour = vivid_colour(rng);
    let cap_mesh = if rng.gen_bool(0.3) {
        let p: Vec<[f32; 2]> = (0..=8)
            .map(|i| {
                let a = i as f32 / 8.0 * FRAC_PI_2;
                [cap_r * a.cos(), cap_h * a.sin()]
            })
            .collect();
        revolve(
            &[[0.0, 0.0]].into_iter().chain(p).collect::<Vec<_>>(),
            REVOLVE_SEGMENTS,
            None,
        )
    } else {
        cylinder(cap_r, cap_h, REVOLVE_SEGMENTS)
    }
    .translated(V3::new(0.0, 0.0, top - 0.02));
    let cap_pattern = if rng.gen_bool(0.5) {
        Pattern::StripesU {
            period: 0.02,
            duty: 0.5,
        }
    } else {
        Pattern::Plain
    };
    let cap_accent = cap_colour.map(|c| c * 0.6);
    vec![
        body_part,
        part(cap_mesh, cap_colour, cap_pattern, cap_accent, 0.1),
    ]
}

fn gift_box(rng: &mut impl Rng) -> Vec<Part> {
    let (sx, sy, sz) = (
        rng.gen_range(0.5..0.9),
        rng.gen_range(0.5..0.9),
        rng.gen_range(0.4..0.8),
    );
    let cardboard = rng.gen_bool(0.4);
    let base = if cardboard {
        random_colour(rng, (0.07, 0.12), (0.3, 0.6), (0.5, 0.85))
    } else {
        vivid_colour(rng)
    };
    let accent = vivid_colour(rng);
    let pattern = if cardboard {
        Pattern::Plain
    } else {
        random_pattern(rng, PATTERN_SCALE)
    };
    let mut parts = vec![part(
        cuboid(V3::new(sx, sy, sz), V3::new(0.0, 0.0, sz / 2.0)),
        base,
        pattern,
        accent,
        1.0,
    )];
    let lid_colour = if rng.gen_bool(0.5) { base } else { accent };
    let mut top = sz;
    if rng.gen_bool(0.6) {
        let lid_h = rng.gen_range(0.06..0.12);
        parts.push(plain_part(
            cuboid(
                V3::new(sx + 0.04, sy + 0.04, lid_h),
                V3::new(0.0, 0.0, sz - lid_h / 2.0 + 0.01),
            ),
            lid_colour,
            0.5,
        ));
        top += 0.01;
    }
    if rng.gen_bool(0.5) {
        let ribbon = vivid_colour(rng);
        let w = rng.gen_range(0.04..0.08);
        parts.push(plain_part(
            cuboid(V3::new(sx + 0.06, w, 0.02), V3::new(0.0, 0.0, top)),
            ribbon,
            0.0,
        ));
        parts.push(plain_part(
            cuboid(V3::new(w, sy + 0.06, 0.02), V3::new(0.0, 0.0, top)),
            ribbon,
            0.0,
        ));
    }
    parts
}

fn chair(rng: &mut impl Rng) -> Vec<Part> {
    let (w, d) = (rng.gen_range(0.45..0.6), rng.gen_range(0.45..0.55));
    let seat_h = rng.gen_range(0.4..0.5);
    let seat_t = 0.05;
    let back_h = rng.gen_range(0.4..0.55);
    let frame = if rng.gen_bool(0.7) {
        random_colour(rng, (0.05, 0.1), (0.4, 0.7), (0.3, 0.65))
    } else {
        random_colour(rng, (0.0, 1.0), (0.0, 0.2), (0.2, 0.8))
    };
    let fabric = vivid_colour(rng);
    let fabric_accent = vivid_colour(rng);
    let leg = rng.gen_range(0.025..0.045);
    let round_legs = rng.gen_bool(0.5);
    let mut parts = Vec::new();
    let inset = 0.04;
    let mut frame_mesh = Mesh::default();
    let arms = rng.gen_bool(0.3);
    let arm_z = seat_h + ARM_HEIGHT;
    for (sx, sy) in [(-1.0f32, -1.0f32), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
        let (x, y) = (sx * (d / 2.0 - inset), sy * (w / 2.0 - inset));
        // Back legs carry the back; front legs carry the armrests, if any.
        let top = match (sx < 0.0, arms) {
            (true, _) => seat_h + back_h,
            (false, true) => arm_z,
            (false, false) => seat_h,
        };
        let m = if round_legs {
            tube(
                &[V3::new(x, y, 0.0), V3::new(x, y, top)],
                leg,
                TUBE_SEGMENTS,
            )
        } else {
            cuboid(V3::new(2.0 * leg, 2.0 * leg, top), V3::new(x, y, top / 2.0))
        };
        append(&mut frame_mesh, m);
    }
    // Back: slats, horizontal bars or a panel.
    let back_x = -(d / 2.0 - inset);
    match rng.gen_range(0..3) {
        0 => {
            let n = rng.gen_range(2..=5);
            for i in 0..n {
                let y = -w / 2.0 + inset + (w - 2.0 * inset) * (i as f32 + 1.0) / (n as f32 + 1.0);
                append(
                    &mut frame_mesh,
                    cuboid(
                        V3::new(0.03, 0.035, back_h),
                        V3::new(back_x, y, seat_h + back_h / 2.0),
                    ),
                );
            }
        }
        1 => {
            let n = rng.gen_range(2..=4);
            for i in 0..n {
                let z = seat_h + back_h * (i as f32 + 1.0) / (n as f32 + 0.5);
                append(
                    &mut frame_mesh,
                    cuboid(
                        V3::new(0.03, w - 2.0 * inset, 0.04),
                        V3::new(back_x, 0.0, z),
                    ),
                );
            }
        }
        _ => {
            let panel = cuboid(
                V3::new(0.04, w - 2.0 * inset, back_h * 0.6),
                V3::new(back_x, 0.0, seat_h + back_h * 0.6),
            );
            parts.push(part(
                panel,
                fabric,
                random_pattern(rng, PATTERN_SCALE * 0.7),
                fabric_accent,
                1.0,
            ));
        }
    }
    if arms {
        for sy in [-1.0f32, 1.0] {
            append(
                &mut frame_mesh,
                cuboid(
                    V3::new(d - inset, 0.05, 0.03),
                    V3::new(0.0, sy * (w / 2.0 - inset), arm_z),
                ),
            );
        }
    }
    parts.push(plain_part(frame_mesh, frame, 0.3));
    let seat = cuboid(
        V3::new(d, w, seat_t),
        V3::new(0.0, 0.0, seat_h - seat_t / 2.0),
    );
    parts.push(part(
        seat,
        fabric,
        random_pattern(rng, PATTERN_SCALE * 0.7),
        fabric_accent,
        0.8,
    ));
    parts
}

/// Appends `other` to `mesh` (decal regions and wrap of `mesh` are kept).
fn append(mesh: &mut Mesh, other: Mesh) {
    let base = mesh.vertices.len() as u32;
    mesh.vertices.extend(other.vertices);
    mesh.triangles
        .extend(other.triangles.into_iter().map(|t| t.map(|i| i + base)));
    mesh.decal_regions.extend(other.decal_regions);
}

fn toy_car(rng: &mut impl Rng) -> Vec<Part> {
    let len = rng.gen_range(0.9..1.1);
    let wid = rng.gen_range(0.4..0.5);
    let body_h = rng.gen_range(0.18..0.26);
    let wheel_r = rng.gen_range(0.1..0.14);
    let wheel_w = 0.08;
    let body_z = wheel_r * 0.9;
    let paint = vivid_colour(rng);
    let stripe = vivid_colour(rng);
    let body_pattern = match rng.gen_range(0..3) {
        0 => Pattern::StripesV {
            period: body_h * 2.0,
            duty: 0.15,
        },
        1 => Pattern::Plain,
        _ => random_pattern(rng, PATTERN_SCALE),
    };
    let body = cuboid(
        V3::new(len, wid, body_h),
        V3::new(0.0, 0.0, body_z + body_h / 2.0),
    );
    let cab_len = len * rng.gen_range(0.4..0.6);
    let cab_h = rng.gen_range(0.15..0.22);
    let cab_x = rng.gen_range(-0.15..0.05);
    let cab_w = wid * 0.88;
    let cabin = cuboid(
        V3::new(cab_len, cab_w, cab_h),
        V3::new(cab_x, 0.0, body_z + body_h + cab_h / 2.0),
    );
    let mut cabin_part = plain_part(cabin, if rng.gen_bool(0.6) { paint } else { stripe }, 0.3);
    // Windows: dark patches on the four sides of the cabin (faces +x, −x, +y, −y).
    let glass = random_colour(rng, (0.55, 0.65), (0.2, 0.5), (0.15, 0.35));
    for (face, (fu, fv)) in [
        (0usize, (cab_w, cab_h)),
        (1, (cab_w, cab_h)),
        (2, (cab_len, cab_h)),
        (3, (cab_len, cab_h)),
    ] {
        let u0 = face as f32 * super::mesh::BOX_FACE_STRIDE;
        cabin_part.material.decals.push(Decal {
            centre: [u0 + fu / 2.0, fv * 0.55],
            half: [fu * 0.42, fv * 0.32],
            shape: super::texture::DecalShape::Square,
            inner: super::texture::DecalInner::Solid,
            colours: [glass, glass],
        });
    }
    let mut body_part = part(body, paint, body_pattern, stripe, 1.0);
    // Headlights on the front (+x) face.
    let light = random_colour(rng, (0.1, 0.17), (0.0, 0.6), (0.9, 1.0));
    for s in [0.22f32, 0.78] {
        body_part.material.decals.push(Decal {
            centre: [wid * s, body_h * 0.6],
            half: [0.035, 0.035],
            shape: super::texture::DecalShape::Disc,
            inner: super::texture::DecalInner::Solid,
            colours: [light, light],
        });
    }
    let tyre = random_colour(rng, (0.0, 1.0), (0.0, 0.2), (0.08, 0.2));
    let hub = random_colour(rng, (0.0, 1.0), (0.0, 0.6), (0.6, 0.95));
    let mut wheels = Mesh::default();
    for sx in [-1.0f32, 1.0] {
        for sy in [-1.0f32, 1.0] {
            let x = sx * (len / 2.0 - wheel_r * 1.4);
            let y0 = if sy > 0.0 {
                wid / 2.0 + wheel_w * 0.8
            } else {
                -wid / 2.0 + wheel_w * 0.2
            };
            append(
                &mut wheels,
                cylinder(wheel_r, wheel_w, 24)
                    .transformed(rot_x(FRAC_PI_2), V3::new(x, y0, wheel_r)),
            );
        }
    }
    let mut wheel_part = plain_part(wheels, tyre, 0.0);
    wheel_part.material = Material {
        pattern: Pattern::Dots {
            period: wheel_r * 2.2,
            radius: 0.22,
        },
        accent: hub,
        ..wheel_part.material
    };
    let mut parts = vec![body_part, cabin_part, wheel_part];
    if rng.gen_bool(0.4) {
        let spoiler = cuboid(
            V3::new(0.06, wid * 0.9, 0.025),
            V3::new(-len / 2.0 + 0.05, 0.0, body_z + body_h + 0.08),
        );
        let mut posts = cuboid(
            V3::new(0.03, 0.03, 0.08),
            V3::new(-len / 2.0 + 0.05, wid * 0.3, body_z + body_h + 0.04),
        );
        append(
            &mut posts,
            cuboid(
                V3::new(0.03, 0.03, 0.08),
                V3::new(-len / 2.0 + 0.05, -wid * 0.3, body_z + body_h + 0.04),
            ),
        );
        append(&mut posts, spoiler);
        parts.push(plain_part(posts, stripe, 0.0));
    }
    parts
}

fn vase(rng: &mut impl Rng) -> Vec<Part> {
    let h = rng.gen_range(0.8..1.1);
    let r0 = rng.gen_range(0.18..0.28);
    let bulge = rng.gen_range(0.2..0.6);
    let bulge_at = rng.gen_range(0.25..0.55);
    let neck = rng.gen_range(0.35..0.7);
    let lip = rng.gen_range(1.0..1.4);
    let wiggle = rng.gen_range(0.0..0.08);
    let freq = rng.gen_range(2.0..5.0);
    let radius = |t: f32| {
        let belly = 1.0 + bulge * (-((t - bulge_at) / 0.22).powi(2)).exp();
        let narrow = 1.0 - (1.0 - neck) * ((t - 0.55) / 0.35).clamp(0.0, 1.0);
        let flare = 1.0 + (lip - 1.0) * ((t - 0.85) / 0.15).clamp(0.0, 1.0);
        r0 * belly * narrow * flare * (1.0 + wiggle * (freq * TAU * t).sin())
    };
    const STEPS: usize = 28;
    let mut profile = vec![
        [0.0, 0.0],
        [radius(0.0) * 0.8, 0.0],
        [radius(0.0) * 0.8, 0.0],
    ];
    for i in 0..=STEPS {
        let t = i as f32 / STEPS as f32;
        profile.push([radius(t), t * h]);
    }
    let r_top = radius(1.0);
    profile.extend([
        [r_top, h],
        [r_top - 0.025, h],
        [r_top - 0.025, h],
        [r_top * 0.8, h - 0.12],
        [0.0, h - 0.14],
    ]);
    let r_mid = radius(0.5);
    let body = revolve(
        &profile,
        REVOLVE_SEGMENTS,
        Some((r_mid + 0.15 * h, r_mid + 0.8 * h)),
    );
    let ceramic_hues = [(0.0, 0.12), (0.5, 0.7), (0.25, 0.4)];
    let hue = ceramic_hues[rng.gen_range(0..ceramic_hues.len())];
    let base = random_colour(rng, hue, (0.2, 0.7), (0.5, 0.95));
    let accent = random_colour(rng, (0.0, 1.0), (0.3, 0.9), (0.2, 0.9));
    let pattern = match rng.gen_range(0..4) {
        0 => Pattern::StripesV {
            period: h * rng.gen_range(0.1..0.25),
            duty: rng.gen_range(0.15..0.4),
        },
        1 => Pattern::Diagonal {
            period_u: rng.gen_range(0.15..0.3),
            period_v: rng.gen_range(0.15..0.3),
            duty: 0.35,
        },
        _ => random_pattern(rng, PATTERN_SCALE),
    };
    vec![part(body, base, pattern, accent, 1.0)]
}

fn bent_tube(rng: &mut impl Rng) -> Vec<Part> {
    let r = rng.gen_range(0.06..0.1);
    let len = rng.gen_range(0.9..1.2);
    let amp = rng.gen_range(0.1..0.35);
    let waves = rng.gen_range(0.5..1.5);
    let phase = rng.gen_range(0.0..TAU);
    let lift = rng.gen_range(0.2..0.6);
    const STEPS: usize = 40;
    let path: Vec<V3> = (0..=STEPS)
        .map(|i| {
            let t = i as f32 / STEPS as f32;
            V3::new(
                len * (t - 0.5),
                amp * (PI * waves * t + phase).sin(),
                r + lift * (PI * t).sin().powi(2),
            )
        })
        .collect();
    let metal = random_colour(rng, (0.0, 1.0), (0.05, 0.8), (0.4, 0.9));
    let band = vivid_colour(rng);
    let pattern = if rng.gen_bool(0.5) {
        Pattern::StripesV {
            period: rng.gen_range(0.12..0.3),
            duty: rng.gen_range(0.1..0.3),
        }
    } else {
        Pattern::Plain
    };
    let body = tube(&path, r, TUBE_SEGMENTS);
    let fitting_colour = vivid_colour(rng);
    let fitting_r = r * rng.gen_range(1.2..1.45);
    let mut fittings = tube(&path[..3], fitting_r, TUBE_SEGMENTS);
    append(
        &mut fittings,
        tube(&path[STEPS - 2..], fitting_r, TUBE_SEGMENTS),
    );
    vec![
        part(body, metal, pattern, band, 1.0),
        plain_part(fittings, fitting_colour, 0.0),
    ]
}

fn ball(rng: &mut impl Rng) -> Vec<Part> {
    let r = rng.gen_range(0.35..0.45);
    let mesh = sphere(r, SPHERE_RINGS, REVOLVE_SEGMENTS).translated(V3::new(0.0, 0.0, r));
    let circumference = TAU * r;
    let base = vivid_colour(rng);
    let accent = vivid_colour(rng);
    let pattern = match rng.gen_range(0..5) {
        0 => Pattern::StripesU {
            period: circumference / rng.gen_range(3..=6) as f32,
            duty: 0.5,
        },
        1 => Pattern::StripesV {
            period: r * rng.gen_range(0.4..0.9),
            duty: 0.3,
        },
        2 => Pattern::Dots {
            period: r * rng.gen_range(0.5..0.8),
            radius: 0.3,
        },
        3 => Pattern::Checks {
            period_u: r * 0.6,
            period_v: r * 0.6,
        },
        _ => Pattern::Plain,
    };
    vec![part(mesh, base, pattern, accent, 1.0)]
}

fn lamp(rng: &mut impl Rng) -> Vec<Part> {
    let base_r = rng.gen_range(0.16..0.24);
    let base_h = rng.gen_range(0.04..0.08);
    let stem_h = rng.gen_range(0.5..0.75);
    let metal = random_colour(rng, (0.0, 1.0), (0.0, 0.5), (0.3, 0.9));
    let base = if rng.gen_bool(0.5) {
        cylinder(base_r, base_h, REVOLVE_SEGMENTS)
    } else {
        revolve(
            &[
                [0.0, 0.0],
                [base_r, 0.0],
                [base_r, 0.0],
                [base_r * 0.4, base_h * 1.6],
                [0.0, base_h * 1.6],
            ],
            REVOLVE_SEGMENTS,
            None,
        )
    };
    let bend = if rng.gen_bool(0.4) {
        rng.gen_range(0.08..0.18)
    } else {
        0.0
    };
    let stem_path: Vec<V3> = (0..=12)
        .map(|i| {
            let t = i as f32 / 12.0;
            V3::new(bend * (PI * t).sin(), 0.0, base_h + t * (stem_h - base_h))
        })
        .collect();
    let mut frame = base;
    append(
        &mut frame,
        tube(&stem_path, rng.gen_range(0.015..0.03), TUBE_SEGMENTS),
    );
    let (bottom_r, top_r) = (rng.gen_range(0.2..0.3), rng.gen_range(0.09..0.18));
    let shade_h = rng.gen_range(0.22..0.34);
    let z0 = stem_h - shade_h * 0.3;
    let shade = revolve(
        &[[bottom_r, z0], [top_r, z0 + shade_h]],
        REVOLVE_SEGMENTS,
        Some((0.03, shade_h - 0.03)),
    );
    let shade_colour = random_colour(rng, (0.0, 1.0), (0.05, 0.45), (0.75, 1.0));
    let shade_accent = vivid_colour(rng);
    let shade_pattern = if rng.gen_bool(0.5) {
        Pattern::Plain
    } else {
        random_pattern(rng, PATTERN_SCALE)
    };
    let bulb = sphere(0.05, 8, 12).translated(V3::new(0.0, 0.0, stem_h + 0.03));
    vec![
        plain_part(frame, metal, 0.0),
        part(shade, shade_colour, shade_pattern, shade_accent, 1.0),
        plain_part(bulb, [1.0, 0.97, 0.85], 0.0),
    ]
}

fn shoe(rng: &mut impl Rng) -> Vec<Part> {
    let len = rng.gen_range(0.9..1.1);
    let wid = rng.gen_range(0.32..0.4);
    let height = rng.gen_range(0.3..0.42);
    let sole_h = rng.gen_range(0.05..0.09);
    let half_w = wid / 2.0 * 0.95;
    // Upper: a half ellipsoid (unit-radius-width hemisphere, stretched).
    let profile: Vec<[f32; 2]> = [[0.0, 0.0]]
        .into_iter()
        .chain((0..=10).map(|i| {
            let a = i as f32 / 10.0 * FRAC_PI_2;
            [half_w * a.cos(), half_w * a.sin()]
        }))
        .collect();
    let stretch =
        nalgebra::Matrix3::from_diagonal(&V3::new(len / 2.0 * 0.95 / half_w, 1.0, height / half_w));
    let toe_drop = rng.gen_range(0.35..0.6);
    let upper = taper_height(
        revolve(
            &profile,
            REVOLVE_SEGMENTS,
            Some((0.02, FRAC_PI_2 * half_w * 0.8)),
        )
        .transformed(stretch, V3::zeros()),
        len / 2.0,
        toe_drop,
    )
    .translated(V3::new(0.0, 0.0, sole_h));
    let upper_colour = random_colour(rng, (0.0, 1.0), (0.0, 0.9), (0.3, 1.0));
    let accent = vivid_colour(rng);
    let pattern = if rng.gen_bool(0.5) {
        Pattern::Plain
    } else {
        random_pattern(rng, PATTERN_SCALE * 0.6)
    };
    let sole = cuboid(V3::new(len, wid, sole_h), V3::new(0.0, 0.0, sole_h / 2.0));
    let sole_colour = random_colour(rng, (0.0, 1.0), (0.0, 0.3), (0.1, 1.0));
    // Laces across the front half and a collar at the back.
    let n_laces = rng.gen_range(3..=6);
    let lace_colour = random_colour(rng, (0.0, 1.0), (0.0, 1.0), (0.2, 1.0));
    let mut laces = Mesh::default();
    for i in 0..n_laces {
        let x = len * (0.05 + 0.3 * i as f32 / n_laces as f32);
        let rel = (x / (len / 2.0 * 0.95)).min(0.99);
        let z = sole_h + height * (1.0 - rel * rel).sqrt() * taper_factor(x, len / 2.0, toe_drop)
            - 0.005;
        append(
            &mut laces,
            cuboid(V3::new(0.025, wid * 0.4, 0.025), V3::new(x, 0.0, z)),
        );
    }
    let collar =
        cylinder(wid * 0.3, 0.05, 24).translated(V3::new(-len * 0.15, 0.0, sole_h + height * 0.93));
    let collar_colour = random_colour(rng, (0.0, 1.0), (0.0, 0.3), (0.05, 0.3));
    vec![
        part(upper, upper_colour, pattern, accent, 1.0),
        plain_part(sole, sole_colour, 0.2),
        plain_part(laces, lace_colour, 0.0),
        plain_part(collar, collar_colour, 0.0),
    ]
}

/// Height scale of [`taper_height`] at `x`: 1 at the heel (`x = −half_len`),
/// `1 − drop` at the toe (`x = +half_len`).
fn taper_factor(x: f32, half_len: f32, drop: f32) -> f32 {
    1.0 - drop * ((x / half_len + 1.0) * 0.5).clamp(0.0, 1.0)
}

/// Scales heights by [`taper_factor`] of `x` (lower toe, higher heel),
/// transforming normals by the inverse transpose of the deformation's Jacobian.
fn taper_height(mut mesh: Mesh, half_len: f32, drop: f32) -> Mesh {
    for v in &mut mesh.vertices {
        let s = taper_factor(v.p.x, half_len, drop);
        let ds = if v.p.x.abs() < half_len {
            -drop * 0.5 / half_len
        } else {
            0.0
        };
        // p' = (x, y, s(x) z): J = [[1,0,0],[0,1,0],[z s', 0, s]];
        // J⁻ᵀ n = (n_x − z s' n_z / s, n_y, n_z / s).
        let n = V3::new(v.n.x - v.p.z * ds * v.n.z / s, v.n.y, v.n.z / s);
        v.n = n.try_normalize(1e-12).unwrap_or(v.n);
        v.p.z *= s;
    }
    mesh
}

/// Adds `count` decals of typical half-size `size` (scene units) to the
/// parts, placed in their decal regions with probability ∝ region area ×
/// part weight.
pub fn add_decals(parts: &mut [Part], rng: &mut impl Rng, count: usize, size: f32) {
    let slots: Vec<(usize, usize, f32)> = parts
        .iter()
        .enumerate()
        .flat_map(|(p, part)| {
            part.mesh
                .decal_regions
                .iter()
                .enumerate()
                .map(move |(r, rect)| (p, r, rect.area().sqrt() * part.decal_weight))
        })
        .filter(|s| s.2 > 0.0)
        .collect();
    let total: f32 = slots.iter().map(|s| s.2).sum();
    if total <= 0.0 {
        return;
    }
    for _ in 0..count {
        let mut x = rng.gen_range(0.0..total);
        let &(p, r, _) = slots
            .iter()
            .find(|s| {
                x -= s.2;
                x < 0.0
            })
            .unwrap_or(&slots[slots.len() - 1]);
        let rect = parts[p].mesh.decal_regions[r];
        let s = size * rng.gen_range(0.7..1.3);
        let aspect = rng.gen_range(0.7..1.4);
        let hu = (s * aspect).min(0.45 * (rect.max[0] - rect.min[0]));
        let hv = (s / aspect).min(0.45 * (rect.max[1] - rect.min[1]));
        let centre = [
            rng.gen_range(rect.min[0] + hu..=rect.max[0] - hu),
            rng.gen_range(rect.min[1] + hv..=rect.max[1] - hv),
        ];
        let (c1, c2) = contrasting_pair(rng);
        parts[p].material.decals.push(Decal {
            centre,
            half: [hu, hv],
            shape: Decal::random_shape(rng),
            inner: Decal::random_inner(rng),
            colours: [c1, c2],
        });
    }
}

/// Two vivid colours whose brightness differs clearly.
fn contrasting_pair(rng: &mut impl Rng) -> (Rgb, Rgb) {
    let light = random_colour(rng, (0.0, 1.0), (0.3, 1.0), (0.85, 1.0));
    let dark = random_colour(rng, (0.0, 1.0), (0.5, 1.0), (0.1, 0.45));
    if rng.gen_bool(0.5) {
        (light, dark)
    } else {
        (dark, light)
    }
}

/// Turns a copy of an instance into a near-duplicate: one decal gets a new
/// content and colours, or (when the instance has no decal of its own
/// beyond fixed ones, or by chance) one patterned part gets a new accent colour.
pub fn near_duplicate(parts: &mut [Part], rng: &mut impl Rng) {
    let decals: Vec<(usize, usize)> = parts
        .iter()
        .enumerate()
        .filter(|(_, p)| p.decal_weight > 0.0)
        .flat_map(|(i, p)| (0..p.material.decals.len()).map(move |d| (i, d)))
        .collect();
    let patterned: Vec<usize> = (0..parts.len())
        .filter(|&i| parts[i].material.pattern != Pattern::Plain)
        .collect();
    if !decals.is_empty() && (patterned.is_empty() || rng.gen_bool(0.7)) {
        let (p, d) = decals[rng.gen_range(0..decals.len())];
        let decal = &mut parts[p].material.decals[d];
        let (c1, c2) = contrasting_pair(rng);
        decal.colours = [c1, c2];
        decal.inner = Decal::random_inner(rng);
    } else if !patterned.is_empty() {
        let p = patterned[rng.gen_range(0..patterned.len())];
        parts[p].material.accent = vivid_colour(rng);
    } else if let Some(first) = parts.first_mut() {
        first.material.base = vivid_colour(rng);
    }
}
