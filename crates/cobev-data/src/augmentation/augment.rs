//! Image-space augmentation (`ida`) and BEV augmentation (`bda`) and their random sampling from
//! validated config ranges (the seeding scheme, shared with the camera perturbation, is in
//! [`crate::augmentation::params`]). Spec, with the reference's
//! formulas: `data-specs/augmentation.md`.
//!
//! * **ida** acts on pixel coordinates (u, v, ·, 1) of the original image and gives pixel
//!   coordinates of the augmented image the network sees. [`IdaParams::apply_image`] resamples
//!   the image so that this holds exactly (pixel centres at integer coordinates, as for K).
//! * **bda** acts on ego-frame points (x, y, z, 1) after lifting, and on the GT boxes.

use crate::augmentation::params::{check_prob, check_range, check_value, uniform, ParamError};
use crate::augmentation::perturb::PerturbConfig;
use crate::augmentation::warp::{self, MAX_OUTPUT_SIDE};
use crate::frames::{rigid, rot_z, transform_point, wrap_angle, EgoBox, Mat4, Vec3};
use image::RgbImage;
use nalgebra::{Matrix3, Vector2};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

// ---------------------------------------------------------------------------------------------
// ida
// ---------------------------------------------------------------------------------------------

/// The parameters of the reference's `img_transform`. Pixel units; `crop` is in pixels of the
/// resized image and may reach outside it (zero padding).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdaParams {
    /// Resize factor r (same on both axes).
    pub resize: f64,
    /// (width, height) of the resized image, `(int(W·r), int(H·r))` in the reference. Only
    /// validated and kept for the record: the image content follows r exactly (as the matrix does).
    pub resize_dims: [u32; 2],
    /// Crop box (x0, y0, x1, y1) in resized pixels; the output image is (x1−x0) × (y1−y0).
    pub crop: [i32; 4],
    /// Horizontal flip of the cropped image.
    pub flip: bool,
    /// Rotation ρ in degrees about the crop centre; positive turns the content counter-clockwise
    /// on screen (PIL's `rotate(ρ)`).
    pub rotate_deg: f64,
}

impl IdaParams {
    /// The reference's test-time ida (`sample_ida_augmentation`, is_train = False):
    /// r = max(H_f/H, W_f/W), resize_dims = (int(W·r), int(H·r)), a horizontally centred crop of
    /// final_dim whose bottom sits at `(1 − mean(bot_pct_lim))·newH`, no flip, ρ = 0.
    /// For 1920×1080 → (864, 1536) with bot_pct_lim (0, 0) this is diag(0.8, 0.8, 1, 1).
    ///
    /// `image_wh` = (W, H) of the original image, `final_dim` = (H_f, W_f) as in the configs.
    pub fn test_time(image_wh: (u32, u32), final_dim: [u32; 2], bot_pct_lim: [f64; 2]) -> Self {
        let (w, h) = (image_wh.0 as f64, image_wh.1 as f64);
        let (fh, fw) = (final_dim[0] as i64, final_dim[1] as i64);
        let resize = (fh as f64 / h).max(fw as f64 / w);
        let (new_w, new_h) = ((w * resize) as i64, (h * resize) as i64);
        let bot = (bot_pct_lim[0] + bot_pct_lim[1]) / 2.0;
        let crop_h = ((1.0 - bot) * new_h as f64) as i64 - fh;
        let crop_w = ((new_w - fw).max(0) as f64 / 2.0) as i64;
        IdaParams {
            resize,
            resize_dims: [new_w as u32, new_h as u32],
            crop: [
                crop_w as i32,
                crop_h as i32,
                (crop_w + fw) as i32,
                (crop_h + fh) as i32,
            ],
            flip: false,
            rotate_deg: 0.0,
        }
    }

    /// The released DAIR-V2X-I / Rope3D setting: 1920×1080 → 864×1536, ida = diag(0.8, 0.8, 1, 1).
    pub fn released() -> Self {
        IdaParams::test_time((1920, 1080), [864, 1536], [0.0, 0.0])
    }

