//! CenterPoint training targets: Gaussian heatmaps and per-object regression targets
//! (mmdet3d `CenterHead.get_targets_single` as BEVHeight/CoBEV's head overrides it).
//!
//! Per task and sample:
//! * `heatmap` [n_cls, H, W]: for every box, a Gaussian of radius
//!   `max(min_radius, int(gaussian_radius((dy_c, dx_c), overlap)))` is drawn around the box's
//!   centre cell into its class channel by element-wise max, clipped at the map border;
//! * `anno_box` [max_objs, code]: (sub-cell offset x, y, z_centre, log dx, log dy, log dz,
//!   sin yaw, cos yaw[, vx, vy]) of box k in slot k;
//! * `ind` [max_objs]: the flat cell index y·W + x of slot k; `mask`: 1 where slot k is used.
//!
//! Arithmetic is f32 in the reference's order of operations, so cell assignments and radii
//! agree with the reference at the boundaries too; the Gaussian kernel is f64 cast to f32 like
//! its numpy original.

use cobev_data::frames::EgoBox;
use serde::{Deserialize, Serialize};

use crate::vocabulary::{in_range, BoxConvention, ConfigError};

// ---------------------------------------------------------------------------------------------
// Config section (re-exported by `crate::config`)
// ---------------------------------------------------------------------------------------------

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
    pub(crate) fn validate(&self) -> std::result::Result<(), ConfigError> {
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

/// One ground-truth object of a sample, in the (bda-augmented) ego frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GtObject {
    /// The physical box (l along the heading).
    pub ego_box: EgoBox,
    /// Index into the head's class list (the concatenation of its tasks' classes).
    pub label: usize,
    /// Ego-frame velocity (vx, vy); 0 for single frames, as the reference's targets.
    pub velocity: [f64; 2],
}

/// The reference's 9-value box `(x, y, z_centre, dx, dy, dz, yaw, vx, vy)` under a
/// [`BoxConvention`], in f32 as the reference's `gt_boxes` tensors.
pub fn box_code(b: &EgoBox, velocity: [f64; 2], conv: BoxConvention) -> [f32; 9] {
    let (dx, dy) = match conv {
        BoxConvention::Physical => (b.l, b.w),
        BoxConvention::ReferenceDxW => (b.w, b.l),
    };
    [
        b.center.x as f32,
        b.center.y as f32,
        b.center.z as f32,
        dx as f32,
        dy as f32,
        b.h as f32,
        b.yaw as f32,
        velocity[0] as f32,
        velocity[1] as f32,
    ]
}

/// The physical box of a decoded `(x, y, z_centre, dx, dy, dz, yaw)`: the inverse of
/// [`box_code`].
pub fn box_from_code(c: &[f32; 7], conv: BoxConvention) -> EgoBox {
    let (l, w) = match conv {
        BoxConvention::Physical => (c[3], c[4]),
        BoxConvention::ReferenceDxW => (c[4], c[3]),
    };
    EgoBox {
        center: cobev_data::frames::Vec3::new(c[0] as f64, c[1] as f64, c[2] as f64),
        l: l as f64,
        w: w as f64,
        h: c[5] as f64,
        yaw: c[6] as f64,
    }
}

/// Everything the target builder needs (derived from a [`DetectorConfig`]).
#[derive(Debug, Clone, PartialEq)]
pub struct TargetSpec {
    /// Lower x and y of the BEV grid (`point_cloud_range[0..2]`).
    pub x0: f32,
    pub y0: f32,
    /// The head's voxel size (BEV cell / `out_size_factor`), x and y.
    pub voxel: [f32; 2],
    pub out_size_factor: usize,
    /// Target map width (nx) and height (ny).
    pub map_w: usize,
    pub map_h: usize,
    /// Number of classes of each task.
    pub task_sizes: Vec<usize>,
    pub max_objs: usize,
    pub gaussian_overlap: f32,
    pub min_radius: usize,
    pub velocity: bool,
    pub convention: BoxConvention,
}

impl TargetSpec {
    pub fn code_size(&self) -> usize {
        if self.velocity {
            10
        } else {
            8
        }
    }

    /// Continuous target-map coordinates of an ego point: `(x − x0)/voxel/osf`, f32.
    pub fn map_coords(&self, x: f32, y: f32) -> (f32, f32) {
        let osf = self.out_size_factor as f32;
        (
            (x - self.x0) / self.voxel[0] / osf,
            (y - self.y0) / self.voxel[1] / osf,
        )
    }
}

