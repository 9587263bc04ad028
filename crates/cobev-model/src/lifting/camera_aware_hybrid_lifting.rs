//! The camera-aware hybrid lifting network (paper §III-B, "CHL"; the reference's
//! `DepthHeightNet` in `lss_fpn_hd3d.py`; architecture.md §2).
//!
//! From the neck feature `x` and the 27-d camera vector `m` (geometry.md §8, built by
//! [`crate::lifting::lifting_geometry::LiftingCamera::camera_vector`]):
//! 1. `reduce_conv`: Conv3×3 (bias) → BN → ReLU gives x′;
//! 2. `bn`: BatchNorm1d(27) on m; three `Mlp`s (Linear 27→mid, ReLU, Linear mid→mid):
//!    `context_mlp`, `height_mlp`, `depth_mlp`;
//! 3. per branch a `SELayer`: x′ ⊙ σ(conv_expand(ReLU(conv_reduce(m_b)))) — the paper's
//!    channel attention CA(F | F_cam);
//! 4. context: `context_conv` 1×1 → C channels;
//! 5. height: `height_conv` = 3× BasicBlock, ASPP, DCN; then `height_layer` 1×1 → N_H;
//! 6. depth: `depth_conv` = 3× BasicBlock, ASPP, DCN, 1×1 → N_D (the head is `depth_conv.5`).
//!
//! The concatenated output is [depth N_D | height N_H | context C]. [`LiftingMode`] builds only
//! the branches it needs (depth-only: a BEVDepth-style DepthNet; height-only: a BEVHeight-style
//! HeightNet), with the same parameter names. Softmaxes run over dim 1 with
//! `candle_nn::ops::softmax` (`softmax_last_dim` has no gradient in candle 0.11).

use crate::image::backbone::BasicBlock;
use crate::lifting::lifting_geometry::LiftingCamera;
use crate::nn::{
    BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, ConvInit, CountParams, DeformConv2dPack,
    Dropout,
};
use crate::vocabulary::{in_range, ConfigError};
use candle_core::{bail, DType, Device, Module, ModuleT, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use cobev_ops::relu::relu;
use serde::{Deserialize, Serialize};

/// Length of the camera vector (geometry.md §8).
pub const CAMERA_VECTOR_LEN: usize = 27;

/// The network's camera input: one [`LiftingCamera::camera_vector`] per row, `[cams.len(), 27]`
/// in `dtype` (rows in the order of the feature batch, B·N).
pub fn camera_vectors(cams: &[LiftingCamera], dtype: DType, device: &Device) -> Result<Tensor> {
    let v: Vec<f64> = cams.iter().flat_map(|c| c.camera_vector()).collect();
    Tensor::from_vec(v, (cams.len(), CAMERA_VECTOR_LEN), device)?.to_dtype(dtype)
}

/// Constructor settings of [`DepthHeightNet`].
#[derive(Debug, Clone, PartialEq)]
pub struct DepthHeightNetConfig {
    pub in_channels: usize,
    pub mid_channels: usize,
    pub context_channels: usize,
    /// N_D (ignored in height-only mode).
    pub depth_channels: usize,
    /// N_H (ignored in depth-only mode).
    pub height_channels: usize,
    pub mode: LiftingMode,
    /// ASPP's dropout probability (0.5 in the reference; inactive in eval).
    pub aspp_dropout: f64,
    /// Seed of the ASPP dropout masks (the two branches use `seed` and `seed + 1`).
    pub dropout_seed: u64,
}

impl DepthHeightNetConfig {
    /// The reference's sizes for an image neck of `in_channels`: mid 512, context 80.
    pub fn paper(in_channels: usize, depth_bins: usize, height_bins: usize) -> Self {
        DepthHeightNetConfig {
            in_channels,
            mid_channels: 512,
            context_channels: 80,
            depth_channels: depth_bins,
            height_channels: height_bins,
            mode: LiftingMode::Hybrid,
            aspp_dropout: 0.5,
            dropout_seed: 0,
        }
    }

    pub fn validate(&self) -> Result<()> {
        let mut need = vec![
            ("in_channels", self.in_channels),
            ("mid_channels", self.mid_channels),
            ("context_channels", self.context_channels),
        ];
        if self.mode.has_depth() {
            need.push(("depth_channels", self.depth_channels));
        }
        if self.mode.has_height() {
            need.push(("height_channels", self.height_channels));
        }
        for (name, v) in need {
            if v == 0 {
                bail!("DepthHeightNet: {name} must be >= 1");
            }
        }
        if !self.mid_channels.is_multiple_of(4) {
            bail!(
                "DepthHeightNet: mid_channels {} must be divisible by 4 (the DCN has groups = 4)",
                self.mid_channels
            );
        }
        if !(0.0..=1.0).contains(&self.aspp_dropout) {
            bail!(
                "DepthHeightNet: aspp_dropout {} must be in [0, 1]",
                self.aspp_dropout
            );
        }
        Ok(())
    }
}

/// timm-style `Mlp` as the reference uses it: fc1 → ReLU → fc2 (dropout 0).
#[derive(Debug, Clone)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    pub fn new(in_f: usize, hidden: usize, out_f: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Mlp {
            fc1: torch_linear(in_f, hidden, vb.pp("fc1"))?,
            fc2: torch_linear(hidden, out_f, vb.pp("fc2"))?,
        })
    }
}

