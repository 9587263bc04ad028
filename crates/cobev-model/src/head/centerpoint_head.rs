//! The CenterPoint detection head (mmdet3d `CenterHead` with `SeparateHead`, as CoBEV and
//! BEVHeight configure it; architecture.md §5).
//!
//! * `shared_conv`: ConvModule 3×3 C_in → 64 (no bias) + BN + ReLU.
//! * `task_heads.{t}`: one SeparateHead per task with the branches `reg` (2), `height` (1),
//!   `dim` (3), `rot` (2), optionally `vel` (2), and `heatmap` (n_cls), in that order. Each
//!   branch is `{name}.0` = ConvModule 3×3 64 → 64 (no bias) + BN + ReLU and `{name}.1` =
//!   Conv 3×3 64 → out with bias.
//!
//! Parameter names are mmdet3d's (`shared_conv.conv.weight`, `shared_conv.bn.running_var`,
//! `task_heads.0.reg.0.conv.weight`, `task_heads.0.heatmap.1.bias`, …) under the detector's
//! `head.` prefix. Initialisation as mmdet3d: every conv Kaiming-normal (fan_out, bias 0) except
//! the heatmap's last conv, which keeps PyTorch's default weight and starts its bias at
//! `init_bias` (−2.19); BN γ = 1, β = 0 (eps 1e-5, momentum 0.1).

use candle_core::{Module, ModuleT, Result, Tensor};
use candle_nn::init::Init;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::nn::{BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, ConvInit, CountParams};
use crate::vocabulary::{in_range, in_range_f64, ConfigError};

// ---------------------------------------------------------------------------------------------
// Config section (re-exported by `crate::config`)
// ---------------------------------------------------------------------------------------------

/// The CenterPoint head (mmdet3d `CenterHead` + `SeparateHead`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HeadConfig {
    /// Class names per task; labels are indices into their concatenation.
    pub tasks: Vec<Vec<String>>,
    /// Output channels of `shared_conv`.
    pub share_conv_channels: usize,
    /// Channels of each SeparateHead's hidden conv.
    pub head_conv: usize,
    /// Kernel of every SeparateHead conv (odd).
    pub final_kernel: usize,
    /// Predict (vx, vy). The reference head has them (trained towards 0); a single-frame
    /// detector has no use for them.
    pub velocity: bool,
    /// Initial bias of each heatmap's last conv (−2.19 ≈ logit of 0.1).
    pub init_bias: f64,
    /// BEV cells per target-map cell... expressed as mmdet3d does it: the head's `voxel_size`
    /// is the BEV cell divided by this factor, and the targets/decoding multiply it back.
    pub out_size_factor: usize,
}

impl Default for HeadConfig {
    fn default() -> Self {
        HeadConfig {
            tasks: nuscenes_tasks(),
            share_conv_channels: 64,
            head_conv: 64,
            final_kernel: 3,
            velocity: true,
            init_bias: -2.19,
            out_size_factor: 4,
        }
    }
}

/// The 10 nuScenes classes in the reference's 6 CenterPoint tasks.
pub fn nuscenes_tasks() -> Vec<Vec<String>> {
    [
        &["car"][..],
        &["truck", "construction_vehicle"],
        &["bus", "trailer"],
        &["barrier"],
        &["motorcycle", "bicycle"],
        &["pedestrian", "traffic_cone"],
    ]
    .iter()
    .map(|t| t.iter().map(|s| s.to_string()).collect())
    .collect()
}

impl HeadConfig {
    /// All class names in label order.
    pub fn class_names(&self) -> Vec<String> {
        self.tasks.iter().flatten().cloned().collect()
    }

    /// Width of the regression target: reg 2, height 1, dim 3, rot 2 (+ vel 2).
    pub fn code_size(&self) -> usize {
        if self.velocity {
            10
        } else {
            8
        }
    }

