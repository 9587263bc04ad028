//! Photometric normalisation of the network input, exactly as the reference does it
//! (geometry.md §2 item 3): the RGB image goes through mmcv `imnormalize(img, mean, std,
//! to_rgb=True)`, which swaps channels as if the input were BGR, so the network sees **B, G, R**;
//! then channel *position* i is normalised with `mean[i]`, `std[i]` (123.675/58.395 on the blue
//! channel, and so on). The result is f32 CHW.
//!
//! mmcv computes `(x − mean) · (1/std)` in float32; this does the same arithmetic in f64 and
//! rounds once, which differs from it by at most 1 ulp.

use crate::vocabulary::{check_pos, in_range_f64, ConfigError};
use candle_core::{bail, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

/// Interleaved RGB `u8` pixels (`width·height·3`, row-major, as `image::RgbImage::as_raw`) →
/// normalised CHW f32 in the configured channel order.
pub fn normalize_rgb(
    rgb: &[u8],
    width: usize,
    height: usize,
    cfg: &ImageConfig,
) -> Result<Vec<f32>> {
    let n = width * height;
    if rgb.len() != n * 3 {
        bail!(
            "normalize_rgb: {} bytes for a {width}x{height} RGB image (expected {})",
            rgb.len(),
            n * 3
        );
    }
    if cfg.std.iter().any(|&s| !(s > 0.0 && s.is_finite()))
        || cfg.mean.iter().any(|m| !m.is_finite())
    {
        bail!(
            "normalize_rgb: mean {:?} / std {:?} must be finite and std > 0",
            cfg.mean,
            cfg.std
        );
    }
    // Source RGB channel feeding each output position.
    let src: [usize; 3] = match cfg.channel_order {
        ChannelOrder::Bgr => [2, 1, 0],
        ChannelOrder::Rgb => [0, 1, 2],
    };
    let mut out = vec![0f32; 3 * n];
    for (c, plane) in out.chunks_mut(n).enumerate() {
        let (mean, inv_std) = (cfg.mean[c], 1.0 / cfg.std[c]);
        for (p, v) in plane.iter_mut().enumerate() {
            *v = ((rgb[3 * p + src[c]] as f64 - mean) * inv_std) as f32;
        }
    }
    Ok(out)
}

/// [`normalize_rgb`] as a `[3, height, width]` f32 tensor.
pub fn image_tensor(
    rgb: &[u8],
    width: usize,
    height: usize,
    cfg: &ImageConfig,
    device: &Device,
) -> Result<Tensor> {
    Tensor::from_vec(
        normalize_rgb(rgb, width, height, cfg)?,
        (3, height, width),
        device,
    )
}

// ---------------------------------------------------------------------------------------------
// Config
// ---------------------------------------------------------------------------------------------

/// Channel order of the normalised network input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ChannelOrder {
    /// mmcv `imnormalize(to_rgb=True)` on an RGB image: the network sees B, G, R
    /// (geometry.md §2 item 3). Required for reference weights.
    #[default]
    Bgr,
    Rgb,
}

/// Normalisation of the network input (its size and stride live in [`FrustumConfig`](crate::lifting::frustum::FrustumConfig)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageConfig {
    /// Per-channel mean and std, indexed by the channel *position* of the network input
    /// (after the channel reordering), as mmcv applies them.
    pub mean: [f64; 3],
    pub std: [f64; 3],
    pub channel_order: ChannelOrder,
}

impl Default for ImageConfig {
    fn default() -> Self {
        ImageConfig {
            mean: [123.675, 116.28, 103.53],
            std: [58.395, 57.12, 57.375],
            channel_order: ChannelOrder::Bgr,
        }
    }
}

impl ImageConfig {
    pub(crate) fn validate(&self) -> std::result::Result<(), ConfigError> {
        for i in 0..3 {
            in_range_f64(&format!("mean[{i}]"), self.mean[i], -1e4, 1e4)?;
            check_pos(&format!("std[{i}]"), self.std[i], 1e4)?;
        }
        Ok(())
    }
}
