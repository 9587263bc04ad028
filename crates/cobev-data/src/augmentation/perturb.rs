//! Camera perturbation: the paper's robustness protocol (focal scale, roll and pitch noise with an
//! image warp that keeps pixels and calibration consistent) and the reference code's training
//! augmentation. Spec, with the reference's formulas: `data-specs/augmentation.md`.
//!
//! A perturbation changes the calibration as
//! * K′ = K with its top-left 2×2 block multiplied by the focal scale (principal point kept);
//! * ego→cam E′ = Rx(pitch)·Rz(roll)·E, rotations about the camera centre (Rz about the optical
//!   axis, Rx about the camera x axis, both as in [`crate::frames`]);
//!
//! and the ground plane, camera height and sensor2virtual follow from the new [`CameraCalib`].
//! The image is warped with the exact homography H = K′·Rx·Rz·K⁻¹ ([`WarpMethod::Exact`], the
//! default), or approximately as the reference's PIL code does it ([`WarpMethod::ReferencePil`]).

use crate::augmentation::params::{aug_rng, check_prob, check_value, ParamError, RngStream};
use crate::augmentation::warp;
use crate::frames::{rigid, rot_x, rot_z, CameraCalib, Vec3};
use image::RgbImage;
use nalgebra::Matrix3;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// One draw of the perturbation. Angles in degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraPerturbation {
    /// Multiplies fx, fy (and the skew); 1 = unchanged.
    pub focal_scale: f64,
    /// Rotation about the optical axis: E′ = Rz(roll)·E; positive turns the image content
    /// clockwise on screen (x right, y down).
    pub roll_deg: f64,
    /// Rotation about the camera x axis, applied after the roll: E′ = Rx(pitch)·Rz(roll)·E;
    /// positive moves the content up in the image (the camera tilts down).
    pub pitch_deg: f64,
}

impl Default for CameraPerturbation {
    fn default() -> Self {
        CameraPerturbation::IDENTITY
    }
}

/// How the image follows the perturbed calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum WarpMethod {
    /// The homography H = K′·Rx(pitch)·Rz(roll)·K⁻¹: every pixel lands exactly where the
    /// perturbed calibration projects its ray.
    #[default]
    Exact,
    /// The reference's PIL pipeline: scale by the focal ratio about the principal point (resize
    /// to (int(W·s), int(H·s)) and paste/crop at (int(cx·|1−s|), int(cy·|1−s|))), rotate by −roll
    /// about (int cx, int cy) and shift vertically by the truncated s_y. Approximate: it ignores
    /// the keystone of the pitch, the anisotropy of fx ≠ fy for the roll, and rounds shifts and
    /// centres to whole pixels (it is bilinear here where PIL's rotate is bicubic).
    ReferencePil,
}

impl CameraPerturbation {
    pub const IDENTITY: CameraPerturbation = CameraPerturbation {
        focal_scale: 1.0,
        roll_deg: 0.0,
        pitch_deg: 0.0,
    };

    pub fn is_identity(&self) -> bool {
        *self == CameraPerturbation::IDENTITY
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        check_value("focal_scale", self.focal_scale, 0.0, 100.0, true, false)?;
        check_value("roll_deg", self.roll_deg, -180.0, 180.0, false, false)?;
        check_value("pitch_deg", self.pitch_deg, -60.0, 60.0, false, false)
    }

    /// The camera-frame rotation Rx(pitch)·Rz(roll) (new camera coordinates from old).
    pub fn rotation(&self) -> Matrix3<f64> {
        rot_x(self.pitch_deg.to_radians()) * rot_z(self.roll_deg.to_radians())
    }

    /// K′: the top-left 2×2 block of K times the focal scale.
    pub fn perturb_k(&self, k: &Matrix3<f64>) -> Matrix3<f64> {
        let mut out = *k;
        for r in 0..2 {
            for c in 0..2 {
                out[(r, c)] *= self.focal_scale;
            }
        }
        out
    }

