//! The fixed roadside camera of an intersection: pose in the ego (= DAIR virtual-LiDAR) frame and
//! pinhole intrinsics, sampled per intersection.

use cobev_data::frames::{camera_rotation, rigid, CameraCalib, Vec3};
use nalgebra::Matrix3;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Image widths sampled per intersection at `image_scale` 1 (16:9 images).
pub const BASE_WIDTHS: [u32; 5] = [480, 560, 640, 720, 800];
/// Camera heights span this range (metres) across the intersections.
pub const HEIGHT_RANGE: (f64, f64) = (5.5, 9.0);
/// Pitch (optical axis below horizontal, degrees).
pub const PITCH_RANGE: (f64, f64) = (8.0, 20.0);
/// Horizontal field of view (degrees). Real roadside cameras: DAIR ≈ 48°, Rope3D ≈ 38°.
pub const HFOV_RANGE: (f64, f64) = (38.0, 62.0);

/// Camera parameters of one intersection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraRig {
    /// Height of the optical centre above the ground (ego z), metres.
    pub height: f64,
    /// Optical axis below the horizontal, degrees.
    pub pitch_deg: f64,
    /// Rotation about the optical axis, degrees.
    pub roll_deg: f64,
    /// Heading of the optical axis about +z from ego +x, degrees.
    pub yaw_deg: f64,
    pub hfov_deg: f64,
    /// fy / fx (real roadside cameras are not square-pixel: Rope3D's is 1.066).
    pub fy_over_fx: f64,
    /// Principal point offset from the image centre, as fractions of width and height.
    pub principal_offset: (f64, f64),
    pub image_size: (u32, u32),
    /// Ego (x, y) of the optical centre: the virtual-LiDAR origin is near, not at, the camera foot.
    pub position_xy: (f64, f64),
}

impl CameraRig {
    /// Samples the camera of intersection `index` of `count`. Heights are spread evenly over
    /// [`HEIGHT_RANGE`] (stratified with jitter) so that every set covers the whole range; the
    /// other parameters are uniform in their ranges.
    pub fn sample<R: Rng>(rng: &mut R, index: usize, count: usize, image_scale: f64) -> Self {
        let (h0, h1) = HEIGHT_RANGE;
        let stratum = (index as f64 + rng.gen_range(0.15..0.85)) / count.max(1) as f64;
        let height = h0 + (h1 - h0) * stratum;
        let base_w = BASE_WIDTHS[rng.gen_range(0..BASE_WIDTHS.len())];
        let w = ((base_w as f64 * image_scale / 2.0).round() as u32 * 2).max(32);
        let h = ((w as f64 * 9.0 / 16.0 / 2.0).round() as u32 * 2).max(18);
        CameraRig {
            height,
            pitch_deg: rng.gen_range(PITCH_RANGE.0..PITCH_RANGE.1),
            roll_deg: rng.gen_range(-1.5..1.5),
            yaw_deg: rng.gen_range(-6.0..6.0),
            hfov_deg: rng.gen_range(HFOV_RANGE.0..HFOV_RANGE.1),
            fy_over_fx: rng.gen_range(0.99..1.07),
            principal_offset: (rng.gen_range(-0.02..0.02), rng.gen_range(-0.02..0.02)),
            image_size: (w, h),
            position_xy: (rng.gen_range(-0.5..0.5), rng.gen_range(-0.5..0.5)),
        }
    }

    pub fn fx(&self) -> f64 {
        self.image_size.0 as f64 / 2.0 / (self.hfov_deg.to_radians() / 2.0).tan()
    }

    pub fn k(&self) -> Matrix3<f64> {
        let (w, h) = (self.image_size.0 as f64, self.image_size.1 as f64);
        let fx = self.fx();
        Matrix3::new(
            fx,
            0.0,
            w * (0.5 + self.principal_offset.0),
            0.0,
            fx * self.fy_over_fx,
            h * (0.5 + self.principal_offset.1),
            0.0,
            0.0,
            1.0,
        )
    }

    /// cam→ego rotation: yaw about ego z, then pitch down about the (yawed) ego y, then the
    /// camera axes (z forward, x right, y down), then roll about the optical axis.
    pub fn cam2ego_rotation(&self) -> Matrix3<f64> {
        camera_rotation(
            self.yaw_deg.to_radians(),
            self.pitch_deg.to_radians(),
            self.roll_deg.to_radians(),
        )
    }

    /// Optical centre in the ego frame.
    pub fn position(&self) -> Vec3 {
        Vec3::new(self.position_xy.0, self.position_xy.1, self.height)
    }

    pub fn calib(&self) -> CameraCalib {
        CameraCalib {
            k: self.k(),
            cam2ego: rigid(&self.cam2ego_rotation(), &self.position()),
            image_size: self.image_size,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn sampled_cameras_have_the_documented_geometry() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for i in 0..6 {
            let rig = CameraRig::sample(&mut rng, i, 6, 1.0);
            let c = rig.calib();
            assert!((c.height() - rig.height).abs() < 1e-9);
            assert!((5.5..=9.0).contains(&rig.height));
            // Pitch and roll as the ground plane sees them (roll and pitch interact slightly).
            let g = c.ground();
            assert!(
                (g.pitch_down_deg() - rig.pitch_deg).abs() < 0.05,
                "{}",
                g.pitch_down_deg()
            );
            // The x axis tilts by asin(sin roll · cos pitch): the roll is about the pitched axis.
            let tilt = (rig.roll_deg.to_radians().sin() * rig.pitch_deg.to_radians().cos())
                .asin()
                .to_degrees();
            assert!(
                (g.roll_deg().abs() - tilt.abs()).abs() < 1e-9,
                "{} {tilt}",
                g.roll_deg()
            );
            assert!((c.hfov_deg() - rig.hfov_deg).abs() < 1e-9);
            assert!(BASE_WIDTHS.contains(&rig.image_size.0));
            // The optical axis points along +x (up to the yaw) and down.
            let z = c.cam2ego.fixed_view::<3, 1>(0, 2).into_owned();
            assert!(z.x > 0.9 && z.z < 0.0);
        }
        // Heights are stratified: intersection 5 of 6 is higher than intersection 0.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let a = CameraRig::sample(&mut rng, 0, 6, 1.0);
        let b = CameraRig::sample(&mut rng, 5, 6, 2.0);
        assert!(b.height > a.height);
        assert!(b.image_size.0 >= 960);
    }
}
