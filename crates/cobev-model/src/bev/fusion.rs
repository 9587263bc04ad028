//! Fusion of the depth volume D and the height volume H into the BEV map (paper Tab. "fusion"
//! ablation; the reference's `fusion_3d.py`). Every fuser maps two `[B, C, X, Y, Z′]` volumes to one
//! `[B, C, Y, X]` map and is chosen by [`FusionConfig::method`]:
//!
//! | [`FusionMethod`] | module (reference name) | what it does |
//! |---|---|---|
//! | `Cfs` | [`CfsFusion`] (`CFSFusion`, `cbam`) | the paper's CFS, [`crate::bev::cfs`] |
//! | `Add` | [`AddFuser`] (`AddFuser`, `add`) | volume_reduce(D + H), no encoders |
//! | `Concat` | [`CatFuser`] (`CatFuser`, `cat`) | volume_reduce_light(cat[D, H]) |
//! | `Ca3d` | [`ChannelFusion`] (`ChannelFusion`, `channel`) | one weight per channel from the 3-D average pool |
//! | `Sa3d` | [`SpatialFusion`] (no released module) | one weight per voxel from a CBAM spatial gate |
//! | `VisFuser` | [`VisFuser`] (`VisFuser`, the released default) | one weight per voxel from a small conv net |
//! | `Cbam2d` | [`Cbam2dFuser`] (no released module) | each volume reduced to BEV, then 2-D CBAM on the two maps ([`crate::bev::fusion_2d`]) |
//! | `Aff` | [`AffFuser`] (no released module) | each volume reduced to BEV, then 2-D attentional feature fusion |
//!
//! `Sa3d`: the paper's "Spatial Attention₃D" row has no module in the released code (the notes
//! guess VisFuser, which exists here on its own). It is built as the spatial counterpart of
//! `Ca3d`: the CBAM spatial gate of CFS stage 2 (`σ(BN(Conv7³([max_c, mean_c])))`) on the
//! concatenated encoded volumes, then `w·D̃ + (1 − w)·H̃`. Parameter names:
//! `img_enc.*`, `pts_enc.*`, `SpatialGate3d.spatial.{conv,bn}.*`, `volume_pp.*`.
//!
//! D is the reference's `img_voxel_feats` (first argument), H its `pts_voxel_feats`.

use candle_core::{Module, ModuleT, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use cobev_ops::relu::relu;
use serde::{Deserialize, Serialize};

use crate::bev::cfs::{blend, CfsFusion, CfsVariant, Encoder3d, SpatialGate3d};
use crate::bev::fusion_2d::{AffFuser, Cbam2dFuser};
use crate::bev::volume_reduction::VolumeReduce;
use crate::nn::conv3d::Conv3d;
use crate::nn::{BatchNorm, BatchNormConfig, CountParams};
use crate::vocabulary::{in_range, ConfigError};

// ---------------------------------------------------------------------------------------------
// Config section (re-exported by `crate::config`)
// ---------------------------------------------------------------------------------------------

/// How the depth volume D and the height volume H are fused (architecture.md §3; paper fusion
/// ablation). The mapping of the paper's names to the code's modules is the one in the notes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FusionMethod {
    /// The paper's Complementary Feature Selection (the code's `cbam` → `CFSFusion`).
    #[default]
    Cfs,
    /// D + H (`add` → AddFuser).
    Add,
    /// cat[D, H] through a light volume reduction (`cat` → CatFuser).
    Concat,
    /// Channel Attention₃D (`channel` → ChannelFusion).
    Ca3d,
    /// Spatial Attention₃D: a per-voxel weight map from a CBAM spatial gate (fusion.rs; no
    /// released module — the notes guess VisFuser, which is `VisFuser` here).
    Sa3d,
    /// VisFuser, hard-wired in the released `CoBEV` model (`models/cobev.py`).
    VisFuser,
    /// The paper's 2-D BEV row "CBAM": each volume reduced to BEV, CBAM on the two maps
    /// (`bev/fusion_2d.rs`; no released module).
    Cbam2d,
    /// The paper's 2-D BEV row "Attention Feature Fusion" (AFF), likewise.
    Aff,
}

/// Fusion of the two volumes (hybrid lifting only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    pub method: FusionMethod,
    pub cfs_variant: CfsVariant,
    /// r of CFS stage 1's MLP (2C → 2C/r → C); the paper gives none, the code uses 10.
    pub cfs_reduction_ratio: usize,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            method: FusionMethod::Cfs,
            cfs_variant: CfsVariant::Paper,
            cfs_reduction_ratio: 10,
        }
    }
}

impl FusionConfig {
    pub(crate) fn validate(&self, channels: usize) -> std::result::Result<(), ConfigError> {
        in_range(
            "cfs_reduction_ratio",
            self.cfs_reduction_ratio,
            1,
            2 * channels,
        )
    }
}

/// `volume_reduce(D + H)`.
#[derive(Debug, Clone)]
pub struct AddFuser {
    volume_pp: VolumeReduce,
}

