//! Procedural surface textures evaluated in surface coordinates `(u, v)`
//! (scene units, see [`super::mesh`]), so that they stay attached to the
//! surface across views: a base pattern (stripes, checks, dots) plus decals
//! (small patterned patches: glyphs, rings, crosses, stripes).
//!
//! Colours are RGB in `[0, 1]` (written to the image as sRGB values).

use rand::Rng;

/// RGB colour, components in `[0, 1]`.
pub type Rgb = [f32; 3];

/// Converts HSV (`h` in turns, `s`, `v` in `[0, 1]`) to RGB.
pub fn hsv(h: f32, s: f32, v: f32) -> Rgb {
    let h6 = h.rem_euclid(1.0) * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h6 % 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

/// A random colour with hue in `hue` (turns) and saturation/value ranges.
pub fn random_colour(rng: &mut impl Rng, hue: (f32, f32), sat: (f32, f32), val: (f32, f32)) -> Rgb {
    hsv(
        rng.gen_range(hue.0..=hue.1),
        rng.gen_range(sat.0..=sat.1),
        rng.gen_range(val.0..=val.1),
    )
}

/// A random, fully saturated-ish colour of any hue.
pub fn vivid_colour(rng: &mut impl Rng) -> Rgb {
    random_colour(rng, (0.0, 1.0), (0.55, 1.0), (0.45, 1.0))
}

/// Base pattern of a material. Periods are in scene units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    /// Uniform base colour.
    Plain,
    /// Stripes across `u` (bands of constant `u`).
    StripesU {
        /// Period along `u`.
        period: f32,
        /// Fraction of each period in the accent colour.
        duty: f32,
    },
    /// Stripes across `v` (bands of constant `v`).
    StripesV {
        /// Period along `v`.
        period: f32,
        /// Fraction of each period in the accent colour.
        duty: f32,
    },
    /// Diagonal stripes: bands of constant `u/period_u + v/period_v`.
    Diagonal {
        /// Period along `u`.
        period_u: f32,
        /// Period along `v`.
        period_v: f32,
        /// Fraction of each period in the accent colour.
        duty: f32,
    },
    /// Checkerboard.
    Checks {
        /// Cell size along `u`.
        period_u: f32,
        /// Cell size along `v`.
        period_v: f32,
    },
    /// Dots on a grid (every other row offset by half a period).
    Dots {
        /// Grid period along `u` and `v`.
        period: f32,
        /// Dot radius as a fraction of the period.
        radius: f32,
    },
}

/// Outline of a decal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecalShape {
    /// `|x|, |y| ≤ 1`.
    Square,
    /// `x² + y² ≤ 1`.
    Disc,
    /// `|x| + |y| ≤ 1`.
    Diamond,
}

/// Content of a decal, in its local square `[-1, 1]²`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecalInner {
    /// One colour.
    Solid,
    /// `n` stripes.
    Stripes(u8),
    /// `n × n` checks.
    Checks(u8),
    /// Outer colour with an inner disc.
    Ring,
    /// A cross of the second colour.
    Cross,
    /// A 4 × 4 bit glyph (bit `4·row + col` set = second colour).
    Glyph(u16),
}

/// A small patterned patch on a surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decal {
    /// Centre `(u, v)`.
    pub centre: [f32; 2],
    /// Half extents `(u, v)`.
    pub half: [f32; 2],
    /// Outline.
    pub shape: DecalShape,
    /// Content.
    pub inner: DecalInner,
    /// First and second colour.
    pub colours: [Rgb; 2],
}

impl Decal {
    /// A random decal content (glyphs most often: they carry the most detail).
    pub fn random_inner(rng: &mut impl Rng) -> DecalInner {
        match rng.gen_range(0..10) {
            0 => DecalInner::Solid,
            1 => DecalInner::Stripes(rng.gen_range(2..=5)),
            2 => DecalInner::Checks(rng.gen_range(2..=4)),
            3 => DecalInner::Ring,
            4 => DecalInner::Cross,
            _ => DecalInner::Glyph(rng.gen_range(1..u16::MAX)),
        }
    }

    /// A random outline.
    pub fn random_shape(rng: &mut impl Rng) -> DecalShape {
        match rng.gen_range(0..3) {
            0 => DecalShape::Square,
            1 => DecalShape::Disc,
            _ => DecalShape::Diamond,
        }
    }

