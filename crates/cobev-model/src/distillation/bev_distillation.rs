//! BEV feature distillation (paper §III-D, Eqs. `loss_low`, `loss_high`, `loss_response`, and
//! Appendix B's total loss): a frozen LiDAR + camera teacher ([`crate::distillation::teacher`]) supervises the
//! camera-only student at three levels. Nothing here runs at inference: the adapter and the
//! teacher are training-only and never exported.
//!
//! Definitions (`docs/distillation.md` explains the choices):
//! * **Foreground mask M** `[B, 1, Y, X]` ([`foreground_mask`]), following MonoDistill: one
//!   Gaussian per ground-truth box on the BEV grid, max-combined over boxes of every class. The
//!   Gaussians are exactly the CenterPoint heatmap's (`crate::head::targets`: the box's centre cell,
//!   radius `max(min_radius, gaussian_radius(l, w, overlap))`, σ = (2r + 1)/6), drawn with the
//!   distillation's own `mask_overlap` / `mask_min_radius`; M is 1 at every box's centre cell.
//! * **Low level**: the BEV map entering the BEV encoder — the student's volume-reduced camera
//!   map, the teacher's fused camera + LiDAR map. `L_low = Σ M (F_T − A(F_S))² / (C · max(ΣM, 1))`
//!   with A the [`DistillAdapter`] (three 3×3 convs, ReLU between them).
//! * **High level**: the BEV encoder's output (trunk + SECONDFPN, the map the head reads), the
//!   same masked MSE without adapter.
//! * **Response** (following CMKD): at every positive location p of the detection targets (the
//!   centre cell of a ground-truth box, per head task), s_p = rotated BEV IoU between the
//!   teacher's box decoded at p and the ground-truth box of p (a constant: no gradient);
//!   `L_res = Σ_tasks Σ_p s_p (SmoothL1_β(b_t, b_s) · code_weights + Σ_classes QFL_β(σ(c_t), c_s))
//!   / max(#p, 1)`, b the regression maps at p (the target's code layout) and c the heatmap
//!   logits at p. The normaliser does not depend on s, so a poor teacher box (small s) weakens
//!   its own supervision instead of being renormalised away.
//! * **Total**: `L_det + w_low L_low + w_high L_high + w_res L_res`, unit weights by default.
//!
//! Teacher tensors are detached inside every loss, so gradients reach only the student and the
//! adapter whatever the caller passes.

use candle_core::{bail, DType, Device, Module, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::footprint::{bev_iou, Footprint};
use serde::{Deserialize, Serialize};

use crate::config::LossConfig;
use crate::head::centerpoint_head::HeadOutput;
use crate::head::losses::DetectionLoss;
use crate::head::targets::{box_from_code, build_targets, GtObject, TargetSpec, Targets};
use crate::nn::{Conv2d, Conv2dConfig, CountParams};
use crate::vocabulary::{in_range, in_range_f64, ConfigError};

/// The `distill` section of a student config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistillConfig {
    /// w_low (Appendix B: 1).
    pub low_weight: f64,
    /// w_high (1).
    pub high_weight: f64,
    /// w_res (1).
    pub response_weight: f64,
    /// Put the distill adapter on the low-level student map (the paper). `false`: plain masked
    /// MSE there too (ablation).
    pub adapter: bool,
    /// `min_overlap` of the mask's Gaussian radius.
    pub mask_overlap: f64,
    /// Smallest mask radius, in BEV cells.
    pub mask_min_radius: usize,
    /// β of the quality focal loss (|y − σ|^β).
    pub qfl_beta: f64,
    /// β of the smooth L1 loss (quadratic below β).
    pub smooth_l1_beta: f64,
}

impl Default for DistillConfig {
    fn default() -> Self {
        DistillConfig {
            low_weight: 1.0,
            high_weight: 1.0,
            response_weight: 1.0,
            adapter: true,
            mask_overlap: 0.1,
            mask_min_radius: 2,
            qfl_beta: 2.0,
            smooth_l1_beta: 1.0,
        }
    }
}

