//! The geometric ceiling of a detector config (`cobev ceiling`): the AP a detector with perfect
//! depth and height *distributions* would reach, given only what the config can represent.
//!
//! [`GeometricOracle`] predicts every ground-truth box of the head's classes, moved to the
//! nearest place the lifting can put features:
//! 1. the box centre's pixel under the test-time ida, snapped to the nearest frustum ray
//!    (`Frustum::u`, `Frustum::v`: the stride-`downsample` feature grid); a centre outside the
//!    network's input is not predicted;
//! 2. along that ray, at the depth bin nearest the centre's camera depth (depth branch) or at
//!    the height bin nearest its height above the ground (height branch); a hybrid model may
//!    use either, so the one landing nearer the true centre is taken; a value beyond the bins'
//!    range is not representable;
//! 3. the landing point must lie inside the BEV grid (x/y bounds);
//! 4. with `snap_bev`, the centre is also moved to the middle of its heatmap cell (a BEV grid
//!    cell), as if the head could not regress the sub-cell offset.
//!
//! Size, yaw and the centre's z stay exact (the head regresses them). The predictions go
//! through the detector's own KITTI export (`to_kitti`) and the benchmark's evaluator, so the
//! number is directly comparable with a trained model's.

use cobev_data::augmentation::augment::BdaParams;
use cobev_data::formats::kitti::KittiObject;
use cobev_data::frames::{transform_point, EgoBox, Vec3};
use cobev_data::sample::ClassList;
use cobev_eval::Protocol;
use cobev_model::batch::SampleAugmentation;
use cobev_model::config::DetectorConfig;
use cobev_model::head::decode::{to_kitti, Detection, KittiExport};
use cobev_model::lifting::depth_height_supervision::{frustum_cell, nearest_bin};
use cobev_model::lifting::frustum::Frustum;
use cobev_model::lifting::lifting_geometry::{LiftingCamera, LiftingTransform};

use crate::error::{PipelineError, Result};
use crate::evaluation::inference::{InferFrame, Predictor};
use crate::model::kitti_export;

/// Why a ground-truth box could not be represented (counted over a run).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CeilingCounts {
    /// Boxes of the head's classes seen.
    pub boxes: usize,
    /// Predicted (representable).
    pub kept: usize,
    /// Centre behind the camera or outside the network input.
    pub outside_image: usize,
    /// Camera depth / height outside every usable bin range.
    pub outside_bins: usize,
    /// Lifted centre outside the BEV grid.
    pub outside_grid: usize,
}

/// Ground truth snapped to what a detector config can represent (see the module docs).
pub struct GeometricOracle {
    cfg: DetectorConfig,
    frustum: Frustum,
    classes: ClassList,
    export: KittiExport,
    snap_bev: bool,
    counts: std::sync::Mutex<CeilingCounts>,
}

impl GeometricOracle {
    /// `classes`: the class list the frames' objects index (the dataset's).
    pub fn new(
        cfg: &DetectorConfig,
        classes: ClassList,
        protocol: Protocol,
        snap_bev: bool,
    ) -> Result<Self> {
        let frustum = Frustum::new(&cfg.frustum, cfg.convention)
            .map_err(|e| PipelineError::invalid(format!("detector config: {e}")))?;
        let mut export = kitti_export(protocol, cfg);
        // The oracle's scores are all above any threshold; keep every box.
        export.score_threshold = 0.0;
        Ok(GeometricOracle {
            cfg: cfg.clone(),
            frustum,
            classes,
            export,
            snap_bev,
            counts: Default::default(),
        })
    }

