//! Rays against the scene: oriented cuboids (slab test) and the ground plane z = 0. The camera
//! renderer and the LiDAR share this code, so both sensors see exactly the same geometry.

use cobev_data::frames::{EgoBox, Vec3};

/// An oriented box prepared for ray tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obb {
    pub center: Vec3,
    /// Local axes in the ego frame: heading, left, up.
    pub axes: [Vec3; 3],
    pub half: [f64; 3],
    /// Radius of the bounding sphere (cheap rejection).
    pub radius: f64,
}

/// Where a ray enters a box: distance along the ray and the face (local axis, sign of its
/// outward normal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxHit {
    pub t: f64,
    pub axis: usize,
    pub sign: f64,
}

impl Obb {
    pub fn new(b: &EgoBox) -> Self {
        let (s, c) = b.yaw.sin_cos();
        let half = [b.l / 2.0, b.w / 2.0, b.h / 2.0];
        Obb {
            center: b.center,
            axes: [Vec3::new(c, s, 0.0), Vec3::new(-s, c, 0.0), Vec3::z()],
            half,
            radius: (half[0] * half[0] + half[1] * half[1] + half[2] * half[2]).sqrt(),
        }
    }

    /// First entry of the ray `o + t·d` (t > `t_min`) into the box. A ray starting inside the
    /// box does not hit it (sensors are never inside objects).
    pub fn hit(&self, o: &Vec3, d: &Vec3, t_min: f64) -> Option<BoxHit> {
        let rel = o - self.center;
        // Bounding-sphere rejection: closest approach of the line to the centre.
        let dd = d.norm_squared();
        let tc = -rel.dot(d) / dd;
        let closest = rel + d * tc;
        if closest.norm_squared() > self.radius * self.radius {
            return None;
        }
        let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
        let (mut axis, mut sign) = (0usize, 1.0);
        for k in 0..3 {
            let oo = rel.dot(&self.axes[k]);
            let dk = d.dot(&self.axes[k]);
            let h = self.half[k];
            if dk.abs() < 1e-15 {
                if oo.abs() > h {
                    return None;
                }
                continue;
            }
            let (mut a, mut b) = ((-h - oo) / dk, (h - oo) / dk);
            // The face entered first is the one facing the ray: normal sign = −sign(dk).
            let s = if dk > 0.0 { -1.0 } else { 1.0 };
            if a > b {
                std::mem::swap(&mut a, &mut b);
            }
            if a > t0 {
                t0 = a;
                axis = k;
                sign = s;
            }
            t1 = t1.min(b);
            if t0 > t1 {
                return None;
            }
        }
        if t0 <= t_min {
            return None;
        }
        Some(BoxHit { t: t0, axis, sign })
    }

    /// Outward normal (ego frame) of the face of a hit.
    pub fn normal(&self, h: &BoxHit) -> Vec3 {
        self.axes[h.axis] * h.sign
    }

    /// Height of an ego point above the box bottom, as a fraction of the box height.
    pub fn height_fraction(&self, p: &Vec3) -> f64 {
        ((p - self.center).dot(&self.axes[2]) + self.half[2]) / (2.0 * self.half[2])
    }
}

/// Distance along `o + t·d` to the ground plane z = 0, if the ray goes down to it.
pub fn ground_hit(o: &Vec3, d: &Vec3) -> Option<f64> {
    if d.z < -1e-12 && o.z > 0.0 {
        Some(-o.z / d.z)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hits_the_near_face_with_the_right_normal() {
        let b = Obb::new(&EgoBox {
            center: Vec3::new(10.0, 0.0, 1.0),
            l: 4.0,
            w: 2.0,
            h: 2.0,
            yaw: 0.0,
        });
        let o = Vec3::new(0.0, 0.0, 1.0);
        let h = b.hit(&o, &Vec3::new(1.0, 0.0, 0.0), 0.0).unwrap();
        assert!((h.t - 8.0).abs() < 1e-12);
        assert_eq!(b.normal(&h), Vec3::new(-1.0, 0.0, 0.0));
        // From above, looking down: the top face.
        let h = b
            .hit(&Vec3::new(10.0, 0.0, 6.0), &Vec3::new(0.0, 0.0, -1.0), 0.0)
            .unwrap();
        assert!((h.t - 4.0).abs() < 1e-12);
        assert_eq!(b.normal(&h), Vec3::z());
        // Passes beside the box (at x = 8 it is 2.4 m to the left).
        assert!(b.hit(&o, &Vec3::new(1.0, 0.3, 0.0), 0.0).is_none());
        assert!(b.hit(&o, &Vec3::new(0.0, 1.0, 0.0), 0.0).is_none());
        assert!(
            b.hit(&o, &Vec3::new(-1.0, 0.0, 0.0), 0.0).is_none(),
            "behind"
        );
        assert_eq!(b.height_fraction(&Vec3::new(10.0, 0.0, 1.5)), 0.75);
    }

    #[test]
    fn rotated_box_and_ground() {
        let b = Obb::new(&EgoBox {
            center: Vec3::new(0.0, 0.0, 0.5),
            l: 4.0,
            w: 1.0,
            h: 1.0,
            yaw: std::f64::consts::FRAC_PI_2,
        });
        // Rotated by 90°: the box is long along y, so a ray along x enters at x = −0.5.
        let h = b
            .hit(&Vec3::new(-5.0, 1.5, 0.5), &Vec3::new(1.0, 0.0, 0.0), 0.0)
            .unwrap();
        assert!((h.t - 4.5).abs() < 1e-12);
        let t = ground_hit(&Vec3::new(0.0, 0.0, 6.0), &Vec3::new(1.0, 0.0, -0.5)).unwrap();
        assert!((t - 12.0).abs() < 1e-12);
        assert!(ground_hit(&Vec3::new(0.0, 0.0, 6.0), &Vec3::new(1.0, 0.0, 0.1)).is_none());
    }
}