impl AddFuser {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        Ok(AddFuser {
            volume_pp: VolumeReduce::new(channels, channels, vb.pp("volume_pp"))?,
        })
    }
    pub fn forward_t(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<Tensor> {
        self.volume_pp.forward_t(&(d + h)?, train)
    }
}

/// `volume_reduce_light(cat[D, H])`, 2C → C.
#[derive(Debug, Clone)]
pub struct CatFuser {
    volume_pp: VolumeReduce,
}

impl CatFuser {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        Ok(CatFuser {
            volume_pp: VolumeReduce::light(2 * channels, channels, vb.pp("volume_pp"))?,
        })
    }
    pub fn forward_t(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<Tensor> {
        self.volume_pp.forward_t(&Tensor::cat(&[d, h], 1)?, train)
    }
}

/// Channel Attention₃D (`ChannelFusion`): `w = σ(fc.2(ReLU(fc.0(avg(cat[D̃, H̃])))))` with
/// bias-free linears 2C → 16 → C, then `w·D̃ + (1 − w)·H̃`.
#[derive(Debug, Clone)]
pub struct ChannelFusion {
    img_enc: Encoder3d,
    pts_enc: Encoder3d,
    fc0: Linear,
    fc2: Linear,
    volume_pp: VolumeReduce,
}

impl ChannelFusion {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let fc = vb.pp("fc");
        Ok(ChannelFusion {
            img_enc: Encoder3d::new(channels, channels, vb.pp("img_enc"))?,
            pts_enc: Encoder3d::new(channels, channels, vb.pp("pts_enc"))?,
            fc0: candle_nn::linear_no_bias(2 * channels, 16, fc.pp(0))?,
            fc2: candle_nn::linear_no_bias(16, channels, fc.pp(2))?,
            volume_pp: VolumeReduce::new(channels, channels, vb.pp("volume_pp"))?,
        })
    }

    pub fn forward_t(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<Tensor> {
        let d = self.img_enc.forward_t(d, train)?;
        let h = self.pts_enc.forward_t(h, train)?;
        let (b, c, _, _, _) = d.dims5()?;
        let pooled = Tensor::cat(&[&d, &h], 1)?.flatten_from(2)?.mean(2)?;
        let w = self.fc2.forward(&relu(&self.fc0.forward(&pooled)?)?)?;
        let w = candle_nn::ops::sigmoid(&w)?.reshape((b, c, 1, 1, 1))?;
        self.volume_pp.forward_t(&blend(&w, &d, &h)?, train)
    }
}

/// Spatial Attention₃D (see the module docs): a CBAM spatial gate on cat[D̃, H̃].
#[derive(Debug, Clone)]
pub struct SpatialFusion {
    img_enc: Encoder3d,
    pts_enc: Encoder3d,
    gate: SpatialGate3d,
    volume_pp: VolumeReduce,
}

impl SpatialFusion {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        Ok(SpatialFusion {
            img_enc: Encoder3d::new(channels, channels, vb.pp("img_enc"))?,
            pts_enc: Encoder3d::new(channels, channels, vb.pp("pts_enc"))?,
            gate: SpatialGate3d::new(vb.pp("SpatialGate3d"))?,
            volume_pp: VolumeReduce::new(channels, channels, vb.pp("volume_pp"))?,
        })
    }

    pub fn forward_t(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<Tensor> {
        let d = self.img_enc.forward_t(d, train)?;
        let h = self.pts_enc.forward_t(h, train)?;
        let w = self.gate.forward_t(&Tensor::cat(&[&d, &h], 1)?, train)?;
        self.volume_pp.forward_t(&blend(&w, &d, &h)?, train)
    }
}

/// `VisFuser`: `w = σ(Conv1³(16→1)(ReLU(BN(Conv3³(2C→16)(cat[D̃, H̃])))))` per voxel (both convs
/// without bias, BN eps 1e-3 / momentum 0.01: `vis_enc.0`, `.1`, `.3`), `w·D̃ + (1 − w)·H̃`.
#[derive(Debug, Clone)]
pub struct VisFuser {
    img_enc: Encoder3d,
    pts_enc: Encoder3d,
    vis_conv: Conv3d,
    vis_bn: BatchNorm,
    vis_out: Conv3d,
    volume_pp: VolumeReduce,
}

/// [`VisFuser`]'s intermediate results.
#[derive(Debug, Clone)]
pub struct VisFuserParts {
    pub depth_encoded: Tensor,
    pub height_encoded: Tensor,
    /// The per-voxel weight w `[B, 1, X, Y, Z]`.
    pub weight: Tensor,
    pub bev: Tensor,
}