    pub fn crop_size(&self) -> (u32, u32) {
        (
            (self.crop[2] - self.crop[0]).max(0) as u32,
            (self.crop[3] - self.crop[1]).max(0) as u32,
        )
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        check_value("resize", self.resize, 0.0, 16.0, true, false)?;
        let side = format!("in [1, {MAX_OUTPUT_SIDE}]");
        if self
            .resize_dims
            .iter()
            .any(|&d| d == 0 || d > MAX_OUTPUT_SIDE)
        {
            return Err(ParamError::new(
                "resize_dims",
                format!("{:?}", self.resize_dims),
                format!("(width, height) each {side}"),
            ));
        }
        let (cw, ch) = (
            self.crop[2] as i64 - self.crop[0] as i64,
            self.crop[3] as i64 - self.crop[1] as i64,
        );
        if !(1..=MAX_OUTPUT_SIDE as i64).contains(&cw)
            || !(1..=MAX_OUTPUT_SIDE as i64).contains(&ch)
        {
            return Err(ParamError::new(
                "crop",
                format!("{:?}", self.crop),
                format!("(x0, y0, x1, y1) with x1 − x0 and y1 − y0 {side}"),
            ));
        }
        check_value("rotate_deg", self.rotate_deg, -360.0, 360.0, false, false)
    }

    /// The 2D affine part as a 3×3 acting on (u, v, 1): the reference's `img_transform`
    /// post-homography. A = r·I, b = −crop[:2]; flip: A ← F·A, b ← F·b + (crop_w, 0) with
    /// F = diag(−1, 1); rotation: A ← R·A, b ← R·b + c − R·c with R = [[cos ρ, sin ρ], [−sin ρ, cos ρ]]
    /// and c the crop centre (crop_w/2, crop_h/2).
    pub fn affine(&self) -> Matrix3<f64> {
        let crop_w = (self.crop[2] - self.crop[0]) as f64;
        let crop_h = (self.crop[3] - self.crop[1]) as f64;
        let mut a = nalgebra::Matrix2::identity() * self.resize;
        let mut b = -Vector2::new(self.crop[0] as f64, self.crop[1] as f64);
        if self.flip {
            let f = nalgebra::Matrix2::new(-1.0, 0.0, 0.0, 1.0);
            a = f * a;
            b = f * b + Vector2::new(crop_w, 0.0);
        }
        let (s, c) = self.rotate_deg.to_radians().sin_cos();
        let r = nalgebra::Matrix2::new(c, s, -s, c);
        let centre = Vector2::new(crop_w / 2.0, crop_h / 2.0);
        a = r * a;
        b = r * b + centre - r * centre;
        Matrix3::new(
            a[(0, 0)],
            a[(0, 1)],
            b.x,
            a[(1, 0)],
            a[(1, 1)],
            b.y,
            0.0,
            0.0,
            1.0,
        )
    }

    /// The 4×4 `ida_mats` entry: `[[A, 0, b], [0 0 1 0], [0 0 0 1]]`, b in column 3.
    pub fn matrix(&self) -> Mat4 {
        let m = self.affine();
        let mut out = Mat4::identity();
        for r in 0..2 {
            out[(r, 0)] = m[(r, 0)];
            out[(r, 1)] = m[(r, 1)];
            out[(r, 3)] = m[(r, 2)];
        }
        out
    }

    /// Where content at original-image pixel `p` lands in the augmented image.
    pub fn apply_pixel(&self, p: &Vector2<f64>) -> Vector2<f64> {
        let m = self.affine();
        Vector2::new(
            m[(0, 0)] * p.x + m[(0, 1)] * p.y + m[(0, 2)],
            m[(1, 0)] * p.x + m[(1, 1)] * p.y + m[(1, 2)],
        )
    }

    /// Resizes, crops (zero padding outside the resized image), flips and rotates the image in one
    /// resampling pass with the map of [`IdaParams::affine`] (bilinear, black fill, antialiased
    /// when r < 1). The output is crop_w × crop_h.
    ///
    /// PIL's step-by-step version used by the reference is consistent with the same matrix only in
    /// PIL's half-integer pixel-centre frame; in the K frame used here it is off by 0.5·(1 − r) px
    /// (resize), 1 px (flip) and up to 0.5 px (rotation centre). This implementation is exact.
    pub fn apply_image(&self, img: &RgbImage) -> Result<RgbImage, ParamError> {
        self.validate().map_err(|e| e.within("ida"))?;
        warp::warp_projective(img, &self.affine(), self.crop_size(), true)
    }
}

/// The random part of the image augmentation (the reference's `is_train` branch of
/// `sample_ida_augmentation`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdaRandomConfig {
    /// [min, max] of the resize factor r: absolute (the reference's), or with `relative` a
    /// factor on the test-time resize of each image (for sets of mixed image sizes).
    pub resize_lim: [f64; 2],
    /// `resize_lim` multiplies the image's test-time resize (default: absolute).
    #[serde(default)]
    pub relative: bool,
    /// [min, max] of the rotation ρ, degrees.
    pub rot_lim_deg: [f64; 2],
    /// Probability of a horizontal flip (the reference's `rand_flip` is a fair coin: 0.5).
    pub flip_prob: f64,
}

