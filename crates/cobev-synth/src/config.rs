//! What to generate: size of the set, seed, image scale, splits, label thresholds.

use serde::{Deserialize, Serialize};

use crate::SynthError;

/// Options of the generator. `Default` is the small set used by CI and the demo
/// (6 intersections × 15 frames, images 480–800 px wide).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    /// Seed of everything (cameras, roads, objects, colours, image noise).
    pub seed: u64,
    /// Number of intersections (= fixed cameras), 1..=1000.
    pub intersections: usize,
    /// Frames rendered per intersection, 1..=100000.
    pub frames_per_intersection: usize,
    /// Multiplies the sampled image sizes (and focal lengths, so the field of view is kept),
    /// 0.1..=4.
    pub image_scale: f64,
    /// Also ray-cast a virtual-LiDAR point cloud per frame (`velodyne/{id}.pcd`).
    pub lidar: bool,
    /// Also write each frame's exact depth map (`depth/{id}.png`, 16-bit, depth · 256), the
    /// dense depth/height supervision's source.
    pub depth: bool,
    /// Every `heterologous_every`-th intersection (indices k−1, 2k−1, …) is held out as the
    /// `heterologous` split; 0 holds out none. 2..=1000 or 0.
    pub heterologous_every: usize,
    /// In the other intersections, every `val_every`-th frame (indices k−1, 2k−1, …) goes to
    /// `val`, the rest to `train`; 0 puts all in train. 2..=1000 or 0.
    pub val_every: usize,
    /// Objects with fewer visible pixels than this are not labelled, 1..=10000. With 1, exactly
    /// the fully hidden and off-image objects are dropped.
    pub min_visible_pixels: u32,
    /// JPEG quality of the images, 50..=100.
    pub jpeg_quality: u8,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            seed: 0,
            intersections: 6,
            frames_per_intersection: 15,
            image_scale: 1.0,
            lidar: false,
            depth: false,
            heterologous_every: 3,
            val_every: 4,
            min_visible_pixels: 1,
            jpeg_quality: 92,
        }
    }
}

fn bad(field: &'static str, msg: impl Into<String>) -> SynthError {
    SynthError::Config {
        field,
        msg: msg.into(),
    }
}

impl SynthConfig {
    /// Checks every field against its allowed range; the error names the field.
    pub fn validate(&self) -> Result<(), SynthError> {
        if !(1..=1000).contains(&self.intersections) {
            return Err(bad(
                "intersections",
                format!("{} is outside 1..=1000", self.intersections),
            ));
        }
        if !(1..=100_000).contains(&self.frames_per_intersection) {
            return Err(bad(
                "frames_per_intersection",
                format!("{} is outside 1..=100000", self.frames_per_intersection),
            ));
        }
        if self.intersections * self.frames_per_intersection > 1_000_000 {
            return Err(bad(
                "frames_per_intersection",
                "intersections × frames_per_intersection exceeds 1000000 (6-digit frame ids)",
            ));
        }
        if !(self.image_scale.is_finite() && (0.1..=4.0).contains(&self.image_scale)) {
            return Err(bad(
                "image_scale",
                format!("{} is outside 0.1..=4", self.image_scale),
            ));
        }
        for (field, v) in [
            ("heterologous_every", self.heterologous_every),
            ("val_every", self.val_every),
        ] {
            if v == 1 || v > 1000 {
                return Err(bad(field, format!("{v} is not 0 or in 2..=1000")));
            }
        }
        if !(1..=10_000).contains(&self.min_visible_pixels) {
            return Err(bad(
                "min_visible_pixels",
                format!("{} is outside 1..=10000", self.min_visible_pixels),
            ));
        }
        if !(50..=100).contains(&self.jpeg_quality) {
            return Err(bad(
                "jpeg_quality",
                format!("{} is outside 50..=100", self.jpeg_quality),
            ));
        }
        Ok(())
    }

    /// Whether intersection `i` is held out (heterologous).
    pub fn is_heterologous(&self, i: usize) -> bool {
        self.heterologous_every > 0 && (i + 1).is_multiple_of(self.heterologous_every)
    }

    /// Whether frame `j` of a homologous intersection belongs to `val`.
    pub fn is_val_frame(&self, j: usize) -> bool {
        self.val_every > 0 && (j + 1).is_multiple_of(self.val_every)
    }

    /// The 6-digit id of frame `j` of intersection `i`.
    pub fn frame_id(&self, i: usize, j: usize) -> String {
        format!("{:06}", i * self.frames_per_intersection + j)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_bad_fields_are_named() {
        SynthConfig::default().validate().unwrap();
        let e = SynthConfig {
            image_scale: f64::NAN,
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("image_scale"), "{e}");
        let e = SynthConfig {
            val_every: 1,
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("val_every"), "{e}");
        let e: Result<SynthConfig, _> = serde_json::from_str(r#"{"seeed": 3}"#);
        assert!(e.unwrap_err().to_string().contains("seeed"));
    }

    #[test]
    fn split_rules() {
        let c = SynthConfig::default();
        let het: Vec<usize> = (0..6).filter(|&i| c.is_heterologous(i)).collect();
        assert_eq!(het, vec![2, 5]);
        let val: Vec<usize> = (0..15).filter(|&j| c.is_val_frame(j)).collect();
        assert_eq!(val, vec![3, 7, 11]);
        assert_eq!(c.frame_id(2, 3), "000033");
    }
}
