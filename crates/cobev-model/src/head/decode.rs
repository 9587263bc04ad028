//! From head outputs to boxes: mmdet3d's `CenterPointBBoxCoder.decode` and
//! `CenterHead.get_bboxes` with circle NMS (architecture.md §5, geometry.md §9), and the
//! reference's `result2kitti` conversion to KITTI label rows (protocol.md §1).
//!
//! Per task and sample:
//! 1. heatmap sigmoid, then the top `max_num` scores over (class, y, x);
//! 2. x = (col + reg_x)·osf·voxel_x + x0 (likewise y), z = the `height` output (box centre),
//!    dims = exp(`dim`), yaw = atan2(sin, cos);
//! 3. keep scores > `score_threshold` whose centre (x, y, z) lies in `post_center_range`;
//! 4. circle NMS: in score order, drop every box whose squared centre distance to a kept box is
//!    ≤ `nms_min_radius[task]` (m²); keep at most `post_max_size`.
//!
//! Tasks are concatenated in order, labels offset by the classes of earlier tasks. The boxes
//! come out as physical [`EgoBox`]es (geometric centre; the reference's final `z − h/2` is the
//! bottom face, [`EgoBox::bottom_center`]) under the configured [`BoxConvention`]. Numbers are
//! computed in f32 as the reference does.

use candle_core::{bail, DType, Result, Tensor};
use cobev_data::classes::ClassMap;
use cobev_data::formats::dair::{alpha_bevheight, RyConvention};
use cobev_data::formats::kitti::KittiObject;
use cobev_data::frames::{image_extent, transform_point, CameraCalib, EgoBox, Vec3};
use cobev_data::policy::PRED_DIM_RANGE_M;
use serde::{Deserialize, Serialize};

use crate::head::centerpoint_head::{HeadOutput, TaskOutput};
use crate::head::targets::box_from_code;
use crate::vocabulary::{in_range, in_range_f64, BoxConvention, ConfigError};

// ---------------------------------------------------------------------------------------------
// Config section (re-exported by `crate::config`)
// ---------------------------------------------------------------------------------------------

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
    pub(crate) fn validate(&self, num_tasks: usize) -> std::result::Result<(), ConfigError> {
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

/// Decoding settings (from [`DetectorConfig`]).
#[derive(Debug, Clone, PartialEq)]
pub struct DecodeSpec {
    pub x0: f32,
    pub y0: f32,
    pub voxel: [f32; 2],
    pub out_size_factor: usize,
    pub max_num: usize,
    pub score_threshold: f32,
    pub post_center_range: [f32; 6],
    pub nms_min_radius: Vec<f64>,
    pub post_max_size: usize,
    pub convention: BoxConvention,
    /// Label of each task's first class.
    pub task_offsets: Vec<usize>,
}

/// One detected box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// The physical box in the ego frame (geometric centre).
    pub ego_box: EgoBox,
    pub score: f32,
    /// Index into the head's class list.
    pub label: usize,
    /// The head task that produced it.
    pub task: usize,
    /// (vx, vy) when the head predicts velocities.
    pub velocity: Option<[f32; 2]>,
}

