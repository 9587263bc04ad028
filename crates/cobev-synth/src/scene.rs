//! One frame's world: the road of its intersection, the lighting, the objects, and ray queries
//! against all of it.

use cobev_data::frames::Vec3;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::objects::SceneObject;
use crate::raycast::{ground_hit, BoxHit, Obb};
use crate::road::{RoadLayout, Surface};

/// Sun and sky of an intersection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    /// Unit vector towards the sun (ego frame, z > 0).
    pub sun: [f64; 3],
    /// Share of light that is not direct sunlight, in (0, 1).
    pub ambient: f32,
    pub sky_zenith: [f32; 3],
    pub sky_horizon: [f32; 3],
    /// Distance (m) over which the atmosphere takes 63 % of the contrast away.
    pub haze_distance: f64,
}

impl Lighting {
    pub fn sample<R: Rng>(rng: &mut R) -> Self {
        let elev = rng.gen_range(25f64..65.0).to_radians();
        let az = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
        let overcast = rng.gen_range(0.0f32..0.5);
        Lighting {
            sun: [elev.cos() * az.cos(), elev.cos() * az.sin(), elev.sin()],
            ambient: 0.35 + 0.3 * overcast,
            sky_zenith: [0.35 + 0.3 * overcast, 0.55 + 0.2 * overcast, 0.85],
            sky_horizon: [0.78, 0.82, 0.86],
            haze_distance: rng.gen_range(350.0..900.0),
        }
    }

    pub fn sun(&self) -> Vec3 {
        Vec3::from(self.sun)
    }

    /// Light falling on a surface with unit normal `n` (1 = full sun on a face turned to it).
    pub fn irradiance(&self, n: &Vec3) -> f32 {
        let direct = n.dot(&self.sun()).max(0.0) as f32;
        let sky = 0.5 + 0.5 * n.z as f32; // faces turned up see more sky
        self.ambient * (0.75 + 0.25 * sky) + (1.0 - self.ambient) * direct
    }

    /// Sky colour for a ray direction.
    pub fn sky(&self, d: &Vec3) -> [f32; 3] {
        let e = (d.z / d.norm()).max(0.0) as f32;
        let t = (e / 0.5).min(1.0).sqrt();
        mix(self.sky_horizon, self.sky_zenith, t)
    }

    /// Applies aerial perspective to a colour seen at distance `dist`.
    pub fn haze(&self, c: [f32; 3], dist: f64) -> [f32; 3] {
        let f = 1.0 - (-dist / self.haze_distance).exp() as f32;
        mix(c, self.sky_horizon, f)
    }
}

pub fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Integer hash → [0, 1).
pub fn hash01(x: i64, y: i64, seed: u64) -> f32 {
    let mut h = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    h = h.wrapping_mul(0xC4CE_B9FE_1A85_EC53);
    h ^= h >> 33;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth value noise in [0, 1) with cells of `cell` metres.
pub fn value_noise(x: f64, y: f64, cell: f64, seed: u64) -> f32 {
    let (u, v) = (x / cell, y / cell);
    let (i, j) = (u.floor(), v.floor());
    let (fx, fy) = ((u - i) as f32, (v - j) as f32);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (i, j) = (i as i64, j as i64);
    let a = hash01(i, j, seed);
    let b = hash01(i + 1, j, seed);
    let c = hash01(i, j + 1, seed);
    let d = hash01(i + 1, j + 1, seed);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

/// Albedo of the ground at (x, y): the surface colour with grain and wear.
pub fn ground_albedo(road: &RoadLayout, x: f64, y: f64, seed: u64) -> ([f32; 3], Surface) {
    let s = road.surface(x, y);
    let base = s.color();
    let fine = value_noise(x, y, 0.12, seed) - 0.5;
    let coarse = value_noise(x, y, 3.0, seed ^ 0x55) - 0.5;
    let amp = match s {
        Surface::Grass => (0.35, 0.35),
        Surface::Asphalt => (0.16, 0.22),
        Surface::WhitePaint | Surface::YellowPaint => (0.10, 0.18),
        _ => (0.12, 0.12),
    };
    let f = 1.0 + amp.0 * fine + amp.1 * coarse;
    (base.map(|c| (c * f).clamp(0.0, 1.0)), s)
}

/// What a ray hits first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hit {
    Ground {
        t: f64,
        point: Vec3,
    },
    /// `index` is the position in [`Scene::parts`].
    Object {
        t: f64,
        index: usize,
        object: usize,
        part: usize,
        hit: BoxHit,
    },
    Nothing,
}

/// A frame: road, lighting and objects, with the objects' parts prepared for ray tests.
#[derive(Debug, Clone)]
pub struct Scene {
    pub road: RoadLayout,
    pub lighting: Lighting,
    pub objects: Vec<SceneObject>,
    /// Seed of the ground texture (fixed per intersection).
    pub texture_seed: u64,
    /// (object index, part index, box) for every part.
    pub parts: Vec<(usize, usize, Obb)>,
}

impl Scene {
    pub fn new(
        road: RoadLayout,
        lighting: Lighting,
        objects: Vec<SceneObject>,
        texture_seed: u64,
    ) -> Self {
        let parts = objects
            .iter()
            .enumerate()
            .flat_map(|(i, o)| {
                o.parts
                    .iter()
                    .enumerate()
                    .map(move |(k, p)| (i, k, Obb::new(&p.ebox)))
            })
            .collect();
        Scene {
            road,
            lighting,
            objects,
            texture_seed,
            parts,
        }
    }

    /// First thing hit by `o + t·d` within `t_max` (t in units of `d`).
    pub fn cast(&self, o: &Vec3, d: &Vec3, t_max: f64) -> Hit {
        let mut best = Hit::Nothing;
        let mut best_t = t_max;
        if let Some(t) = ground_hit(o, d) {
            if t < best_t {
                best_t = t;
                best = Hit::Ground {
                    t,
                    point: o + d * t,
                };
            }
        }
        for (index, &(object, part, ref obb)) in self.parts.iter().enumerate() {
            if let Some(h) = obb.hit(o, d, 1e-9) {
                if h.t < best_t {
                    best_t = h.t;
                    best = Hit::Object {
                        t: h.t,
                        index,
                        object,
                        part,
                        hit: h,
                    };
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_deterministic_and_bounded() {
        for i in 0..1000 {
            let (x, y) = (i as f64 * 0.37 - 100.0, i as f64 * 0.11);
            let v = value_noise(x, y, 0.5, 7);
            assert!((0.0..1.0).contains(&v));
            assert_eq!(v, value_noise(x, y, 0.5, 7));
        }
        assert_ne!(hash01(1, 2, 3), hash01(1, 2, 4));
    }

    #[test]
    fn lighting_terms() {
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(2);
        let l = Lighting::sample(&mut rng);
        assert!((l.sun().norm() - 1.0).abs() < 1e-12 && l.sun[2] > 0.0);
        let sun_face = l.irradiance(&l.sun());
        let away = l.irradiance(&-l.sun());
        assert!(sun_face > away && away > 0.0);
        assert_eq!(l.haze([0.0; 3], 0.0), [0.0; 3]);
        let far = l.haze([0.0; 3], 1e6);
        assert!((far[0] - l.sky_horizon[0]).abs() < 1e-6);
    }
}