impl DistillConfig {
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        in_range_f64("low_weight", self.low_weight, 0.0, 1e4)?;
        in_range_f64("high_weight", self.high_weight, 0.0, 1e4)?;
        in_range_f64("response_weight", self.response_weight, 0.0, 1e4)?;
        if !(self.mask_overlap > 0.0 && self.mask_overlap < 1.0) {
            return Err(ConfigError::new(
                "mask_overlap",
                self.mask_overlap,
                "a value in (0, 1)",
            ));
        }
        in_range("mask_min_radius", self.mask_min_radius, 0, 64)?;
        in_range_f64("qfl_beta", self.qfl_beta, 0.0, 10.0)?;
        if !(self.smooth_l1_beta.is_finite() && self.smooth_l1_beta > 0.0) {
            return Err(ConfigError::new(
                "smooth_l1_beta",
                self.smooth_l1_beta,
                "a positive value",
            ));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Foreground mask
// ---------------------------------------------------------------------------------------------

/// The element-wise max over every task and class of the targets' heatmaps: `[B, Y, X]`.
pub fn mask_from_heatmaps(t: &Targets) -> Vec<f32> {
    let hw = t.map_h * t.map_w;
    let mut m = vec![0.0f32; t.batch * hw];
    for task in &t.tasks {
        for b in 0..t.batch {
            for c in 0..task.num_classes {
                let plane = &task.heatmap[(b * task.num_classes + c) * hw..][..hw];
                for (o, &v) in m[b * hw..(b + 1) * hw].iter_mut().zip(plane) {
                    *o = o.max(v);
                }
            }
        }
    }
    m
}

/// The Gaussian foreground mask of a batch, `[B, 1, Y, X]` on the BEV grid (see the module
/// docs). Boxes the heatmap targets skip (a label outside the head's tasks, a centre outside
/// the map, a non-positive size) are skipped here too.
pub fn foreground_mask(
    spec: &TargetSpec,
    gts: &[Vec<GtObject>],
    cfg: &DistillConfig,
    dtype: DType,
    dev: &Device,
) -> Result<Tensor> {
    let spec = TargetSpec {
        gaussian_overlap: cfg.mask_overlap as f32,
        min_radius: cfg.mask_min_radius,
        ..spec.clone()
    };
    let t = build_targets(&spec, gts);
    Tensor::from_vec(mask_from_heatmaps(&t), (t.batch, 1, t.map_h, t.map_w), dev)?.to_dtype(dtype)
}

// ---------------------------------------------------------------------------------------------
// Distill adapter
// ---------------------------------------------------------------------------------------------

/// The distill adapter G_adapt: Conv 3×3 → ReLU → Conv 3×3 → ReLU → Conv 3×3 (all C → C, with
/// bias), named like a torch `nn.Sequential` (`0`, `2`, `4`). Training only.
#[derive(Debug, Clone)]
pub struct DistillAdapter {
    pub convs: [Conv2d; 3],
}

/// Sequential indices of the adapter's convs.
pub const ADAPTER_CONV_INDICES: [usize; 3] = [0, 2, 4];

impl DistillAdapter {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let cfg = Conv2dConfig::default().padding(1);
        let conv = |i: usize| Conv2d::new(channels, channels, 3, cfg, vb.pp(i));
        Ok(DistillAdapter {
            convs: [
                conv(ADAPTER_CONV_INDICES[0])?,
                conv(ADAPTER_CONV_INDICES[1])?,
                conv(ADAPTER_CONV_INDICES[2])?,
            ],
        })
    }

    /// Sets the adapter's variables under `prefix` in `varmap` to the identity map (PyTorch's
    /// `nn.init.dirac_` on each weight, zero bias): on non-negative input — the low-level maps
    /// end in a ReLU — the adapter then starts as the identity, so L_low starts as the plain
    /// masked MSE and is zero when the two maps agree.
    pub fn init_identity(varmap: &VarMap, prefix: &str) -> Result<()> {
        let data = varmap.data().lock().expect("varmap poisoned");
        for i in ADAPTER_CONV_INDICES {
            let wname = format!("{prefix}.{i}.weight");
            let Some(w) = data.get(&wname) else {
                bail!("distill adapter: no variable {wname}");
            };
            let (o, c, kh, kw) = w.as_tensor().dims4()?;
            let mut v = vec![0.0f64; o * c * kh * kw];
            for k in 0..o.min(c) {
                v[((k * c + k) * kh + kh / 2) * kw + kw / 2] = 1.0;
            }
            let t = Tensor::from_vec(v, (o, c, kh, kw), w.as_tensor().device())?
                .to_dtype(w.as_tensor().dtype())?;
            w.set(&t)?;
            if let Some(b) = data.get(&format!("{prefix}.{i}.bias")) {
                b.set(&b.as_tensor().zeros_like()?)?;
            }
        }
        Ok(())
    }
}

impl Module for DistillAdapter {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.convs[0].forward(x)?.relu()?;
        let h = self.convs[1].forward(&h)?.relu()?;
        self.convs[2].forward(&h)
    }
}

