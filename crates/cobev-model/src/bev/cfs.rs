//! Complementary Feature Selection (paper §III-C, Fig. "fusion", Eqs. `cfs_g` … `cfs_f_bev`):
//! selects, from the depth volume F̂_depth and the height volume F̂_height, the features that
//! make the BEV map.
//!
//! 1. **Global (channel) selection**: `g = W₂(W₁(P₃d(F̂_d ⊕ F̂_h)))` for the 3-D average and max
//!    pools, `a₁ = σ(g_avg + g_max)` (one value per channel), `F¹ = a₁ ⊙ F̂_d + (1 − a₁) ⊙ F̂_h`.
//! 2. **Local (voxel) selection**: `a₂ = σ(G(P_c(F¹)))` with `P_c` the channel-wise [max, mean]
//!    and `G` a 7×7×7 convolution (+ BN, as the code), `F² = a₂ ⊙ F̂_d + (1 − a₂) ⊙ F̂_h`.
//! 3. **Output**: `F_bev = G_fuse(F¹ + F²)` ([`CfsVariant::Paper`], the skip connection the
//!    paper describes) or `G_fuse(F²)` ([`CfsVariant::Reference`], what `CFS3d` returns). G_fuse
//!    is the volume reduction ([`crate::bev::volume_reduction`]).
//!
//! Shared by both variants, following the released code where the paper is silent
//! (`docs/paper-vs-reference.md`):
//! * `W₁: 2C → 2C/r`, ReLU, `W₂: 2C/r → C` with bias (`ChannelGate3d.mlp.1/.3`), r = 10 by
//!   default. The paper calls W₂ "dimension increasing"; its Eq. `cfs_f1` applies a₁ to the
//!   C-channel volumes, which only type-checks with C outputs, so both variants use C.
//! * Each volume first goes through a 7³ conv + BN(eps 1e-3, momentum 0.01) + ReLU encoder
//!   (`img_enc` for depth, `pts_enc` for height). The paper does not draw them, but its "+14.1 M"
//!   fusion parameters (its parameter table) only add up with them.
//!
//! Parameter names are the reference's: `img_enc.0.weight`, `cbam3d_fusion.ChannelGate3d.mlp.1.weight`,
//! `cbam3d_fusion.SpatialGate3d.spatial.conv.weight`, `cbam3d_fusion.SpatialGate3d.spatial.bn.*`,
//! `volume_pp.model.*`.

use candle_core::{Module, ModuleT, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use cobev_ops::relu::relu;
use serde::{Deserialize, Serialize};

use crate::bev::volume_reduction::VolumeReduce;
use crate::nn::conv3d::Conv3d;
use crate::nn::{BatchNorm, BatchNormConfig, CountParams};

// ---------------------------------------------------------------------------------------------
// Config section (re-exported by `crate::config`)
// ---------------------------------------------------------------------------------------------

/// Which CFS the detector builds (architecture.md §3, "How the paper's CFS differs").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CfsVariant {
    /// The paper: G_fuse(F1 + F2), a skip connection over the two selection stages.
    #[default]
    Paper,
    /// The released code: F2 only.
    Reference,
}

/// `w ⊙ d + (1 − w) ⊙ h` with `w` broadcast (per channel or per voxel), as the reference writes it.
pub fn blend(w: &Tensor, d: &Tensor, h: &Tensor) -> Result<Tensor> {
    w.broadcast_mul(d)? + w.affine(-1.0, 1.0)?.broadcast_mul(h)?
}

/// The 7³ volume encoder of CFS (and of the other fusers, `crate::bev::fusion`): Conv3d (no bias, `.0`) → BN3d(eps 1e-3, momentum 0.01,
/// `.1`) → ReLU.
#[derive(Debug, Clone)]
pub struct Encoder3d {
    conv: Conv3d,
    bn: BatchNorm,
}

impl Encoder3d {
    pub fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Encoder3d {
            conv: Conv3d::cubic(c_in, c_out, 7, 1, 3, false, vb.pp("0"))?,
            bn: BatchNorm::new(c_out, BatchNormConfig::EPS1E3_MOM001, vb.pp("1"))?,
        })
    }
}

