//! Volume reduction (paper Eq. `cfs_f_bev`, G_fuse): 3-D residual blocks and convolutions with
//! stride 2 along the height axis squeeze a fused `[B, C, X, Y, Z′]` volume into the 2-D BEV map
//! `[B, C_out, Y, X]` (row = y, column = x, as the head indexes it: y·nx + x).
//!
//! The reference's `volume_reduce` / `volume_reduce_light` (`fusion_3d.py`),
//! parameter names included (`model.0.conv1.weight`,
//! `model.1.0.bias`, `model.1.1.running_var`, …):
//! `BB3d(C) → C3(C→2C) → BB3d(2C) → C3(2C→4C) → BB3d(4C) → C3(4C→C_out)`; the light variant
//! (CatFuser) keeps C in the first strided conv: `C → C → 2C → C_out`. Each C3 is a 3³ conv with
//! bias and stride (1, 1, 2), BN, ReLU, so Z′ = 8 → 4 → 2 → 1 and Z′ = 1 stays 1. The volume
//! must end at Z′ = 1 (the reference asserts it), which holds for Z′ ≤ 8.

use candle_core::{bail, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;
use cobev_ops::conv3d::Conv3dConfig;
use cobev_ops::relu::relu;

use crate::nn::conv3d::Conv3d;
use crate::nn::{BatchNorm, BatchNormConfig, CountParams};

/// 3×3×3 ResNet basic block (`BasicBlock3d`): conv (no bias) → BN → ReLU → conv → BN, plus the
/// identity, then ReLU. BN is torch-default (eps 1e-5, momentum 0.1); the reference's dropouts
/// are 0.
#[derive(Debug, Clone)]
pub struct BasicBlock3d {
    conv1: Conv3d,
    bn1: BatchNorm,
    conv2: Conv3d,
    bn2: BatchNorm,
}

impl BasicBlock3d {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let bn = BatchNormConfig::default();
        Ok(BasicBlock3d {
            conv1: Conv3d::cubic(channels, channels, 3, 1, 1, false, vb.pp("conv1"))?,
            bn1: BatchNorm::new(channels, bn, vb.pp("bn1"))?,
            conv2: Conv3d::cubic(channels, channels, 3, 1, 1, false, vb.pp("conv2"))?,
            bn2: BatchNorm::new(channels, bn, vb.pp("bn2"))?,
        })
    }
}

impl ModuleT for BasicBlock3d {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = x.apply(&self.conv1)?;
        let y = self
            .bn1
            .forward_relu_t(&y, train)?
            .apply(&self.conv2)?
            .apply_t(&self.bn2, train)?;
        relu(&(y + x)?)
    }
}

impl CountParams for BasicBlock3d {
    fn num_params(&self) -> usize {
        self.conv1.num_params()
            + self.bn1.num_params()
            + self.conv2.num_params()
            + self.bn2.num_params()
    }
}

/// The reference's `_get_conv`: Conv3d 3³ with bias, stride (1, 1, 2), padding 1 (`.0`) → BN
/// (`.1`) → ReLU. Halves Z′ (rounding up).
#[derive(Debug, Clone)]
pub struct HeightStridedConv3d {
    conv: Conv3d,
    bn: BatchNorm,
}

impl HeightStridedConv3d {
    pub fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        let cfg = Conv3dConfig {
            stride: [1, 1, 2],
            padding: [1, 1, 1],
        };
        Ok(HeightStridedConv3d {
            conv: Conv3d::new(c_in, c_out, [3, 3, 3], cfg, true, vb.pp("0"))?,
            bn: BatchNorm::new(c_out, BatchNormConfig::default(), vb.pp("1"))?,
        })
    }
}

impl ModuleT for HeightStridedConv3d {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&x.apply(&self.conv)?, train)
    }
}

impl CountParams for HeightStridedConv3d {
    fn num_params(&self) -> usize {
        self.conv.num_params() + self.bn.num_params()
    }
}

/// `volume_reduce` (or `volume_reduce_light`): see the module docs.
#[derive(Debug, Clone)]
pub struct VolumeReduce {
    blocks: [BasicBlock3d; 3],
    convs: [HeightStridedConv3d; 3],
}

impl VolumeReduce {
    /// `volume_reduce(c_in, c_out)`: widths c_in → 2·c_in → 4·c_in → c_out.
    pub fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Self::with_widths([c_in, 2 * c_in, 4 * c_in], c_out, vb)
    }

    /// `volume_reduce_light(c_in, c_out)` (CatFuser): widths c_in → c_in → 2·c_in → c_out.
    pub fn light(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Self::with_widths([c_in, c_in, 2 * c_in], c_out, vb)
    }

    fn with_widths(w: [usize; 3], c_out: usize, vb: VarBuilder) -> Result<Self> {
        let m = vb.pp("model");
        Ok(VolumeReduce {
            blocks: [
                BasicBlock3d::new(w[0], m.pp(0))?,
                BasicBlock3d::new(w[1], m.pp(2))?,
                BasicBlock3d::new(w[2], m.pp(4))?,
            ],
            convs: [
                HeightStridedConv3d::new(w[0], w[1], m.pp(1))?,
                HeightStridedConv3d::new(w[1], w[2], m.pp(3))?,
                HeightStridedConv3d::new(w[2], c_out, m.pp(5))?,
            ],
        })
    }

    /// The six stages' outputs, `[B, ·, X, Y, ·]` (the reference's `model.0` … `model.5`).
    pub fn stages(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let nz = x.dim(4)?;
        // Three halvings (rounding up) reach 1 exactly when Z′ ≤ 8.
        if !(1..=8).contains(&nz) {
            bail!(
                "volume reduction: Z′ = {nz} does not reach 1 after three stride-2 convs; \
                 it must be in 1..=8 (input {:?})",
                x.dims()
            );
        }
        let mut out = Vec::with_capacity(6);
        let mut h = x.clone();
        for (block, conv) in self.blocks.iter().zip(&self.convs) {
            h = block.forward_t(&h, train)?;
            out.push(h.clone());
            h = conv.forward_t(&h, train)?;
            out.push(h.clone());
        }
        Ok(out)
    }
}

impl ModuleT for VolumeReduce {
    /// `[B, C, X, Y, Z′]` → `[B, C_out, Y, X]`.
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let last = self
            .stages(x, train)?
            .pop()
            .expect("volume reduction has six stages");
        last.squeeze(4)?.transpose(2, 3)?.contiguous()
    }
}

impl CountParams for VolumeReduce {
    fn num_params(&self) -> usize {
        self.blocks.as_slice().num_params() + self.convs.as_slice().num_params()
    }
}