impl IdaRandomConfig {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_range("resize_lim", self.resize_lim, 0.0, 16.0, true)?;
        check_range("rot_lim_deg", self.rot_lim_deg, -180.0, 180.0, false)?;
        check_prob("flip_prob", self.flip_prob)
    }
}

/// Image-space augmentation config. The default is the released configs' behaviour: the
/// test-time ida for every sample (no random ida augmentation is active in the reference).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IdaAugConfig {
    /// (H_f, W_f) of the network input.
    pub final_dim: [u32; 2],
    /// [min, max] fraction of the resized image height cut off at the bottom by the crop.
    pub bot_pct_lim: [f64; 2],
    /// Random training augmentation; `None` = test-time ida also in training.
    pub random: Option<IdaRandomConfig>,
}

impl Default for IdaAugConfig {
    fn default() -> Self {
        IdaAugConfig {
            final_dim: [864, 1536],
            bot_pct_lim: [0.0, 0.0],
            random: None,
        }
    }
}

impl IdaAugConfig {
    pub fn validate(&self) -> Result<(), ParamError> {
        if self
            .final_dim
            .iter()
            .any(|&d| d == 0 || d > MAX_OUTPUT_SIDE)
        {
            return Err(ParamError::new(
                "final_dim",
                format!("{:?}", self.final_dim),
                format!("(H, W) each in [1, {MAX_OUTPUT_SIDE}]"),
            ));
        }
        check_range("bot_pct_lim", self.bot_pct_lim, 0.0, 1.0, false)?;
        if self.bot_pct_lim[1] >= 1.0 {
            return Err(ParamError::new(
                "bot_pct_lim",
                format!("{:?}", self.bot_pct_lim),
                "[min, max] with 0 ≤ min ≤ max < 1",
            ));
        }
        if let Some(r) = &self.random {
            r.validate().map_err(|e| e.within("random"))?;
        }
        Ok(())
    }

    /// The test-time ida for an image of `image_wh` = (W, H).
    pub fn test_params(&self, image_wh: (u32, u32)) -> IdaParams {
        IdaParams::test_time(image_wh, self.final_dim, self.bot_pct_lim)
    }

