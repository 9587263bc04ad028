//! The image backbone: ResNet-18/34/50/101/152 as mmdet's `ResNet` (pytorch style, stride on
//! the 3×3 conv) with torchvision / mmdet parameter names (`conv1`, `bn1`, `layer1.0.conv1`,
//! `layer2.0.downsample.0`, …), so torchvision ImageNet checkpoints converted by
//! `scripts/convert_torchvision_resnet.py` load unchanged (architecture.md §1).
//!
//! - `out_indices` selects which of C2..C5 (stages 0..3) are returned.
//! - `frozen_stages` (−1 none, 0 the stem, k the stem and layer1..k): frozen parameters get no
//!   gradient and their BatchNorms always run in eval mode.
//! - `norm_eval`: every BatchNorm runs in eval mode, even in training (its γ, β still train).
//! - `with_maxpool = false` gives the BEV trunk of the detection head, whose maxpool the
//!   reference deletes (architecture.md §4).
//!
//! The stem's 3×3/2 max-pool is `cobev_ops::maxpool` (candle's has no padding and a wrong
//! backward).

use crate::nn::weights::{load_tensors, LoadOptions, WeightsError, WeightsReport};
use crate::nn::{BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, ConvInit, CountParams};
use crate::vocabulary::{in_range, ConfigError};
use candle_core::{bail, Device, Module, ModuleT, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_ops::maxpool::{max_pool2d, MaxPool2dConfig};
use cobev_ops::relu::relu;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Residual block type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlockKind {
    /// Two 3×3 convs (ResNet-18/34), expansion 1.
    Basic,
    /// 1×1, 3×3 (strided), 1×1 (ResNet-50+), expansion 4.
    Bottleneck,
}

impl BlockKind {
    pub fn expansion(self) -> usize {
        match self {
            BlockKind::Basic => 1,
            BlockKind::Bottleneck => 4,
        }
    }
}

/// Constructor settings of a [`ResNet`] (mmdet `ResNet` arguments).
#[derive(Debug, Clone, PartialEq)]
pub struct ResNetConfig {
    /// 18, 34, 50, 101 or 152.
    pub depth: usize,
    pub in_channels: usize,
    /// Stem output channels (mmdet: `stem_channels`, defaulting to `base_channels`).
    pub stem_channels: usize,
    /// Stage i has `base_channels·2^i` planes (×4 output channels for bottlenecks).
    pub base_channels: usize,
    /// Per-stage stride of the first block (length = number of stages, 1..=4).
    pub strides: Vec<usize>,
    /// Per-stage dilation of the 3×3 convs.
    pub dilations: Vec<usize>,
    pub out_indices: Vec<usize>,
    pub frozen_stages: i32,
    pub norm_eval: bool,
    pub with_maxpool: bool,
    /// mmdet's default when training from scratch: the last BN of every block starts at γ = 0.
    pub zero_init_residual: bool,
    pub bn: BatchNormConfig,
}

impl ResNetConfig {
    /// torchvision / mmdet defaults for `depth` on 3-channel images: 4 stages, strides
    /// (1, 2, 2, 2), every stage returned, nothing frozen.
    pub fn new(depth: usize) -> Self {
        ResNetConfig {
            depth,
            in_channels: 3,
            stem_channels: 64,
            base_channels: 64,
            strides: vec![1, 2, 2, 2],
            dilations: vec![1, 1, 1, 1],
            out_indices: vec![0, 1, 2, 3],
            frozen_stages: -1,
            norm_eval: false,
            with_maxpool: true,
            zero_init_residual: false,
            bn: BatchNormConfig::default(),
        }
    }

    /// The detector's image backbone (architecture.md §1): all four stages out, the stem
    /// frozen, `norm_eval = False`.
    pub fn image_backbone(depth: usize) -> Self {
        ResNetConfig {
            frozen_stages: 0,
            ..Self::new(depth)
        }
    }

    pub fn block_kind(&self) -> Result<BlockKind> {
        Ok(match self.depth {
            18 | 34 => BlockKind::Basic,
            50 | 101 | 152 => BlockKind::Bottleneck,
            d => bail!("ResNet: depth {d} is not one of 18, 34, 50, 101, 152"),
        })
    }

    /// Blocks per stage for the first `strides.len()` stages.
    pub fn stage_blocks(&self) -> Result<Vec<usize>> {
        let all: [usize; 4] = match self.depth {
            18 => [2, 2, 2, 2],
            34 | 50 => [3, 4, 6, 3],
            101 => [3, 4, 23, 3],
            152 => [3, 8, 36, 3],
            d => bail!("ResNet: depth {d} is not one of 18, 34, 50, 101, 152"),
        };
        Ok(all[..self.strides.len()].to_vec())
    }

    /// Output channels of every stage.
    pub fn stage_channels(&self) -> Result<Vec<usize>> {
        let e = self.block_kind()?.expansion();
        Ok((0..self.strides.len())
            .map(|i| self.base_channels * (1 << i) * e)
            .collect())
    }

    pub fn validate(&self) -> Result<()> {
        self.block_kind()?;
        let n = self.strides.len();
        if !(1..=4).contains(&n) {
            bail!("ResNet: 1 to 4 stages, got strides {:?}", self.strides);
        }
        if self.dilations.len() != n {
            bail!(
                "ResNet: dilations {:?} must have one entry per stage ({n})",
                self.dilations
            );
        }
        if self.strides.iter().chain(&self.dilations).any(|&s| s == 0) {
            bail!("ResNet: strides and dilations must be >= 1");
        }
        if self.out_indices.is_empty() || self.out_indices.iter().any(|&i| i >= n) {
            bail!(
                "ResNet: out_indices {:?} must be non-empty stage indices < {n}",
                self.out_indices
            );
        }
        if self.frozen_stages < -1 || self.frozen_stages > n as i32 {
            bail!(
                "ResNet: frozen_stages {} must be in [-1, {n}]",
                self.frozen_stages
            );
        }
        if self.in_channels == 0 || self.stem_channels == 0 || self.base_channels == 0 {
            bail!("ResNet: channel counts must be >= 1");
        }
        Ok(())
    }
}

fn conv_cfg() -> Conv2dConfig {
    Conv2dConfig::default()
        .bias(false)
        .init(ConvInit::KaimingNormalFanOut)
}

/// `downsample`: 1×1 strided conv + BN (`downsample.0`, `downsample.1`).
#[derive(Debug, Clone)]
pub struct Downsample {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

impl Downsample {
    fn new(
        in_c: usize,
        out_c: usize,
        stride: usize,
        bn: BatchNormConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Downsample {
            conv: Conv2d::new(in_c, out_c, 1, conv_cfg().stride(stride), vb.pp("0"))?,
            bn: BatchNorm::new(out_c, bn, vb.pp("1"))?,
        })
    }
    fn freeze(&mut self) {
        self.conv.freeze();
        self.bn.freeze();
    }
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_t(&self.conv.forward(x)?, train)
    }
}