/// `nn.Linear` with PyTorch's default init (weight and bias U(±1/√in)).
fn torch_linear(in_f: usize, out_f: usize, vb: VarBuilder) -> Result<Linear> {
    let b = 1.0 / (in_f as f64).sqrt();
    let init = candle_nn::init::Init::Uniform { lo: -b, up: b };
    let w = vb.get_with_hints((out_f, in_f), "weight", init)?;
    let bias = vb.get_with_hints(out_f, "bias", init)?;
    Ok(Linear::new(w, Some(bias)))
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&relu(&self.fc1.forward(x)?)?)
    }
}

impl CountParams for Mlp {
    fn num_params(&self) -> usize {
        self.fc1.num_params() + self.fc2.num_params()
    }
}

/// The reference's `SELayer(channels)`: gates x with σ(conv_expand(ReLU(conv_reduce(x_se)))),
/// both 1×1 convs channels→channels with bias (no reduction).
#[derive(Debug, Clone)]
pub struct SeLayer {
    pub conv_reduce: Conv2d,
    pub conv_expand: Conv2d,
}

impl SeLayer {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let c = Conv2dConfig::default();
        Ok(SeLayer {
            conv_reduce: Conv2d::new(channels, channels, 1, c, vb.pp("conv_reduce"))?,
            conv_expand: Conv2d::new(channels, channels, 1, c, vb.pp("conv_expand"))?,
        })
    }

    /// `x` [B, C, H, W], `x_se` [B, C, 1, 1].
    pub fn forward(&self, x: &Tensor, x_se: &Tensor) -> Result<Tensor> {
        let g = self
            .conv_expand
            .forward(&relu(&self.conv_reduce.forward(x_se)?)?)?;
        x.broadcast_mul(&candle_nn::ops::sigmoid(&g)?)
    }
}

impl CountParams for SeLayer {
    fn num_params(&self) -> usize {
        self.conv_reduce.num_params() + self.conv_expand.num_params()
    }
}

/// `_ASPPModule`: `atrous_conv` (no bias) → `bn` → ReLU.
#[derive(Debug, Clone)]
pub struct AsppModule {
    pub atrous_conv: Conv2d,
    pub bn: BatchNorm,
}

impl AsppModule {
    fn new(
        in_c: usize,
        out_c: usize,
        k: usize,
        padding: usize,
        dilation: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(AsppModule {
            atrous_conv: Conv2d::new(
                in_c,
                out_c,
                k,
                Conv2dConfig::default()
                    .padding(padding)
                    .dilation(dilation)
                    .bias(false)
                    .init(ConvInit::KaimingNormalFanIn),
                vb.pp("atrous_conv"),
            )?,
            bn: BatchNorm::new(out_c, BatchNormConfig::default(), vb.pp("bn"))?,
        })
    }
}

impl ModuleT for AsppModule {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&self.atrous_conv.forward(x)?, train)
    }
}

impl CountParams for AsppModule {
    fn num_params(&self) -> usize {
        self.atrous_conv.num_params() + self.bn.num_params()
    }
}

/// BEVDepth's `ASPP(inplanes, mid)`: 1×1 and 3×3 dilation 6/12/18 branches, an image-pooling
/// branch (`global_avg_pool.{1,2}` = 1×1 conv + BN, ReLU, bilinear upsample with
/// align_corners = True — from 1×1 that is a broadcast), concat → `conv1` 1×1 → `bn1` → ReLU →
/// Dropout.
#[derive(Debug)]
pub struct Aspp {
    pub aspp: [AsppModule; 4],
    pub gap_conv: Conv2d,
    pub gap_bn: BatchNorm,
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub dropout: Dropout,
}

