//! The per-frame files of the DAIR-V2X-I layout: `data_info.json` records, camera intrinsics,
//! virtual-LiDAR-to-camera extrinsics and label objects, each read and written.

use std::path::Path;

use nalgebra::Matrix3;
use serde::ser::SerializeSeq;
use serde::{Serialize, Serializer};
use serde_json::{Map, Value};

use crate::error::{DataError, Result};
use crate::frames::{rigid, rigid_inverse, rotation_part, translation_part, EgoBox, Mat4, Vec3};

use super::*;

// ---------------------------------------------------------------------------------------------
// data_info.json

/// One entry of `data_info.json`. Paths are relative to the dataset root, as in the files.
///
/// `label_camera_path` / `label_virtuallidar_path` are read from the documented keys or, when
/// those are absent, from the official converter's undocumented `label_camera_std_path` /
/// `label_lidar_std_path` (also `label_virtuallidar_std_path`). Missing optional paths resolve
/// to the conventional layout (`DataInfoRecord::standard`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DataInfoRecord {
    pub image_path: String,
    pub pointcloud_path: Option<String>,
    pub label_virtuallidar_path: Option<String>,
    pub label_camera_path: Option<String>,
    pub calib_virtuallidar_to_camera_path: Option<String>,
    pub calib_camera_intrinsic_path: Option<String>,
    /// Every other key of the record (timestamps, batch ids, …), written back unchanged.
    pub extra: Map<String, Value>,
}

const RECORD_KEYS: [&str; 9] = [
    "label_camera_std_path",
    "label_lidar_std_path",
    "label_virtuallidar_std_path",
    "image_path",
    "pointcloud_path",
    "label_virtuallidar_path",
    "label_camera_path",
    "calib_virtuallidar_to_camera_path",
    "calib_camera_intrinsic_path",
];

impl DataInfoRecord {
    /// The record of frame `id` in the conventional layout.
    pub fn standard(id: &str) -> Self {
        DataInfoRecord {
            image_path: format!("image/{id}.jpg"),
            pointcloud_path: Some(format!("velodyne/{id}.pcd")),
            label_virtuallidar_path: Some(format!("label/virtuallidar/{id}.json")),
            label_camera_path: Some(format!("label/camera/{id}.json")),
            calib_virtuallidar_to_camera_path: Some(format!(
                "calib/virtuallidar_to_camera/{id}.json"
            )),
            calib_camera_intrinsic_path: Some(format!("calib/camera_intrinsic/{id}.json")),
            extra: Map::new(),
        }
    }

    /// The frame id: the file stem of `image_path` (`image/000123.jpg` → `000123`).
    pub fn id(&self) -> &str {
        Path::new(&self.image_path)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or(&self.image_path)
    }

