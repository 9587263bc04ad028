//! Road users: classes with real-world size statistics, their shape as a few stacked cuboids
//! (the label box is the cuboid enclosing them), and their placement on lanes, bike paths,
//! sidewalks and zebra crossings without overlaps in BEV.

use cobev_data::frames::{rot_z, EgoBox, Vec3};
use rand::Rng;
use rand_distr::{Distribution, Exp, Normal};

use crate::road::{Lane, RoadLayout};

/// The classes the generator draws, named as DAIR-V2X-I's `type` field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ObjectClass {
    Car,
    Van,
    Truck,
    Bus,
    Pedestrian,
    Cyclist,
}

impl ObjectClass {
    pub const ALL: [ObjectClass; 6] = [
        ObjectClass::Car,
        ObjectClass::Van,
        ObjectClass::Truck,
        ObjectClass::Bus,
        ObjectClass::Pedestrian,
        ObjectClass::Cyclist,
    ];

    /// DAIR-V2X-I `type` string.
    pub fn dair_name(self) -> &'static str {
        match self {
            ObjectClass::Car => "Car",
            ObjectClass::Van => "Van",
            ObjectClass::Truck => "Truck",
            ObjectClass::Bus => "Bus",
            ObjectClass::Pedestrian => "Pedestrian",
            ObjectClass::Cyclist => "Cyclist",
        }
    }

    /// Mean and standard deviation of (l, w, h) in metres (typical values of urban traffic,
    /// close to the DAIR-V2X-I class means).
    pub fn size_stats(self) -> ([f64; 3], [f64; 3]) {
        match self {
            ObjectClass::Car => ([4.5, 1.85, 1.5], [0.35, 0.1, 0.08]),
            ObjectClass::Van => ([5.0, 2.0, 2.1], [0.3, 0.08, 0.12]),
            ObjectClass::Truck => ([8.5, 2.5, 3.3], [1.5, 0.1, 0.3]),
            ObjectClass::Bus => ([11.5, 2.55, 3.2], [1.0, 0.05, 0.1]),
            ObjectClass::Pedestrian => ([0.55, 0.6, 1.7], [0.08, 0.08, 0.1]),
            ObjectClass::Cyclist => ([1.75, 0.65, 1.7], [0.1, 0.06, 0.08]),
        }
    }

    /// Samples (l, w, h): normal around the means, clamped to ±2.5 σ.
    pub fn sample_size<R: Rng>(self, rng: &mut R) -> [f64; 3] {
        let (m, s) = self.size_stats();
        let mut out = [0.0; 3];
        for k in 0..3 {
            let z: f64 = Normal::new(0.0, 1.0).unwrap().sample(rng);
            out[k] = m[k] + s[k] * z.clamp(-2.5, 2.5);
        }
        out
    }
}

/// Which colour of the object a part takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Body,
    Cargo,
    Glass,
    Dark,
    Skin,
    Shirt,
    Pants,
}

/// A part's extent as fractions of the label box: x ∈ [−½, ½] along the heading, y ∈ [−½, ½]
/// to the left, z ∈ [0, 1] up from the bottom; plus an optional band (fractions of the part's
/// own height) painted on its vertical faces, e.g. windows.
struct PartSpec {
    x: (f64, f64),
    y: (f64, f64),
    z: (f64, f64),
    role: Role,
    band: Option<(f64, f64, Role)>,
}

const fn part(x: (f64, f64), y: (f64, f64), z: (f64, f64), role: Role) -> PartSpec {
    PartSpec {
        x,
        y,
        z,
        role,
        band: None,
    }
}

const fn banded(
    x: (f64, f64),
    y: (f64, f64),
    z: (f64, f64),
    role: Role,
    band: (f64, f64, Role),
) -> PartSpec {
    PartSpec {
        x,
        y,
        z,
        role,
        band: Some(band),
    }
}

const FULL: (f64, f64) = (-0.5, 0.5);