/// Targets of one task for a whole batch (row-major flat buffers).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskTargets {
    pub num_classes: usize,
    /// [B, n_cls, H, W].
    pub heatmap: Vec<f32>,
    /// [B, max_objs, code_size].
    pub anno_box: Vec<f32>,
    /// [B, max_objs]: flat cell index y·W + x.
    pub ind: Vec<u32>,
    /// [B, max_objs]: 1 for a used slot.
    pub mask: Vec<u8>,
}

impl TaskTargets {
    /// Number of heatmap cells that are exactly 1 (the focal loss's positives).
    pub fn num_peaks(&self) -> usize {
        self.heatmap.iter().filter(|&&v| v == 1.0).count()
    }

    /// Number of used object slots (the L1 loss's normaliser).
    pub fn num_objects(&self) -> usize {
        self.mask.iter().filter(|&&m| m != 0).count()
    }
}

/// Targets of every task for a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct Targets {
    pub batch: usize,
    pub map_h: usize,
    pub map_w: usize,
    pub max_objs: usize,
    pub code_size: usize,
    pub tasks: Vec<TaskTargets>,
}

/// mmdet3d's `gaussian_radius` (the CenterNet variant whose three roots are all
/// `(b + √(b² − 4ac))/2`), in f32 with the reference's order of operations.
pub fn gaussian_radius(height: f32, width: f32, min_overlap: f32) -> f32 {
    let o = min_overlap;
    let b1 = height + width;
    let c1 = width * height * (1.0 - o) / (1.0 + o);
    let r1 = (b1 + (b1 * b1 - 4.0 * c1).sqrt()) / 2.0;
    let b2 = 2.0 * (height + width);
    let c2 = (1.0 - o) * width * height;
    let r2 = (b2 + (b2 * b2 - 16.0 * c2).sqrt()) / 2.0;
    let a3 = 4.0 * o;
    let b3 = -2.0 * o * (height + width);
    let c3 = (o - 1.0) * width * height;
    let r3 = (b3 + (b3 * b3 - 4.0 * a3 * c3).sqrt()) / 2.0;
    r1.min(r2).min(r3)
}

