//! Typed configuration of the whole CoBEV detector (`configs/*.json`).
//!
//! Every section has the paper's value as its default (`DetectorConfig::default()` is the
//! paper's main model: CoBEV-R101 on DAIR-V2X-I with 0.4 m BEV cells, CFS fusion and hybrid
//! lifting), every file is checked by [`DetectorConfig::validate`] when it is loaded, and a bad
//! value gets a [`ConfigError`] naming the dotted field path and the allowed range.
//!
//! Where the reference configs differ from the paper (see
//! `docs/paper-vs-reference.md`), the JSON files under `configs/` spell the reference numbers out
//! explicitly, so a config file reads as the experiment it reproduces.

use std::path::Path;

use cobev_data::DataError;
use serde::{Deserialize, Serialize};

use crate::lifting::frustum::FrustumConfig;
use crate::vocabulary::{in_range, in_range_f64, ConfigError, Convention};

pub mod memory;

// The sections defined beside the code they configure, re-exported so that the whole config
// tree reads from this module.
pub use crate::image::backbone::ImageBackboneConfig;
pub use crate::image::image_norm::{ChannelOrder, ImageConfig};
pub use crate::image::neck::ImageNeckConfig;
pub use crate::lifting::camera_aware_hybrid_lifting::{
    CameraNorm, LiftingConfig, LiftingMode, SingleBranchBev,
};

// ---------------------------------------------------------------------------------------------
// Enumerations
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

/// How a physical box (l along the heading, w across) is written into the head's
/// (dx, dy, dz) regression channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BoxConvention {
    /// dx = l (along the heading), dy = w: the geometric meaning of the channels.
    #[default]
    Physical,
    /// The reference's quirk (datasets.md §3): dx = w, dy = l, yaw unchanged, so the training
    /// footprint is the physical one turned by 90°. Needed to use reference weights.
    ReferenceDxW,
}

// ---------------------------------------------------------------------------------------------
// Sections
// ---------------------------------------------------------------------------------------------

/// The voxel grid of the partial-pillar pooling; its x/y cells are the BEV cells.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GridConfig {
    /// [lower, upper, cell] per axis (ego frame, metres).
    pub x_bound: [f64; 3],
    pub y_bound: [f64; 3],
    pub z_bound: [f64; 3],
}

impl Default for GridConfig {
    fn default() -> Self {
        GridConfig {
            x_bound: [0.0, 102.4, 0.4],
            y_bound: [-51.2, 51.2, 0.4],
            z_bound: [-5.0, 3.0, 1.0],
        }
    }
}

impl GridConfig {
    /// (nx, ny, nz) as the reference's `voxel_num` (`LongTensor((upper − lower)/cell)`).
    pub fn size(&self) -> [usize; 3] {
        [
            axis_cells(&self.x_bound),
            axis_cells(&self.y_bound),
            axis_cells(&self.z_bound),
        ]
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, b) in [
            ("x_bound", self.x_bound),
            ("y_bound", self.y_bound),
            ("z_bound", self.z_bound),
        ] {
            let [lo, hi, c] = b;
            if !(lo.is_finite() && hi.is_finite() && c.is_finite() && hi > lo && c > 0.0) {
                return Err(ConfigError::new(
                    name,
                    format!("{b:?}"),
                    "[lower, upper, cell] with lower < upper and cell > 0",
                ));
            }
            let n = (hi - lo) / c;
            if (n - n.round()).abs() > 1e-6 || !(1.0..=4096.0).contains(&n.round()) {
                return Err(ConfigError::new(
                    name,
                    format!("{b:?}"),
                    "a range that is a whole number (1..4096) of cells",
                ));
            }
        }
        Ok(())
    }
}