// Every class reaches each face of its label box with at least one part, so the label box is
// exactly the enclosing cuboid, and the box centre (0, 0, ½) lies inside a part.
const CAR: [PartSpec; 3] = [
    part((-0.42, 0.42), (-0.46, 0.46), (0.0, 0.12), Role::Dark),
    part(FULL, FULL, (0.12, 0.55), Role::Body),
    banded(
        (-0.33, 0.2),
        (-0.44, 0.44),
        (0.55, 1.0),
        Role::Body,
        (0.05, 0.85, Role::Glass),
    ),
];
const VAN: [PartSpec; 3] = [
    part((-0.42, 0.42), (-0.46, 0.46), (0.0, 0.12), Role::Dark),
    part(FULL, FULL, (0.12, 0.5), Role::Body),
    banded(
        (-0.5, 0.32),
        (-0.48, 0.48),
        (0.5, 1.0),
        Role::Body,
        (0.15, 0.6, Role::Glass),
    ),
];
const TRUCK: [PartSpec; 3] = [
    part(FULL, (-0.45, 0.45), (0.0, 0.22), Role::Dark),
    banded(
        (0.28, 0.5),
        (-0.47, 0.47),
        (0.22, 0.78),
        Role::Body,
        (0.45, 0.85, Role::Glass),
    ),
    part((-0.5, 0.25), FULL, (0.22, 1.0), Role::Cargo),
];
const BUS: [PartSpec; 2] = [
    part((-0.48, 0.48), (-0.47, 0.47), (0.0, 0.1), Role::Dark),
    banded(FULL, FULL, (0.1, 1.0), Role::Body, (0.42, 0.8, Role::Glass)),
];
const PEDESTRIAN: [PartSpec; 3] = [
    part((-0.3, 0.3), (-0.32, 0.32), (0.0, 0.47), Role::Pants),
    part(FULL, FULL, (0.47, 0.84), Role::Shirt),
    part((-0.3, 0.3), (-0.27, 0.27), (0.86, 1.0), Role::Skin),
];
const CYCLIST: [PartSpec; 3] = [
    part(FULL, (-0.12, 0.12), (0.0, 0.56), Role::Body),
    part((-0.22, 0.18), FULL, (0.5, 0.84), Role::Shirt),
    part((-0.12, 0.1), (-0.25, 0.25), (0.86, 1.0), Role::Skin),
];

fn specs(c: ObjectClass) -> &'static [PartSpec] {
    match c {
        ObjectClass::Car => &CAR,
        ObjectClass::Van => &VAN,
        ObjectClass::Truck => &TRUCK,
        ObjectClass::Bus => &BUS,
        ObjectClass::Pedestrian => &PEDESTRIAN,
        ObjectClass::Cyclist => &CYCLIST,
    }
}

/// A window-like band on a part's vertical faces: heights as fractions of the part's height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Band {
    pub lo: f64,
    pub hi: f64,
    pub color: [f32; 3],
    pub reflectivity: f32,
}

/// One cuboid of an object, in the ego frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    pub ebox: EgoBox,
    pub color: [f32; 3],
    pub reflectivity: f32,
    pub band: Option<Band>,
}

/// A road user: its label box (enclosing all parts) and the parts that are rendered.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneObject {
    pub class: ObjectClass,
    pub ebox: EgoBox,
    pub parts: Vec<Part>,
}

const PAINT: [[f32; 3]; 10] = [
    [0.85, 0.86, 0.87], // white
    [0.62, 0.64, 0.67], // silver
    [0.07, 0.07, 0.08], // black
    [0.38, 0.39, 0.41], // grey
    [0.62, 0.08, 0.07], // red
    [0.10, 0.20, 0.50], // blue
    [0.12, 0.30, 0.18], // green
    [0.72, 0.64, 0.48], // beige
    [0.80, 0.55, 0.10], // orange
    [0.30, 0.14, 0.10], // brown
];
const BUS_PAINT: [[f32; 3]; 4] = [
    [0.85, 0.70, 0.10],
    [0.15, 0.50, 0.25],
    [0.85, 0.86, 0.87],
    [0.70, 0.12, 0.10],
];
const CLOTH: [[f32; 3]; 8] = [
    [0.75, 0.10, 0.10],
    [0.10, 0.25, 0.70],
    [0.90, 0.90, 0.88],
    [0.08, 0.08, 0.10],
    [0.85, 0.70, 0.15],
    [0.20, 0.55, 0.30],
    [0.55, 0.25, 0.60],
    [0.95, 0.50, 0.15],
];
const SKIN: [[f32; 3]; 3] = [[0.86, 0.68, 0.55], [0.65, 0.47, 0.35], [0.42, 0.29, 0.20]];