impl ModuleT for Encoder3d {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&x.apply(&self.conv)?, train)
    }
}

impl CountParams for Encoder3d {
    fn num_params(&self) -> usize {
        self.conv.num_params() + self.bn.num_params()
    }
}

/// Stage 1's gate: `a₁ = σ(MLP(avg(x)) + MLP(max(x)))` over the X, Y, Z of the concatenated
/// volumes (`ChannelGate3d`). `x` `[B, 2C, X, Y, Z]` → `[B, C, 1, 1, 1]`.
#[derive(Debug, Clone)]
pub struct ChannelGate3d {
    fc1: Linear,
    fc2: Linear,
}

impl ChannelGate3d {
    /// `gate_channels` = 2C; hidden = 2C / r (integer division, as the code), output C.
    pub fn new(gate_channels: usize, reduction_ratio: usize, vb: VarBuilder) -> Result<Self> {
        let hidden = gate_channels / reduction_ratio.max(1);
        if hidden == 0 || !gate_channels.is_multiple_of(2) {
            candle_core::bail!(
                "ChannelGate3d {}: {gate_channels} gate channels with r = {reduction_ratio} leave no hidden unit (or are odd)",
                vb.prefix()
            );
        }
        let mlp = vb.pp("mlp");
        Ok(ChannelGate3d {
            fc1: candle_nn::linear(gate_channels, hidden, mlp.pp(1))?,
            fc2: candle_nn::linear(hidden, gate_channels / 2, mlp.pp(3))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, _, _, _, _) = x.dims5()?;
        let flat = x.flatten_from(2)?;
        let mlp = |v: &Tensor| self.fc2.forward(&relu(&self.fc1.forward(v)?)?);
        let g = (mlp(&flat.mean(2)?)? + mlp(&flat.max(2)?)?)?;
        let c = g.dim(1)?;
        candle_nn::ops::sigmoid(&g)?.reshape((b, c, 1, 1, 1))
    }
}

impl CountParams for ChannelGate3d {
    fn num_params(&self) -> usize {
        self.fc1.num_params() + self.fc2.num_params()
    }
}

/// Stage 2's gate: `a₂ = σ(BN(Conv7³([max_c x, mean_c x])))` (`SpatialGate3d`; conv without
/// bias, BN eps 1e-5, momentum 0.01). `x` `[B, C, X, Y, Z]` → `[B, 1, X, Y, Z]`.
#[derive(Debug, Clone)]
pub struct SpatialGate3d {
    conv: Conv3d,
    bn: BatchNorm,
}

impl SpatialGate3d {
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let s = vb.pp("spatial");
        Ok(SpatialGate3d {
            conv: Conv3d::cubic(2, 1, 7, 1, 3, false, s.pp("conv"))?,
            bn: BatchNorm::new(
                1,
                BatchNormConfig::default().with_momentum(0.01),
                s.pp("bn"),
            )?,
        })
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let pooled = Tensor::cat(&[x.max_keepdim(1)?, x.mean_keepdim(1)?], 1)?;
        candle_nn::ops::sigmoid(&pooled.apply(&self.conv)?.apply_t(&self.bn, train)?)
    }
}

impl CountParams for SpatialGate3d {
    fn num_params(&self) -> usize {
        self.conv.num_params() + self.bn.num_params()
    }
}

/// The intermediate results of one CFS pass.
#[derive(Debug, Clone)]
pub struct CfsParts {
    /// a₁ `[B, C, 1, 1, 1]`.
    pub a1: Tensor,
    /// F¹ `[B, C, X, Y, Z]`.
    pub f1: Tensor,
    /// a₂ `[B, 1, X, Y, Z]`.
    pub a2: Tensor,
    /// F² `[B, C, X, Y, Z]`.
    pub f2: Tensor,
    /// What the variant hands to the volume reduction: F¹ + F² (paper) or F² (reference).
    pub selected: Tensor,
}