    /// What happened to the boxes so far.
    pub fn counts(&self) -> CeilingCounts {
        *self.counts.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The representable version of one box, or the reason it has none.
    fn snap(&self, b: &EgoBox, cam: &LiftingCamera, tf: &LiftingTransform) -> Snap {
        let pc = transform_point(&cam.calib.ego2cam(), &b.center);
        let Some((row, col)) = frustum_cell(&pc, cam, &self.frustum, self.cfg.frustum.final_dim)
        else {
            return Snap::OutsideImage;
        };
        let (uk, vm) = (self.frustum.u[col], self.frustum.v[row]);
        let mode = self.cfg.lifting.mode;
        let (d, hb) = (&self.cfg.frustum.depth, &self.cfg.frustum.height);
        let mut cands = Vec::new();
        if mode.has_depth() {
            if let Some(i) = nearest_bin(&self.frustum.depth, pc.z, (d.min, d.max)) {
                cands.push(tf.depth_point(uk, vm, self.frustum.depth[i]));
            }
        }
        if mode.has_height() {
            let hgt = cam.calib.ground().signed_distance(&pc);
            if let Some(j) = nearest_bin(&self.frustum.height, hgt, (hb.min, hb.max)) {
                let p = tf.height_point(uk, vm, self.frustum.height[j]);
                if p.iter().all(|x| x.is_finite()) {
                    cands.push(p);
                }
            }
        }
        let Some(p) = cands
            .into_iter()
            .min_by(|a, c| (a - b.center).norm().total_cmp(&(c - b.center).norm()))
        else {
            return Snap::OutsideBins;
        };
        let g = &self.cfg.grid;
        let inside = |x: f64, [lo, hi, _]: [f64; 3]| x >= lo && x < hi;
        if !(inside(p.x, g.x_bound) && inside(p.y, g.y_bound)) {
            return Snap::OutsideGrid;
        }
        let (mut x, mut y) = (p.x, p.y);
        if self.snap_bev {
            // The heatmap has the BEV grid's cells (voxel · out_size_factor = grid step).
            let cell = |x: f64, [lo, _, step]: [f64; 3]| {
                lo + ((x - lo) / step).floor() * step + step / 2.0
            };
            x = cell(x, g.x_bound);
            y = cell(y, g.y_bound);
        }
        Snap::Kept(EgoBox {
            center: Vec3::new(x, y, b.center.z),
            ..*b
        })
    }
}

enum Snap {
    Kept(EgoBox),
    OutsideImage,
    OutsideBins,
    OutsideGrid,
}

impl Predictor for GeometricOracle {
    fn batch_size(&self) -> usize {
        8
    }

    fn predict(&self, frames: &[InferFrame]) -> Result<Vec<Vec<KittiObject>>> {
        let head = self.cfg.head.class_names();
        let mut local = CeilingCounts::default();
        let mut out = Vec::with_capacity(frames.len());
        for f in frames {
            let s = &f.sample;
            let aug = SampleAugmentation::test_time(s.image.dimensions(), &self.cfg);
            let cam = LiftingCamera::new(
                s.calib.clone(),
                aug.ida.matrix(),
                BdaParams::IDENTITY.matrix(),
            )
            .map_err(|e| PipelineError::invalid(format!("frame {}: {e}", s.id)))?;
            let tf = LiftingTransform::new(&cam, self.cfg.convention);
            let mut dets = Vec::new();
            for o in &s.objects {
                let (Some(b), Some(id)) = (o.ego_box, o.class_id) else {
                    continue;
                };
                let Some(label) = self
                    .classes
                    .name(id)
                    .and_then(|n| head.iter().position(|c| c == n))
                else {
                    continue;
                };
                local.boxes += 1;
                match self.snap(&b, &cam, &tf) {
                    Snap::Kept(ego_box) => {
                        local.kept += 1;
                        // Distinct scores: with ties the KITTI curve has a single threshold.
                        let score = 0.99 - 1e-7 * (f.index * 1000 + dets.len()) as f64;
                        dets.push(Detection {
                            ego_box,
                            score: score.max(0.01) as f32,
                            label,
                            task: 0,
                            velocity: None,
                        });
                    }
                    Snap::OutsideImage => local.outside_image += 1,
                    Snap::OutsideBins => local.outside_bins += 1,
                    Snap::OutsideGrid => local.outside_grid += 1,
                }
            }
            out.push(to_kitti(&dets, &head, &f.original_calib, &self.export));
        }
        let mut c = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        c.boxes += local.boxes;
        c.kept += local.kept;
        c.outside_image += local.outside_image;
        c.outside_bins += local.outside_bins;
        c.outside_grid += local.outside_grid;
        Ok(out)
    }
}