fn pick<R: Rng>(rng: &mut R, from: &[[f32; 3]]) -> [f32; 3] {
    let c = from[rng.gen_range(0..from.len())];
    // ±6 % brightness so that identical paints still differ.
    let f = rng.gen_range(0.94..1.06f32);
    c.map(|v| (v * f).min(1.0))
}

fn reflectivity(role: Role) -> f32 {
    match role {
        Role::Body | Role::Cargo => 0.45,
        Role::Glass => 0.05,
        Role::Dark => 0.1,
        Role::Skin => 0.3,
        Role::Shirt | Role::Pants => 0.25,
    }
}

impl SceneObject {
    /// Builds an object of `class` with label box `ebox`, sampling its colours.
    pub fn new<R: Rng>(rng: &mut R, class: ObjectClass, ebox: EgoBox) -> Self {
        let body = match class {
            ObjectClass::Bus => pick(rng, &BUS_PAINT),
            ObjectClass::Cyclist => pick(rng, &PAINT[2..6]),
            _ => pick(rng, &PAINT),
        };
        let cargo = pick(rng, &PAINT);
        let shirt = pick(rng, &CLOTH);
        let pants = pick(rng, &CLOTH[1..4]);
        let skin = pick(rng, &SKIN);
        let color = |r: Role| match r {
            Role::Body => body,
            Role::Cargo => cargo,
            Role::Glass => [0.10, 0.13, 0.17],
            Role::Dark => [0.05, 0.05, 0.05],
            Role::Skin => skin,
            Role::Shirt => shirt,
            Role::Pants => pants,
        };
        let rot = rot_z(ebox.yaw);
        let bottom = ebox.bottom_center();
        let parts = specs(class)
            .iter()
            .map(|s| {
                let local = Vec3::new(
                    (s.x.0 + s.x.1) / 2.0 * ebox.l,
                    (s.y.0 + s.y.1) / 2.0 * ebox.w,
                    (s.z.0 + s.z.1) / 2.0 * ebox.h,
                );
                Part {
                    ebox: EgoBox {
                        center: bottom + rot * local,
                        l: (s.x.1 - s.x.0) * ebox.l,
                        w: (s.y.1 - s.y.0) * ebox.w,
                        h: (s.z.1 - s.z.0) * ebox.h,
                        yaw: ebox.yaw,
                    },
                    color: color(s.role),
                    reflectivity: reflectivity(s.role),
                    band: s.band.map(|(lo, hi, r)| Band {
                        lo,
                        hi,
                        color: color(r),
                        reflectivity: reflectivity(r),
                    }),
                }
            })
            .collect();
        SceneObject { class, ebox, parts }
    }
}

/// Where objects may be placed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlacementLimits {
    /// Minimum ego x of a box centre (metres).
    pub min_x: f64,
    /// Maximum BEV distance of a box centre from the ego origin (metres).
    pub max_range: f64,
    /// How far along ±y the cross road is populated (metres).
    pub cross_reach: f64,
    /// Free space kept around every footprint (metres).
    pub margin: f64,
}

impl Default for PlacementLimits {
    fn default() -> Self {
        PlacementLimits {
            min_x: 3.0,
            max_range: 150.0,
            cross_reach: 70.0,
            margin: 0.4,
        }
    }
}

/// BEV footprint corners (counter-clockwise) of a box grown by `margin` on every side.
fn footprint(b: &EgoBox, margin: f64) -> [(f64, f64); 4] {
    let (s, c) = b.yaw.sin_cos();
    let (hl, hw) = (b.l / 2.0 + margin, b.w / 2.0 + margin);
    [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)].map(|(a, d)| {
        let (lx, ly) = (a * hl, d * hw);
        (b.center.x + c * lx - s * ly, b.center.y + s * lx + c * ly)
    })
}

