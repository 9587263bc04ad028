//! mmdet3d `SECONDFPN`: one deblock per input level, outputs concatenated along channels
//! (architecture.md §1 for the image neck, §4 for the BEV neck, which reuses this module).
//!
//! Deblock `i` (`deblocks.{i}.0` conv, `deblocks.{i}.1` BN, then ReLU):
//! - `upsample_strides[i] ≥ 1` (and not `use_conv_for_no_stride` at exactly 1):
//!   ConvTranspose2d with kernel = stride = s;
//! - otherwise Conv2d with kernel = stride = round(1/s).
//!
//! Convs have no bias; BN eps 1e-3, momentum 0.01 (mmdet3d's `norm_cfg`). Init as mmdet3d:
//! Kaiming (normal, fan_out) on the transposed convs, PyTorch default on the strided convs,
//! BN γ = 1.

use crate::nn::{
    BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, ConvInit, ConvTranspose2d,
    ConvTranspose2dConfig, CountParams,
};
use crate::vocabulary::{in_range, ConfigError};
use candle_core::{bail, Module, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// Constructor settings of a [`SecondFpn`].
#[derive(Debug, Clone, PartialEq)]
pub struct SecondFpnConfig {
    pub in_channels: Vec<usize>,
    pub out_channels: Vec<usize>,
    pub upsample_strides: Vec<f64>,
    /// mmdet3d's `use_conv_for_no_stride`: stride 1 becomes a 1×1 Conv2d instead of a
    /// ConvTranspose2d (same maths, different weight layout).
    pub use_conv_for_no_stride: bool,
    pub bn: BatchNormConfig,
}

impl SecondFpnConfig {
    /// The image neck (architecture.md §1): C2..C5 of a ResNet-50/101 → 4×128 at stride 16.
    pub fn image_neck(in_channels: [usize; 4]) -> Self {
        SecondFpnConfig {
            in_channels: in_channels.to_vec(),
            out_channels: vec![128; 4],
            upsample_strides: vec![0.25, 0.5, 1.0, 2.0],
            use_conv_for_no_stride: false,
            bn: BatchNormConfig::EPS1E3_MOM001,
        }
    }

    pub fn validate(&self) -> Result<()> {
        let n = self.in_channels.len();
        if n == 0 || self.out_channels.len() != n || self.upsample_strides.len() != n {
            bail!(
                "SECONDFPN: in_channels {:?}, out_channels {:?} and upsample_strides {:?} must \
                 have the same non-zero length",
                self.in_channels,
                self.out_channels,
                self.upsample_strides
            );
        }
        for (i, &s) in self.upsample_strides.iter().enumerate() {
            let ok = if s >= 1.0 {
                s.fract() == 0.0
            } else {
                s > 0.0 && ((1.0 / s) - (1.0 / s).round()).abs() < 1e-9
            };
            if !s.is_finite() || !ok {
                bail!(
                    "SECONDFPN: upsample_strides[{i}] = {s} must be a positive integer or the \
                     reciprocal of one"
                );
            }
        }
        if self
            .in_channels
            .iter()
            .chain(&self.out_channels)
            .any(|&c| c == 0)
        {
            bail!("SECONDFPN: channel counts must be >= 1");
        }
        Ok(())
    }

    pub fn total_out_channels(&self) -> usize {
        self.out_channels.iter().sum()
    }
}

/// The resampling conv of a deblock.
#[derive(Debug, Clone)]
pub enum Resample {
    Up(ConvTranspose2d),
    Down(Conv2d),
}

impl Module for Resample {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Resample::Up(c) => c.forward(x),
            Resample::Down(c) => c.forward(x),
        }
    }
}

impl CountParams for Resample {
    fn num_params(&self) -> usize {
        match self {
            Resample::Up(c) => c.num_params(),
            Resample::Down(c) => c.num_params(),
        }
    }
}

/// `deblocks.{i}`: resample → BN → ReLU.
#[derive(Debug, Clone)]
pub struct Deblock {
    pub resample: Resample,
    pub bn: BatchNorm,
}

impl ModuleT for Deblock {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&self.resample.forward(x)?, train)
    }
}

impl CountParams for Deblock {
    fn num_params(&self) -> usize {
        self.resample.num_params() + self.bn.num_params()
    }
}

/// mmdet3d `SECONDFPN`.
#[derive(Debug, Clone)]
pub struct SecondFpn {
    cfg: SecondFpnConfig,
    pub deblocks: Vec<Deblock>,
}

