//! Test fixtures: a small DAIR-V2X-I dataset written with `cobev_data`'s writers (one roadside
//! camera, a few cars per frame on the ground), and oracle predictors that turn the ground
//! truth into predictions.

use std::path::Path;
use std::sync::Arc;

use cobev_data::dataset::{Dataset, DatasetFormat, DatasetSpec};
use cobev_data::formats::dair::{
    write_data_info, write_splits, DairFrameFiles, DairObject, Splits,
};
use cobev_data::formats::image_io::write_rgb;
use cobev_data::formats::kitti::KittiObject;
use cobev_data::frames::{bbox_of, clip_bbox, CameraCalib, EgoBox, Vec3};
use image::{Rgb, RgbImage};
use nalgebra::Matrix3;

use crate::error::Result;
use crate::evaluation::inference::{ground_truth, InferFrame, Predictor};

/// A camera 6 m above the ground, looking along ego +x, pitched 12° down; 640×360 px.
pub fn camera() -> CameraCalib {
    CameraCalib::roadside(
        Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 180.0, 0.0, 0.0, 1.0),
        (640, 360),
        Vec3::new(0.0, 0.0, 6.0),
        0.0,
        12f64.to_radians(),
        0.0,
    )
}

/// Writes `n` frames (ids 000000…) with a split file `split.json` (every other frame in val)
/// under `root`.
pub fn write_dair(root: &Path, n: usize) -> Result<()> {
    let calib = camera();
    let mut records = Vec::new();
    let mut train = Vec::new();
    let mut val = Vec::new();
    for f in 0..n {
        let id = format!("{f:06}");
        let mut objects = Vec::new();
        // Six cars 11–19 m away, at least 42 px tall: every one is valid at every KITTI
        // difficulty. (R40 needs ≥ 40 valid GT for a perfect detector to reach 100: the curve
        // has at most one point per GT.)
        for k in 0..6 {
            let x = 11.0 + 3.0 * (k / 2) as f64 + 0.5 * (f % 3) as f64;
            let y = if k % 2 == 0 { -3.5 } else { 3.5 } + 0.3 * (f % 2) as f64;
            let b = EgoBox {
                center: Vec3::new(x, y, 0.8),
                l: 4.2,
                w: 1.8,
                h: 1.6,
                yaw: 0.3 * k as f64 - 0.7,
            };
            let pts: Vec<_> = b
                .corners()
                .iter()
                .filter_map(|c| calib.project_ego(c))
                .collect();
            let bbox = clip_bbox(bbox_of(&pts).expect("visible"), 640.0, 360.0);
            objects.push(DairObject::from_ego_box("Car", &b, bbox, 0.0));
        }
        DairFrameFiles::standard(&id, &calib, objects).write(root)?;
        let img = RgbImage::from_pixel(640, 360, Rgb([90, 100, 110]));
        write_rgb(root.join(format!("image/{id}.jpg")), &img)?;
        records.push(cobev_data::formats::dair::DataInfoRecord::standard(&id));
        if f % 2 == 1 { &mut val } else { &mut train }.push(id);
    }
    write_data_info(root.join("data_info.json"), &records)?;
    let mut s = Splits::default();
    s.set("train", train);
    s.set("val", val);
    write_splits(root.join("split.json"), &s)?;
    Ok(())
}

pub fn spec(root: &Path, split: &str) -> DatasetSpec {
    DatasetSpec {
        split_file: Some(root.join("split.json")),
        ..DatasetSpec::new(DatasetFormat::Dair, root, split)
    }
}

pub fn open(root: &Path, split: &str) -> Arc<Dataset> {
    Arc::new(spec(root, split).open().expect("fixture opens"))
}

/// Predicts the ground truth. `calibration_blind`: as a model that ignores the calibration it
/// is given, it reports where the object appears to the *perturbed* camera as if that were the
/// original camera (location rotated by the perturbation and scaled by 1/focal scale), so its
/// accuracy drops under perturbation; otherwise it is exact in every condition.
pub struct Oracle {
    source: cobev_data::dataset::Source,
    pub calibration_blind: bool,
}

impl Oracle {
    pub fn new(root: &Path, calibration_blind: bool) -> Self {
        let d = cobev_data::formats::dair::DairDataset::open(root).expect("fixture opens");
        Oracle {
            source: cobev_data::dataset::Source::Dair(d),
            calibration_blind,
        }
    }

    /// An exact oracle reading the GT of any dataset layout.
    pub fn of(source: cobev_data::dataset::Source) -> Self {
        Oracle {
            source,
            calibration_blind: false,
        }
    }
}

impl Predictor for Oracle {
    fn batch_size(&self) -> usize {
        2
    }
    fn predict(&self, frames: &[InferFrame]) -> Result<Vec<Vec<KittiObject>>> {
        frames
            .iter()
            .map(|f| {
                let mut rows = ground_truth(&self.source, &f.sample.id)?;
                for (k, r) in rows.iter_mut().enumerate() {
                    if self.calibration_blind && !f.perturbation.is_identity() {
                        let p = Vec3::from(r.location);
                        let q = f.perturbation.rotation() * p / f.perturbation.focal_scale;
                        r.location = [q.x, q.y, q.z];
                    }
                    // Distinct scores: with ties the KITTI curve has a single threshold.
                    r.score = Some(0.99 - 0.001 * (k + 3 * f.index) as f64);
                }
                Ok(rows)
            })
            .collect()
    }
}