/// Truncating like `LongTensor`, after absorbing the rounding of (hi − lo)/cell (e.g. 0.8 m
/// cells over 102.4 m give 127.99999999999999 in f64 but exactly 128 in the reference's f32).
fn axis_cells(b: &[f64; 3]) -> usize {
    let n = (b[1] - b[0]) / b[2];
    (n + 1e-6).floor() as usize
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
    fn validate(&self, channels: usize) -> Result<(), ConfigError> {
        in_range(
            "cfs_reduction_ratio",
            self.cfs_reduction_ratio,
            1,
            2 * channels,
        )
    }
}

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

    fn validate(&self) -> Result<(), ConfigError> {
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

    fn validate(&self) -> Result<(), ConfigError> {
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

/// Heatmap and regression targets (`train_cfg`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TargetConfig {
    /// Object slots per task and sample; boxes beyond are ignored.
    pub max_objs: usize,
    /// `min_overlap` of the CenterNet Gaussian radius.
    pub gaussian_overlap: f64,
    /// Smallest Gaussian radius, in target-map cells.
    pub min_radius: usize,
}

impl Default for TargetConfig {
    fn default() -> Self {
        TargetConfig {
            max_objs: 500,
            gaussian_overlap: 0.1,
            min_radius: 2,
        }
    }
}

impl TargetConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        in_range("max_objs", self.max_objs, 1, 100_000)?;
        if !(self.gaussian_overlap > 0.0 && self.gaussian_overlap < 1.0) {
            return Err(ConfigError::new(
                "gaussian_overlap",
                self.gaussian_overlap.to_string(),
                "a value in (0, 1)",
            ));
        }
        in_range("min_radius", self.min_radius, 0, 64)
    }
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// The detection loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// GaussianFocalLoss α (the exponent on (1 − p) and p).
    pub focal_alpha: f64,
    /// GaussianFocalLoss γ (the exponent on (1 − target) of negatives).
    pub focal_gamma: f64,
    pub heatmap_weight: f64,
    /// L1 loss weight (0.25).
    pub bbox_weight: f64,
    /// Per-channel weights of the regression target (length = the head's code size).
    pub code_weights: Vec<f64>,
    /// Weight of the dense depth supervision (`depth_height_supervision`; BEVDepth uses 3).
    /// 0 = off, the paper's default.
    #[serde(skip_serializing_if = "is_zero")]
    pub depth_weight: f64,
    /// Weight of the dense height supervision. 0 = off, the paper's default.
    #[serde(skip_serializing_if = "is_zero")]
    pub height_weight: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            focal_alpha: 2.0,
            focal_gamma: 4.0,
            heatmap_weight: 1.0,
            bbox_weight: 0.25,
            code_weights: vec![1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 0.5],
            depth_weight: 0.0,
            height_weight: 0.0,
        }
    }
}

impl LossConfig {
    fn validate(&self, code_size: usize) -> Result<(), ConfigError> {
        in_range_f64("focal_alpha", self.focal_alpha, 0.0, 10.0)?;
        in_range_f64("focal_gamma", self.focal_gamma, 0.0, 10.0)?;
        in_range_f64("heatmap_weight", self.heatmap_weight, 0.0, 1e3)?;
        in_range_f64("bbox_weight", self.bbox_weight, 0.0, 1e3)?;
        in_range_f64("depth_weight", self.depth_weight, 0.0, 1e3)?;
        in_range_f64("height_weight", self.height_weight, 0.0, 1e3)?;
        if self.code_weights.len() != code_size {
            return Err(ConfigError::new(
                "code_weights",
                format!("{:?}", self.code_weights),
                format!(
                    "{code_size} weights (reg 2, height 1, dim 3, rot 2{}), matching head.velocity",
                    if code_size == 10 { ", vel 2" } else { "" }
                ),
            ));
        }
        for (i, w) in self.code_weights.iter().enumerate() {
            in_range_f64(&format!("code_weights[{i}]"), *w, 0.0, 1e3)?;
        }
        Ok(())
    }
}

/// Decoding (`bbox_coder` + `test_cfg`) and the KITTI export (`result2kitti`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DecodeConfig {
    /// Top-K over (class, y, x) per task.
    pub max_num: usize,
    /// Keep scores strictly above this.
    pub score_threshold: f64,
    /// [x0, y0, z0, x1, y1, z1]: box centres (z = centre) outside are dropped.
    pub post_center_range: [f64; 6],
    /// Circle-NMS threshold per task, a **squared** centre distance in m².
    pub nms_min_radius: Vec<f64>,
    /// Boxes kept per task after NMS.
    pub post_max_size: usize,
    /// `result2kitti`'s score filter.
    pub kitti_score_threshold: f64,
}