/// The two selection stages (`CFS3d`), on already-encoded volumes.
#[derive(Debug, Clone)]
pub struct Cfs3d {
    channel_gate: ChannelGate3d,
    spatial_gate: SpatialGate3d,
    variant: CfsVariant,
}

impl Cfs3d {
    /// `gate_channels` = 2C (both volumes concatenated).
    pub fn new(
        gate_channels: usize,
        reduction_ratio: usize,
        variant: CfsVariant,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Cfs3d {
            channel_gate: ChannelGate3d::new(
                gate_channels,
                reduction_ratio,
                vb.pp("ChannelGate3d"),
            )?,
            spatial_gate: SpatialGate3d::new(vb.pp("SpatialGate3d"))?,
            variant,
        })
    }

    pub fn variant(&self) -> CfsVariant {
        self.variant
    }

    /// Both stages on the depth volume `d` and the height volume `h` (`[B, C, X, Y, Z]`).
    pub fn parts(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<CfsParts> {
        let a1 = self.channel_gate.forward(&Tensor::cat(&[d, h], 1)?)?;
        let f1 = blend(&a1, d, h)?;
        let a2 = self.spatial_gate.forward_t(&f1, train)?;
        let f2 = blend(&a2, d, h)?;
        let selected = match self.variant {
            CfsVariant::Paper => (&f1 + &f2)?,
            CfsVariant::Reference => f2.clone(),
        };
        Ok(CfsParts {
            a1,
            f1,
            a2,
            f2,
            selected,
        })
    }

    pub fn forward_t(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<Tensor> {
        Ok(self.parts(d, h, train)?.selected)
    }
}

impl CountParams for Cfs3d {
    fn num_params(&self) -> usize {
        self.channel_gate.num_params() + self.spatial_gate.num_params()
    }
}

/// The whole CFS fuser (`CFSFusion`): encoders, the two stages, the volume reduction.
/// `[B, C, X, Y, Z′]` × 2 → `[B, C, Y, X]`.
#[derive(Debug, Clone)]
pub struct CfsFusion {
    img_enc: Encoder3d,
    pts_enc: Encoder3d,
    cfs: Cfs3d,
    volume_pp: VolumeReduce,
}

/// [`CfsFusion`]'s intermediate results.
#[derive(Debug, Clone)]
pub struct CfsFusionParts {
    pub depth_encoded: Tensor,
    pub height_encoded: Tensor,
    pub cfs: CfsParts,
    pub bev: Tensor,
}

impl CfsFusion {
    pub fn new(
        channels: usize,
        reduction_ratio: usize,
        variant: CfsVariant,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(CfsFusion {
            img_enc: Encoder3d::new(channels, channels, vb.pp("img_enc"))?,
            pts_enc: Encoder3d::new(channels, channels, vb.pp("pts_enc"))?,
            cfs: Cfs3d::new(
                2 * channels,
                reduction_ratio,
                variant,
                vb.pp("cbam3d_fusion"),
            )?,
            volume_pp: VolumeReduce::new(channels, channels, vb.pp("volume_pp"))?,
        })
    }

    pub fn parts(&self, depth: &Tensor, height: &Tensor, train: bool) -> Result<CfsFusionParts> {
        let d = self.img_enc.forward_t(depth, train)?;
        let h = self.pts_enc.forward_t(height, train)?;
        let cfs = self.cfs.parts(&d, &h, train)?;
        let bev = self.volume_pp.forward_t(&cfs.selected, train)?;
        Ok(CfsFusionParts {
            depth_encoded: d,
            height_encoded: h,
            cfs,
            bev,
        })
    }

    pub fn forward_t(&self, depth: &Tensor, height: &Tensor, train: bool) -> Result<Tensor> {
        let d = self.img_enc.forward_t(depth, train)?;
        let h = self.pts_enc.forward_t(height, train)?;
        let v = self.cfs.forward_t(&d, &h, train)?;
        self.volume_pp.forward_t(&v, train)
    }
}

impl CountParams for CfsFusion {
    fn num_params(&self) -> usize {
        self.img_enc.num_params()
            + self.pts_enc.num_params()
            + self.cfs.num_params()
            + self.volume_pp.num_params()
    }
}