/// Whether two convex quadrilaterals intersect (separating-axis test).
fn quads_overlap(a: &[(f64, f64); 4], b: &[(f64, f64); 4]) -> bool {
    for poly in [a, b] {
        for i in 0..4 {
            let (p, q) = (poly[i], poly[(i + 1) % 4]);
            let n = (q.1 - p.1, p.0 - q.0);
            let proj = |pts: &[(f64, f64); 4]| {
                pts.iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                        let d = v.0 * n.0 + v.1 * n.1;
                        (lo.min(d), hi.max(d))
                    })
            };
            let (a0, a1) = proj(a);
            let (b0, b1) = proj(b);
            if a1 < b0 || b1 < a0 {
                return false;
            }
        }
    }
    true
}

/// Whether two boxes' BEV footprints, each grown by `margin`, overlap.
pub fn bev_overlap(a: &EgoBox, b: &EgoBox, margin: f64) -> bool {
    quads_overlap(&footprint(a, margin), &footprint(b, margin))
}

struct Placer<'a, R> {
    rng: &'a mut R,
    limits: PlacementLimits,
    out: Vec<SceneObject>,
}

impl<R: Rng> Placer<'_, R> {
    /// Places an object of `class` at ground point (x, y) with heading `yaw` if it is within
    /// the limits and clear of every placed object. Returns whether it was placed.
    fn try_place(&mut self, class: ObjectClass, x: f64, y: f64, yaw: f64) -> bool {
        let lim = self.limits;
        if x < lim.min_x || x.hypot(y) > lim.max_range {
            return false;
        }
        let [l, w, h] = class.sample_size(self.rng);
        let b = EgoBox {
            center: Vec3::new(x, y, h / 2.0),
            l,
            w,
            h,
            yaw: cobev_data::frames::wrap_angle(yaw),
        };
        if self
            .out
            .iter()
            .any(|o| bev_overlap(&o.ebox, &b, lim.margin / 2.0))
        {
            return false;
        }
        let obj = SceneObject::new(self.rng, class, b);
        self.out.push(obj);
        true
    }

    fn heading_noise(&mut self, deg: f64) -> f64 {
        Normal::new(0.0, deg.to_radians()).unwrap().sample(self.rng)
    }

    /// Vehicles along a lane, spaced by their length plus an exponential gap.
    fn fill_lane(&mut self, lane: &Lane, mean_gap: f64) {
        let gap = Exp::new(1.0 / mean_gap).unwrap();
        let mut s = lane.range.0 + self.rng.gen_range(0.0..mean_gap);
        while s < lane.range.1 {
            let u: f64 = self.rng.gen();
            let class = if u < 0.68 {
                ObjectClass::Car
            } else if u < 0.80 {
                ObjectClass::Van
            } else if u < 0.90 {
                ObjectClass::Truck
            } else {
                ObjectClass::Bus
            };
            let lat = self.rng.gen_range(-1.0..=1.0) * lane.half_width.max(0.0);
            let (x, y) = lane.point(s, lat);
            let yaw = lane.heading() + self.heading_noise(1.5);
            self.try_place(class, x, y, yaw);
            s += class.size_stats().0[0] + 4.0 + gap.sample(self.rng);
        }
    }

    /// `n` objects at uniform positions along a path.
    fn scatter(&mut self, lane: &Lane, class: ObjectClass, n: usize, heading_sd_deg: f64) {
        for _ in 0..n {
            let s = self.rng.gen_range(lane.range.0..lane.range.1);
            let lat = self.rng.gen_range(-1.0..=1.0) * lane.half_width.max(0.0);
            let (x, y) = lane.point(s, lat);
            let yaw = lane.heading() + self.heading_noise(heading_sd_deg);
            self.try_place(class, x, y, yaw);
        }
    }
}