fn sigmoid_f32(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Indices of the `k` largest values, largest first (ties: lower index first).
fn top_k(v: &[f32], k: usize) -> Vec<usize> {
    let k = k.min(v.len());
    let mut idx: Vec<usize> = (0..v.len()).collect();
    let cmp = |a: &usize, b: &usize| v[*b].total_cmp(&v[*a]).then(a.cmp(b));
    if k < idx.len() && k > 0 {
        idx.select_nth_unstable_by(k - 1, cmp);
        idx.truncate(k);
    }
    idx.sort_unstable_by(cmp);
    idx.truncate(k);
    idx
}

fn to_f32_vec(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()
}

/// Decodes one task for the whole batch, before NMS (steps 1–3).
pub fn decode_task(
    out: &TaskOutput,
    task: usize,
    spec: &DecodeSpec,
) -> Result<Vec<Vec<Detection>>> {
    let (b, n_cls, h, w) = out.heatmap.dims4()?;
    for (name, t, c) in [
        ("reg", &out.reg, 2),
        ("height", &out.height, 1),
        ("dim", &out.dim, 3),
        ("rot", &out.rot, 2),
    ] {
        if t.dims() != [b, c, h, w] {
            bail!(
                "decode: `{name}` is {:?}, expected {:?}",
                t.dims(),
                [b, c, h, w]
            );
        }
    }
    let Some(&offset) = spec.task_offsets.get(task) else {
        bail!("decode: task {task} has no label offset");
    };
    let heat = to_f32_vec(&out.heatmap)?;
    let reg = to_f32_vec(&out.reg)?;
    let hei = to_f32_vec(&out.height)?;
    let dim = to_f32_vec(&out.dim)?;
    let rot = to_f32_vec(&out.rot)?;
    let vel = match &out.vel {
        Some(v) => Some(to_f32_vec(v)?),
        None => None,
    };
    let hw = h * w;
    let osf = spec.out_size_factor as f32;
    let r = spec.post_center_range;
    let mut per_sample = Vec::with_capacity(b);
    let mut unphysical = 0usize;
    for bi in 0..b {
        let scores: Vec<f32> = heat[bi * n_cls * hw..(bi + 1) * n_cls * hw]
            .iter()
            .map(|&x| sigmoid_f32(x))
            .collect();
        let at = |buf: &[f32], c: usize, ch: usize, cell: usize| buf[(bi * c + ch) * hw + cell];
        let mut dets = Vec::new();
        for i in top_k(&scores, spec.max_num) {
            let score = scores[i];
            let (cls, cell) = (i / hw, i % hw);
            let (ys, xs) = ((cell / w) as f32, (cell % w) as f32);
            let x = (xs + at(&reg, 2, 0, cell)) * osf * spec.voxel[0] + spec.x0;
            let y = (ys + at(&reg, 2, 1, cell)) * osf * spec.voxel[1] + spec.y0;
            let z = at(&hei, 1, 0, cell);
            let code = [
                x,
                y,
                z,
                at(&dim, 3, 0, cell).exp(),
                at(&dim, 3, 1, cell).exp(),
                at(&dim, 3, 2, cell).exp(),
                at(&rot, 2, 0, cell).atan2(at(&rot, 2, 1, cell)),
            ];
            let inside = x >= r[0] && y >= r[1] && z >= r[2] && x <= r[3] && y <= r[4] && z <= r[5];
            if !(score > spec.score_threshold && inside) {
                continue;
            }
            if !is_physical(&code) {
                unphysical += 1;
                continue;
            }
            dets.push(Detection {
                ego_box: box_from_code(&code, spec.convention),
                score,
                label: offset + cls,
                task,
                velocity: vel.as_ref().map(|v| [at(v, 2, 0, cell), at(v, 2, 1, cell)]),
            });
        }
        per_sample.push(dets);
    }
    if unphysical > 0 {
        tracing::warn!(
            "dropped {unphysical} detection(s) whose box is not finite or larger than {} m: \
             the model's size or heading output has diverged",
            PRED_DIM_RANGE_M.1
        );
    }
    Ok(per_sample)
}

/// Whether a decoded box `[x, y, z, l, w, h, yaw]` is one the prediction files can hold: finite,
/// with sizes within [`PRED_DIM_RANGE_M`] (what the label reader accepts in a scored row). A
/// diverged model (e.g. BatchNorm statistics recalibrated on one frame) emits exp(11) = 60 km
/// sizes or NaN; such a box would be written and then refused by the evaluation that reads it.
fn is_physical(code: &[f32; 7]) -> bool {
    code.iter().all(|v| v.is_finite())
        && code[3..6]
            .iter()
            .all(|&d| (PRED_DIM_RANGE_M.0..=PRED_DIM_RANGE_M.1).contains(&(d as f64)))
}

/// mmdet3d `circle_nms`: `centres[i] = (x, y, score)`; returns the kept indices in score order.
/// A box is suppressed when its squared centre distance to a kept box is ≤ `thresh` (m²).
pub fn circle_nms(centres: &[(f32, f32, f32)], thresh: f64, post_max_size: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..centres.len()).collect();
    order.sort_by(|&a, &b| centres[b].2.total_cmp(&centres[a].2).then(a.cmp(&b)));
    let mut suppressed = vec![false; centres.len()];
    let mut keep = Vec::new();
    for (oi, &i) in order.iter().enumerate() {
        if suppressed[i] {
            continue;
        }
        keep.push(i);
        for &j in &order[oi + 1..] {
            if suppressed[j] {
                continue;
            }
            let (dx, dy) = (centres[i].0 - centres[j].0, centres[i].1 - centres[j].1);
            let dist = dx * dx + dy * dy;
            if dist as f64 <= thresh {
                suppressed[j] = true;
            }
        }
    }
    keep.truncate(post_max_size);
    keep
}