impl SecondFpn {
    pub fn new(cfg: SecondFpnConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let mut deblocks = Vec::with_capacity(cfg.in_channels.len());
        for i in 0..cfg.in_channels.len() {
            let (cin, cout, s) = (
                cfg.in_channels[i],
                cfg.out_channels[i],
                cfg.upsample_strides[i],
            );
            let dvb = vb.pp("deblocks").pp(i);
            let resample = if s > 1.0 || (s == 1.0 && !cfg.use_conv_for_no_stride) {
                let k = s as usize;
                Resample::Up(ConvTranspose2d::new(
                    cin,
                    cout,
                    k,
                    ConvTranspose2dConfig {
                        stride: k,
                        bias: false,
                        init: ConvInit::KaimingNormalFanOut,
                        ..Default::default()
                    },
                    dvb.pp("0"),
                )?)
            } else {
                let k = (1.0 / s).round() as usize;
                Resample::Down(Conv2d::new(
                    cin,
                    cout,
                    k,
                    Conv2dConfig::default().stride(k).bias(false),
                    dvb.pp("0"),
                )?)
            };
            let bn = BatchNorm::new(cout, cfg.bn, dvb.pp("1"))?;
            deblocks.push(Deblock { resample, bn });
        }
        Ok(SecondFpn { cfg, deblocks })
    }

    pub fn config(&self) -> &SecondFpnConfig {
        &self.cfg
    }

    /// `xs[i]` goes through deblock `i`; the results (which must share one spatial size) are
    /// concatenated along channels.
    pub fn forward_t(&self, xs: &[Tensor], train: bool) -> Result<Tensor> {
        if xs.len() != self.deblocks.len() {
            bail!(
                "SECONDFPN: {} inputs for {} deblocks",
                xs.len(),
                self.deblocks.len()
            );
        }
        let ups = xs
            .iter()
            .zip(&self.deblocks)
            .map(|(x, d)| d.forward_t(x, train))
            .collect::<Result<Vec<_>>>()?;
        let hw = ups[0].dims()[2..].to_vec();
        for (i, u) in ups.iter().enumerate() {
            if u.dims()[2..] != hw[..] {
                bail!(
                    "SECONDFPN: level {i} comes out {:?}, level 0 {:?}; the strides don't bring \
                     the inputs to one size",
                    &u.dims()[2..],
                    hw
                );
            }
        }
        if ups.len() == 1 {
            return Ok(ups[0].clone());
        }
        Tensor::cat(&ups, 1)
    }
}

impl CountParams for SecondFpn {
    fn num_params(&self) -> usize {
        self.deblocks.num_params()
    }
}

// ---------------------------------------------------------------------------------------------
// Config
// ---------------------------------------------------------------------------------------------

/// The image neck (mmdet3d `SECONDFPN` on C2..C5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageNeckConfig {
    /// Upsample stride per input level; < 1 means a strided conv with k = s = 1/stride.
    pub upsample_strides: Vec<f64>,
    pub out_channels: Vec<usize>,
}

impl Default for ImageNeckConfig {
    fn default() -> Self {
        ImageNeckConfig {
            upsample_strides: vec![0.25, 0.5, 1.0, 2.0],
            out_channels: vec![128; 4],
        }
    }
}

impl ImageNeckConfig {
    pub fn total_channels(&self) -> usize {
        self.out_channels.iter().sum()
    }

    pub(crate) fn validate(&self) -> std::result::Result<(), ConfigError> {
        if self.upsample_strides.len() != 4 {
            return Err(ConfigError::new(
                "upsample_strides",
                format!("{:?}", self.upsample_strides),
                "4 values, one per backbone stage C2..C5",
            ));
        }
        if self.out_channels.len() != 4 {
            return Err(ConfigError::new(
                "out_channels",
                format!("{:?}", self.out_channels),
                "4 values, one per backbone stage C2..C5",
            ));
        }
        for (i, s) in self.upsample_strides.iter().enumerate() {
            let ok = [0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0].contains(s);
            if !ok {
                return Err(ConfigError::new(
                    format!("upsample_strides[{i}]"),
                    s.to_string(),
                    "one of 0.125, 0.25, 0.5, 1, 2, 4, 8",
                ));
            }
        }
        for (i, c) in self.out_channels.iter().enumerate() {
            in_range(&format!("out_channels[{i}]"), *c, 1, 4096)?;
        }
        Ok(())
    }
}
