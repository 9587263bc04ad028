//! A virtual roadside LiDAR, ray-cast against the same scene the camera sees.
//!
//! Pose: on the camera's pole, 0.3 m below the camera, level (its z is ego z), facing the
//! camera's yaw. Beam pattern: 64 channels evenly spaced in elevation from −30° to +2°, a
//! 120° horizontal sector at 0.2° steps (601 columns, 38 464 rays per frame), returns up to
//! 200 m with 1 cm Gaussian range noise. Points are written in the ego (= virtual-LiDAR) frame as
//! x, y, z, intensity, with intensity = 255 × reflectivity × |cos incidence|, the 0–255 scale of
//! DAIR-V2X-I's clouds.

use cobev_data::frames::Vec3;
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::camera::CameraRig;
use crate::scene::{Hit, Scene};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarPattern {
    /// Sensor origin in the ego frame.
    pub position: [f64; 3],
    /// Centre of the horizontal sector, degrees about +z from +x.
    pub yaw_deg: f64,
    pub channels: usize,
    /// Lowest and highest beam elevation, degrees.
    pub elevation_deg: (f64, f64),
    pub azimuth_fov_deg: f64,
    pub azimuth_step_deg: f64,
    pub max_range: f64,
    pub range_noise_sd: f64,
}

impl LidarPattern {
    /// The pattern documented in the module header, mounted on `rig`'s pole.
    pub fn for_camera(rig: &CameraRig) -> Self {
        LidarPattern {
            position: [rig.position_xy.0, rig.position_xy.1, rig.height - 0.3],
            yaw_deg: rig.yaw_deg,
            channels: 64,
            elevation_deg: (-30.0, 2.0),
            azimuth_fov_deg: 120.0,
            azimuth_step_deg: 0.2,
            max_range: 200.0,
            range_noise_sd: 0.01,
        }
    }

    pub fn columns(&self) -> usize {
        (self.azimuth_fov_deg / self.azimuth_step_deg).round() as usize + 1
    }

    /// Unit beam directions, channel-major.
    pub fn directions(&self) -> Vec<Vec3> {
        let cols = self.columns();
        let (e0, e1) = self.elevation_deg;
        let mut out = Vec::with_capacity(self.channels * cols);
        for c in 0..self.channels {
            let f = if self.channels > 1 {
                c as f64 / (self.channels - 1) as f64
            } else {
                0.5
            };
            let el = (e0 + (e1 - e0) * f).to_radians();
            for k in 0..cols {
                let az = (self.yaw_deg - self.azimuth_fov_deg / 2.0
                    + k as f64 * self.azimuth_step_deg)
                    .to_radians();
                out.push(Vec3::new(
                    el.cos() * az.cos(),
                    el.cos() * az.sin(),
                    el.sin(),
                ));
            }
        }
        out
    }
}

/// Casts every beam; returns the returns as `[x, y, z, intensity]` in the ego frame.
pub fn scan<R: Rng>(scene: &Scene, pattern: &LidarPattern, rng: &mut R) -> Vec<[f32; 4]> {
    let o = Vec3::from(pattern.position);
    let noise = Normal::new(0.0, pattern.range_noise_sd.max(0.0))
        .unwrap_or_else(|_| Normal::new(0.0, 0.0).unwrap());
    let mut out = Vec::new();
    for d in pattern.directions() {
        let (t, refl, n) = match scene.cast(&o, &d, pattern.max_range) {
            Hit::Nothing => continue,
            Hit::Ground { t, point } => {
                let s = scene.road.surface(point.x, point.y);
                (t, s.reflectivity(), Vec3::z())
            }
            Hit::Object {
                t,
                index,
                object,
                part,
                hit,
            } => {
                let obb = &scene.parts[index].2;
                let p = &scene.objects[object].parts[part];
                let mut refl = p.reflectivity;
                if let Some(band) = p.band {
                    let f = obb.height_fraction(&(o + d * t));
                    if hit.axis < 2 && f >= band.lo && f <= band.hi {
                        refl = band.reflectivity;
                    }
                }
                let n = obb.normal(&hit);
                (t, refl, n)
            }
        };
        let r = t + noise.sample(rng);
        let p = o + d * r;
        let cos = n.dot(&d).abs() as f32;
        out.push([
            p.x as f32,
            p.y as f32,
            p.z as f32,
            (255.0 * refl * cos).clamp(0.0, 255.0),
        ]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::{ObjectClass, SceneObject};
    use crate::road::RoadLayout;
    use crate::scene::Lighting;
    use cobev_data::frames::EgoBox;
    use rand::SeedableRng;

    #[test]
    fn returns_lie_on_the_ground_or_on_objects() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let rig = CameraRig::sample(&mut rng, 0, 1, 1.0);
        let road = RoadLayout::sample(&mut rng);
        let car = EgoBox {
            center: Vec3::new(20.0, road.main_y - 1.7, 0.75),
            l: 4.5,
            w: 1.8,
            h: 1.5,
            yaw: 0.0,
        };
        let obj = SceneObject::new(&mut rng, ObjectClass::Car, car);
        let scene = Scene::new(road, Lighting::sample(&mut rng), vec![obj], 1);
        let pat = LidarPattern::for_camera(&rig);
        assert_eq!(pat.directions().len(), 64 * 601);
        let pts = scan(&scene, &pat, &mut rng);
        assert!(pts.len() > 10_000, "{}", pts.len());
        let mut on_car = 0;
        for p in &pts {
            let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
            let in_car = (x - 20.0).abs() < 2.3 && (y - car.center.y).abs() < 1.0 && z < 1.55;
            if in_car && z > 0.05 {
                on_car += 1;
            } else {
                assert!(z.abs() < 0.05, "floating point {p:?}");
            }
            assert!((0.0..=255.0).contains(&p[3]));
        }
        assert!(on_car > 50, "{on_car}");
    }
}