    /// Colour at `(u, v)`, or `None` outside the decal. `u_wrap` is the
    /// period of `u` of the surface, if it wraps.
    pub fn eval(&self, u: f32, v: f32, u_wrap: Option<f32>) -> Option<Rgb> {
        // Cheap rejection first: this runs for every pixel and decal.
        let y = (v - self.centre[1]) / self.half[1];
        if y.abs() > 1.0 {
            return None;
        }
        let mut du = u - self.centre[0];
        if let Some(w) = u_wrap {
            // u and the centre both lie in one period, so one shift suffices.
            if du > 0.5 * w {
                du -= w;
            } else if du < -0.5 * w {
                du += w;
            }
        }
        let x = du / self.half[0];
        let inside = match self.shape {
            DecalShape::Square => x.abs() <= 1.0 && y.abs() <= 1.0,
            DecalShape::Disc => x * x + y * y <= 1.0,
            DecalShape::Diamond => x.abs() + y.abs() <= 1.0,
        };
        if !inside {
            return None;
        }
        let second = match self.inner {
            DecalInner::Solid => false,
            DecalInner::Stripes(n) => (((x + 1.0) * 0.5 * n as f32) as i32) % 2 == 1,
            DecalInner::Checks(n) => {
                let cx = ((x + 1.0) * 0.5 * n as f32) as i32;
                let cy = ((y + 1.0) * 0.5 * n as f32) as i32;
                (cx + cy) % 2 == 1
            }
            DecalInner::Ring => x * x + y * y < 0.3,
            DecalInner::Cross => x.abs() < 0.3 || y.abs() < 0.3,
            DecalInner::Glyph(bits) => {
                let col = (((x + 1.0) * 2.0) as u32).min(3);
                let row = (((1.0 - y) * 2.0) as u32).min(3);
                bits >> (4 * row + col) & 1 == 1
            }
        };
        Some(self.colours[second as usize])
    }
}

/// Surface appearance: base pattern, decals, optional grain and fog.
#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    /// Base colour.
    pub base: Rgb,
    /// Pattern colour.
    pub accent: Rgb,
    /// Base pattern.
    pub pattern: Pattern,
    /// Decals, drawn in order over the pattern.
    pub decals: Vec<Decal>,
    /// Period of `u` on wrapped surfaces (patterns snap to it).
    pub u_wrap: Option<f32>,
    /// Amplitude of blocky value noise on the albedo (0 = none).
    pub grain: f32,
    /// Cell size of the grain, scene units.
    pub grain_cell: f32,
    /// Distance fog applies to this material (ground, clutter).
    pub fog: bool,
    /// Contact shadow: `(u, v)` centre and radius (ground only).
    pub shadow: Option<([f32; 2], f32)>,
}

/// Darkest albedo factor inside a contact shadow.
const SHADOW_STRENGTH: f32 = 0.55;

impl Material {
    /// A plain material of colour `base`.
    pub fn plain(base: Rgb) -> Self {
        Self {
            base,
            accent: base,
            pattern: Pattern::Plain,
            decals: Vec::new(),
            u_wrap: None,
            grain: 0.0,
            grain_cell: 1.0,
            fog: false,
            shadow: None,
        }
    }

    /// Sets the pattern, snapping `u` periods to the surface's wrap (an
    /// integer number of periods around) so there is no seam.
    pub fn with_pattern(mut self, pattern: Pattern, accent: Rgb) -> Self {
        let snap = |p: f32| match self.u_wrap {
            Some(w) => w / (w / p).round().max(1.0),
            None => p,
        };
        self.pattern = match pattern {
            Pattern::StripesU { period, duty } => Pattern::StripesU {
                period: snap(period),
                duty,
            },
            Pattern::Diagonal {
                period_u,
                period_v,
                duty,
            } => Pattern::Diagonal {
                period_u: snap(period_u),
                period_v,
                duty,
            },
            Pattern::Checks { period_u, period_v } => Pattern::Checks {
                period_u: snap(2.0 * period_u) / 2.0,
                period_v,
            },
            Pattern::Dots { period, radius } => Pattern::Dots {
                period: snap(2.0 * period) / 2.0,
                radius,
            },
            p => p,
        };
        self.accent = accent;
        self
    }

    /// Albedo at surface coordinate `(u, v)`, unfiltered.
    pub fn albedo(&self, u: f32, v: f32) -> Rgb {
        self.albedo_filtered(u, v, 0.0)
    }

