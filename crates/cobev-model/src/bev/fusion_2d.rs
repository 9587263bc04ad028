//! The paper's "2D BEV" rows of the fusion ablation (Tab. "BEV feature fusion"): each volume is
//! reduced to its own BEV map first, and the two maps are fused in 2-D. Neither module exists in
//! the released code; they are built from their papers' published designs, with the parameter
//! names of the authors' PyTorch code under each branch:
//!
//! - both: `img_volume_pp.*` reduces D and `pts_volume_pp.*` reduces H (the same
//!   [`VolumeReduce`] C → C the 3-D fusers run once, here once per branch), giving `D_bev`,
//!   `H_bev` `[B, C, Y, X]`;
//! - [`Cbam2dFuser`] (`cbam2d`; CBAM, Woo et al. 2018, as the reference's 3-D `CBAMFusionV2`
//!   applies it): CBAM with reduction ratio 5 on `G = cat[D_bev, H_bev]` — channel gate
//!   `σ(MLP(avg G) + MLP(max G))` (`cbam.ChannelGate.mlp.{1,3}`, 2C → 2C/5 → 2C), then the
//!   spatial gate `σ(BN(Conv7×7([max_c, mean_c])))` (`cbam.SpatialGate.spatial.{conv,bn}`) —
//!   and the two C-channel halves of the gated `G` summed;
//! - [`AffFuser`] (`aff`; Attentional Feature Fusion, Dai et al. 2021, `AFF` of open-aff):
//!   `Z = D_bev + H_bev`, `w = σ(L(Z) + G(Z))` with the local context `L` (1×1 conv C → C/4, BN,
//!   ReLU, 1×1 conv → C, BN: `aff.local_att.{0,1,3,4}`) and the same on the global average pool
//!   (`aff.global_att.{1,2,4,5}`), then `2·w·D_bev + 2·(1 − w)·H_bev` (open-aff's factor 2).
//!
//! Hidden widths are `max(1, ⌊channels / r⌋)`, so narrow test models stay buildable.