/// Populates one frame of an intersection: vehicles in every lane (plus a few turning inside
/// the junction), cyclists near the right edge of the outer lanes, pedestrians on sidewalks
/// and zebra crossings. Footprints never overlap (each grown by `limits.margin / 2`).
pub fn populate<R: Rng>(
    rng: &mut R,
    road: &RoadLayout,
    limits: PlacementLimits,
) -> Vec<SceneObject> {
    let max_x = limits.max_range;
    let mut p = Placer {
        rng,
        limits,
        out: Vec::new(),
    };
    let mean_gap = p.rng.gen_range(12.0..35.0);
    for lane in road.vehicle_lanes(max_x, limits.cross_reach) {
        p.fill_lane(&lane, mean_gap);
    }
    // Turning vehicles inside the junction box.
    for _ in 0..p.rng.gen_range(0..=2) {
        let x = road.cross_x + p.rng.gen_range(-0.6..0.6) * road.cross_half();
        let y = road.main_y + p.rng.gen_range(-0.6..0.6) * road.main_half();
        let yaw = p.rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
        p.try_place(ObjectClass::Car, x, y, yaw);
    }
    for lane in road.bike_lanes(max_x, limits.cross_reach) {
        let n = p.rng.gen_range(0..=2);
        p.scatter(&lane, ObjectClass::Cyclist, n, 2.0);
    }
    for lane in road.walkways(max_x, limits.cross_reach) {
        let n = p.rng.gen_range(0..=2);
        p.scatter(&lane, ObjectClass::Pedestrian, n, 12.0);
    }
    p.out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn parts_are_enclosed_by_the_label_box_and_touch_its_faces() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for class in ObjectClass::ALL {
            let [l, w, h] = class.sample_size(&mut rng);
            let b = EgoBox {
                center: Vec3::new(20.0, 3.0, h / 2.0),
                l,
                w,
                h,
                yaw: 0.7,
            };
            let o = SceneObject::new(&mut rng, class, b);
            // Extremes of all part corners in the label box's local frame.
            let inv = rot_z(-b.yaw);
            let mut lo = Vec3::repeat(f64::INFINITY);
            let mut hi = Vec3::repeat(f64::NEG_INFINITY);
            for p in &o.parts {
                for c in p.ebox.corners() {
                    let q = inv * (c - b.center);
                    lo = lo.inf(&q);
                    hi = hi.sup(&q);
                }
            }
            let half = Vec3::new(l / 2.0, w / 2.0, h / 2.0);
            assert!(
                (hi - half).norm() < 1e-9 && (lo + half).norm() < 1e-9,
                "{class:?}"
            );
            // The label box's centre lies inside one of the parts.
            let inside = o.parts.iter().any(|p| {
                let q = rot_z(-p.ebox.yaw) * (b.center - p.ebox.center);
                q.x.abs() <= p.ebox.l / 2.0
                    && q.y.abs() <= p.ebox.w / 2.0
                    && q.z.abs() <= p.ebox.h / 2.0
            });
            assert!(inside, "{class:?}");
        }
    }

    #[test]
    fn overlap_test() {
        let a = EgoBox {
            center: Vec3::new(0.0, 0.0, 0.0),
            l: 4.0,
            w: 2.0,
            h: 1.0,
            yaw: 0.0,
        };
        let b = EgoBox {
            center: Vec3::new(4.2, 0.0, 0.0),
            ..a
        };
        assert!(!bev_overlap(&a, &b, 0.0));
        assert!(bev_overlap(&a, &b, 0.2));
        let c = EgoBox {
            center: Vec3::new(3.0, 2.2, 0.0),
            yaw: 0.8,
            ..a
        };
        assert!(bev_overlap(&a, &c, 0.0));
    }

    #[test]
    fn populated_frames_respect_limits_and_never_overlap() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let road = RoadLayout::sample(&mut rng);
        let lim = PlacementLimits::default();
        let mut classes = std::collections::BTreeSet::new();
        for _ in 0..5 {
            let objs = populate(&mut rng, &road, lim);
            assert!(objs.len() > 10, "{}", objs.len());
            for (i, a) in objs.iter().enumerate() {
                classes.insert(a.class);
                assert!(a.ebox.center.x >= 3.0);
                assert!(a.ebox.center.x.hypot(a.ebox.center.y) <= 150.0);
                assert!(
                    (a.ebox.center.z - a.ebox.h / 2.0).abs() < 1e-12,
                    "on the ground"
                );
                for b in &objs[i + 1..] {
                    assert!(!bev_overlap(&a.ebox, &b.ebox, 0.0));
                }
            }
        }
        assert!(classes.len() >= 5, "{classes:?}");
    }
}