    /// Every path must resolve inside the dataset root (see data-specs/README.md, input policy):
    /// an absolute path or one whose `..` climbs out of the root is an error naming the field.
    fn check_paths(&self, at: At) -> Result<()> {
        let fields = [
            ("image_path", Some(&self.image_path)),
            ("pointcloud_path", self.pointcloud_path.as_ref()),
            (
                "label_virtuallidar_path",
                self.label_virtuallidar_path.as_ref(),
            ),
            ("label_camera_path", self.label_camera_path.as_ref()),
            (
                "calib_virtuallidar_to_camera_path",
                self.calib_virtuallidar_to_camera_path.as_ref(),
            ),
            (
                "calib_camera_intrinsic_path",
                self.calib_camera_intrinsic_path.as_ref(),
            ),
        ];
        for (field, p) in fields {
            if let Some(p) = p {
                if !stays_inside(p) {
                    return Err(at.err(
                        field,
                        format!(
                            "`{p}` resolves outside the dataset root; paths must be relative \
                             and stay inside it"
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    fn from_json(v: &Value, at: At) -> Result<Self> {
        let m = at.obj(v, "record")?;
        let opt = |keys: &[&str]| -> Result<Option<String>> {
            for k in keys {
                match m.get(*k) {
                    None | Some(Value::Null) => continue,
                    Some(Value::String(s)) => return Ok(Some(s.clone())),
                    Some(other) => {
                        return Err(
                            at.err(k, format!("expected a string, found {}", kind_of(other)))
                        )
                    }
                }
            }
            Ok(None)
        };
        let image_path = at.string(m, "image_path")?;
        if image_path.trim().is_empty() {
            return Err(at.err("image_path", "empty"));
        }
        Ok(DataInfoRecord {
            image_path,
            pointcloud_path: opt(&["pointcloud_path"])?,
            label_virtuallidar_path: opt(&[
                "label_virtuallidar_path",
                "label_lidar_std_path",
                "label_virtuallidar_std_path",
            ])?,
            label_camera_path: opt(&["label_camera_path", "label_camera_std_path"])?,
            calib_virtuallidar_to_camera_path: opt(&["calib_virtuallidar_to_camera_path"])?,
            calib_camera_intrinsic_path: opt(&["calib_camera_intrinsic_path"])?,
            extra: extras(m, &RECORD_KEYS),
        })
    }

    fn to_ordered(&self) -> Ordered<'_> {
        let mut fields = vec![("image_path", Value::String(self.image_path.clone()))];
        let opts = [
            ("pointcloud_path", &self.pointcloud_path),
            ("label_virtuallidar_path", &self.label_virtuallidar_path),
            ("label_camera_path", &self.label_camera_path),
            (
                "calib_virtuallidar_to_camera_path",
                &self.calib_virtuallidar_to_camera_path,
            ),
            (
                "calib_camera_intrinsic_path",
                &self.calib_camera_intrinsic_path,
            ),
        ];
        for (k, v) in opts {
            if let Some(s) = v {
                fields.push((k, Value::String(s.clone())));
            }
        }
        // Mirrors for the official DAIR converter, which reads `label_<type>_std_path`.
        if let Some(s) = &self.label_camera_path {
            fields.push(("label_camera_std_path", Value::String(s.clone())));
        }
        if let Some(s) = &self.label_virtuallidar_path {
            fields.push(("label_lidar_std_path", Value::String(s.clone())));
        }
        Ordered {
            fields,
            extra: &self.extra,
        }
    }
}

/// Reads `data_info.json` (a JSON list of records).
pub fn read_data_info(path: impl AsRef<Path>) -> Result<Vec<DataInfoRecord>> {
    let path = path.as_ref();
    let v = read_json(path)?;
    let list = v.as_array().ok_or_else(|| {
        DataError::invalid(
            path,
            format!("expected a list of records, found {}", kind_of(&v)),
        )
    })?;
    list.iter()
        .enumerate()
        .map(|(i, r)| {
            let ctx = format!("record {i}");
            let at = At { path, ctx: &ctx };
            let rec = DataInfoRecord::from_json(r, at)?;
            rec.check_paths(at)?;
            Ok(rec)
        })
        .collect()
}

/// Whether a path of `data_info.json` stays inside the dataset root: relative, and no `..`
/// climbs above the root (checked lexically; symlinks inside the root are the user's choice).
fn stays_inside(rel: &str) -> bool {
    let mut depth = 0usize;
    for c in Path::new(rel).components() {
        match c {
            std::path::Component::Normal(_) => depth += 1,
            std::path::Component::CurDir => {}
            std::path::Component::ParentDir => match depth.checked_sub(1) {
                Some(d) => depth = d,
                None => return false,
            },
            std::path::Component::RootDir | std::path::Component::Prefix(_) => return false,
        }
    }
    true
}

struct Seq<I>(I);

impl<I, T> Serialize for Seq<I>
where
    I: Iterator<Item = T> + Clone,
    T: Serialize,
{
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut q = s.serialize_seq(None)?;
        for x in self.0.clone() {
            q.serialize_element(&x)?;
        }
        q.end()
    }
}

/// Writes `data_info.json` atomically.
pub fn write_data_info(path: impl AsRef<Path>, records: &[DataInfoRecord]) -> Result<()> {
    write_py_json(path.as_ref(), &Seq(records.iter().map(|r| r.to_ordered())))
}

// ---------------------------------------------------------------------------------------------
// calib/camera_intrinsic

/// `calib/camera_intrinsic/{id}.json`: `cam_K` (9 numbers, row-major 3×3 K) and `cam_D`
/// (distortion, ignored by every tool: the images are treated as undistorted).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraIntrinsic {
    pub cam_k: Matrix3<f64>,
    pub cam_d: Vec<f64>,
    /// Other keys, written back unchanged.
    pub extra: Map<String, Value>,
}

impl CameraIntrinsic {
    pub fn new(k: Matrix3<f64>) -> Self {
        CameraIntrinsic {
            cam_k: k,
            cam_d: vec![0.0; 5],
            extra: Map::new(),
        }
    }
}

/// Reads an intrinsics file. `cam_K` is required (9 finite numbers, K[2][2] ≠ 0, fx, fy > 0);
/// `cam_D` is optional (empty when absent).
pub fn read_intrinsic(path: impl AsRef<Path>) -> Result<CameraIntrinsic> {
    let path = path.as_ref();
    let v = read_json(path)?;
    let at = At { path, ctx: "" };
    let m = at.obj(&v, "(top level)")?;
    let k = at.nums(at.get(m, "cam_K", "cam_K")?, "cam_K")?;
    if k.len() != 9 {
        return Err(at.err("cam_K", format!("needs 9 numbers, found {}", k.len())));
    }
    let cam_k = Matrix3::from_row_slice(&k);
    crate::policy::check_intrinsics(&cam_k, None).map_err(|e| at.err("cam_K", e))?;
    let cam_d = match m.get("cam_D") {
        None | Some(Value::Null) => Vec::new(),
        Some(d) => at.nums(d, "cam_D")?,
    };
    Ok(CameraIntrinsic {
        cam_k,
        cam_d,
        extra: extras(m, &["cam_K", "cam_D"]),
    })
}

/// Writes an intrinsics file atomically (`cam_D`, `cam_K`, then the extra keys).
pub fn write_intrinsic(path: impl AsRef<Path>, c: &CameraIntrinsic) -> Result<()> {
    let k: Vec<Value> = (0..3)
        .flat_map(|r| (0..3).map(move |col| (r, col)))
        .map(|(r, col)| jnum(c.cam_k[(r, col)]))
        .collect();
    let d: Vec<Value> = c.cam_d.iter().map(|x| jnum(*x)).collect();
    write_py_json(
        path.as_ref(),
        &Ordered {
            fields: vec![("cam_D", Value::Array(d)), ("cam_K", Value::Array(k))],
            extra: &c.extra,
        },
    )
}

// ---------------------------------------------------------------------------------------------
// calib/virtuallidar_to_camera

/// `calib/virtuallidar_to_camera/{id}.json`: p_cam = R·p_vl + t.
#[derive(Debug, Clone, PartialEq)]
pub struct VirtualLidarToCamera {
    pub rotation: Matrix3<f64>,
    pub translation: Vec3,
    /// Other keys, written back unchanged.
    pub extra: Map<String, Value>,
}

pub use crate::policy::ROTATION_TOLERANCE;

impl VirtualLidarToCamera {
    /// The 4×4 virtual-LiDAR → camera (= ego → camera) transform.
    pub fn to_mat4(&self) -> Mat4 {
        rigid(&self.rotation, &self.translation)
    }

    /// From an ego → camera transform.
    pub fn from_mat4(ego2cam: &Mat4) -> Self {
        VirtualLidarToCamera {
            rotation: rotation_part(ego2cam),
            translation: translation_part(ego2cam),
            extra: Map::new(),
        }
    }

    /// camera → ego: the inverse of [`Self::to_mat4`].
    pub fn cam2ego(&self) -> Mat4 {
        rigid_inverse(&self.to_mat4())
    }
}

/// Reads an extrinsics file: `rotation` a 3×3 nested list, `translation` 3×1 nested (a flat
/// list of 3 is accepted too). The rotation must be orthonormal with det +1 within
/// [`ROTATION_TOLERANCE`].
pub fn read_extrinsic(path: impl AsRef<Path>) -> Result<VirtualLidarToCamera> {
    let path = path.as_ref();
    let v = read_json(path)?;
    let at = At { path, ctx: "" };
    let m = at.obj(&v, "(top level)")?;
    let rows = at.get(m, "rotation", "rotation")?;
    let rows = rows
        .as_array()
        .filter(|r| r.len() == 3)
        .ok_or_else(|| at.err("rotation", "expected a 3×3 nested list"))?;
    let mut r = Matrix3::zeros();
    for (i, row) in rows.iter().enumerate() {
        let vals = at.nums(row, &format!("rotation[{i}]"))?;
        if vals.len() != 3 {
            return Err(at.err(&format!("rotation[{i}]"), "expected 3 numbers"));
        }
        for (j, x) in vals.into_iter().enumerate() {
            r[(i, j)] = x;
        }
    }
    crate::policy::check_rotation(&r).map_err(|e| at.err("rotation", e))?;
    let tv = at.get(m, "translation", "translation")?;
    let ta = tv
        .as_array()
        .filter(|a| a.len() == 3)
        .ok_or_else(|| at.err("translation", "expected a 3×1 nested list"))?;
    let mut t = Vec3::zeros();
    for (i, x) in ta.iter().enumerate() {
        let f = format!("translation[{i}]");
        t[i] = match x {
            Value::Array(inner) if inner.len() == 1 => at.num(&inner[0], &f)?,
            Value::Array(_) => return Err(at.err(&f, "expected a list of one number")),
            other => at.num(other, &f)?,
        };
    }
    crate::policy::check_rigid(&r, &t).map_err(|e| at.err("translation", e))?;
    Ok(VirtualLidarToCamera {
        rotation: r,
        translation: t,
        extra: extras(m, &["rotation", "translation"]),
    })
}

/// Writes an extrinsics file atomically (`rotation` 3×3, `translation` 3×1, then extras).
pub fn write_extrinsic(path: impl AsRef<Path>, e: &VirtualLidarToCamera) -> Result<()> {
    let rot: Vec<Value> = (0..3)
        .map(|i| Value::Array((0..3).map(|j| jnum(e.rotation[(i, j)])).collect()))
        .collect();
    let t: Vec<Value> = (0..3)
        .map(|i| Value::Array(vec![jnum(e.translation[i])]))
        .collect();
    write_py_json(
        path.as_ref(),
        &Ordered {
            fields: vec![
                ("rotation", Value::Array(rot)),
                ("translation", Value::Array(t)),
            ],
            extra: &e.extra,
        },
    )
}

// ---------------------------------------------------------------------------------------------
// label/{camera,virtuallidar}

/// One object of a DAIR label file. Both label folders use the virtual-LiDAR (= ego) frame.
#[derive(Debug, Clone, PartialEq)]
pub struct DairObject {
    /// `type` as written (`Car`, `Truck`, `TrafficCone`, …).
    pub kind: String,
    /// 0 none, 1 lateral, 2 longitudinal truncation.
    pub truncated_state: i32,
    /// 0 none, 1 up to 50 %, 2 50–100 %.
    pub occluded_state: i32,
    pub alpha: f64,
    /// `2d_box` (xmin, ymin, xmax, ymax) in pixels.
    pub bbox: [f64; 4],
    /// `3d_dimensions` in metres.
    pub h: f64,
    pub w: f64,
    pub l: f64,
    /// `3d_location`: the geometric centre in the virtual-LiDAR frame.
    pub location: Vec3,
    /// Yaw about +z from +x, radians (length l along the heading).
    pub rotation: f64,
    /// Other keys (e.g. `world_8_points`), written back unchanged.
    pub extra: Map<String, Value>,
}

const OBJECT_KEYS: [&str; 8] = [
    "type",
    "truncated_state",
    "occluded_state",
    "alpha",
    "2d_box",
    "3d_dimensions",
    "3d_location",
    "rotation",
];

impl DairObject {
    /// The box in the ego (= virtual-LiDAR) frame: centre as given, l along the yaw.
    pub fn ego_box(&self) -> EgoBox {
        EgoBox {
            center: self.location,
            l: self.l,
            w: self.w,
            h: self.h,
            yaw: self.rotation,
        }
    }

    /// An object from an ego box and its 2D annotation.
    pub fn from_ego_box(kind: &str, b: &EgoBox, bbox: [f64; 4], alpha: f64) -> Self {
        DairObject {
            kind: kind.to_string(),
            truncated_state: 0,
            occluded_state: 0,
            alpha,
            bbox,
            h: b.h,
            w: b.w,
            l: b.l,
            location: b.center,
            rotation: b.yaw,
            extra: Map::new(),
        }
    }

    fn from_json(v: &Value, at: At) -> Result<Self> {
        let m = at.obj(v, "object")?;
        let b = at.obj(at.get(m, "2d_box", "2d_box")?, "2d_box")?;
        let d = at.obj(
            at.get(m, "3d_dimensions", "3d_dimensions")?,
            "3d_dimensions",
        )?;
        let l = at.obj(at.get(m, "3d_location", "3d_location")?, "3d_location")?;
        let sub = |o: &Map<String, Value>, parent: &str, k: &str| {
            at.num_key(o, k, &format!("{parent}.{k}"))
        };
        let obj = DairObject {
            kind: at.string(m, "type")?,
            truncated_state: at.state(m, "truncated_state")?,
            occluded_state: at.state(m, "occluded_state")?,
            alpha: at.num_key(m, "alpha", "alpha")?,
            bbox: [
                sub(b, "2d_box", "xmin")?,
                sub(b, "2d_box", "ymin")?,
                sub(b, "2d_box", "xmax")?,
                sub(b, "2d_box", "ymax")?,
            ],
            h: sub(d, "3d_dimensions", "h")?,
            w: sub(d, "3d_dimensions", "w")?,
            l: sub(d, "3d_dimensions", "l")?,
            location: Vec3::new(
                sub(l, "3d_location", "x")?,
                sub(l, "3d_location", "y")?,
                sub(l, "3d_location", "z")?,
            ),
            rotation: at.num_key(m, "rotation", "rotation")?,
            extra: extras(m, &OBJECT_KEYS),
        };
        let o = &obj;
        crate::policy::check_box(
            [
                ("3d_dimensions.h", o.h),
                ("3d_dimensions.w", o.w),
                ("3d_dimensions.l", o.l),
            ],
            [
                ("3d_location.x", o.location.x),
                ("3d_location.y", o.location.y),
                ("3d_location.z", o.location.z),
            ],
            &[("rotation", o.rotation), ("alpha", o.alpha)],
        )
        .and_then(|()| {
            crate::policy::check_pixels(&[
                ("2d_box.xmin", o.bbox[0]),
                ("2d_box.ymin", o.bbox[1]),
                ("2d_box.xmax", o.bbox[2]),
                ("2d_box.ymax", o.bbox[3]),
            ])
        })
        .and_then(|()| {
            let loc = [o.location.x, o.location.y, o.location.z];
            crate::policy::check_ground_truth_extent(
                (!crate::policy::is_2d_only([o.h, o.w, o.l], loc)).then_some([
                    ("3d_dimensions.h", o.h),
                    ("3d_dimensions.w", o.w),
                    ("3d_dimensions.l", o.l),
                ]),
                [
                    ("2d_box.xmin", o.bbox[0]),
                    ("2d_box.ymin", o.bbox[1]),
                    ("2d_box.xmax", o.bbox[2]),
                    ("2d_box.ymax", o.bbox[3]),
                ],
            )
        })
        .map_err(|e| {
            let e = e.strip_prefix("field ").unwrap_or(&e).to_string();
            DataError::invalid(at.path, format!("{}: field {e}", at.ctx))
        })?;
        Ok(obj)
    }

    fn to_ordered(&self) -> Ordered<'_> {
        let b = self.bbox;
        Ordered {
            fields: vec![
                ("type", Value::String(self.kind.clone())),
                ("truncated_state", Value::from(self.truncated_state)),
                ("occluded_state", Value::from(self.occluded_state)),
                ("alpha", jnum(self.alpha)),
                (
                    "2d_box",
                    jobj(&[
                        ("xmin", b[0]),
                        ("ymin", b[1]),
                        ("xmax", b[2]),
                        ("ymax", b[3]),
                    ]),
                ),
                (
                    "3d_dimensions",
                    jobj(&[("h", self.h), ("w", self.w), ("l", self.l)]),
                ),
                (
                    "3d_location",
                    jobj(&[
                        ("x", self.location.x),
                        ("y", self.location.y),
                        ("z", self.location.z),
                    ]),
                ),
                ("rotation", jnum(self.rotation)),
            ],
            extra: &self.extra,
        }
    }
}

/// Reads a label file (a JSON list of objects). Errors name the file, the 0-based object index
/// and the field. Integers `truncated_state`/`occluded_state` must be 0, 1 or 2.
pub fn read_objects(path: impl AsRef<Path>) -> Result<Vec<DairObject>> {
    let path = path.as_ref();
    let v = read_json(path)?;
    let list = v.as_array().ok_or_else(|| {
        DataError::invalid(
            path,
            format!("expected a list of objects, found {}", kind_of(&v)),
        )
    })?;
    list.iter()
        .enumerate()
        .map(|(i, o)| {
            let ctx = format!("object {i}");
            DairObject::from_json(o, At { path, ctx: &ctx })
        })
        .collect()
}

/// Writes a label file atomically.
pub fn write_objects(path: impl AsRef<Path>, objs: &[DairObject]) -> Result<()> {
    write_py_json(path.as_ref(), &Seq(objs.iter().map(|o| o.to_ordered())))
}