impl CountParams for Downsample {
    fn num_params(&self) -> usize {
        self.conv.num_params() + self.bn.num_params()
    }
}

/// mmdet / torchvision `BasicBlock`: conv3×3(stride) → BN → ReLU → conv3×3 → BN, + identity
/// (or downsample), ReLU. Convs have no bias.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub downsample: Option<Downsample>,
}

impl BasicBlock {
    /// `BasicBlock(inplanes, planes, stride, dilation)`; a downsample is built when the stride
    /// or the channel count changes. Convs get mmdet's ResNet init (Kaiming normal, fan_out).
    pub fn new(
        inplanes: usize,
        planes: usize,
        stride: usize,
        dilation: usize,
        bn: BatchNormConfig,
        zero_init_residual: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::new_with_init(
            inplanes,
            planes,
            stride,
            dilation,
            bn,
            zero_init_residual,
            ConvInit::KaimingNormalFanOut,
            vb,
        )
    }

    /// As [`BasicBlock::new`] with the convs' init chosen (a BasicBlock outside a ResNet, as in
    /// DepthHeightNet, keeps PyTorch's default init).
    #[allow(clippy::too_many_arguments)]
    pub fn new_with_init(
        inplanes: usize,
        planes: usize,
        stride: usize,
        dilation: usize,
        bn: BatchNormConfig,
        zero_init_residual: bool,
        init: ConvInit,
        vb: VarBuilder,
    ) -> Result<Self> {
        let c = conv_cfg().init(init);
        let downsample = if stride != 1 || inplanes != planes {
            Some(Downsample::new(
                inplanes,
                planes,
                stride,
                bn,
                vb.pp("downsample"),
            )?)
        } else {
            None
        };
        Ok(BasicBlock {
            conv1: Conv2d::new(
                inplanes,
                planes,
                3,
                c.stride(stride).padding(dilation).dilation(dilation),
                vb.pp("conv1"),
            )?,
            bn1: BatchNorm::new(planes, bn, vb.pp("bn1"))?,
            conv2: Conv2d::new(planes, planes, 3, c.padding(1), vb.pp("conv2"))?,
            bn2: BatchNorm::new_with_gamma(
                planes,
                bn,
                if zero_init_residual { 0.0 } else { 1.0 },
                vb.pp("bn2"),
            )?,
            downsample,
        })
    }