    pub(crate) fn validate(&self) -> std::result::Result<(), ConfigError> {
        if self.tasks.is_empty() || self.tasks.iter().any(|t| t.is_empty()) {
            return Err(ConfigError::new(
                "tasks",
                format!("{:?}", self.tasks),
                "at least one task, each with at least one class name",
            ));
        }
        let names = self.class_names();
        for (i, n) in names.iter().enumerate() {
            if n.trim().is_empty() {
                return Err(ConfigError::new(
                    "tasks",
                    format!("{n:?}"),
                    "non-empty class names",
                ));
            }
            if names[..i].contains(n) {
                return Err(ConfigError::new(
                    "tasks",
                    n.clone(),
                    "each class name in one task only, once",
                ));
            }
        }
        in_range("share_conv_channels", self.share_conv_channels, 1, 1024)?;
        in_range("head_conv", self.head_conv, 1, 1024)?;
        if self.final_kernel & 1 == 0 || !(1..=7).contains(&self.final_kernel) {
            return Err(ConfigError::new(
                "final_kernel",
                self.final_kernel.to_string(),
                "1, 3, 5 or 7",
            ));
        }
        in_range_f64("init_bias", self.init_bias, -20.0, 20.0)?;
        // It only scales the target voxel (cell / osf) back to the cell (voxel · osf): a power
        // of two keeps that round trip exact in f32.
        if !self.out_size_factor.is_power_of_two() || self.out_size_factor > 16 {
            return Err(ConfigError::new(
                "out_size_factor",
                self.out_size_factor.to_string(),
                "1, 2, 4, 8 or 16",
            ));
        }
        Ok(())
    }
}

/// mmcv `ConvModule(conv, bn, relu)` with the names `conv` and `bn`.
#[derive(Debug, Clone)]
pub struct ConvModule {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

impl ConvModule {
    /// k×k, stride 1, padding k/2, no bias, Kaiming-normal (fan_out) weights.
    pub fn new(in_c: usize, out_c: usize, k: usize, vb: VarBuilder) -> Result<Self> {
        let conv = Conv2d::new(
            in_c,
            out_c,
            k,
            Conv2dConfig::default()
                .padding(k / 2)
                .bias(false)
                .init(ConvInit::KaimingNormalFanOut),
            vb.pp("conv"),
        )?;
        let bn = BatchNorm::new(out_c, BatchNormConfig::default(), vb.pp("bn"))?;
        Ok(ConvModule { conv, bn })
    }
}

impl ModuleT for ConvModule {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&self.conv.forward(x)?, train)
    }
}

impl CountParams for ConvModule {
    fn num_params(&self) -> usize {
        self.conv.num_params() + self.bn.num_params()
    }
}

/// What a SeparateHead branch predicts; [`Output::name`] is its parameter prefix (mmdet3d's
/// `common_heads` key).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    Reg,
    Height,
    Dim,
    Rot,
    Vel,
    Heatmap,
}

impl Output {
    pub fn name(self) -> &'static str {
        match self {
            Output::Reg => "reg",
            Output::Height => "height",
            Output::Dim => "dim",
            Output::Rot => "rot",
            Output::Vel => "vel",
            Output::Heatmap => "heatmap",
        }
    }
}

/// One output branch of a SeparateHead: `{name}.0` (ConvModule) then `{name}.1` (Conv).
#[derive(Debug, Clone)]
pub struct HeadBranch {
    pub output: Output,
    pub hidden: ConvModule,
    pub out: Conv2d,
}

impl HeadBranch {
    pub fn out_channels(&self) -> usize {
        self.out.out_channels()
    }
}

impl CountParams for HeadBranch {
    fn num_params(&self) -> usize {
        self.hidden.num_params() + self.out.num_params()
    }
}

/// The raw outputs of one task, each [B, c, H, W] (logits for the heatmap, log-dims for dim).
#[derive(Debug, Clone)]
pub struct TaskOutput {
    pub reg: Tensor,
    pub height: Tensor,
    pub dim: Tensor,
    pub rot: Tensor,
    pub vel: Option<Tensor>,
    pub heatmap: Tensor,
}

impl TaskOutput {
    /// The regression maps concatenated in target order (reg, height, dim, rot[, vel]):
    /// [B, code_size, H, W].
    pub fn box_maps(&self) -> Result<Tensor> {
        let mut v = vec![&self.reg, &self.height, &self.dim, &self.rot];
        if let Some(vel) = &self.vel {
            v.push(vel);
        }
        Tensor::cat(&v, 1)
    }
}

/// The outputs of every task.
#[derive(Debug, Clone)]
pub struct HeadOutput {
    pub tasks: Vec<TaskOutput>,
}

/// mmdet3d `SeparateHead`.
#[derive(Debug, Clone)]
pub struct SeparateHead {
    pub branches: Vec<HeadBranch>,
}