    /// Draws the ida of one sample. Outside training, or without a `random` section, this is the
    /// test-time ida and consumes nothing. Training draws, in this order: r ~ U(resize_lim),
    /// bottom fraction ~ U(bot_pct_lim), crop x0 ~ U(0, max(0, newW − W_f)) truncated,
    /// flip (u < flip_prob), ρ ~ U(rot_lim_deg).
    pub fn sample<R: Rng + ?Sized>(
        &self,
        image_wh: (u32, u32),
        train: bool,
        rng: &mut R,
    ) -> IdaParams {
        let Some(rc) = self.random.filter(|_| train) else {
            return self.test_params(image_wh);
        };
        let (w, h) = (image_wh.0 as f64, image_wh.1 as f64);
        let (fh, fw) = (self.final_dim[0] as i64, self.final_dim[1] as i64);
        let mut resize = uniform(rng, rc.resize_lim[0], rc.resize_lim[1]);
        if rc.relative {
            resize *= self.test_params(image_wh).resize;
        }
        let (new_w, new_h) = ((w * resize) as i64, (h * resize) as i64);
        let bot = uniform(rng, self.bot_pct_lim[0], self.bot_pct_lim[1]);
        let crop_h = ((1.0 - bot) * new_h as f64) as i64 - fh;
        let crop_w = uniform(rng, 0.0, (new_w - fw).max(0) as f64) as i64;
        let flip = rng.gen::<f64>() < rc.flip_prob;
        let rotate_deg = uniform(rng, rc.rot_lim_deg[0], rc.rot_lim_deg[1]);
        IdaParams {
            resize,
            resize_dims: [new_w.max(1) as u32, new_h.max(1) as u32],
            crop: [
                crop_w as i32,
                crop_h as i32,
                (crop_w + fw) as i32,
                (crop_h + fh) as i32,
            ],
            flip,
            rotate_deg,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// bda
// ---------------------------------------------------------------------------------------------

/// The parameters of the reference's `bev_transform`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BdaParams {
    /// Rotation θ about ego z, degrees (counter-clockwise seen from above).
    pub rotate_deg: f64,
    /// Uniform scale of positions and box dimensions.
    pub scale: f64,
    /// Mirror x ↦ −x.
    pub flip_dx: bool,
    /// Mirror y ↦ −y.
    pub flip_dy: bool,
}

impl Default for BdaParams {
    fn default() -> Self {
        BdaParams::IDENTITY
    }
}

impl BdaParams {
    pub const IDENTITY: BdaParams = BdaParams {
        rotate_deg: 0.0,
        scale: 1.0,
        flip_dx: false,
        flip_dy: false,
    };

    pub fn validate(&self) -> Result<(), ParamError> {
        check_value("rotate_deg", self.rotate_deg, -360.0, 360.0, false, false)?;
        check_value("scale", self.scale, 0.0, 100.0, true, false)
    }

    /// This bda composed with a mirror (`flip_dy` toggled): what a horizontally flipped image
    /// needs. The ida lifts a flipped image's features back to their true rays, so each object
    /// sits where it is but looks mirrored, as if seen at the observation angle −α instead of
    /// α. Reflecting the lifted scene and its targets about any vertical plane negates every
    /// observation angle (headings and the directions from the camera flip together), which
    /// makes the targets agree with the mirrored appearance again.
    pub fn mirrored(&self) -> BdaParams {
        BdaParams {
            flip_dy: !self.flip_dy,
            ..*self
        }
    }

    /// bda[:3,:3] = F·S·Rz(θ): rotation first, then the uniform scale, then the flips.
    pub fn linear(&self) -> Matrix3<f64> {
        let f = Matrix3::from_diagonal(&Vec3::new(
            if self.flip_dx { -1.0 } else { 1.0 },
            if self.flip_dy { -1.0 } else { 1.0 },
            1.0,
        ));
        f * (rot_z(self.rotate_deg.to_radians()) * self.scale)
    }

    /// The 4×4 `bda_mat` (translation 0).
    pub fn matrix(&self) -> Mat4 {
        rigid(&self.linear(), &Vec3::zeros())
    }

    pub fn apply_point(&self, p: &Vec3) -> Vec3 {
        self.linear() * p
    }

    pub fn apply_points(&self, points: &mut [Vec3]) {
        let m = self.linear();
        for p in points {
            *p = m * *p;
        }
    }

    /// Transforms the first three values (x, y, z) of every `stride`-long record of a flat point
    /// buffer (e.g. LiDAR x, y, z, intensity with stride 4); the other channels are untouched.
    /// A trailing partial record is left as is.
    pub fn apply_points_strided(&self, data: &mut [f32], stride: usize) {
        assert!(stride >= 3, "a point record needs at least x, y, z");
        let m = self.linear();
        for rec in data.chunks_exact_mut(stride) {
            let p = m * Vec3::new(rec[0] as f64, rec[1] as f64, rec[2] as f64);
            rec[0] = p.x as f32;
            rec[1] = p.y as f32;
            rec[2] = p.z as f32;
        }
    }

    /// The reference's box rule: centre ← M·c, (l, w, h) ← scale·(l, w, h), yaw ← yaw + θ, then
    /// flip x: yaw ← π − yaw, flip y: yaw ← −yaw; the result is wrapped to (−π, π]. The transformed
    /// box's corners are M times the original corners (as a set: a flip mirrors the corner order).
    pub fn apply_box(&self, b: &EgoBox) -> EgoBox {
        let mut yaw = b.yaw + self.rotate_deg.to_radians();
        if self.flip_dx {
            yaw = std::f64::consts::PI - yaw;
        }
        if self.flip_dy {
            yaw = -yaw;
        }
        EgoBox {
            center: transform_point(&self.matrix(), &b.center),
            l: b.l * self.scale,
            w: b.w * self.scale,
            h: b.h * self.scale,
            yaw: wrap_angle(yaw),
        }
    }

    pub fn apply_boxes(&self, boxes: &mut [EgoBox]) {
        for b in boxes {
            *b = self.apply_box(b);
        }
    }
}

/// BEV augmentation config. The default is the released configs' identity; the reference's
/// dead code ranges are [`BdaAugConfig::reference_dead_code`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BdaAugConfig {
    /// [min, max] of θ, degrees.
    pub rot_lim_deg: [f64; 2],
    /// [min, max] of the scale.
    pub scale_lim: [f64; 2],
    /// Independent BEV flips. A BEV flip mirrors the lifted features' positions and the
    /// targets' headings but not what the image shows, so the heading of every object whose
    /// observation angle is not 0 or 180° contradicts its appearance on those samples; prefer
    /// [`AugmentConfig::mirror`], which ties the flip to an image flip.
    pub flip_dx_prob: f64,
    pub flip_dy_prob: f64,
}

impl Default for BdaAugConfig {
    fn default() -> Self {
        BdaAugConfig {
            rot_lim_deg: [0.0, 0.0],
            scale_lim: [1.0, 1.0],
            flip_dx_prob: 0.0,
            flip_dy_prob: 0.0,
        }
    }
}

impl BdaAugConfig {
    /// The ranges of the unused `bda_aug_conf` (`smai_det_dataset.py`, as in BEVDepth):
    /// θ ∈ [−22.5°, 22.5°], scale ∈ [0.95, 1.05], flip_dx and flip_dy each with p = 0.5.
    pub fn reference_dead_code() -> Self {
        BdaAugConfig {
            rot_lim_deg: [-22.5, 22.5],
            scale_lim: [0.95, 1.05],
            flip_dx_prob: 0.5,
            flip_dy_prob: 0.5,
        }
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        check_range("rot_lim_deg", self.rot_lim_deg, -180.0, 180.0, false)?;
        check_range("scale_lim", self.scale_lim, 0.0, 10.0, true)?;
        check_prob("flip_dx_prob", self.flip_dx_prob)?;
        check_prob("flip_dy_prob", self.flip_dy_prob)
    }