impl CountParams for DistillAdapter {
    fn num_params(&self) -> usize {
        self.convs.iter().map(|c| c.num_params()).sum()
    }
}

// ---------------------------------------------------------------------------------------------
// Feature losses
// ---------------------------------------------------------------------------------------------

/// `Σ M (t − s)² / (C · max(ΣM, 1))` for `student`, `teacher` `[B, C, Y, X]` and `mask`
/// `[B, 1, Y, X]`; the teacher is detached.
pub fn masked_mse(student: &Tensor, teacher: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = student.dims4()?;
    if teacher.dims() != student.dims() {
        bail!(
            "masked MSE: student {:?} vs teacher {:?}",
            student.dims(),
            teacher.dims()
        );
    }
    if mask.dims() != [b, 1, h, w] {
        bail!(
            "masked MSE: mask {:?} for features {:?}",
            mask.dims(),
            student.dims()
        );
    }
    let mask = mask.detach().to_dtype(student.dtype())?;
    let norm = mask.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    let d = (teacher.detach() - student)?.sqr()?;
    d.broadcast_mul(&mask)?
        .sum_all()?
        .affine(1.0 / (c as f64 * norm.max(1.0)), 0.0)
}

// ---------------------------------------------------------------------------------------------
// Response loss
// ---------------------------------------------------------------------------------------------

/// Element-wise smooth L1: `0.5 d²/β` for |d| < β, `|d| − 0.5 β` otherwise.
pub fn smooth_l1(d: &Tensor, beta: f64) -> Result<Tensor> {
    let a = d.abs()?;
    let m = a.clamp(0.0, beta)?;
    // m = min(|d|, β): 0.5 m²/β + (|d| − m) is both branches at once.
    m.sqr()?.affine(0.5 / beta, 0.0)? + (a - m)?
}