/// Decodes every task, applies circle NMS per task and concatenates the tasks: the detections
/// of each sample.
pub fn decode(out: &HeadOutput, spec: &DecodeSpec) -> Result<Vec<Vec<Detection>>> {
    if out.tasks.len() != spec.nms_min_radius.len() {
        bail!(
            "decode: {} tasks but {} NMS radii",
            out.tasks.len(),
            spec.nms_min_radius.len()
        );
    }
    let mut all: Vec<Vec<Detection>> = Vec::new();
    for (t, task_out) in out.tasks.iter().enumerate() {
        let per_sample = decode_task(task_out, t, spec)?;
        if all.is_empty() {
            all = vec![Vec::new(); per_sample.len()];
        }
        for (bi, dets) in per_sample.into_iter().enumerate() {
            let centres: Vec<(f32, f32, f32)> = dets
                .iter()
                .map(|d| {
                    (
                        d.ego_box.center.x as f32,
                        d.ego_box.center.y as f32,
                        d.score,
                    )
                })
                .collect();
            for k in circle_nms(&centres, spec.nms_min_radius[t], spec.post_max_size) {
                all[bi].push(dets[k]);
            }
        }
    }
    Ok(all)
}

// ---------------------------------------------------------------------------------------------
// KITTI rows (result2kitti)
// ---------------------------------------------------------------------------------------------

/// How the 2D box of a KITTI row is made from the 3D box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Box2d {
    /// `result2kitti`'s `bbbox2bbox`: project the 8 corners with K (no near-plane handling),
    /// take min/max, then x1, y1 ≥ 0, x2 ≤ W, y2 ≤ H (each side clipped on one end only).
    #[default]
    Reference,
    /// [`image_extent`]: corners behind the near plane clipped away first, and the box
    /// intersected with the image.
    Clipped,
}

/// Options of [`to_kitti`].
#[derive(Debug, Clone, PartialEq)]
pub struct KittiExport {
    /// Keep scores strictly above this (`result2kitti`: 0.45).
    pub score_threshold: f64,
    /// Training class names → evaluation classes (`dair-eval` or `rope3d-eval`); others dropped.
    pub class_map: ClassMap,
    /// `BevHeight`: the reference's ry = π/2 − yaw with its geometric alpha
    /// ([`alpha_bevheight`]), for the reference's box convention; `LabelConverter`: the DAIR
    /// label converter's ry = −π/2 − yaw with the same alpha, for physical headings;
    /// `Geometric`: [`EgoBox::to_cam`]'s ry and [`cobev_data::frames::CamBox::alpha`].
    pub ry: RyConvention,
    pub box2d: Box2d,
    /// Round every number to this many decimals (`result2kitti`: 4); `None` keeps full precision.
    pub decimals: Option<usize>,
}

impl KittiExport {
    /// The reference's DAIR-V2X-I export.
    pub fn dair() -> Self {
        KittiExport {
            score_threshold: 0.45,
            class_map: ClassMap::preset("dair-eval").expect("built-in preset"),
            ry: RyConvention::BevHeight,
            box2d: Box2d::Reference,
            decimals: Some(4),
        }
    }

    /// The reference's Rope3D export (truck and bus → Bus).
    pub fn rope3d() -> Self {
        KittiExport {
            class_map: ClassMap::preset("rope3d-eval").expect("built-in preset"),
            ..Self::dair()
        }
    }
}

fn round_to(v: f64, decimals: Option<usize>) -> f64 {
    match decimals {
        // Formatting rounds the exact binary value correctly, like Python's `round(v, n)`.
        Some(d) => format!("{v:.d$}").parse().unwrap_or(v),
        None => v,
    }
}

/// The reference's 2D box of a box (see [`Box2d::Reference`]).
fn reference_box2d(b: &EgoBox, calib: &CameraCalib) -> [f64; 4] {
    let ego2cam = calib.ego2cam();
    let mut bb = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for c in b.corners() {
        let q = calib.k * transform_point(&ego2cam, &c);
        let (u, v) = (q.x / q.z, q.y / q.z);
        bb = [bb[0].min(u), bb[1].min(v), bb[2].max(u), bb[3].max(v)];
    }
    let (w, h) = (calib.image_size.0 as f64, calib.image_size.1 as f64);
    [bb[0].max(0.0), bb[1].max(0.0), bb[2].min(w), bb[3].min(h)]
}