/// The (2r+1)² Gaussian kernel with σ = (2r+1)/6, values below `f64::EPSILON · max` zeroed
/// (mmdet3d `gaussian_2d`), row-major.
pub fn gaussian_kernel(radius: usize) -> Vec<f32> {
    let d = 2 * radius + 1;
    let sigma = d as f64 / 6.0;
    let mut k = Vec::with_capacity(d * d);
    for y in 0..d {
        for x in 0..d {
            let (dy, dx) = (y as f64 - radius as f64, x as f64 - radius as f64);
            k.push((-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp());
        }
    }
    let max = k.iter().cloned().fold(0.0, f64::max);
    k.into_iter()
        .map(|v| {
            if v < f64::EPSILON * max {
                0.0
            } else {
                v as f32
            }
        })
        .collect()
}

/// Draws a Gaussian of `radius` centred on cell (cx, cy) into a `h × w` map by element-wise
/// max, clipped at the border (mmdet3d `draw_heatmap_gaussian`). The centre must be inside.
pub fn draw_heatmap_gaussian(
    map: &mut [f32],
    h: usize,
    w: usize,
    cx: usize,
    cy: usize,
    radius: usize,
) {
    debug_assert!(cx < w && cy < h && map.len() == h * w);
    let kernel = gaussian_kernel(radius);
    let d = 2 * radius + 1;
    let (left, right) = (cx.min(radius), (w - cx).min(radius + 1));
    let (top, bottom) = (cy.min(radius), (h - cy).min(radius + 1));
    for y in (cy - top)..(cy + bottom) {
        let ky = y + radius - cy;
        for x in (cx - left)..(cx + right) {
            let kx = x + radius - cx;
            let cell = &mut map[y * w + x];
            *cell = cell.max(kernel[ky * d + kx]);
        }
    }
}

/// Builds the targets of a batch; `gts[b]` are the objects of sample b.
///
/// Follows the reference step by step: objects are grouped by task (within a task by class,
/// then in input order) and put in slot k of that task; objects with a label outside every task,
/// non-positive or non-finite size, or a centre cell `trunc(coords)` outside the map keep their
/// slot empty; at most `max_objs` objects per task and sample are considered.
pub fn build_targets(spec: &TargetSpec, gts: &[Vec<GtObject>]) -> Targets {
    let (h, w, m, code) = (spec.map_h, spec.map_w, spec.max_objs, spec.code_size());
    let batch = gts.len();
    let mut tasks: Vec<TaskTargets> = spec
        .task_sizes
        .iter()
        .map(|&n| TaskTargets {
            num_classes: n,
            heatmap: vec![0.0; batch * n * h * w],
            anno_box: vec![0.0; batch * m * code],
            ind: vec![0; batch * m],
            mask: vec![0; batch * m],
        })
        .collect();
    let osf = spec.out_size_factor as f32;
    for (b, objs) in gts.iter().enumerate() {
        let mut offset = 0;
        for (t, task) in tasks.iter_mut().enumerate() {
            let n_cls = spec.task_sizes[t];
            // task_boxes: class by class, each in input order.
            let members: Vec<(usize, &GtObject)> = (0..n_cls)
                .flat_map(|c| {
                    objs.iter()
                        .filter(move |o| o.label == offset + c)
                        .map(move |o| (c, o))
                })
                .collect();
            offset += n_cls;
            for (k, (cls, obj)) in members.into_iter().take(m).enumerate() {
                let g = box_code(&obj.ego_box, obj.velocity, spec.convention);
                if g.iter().any(|v| !v.is_finite()) {
                    continue;
                }
                let width = g[3] / spec.voxel[0] / osf;
                let length = g[4] / spec.voxel[1] / osf;
                if !(width > 0.0 && length > 0.0) {
                    continue;
                }
                let radius = gaussian_radius(length, width, spec.gaussian_overlap);
                let radius = spec.min_radius.max(radius as usize);
                let (cx, cy) = spec.map_coords(g[0], g[1]);
                // `.to(torch.int32)` truncates toward zero: centres up to one cell below the
                // lower bound still land in cell 0.
                let (ix, iy) = (cx as i32, cy as i32);
                if !(0 <= ix && (ix as usize) < w && 0 <= iy && (iy as usize) < h) {
                    continue;
                }
                let (ix, iy) = (ix as usize, iy as usize);
                let plane = ((b * n_cls + cls) * h) * w;
                draw_heatmap_gaussian(
                    &mut task.heatmap[plane..plane + h * w],
                    h,
                    w,
                    ix,
                    iy,
                    radius,
                );
                let slot = b * m + k;
                task.ind[slot] = (iy * w + ix) as u32;
                task.mask[slot] = 1;
                let row = &mut task.anno_box[slot * code..(slot + 1) * code];
                row[0] = cx - ix as f32;
                row[1] = cy - iy as f32;
                row[2] = g[2];
                row[3] = g[3].ln();
                row[4] = g[4].ln();
                row[5] = g[5].ln();
                row[6] = g[6].sin();
                row[7] = g[6].cos();
                if spec.velocity {
                    row[8] = g[7];
                    row[9] = g[8];
                }
            }
        }
    }
    Targets {
        batch,
        map_h: h,
        map_w: w,
        max_objs: m,
        code_size: code,
        tasks,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radius_matches_hand_computation() {
        // A 4.5 × 1.9 m car on 0.8 m cells: 5.625 × 2.375 cells.
        let r = gaussian_radius(5.625, 2.375, 0.1);
        // r3 is the smallest root here: (b3 + √(b3² − 4 a3 c3))/2 with a3 = 0.4,
        // b3 = −0.2·8, c3 = −0.9·13.359375.
        let (b3, c3) = (-0.2f64 * 8.0, -0.9f64 * 5.625 * 2.375);
        let r3 = (b3 + (b3 * b3 - 4.0 * 0.4 * c3).sqrt()) / 2.0;
        assert!((r as f64 - r3).abs() < 1e-5, "{r} vs {r3}");
        assert!(r < 2.0); // so min_radius 2 applies
    }

    #[test]
    fn kernel_peak_and_symmetry() {
        let k = gaussian_kernel(2);
        assert_eq!(k.len(), 25);
        assert_eq!(k[12], 1.0);
        assert_eq!(k[0], k[24]);
        assert_eq!(k[1], k[5]);
        // σ = 5/6: one cell away exp(−1/(2σ²)).
        let s = 5.0f64 / 6.0;
        assert!((k[13] as f64 - (-1.0 / (2.0 * s * s)).exp()).abs() < 1e-7);
    }

    #[test]
    fn drawing_is_clipped_and_maxed() {
        let (h, w) = (6, 7);
        let mut map = vec![0.0f32; h * w];
        draw_heatmap_gaussian(&mut map, h, w, 0, 0, 2);
        assert_eq!(map[0], 1.0);
        assert_eq!(map[3 * w], 0.0); // outside the radius
        let before = map[w + 1];
        draw_heatmap_gaussian(&mut map, h, w, 6, 5, 2);
        assert_eq!(map[5 * w + 6], 1.0);
        assert_eq!(map[w + 1], before); // max, not sum
    }
}