    pub fn freeze(&mut self) {
        self.conv1.freeze();
        self.bn1.freeze();
        self.conv2.freeze();
        self.bn2.freeze();
        if let Some(d) = &mut self.downsample {
            d.freeze();
        }
    }
}

impl ModuleT for BasicBlock {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.bn1.forward_relu_t(&self.conv1.forward(x)?, train)?;
        let y = self.bn2.forward_t(&self.conv2.forward(&y)?, train)?;
        let identity = match &self.downsample {
            Some(d) => d.forward_t(x, train)?,
            None => x.clone(),
        };
        relu(&(y + identity)?)
    }
}

impl CountParams for BasicBlock {
    fn num_params(&self) -> usize {
        self.conv1.num_params()
            + self.bn1.num_params()
            + self.conv2.num_params()
            + self.bn2.num_params()
            + self.downsample.num_params()
    }
}

/// mmdet (pytorch style) / torchvision v1.5 `Bottleneck`: 1×1 → 3×3(stride, dilation) → 1×1
/// (×4 channels), BN after each, ReLU, + identity (or downsample), ReLU.
#[derive(Debug, Clone)]
pub struct Bottleneck {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub conv3: Conv2d,
    pub bn3: BatchNorm,
    pub downsample: Option<Downsample>,
}

impl Bottleneck {
    pub fn new(
        inplanes: usize,
        planes: usize,
        stride: usize,
        dilation: usize,
        bn: BatchNormConfig,
        zero_init_residual: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let c = conv_cfg();
        let out = planes * BlockKind::Bottleneck.expansion();
        let downsample = if stride != 1 || inplanes != out {
            Some(Downsample::new(
                inplanes,
                out,
                stride,
                bn,
                vb.pp("downsample"),
            )?)
        } else {
            None
        };
        Ok(Bottleneck {
            conv1: Conv2d::new(inplanes, planes, 1, c, vb.pp("conv1"))?,
            bn1: BatchNorm::new(planes, bn, vb.pp("bn1"))?,
            conv2: Conv2d::new(
                planes,
                planes,
                3,
                c.stride(stride).padding(dilation).dilation(dilation),
                vb.pp("conv2"),
            )?,
            bn2: BatchNorm::new(planes, bn, vb.pp("bn2"))?,
            conv3: Conv2d::new(planes, out, 1, c, vb.pp("conv3"))?,
            bn3: BatchNorm::new_with_gamma(
                out,
                bn,
                if zero_init_residual { 0.0 } else { 1.0 },
                vb.pp("bn3"),
            )?,
            downsample,
        })
    }