impl Default for DecodeConfig {
    fn default() -> Self {
        DecodeConfig {
            max_num: 500,
            score_threshold: 0.1,
            post_center_range: [0.0, -61.2, -10.0, 122.4, 61.2, 10.0],
            nms_min_radius: vec![4.0, 12.0, 10.0, 1.0, 0.85, 0.175],
            post_max_size: 83,
            kitti_score_threshold: 0.45,
        }
    }
}

impl DecodeConfig {
    fn validate(&self, num_tasks: usize) -> Result<(), ConfigError> {
        in_range("max_num", self.max_num, 1, 100_000)?;
        in_range_f64("score_threshold", self.score_threshold, 0.0, 1.0)?;
        let r = self.post_center_range;
        if r.iter().any(|v| !v.is_finite()) || r[0] > r[3] || r[1] > r[4] || r[2] > r[5] {
            return Err(ConfigError::new(
                "post_center_range",
                format!("{r:?}"),
                "[x0, y0, z0, x1, y1, z1] with finite lower ≤ upper",
            ));
        }
        if self.nms_min_radius.len() != num_tasks {
            return Err(ConfigError::new(
                "nms_min_radius",
                format!("{:?}", self.nms_min_radius),
                format!("{num_tasks} values, one per head task"),
            ));
        }
        for (i, v) in self.nms_min_radius.iter().enumerate() {
            in_range_f64(&format!("nms_min_radius[{i}]"), *v, 0.0, 1e4)?;
        }
        in_range("post_max_size", self.post_max_size, 1, 100_000)?;
        in_range_f64(
            "kitti_score_threshold",
            self.kitti_score_threshold,
            0.0,
            1.0,
        )
    }
}

// ---------------------------------------------------------------------------------------------
// The whole detector
// ---------------------------------------------------------------------------------------------

/// Configuration of a CoBEV detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorConfig {
    /// A label for logs and reports.
    pub name: String,
    /// Which convention the lifting geometry follows: frustum bins, pixel grid, horizon rule of
    /// the height branch and voxel index rule (frustum.rs, lifting_geometry.rs,
    /// partial_pillar_pooling.rs). `reference` reproduces the released code bit for bit.
    pub convention: Convention,
    /// Input size, feature stride, depth and height bins.
    pub frustum: FrustumConfig,
    pub image: ImageConfig,
    pub backbone: ImageBackboneConfig,
    pub image_neck: ImageNeckConfig,
    pub lifting: LiftingConfig,
    pub grid: GridConfig,
    pub fusion: FusionConfig,
    pub bev_encoder: BevEncoderConfig,
    pub head: HeadConfig,
    pub targets: TargetConfig,
    pub loss: LossConfig,
    pub decode: DecodeConfig,
    pub box_convention: BoxConvention,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        DetectorConfig {
            name: "cobev".to_string(),
            convention: Convention::Paper,
            frustum: FrustumConfig::default(),
            image: ImageConfig::default(),
            backbone: ImageBackboneConfig::default(),
            image_neck: ImageNeckConfig::default(),
            lifting: LiftingConfig::default(),
            grid: GridConfig::default(),
            fusion: FusionConfig::default(),
            bev_encoder: BevEncoderConfig::default(),
            head: HeadConfig::default(),
            targets: TargetConfig::default(),
            loss: LossConfig::default(),
            decode: DecodeConfig::default(),
            box_convention: BoxConvention::Physical,
        }
    }
}

impl DetectorConfig {
    /// Whether the pooled volume goes through a volume reduction: the hybrid's fuser, or a
    /// single branch with `lifting.single_branch_bev = volume_reduction`. Otherwise the single
    /// branch pools full pillars.
    pub fn reduces_volume(&self) -> bool {
        self.lifting.mode == LiftingMode::Hybrid
            || self.lifting.single_branch_bev == SingleBranchBev::VolumeReduction
    }