impl Aspp {
    pub fn new(
        inplanes: usize,
        mid: usize,
        dropout: f64,
        seed: u64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let m = |i: usize, k: usize, d: usize| {
            AsppModule::new(
                inplanes,
                mid,
                k,
                if k == 1 { 0 } else { d },
                d,
                vb.pp(format!("aspp{i}")),
            )
        };
        let c = Conv2dConfig::default()
            .bias(false)
            .init(ConvInit::KaimingNormalFanIn);
        Ok(Aspp {
            aspp: [m(1, 1, 1)?, m(2, 3, 6)?, m(3, 3, 12)?, m(4, 3, 18)?],
            gap_conv: Conv2d::new(inplanes, mid, 1, c, vb.pp("global_avg_pool").pp("1"))?,
            gap_bn: BatchNorm::new(
                mid,
                BatchNormConfig::default(),
                vb.pp("global_avg_pool").pp("2"),
            )?,
            conv1: Conv2d::new(mid * 5, mid, 1, c, vb.pp("conv1"))?,
            bn1: BatchNorm::new(mid, BatchNormConfig::default(), vb.pp("bn1"))?,
            dropout: Dropout::new(dropout, seed)?,
        })
    }

    /// Everything but the final dropout, which [`ModuleT::forward_t`] adds in training.
    pub fn forward_features(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        let mut outs = Vec::with_capacity(5);
        for m in &self.aspp {
            outs.push(m.forward_t(x, train)?);
        }
        let pooled = x.mean_keepdim(3)?.mean_keepdim(2)?;
        let g = self
            .gap_bn
            .forward_relu_t(&self.gap_conv.forward(&pooled)?, train)?;
        let c = g.dim(1)?;
        outs.push(g.broadcast_as((b, c, h, w))?.contiguous()?);
        let cat = Tensor::cat(&outs, 1)?;
        self.bn1.forward_relu_t(&self.conv1.forward(&cat)?, train)
    }
}

impl ModuleT for Aspp {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.dropout
            .forward_t(&self.forward_features(x, train)?, train)
    }
}

impl CountParams for Aspp {
    fn num_params(&self) -> usize {
        self.aspp.as_slice().num_params()
            + self.gap_conv.num_params()
            + self.gap_bn.num_params()
            + self.conv1.num_params()
            + self.bn1.num_params()
    }
}

/// One depth or height branch: MLP, SE, 3× BasicBlock, ASPP, DCN, 1×1 head.
#[derive(Debug)]
pub struct LiftingBranch {
    pub mlp: Mlp,
    pub se: SeLayer,
    pub blocks: Vec<BasicBlock>,
    pub aspp: Aspp,
    pub dcn: DeformConv2dPack,
    pub head: Conv2d,
}

/// Intermediates of one branch (the fixture's `inter.*`).
#[derive(Debug, Clone)]
pub struct BranchTrace {
    pub mlp: Tensor,
    pub se: Tensor,
    pub blocks: Vec<Tensor>,
    pub aspp: Tensor,
    pub dcn_offset: Tensor,
    pub dcn: Tensor,
    pub logits: Tensor,
}

