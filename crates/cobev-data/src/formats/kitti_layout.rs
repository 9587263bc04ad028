//! KITTI-format export layout (what the DAIR-V2X-I and Rope3D converters produce), read and
//! written. See `data-specs/kitti.md`.
//!
//! ```text
//! root/ImageSets/{train,val,trainval,test}.txt     frame ids, one per line
//! root/training/image_2/{id}.{png,jpg}             (decoded by content)
//! root/training/label_2/{id}.txt                   KITTI rows, bottom centre in camera
//! root/training/calib/{id}.txt                     P0..P3, R0_rect, Tr_velo_to_cam, …
//! root/training/velodyne/{id}.bin                  optional, float32 x y z intensity
//! root/training/denorm/{id}.txt                    optional (Rope3D exports)
//! ```
//!
//! The camera: K = P2[:, :3]. ego→camera = R0_rect · Tr_velo_to_cam when `Tr_velo_to_cam` is
//! present (DAIR exports write the virtual-LiDAR extrinsics there, Rope3D exports the inverse
//! of the denorm ground frame; R0_rect is the identity in both), otherwise cam→ego is the
//! denorm's ground frame ([`GroundPlane::cam2ego`]). Labels become ego boxes with
//! [`crate::frames::CamBox::to_ego`].

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use image::RgbImage;
use nalgebra::Matrix3x4;

use crate::error::{write_atomic, DataError, Result};
use crate::formats::image_io;
use crate::formats::kitti::{self, KittiCalib, KittiObject, Precision};
use crate::formats::pcd;
use crate::formats::rope3d::{kitti_rows_to_objects, read_denorm, write_denorm};
use crate::frames::Point;
use crate::frames::{rigid, rigid_inverse, CameraCalib, GroundPlane, Mat4};
use crate::sample::{ClassList, Sample};

/// Reads a frame-id list (`ImageSets/*.txt`): one id per line, blank lines skipped.
pub fn read_id_list(path: impl AsRef<Path>) -> Result<Vec<String>> {
    crate::formats::rope3d::read_tokens(path)
}

/// Writes a frame-id list atomically (one id per line, trailing newline).
pub fn write_id_list(path: impl AsRef<Path>, ids: &[String]) -> Result<()> {
    let mut s = String::new();
    for id in ids {
        writeln!(s, "{id}").unwrap();
    }
    write_atomic(path, s.as_bytes())
}

fn mat4_of(m: &Matrix3x4<f64>) -> Mat4 {
    let mut out = Mat4::identity();
    out.fixed_view_mut::<3, 4>(0, 0).copy_from(m);
    out
}

/// ego → camera of a calib file (`R0_rect · Tr_velo_to_cam`), if it has `Tr_velo_to_cam`.
pub fn ego2cam_of(c: &KittiCalib) -> Option<Mat4> {
    let tr = mat4_of(c.tr_velo_to_cam.as_ref()?);
    let r0 = c.r0_rect.map_or(Mat4::identity(), |r| {
        rigid(&r, &crate::frames::Vec3::zeros())
    });
    Some(r0 * tr)
}

/// The calib file the DAIR converter writes for a camera: P0..P3 = [K | 0], R0_rect = I,
/// Tr_velo_to_cam = ego→camera [R | t], Tr_imu_to_velo a copy of it (a dummy, as in the
/// reference).
pub fn kitti_calib_for(calib: &CameraCalib) -> KittiCalib {
    let mut p = Matrix3x4::zeros();
    p.fixed_view_mut::<3, 3>(0, 0).copy_from(&calib.k);
    let tr: Matrix3x4<f64> = calib.ego2cam().fixed_view::<3, 4>(0, 0).into_owned();
    KittiCalib {
        p: [Some(p), Some(p), Some(p), Some(p)],
        r0_rect: Some(nalgebra::Matrix3::identity()),
        tr_velo_to_cam: Some(tr),
        tr_imu_to_velo: Some(tr),
        extra: Vec::new(),
    }
}

/// A KITTI-format export rooted at `root` (the folder holding `training/` and `ImageSets/`).
#[derive(Debug, Clone)]
pub struct KittiLayout {
    root: PathBuf,
}