/// Element-wise quality focal loss (GFL) of student logits `x` against soft targets `y` ∈ [0, 1]:
/// `|y − σ(x)|^β · BCE(σ(x), y)`, with the BCE computed from the logits
/// (`softplus(x) − y·x`, exact for any |x|). Zero where σ(x) = y.
pub fn quality_focal_loss(x: &Tensor, y: &Tensor, beta: f64) -> Result<Tensor> {
    let y = y.detach().to_dtype(x.dtype())?;
    // softplus(x) = max(x, 0) + ln(1 + e^{−|x|}).
    let softplus = (x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?;
    let bce = (softplus - (&y * x)?)?;
    let gap = (&y - candle_nn::ops::sigmoid(x)?)?;
    let modulator = if beta == 2.0 {
        gap.sqr()?
    } else {
        gap.abs()?.powf(beta)?
    };
    modulator * bce
}

/// The box `(x, y, z_centre, dx, dy, dz, yaw)` of a regression row in the targets' code layout
/// `(Δx, Δy, z, ln dx, ln dy, ln dz, sin, cos, …)` at map cell (col, row): mmdet3d's
/// `CenterPointBBoxCoder.decode` for one cell, in f32 (the same arithmetic as
/// `crate::head::decode::decode_task`; a test holds them together).
pub fn decode_row(row: &[f32], col: usize, line: usize, spec: &TargetSpec) -> [f32; 7] {
    let osf = spec.out_size_factor as f32;
    [
        (col as f32 + row[0]) * osf * spec.voxel[0] + spec.x0,
        (line as f32 + row[1]) * osf * spec.voxel[1] + spec.y0,
        row[2],
        row[3].exp(),
        row[4].exp(),
        row[5].exp(),
        row[6].atan2(row[7]),
    ]
}

/// The BEV footprint of a decoded box (physical, via the box convention).
fn footprint(code: &[f32; 7], spec: &TargetSpec) -> Footprint {
    let b = box_from_code(code, spec.convention);
    let c = b.corners();
    let mut corners = [[0.0; 2]; 4];
    for (k, p) in c[..4].iter().enumerate() {
        corners[k] = [p.x, p.y];
    }
    // The clipping wants counter-clockwise corners.
    let area2: f64 = (0..4)
        .map(|i| {
            let (a, q) = (corners[i], corners[(i + 1) % 4]);
            a[0] * q[1] - q[0] * a[1]
        })
        .sum();
    if area2 < 0.0 {
        corners.reverse();
    }
    let (l, w) = (b.l.abs(), b.w.abs());
    Footprint {
        center: [b.center.x, b.center.y],
        corners,
        area: l * w,
        radius: 0.5 * (l * l + w * w).sqrt(),
    }
}

/// Rotated BEV IoU of two decoded boxes.
pub fn decoded_bev_iou(a: &[f32; 7], b: &[f32; 7], spec: &TargetSpec) -> f64 {
    if a.iter().chain(b).any(|v| !v.is_finite()) {
        return 0.0;
    }
    bev_iou(&footprint(a, spec), &footprint(b, spec))
}

/// The positive locations of one task: flat rows `b·H·W + cell` into `[B·H·W, ·]` maps, their
/// (col, row) cells and their target regression rows.
struct Positives {
    rows: Vec<u32>,
    cells: Vec<(usize, usize)>,
    targets: Vec<Vec<f32>>,
}

fn positives(t: &crate::head::targets::TaskTargets, targets: &Targets) -> Positives {
    let (m, hw, w, code) = (
        targets.max_objs,
        targets.map_h * targets.map_w,
        targets.map_w,
        targets.code_size,
    );
    let mut p = Positives {
        rows: Vec::new(),
        cells: Vec::new(),
        targets: Vec::new(),
    };
    for (slot, &used) in t.mask.iter().enumerate() {
        if used == 0 {
            continue;
        }
        let cell = t.ind[slot] as usize;
        p.rows.push(((slot / m) * hw + cell) as u32);
        p.cells.push((cell % w, cell / w));
        p.targets
            .push(t.anno_box[slot * code..(slot + 1) * code].to_vec());
    }
    p
}

/// `[B, C, H, W]` → the rows `rows` of its `[B·H·W, C]` view.
fn gather_rows(maps: &Tensor, rows: &[u32]) -> Result<Tensor> {
    let (b, c, h, w) = maps.dims4()?;
    let flat = maps.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
    flat.index_select(&Tensor::new(rows, maps.device())?, 0)
}

/// The response loss and the IoU weights it used.
#[derive(Debug, Clone)]
pub struct ResponseLoss {
    /// Σ over tasks (a scalar).
    pub total: Tensor,
    /// s of every positive location, task by task (slot order).
    pub iou_weights: Vec<Vec<f64>>,
}

/// L_res of a batch (see the module docs). `student` and `teacher` are the two heads' outputs
/// (same tasks, same maps), `targets` the detection targets of the batch's ground truth.
pub fn response_loss(
    student: &HeadOutput,
    teacher: &HeadOutput,
    targets: &Targets,
    spec: &TargetSpec,
    loss_cfg: &LossConfig,
    cfg: &DistillConfig,
) -> Result<ResponseLoss> {
    if student.tasks.len() != teacher.tasks.len() || student.tasks.len() != targets.tasks.len() {
        bail!(
            "response loss: {} student tasks, {} teacher tasks, {} target tasks",
            student.tasks.len(),
            teacher.tasks.len(),
            targets.tasks.len()
        );
    }
    let mut total: Option<Tensor> = None;
    let mut iou_weights = Vec::with_capacity(student.tasks.len());
    for ((so, to), tt) in student.tasks.iter().zip(&teacher.tasks).zip(&targets.tasks) {
        let s_box = so.box_maps()?;
        let t_box = to.box_maps()?.detach();
        if s_box.dims() != t_box.dims() || so.heatmap.dims() != to.heatmap.dims() {
            bail!(
                "response loss: student maps {:?}/{:?} vs teacher {:?}/{:?}",
                s_box.dims(),
                so.heatmap.dims(),
                t_box.dims(),
                to.heatmap.dims()
            );
        }
        let code = s_box.dim(1)?;
        if code != targets.code_size || loss_cfg.code_weights.len() != code {
            bail!(
                "response loss: {code} regression channels, {} in the targets, {} code weights",
                targets.code_size,
                loss_cfg.code_weights.len()
            );
        }
        let pos = positives(tt, targets);
        let dev = s_box.device();
        let dtype = s_box.dtype();
        if pos.rows.is_empty() {
            iou_weights.push(Vec::new());
            continue;
        }
        let n = pos.rows.len();
        let tb = gather_rows(&t_box, &pos.rows)?;
        let tb_host: Vec<Vec<f32>> = tb.to_dtype(DType::F32)?.to_vec2()?;
        let s: Vec<f64> = tb_host
            .iter()
            .zip(&pos.cells)
            .zip(&pos.targets)
            .map(|((row, &(col, line)), gt)| {
                decoded_bev_iou(
                    &decode_row(row, col, line, spec),
                    &decode_row(gt, col, line, spec),
                    spec,
                )
            })
            .collect();
        let s_t = Tensor::from_vec(s.clone(), (n, 1), dev)?.to_dtype(dtype)?;
        let weights = Tensor::new(loss_cfg.code_weights.as_slice(), dev)?
            .to_dtype(dtype)?
            .reshape((1, code))?;
        let sb = gather_rows(&s_box, &pos.rows)?;
        let reg = smooth_l1(&(sb - tb)?, cfg.smooth_l1_beta)?
            .broadcast_mul(&weights)?
            .sum_keepdim(1)?;
        let sc = gather_rows(&so.heatmap, &pos.rows)?;
        let tc = candle_nn::ops::sigmoid(&gather_rows(&to.heatmap.detach(), &pos.rows)?)?;
        let cls = quality_focal_loss(&sc, &tc, cfg.qfl_beta)?.sum_keepdim(1)?;
        let l = (reg + cls)?
            .broadcast_mul(&s_t)?
            .sum_all()?
            .affine(1.0 / n as f64, 0.0)?;
        total = Some(match total {
            None => l,
            Some(acc) => (acc + l)?,
        });
        iou_weights.push(s);
    }
    let total = match total {
        Some(t) => t,
        None => {
            let dev = student
                .tasks
                .first()
                .map(|t| t.heatmap.device().clone())
                .unwrap_or(Device::Cpu);
            let dtype = student
                .tasks
                .first()
                .map(|t| t.heatmap.dtype())
                .unwrap_or(DType::F32);
            Tensor::zeros((), dtype, &dev)?
        }
    };
    Ok(ResponseLoss { total, iou_weights })
}

// ---------------------------------------------------------------------------------------------
// Total
// ---------------------------------------------------------------------------------------------

/// The two BEV levels and the head outputs of one model on one batch.
#[derive(Debug, Clone)]
pub struct BevLevels {
    /// The map entering the BEV encoder, `[B, C, Y, X]`.
    pub low: Tensor,
    /// The BEV encoder's output, `[B, C′, Y, X]`.
    pub high: Tensor,
    pub head: HeadOutput,
}

/// The distillation terms (unweighted) and the weighted total with the detection loss.
#[derive(Debug, Clone)]
pub struct DistillLoss {
    pub low: Tensor,
    pub high: Tensor,
    pub response: ResponseLoss,
    /// `L_det + w_low L_low + w_high L_high + w_res L_res`.
    pub total: Tensor,
}

/// Everything [`distillation_loss`] needs besides the two models' outputs.
pub struct DistillInputs<'a> {
    pub targets: &'a Targets,
    pub spec: &'a TargetSpec,
    pub gts: &'a [Vec<GtObject>],
    pub loss_cfg: &'a LossConfig,
    pub cfg: &'a DistillConfig,
}