    /// Draws the bda of one sample (identity outside training). Order: θ ~ U(rot_lim_deg),
    /// scale ~ U(scale_lim), flip_dx (u < p), flip_dy (u < p); all four are always drawn.
    pub fn sample<R: Rng + ?Sized>(&self, train: bool, rng: &mut R) -> BdaParams {
        if !train {
            return BdaParams::IDENTITY;
        }
        let rotate_deg = uniform(rng, self.rot_lim_deg[0], self.rot_lim_deg[1]);
        let scale = uniform(rng, self.scale_lim[0], self.scale_lim[1]);
        let flip_dx = rng.gen::<f64>() < self.flip_dx_prob;
        let flip_dy = rng.gen::<f64>() < self.flip_dy_prob;
        BdaParams {
            rotate_deg,
            scale,
            flip_dx,
            flip_dy,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// All augmentation settings of a training run
// ---------------------------------------------------------------------------------------------

/// The `augmentation` section of a training config.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    pub ida: IdaAugConfig,
    pub bda: BdaAugConfig,
    /// Camera perturbation of training samples (the paper's "random 2D rotation and scaling",
    /// applied with probability 0.5 as in the reference code).
    pub perturbation: PerturbConfig,
    /// A horizontal image flip (`ida.random.flip_prob`) comes with the BEV mirror that makes the
    /// sample a consistent mirrored scene ([`BdaParams::mirrored`]). Without it a flipped
    /// image is lifted back to the true positions, so every object keeps its position and
    /// heading while its appearance is mirrored: a car crossing the view looks as if it drove
    /// the other way, and its heading cannot be learnt from it. Not in the reference (whose
    /// released configs flip nothing).
    pub mirror: bool,
}

impl AugmentConfig {
    pub fn validate(&self) -> Result<(), ParamError> {
        self.ida.validate().map_err(|e| e.within("ida"))?;
        self.bda.validate().map_err(|e| e.within("bda"))?;
        if self.mirror && (self.bda.flip_dx_prob > 0.0 || self.bda.flip_dy_prob > 0.0) {
            return Err(ParamError::new(
                "bda.flip_dy_prob",
                format!(
                    "{} (flip_dx_prob {})",
                    self.bda.flip_dy_prob, self.bda.flip_dx_prob
                ),
                "0 for both with `mirror`: the BEV flip is then tied to the image flip",
            ));
        }
        self.perturbation
            .validate()
            .map_err(|e| e.within("perturbation"))
    }

    /// Parses and validates a JSON config; errors name the file (and, for syntax errors, the
    /// line).
    pub fn from_json(text: &str, path: impl AsRef<Path>) -> crate::Result<Self> {
        let path = path.as_ref();
        let cfg: AugmentConfig = crate::error::parse_json_object(text, path)?;
        cfg.validate().map_err(|e| e.in_file(path))?;
        Ok(cfg)
    }
}