impl KittiLayout {
    /// Opens a layout; `root/training/label_2` and `root/training/calib` must exist.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        for sub in ["training/label_2", "training/calib"] {
            if !root.join(sub).is_dir() {
                return Err(DataError::invalid(
                    root.join(sub),
                    "not a KITTI-format layout: folder missing",
                ));
            }
        }
        Ok(KittiLayout { root })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn training(&self, sub: &str, id: &str, ext: &str) -> PathBuf {
        self.root
            .join("training")
            .join(sub)
            .join(format!("{id}.{ext}"))
    }

    /// Every id with a label file, sorted.
    pub fn ids(&self) -> Result<Vec<String>> {
        let dir = self.root.join("training/label_2");
        let mut ids = Vec::new();
        for e in std::fs::read_dir(&dir).map_err(|e| DataError::io(&dir, e))? {
            let p = e.map_err(|e| DataError::io(&dir, e))?.path();
            if p.extension().is_some_and(|x| x == "txt") {
                if let Some(s) = p.file_stem().and_then(|s| s.to_str()) {
                    ids.push(s.to_string());
                }
            }
        }
        ids.sort();
        Ok(ids)
    }

    /// `ImageSets/{name}.txt`.
    pub fn split(&self, name: &str) -> Result<Vec<String>> {
        read_id_list(self.root.join("ImageSets").join(format!("{name}.txt")))
    }

    /// `image_2/{id}.png`, else `.jpg` (error names the `.png` path when neither exists).
    pub fn image_path(&self, id: &str) -> PathBuf {
        let png = self.training("image_2", id, "png");
        if png.is_file() {
            return png;
        }
        let jpg = self.training("image_2", id, "jpg");
        if jpg.is_file() {
            jpg
        } else {
            png
        }
    }

    pub fn label_path(&self, id: &str) -> PathBuf {
        self.training("label_2", id, "txt")
    }

    pub fn calib_path(&self, id: &str) -> PathBuf {
        self.training("calib", id, "txt")
    }

    pub fn velodyne_path(&self, id: &str) -> PathBuf {
        self.training("velodyne", id, "bin")
    }

    pub fn denorm_path(&self, id: &str) -> PathBuf {
        self.training("denorm", id, "txt")
    }

    pub fn labels(&self, id: &str) -> Result<Vec<KittiObject>> {
        kitti::read_labels(self.label_path(id))
    }

    pub fn kitti_calib(&self, id: &str) -> Result<KittiCalib> {
        kitti::read_calib(self.calib_path(id))
    }

    /// The denorm, if the export has one for this frame.
    pub fn denorm(&self, id: &str) -> Result<Option<GroundPlane>> {
        let p = self.denorm_path(id);
        if p.is_file() {
            read_denorm(p).map(Some)
        } else {
            Ok(None)
        }
    }

    /// The camera (see the module docs) with a given image size.
    pub fn calib_with_image_size(&self, id: &str, size: (u32, u32)) -> Result<CameraCalib> {
        let path = self.calib_path(id);
        let c = kitti::read_calib(&path)?;
        let k = c
            .k()
            .ok_or_else(|| DataError::invalid(&path, "no P2 line"))?;
        let cam2ego = match ego2cam_of(&c) {
            Some(e2c) => rigid_inverse(&e2c),
            None => match self.denorm(id)? {
                Some(g) => g.cam2ego(),
                None => {
                    return Err(DataError::invalid(
                        &path,
                        format!(
                            "no Tr_velo_to_cam and no denorm ({}): the camera pose is unknown",
                            self.denorm_path(id).display()
                        ),
                    ))
                }
            },
        };
        Ok(CameraCalib {
            k,
            cam2ego,
            image_size: size,
        })
    }

    /// The camera with the image size read from the image header.
    pub fn calib(&self, id: &str) -> Result<CameraCalib> {
        let size = image_io::image_size(self.image_path(id))?;
        self.calib_for_image(id, size)
    }

    /// [`Self::calib_with_image_size`] for the frame's real image size: the principal point
    /// must fit that image (input policy); the error names the calib file.
    pub fn calib_for_image(&self, id: &str, size: (u32, u32)) -> Result<CameraCalib> {
        let c = self.calib_with_image_size(id, size)?;
        crate::policy::check_intrinsics(&c.k, Some(size))
            .map_err(|e| DataError::invalid(self.calib_path(id), format!("`P2`: {e}")))?;
        Ok(c)
    }

    /// Loads a sample; points from `velodyne/{id}.bin` when asked for and present (they are in
    /// the frame `Tr_velo_to_cam` maps from, i.e. ego).
    pub fn sample(&self, id: &str, classes: &ClassList, load_points: bool) -> Result<Sample> {
        let image = image_io::read_rgb(self.image_path(id))?;
        let calib = self.calib_for_image(id, image.dimensions())?;
        let ground = self.denorm(id)?.unwrap_or_else(|| calib.ground());
        let label_path = self.label_path(id);
        let objects = kitti_rows_to_objects(
            kitti::read_labels(&label_path)?,
            &calib,
            classes,
            &label_path,
        )?;
        let vp = self.velodyne_path(id);
        let points = if load_points && vp.is_file() {
            Some(pcd::read_bin(vp)?)
        } else {
            None
        };
        Ok(Sample {
            id: id.to_string(),
            image,
            calib,
            ground,
            objects,
            points,
            depth_points: None,
        })
    }
}

