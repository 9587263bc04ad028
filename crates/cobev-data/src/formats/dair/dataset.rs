//! A DAIR-V2X-I dataset indexed by `data_info.json`: the files of a frame, its camera and its
//! boxes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};
use crate::formats::image_io;
use crate::formats::kitti::KittiObject;
use crate::frames::CameraCalib;
use crate::sample::LabelSource;

use super::*;

// ---------------------------------------------------------------------------------------------
// The dataset

/// A DAIR-V2X-I single-infrastructure dataset: `data_info.json` indexed by frame id. Files of
/// a frame are read on demand.
#[derive(Debug, Clone)]
pub struct DairDataset {
    root: PathBuf,
    records: Vec<DataInfoRecord>,
    index: HashMap<String, usize>,
}

impl DairDataset {
    /// Reads `root/data_info.json`; duplicate frame ids are an error.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let info = root.join(DATA_INFO);
        let records = read_data_info(&info)?;
        let mut index = HashMap::with_capacity(records.len());
        for (i, r) in records.iter().enumerate() {
            if let Some(prev) = index.insert(r.id().to_string(), i) {
                return Err(DataError::invalid(
                    &info,
                    format!("records {prev} and {i} both have frame id `{}`", r.id()),
                ));
            }
        }
        Ok(DairDataset {
            root,
            records,
            index,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    pub fn records(&self) -> &[DataInfoRecord] {
        &self.records
    }

    /// Frame ids in `data_info.json` order.
    pub fn ids(&self) -> impl Iterator<Item = &str> {
        self.records.iter().map(DataInfoRecord::id)
    }

    pub fn contains(&self, id: &str) -> bool {
        self.index.contains_key(id)
    }

    pub fn record(&self, id: &str) -> Result<&DataInfoRecord> {
        self.index
            .get(id)
            .map(|&i| &self.records[i])
            .ok_or_else(|| {
                DataError::invalid(
                    self.root.join(DATA_INFO),
                    format!("no record for frame id `{id}`"),
                )
            })
    }

    fn resolve(&self, rel: &Option<String>, standard: String) -> PathBuf {
        self.root.join(rel.as_deref().unwrap_or(&standard))
    }

    pub fn image_path(&self, id: &str) -> Result<PathBuf> {
        Ok(self.root.join(&self.record(id)?.image_path))
    }

    pub fn pointcloud_path(&self, id: &str) -> Result<PathBuf> {
        let r = self.record(id)?;
        Ok(self.resolve(&r.pointcloud_path, format!("velodyne/{id}.pcd")))
    }

    pub fn intrinsic_path(&self, id: &str) -> Result<PathBuf> {
        let r = self.record(id)?;
        Ok(self.resolve(
            &r.calib_camera_intrinsic_path,
            format!("calib/camera_intrinsic/{id}.json"),
        ))
    }

    pub fn extrinsic_path(&self, id: &str) -> Result<PathBuf> {
        let r = self.record(id)?;
        Ok(self.resolve(
            &r.calib_virtuallidar_to_camera_path,
            format!("calib/virtuallidar_to_camera/{id}.json"),
        ))
    }

    pub fn label_path(&self, id: &str, src: LabelSource) -> Result<PathBuf> {
        let r = self.record(id)?;
        Ok(match src {
            LabelSource::Camera => {
                self.resolve(&r.label_camera_path, format!("label/camera/{id}.json"))
            }
            LabelSource::VirtualLidar => self.resolve(
                &r.label_virtuallidar_path,
                format!("label/virtuallidar/{id}.json"),
            ),
        })
    }

    pub fn intrinsic(&self, id: &str) -> Result<CameraIntrinsic> {
        read_intrinsic(self.intrinsic_path(id)?)
    }

    pub fn extrinsic(&self, id: &str) -> Result<VirtualLidarToCamera> {
        read_extrinsic(self.extrinsic_path(id)?)
    }

    /// The camera of a frame: K from `cam_K`, cam→ego the inverse of virtuallidar_to_camera,
    /// and the image size read from the image header. There is no silent 1920×1080 fallback:
    /// a missing image is an error; callers without images use [`Self::calib_with_image_size`].
    pub fn calib(&self, id: &str) -> Result<CameraCalib> {
        let size = image_io::image_size(self.image_path(id)?)?;
        self.calib_for_image(id, size)
    }

    /// [`Self::calib_with_image_size`] for the frame's real image size: the principal point
    /// must fit that image (input policy), e.g. a 1920×1080 K with a 192×108 image is an error
    /// naming the intrinsics file.
    pub fn calib_for_image(&self, id: &str, image_size: (u32, u32)) -> Result<CameraCalib> {
        let c = self.calib_with_image_size(id, image_size)?;
        crate::policy::check_intrinsics(&c.k, Some(image_size)).map_err(|e| {
            let path = self.intrinsic_path(id).unwrap_or_default();
            DataError::invalid(path, format!("field `cam_K`: {e}"))
        })?;
        Ok(c)
    }

    /// [`Self::calib`] with a given image size (no image access; the size is not checked
    /// against K, callers may pass a placeholder).
    pub fn calib_with_image_size(&self, id: &str, image_size: (u32, u32)) -> Result<CameraCalib> {
        Ok(CameraCalib {
            k: self.intrinsic(id)?.cam_k,
            cam2ego: self.extrinsic(id)?.cam2ego(),
            image_size,
        })
    }

    pub fn objects(&self, id: &str, src: LabelSource) -> Result<Vec<DairObject>> {
        read_objects(self.label_path(id, src)?)
    }

    /// The frame's camera labels as KITTI rows (see [`objects_to_kitti`]).
    pub fn kitti_labels(&self, id: &str, conv: &KittiConversion) -> Result<Vec<KittiObject>> {
        let objs = self.objects(id, LabelSource::Camera)?;
        Ok(objects_to_kitti(
            &objs,
            &self.extrinsic(id)?.to_mat4(),
            conv,
        ))
    }

    /// Reads a split file and checks that every id has a record; the error names the split file
    /// and the first unknown id.
    pub fn split(&self, split_file: impl AsRef<Path>, name: &str) -> Result<Vec<String>> {
        let path = split_file.as_ref();
        let s = read_splits(path)?;
        let ids = s.get(name).ok_or_else(|| {
            DataError::invalid(
                path,
                format!(
                    "no split `{name}` (have: {})",
                    s.names().collect::<Vec<_>>().join(", ")
                ),
            )
        })?;
        if let Some(bad) = ids.iter().find(|i| !self.contains(i)) {
            return Err(DataError::invalid(
                path,
                format!(
                    "split `{name}`: frame `{bad}` is not in {}",
                    self.root.join(DATA_INFO).display()
                ),
            ));
        }
        Ok(ids.to_vec())
    }
}

/// Everything a writer needs for one frame of the native layout (the image and the point cloud
/// are written by `image_io` and `pcd`).
#[derive(Debug, Clone, PartialEq)]
pub struct DairFrameFiles {
    pub record: DataInfoRecord,
    pub intrinsic: CameraIntrinsic,
    pub extrinsic: VirtualLidarToCamera,
    pub camera_labels: Vec<DairObject>,
    pub lidar_labels: Vec<DairObject>,
}

impl DairFrameFiles {
    /// The frame in the conventional layout, from a camera: virtuallidar_to_camera =
    /// ego2cam, both label folders holding `objects`.
    pub fn standard(id: &str, calib: &CameraCalib, objects: Vec<DairObject>) -> Self {
        DairFrameFiles {
            record: DataInfoRecord::standard(id),
            intrinsic: CameraIntrinsic::new(calib.k),
            extrinsic: VirtualLidarToCamera::from_mat4(&calib.ego2cam()),
            camera_labels: objects.clone(),
            lidar_labels: objects,
        }
    }

    /// Writes the two calib files and the two label files under `root` (atomically, each).
    pub fn write(&self, root: impl AsRef<Path>) -> Result<()> {
        let root = root.as_ref();
        let id = self.record.id().to_string();
        let r = &self.record;
        let p = |rel: &Option<String>, std: String| root.join(rel.as_deref().unwrap_or(&std));
        write_intrinsic(
            p(
                &r.calib_camera_intrinsic_path,
                format!("calib/camera_intrinsic/{id}.json"),
            ),
            &self.intrinsic,
        )?;
        write_extrinsic(
            p(
                &r.calib_virtuallidar_to_camera_path,
                format!("calib/virtuallidar_to_camera/{id}.json"),
            ),
            &self.extrinsic,
        )?;
        write_objects(
            p(&r.label_camera_path, format!("label/camera/{id}.json")),
            &self.camera_labels,
        )?;
        write_objects(
            p(
                &r.label_virtuallidar_path,
                format!("label/virtuallidar/{id}.json"),
            ),
            &self.lidar_labels,
        )
    }
}