    /// Albedo at `(u, v)` seen with a pixel footprint of `footprint` scene
    /// units: patterns (and grain) finer than the footprint fade to their
    /// mean colour instead of aliasing into moiré.
    pub fn albedo_filtered(&self, u: f32, v: f32, footprint: f32) -> Rgb {
        for d in self.decals.iter().rev() {
            if let Some(c) = d.eval(u, v, self.u_wrap) {
                return c;
            }
        }
        let (accent, period, coverage) = match self.pattern {
            Pattern::Plain => (false, f32::INFINITY, 0.0),
            Pattern::StripesU { period, duty } => {
                ((u / period).rem_euclid(1.0) < duty, period, duty)
            }
            Pattern::StripesV { period, duty } => {
                ((v / period).rem_euclid(1.0) < duty, period, duty)
            }
            Pattern::Diagonal {
                period_u,
                period_v,
                duty,
            } => (
                (u / period_u + v / period_v).rem_euclid(1.0) < duty,
                period_u.min(period_v),
                duty,
            ),
            Pattern::Checks { period_u, period_v } => (
                ((u / period_u).floor() as i64 + (v / period_v).floor() as i64).rem_euclid(2) == 1,
                period_u.min(period_v),
                0.5,
            ),
            Pattern::Dots { period, radius } => {
                let row = (v / period).floor();
                let shift = if (row as i64).rem_euclid(2) == 1 {
                    0.5
                } else {
                    0.0
                };
                let fu = (u / period + shift).rem_euclid(1.0) - 0.5;
                let fv = (v / period).rem_euclid(1.0) - 0.5;
                (
                    fu * fu + fv * fv < radius * radius,
                    period,
                    std::f32::consts::PI * radius * radius,
                )
            }
        };
        let mut c = if accent { self.accent } else { self.base };
        let blur = fade(footprint / period);
        if blur > 0.0 {
            let mean = [0, 1, 2].map(|i| self.base[i] + (self.accent[i] - self.base[i]) * coverage);
            c = [0, 1, 2].map(|i| c[i] + (mean[i] - c[i]) * blur);
        }
        if self.grain > 0.0 {
            let n = value_noise(u / self.grain_cell, v / self.grain_cell);
            let f = 1.0 + self.grain * (1.0 - fade(footprint / self.grain_cell)) * (n - 0.5);
            c = c.map(|x| x * f);
        }
        if let Some((centre, radius)) = self.shadow {
            let d2 = ((u - centre[0]).powi(2) + (v - centre[1]).powi(2)) / (radius * radius);
            let f = 1.0 - SHADOW_STRENGTH * (-d2).exp();
            c = c.map(|x| x * f);
        }
        c
    }
}

/// Footprint-to-period ratio where a pattern starts to fade, and where it
/// has faded completely to its mean colour.
const FADE_RANGE: (f32, f32) = (0.25, 0.8);

/// 0 while a pattern of the given footprint/period ratio is resolved, rising to 1.
fn fade(ratio: f32) -> f32 {
    ((ratio - FADE_RANGE.0) / (FADE_RANGE.1 - FADE_RANGE.0)).clamp(0.0, 1.0)
}

/// Hash of an integer lattice point to `[0, 1)`.
fn lattice_hash(x: i64, y: i64) -> f32 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= h >> 29;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 32;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Bilinear value noise in `[0, 1)` on the unit lattice.
pub fn value_noise(x: f32, y: f32) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = lattice_hash(ix, iy);
    let b = lattice_hash(ix + 1, iy);
    let c = lattice_hash(ix, iy + 1);
    let d = lattice_hash(ix + 1, iy + 1);
    (a + (b - a) * sx) + ((c + (d - c) * sx) - (a + (b - a) * sx)) * sy
}

/// A random base pattern with periods scaled by `scale` (scene units).
pub fn random_pattern(rng: &mut impl Rng, scale: f32) -> Pattern {
    match rng.gen_range(0..6) {
        0 => Pattern::Plain,
        1 => Pattern::StripesU {
            period: scale * rng.gen_range(0.6..1.6),
            duty: rng.gen_range(0.2..0.5),
        },
        2 => Pattern::StripesV {
            period: scale * rng.gen_range(0.6..1.6),
            duty: rng.gen_range(0.2..0.5),
        },
        3 => Pattern::Diagonal {
            period_u: scale * rng.gen_range(1.0..2.5),
            period_v: scale * rng.gen_range(1.0..2.5),
            duty: rng.gen_range(0.3..0.5),
        },
        4 => Pattern::Checks {
            period_u: scale * rng.gen_range(0.5..1.0),
            period_v: scale * rng.gen_range(0.5..1.0),
        },
        _ => Pattern::Dots {
            period: scale * rng.gen_range(0.6..1.2),
            radius: rng.gen_range(0.18..0.35),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snapped_stripes_have_no_seam() {
        let m = Material {
            u_wrap: Some(1.0),
            ..Material::plain([0.0; 3])
        }
        .with_pattern(
            Pattern::StripesU {
                period: 0.3,
                duty: 0.5,
            },
            [1.0; 3],
        );
        assert_eq!(m.albedo(0.01, 0.0), m.albedo(1.01, 0.0));
    }

    #[test]
    fn decal_wraps_around_seam() {
        let d = Decal {
            centre: [0.0, 0.0],
            half: [0.1, 0.1],
            shape: DecalShape::Square,
            inner: DecalInner::Solid,
            colours: [[1.0, 0.0, 0.0]; 2],
        };
        assert!(d.eval(0.95, 0.0, Some(1.0)).is_some());
        assert!(d.eval(0.5, 0.0, Some(1.0)).is_none());
    }
}
