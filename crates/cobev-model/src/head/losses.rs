//! The detection loss of BEVHeight/CoBEV's head (`BEVHeightHead.loss`; architecture.md §5):
//! per task, a Gaussian focal loss on the heatmap plus a weighted L1 loss on the regression
//! maps at the target cells, summed over tasks. The reference has no depth or height
//! supervision; the optional one is in `depth_height_supervision`.
//!
//! * heatmap: p = clamp(σ(x), 1e−4, 1 − 1e−4);
//!   `Σ −log(p + ε)(1 − p)^α [t = 1] − log(1 − p + ε) p^α (1 − t)^γ` (ε = 1e−12, mmdet's
//!   `gaussian_focal_loss`), divided by max(1, #(t = 1)), times `heatmap_weight`;
//! * boxes: `Σ |pred − target| · code_weight` over the used object slots, divided by
//!   max(1e−4, #slots), times `bbox_weight` (0.25).
//!
//! The normalisers are constants (the reference takes them with `.item()`), so they carry no
//! gradient. Everything is written with candle ops whose backward is correct in 0.11
//! (sigmoid, clamp, log, powf, abs, index_select) and is gradient-checked
//! in f64 in the tests.

use candle_core::{bail, DType, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::head::centerpoint_head::HeadOutput;
use crate::head::targets::{Targets, TaskTargets};
use crate::vocabulary::{in_range_f64, ConfigError};

// ---------------------------------------------------------------------------------------------
// Config section (re-exported by `crate::config`)
// ---------------------------------------------------------------------------------------------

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
    pub(crate) fn validate(&self, code_size: usize) -> std::result::Result<(), ConfigError> {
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

/// The clamp of mmdet3d's `clip_sigmoid`.
pub const CLIP_SIGMOID_EPS: f64 = 1e-4;
/// The ε inside mmdet's focal-loss logarithms.
const LOG_EPS: f64 = 1e-12;

/// Losses of one task (scalars).
#[derive(Debug, Clone)]
pub struct TaskLoss {
    pub heatmap: Tensor,
    pub bbox: Tensor,
}

/// The detection loss and its pieces.
#[derive(Debug, Clone)]
pub struct DetectionLoss {
    /// Σ over tasks of heatmap + bbox, plus the lifting supervision when on: what training
    /// minimises.
    pub total: Tensor,
    pub tasks: Vec<TaskLoss>,
    /// The dense depth supervision (`depth_height_supervision`), when on.
    pub depth: Option<Tensor>,
    /// The dense height supervision, when on.
    pub height: Option<Tensor>,
}

impl DetectionLoss {
    /// (heatmap, bbox) summed over tasks, as f64 (for logging).
    pub fn parts(&self) -> Result<(f64, f64)> {
        let mut h = 0.0;
        let mut b = 0.0;
        for t in &self.tasks {
            h += t.heatmap.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            b += t.bbox.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        }
        Ok((h, b))
    }
}

/// `clamp(sigmoid(x), 1e−4, 1 − 1e−4)`.
pub fn clip_sigmoid(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::sigmoid(x)?.clamp(CLIP_SIGMOID_EPS, 1.0 - CLIP_SIGMOID_EPS)
}

/// mmdet's element-wise `gaussian_focal_loss` summed: `p` are probabilities, `target` the
/// Gaussian heatmap (same shape; it carries no gradient).
pub fn gaussian_focal_loss_sum(
    p: &Tensor,
    target: &Tensor,
    alpha: f64,
    gamma: f64,
) -> Result<Tensor> {
    let t = target.detach().to_dtype(p.dtype())?;
    let pos = t.eq(1.0)?.to_dtype(p.dtype())?;
    let neg_w = t.affine(-1.0, 1.0)?.powf(gamma)?;
    let one_minus_p = p.affine(-1.0, 1.0)?;
    let pos_loss = ((p + LOG_EPS)?.log()? * one_minus_p.powf(alpha)?)?.mul(&pos)?;
    let neg_loss = ((one_minus_p + LOG_EPS)?.log()? * p.powf(alpha)?)?.mul(&neg_w)?;
    (pos_loss + neg_loss)?.sum_all()?.neg()
}

/// The heatmap loss of one task: logits [B, n, H, W], target of the same shape.
pub fn heatmap_loss(
    logits: &Tensor,
    target: &Tensor,
    num_peaks: usize,
    cfg: &LossConfig,
) -> Result<Tensor> {
    if logits.dims() != target.dims() {
        bail!(
            "heatmap loss: logits {:?} vs target {:?}",
            logits.dims(),
            target.dims()
        );
    }
    let p = clip_sigmoid(logits)?;
    let s = gaussian_focal_loss_sum(&p, target, cfg.focal_alpha, cfg.focal_gamma)?;
    s.affine(cfg.heatmap_weight / (num_peaks.max(1) as f64), 0.0)
}

/// The L1 box loss of one task: `box_maps` [B, code, H, W] gathered at the used slots of `t`.
pub fn box_l1_loss(
    box_maps: &Tensor,
    t: &TaskTargets,
    targets: &Targets,
    cfg: &LossConfig,
) -> Result<Tensor> {
    let (b, c, h, w) = box_maps.dims4()?;
    if b != targets.batch || c != targets.code_size || h != targets.map_h || w != targets.map_w {
        bail!(
            "box loss: maps {:?} vs targets [B {}, code {}, {}×{}]",
            box_maps.dims(),
            targets.batch,
            targets.code_size,
            targets.map_h,
            targets.map_w
        );
    }
    if cfg.code_weights.len() != c {
        bail!(
            "box loss: {} code weights for {c} regression channels",
            cfg.code_weights.len()
        );
    }
    let m = targets.max_objs;
    let mut rows = Vec::new();
    let mut vals = Vec::new();
    for (slot, &used) in t.mask.iter().enumerate() {
        if used == 0 {
            continue;
        }
        let bi = slot / m;
        rows.push((bi * h * w) as u32 + t.ind[slot]);
        vals.extend_from_slice(&t.anno_box[slot * c..(slot + 1) * c]);
    }
    let dev = box_maps.device();
    let dtype = box_maps.dtype();
    if rows.is_empty() {
        return Tensor::zeros((), dtype, dev);
    }
    let n = rows.len();
    let flat = box_maps.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
    let pred = flat.index_select(&Tensor::new(rows, dev)?, 0)?;
    let target = Tensor::from_vec(vals, (n, c), dev)?.to_dtype(dtype)?;
    let weights = Tensor::new(cfg.code_weights.as_slice(), dev)?.to_dtype(dtype)?;
    let l1 = (pred - target)?.abs()?.broadcast_mul(&weights)?.sum_all()?;
    l1.affine(cfg.bbox_weight / (n as f64).max(1e-4), 0.0)
}

/// The full detection loss of a batch.
pub fn detection_loss(
    out: &HeadOutput,
    targets: &Targets,
    cfg: &LossConfig,
) -> Result<DetectionLoss> {
    if out.tasks.len() != targets.tasks.len() {
        bail!(
            "loss: {} head tasks but {} target tasks",
            out.tasks.len(),
            targets.tasks.len()
        );
    }
    let mut tasks = Vec::with_capacity(out.tasks.len());
    let mut total: Option<Tensor> = None;
    for (o, t) in out.tasks.iter().zip(&targets.tasks) {
        let (bsz, n, h, w) = o.heatmap.dims4()?;
        let dev = o.heatmap.device();
        let hm_target = Tensor::from_slice(&t.heatmap, (bsz, n, h, w), dev)?;
        let heatmap = heatmap_loss(&o.heatmap, &hm_target, t.num_peaks(), cfg)?;
        let bbox = box_l1_loss(&o.box_maps()?, t, targets, cfg)?;
        let s = (&heatmap + &bbox)?;
        total = Some(match total {
            None => s,
            Some(acc) => (acc + s)?,
        });
        tasks.push(TaskLoss { heatmap, bbox });
    }
    let total = match total {
        Some(t) => t,
        None => bail!("loss: the head has no tasks"),
    };
    Ok(DetectionLoss {
        total,
        tasks,
        depth: None,
        height: None,
    })
}