impl LiftingBranch {
    /// `name` is "depth" or "height": parameters go under `{name}_mlp`, `{name}_se`,
    /// `{name}_conv.{0..4}`, and the head under `depth_conv.5` / `height_layer`.
    #[allow(clippy::too_many_arguments)]
    fn new(
        name: &str,
        in_c: usize,
        mid: usize,
        bins: usize,
        dropout: f64,
        seed: u64,
        vb: &VarBuilder,
    ) -> Result<Self> {
        let seq = vb.pp(format!("{name}_conv"));
        let blocks = (0..3)
            .map(|i| {
                BasicBlock::new_with_init(
                    in_c,
                    mid,
                    1,
                    1,
                    BatchNormConfig::default(),
                    false,
                    ConvInit::TorchDefault,
                    seq.pp(i),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let head_vb = if name == "depth" {
            seq.pp("5")
        } else {
            vb.pp(format!("{name}_layer"))
        };
        Ok(LiftingBranch {
            mlp: Mlp::new(CAMERA_VECTOR_LEN, mid, mid, vb.pp(format!("{name}_mlp")))?,
            se: SeLayer::new(mid, vb.pp(format!("{name}_se")))?,
            blocks,
            aspp: Aspp::new(mid, mid, dropout, seed, seq.pp("3"))?,
            dcn: DeformConv2dPack::depth_height_net(mid, seq.pp("4"))?,
            head: Conv2d::new(mid, bins, 1, Conv2dConfig::default(), head_vb)?,
        })
    }

    fn forward(&self, x: &Tensor, cam: &Tensor, train: bool) -> Result<BranchTrace> {
        let mlp = self.mlp.forward(cam)?;
        let (b, c) = mlp.dims2()?;
        let se = self.se.forward(x, &mlp.reshape((b, c, 1, 1))?)?;
        let mut blocks = Vec::with_capacity(3);
        let mut h = se.clone();
        for blk in &self.blocks {
            h = blk.forward_t(&h, train)?;
            blocks.push(h.clone());
        }
        let aspp = self.aspp.forward_t(&h, train)?;
        let (dcn, dcn_offset) = self.dcn.forward_with_offset(&aspp)?;
        let logits = self.head.forward(&dcn)?;
        Ok(BranchTrace {
            mlp,
            se,
            blocks,
            aspp,
            dcn_offset,
            dcn,
            logits,
        })
    }

    /// (name, params) of MLP, SE, BasicBlocks, ASPP, DCN, head.
    pub fn param_breakdown(&self) -> Vec<(&'static str, usize)> {
        vec![
            ("mlp", self.mlp.num_params()),
            ("se", self.se.num_params()),
            ("basic_blocks", self.blocks.num_params()),
            ("aspp", self.aspp.num_params()),
            ("dcn", self.dcn.num_params()),
            ("head", self.head.num_params()),
        ]
    }
}

impl CountParams for LiftingBranch {
    fn num_params(&self) -> usize {
        self.param_breakdown().iter().map(|(_, n)| n).sum()
    }
}

/// The output of [`DepthHeightNet::forward_t`]: logits per branch and the shared context.
#[derive(Debug, Clone)]
pub struct LiftingOutput {
    /// [B·N, N_D, H, W] depth logits (depth modes only).
    pub depth_logits: Option<Tensor>,
    /// [B·N, N_H, H, W] height logits (height modes only).
    pub height_logits: Option<Tensor>,
    /// [B·N, C, H, W].
    pub context: Tensor,
}

impl LiftingOutput {
    /// The reference's output tensor: concat [depth | height | context] along channels (the
    /// branches that exist).
    pub fn concat(&self) -> Result<Tensor> {
        let mut v = Vec::with_capacity(3);
        v.extend(self.depth_logits.iter().cloned());
        v.extend(self.height_logits.iter().cloned());
        v.push(self.context.clone());
        Tensor::cat(&v, 1)
    }

    /// P_d = softmax over the depth bins.
    pub fn depth_prob(&self) -> Result<Option<Tensor>> {
        self.depth_logits
            .as_ref()
            .map(|l| candle_nn::ops::softmax(l, 1))
            .transpose()
    }

    /// P_h = softmax over the height bins.
    pub fn height_prob(&self) -> Result<Option<Tensor>> {
        self.height_logits
            .as_ref()
            .map(|l| candle_nn::ops::softmax(l, 1))
            .transpose()
    }
}

/// Every intermediate of a forward pass (named after the reference's modules).
#[derive(Debug, Clone)]
pub struct LiftingTrace {
    /// `bn(mlp_input)` [B·N, 27].
    pub camera: Tensor,
    pub reduce_conv: Tensor,
    pub context_mlp: Tensor,
    pub context_se: Tensor,
    pub depth: Option<BranchTrace>,
    pub height: Option<BranchTrace>,
    pub output: LiftingOutput,
}

/// The camera-aware hybrid lifting network (see the module docs).
#[derive(Debug)]
pub struct DepthHeightNet {
    cfg: DepthHeightNetConfig,
    pub reduce_conv: Conv2d,
    pub reduce_bn: BatchNorm,
    pub bn: BatchNorm,
    pub context_mlp: Mlp,
    pub context_se: SeLayer,
    pub context_conv: Conv2d,
    pub depth: Option<LiftingBranch>,
    pub height: Option<LiftingBranch>,
}

impl DepthHeightNet {
    pub fn new(cfg: DepthHeightNetConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let (inc, mid) = (cfg.in_channels, cfg.mid_channels);
        let depth = if cfg.mode.has_depth() {
            Some(LiftingBranch::new(
                "depth",
                mid,
                mid,
                cfg.depth_channels,
                cfg.aspp_dropout,
                cfg.dropout_seed,
                &vb,
            )?)
        } else {
            None
        };
        let height = if cfg.mode.has_height() {
            Some(LiftingBranch::new(
                "height",
                mid,
                mid,
                cfg.height_channels,
                cfg.aspp_dropout,
                cfg.dropout_seed.wrapping_add(1),
                &vb,
            )?)
        } else {
            None
        };
        Ok(DepthHeightNet {
            reduce_conv: Conv2d::new(
                inc,
                mid,
                3,
                Conv2dConfig::default().padding(1),
                vb.pp("reduce_conv").pp("0"),
            )?,
            reduce_bn: BatchNorm::new(
                mid,
                BatchNormConfig::default(),
                vb.pp("reduce_conv").pp("1"),
            )?,
            bn: BatchNorm::new(CAMERA_VECTOR_LEN, BatchNormConfig::default(), vb.pp("bn"))?,
            context_mlp: Mlp::new(CAMERA_VECTOR_LEN, mid, mid, vb.pp("context_mlp"))?,
            context_se: SeLayer::new(mid, vb.pp("context_se"))?,
            context_conv: Conv2d::new(
                mid,
                cfg.context_channels,
                1,
                Conv2dConfig::default(),
                vb.pp("context_conv"),
            )?,
            depth,
            height,
            cfg,
        })
    }

    pub fn config(&self) -> &DepthHeightNetConfig {
        &self.cfg
    }

    /// `x` [B·N, C_in, H, W] neck features, `camera` [B·N, 27] camera vectors (before the
    /// BatchNorm1d), same dtype.
    pub fn forward_trace(&self, x: &Tensor, camera: &Tensor, train: bool) -> Result<LiftingTrace> {
        let (n, _, _, _) = x.dims4()?;
        if camera.dims() != [n, CAMERA_VECTOR_LEN] {
            bail!(
                "DepthHeightNet: camera vectors {:?} must be [{n}, {CAMERA_VECTOR_LEN}] for \
                 features {:?}",
                camera.dims(),
                x.dims()
            );
        }
        let cam = self.bn.forward_t(camera, train)?;
        let xr = self
            .reduce_bn
            .forward_relu_t(&self.reduce_conv.forward(x)?, train)?;
        let context_mlp = self.context_mlp.forward(&cam)?;
        let mid = context_mlp.dim(1)?;
        let context_se = self
            .context_se
            .forward(&xr, &context_mlp.reshape((n, mid, 1, 1))?)?;
        let context = self.context_conv.forward(&context_se)?;
        let height = self
            .height
            .as_ref()
            .map(|b| b.forward(&xr, &cam, train))
            .transpose()?;
        let depth = self
            .depth
            .as_ref()
            .map(|b| b.forward(&xr, &cam, train))
            .transpose()?;
        let output = LiftingOutput {
            depth_logits: depth.as_ref().map(|t| t.logits.clone()),
            height_logits: height.as_ref().map(|t| t.logits.clone()),
            context,
        };
        Ok(LiftingTrace {
            camera: cam,
            reduce_conv: xr,
            context_mlp,
            context_se,
            depth,
            height,
            output,
        })
    }

    /// The forward pass (see [`DepthHeightNet::forward_trace`]).
    pub fn forward_t(&self, x: &Tensor, camera: &Tensor, train: bool) -> Result<LiftingOutput> {
        Ok(self.forward_trace(x, camera, train)?.output)
    }

    /// Parameters per part, e.g. `("depth.aspp", 8919040)`.
    pub fn param_breakdown(&self) -> Vec<(String, usize)> {
        let mut v = vec![
            (
                "reduce_conv".to_string(),
                self.reduce_conv.num_params() + self.reduce_bn.num_params(),
            ),
            ("bn".to_string(), self.bn.num_params()),
            (
                "context".to_string(),
                self.context_mlp.num_params()
                    + self.context_se.num_params()
                    + self.context_conv.num_params(),
            ),
        ];
        for (name, br) in [("depth", &self.depth), ("height", &self.height)] {
            if let Some(b) = br {
                for (part, n) in b.param_breakdown() {
                    v.push((format!("{name}.{part}"), n));
                }
            }
        }
        v
    }
}

impl CountParams for DepthHeightNet {
    fn num_params(&self) -> usize {
        self.param_breakdown().iter().map(|(_, n)| n).sum()
    }
}

// ---------------------------------------------------------------------------------------------
// Config
// ---------------------------------------------------------------------------------------------

/// Which view transformation lifts the image features (paper Tab. "lifting" ablation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LiftingMode {
    /// CoBEV: depth and height branches, fused in 3D.
    #[default]
    Hybrid,
    /// BEVDepth-like: only the depth branch, pooled into a full pillar; no fusion.
    DepthOnly,
    /// BEVHeight-like: only the height branch, pooled into a full pillar; no fusion.
    HeightOnly,
}

impl LiftingMode {
    pub fn has_depth(self) -> bool {
        matches!(self, LiftingMode::Hybrid | LiftingMode::DepthOnly)
    }
    pub fn has_height(self) -> bool {
        matches!(self, LiftingMode::Hybrid | LiftingMode::HeightOnly)
    }
}

/// The camera-aware hybrid lifting's network side (its bins live in [`FrustumConfig`](crate::lifting::frustum::FrustumConfig)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LiftingConfig {
    pub mode: LiftingMode,
    /// Context (and BEV) channels C.
    pub context_channels: usize,
    /// DepthHeightNet's mid channels (its input is the image neck's output).
    pub mid_channels: usize,
    /// Dropout probability after each ASPP (the reference's 0.5; active in training only).
    pub aspp_dropout: f64,
    /// How the 27-d camera vector is normalised before the camera-aware MLPs.
    #[serde(default, skip_serializing_if = "CameraNorm::is_batch")]
    pub camera_norm: CameraNorm,
    /// What the single-branch modes put between their pooled volume and the BEV encoder
    /// (ignored by the hybrid, whose fuser has its own volume reduction).
    #[serde(default, skip_serializing_if = "SingleBranchBev::is_pillars")]
    pub single_branch_bev: SingleBranchBev,
}

/// The BEV of a single-branch mode (`depth_only`, `height_only`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SingleBranchBev {
    /// As BEVDepth and BEVHeight: the branch pooled into full pillars (the grid's z range as one
    /// cell) goes straight to the BEV encoder.
    #[default]
    Pillars,
    /// As the hybrid without its fuser: the branch pooled into the grid's partial pillars, then
    /// the same volume reduction (`depth_height_feature_fuse.volume_pp`, AddFuser's names), so an
    /// ablation compares lifting sources through the same BEV layers (issue 23).
    VolumeReduction,
}