use candle_core::{Module, ModuleT, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use cobev_ops::relu::relu;

use crate::bev::cfs::blend;
use crate::bev::volume_reduction::VolumeReduce;
use crate::nn::conv2d::{Conv2d, Conv2dConfig};
use crate::nn::{BatchNorm, BatchNormConfig, CountParams};

/// CBAM's reduction ratio in the reference's `CBAMFusionV2`.
const CBAM_RATIO: usize = 5;
/// AFF's default reduction ratio (open-aff).
const AFF_RATIO: usize = 4;

fn hidden(channels: usize, ratio: usize) -> usize {
    (channels / ratio).max(1)
}

/// Each branch reduced to its own BEV map.
#[derive(Debug, Clone)]
struct BranchReductions {
    img_volume_pp: VolumeReduce,
    pts_volume_pp: VolumeReduce,
}

impl BranchReductions {
    fn new(channels: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(BranchReductions {
            img_volume_pp: VolumeReduce::new(channels, channels, vb.pp("img_volume_pp"))?,
            pts_volume_pp: VolumeReduce::new(channels, channels, vb.pp("pts_volume_pp"))?,
        })
    }
    fn forward_t(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        Ok((
            self.img_volume_pp.forward_t(d, train)?,
            self.pts_volume_pp.forward_t(h, train)?,
        ))
    }
    fn num_params(&self) -> usize {
        self.img_volume_pp.num_params() + self.pts_volume_pp.num_params()
    }
}

/// 2-D CBAM fusion of the two BEV maps (module docs).
#[derive(Debug, Clone)]
pub struct Cbam2dFuser {
    branches: BranchReductions,
    mlp1: Linear,
    mlp3: Linear,
    spatial_conv: Conv2d,
    spatial_bn: BatchNorm,
}

impl Cbam2dFuser {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let g = 2 * channels;
        let cbam = vb.pp("cbam");
        let mlp = cbam.pp("ChannelGate").pp("mlp");
        let spatial = cbam.pp("SpatialGate").pp("spatial");
        Ok(Cbam2dFuser {
            branches: BranchReductions::new(channels, &vb)?,
            mlp1: candle_nn::linear(g, hidden(g, CBAM_RATIO), mlp.pp(1))?,
            mlp3: candle_nn::linear(hidden(g, CBAM_RATIO), g, mlp.pp(3))?,
            spatial_conv: Conv2d::new(
                2,
                1,
                7,
                Conv2dConfig::default().padding(3).bias(false),
                spatial.pp("conv"),
            )?,
            spatial_bn: BatchNorm::new(
                1,
                BatchNormConfig::default().with_momentum(0.01),
                spatial.pp("bn"),
            )?,
        })
    }

    pub fn forward_t(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<Tensor> {
        let (d, h) = self.branches.forward_t(d, h, train)?;
        let g = Tensor::cat(&[&d, &h], 1)?;
        let (b, c2, _, _) = g.dims4()?;
        let flat = g.flatten_from(2)?;
        let mlp = |v: &Tensor| self.mlp3.forward(&relu(&self.mlp1.forward(v)?)?);
        let channel = (mlp(&flat.mean(2)?)? + mlp(&flat.max(2)?)?)?;
        let g = g.broadcast_mul(&candle_nn::ops::sigmoid(&channel)?.reshape((b, c2, 1, 1))?)?;
        let pooled = Tensor::cat(&[g.max_keepdim(1)?, g.mean_keepdim(1)?], 1)?;
        let spatial = pooled
            .apply(&self.spatial_conv)?
            .apply_t(&self.spatial_bn, train)?;
        let g = g.broadcast_mul(&candle_nn::ops::sigmoid(&spatial)?)?;
        let c = c2 / 2;
        g.narrow(1, 0, c)? + g.narrow(1, c, c)?
    }
}

impl CountParams for Cbam2dFuser {
    fn num_params(&self) -> usize {
        self.branches.num_params()
            + self.mlp1.num_params()
            + self.mlp3.num_params()
            + self.spatial_conv.num_params()
            + self.spatial_bn.num_params()
    }
}

/// One context branch of AFF: 1×1 conv → BN → ReLU → 1×1 conv → BN.
#[derive(Debug, Clone)]
struct AffContext {
    conv_a: Conv2d,
    bn_a: BatchNorm,
    conv_b: Conv2d,
    bn_b: BatchNorm,
}

impl AffContext {
    /// `first` is the index of the first conv in the reference's `nn.Sequential` (the global
    /// branch starts with its pooling at 0).
    fn new(channels: usize, first: usize, vb: VarBuilder) -> Result<Self> {
        let inter = hidden(channels, AFF_RATIO);
        let bn = BatchNormConfig::default();
        let conv = Conv2dConfig::default();
        Ok(AffContext {
            conv_a: Conv2d::new(channels, inter, 1, conv, vb.pp(first))?,
            bn_a: BatchNorm::new(inter, bn, vb.pp(first + 1))?,
            conv_b: Conv2d::new(inter, channels, 1, conv, vb.pp(first + 3))?,
            bn_b: BatchNorm::new(channels, bn, vb.pp(first + 4))?,
        })
    }
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn_a
            .forward_relu_t(&x.apply(&self.conv_a)?, train)?
            .apply(&self.conv_b)?
            .apply_t(&self.bn_b, train)
    }
    fn num_params(&self) -> usize {
        self.conv_a.num_params()
            + self.bn_a.num_params()
            + self.conv_b.num_params()
            + self.bn_b.num_params()
    }
}

/// 2-D Attentional Feature Fusion of the two BEV maps (module docs).
#[derive(Debug, Clone)]
pub struct AffFuser {
    branches: BranchReductions,
    local_att: AffContext,
    global_att: AffContext,
}

impl AffFuser {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let aff = vb.pp("aff");
        Ok(AffFuser {
            branches: BranchReductions::new(channels, &vb)?,
            local_att: AffContext::new(channels, 0, aff.pp("local_att"))?,
            global_att: AffContext::new(channels, 1, aff.pp("global_att"))?,
        })
    }

    pub fn forward_t(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<Tensor> {
        let (d, h) = self.branches.forward_t(d, h, train)?;
        let z = (&d + &h)?;
        let local = self.local_att.forward_t(&z, train)?;
        let global = self
            .global_att
            .forward_t(&z.mean_keepdim(3)?.mean_keepdim(2)?, train)?;
        let w = candle_nn::ops::sigmoid(&local.broadcast_add(&global)?)?;
        blend(&w, &d, &h)? * 2.0
    }
}

impl CountParams for AffFuser {
    fn num_params(&self) -> usize {
        self.branches.num_params() + self.local_att.num_params() + self.global_att.num_params()
    }
}