/// One frame to write into a KITTI-format layout.
#[derive(Debug, Clone)]
pub struct KittiFrame<'a> {
    pub id: String,
    /// Written to `image_2/{id}.png` (lossless); `None` leaves images to the caller.
    pub image: Option<&'a RgbImage>,
    pub labels: Vec<KittiObject>,
    pub calib: KittiCalib,
    pub denorm: Option<GroundPlane>,
    pub points: Option<Vec<Point>>,
}

/// Writes one frame under `root/training/` (every file atomically).
pub fn write_frame(root: impl AsRef<Path>, f: &KittiFrame, precision: Precision) -> Result<()> {
    let t = root.as_ref().join("training");
    let p = |sub: &str, ext: &str| t.join(sub).join(format!("{}.{ext}", f.id));
    if let Some(img) = f.image {
        image_io::write_rgb(p("image_2", "png"), img)?;
    }
    kitti::write_labels(p("label_2", "txt"), &f.labels, precision)?;
    kitti::write_calib(p("calib", "txt"), &f.calib, precision)?;
    if let Some(g) = &f.denorm {
        write_denorm(p("denorm", "txt"), g)?;
    }
    if let Some(pts) = &f.points {
        pcd::write_bin(p("velodyne", "bin"), pts)?;
    }
    Ok(())
}

/// Exports one DAIR-V2X-I frame into a KITTI-format layout as the BEVHeight/CoBEV converter
/// does: the image file copied byte for byte to `image_2/{id}.{ext}` (keeping its extension;
/// the reader accepts `.jpg`), camera labels converted by [`crate::formats::dair::objects_to_kitti`],
/// the calib of [`kitti_calib_for`], and with `with_points` the cloud as `velodyne/{id}.bin`
/// with intensity / 255 (as the reference writes it).
pub fn export_dair_frame(
    ds: &crate::formats::dair::DairDataset,
    id: &str,
    out_root: impl AsRef<Path>,
    conv: &crate::formats::dair::KittiConversion,
    with_points: bool,
) -> Result<()> {
    let out = out_root.as_ref();
    let src = ds.image_path(id)?;
    let calib = ds.calib(id)?;
    let ext = src.extension().and_then(|e| e.to_str()).unwrap_or("jpg");
    let bytes = crate::error::read_bytes(&src)?;
    write_atomic(
        out.join("training/image_2").join(format!("{id}.{ext}")),
        &bytes,
    )?;
    let points = if with_points {
        let mut p = pcd::read_points(ds.pointcloud_path(id)?)?;
        for q in &mut p {
            q[3] /= 255.0;
        }
        Some(p)
    } else {
        None
    };
    write_frame(
        out,
        &KittiFrame {
            id: id.to_string(),
            image: None,
            labels: ds.kitti_labels(id, conv)?,
            calib: kitti_calib_for(&calib),
            denorm: None,
            points,
        },
        Precision::Shortest,
    )
}

/// Exports one Rope3D frame into a KITTI-format layout as BEVHeight's `rope2kitti.py` does,
/// under the new id `new_id` (the reference numbers train tokens first, then val, `{:06d}`):
/// the image re-encoded as `image_2/{new_id}.png`; label rows mapped by `class_map` (preset
/// `rope3d-kitti`: truck and bus → Bus) with unmapped classes dropped, rows with
/// x + y + z < 1e-8 dropped (in effect the 2D-only rows), truncated > 0 rewritten to 0 and the
/// alpha > π fix of [`crate::formats::rope3d::fix_angles`]; calib with P2 only plus R0_rect = I and
/// Tr_velo_to_cam = the inverse of the denorm ground frame; the denorm copied.
pub fn export_rope3d_frame(
    ds: &crate::formats::rope3d::Rope3dDataset,
    token: &str,
    new_id: &str,
    out_root: impl AsRef<Path>,
    class_map: &crate::classes::ClassMap,
) -> Result<()> {
    let image = image_io::read_rgb(ds.image_path(token)?)?;
    let ground = ds.denorm(token)?;
    let mut calib = kitti::read_calib(ds.calib_path(token)?)?;
    calib.p = [None, None, calib.p[2], None];
    calib.r0_rect = Some(nalgebra::Matrix3::identity());
    let ego2cam = rigid_inverse(&ground.cam2ego());
    calib.tr_velo_to_cam = Some(ego2cam.fixed_view::<3, 4>(0, 0).into_owned());
    calib.tr_imu_to_velo = None;
    let mut labels = Vec::new();
    for mut o in ds.labels(token)? {
        let Some(kind) = class_map.get(&o.kind) else {
            continue;
        };
        if o.location.iter().sum::<f64>() < 1e-8 {
            continue;
        }
        o.kind = kind.to_string();
        if o.truncated > 0.0 {
            o.truncated = 0.0;
        }
        crate::formats::rope3d::fix_angles(&mut o);
        labels.push(o);
    }
    write_frame(
        out_root,
        &KittiFrame {
            id: new_id.to_string(),
            image: Some(&image),
            labels,
            calib,
            denorm: Some(ground),
            points: None,
        },
        Precision::Shortest,
    )
}