    /// Checks every field and the relations between sections. The error's `field` is the
    /// dotted path (`head.tasks`, `grid.x_bound`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        // FrustumConfig's errors already carry the `frustum.` prefix.
        self.frustum.validate()?;
        self.image.validate().map_err(|e| e.within("image"))?;
        self.backbone.validate().map_err(|e| e.within("backbone"))?;
        self.image_neck
            .validate()
            .map_err(|e| e.within("image_neck"))?;
        self.lifting.validate().map_err(|e| e.within("lifting"))?;
        self.grid.validate().map_err(|e| e.within("grid"))?;
        self.fusion
            .validate(self.lifting.context_channels)
            .map_err(|e| e.within("fusion"))?;
        self.bev_encoder
            .validate()
            .map_err(|e| e.within("bev_encoder"))?;
        self.head.validate().map_err(|e| e.within("head"))?;
        self.targets.validate().map_err(|e| e.within("targets"))?;
        self.loss
            .validate(self.head.code_size())
            .map_err(|e| e.within("loss"))?;
        self.decode
            .validate(self.head.tasks.len())
            .map_err(|e| e.within("decode"))?;

        // Cross-section relations.
        for (field, w, has) in [
            (
                "loss.depth_weight",
                self.loss.depth_weight,
                self.lifting.mode.has_depth(),
            ),
            (
                "loss.height_weight",
                self.loss.height_weight,
                self.lifting.mode.has_height(),
            ),
        ] {
            if w > 0.0 && !has {
                return Err(ConfigError::new(
                    field,
                    w.to_string(),
                    format!(
                        "0: lifting.mode = {:?} has no such branch to supervise",
                        self.lifting.mode
                    ),
                ));
            }
        }
        let strides = &self.image_neck.upsample_strides;
        // SECONDFPN levels must all land on the same map: C2 is at stride 4 of the input, so
        // level i (stride 4·2^i) times its upsample factor must equal `image.downsample`.
        for (i, s) in strides.iter().enumerate() {
            let level = 4.0 * (1 << i) as f64;
            if (level / s - self.frustum.downsample as f64).abs() > 1e-9 {
                return Err(ConfigError::new(
                    format!("image_neck.upsample_strides[{i}]"),
                    s.to_string(),
                    format!(
                        "{} so that stage C{} (stride {level}) lands at frustum.downsample = {}",
                        level / self.frustum.downsample as f64,
                        i + 2,
                        self.frustum.downsample
                    ),
                ));
            }
        }
        // The image must be divisible down to C5 (stride 32) for the neck to line up.
        for (i, d) in self.frustum.final_dim.iter().enumerate() {
            if d % 32 != 0 {
                return Err(ConfigError::new(
                    format!("frustum.final_dim[{i}]"),
                    d.to_string(),
                    "a multiple of 32 (the backbone's C5 stride)",
                ));
            }
        }
        let [nx, ny, nz] = self.grid.size();
        let total = *self.bev_encoder.level_strides().last().unwrap_or(&1);
        for (name, n) in [("x_bound", nx), ("y_bound", ny)] {
            if n % total != 0 {
                return Err(ConfigError::new(
                    format!("grid.{name}"),
                    format!("{n} cells"),
                    format!("a multiple of {total} cells (the BEV trunk's overall stride)"),
                ));
            }
        }
        if self.reduces_volume() && !(1..=8).contains(&nz) {
            return Err(ConfigError::new(
                "grid.z_bound",
                format!("{nz} cells"),
                "1 to 8 z cells (volume reduction's three stride-2 convs must reach 1)",
            ));
        }
        let mem = memory::MemoryEstimate::of(self);
        if mem.per_sample() > memory::MAX_SAMPLE_BYTES {
            let (stage, bytes) = mem.largest();
            let field = match stage {
                "backbone" => "frustum.final_dim",
                "image_neck" => "image_neck.out_channels",
                "depth_height_net" => "lifting.mid_channels",
                _ => "grid",
            };
            return Err(ConfigError::new(
                field,
                format!(
                    "a forward pass of about {} per sample ({stage}: {})",
                    memory::gib(mem.per_sample()),
                    memory::gib(bytes)
                ),
                format!(
                    "at most {} per sample (a smaller grid, input or width)",
                    memory::gib(memory::MAX_SAMPLE_BYTES)
                ),
            ));
        }
        if self.grid.x_bound[2] != self.grid.y_bound[2] {
            return Err(ConfigError::new(
                "grid.y_bound",
                format!("{:?}", self.grid.y_bound),
                format!(
                    "the same cell as grid.x_bound ({}): the BEV maps are square-celled",
                    self.grid.x_bound[2]
                ),
            ));
        }
        Ok(())
    }

    /// Parses and validates a JSON config. Syntax errors name the file and line; invalid
    /// values name the file and the field.
    pub fn from_json(text: &str, path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let cfg: DetectorConfig = cobev_data::error::parse_json_object(text, path)?;
        cfg.validate().map_err(|e| e.in_file(path))?;
        Ok(cfg)
    }

    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let text = cobev_data::error::read_text(path)?;
        Self::from_json(&text, path)
    }

    /// Pretty JSON (every field written out).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("configs always serialise")
    }

    /// The BEV map size (ny rows, nx columns) the head works on.
    pub fn bev_size(&self) -> (usize, usize) {
        let [nx, ny, _] = self.grid.size();
        (ny, nx)
    }

    /// Lower x, y corner of the BEV grid and its cell (the head's `pc_range[:2]` and
    /// `voxel_size · out_size_factor`).
    pub fn bev_origin_and_cell(&self) -> (f64, f64, f64) {
        (
            self.grid.x_bound[0],
            self.grid.y_bound[0],
            self.grid.x_bound[2],
        )
    }
}

