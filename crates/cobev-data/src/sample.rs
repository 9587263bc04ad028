//! One training/evaluation sample, whatever the dataset layout, and what a load of one reads.
//!
//! * [`Sample`]: id, decoded RGB image, [`CameraCalib`], ground plane, objects (raw class, class
//!   id, optional [`EgoBox`], 2D box, truncation, occlusion, alpha), optional LiDAR points.
//! * [`ClassList`]: the class map and the ordered class list targets index into.
//! * [`SampleOptions`]: classes, point clouds, DAIR label folder, depth supervision source.
//!
//! The readers of each layout produce these; [`crate::dataset`] chooses the reader.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::classes::ClassMap;
use crate::frames::Point;
use crate::frames::{CameraCalib, EgoBox, GroundPlane};

pub use crate::classes::TRAINING_CLASSES;

/// A class map plus the ordered class list its targets index into: `id(raw)` is the position
/// of `map.get(raw)` in `names`, `None` if the map drops the raw name or the target is not
/// listed.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassList {
    pub map: ClassMap,
    pub names: Vec<String>,
}

impl ClassList {
    pub fn new(map: ClassMap, names: Vec<String>) -> Self {
        ClassList { map, names }
    }

    /// The map's distinct targets, sorted, as the class list.
    pub fn from_map(map: ClassMap) -> Self {
        let names = map.targets().into_iter().map(String::from).collect();
        ClassList { map, names }
    }

    /// `map` over [`TRAINING_CLASSES`].
    pub fn training(map: ClassMap) -> Self {
        let names = TRAINING_CLASSES.iter().map(|s| s.to_string()).collect();
        ClassList { map, names }
    }

    pub fn id(&self, raw: &str) -> Option<usize> {
        let target = self.map.get(raw)?;
        self.names.iter().position(|n| n == target)
    }

    /// [`Self::id`] of a raw name read from the label file `path` (`place`: the object or row
    /// there): `Ok(None)` for a name the map ignores (or maps to a class the list does not
    /// hold), an error naming file, place and map for a name the map does not know at all — a
    /// typo such as `"Car "`, or another dataset's class — which would otherwise train without
    /// those objects, or with no positives at all.
    pub fn classify(
        &self,
        raw: &str,
        path: &std::path::Path,
        place: impl std::fmt::Display,
    ) -> crate::error::Result<Option<usize>> {
        if self.map.get(raw).is_none() && !self.map.ignore.contains(&raw.to_ascii_lowercase()) {
            let mut known: Vec<&str> = self.map.map.keys().map(String::as_str).collect();
            known.extend(self.map.ignore.iter().map(String::as_str));
            known.sort_unstable();
            return Err(crate::error::DataError::invalid(
                path,
                format!(
                "{place}: class `{raw}` is not a name of the class map `{}` (it knows {}, any case); \
                 fix the label, or give the dataset a `class_map` JSON file that maps the name \
                 or lists it under `ignore`",
                self.map.name,
                known.join(", ")
            ),
            ));
        }
        Ok(self.id(raw))
    }

    pub fn name(&self, id: usize) -> Option<&str> {
        self.names.get(id).map(String::as_str)
    }
}

/// One annotated object of a sample.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleObject {
    /// Class name exactly as the label file writes it.
    pub class_raw: String,
    /// Index into the dataset's [`ClassList`]; `None` for classes the map drops.
    pub class_id: Option<usize>,
    /// The 3D box in the ego frame; `None` for 2D-only annotations (Rope3D rows with all-zero 3D
    /// fields).
    pub ego_box: Option<EgoBox>,
    /// 2D box (x1, y1, x2, y2) in pixels of the original image.
    pub bbox: [f64; 4],
    /// DAIR and Rope3D: the integer state 0/1/2; KITTI: a fraction in [0, 1].
    pub truncated: f64,
    pub occluded: i32,
    pub alpha: f64,
}

/// A decoded sample.
#[derive(Debug, Clone)]
pub struct Sample {
    pub id: String,
    pub image: RgbImage,
    /// Intrinsics at the image's resolution and camera → ego.
    pub calib: CameraCalib,
    /// The ground plane in camera coordinates. DAIR: derived from cam→ego (ego z = 0); Rope3D
    /// and exports with a denorm: the file's plane.
    pub ground: GroundPlane,
    pub objects: Vec<SampleObject>,
    /// LiDAR points in the ego frame (x, y, z, intensity), when loaded and available.
    pub points: Option<Vec<Point>>,
    /// Points with a known depth for the lifting supervision, ego frame (x, y, z): a dense
    /// depth map unprojected, or the LiDAR points ([`DepthSource`]); `None` when not asked
    /// for or not available.
    pub depth_points: Option<Vec<[f32; 3]>>,
}

/// Where the depth/height supervision's points come from (`depth_points` of a dataset spec).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthSource {
    /// No depth points.
    #[default]
    None,
    /// The dense depth map `depth/{id}.png` (`data-specs/synthetic.md`); missing is an error.
    DepthMap,
    /// The frame's LiDAR cloud (DAIR `velodyne/*.pcd`, KITTI export `velodyne/*.bin`); missing
    /// is an error.
    Lidar,
    /// The depth map if the frame has one, else its LiDAR cloud if it has one, else none.
    Auto,
}

/// Which DAIR-V2X-I label folder to use. BEVHeight/CoBEV train and evaluate on `label/camera`. In configs:
/// `"camera"` or `"virtuallidar"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LabelSource {
    #[default]
    Camera,
    VirtualLidar,
}

/// What a sample load produces.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleOptions {
    pub classes: ClassList,
    /// Read the point cloud (DAIR `velodyne/*.pcd`, KITTI export `velodyne/*.bin`). Rope3D has
    /// none.
    pub load_points: bool,
    /// DAIR label folder (BEVHeight/CoBEV use `label/camera`).
    pub dair_labels: LabelSource,
    /// Fill [`Sample::depth_points`] from this source.
    pub depth_source: DepthSource,
}

impl SampleOptions {
    /// Training classes with the given map preset, no points, camera labels.
    pub fn with_map(map: ClassMap) -> Self {
        SampleOptions {
            classes: ClassList::training(map),
            load_points: false,
            dair_labels: LabelSource::Camera,
            depth_source: DepthSource::None,
        }
    }
}