/// Converts detections to KITTI label rows in the camera frame as `result2kitti` does:
/// score filter, class map, h w l (physical), bottom centre in camera coordinates, ry and alpha
/// per [`KittiExport::ry`], the 2D box per [`KittiExport::box2d`], truncated = occluded = 0.
/// `class_names` are the head's classes (labels index them).
pub fn to_kitti(
    dets: &[Detection],
    class_names: &[String],
    calib: &CameraCalib,
    cfg: &KittiExport,
) -> Vec<KittiObject> {
    let ego2cam = calib.ego2cam();
    let r = |v: f64| round_to(v, cfg.decimals);
    let mut out = Vec::new();
    for d in dets {
        if d.score.is_nan() || (d.score as f64) <= cfg.score_threshold {
            continue;
        }
        let Some(name) = class_names.get(d.label) else {
            continue;
        };
        let Some(kind) = cfg.class_map.get(name) else {
            continue;
        };
        let b = &d.ego_box;
        let bottom: Vec3 = transform_point(&ego2cam, &b.bottom_center());
        let (alpha, ry) = match cfg.ry {
            RyConvention::BevHeight => (
                alpha_bevheight(b, &ego2cam),
                std::f64::consts::FRAC_PI_2 - b.yaw,
            ),
            RyConvention::LabelConverter => (
                alpha_bevheight(b, &ego2cam),
                cobev_data::frames::ry_bevheight_dair(b.yaw),
            ),
            RyConvention::Geometric => {
                let cb = b.to_cam(calib);
                (cb.alpha(), cb.ry)
            }
        };
        let bbox = match cfg.box2d {
            Box2d::Reference => reference_box2d(b, calib),
            Box2d::Clipped => {
                let corners = b.to_cam(calib).corners(&calib.ground_tilt());
                match image_extent(&calib.k, &corners, calib.image_size) {
                    Some(e) => e.clipped,
                    None => continue,
                }
            }
        };
        out.push(KittiObject {
            kind: kind.to_string(),
            truncated: 0.0,
            occluded: 0,
            alpha: r(alpha),
            bbox: bbox.map(r),
            h: r(b.h),
            w: r(b.w),
            l: r(b.l),
            location: [r(bottom.x), r(bottom.y), r(bottom.z)],
            rotation_y: r(ry),
            score: Some(r(d.score as f64)),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DetectorConfig;

    #[test]
    fn top_k_orders_and_breaks_ties_by_index() {
        let v = [0.1, 0.9, 0.5, 0.9, 0.3];
        assert_eq!(top_k(&v, 3), vec![1, 3, 2]);
        assert_eq!(top_k(&v, 10), vec![1, 3, 2, 4, 0]);
        assert!(top_k(&v, 0).is_empty());
    }

    /// A 1×2×2 map with two confident cells: one of 4.5 × 1.9 × 1.6 m, one whose log sizes
    /// have diverged to 11 (60 km). Only the first is a detection: the prediction reader would
    /// refuse the second (issue 24: `eval --recalibrate-bn 1` wrote l = 79 km, then failed
    /// reading its own pred/*.txt).
    #[test]
    fn diverged_sizes_are_no_detection() {
        use candle_core::Device;
        let dev = Device::Cpu;
        let cfg = DetectorConfig::default();
        let spec = DecodeSpec::from_config(&cfg);
        let map = |c: usize, v: &[f32]| Tensor::from_slice(v, (1, c, 2, 2), &dev).unwrap();
        let (l, w, h) = (4.5f32.ln(), 1.9f32.ln(), 1.6f32.ln());
        let out = TaskOutput {
            heatmap: map(1, &[5.0, 5.0, -9.0, -9.0]),
            reg: map(2, &[0.5; 8]),
            height: map(1, &[0.8; 4]),
            dim: map(
                3,
                &[l, 11.0, 0.0, 0.0, w, 11.0, 0.0, 0.0, h, 11.0, 0.0, 0.0],
            ),
            rot: map(2, &[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]),
            vel: None,
        };
        let dets = decode_task(&out, 0, &spec).unwrap();
        assert_eq!(dets[0].len(), 1);
        let b = &dets[0][0].ego_box;
        assert!((b.l * b.w * b.h - 4.5 * 1.9 * 1.6).abs() < 1e-3, "{b:?}");
        let mut code = [0.0f32, 0.0, 0.0, 4.5, 1.9, 1.6, 0.0];
        assert!(is_physical(&code));
        code[4] = PRED_DIM_RANGE_M.1 as f32 * 2.0;
        assert!(!is_physical(&code));
        code[4] = 1.9;
        code[6] = f32::NAN;
        assert!(!is_physical(&code));
    }

    #[test]
    fn rounding_matches_python() {
        assert_eq!(round_to(1.23456, Some(4)), 1.2346);
        assert_eq!(round_to(-0.00004, Some(4)), -0.0);
        assert_eq!(round_to(2.5, None), 2.5);
    }
}