    /// The perturbed calibration: K′ and cam→ego′ = cam→ego·[Rᵀ | 0] (the inverse of
    /// E′ = [R | 0]·E). The camera centre in ego coordinates is unchanged.
    pub fn apply_calib(&self, calib: &CameraCalib) -> CameraCalib {
        CameraCalib {
            k: self.perturb_k(&calib.k),
            cam2ego: calib.cam2ego * rigid(&self.rotation().transpose(), &Vec3::zeros()),
            image_size: calib.image_size,
        }
    }

    /// H = K′·Rx(pitch)·Rz(roll)·K⁻¹, mapping an original pixel to where the perturbed camera
    /// sees the same ray.
    pub fn homography(&self, calib: &CameraCalib) -> Result<Matrix3<f64>, ParamError> {
        let k_inv = k_inverse(&calib.k)?;
        Ok(self.perturb_k(&calib.k) * self.rotation() * k_inv)
    }

    /// The reference's vertical shift s_y = trunc((K′·Rx(pitch)·K′⁻¹·(cx, cy, 1))_y − cy), not
    /// dehomogenised (≈ −fy′·pitch).
    pub fn reference_shift_y(&self, calib: &CameraCalib) -> Result<f64, ParamError> {
        let k2 = self.perturb_k(&calib.k);
        let k2_inv = k_inverse(&k2)?;
        let q = k2
            * rot_x(self.pitch_deg.to_radians())
            * k2_inv
            * Vec3::new(calib.cx(), calib.cy(), 1.0);
        Ok((q.y - calib.cy()).trunc())
    }

    /// The reference PIL pipeline as one affine map (original pixel → warped pixel, pixel
    /// centres at integers as for K). PIL works with pixel centres at half-integers, so the map
    /// is composed there and conjugated by the half-pixel shift.
    pub fn reference_affine(&self, calib: &CameraCalib) -> Result<Matrix3<f64>, ParamError> {
        let (w, h) = calib.image_size;
        let s = self.focal_scale;
        let (cx, cy) = (calib.cx(), calib.cy());
        // 1. Resize to (int(W·s), int(H·s)).
        let rw = (w as f64 * s) as i64;
        let rh = (h as f64 * s) as i64;
        if rw <= 0 || rh <= 0 {
            return Err(ParamError::new(
                "focal_scale",
                s.to_string(),
                "a scale that leaves at least one pixel",
            ));
        }
        let resize = affine(
            rw as f64 / w as f64,
            0.0,
            0.0,
            0.0,
            rh as f64 / h as f64,
            0.0,
        );
        // 2. Paste onto a W×H canvas at the offset (s ≤ 1) or crop a W×H window there (s > 1).
        let (ox, oy) = (
            (cx * (1.0 - s).abs()).trunc(),
            (cy * (1.0 - s).abs()).trunc(),
        );
        let sign = if s <= 1.0 { 1.0 } else { -1.0 };
        let paste = affine(1.0, 0.0, sign * ox, 0.0, 1.0, sign * oy);
        // 3. PIL rotate(−roll, center = (int cx, int cy), translate = (0, s_y)):
        //    out = R(roll)·(in − c) + c + (0, s_y), R(φ) = [[cos φ, −sin φ], [sin φ, cos φ]].
        let sy = self.reference_shift_y(calib)?;
        let (sn, cs) = self.roll_deg.to_radians().sin_cos();
        let (ccx, ccy) = (cx.trunc(), cy.trunc());
        let rotate = affine(
            cs,
            -sn,
            ccx - (cs * ccx - sn * ccy),
            sn,
            cs,
            ccy + sy - (sn * ccx + cs * ccy),
        );
        let pil = rotate * paste * resize;
        let half = affine(1.0, 0.0, 0.5, 0.0, 1.0, 0.5);
        let half_inv = affine(1.0, 0.0, -0.5, 0.0, 1.0, -0.5);
        Ok(half_inv * pil * half)
    }

    /// The original-pixel → warped-pixel map of `method`.
    pub fn image_map(
        &self,
        calib: &CameraCalib,
        method: WarpMethod,
    ) -> Result<Matrix3<f64>, ParamError> {
        match method {
            WarpMethod::Exact => self.homography(calib),
            WarpMethod::ReferencePil => self.reference_affine(calib),
        }
    }