    pub fn freeze(&mut self) {
        for c in [&mut self.conv1, &mut self.conv2, &mut self.conv3] {
            c.freeze();
        }
        for b in [&mut self.bn1, &mut self.bn2, &mut self.bn3] {
            b.freeze();
        }
        if let Some(d) = &mut self.downsample {
            d.freeze();
        }
    }
}

impl ModuleT for Bottleneck {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.bn1.forward_relu_t(&self.conv1.forward(x)?, train)?;
        let y = self.bn2.forward_relu_t(&self.conv2.forward(&y)?, train)?;
        let y = self.bn3.forward_t(&self.conv3.forward(&y)?, train)?;
        let identity = match &self.downsample {
            Some(d) => d.forward_t(x, train)?,
            None => x.clone(),
        };
        relu(&(y + identity)?)
    }
}

impl CountParams for Bottleneck {
    fn num_params(&self) -> usize {
        self.conv1.num_params()
            + self.bn1.num_params()
            + self.conv2.num_params()
            + self.bn2.num_params()
            + self.conv3.num_params()
            + self.bn3.num_params()
            + self.downsample.num_params()
    }
}

/// One residual block of either kind.
#[derive(Debug, Clone)]
pub enum ResBlock {
    Basic(BasicBlock),
    Bottleneck(Bottleneck),
}

impl ResBlock {
    fn freeze(&mut self) {
        match self {
            ResBlock::Basic(b) => b.freeze(),
            ResBlock::Bottleneck(b) => b.freeze(),
        }
    }
}

impl ModuleT for ResBlock {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            ResBlock::Basic(b) => b.forward_t(x, train),
            ResBlock::Bottleneck(b) => b.forward_t(x, train),
        }
    }
}

impl CountParams for ResBlock {
    fn num_params(&self) -> usize {
        match self {
            ResBlock::Basic(b) => b.num_params(),
            ResBlock::Bottleneck(b) => b.num_params(),
        }
    }
}

/// A stage (`layer{i}`): its blocks in order.
#[derive(Debug, Clone)]
pub struct ResLayer {
    pub blocks: Vec<ResBlock>,
}

impl ModuleT for ResLayer {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut x = x.clone();
        for b in &self.blocks {
            x = b.forward_t(&x, train)?;
        }
        Ok(x)
    }
}

impl CountParams for ResLayer {
    fn num_params(&self) -> usize {
        self.blocks.num_params()
    }
}

/// Every intermediate of a forward pass.
#[derive(Debug, Clone)]
pub struct ResNetFeatures {
    /// relu(bn1(conv1(x))), before the max-pool.
    pub stem: Tensor,
    /// After the max-pool (the stem itself when `with_maxpool` is false).
    pub pooled: Tensor,
    /// Output of every stage, `layer1` first.
    pub stages: Vec<Tensor>,
}

/// mmdet `ResNet` (see the module docs).
#[derive(Debug, Clone)]
pub struct ResNet {
    cfg: ResNetConfig,
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub layers: Vec<ResLayer>,
}

