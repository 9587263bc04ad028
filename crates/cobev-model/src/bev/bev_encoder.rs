//! The BEV encoder inside BEVHeight/CoBEV's head (architecture.md §4): a ResNet trunk on the
//! fused BEV map and a SECONDFPN over [input, L1, L2, L3], giving 256 channels at the BEV
//! resolution for the CenterPoint head.
//!
//! * `trunk` (mmdet `ResNet`, depth 18, in 80, `base_channels` 160, 3 stages with strides
//!   (1, 2, 2), out_indices (0, 1, 2)): stem Conv7×7/2 (no bias) + BN + ReLU, **no max-pool**
//!   (the reference deletes it), then 2 BasicBlocks per stage. From scratch, so mmdet's
//!   `zero_init_residual` applies: each block's last BN starts at γ = 0.
//! * `neck` (mmdet3d `SECONDFPN`, in [80, 160, 320, 640], upsample [1, 2, 4, 8], 64 each):
//!   ConvTranspose2d with kernel = stride (no bias) + BN (eps 1e-3, momentum 0.01) + ReLU per
//!   level, concatenated.
//!
//! Both reuse the image side's modules ([`crate::image::backbone::ResNet`], [`crate::image::neck::SecondFpn`]);
//! parameter names are `trunk.conv1.weight`, `trunk.layer2.0.downsample.0.weight`,
//! `neck.deblocks.3.0.weight`, … under the detector's `head.` prefix.

use candle_core::{bail, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::image::backbone::{ResNet, ResNetConfig};
use crate::image::neck::{SecondFpn, SecondFpnConfig};
use crate::nn::{BatchNormConfig, CountParams};
use crate::vocabulary::{in_range, ConfigError};

// ---------------------------------------------------------------------------------------------
// Config section (re-exported by `crate::config`)
// ---------------------------------------------------------------------------------------------

/// The BEV encoder: a ResNet trunk without max-pool plus a SECONDFPN on
/// [input, L1, L2, L3] (architecture.md §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BevEncoderConfig {
    /// Trunk depth: 18 or 34 (BasicBlocks).
    pub depth: usize,
    pub base_channels: usize,
    /// Per-stage strides; the number of stages is their count (1..=4).
    pub strides: Vec<usize>,
    /// SECONDFPN output channels per input ([input, L1, L2, …]); their sum feeds the head.
    pub neck_out_channels: Vec<usize>,
}

impl Default for BevEncoderConfig {
    fn default() -> Self {
        BevEncoderConfig {
            depth: 18,
            base_channels: 160,
            strides: vec![1, 2, 2],
            neck_out_channels: vec![64; 4],
        }
    }
}

impl BevEncoderConfig {
    /// Output channels of the trunk stages.
    pub fn stage_channels(&self) -> Vec<usize> {
        (0..self.strides.len())
            .map(|i| self.base_channels << i)
            .collect()
    }

    /// Overall stride of each neck input relative to the BEV map: [1, stem·s1, …].
    pub fn level_strides(&self) -> Vec<usize> {
        let mut out = vec![1];
        let mut s = 2; // the stem conv is 7×7 stride 2
        for st in &self.strides {
            s *= st;
            out.push(s);
        }
        out
    }

    pub fn out_channels(&self) -> usize {
        self.neck_out_channels.iter().sum()
    }

    pub(crate) fn validate(&self) -> std::result::Result<(), ConfigError> {
        if ![18, 34].contains(&self.depth) {
            return Err(ConfigError::new(
                "depth",
                self.depth.to_string(),
                "18 or 34 (BasicBlock trunks)",
            ));
        }
        in_range("base_channels", self.base_channels, 1, 1024)?;
        if !(1..=4).contains(&self.strides.len()) {
            return Err(ConfigError::new(
                "strides",
                format!("{:?}", self.strides),
                "1 to 4 stage strides",
            ));
        }
        for (i, s) in self.strides.iter().enumerate() {
            if ![1, 2].contains(s) {
                return Err(ConfigError::new(
                    format!("strides[{i}]"),
                    s.to_string(),
                    "1 or 2",
                ));
            }
        }
        if self.neck_out_channels.len() != self.strides.len() + 1 {
            return Err(ConfigError::new(
                "neck_out_channels",
                format!("{:?}", self.neck_out_channels),
                format!(
                    "{} values (the BEV input plus one per trunk stage)",
                    self.strides.len() + 1
                ),
            ));
        }
        for (i, c) in self.neck_out_channels.iter().enumerate() {
            in_range(&format!("neck_out_channels[{i}]"), *c, 1, 1024)?;
        }
        Ok(())
    }
}

/// The trunk's mmdet `ResNet` settings for a BEV map of `in_channels`.
pub fn trunk_config(cfg: &BevEncoderConfig, in_channels: usize) -> ResNetConfig {
    let n = cfg.strides.len();
    ResNetConfig {
        depth: cfg.depth,
        in_channels,
        stem_channels: cfg.base_channels,
        base_channels: cfg.base_channels,
        strides: cfg.strides.clone(),
        dilations: vec![1; n],
        out_indices: (0..n).collect(),
        frozen_stages: -1,
        norm_eval: false,
        with_maxpool: false,
        zero_init_residual: true,
        bn: BatchNormConfig::default(),
    }
}

/// The neck's mmdet3d `SECONDFPN` settings: the BEV input plus every trunk stage, each brought
/// back to the BEV resolution by a transposed conv with kernel = stride.
pub fn neck_config(cfg: &BevEncoderConfig, in_channels: usize) -> SecondFpnConfig {
    let mut ins = vec![in_channels];
    ins.extend(cfg.stage_channels());
    SecondFpnConfig {
        in_channels: ins,
        out_channels: cfg.neck_out_channels.clone(),
        upsample_strides: cfg.level_strides().iter().map(|&s| s as f64).collect(),
        use_conv_for_no_stride: false,
        bn: BatchNormConfig::EPS1E3_MOM001,
    }
}

/// Trunk + neck.
#[derive(Debug, Clone)]
pub struct BevEncoder {
    pub trunk: ResNet,
    pub neck: SecondFpn,
    /// Overall stride of the deepest stage (the BEV size must be a multiple of it).
    stride: usize,
}

impl BevEncoder {
    /// `vb` is the head's root: parameters go under `trunk` and `neck`.
    pub fn new(cfg: &BevEncoderConfig, in_channels: usize, vb: VarBuilder) -> Result<Self> {
        let trunk = ResNet::new(trunk_config(cfg, in_channels), vb.pp("trunk"))?;
        let neck = SecondFpn::new(neck_config(cfg, in_channels), vb.pp("neck"))?;
        let stride = *cfg.level_strides().last().unwrap_or(&1);
        Ok(BevEncoder {
            trunk,
            neck,
            stride,
        })
    }

    pub fn out_channels(&self) -> usize {
        self.neck.config().total_out_channels()
    }

    /// `x` [B, C, Y, X] → [B, Σ neck_out, Y, X].
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        if h % self.stride != 0 || w % self.stride != 0 {
            bail!(
                "BEV encoder: a {h}×{w} map is not a multiple of the trunk's stride {}",
                self.stride
            );
        }
        let stages = self.trunk.forward_t(x, train)?;
        let mut levels = Vec::with_capacity(stages.len() + 1);
        levels.push(x.clone());
        levels.extend(stages);
        self.neck.forward_t(&levels, train)
    }
}

impl CountParams for BevEncoder {
    fn num_params(&self) -> usize {
        self.trunk.num_params() + self.neck.num_params()
    }
}