    /// Warps an image taken with `calib` so that it matches `self.apply_calib(calib)` (exactly,
    /// or as the reference approximates it). The image must have the calibration's size; the
    /// output has the same size. Bilinear, black fill, antialiased when the focal scale is < 1.
    pub fn warp_image(
        &self,
        calib: &CameraCalib,
        img: &RgbImage,
        method: WarpMethod,
    ) -> Result<RgbImage, ParamError> {
        self.validate()?;
        if img.dimensions() != calib.image_size {
            return Err(ParamError::new(
                "image",
                format!("{}x{}", img.width(), img.height()),
                format!(
                    "the calibration's size {}x{}",
                    calib.image_size.0, calib.image_size.1
                ),
            ));
        }
        if self.is_identity() {
            return Ok(img.clone());
        }
        let m = self.image_map(calib, method)?;
        warp::warp_projective(img, &m, calib.image_size, true)
    }

    /// The perturbed calibration and the warped image together.
    pub fn apply(
        &self,
        calib: &CameraCalib,
        img: &RgbImage,
        method: WarpMethod,
    ) -> Result<(CameraCalib, RgbImage), ParamError> {
        let out = self.warp_image(calib, img, method)?;
        Ok((self.apply_calib(calib), out))
    }
}

fn affine(a: f64, b: f64, c: f64, d: f64, e: f64, f: f64) -> Matrix3<f64> {
    Matrix3::new(a, b, c, d, e, f, 0.0, 0.0, 1.0)
}

fn k_inverse(k: &Matrix3<f64>) -> Result<Matrix3<f64>, ParamError> {
    k.try_inverse()
        .filter(|m| m.iter().all(|v| v.is_finite()))
        .ok_or_else(|| ParamError::new("calib.k", format!("{k:?}"), "an invertible K"))
}

/// Which factors a perturbation config draws; a disabled factor stays at identity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerturbFactors {
    pub focal: bool,
    pub roll: bool,
    pub pitch: bool,
}

impl Default for PerturbFactors {
    fn default() -> Self {
        PerturbFactors::ALL
    }
}

impl PerturbFactors {
    pub const CLEAN: PerturbFactors = PerturbFactors {
        focal: false,
        roll: false,
        pitch: false,
    };
    pub const FOCAL: PerturbFactors = PerturbFactors {
        focal: true,
        ..PerturbFactors::CLEAN
    };
    pub const ROLL: PerturbFactors = PerturbFactors {
        roll: true,
        ..PerturbFactors::CLEAN
    };
    pub const PITCH: PerturbFactors = PerturbFactors {
        pitch: true,
        ..PerturbFactors::CLEAN
    };
    pub const ROLL_PITCH: PerturbFactors = PerturbFactors {
        roll: true,
        pitch: true,
        focal: false,
    };
    pub const ALL: PerturbFactors = PerturbFactors {
        focal: true,
        roll: true,
        pitch: true,
    };

    /// The six test conditions of the paper's robustness table, in its row order.
    pub const ROBUSTNESS_CONDITIONS: [(&'static str, PerturbFactors); 6] = [
        ("clean", PerturbFactors::CLEAN),
        ("focal", PerturbFactors::FOCAL),
        ("roll", PerturbFactors::ROLL),
        ("pitch", PerturbFactors::PITCH),
        ("roll+pitch", PerturbFactors::ROLL_PITCH),
        ("all", PerturbFactors::ALL),
    ];
}

/// How perturbations are drawn. The default is the paper's noise (focal ~ N(1, 0.2), roll and
/// pitch ~ N(0°, 1.67°)) with the exact warp, applied to a sample with probability 0.5 (the
/// reference's training rate; the paper does not state one).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerturbConfig {
    /// Probability that a sample is perturbed at all.
    pub prob: f64,
    /// σ of the focal scale around 1.
    pub focal_std: f64,
    /// σ of the roll around 0, degrees.
    pub roll_std_deg: f64,
    /// σ of the pitch around 0, degrees.
    pub pitch_std_deg: f64,
    pub factors: PerturbFactors,
    /// Guard against degenerate focal draws: a focal scale with |s − 1| ≥ this is re-drawn (a
    /// symmetric truncation, so the mean stays 1). With 0.8, scales lie in (0.2, 1.8).
    pub max_focal_deviation: f64,
    pub warp: WarpMethod,
}