impl ResNet {
    pub fn new(cfg: ResNetConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let kind = cfg.block_kind()?;
        let blocks = cfg.stage_blocks()?;
        let mut conv1 = Conv2d::new(
            cfg.in_channels,
            cfg.stem_channels,
            7,
            conv_cfg().stride(2).padding(3),
            vb.pp("conv1"),
        )?;
        let mut bn1 = BatchNorm::new(cfg.stem_channels, cfg.bn, vb.pp("bn1"))?;
        if cfg.frozen_stages >= 0 {
            conv1.freeze();
            bn1.freeze();
        }
        let mut inplanes = cfg.stem_channels;
        let mut layers = Vec::with_capacity(blocks.len());
        for (i, &n) in blocks.iter().enumerate() {
            let planes = cfg.base_channels << i;
            let lvb = vb.pp(format!("layer{}", i + 1));
            let mut layer = ResLayer { blocks: Vec::new() };
            for j in 0..n {
                let stride = if j == 0 { cfg.strides[i] } else { 1 };
                let bvb = lvb.pp(j);
                let (d, z, bn) = (cfg.dilations[i], cfg.zero_init_residual, cfg.bn);
                let block = match kind {
                    BlockKind::Basic => {
                        ResBlock::Basic(BasicBlock::new(inplanes, planes, stride, d, bn, z, bvb)?)
                    }
                    BlockKind::Bottleneck => ResBlock::Bottleneck(Bottleneck::new(
                        inplanes, planes, stride, d, bn, z, bvb,
                    )?),
                };
                inplanes = planes * kind.expansion();
                layer.blocks.push(block);
            }
            if cfg.frozen_stages > i as i32 {
                for b in &mut layer.blocks {
                    b.freeze();
                }
            }
            layers.push(layer);
        }
        Ok(ResNet {
            cfg,
            conv1,
            bn1,
            layers,
        })
    }

    pub fn config(&self) -> &ResNetConfig {
        &self.cfg
    }

    /// Output channels of the selected stages, in `out_indices` order.
    pub fn out_channels(&self) -> Vec<usize> {
        let all = self.cfg.stage_channels().unwrap_or_default();
        self.cfg.out_indices.iter().map(|&i| all[i]).collect()
    }

    /// The forward pass with every intermediate.
    pub fn forward_features(&self, x: &Tensor, train: bool) -> Result<ResNetFeatures> {
        // norm_eval keeps every BN in eval mode; frozen ones are eval anyway.
        let bn_train = train && !self.cfg.norm_eval;
        let stem = self.bn1.forward_relu_t(&self.conv1.forward(x)?, bn_train)?;
        let pooled = if self.cfg.with_maxpool {
            max_pool2d(&stem, &MaxPool2dConfig::RESNET_STEM)?
        } else {
            stem.clone()
        };
        let mut stages = Vec::with_capacity(self.layers.len());
        let mut h = pooled.clone();
        for layer in &self.layers {
            h = layer.forward_t(&h, bn_train)?;
            stages.push(h.clone());
        }
        Ok(ResNetFeatures {
            stem,
            pooled,
            stages,
        })
    }

    /// The stages selected by `out_indices` (C2..C5 for the defaults).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let f = self.forward_features(x, train)?;
        Ok(self
            .cfg
            .out_indices
            .iter()
            .map(|&i| f.stages[i].clone())
            .collect())
    }

    /// Parameters per part: `stem`, `layer1`, ….
    pub fn param_breakdown(&self) -> Vec<(String, usize)> {
        let mut v = vec![(
            "stem".to_string(),
            self.conv1.num_params() + self.bn1.num_params(),
        )];
        for (i, l) in self.layers.iter().enumerate() {
            v.push((format!("layer{}", i + 1), l.num_params()));
        }
        v
    }
}

impl CountParams for ResNet {
    fn num_params(&self) -> usize {
        self.conv1.num_params() + self.bn1.num_params() + self.layers.num_params()
    }
}