// ---------------------------------------------------------------------------------------------
// Checks
// ---------------------------------------------------------------------------------------------

impl DetectorConfig {
    /// Checks the head's classes against the class list of the dataset it is trained or
    /// evaluated on: a task naming a class the dataset does not have (a typo, another
    /// benchmark's name) would never get a target and silently stay untrained. The error names
    /// the field `head.tasks[i][j]`, the value and the dataset's classes.
    pub fn check_classes<S: AsRef<str>>(&self, dataset_classes: &[S]) -> Result<(), ConfigError> {
        for (i, task) in self.head.tasks.iter().enumerate() {
            for (j, name) in task.iter().enumerate() {
                if !dataset_classes.iter().any(|k| k.as_ref() == name) {
                    let known: Vec<&str> = dataset_classes.iter().map(AsRef::as_ref).collect();
                    return Err(ConfigError::new(
                        format!("head.tasks[{i}][{j}]"),
                        format!("{name:?}"),
                        format!("a class of the dataset's class list ({})", known.join(", ")),
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_round_trips() {
        let c = DetectorConfig::default();
        c.validate().unwrap();
        let back = DetectorConfig::from_json(&c.to_json(), "x.json").unwrap();
        assert_eq!(back, c);
        assert_eq!(c.grid.size(), [256, 256, 8]);
        assert_eq!(c.frustum.depth.count(), 256);
        assert_eq!(c.frustum.height.count, 90);
        assert_eq!(c.head.class_names().len(), 10);
    }

    #[test]
    fn reference_grid_sizes() {
        let g = GridConfig {
            x_bound: [0.0, 102.4, 0.8],
            y_bound: [-51.2, 51.2, 0.8],
            z_bound: [-5.0, 3.0, 8.0],
        };
        assert_eq!(g.size(), [128, 128, 1]);
    }

    #[test]
    fn errors_name_the_field_and_range() {
        let mut c = DetectorConfig::default();
        c.head.tasks = vec![vec!["car".into()], vec![]];
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "head.tasks");

        let mut c = DetectorConfig::default();
        c.loss.code_weights.pop();
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "loss.code_weights");
        assert!(e.allowed.contains("10 weights"), "{e}");

        let mut c = DetectorConfig::default();
        c.grid.x_bound = [0.0, 102.4, 0.7];
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "grid.x_bound");

        let mut c = DetectorConfig::default();
        c.decode.nms_min_radius = vec![1.0];
        assert_eq!(c.validate().unwrap_err().field, "decode.nms_min_radius");

        let mut c = DetectorConfig::default();
        c.image_neck.upsample_strides[3] = 4.0;
        assert_eq!(
            c.validate().unwrap_err().field,
            "image_neck.upsample_strides[3]"
        );

        let mut c = DetectorConfig::default();
        c.targets.gaussian_overlap = 1.5;
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "targets.gaussian_overlap");
        assert!(e.to_string().contains("(0, 1)"), "{e}");

        let mut c = DetectorConfig::default();
        c.backbone.width = 2;
        assert_eq!(c.validate().unwrap_err().field, "backbone.width");
        c.backbone.width = 32;
        c.validate().unwrap();
        assert_eq!(c.backbone.stage_channels(), [128, 256, 512, 1024]);
        c.backbone.pretrained = Some("r101.pth".into());
        let e = c.validate().unwrap_err();
        assert!(
            e.field == "backbone.width" && e.to_string().contains("pretrained"),
            "{e}"
        );
        // The default width is not written, so older configs keep their fingerprint.
        let j = serde_json::to_value(DetectorConfig::default()).unwrap();
        assert!(j["backbone"].get("width").is_none());

        // out_size_factor only scales the target voxel and back: a power of two keeps it exact.
        let mut c = DetectorConfig::default();
        c.head.out_size_factor = 3;
        let e = c.validate().unwrap_err();
        assert!(e.field == "head.out_size_factor" && e.allowed.contains("1, 2, 4, 8 or 16"));
        c.head.out_size_factor = 8;
        c.validate().unwrap();
    }

    #[test]
    fn file_errors_name_file_and_line() {
        let e = DetectorConfig::from_json("{\n \"head\": {\n \"velocity\": 3 }}", "bad.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.json") && e.contains('3'), "{e}");
        let e = DetectorConfig::from_json("{\"nope\": 1}", "u.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("u.json") && e.contains("nope"), "{e}");
        let e = DetectorConfig::from_json("{\"targets\": {\"min_radius\": 100}}", "r.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("r.json") && e.contains("targets.min_radius"),
            "{e}"
        );
        // serde would read a struct from an array: `[]` is no config of defaults.
        let e = DetectorConfig::from_json("[]", "a.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("a.json") && e.contains("found an array"), "{e}");
    }

    #[test]
    fn velocity_off_needs_eight_code_weights() {
        let mut c = DetectorConfig::default();
        c.head.velocity = false;
        assert_eq!(c.validate().unwrap_err().field, "loss.code_weights");
        c.loss.code_weights.truncate(8);
        c.validate().unwrap();
    }

    /// Issue 12: a head task naming an unknown class is an error naming the field.
    #[test]
    fn head_classes_must_be_the_datasets() {
        let mut c = DetectorConfig::default();
        let names = c.head.class_names();
        c.check_classes(&names).unwrap();
        c.head.tasks[1][1] = "constructoin_vehicle".into();
        let e = c.check_classes(&names).unwrap_err();
        assert_eq!(e.field, "head.tasks[1][1]");
        let m = e.to_string();
        assert!(
            m.contains("\"constructoin_vehicle\"") && m.contains("car, truck"),
            "{m}"
        );
    }

    /// Issue 12: a 4096 × 4096 grid passed validation and aborted on an allocation.
    #[test]
    fn a_config_that_cannot_fit_is_refused_with_its_estimate() {
        let mut c = DetectorConfig::default();
        c.grid.x_bound = [0.0, 409.6, 0.1];
        c.grid.y_bound = [-204.8, 204.8, 0.1];
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "grid");
        let m = e.to_string();
        assert!(
            m.contains("GiB per sample") && m.contains("at most 64.00 GiB"),
            "{m}"
        );
        let mut c = DetectorConfig::default();
        c.frustum.final_dim = [8192, 8192];
        assert_eq!(c.validate().unwrap_err().field, "frustum.final_dim");
    }
}