impl SeparateHead {
    pub fn new(
        in_c: usize,
        n_cls: usize,
        cfg: &HeadConfig,
        vb: VarBuilder,
    ) -> Result<SeparateHead> {
        let mut outs = vec![
            (Output::Reg, 2),
            (Output::Height, 1),
            (Output::Dim, 3),
            (Output::Rot, 2),
        ];
        if cfg.velocity {
            outs.push((Output::Vel, 2));
        }
        outs.push((Output::Heatmap, n_cls));
        let k = cfg.final_kernel;
        let mut branches = Vec::with_capacity(outs.len());
        for (output, out_c) in outs {
            let bvb = vb.pp(output.name());
            let hidden = ConvModule::new(in_c, cfg.head_conv, k, bvb.pp(0))?;
            let last = bvb.pp(1);
            let conv_cfg = Conv2dConfig::default().padding(k / 2).bias(true);
            let out = if output == Output::Heatmap {
                // Registering the bias first makes the conv pick up this initial value.
                last.get_with_hints(out_c, "bias", Init::Const(cfg.init_bias))?;
                Conv2d::new(cfg.head_conv, out_c, k, conv_cfg, last)?
            } else {
                Conv2d::new(
                    cfg.head_conv,
                    out_c,
                    k,
                    conv_cfg.init(ConvInit::KaimingNormalFanOut),
                    last,
                )?
            };
            branches.push(HeadBranch {
                output,
                hidden,
                out,
            });
        }
        Ok(SeparateHead { branches })
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<TaskOutput> {
        let mut reg = None;
        let mut height = None;
        let mut dim = None;
        let mut rot = None;
        let mut vel = None;
        let mut heatmap = None;
        // The branches' hidden convs read the same input: one stacked conv for all of them.
        let hidden: Vec<&Conv2d> = self.branches.iter().map(|b| &b.hidden.conv).collect();
        let hidden = crate::nn::conv2d::forward_stacked(&hidden, x)?;
        for (b, h) in self.branches.iter().zip(hidden) {
            let y = Some(
                b.out
                    .forward(&b.hidden.bn.forward_relu_t(&h.contiguous()?, train)?)?,
            );
            match b.output {
                Output::Reg => reg = y,
                Output::Height => height = y,
                Output::Dim => dim = y,
                Output::Rot => rot = y,
                Output::Vel => vel = y,
                Output::Heatmap => heatmap = y,
            }
        }
        let missing = || candle_core::Error::Msg("SeparateHead: a branch is missing".into());
        Ok(TaskOutput {
            reg: reg.ok_or_else(missing)?,
            height: height.ok_or_else(missing)?,
            dim: dim.ok_or_else(missing)?,
            rot: rot.ok_or_else(missing)?,
            vel,
            heatmap: heatmap.ok_or_else(missing)?,
        })
    }
}

impl CountParams for SeparateHead {
    fn num_params(&self) -> usize {
        self.branches.num_params()
    }
}

/// mmdet3d `CenterHead` (its network part; targets, loss and decoding live in
/// [`crate::head::targets`], [`crate::head::losses`], [`crate::head::decode`]).
#[derive(Debug, Clone)]
pub struct CenterPointHead {
    pub shared_conv: ConvModule,
    pub task_heads: Vec<SeparateHead>,
}

impl CenterPointHead {
    /// `vb` is the head's root (`head` in the detector): parameters go under `shared_conv` and
    /// `task_heads.{t}`.
    pub fn new(in_c: usize, cfg: &HeadConfig, vb: VarBuilder) -> Result<Self> {
        let shared_conv = ConvModule::new(in_c, cfg.share_conv_channels, 3, vb.pp("shared_conv"))?;
        let task_heads = cfg
            .tasks
            .iter()
            .enumerate()
            .map(|(t, classes)| {
                SeparateHead::new(
                    cfg.share_conv_channels,
                    classes.len(),
                    cfg,
                    vb.pp("task_heads").pp(t),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(CenterPointHead {
            shared_conv,
            task_heads,
        })
    }

    /// `x` [B, C_in, H, W] → per-task outputs at the same resolution.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<HeadOutput> {
        let s = self.shared_conv.forward_t(x, train)?;
        let tasks = self
            .task_heads
            .iter()
            .map(|h| h.forward_t(&s, train))
            .collect::<Result<Vec<_>>>()?;
        Ok(HeadOutput { tasks })
    }
}

impl CountParams for CenterPointHead {
    fn num_params(&self) -> usize {
        self.shared_conv.num_params() + self.task_heads.num_params()
    }
}