/// Appendix B's total loss. `adapter` must be `Some` exactly when `cfg.adapter`.
pub fn distillation_loss(
    student: &BevLevels,
    teacher: &BevLevels,
    adapter: Option<&DistillAdapter>,
    det: &DetectionLoss,
    inp: &DistillInputs,
) -> Result<DistillLoss> {
    let cfg = inp.cfg;
    if cfg.adapter != adapter.is_some() {
        bail!(
            "distillation: the config {} an adapter but {} was given",
            if cfg.adapter { "asks for" } else { "has no" },
            if adapter.is_some() { "one" } else { "none" }
        );
    }
    let dtype = student.low.dtype();
    let mask = foreground_mask(inp.spec, inp.gts, cfg, dtype, student.low.device())?;
    let adapted = match adapter {
        Some(a) => a.forward(&student.low)?,
        None => student.low.clone(),
    };
    let low = masked_mse(&adapted, &teacher.low, &mask)?;
    let high = masked_mse(&student.high, &teacher.high, &mask)?;
    let response = response_loss(
        &student.head,
        &teacher.head,
        inp.targets,
        inp.spec,
        inp.loss_cfg,
        cfg,
    )?;
    let total = (det.total.clone()
        + low.affine(cfg.low_weight, 0.0)?
        + high.affine(cfg.high_weight, 0.0)?
        + response.total.affine(cfg.response_weight, 0.0)?)?;
    Ok(DistillLoss {
        low,
        high,
        response,
        total,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smooth_l1_branches() {
        let d = Tensor::new(&[-3.0f64, -0.5, 0.0, 0.25, 2.0], &Device::Cpu).unwrap();
        let v: Vec<f64> = smooth_l1(&d, 1.0).unwrap().to_vec1().unwrap();
        let want = [2.5, 0.125, 0.0, 0.03125, 1.5];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-15, "{v:?}");
        }
    }

    #[test]
    fn qfl_matches_its_formula_and_vanishes_at_the_target() {
        let xs = [-2.0f64, 0.3, 1.7, 12.0, 40.0];
        let ys = [0.2f64, 0.9, 0.0, 0.7, 1.0];
        let x = Tensor::new(&xs, &Device::Cpu).unwrap();
        let y = Tensor::new(&ys, &Device::Cpu).unwrap();
        let v: Vec<f64> = quality_focal_loss(&x, &y, 2.0).unwrap().to_vec1().unwrap();
        // σ(40) rounds to 1 in f64, where the textbook formula gives 0·ln 0 = NaN; the logit
        // form stays exact (the loss is ~e^−80 there).
        assert!(v[4].is_finite() && v[4] < 1e-30, "{v:?}");
        for (i, (&xi, &yi)) in xs.iter().zip(&ys).take(4).enumerate() {
            let s = 1.0 / (1.0 + (-xi).exp());
            let want = (yi - s).powi(2) * -(yi * s.ln() + (1.0 - yi) * (1.0 - s).ln());
            assert!(
                (v[i] - want).abs() < 1e-12 * want.abs().max(1.0),
                "{i}: {v:?}"
            );
        }
        let y: Tensor = candle_nn::ops::sigmoid(&x).unwrap();
        let z: Vec<f64> = quality_focal_loss(&x, &y, 2.0).unwrap().to_vec1().unwrap();
        assert!(z.iter().all(|v| v.abs() < 1e-30), "{z:?}");
    }

    #[test]
    fn config_errors_name_the_field() {
        DistillConfig::default().validate().unwrap();
        let c = DistillConfig {
            mask_overlap: 1.0,
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "mask_overlap");
        let c = DistillConfig {
            low_weight: -1.0,
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "low_weight");
    }
}