impl SingleBranchBev {
    pub fn is_pillars(&self) -> bool {
        *self == SingleBranchBev::Pillars
    }
}

/// The normalisation of the camera vector (DepthHeightNet's `bn`, a BatchNorm1d(27)).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraNorm {
    /// The reference's BatchNorm1d, batch statistics in training. On the small batches of a CPU
    /// run, drawn from a few fixed cameras, those statistics are degenerate (a camera repeated
    /// across the batch has zero variance) and far from the running ones used at inference.
    #[default]
    Batch,
    /// The same layer in eval mode throughout, its statistics set once from the training set's
    /// camera vectors before training (a fixed standardisation: training and inference agree).
    Frozen,
}

impl CameraNorm {
    pub fn is_batch(&self) -> bool {
        *self == CameraNorm::Batch
    }
}

impl Default for LiftingConfig {
    fn default() -> Self {
        LiftingConfig {
            mode: LiftingMode::Hybrid,
            context_channels: 80,
            mid_channels: 512,
            aspp_dropout: 0.5,
            camera_norm: CameraNorm::Batch,
            single_branch_bev: SingleBranchBev::Pillars,
        }
    }
}

impl LiftingConfig {
    pub(crate) fn validate(&self) -> std::result::Result<(), ConfigError> {
        in_range("context_channels", self.context_channels, 1, 1024)?;
        in_range("mid_channels", self.mid_channels, 1, 4096)?;
        if self.mid_channels & 3 != 0 {
            return Err(ConfigError::new(
                "mid_channels",
                self.mid_channels,
                "a multiple of 4 (the DCN has 4 groups)",
            ));
        }
        if !(0.0..1.0).contains(&self.aspp_dropout) {
            return Err(ConfigError::new(
                "aspp_dropout",
                self.aspp_dropout,
                "a probability in [0, 1)",
            ));
        }
        Ok(())
    }
}