/// Loads torchvision ResNet weights into the backbone variables under `model_prefix` (e.g.
/// `"backbone.img_backbone."`, or `""` for a bare [`ResNet`]): the `.pth` file torchvision
/// publishes (a PyTorch zip pickle, read without Python; a `state_dict` key is looked into when
/// the top level has none) or the safetensors `scripts/convert_torchvision_resnet.py` writes.
/// The format is recognised by content. Every backbone variable must be in the file with its
/// shape; a classifier head (`fc.*`) in the file is ignored, any other extra key is an error.
/// The error names every missing, unexpected and mis-shaped key.
pub fn load_torchvision_weights(
    varmap: &VarMap,
    path: impl AsRef<Path>,
    model_prefix: &str,
) -> std::result::Result<WeightsReport, WeightsError> {
    let path = path.as_ref();
    let read_err = |e: candle_core::Error| WeightsError::Read {
        path: path.to_path_buf(),
        source: Box::new(e),
    };
    cobev_data::error::check_regular_file(path)?;
    let mut magic = [0u8; 4];
    let is_zip = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic))
        .map(|_| magic == *b"PK\x03\x04")
        .map_err(|e| read_err(e.into()))?;
    let mut tensors: std::collections::HashMap<String, Tensor> = if is_zip {
        let mut v = candle_core::pickle::read_all(path).map_err(read_err)?;
        if v.is_empty() {
            v = candle_core::pickle::read_all_with_key(path, Some("state_dict"))
                .map_err(read_err)?;
        }
        v.into_iter().collect()
    } else {
        candle_core::safetensors::load(path, &Device::Cpu).map_err(read_err)?
    };
    tensors.retain(|k, _| !k.starts_with("fc."));
    let opts = LoadOptions {
        model_prefix: model_prefix.to_string(),
        ..LoadOptions::default()
    };
    load_tensors(varmap, &tensors, &opts, &path.display().to_string())
}

// ---------------------------------------------------------------------------------------------
// Config
// ---------------------------------------------------------------------------------------------

/// The image backbone (mmdet `ResNet`, pytorch style).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageBackboneConfig {
    /// ResNet depth: 18, 34, 50, 101 or 152.
    pub depth: usize,
    /// mmdet `frozen_stages`: −1 freezes nothing, 0 the stem (conv1 + bn1), k also layer1..k.
    pub frozen_stages: i32,
    /// Keep every BatchNorm in eval mode during training.
    pub norm_eval: bool,
    /// Planes of the stem and of stage 1 (stage i has `width·2^i`): 64 as in torchvision,
    /// whose weights need it; narrower trunks are cheaper to train from scratch.
    #[serde(default = "default_width", skip_serializing_if = "is_default_width")]
    pub width: usize,
    /// torchvision ResNet weights (`.pth` as torchvision publishes them, or converted
    /// `.safetensors`) loaded into the backbone before training. Without them nothing is
    /// frozen: `frozen_stages` applies only to pretrained weights (freezing a random stem
    /// would keep it random).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pretrained: Option<std::path::PathBuf>,
}

impl Default for ImageBackboneConfig {
    fn default() -> Self {
        ImageBackboneConfig {
            depth: 101,
            frozen_stages: 0,
            norm_eval: false,
            width: default_width(),
            pretrained: None,
        }
    }
}

fn default_width() -> usize {
    64
}

fn is_default_width(w: &usize) -> bool {
    *w == default_width()
}

impl ImageBackboneConfig {
    /// The stages actually frozen: `frozen_stages` with pretrained weights, none (−1) without.
    pub fn effective_frozen_stages(&self) -> i32 {
        if self.pretrained.is_some() {
            self.frozen_stages
        } else {
            -1
        }
    }

    /// Channels of C2..C5.
    pub fn stage_channels(&self) -> [usize; 4] {
        let e = if self.depth >= 50 { 4 } else { 1 };
        let w = self.width;
        [w * e, 2 * w * e, 4 * w * e, 8 * w * e]
    }

    pub(crate) fn validate(&self) -> std::result::Result<(), ConfigError> {
        if ![18, 34, 50, 101, 152].contains(&self.depth) {
            return Err(ConfigError::new(
                "depth",
                self.depth.to_string(),
                "one of 18, 34, 50, 101, 152",
            ));
        }
        if !(-1..=4).contains(&self.frozen_stages) {
            return Err(ConfigError::new(
                "frozen_stages",
                self.frozen_stages.to_string(),
                "an integer in [-1, 4]",
            ));
        }
        in_range("width", self.width, 4, 256)?;
        if self.pretrained.is_some() && self.width != default_width() {
            return Err(ConfigError::new(
                "width",
                self.width.to_string(),
                "64 with `pretrained` (torchvision's ResNets are 64 wide)",
            ));
        }
        Ok(())
    }
}