/// Tries of the focal scale before it is clamped into the guard band. With the default band
/// (±0.8) even the largest allowed σ (1) fails a try with p ≈ 0.42, so a clamp has p < 1e-24;
/// only a band set far narrower than σ ever reaches it.
const FOCAL_REDRAWS: usize = 64;

impl Default for PerturbConfig {
    fn default() -> Self {
        PerturbConfig {
            prob: 0.5,
            focal_std: 0.2,
            roll_std_deg: 1.67,
            pitch_std_deg: 1.67,
            factors: PerturbFactors::ALL,
            max_focal_deviation: 0.8,
            warp: WarpMethod::Exact,
        }
    }
}

impl PerturbConfig {
    /// No perturbation.
    pub fn disabled() -> Self {
        PerturbConfig {
            prob: 0.0,
            ..PerturbConfig::default()
        }
    }

    /// The paper's test-time protocol for one condition of the robustness table: every sample
    /// perturbed, paper σ, only the given factors, exact warp.
    pub fn robustness(factors: PerturbFactors) -> Self {
        PerturbConfig {
            prob: 1.0,
            factors,
            ..PerturbConfig::default()
        }
    }

    /// The reference code's training augmentation: p = 0.5, focal σ 0.2, roll σ 2.0°, pitch
    /// σ 0.67°, the PIL-style warp.
    pub fn reference_training() -> Self {
        PerturbConfig {
            prob: 0.5,
            focal_std: 0.2,
            roll_std_deg: 2.0,
            pitch_std_deg: 0.67,
            factors: PerturbFactors::ALL,
            max_focal_deviation: 0.8,
            warp: WarpMethod::ReferencePil,
        }
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        check_prob("prob", self.prob)?;
        check_value("focal_std", self.focal_std, 0.0, 1.0, false, false)?;
        check_value("roll_std_deg", self.roll_std_deg, 0.0, 10.0, false, false)?;
        check_value("pitch_std_deg", self.pitch_std_deg, 0.0, 10.0, false, false)?;
        check_value(
            "max_focal_deviation",
            self.max_focal_deviation,
            0.0,
            1.0,
            true,
            true,
        )
    }

    /// Draws one perturbation. The generator always advances the same way whatever the toggles
    /// and the gate: u (gate), z_roll, z_pitch, then the focal scale (with its re-draws last),
    /// so the roll drawn for a sample is the same in the "roll", "roll+pitch" and "all"
    /// conditions.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> CameraPerturbation {
        let gate = rng.gen::<f64>() < self.prob;
        let z_roll: f64 = rng.sample(StandardNormal);
        let z_pitch: f64 = rng.sample(StandardNormal);
        let mut focal = 1.0;
        for _ in 0..FOCAL_REDRAWS {
            let z: f64 = rng.sample(StandardNormal);
            focal = 1.0 + self.focal_std * z;
            if (focal - 1.0).abs() < self.max_focal_deviation {
                break;
            }
        }
        let band = self.max_focal_deviation * (1.0 - 1e-9);
        let focal = focal.clamp(1.0 - band, 1.0 + band);
        if !gate {
            return CameraPerturbation::IDENTITY;
        }
        CameraPerturbation {
            focal_scale: if self.factors.focal { focal } else { 1.0 },
            roll_deg: if self.factors.roll {
                self.roll_std_deg * z_roll
            } else {
                0.0
            },
            pitch_deg: if self.factors.pitch {
                self.pitch_std_deg * z_pitch
            } else {
                0.0
            },
        }
    }

    /// The perturbation of sample `sample_index` under `seed` (stream
    /// [`RngStream::Perturbation`] of [`aug_rng`]).
    pub fn sample_for(&self, seed: u64, sample_index: u64) -> CameraPerturbation {
        self.sample(&mut aug_rng(seed, sample_index, RngStream::Perturbation))
    }
}