impl VisFuser {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let v = vb.pp("vis_enc");
        Ok(VisFuser {
            img_enc: Encoder3d::new(channels, channels, vb.pp("img_enc"))?,
            pts_enc: Encoder3d::new(channels, channels, vb.pp("pts_enc"))?,
            vis_conv: Conv3d::cubic(2 * channels, 16, 3, 1, 1, false, v.pp(0))?,
            vis_bn: BatchNorm::new(16, BatchNormConfig::EPS1E3_MOM001, v.pp(1))?,
            vis_out: Conv3d::cubic(16, 1, 1, 1, 0, false, v.pp(3))?,
            volume_pp: VolumeReduce::new(channels, channels, vb.pp("volume_pp"))?,
        })
    }

    pub fn parts(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<VisFuserParts> {
        let d = self.img_enc.forward_t(d, train)?;
        let h = self.pts_enc.forward_t(h, train)?;
        let w = self
            .vis_bn
            .forward_relu_t(&Tensor::cat(&[&d, &h], 1)?.apply(&self.vis_conv)?, train)?
            .apply(&self.vis_out)?;
        let w = candle_nn::ops::sigmoid(&w)?;
        let bev = self.volume_pp.forward_t(&blend(&w, &d, &h)?, train)?;
        Ok(VisFuserParts {
            depth_encoded: d,
            height_encoded: h,
            weight: w,
            bev,
        })
    }

    pub fn forward_t(&self, d: &Tensor, h: &Tensor, train: bool) -> Result<Tensor> {
        Ok(self.parts(d, h, train)?.bev)
    }
}

macro_rules! count_params {
    ($t:ty => $($f:ident),+) => {
        impl CountParams for $t {
            fn num_params(&self) -> usize {
                0 $(+ self.$f.num_params())+
            }
        }
    };
}
count_params!(AddFuser => volume_pp);
count_params!(CatFuser => volume_pp);
count_params!(ChannelFusion => img_enc, pts_enc, fc0, fc2, volume_pp);
count_params!(SpatialFusion => img_enc, pts_enc, gate, volume_pp);
count_params!(VisFuser => img_enc, pts_enc, vis_conv, vis_bn, vis_out, volume_pp);

/// The fuser a config selects.
#[derive(Debug, Clone)]
pub enum Fusion {
    Cfs(CfsFusion),
    Add(AddFuser),
    Concat(CatFuser),
    Ca3d(ChannelFusion),
    Sa3d(SpatialFusion),
    VisFuser(VisFuser),
    // Boxed: each holds two volume reductions.
    Cbam2d(Box<Cbam2dFuser>),
    Aff(Box<AffFuser>),
}

impl Fusion {
    /// Builds the fuser of `cfg` for `channels`-channel volumes under `vb` (the reference keeps
    /// it at `depth_height_feature_fuse`).
    pub fn new(cfg: &FusionConfig, channels: usize, vb: VarBuilder) -> Result<Self> {
        Ok(match cfg.method {
            FusionMethod::Cfs => Fusion::Cfs(CfsFusion::new(
                channels,
                cfg.cfs_reduction_ratio,
                cfg.cfs_variant,
                vb,
            )?),
            FusionMethod::Add => Fusion::Add(AddFuser::new(channels, vb)?),
            FusionMethod::Concat => Fusion::Concat(CatFuser::new(channels, vb)?),
            FusionMethod::Ca3d => Fusion::Ca3d(ChannelFusion::new(channels, vb)?),
            FusionMethod::Sa3d => Fusion::Sa3d(SpatialFusion::new(channels, vb)?),
            FusionMethod::VisFuser => Fusion::VisFuser(VisFuser::new(channels, vb)?),
            FusionMethod::Cbam2d => Fusion::Cbam2d(Box::new(Cbam2dFuser::new(channels, vb)?)),
            FusionMethod::Aff => Fusion::Aff(Box::new(AffFuser::new(channels, vb)?)),
        })
    }

    /// D (depth volume) and H (height volume), `[B, C, X, Y, Z′]` → BEV `[B, C, Y, X]`.
    pub fn forward_t(&self, depth: &Tensor, height: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Fusion::Cfs(m) => m.forward_t(depth, height, train),
            Fusion::Add(m) => m.forward_t(depth, height, train),
            Fusion::Concat(m) => m.forward_t(depth, height, train),
            Fusion::Ca3d(m) => m.forward_t(depth, height, train),
            Fusion::Sa3d(m) => m.forward_t(depth, height, train),
            Fusion::VisFuser(m) => m.forward_t(depth, height, train),
            Fusion::Cbam2d(m) => m.forward_t(depth, height, train),
            Fusion::Aff(m) => m.forward_t(depth, height, train),
        }
    }
}

impl CountParams for Fusion {
    fn num_params(&self) -> usize {
        match self {
            Fusion::Cfs(m) => m.num_params(),
            Fusion::Add(m) => m.num_params(),
            Fusion::Concat(m) => m.num_params(),
            Fusion::Ca3d(m) => m.num_params(),
            Fusion::Sa3d(m) => m.num_params(),
            Fusion::VisFuser(m) => m.num_params(),
            Fusion::Cbam2d(m) => m.num_params(),
            Fusion::Aff(m) => m.num_params(),
        }
    }
}
