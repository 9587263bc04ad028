//! DAIR-V2X-I (single-infrastructure side), native layout: read and write every file, index a
//! dataset, build its cameras and boxes, and convert its labels to KITTI rows exactly as the
//! BEVHeight/CoBEV converter does (that is how DAIR ground truth is evaluated).
//! See `data-specs/dair-v2x-i.md`.
//!
//! ```text
//! root/
//!   data_info.json                           list of DataInfoRecord
//!   image/{id}.jpg                           (decoded by content)
//!   velodyne/{id}.pcd                        virtual-LiDAR (= ego) frame points
//!   calib/camera_intrinsic/{id}.json         CameraIntrinsic
//!   calib/virtuallidar_to_camera/{id}.json   VirtualLidarToCamera   (p_cam = R p_vl + t)
//!   label/camera/{id}.json                   [DairObject]
//!   label/virtuallidar/{id}.json             [DairObject]
//! ```
//!
//! Numbers may be JSON numbers or strings holding numbers (real files have both); NaN and
//! infinities are rejected. Unknown keys are kept in `extra` maps and written back. Writers
//! produce Python `json.dump` style (`", "` and `": "` separators, no trailing newline), the
//! style of the released files, and print floats in shortest round-trip form.

use std::collections::HashMap;
use std::io;
use std::path::{Path, PathBuf};

use nalgebra::Matrix3;
use serde::ser::{SerializeMap, SerializeSeq};
use serde::{Serialize, Serializer};
use serde_json::{Map, Value};

use crate::classes::ClassMap;
use crate::error::{read_text, write_atomic, DataError, Result};
use crate::formats::image_io;
use crate::formats::kitti::KittiObject;
use crate::frames::{
    rigid, rigid_inverse, rotation_part, transform_point, translation_part, CameraCalib, EgoBox,
    Mat4, Vec3,
};
use crate::sample::LabelSource;

/// Name of the index file at the dataset root.
pub const DATA_INFO: &str = "data_info.json";

// ---------------------------------------------------------------------------------------------
// JSON helpers: numbers-or-strings, errors that name the file, the object and the field.

fn json_err(path: &Path, e: serde_json::Error) -> DataError {
    if e.line() > 0 {
        DataError::parse(path, e.line(), format!("invalid JSON: {e}"))
    } else {
        DataError::invalid(path, format!("invalid JSON: {e}"))
    }
}

fn read_json(path: &Path) -> Result<Value> {
    serde_json::from_str(&read_text(path)?).map_err(|e| json_err(path, e))
}

/// Where in a file a value sits, for error messages (`object 3: field `2d_box.xmin``).
#[derive(Clone, Copy)]
struct At<'a> {
    path: &'a Path,
    ctx: &'a str,
}

impl At<'_> {
    fn err(&self, field: &str, msg: impl std::fmt::Display) -> DataError {
        let pre = if self.ctx.is_empty() {
            String::new()
        } else {
            format!("{}: ", self.ctx)
        };
        DataError::invalid(self.path, format!("{pre}field `{field}`: {msg}"))
    }

    fn obj<'v>(&self, v: &'v Value, field: &str) -> Result<&'v Map<String, Value>> {
        v.as_object()
            .ok_or_else(|| self.err(field, format!("expected an object, found {}", kind_of(v))))
    }

    fn get<'v>(&self, m: &'v Map<String, Value>, key: &str, field: &str) -> Result<&'v Value> {
        m.get(key).ok_or_else(|| self.err(field, "missing"))
    }

    fn num(&self, v: &Value, field: &str) -> Result<f64> {
        let x = match v {
            Value::Number(n) => n
                .as_f64()
                .ok_or_else(|| self.err(field, format!("`{n}` is not representable")))?,
            Value::String(s) => s
                .trim()
                .parse::<f64>()
                .map_err(|_| self.err(field, format!("`{s}` is not a number")))?,
            other => {
                return Err(self.err(
                    field,
                    format!("expected a number, found {}", kind_of(other)),
                ))
            }
        };
        if !x.is_finite() {
            return Err(self.err(field, format!("`{x}` is not finite")));
        }
        Ok(x)
    }

    fn num_key(&self, m: &Map<String, Value>, key: &str, field: &str) -> Result<f64> {
        self.num(self.get(m, key, field)?, field)
    }

    fn state(&self, m: &Map<String, Value>, key: &str) -> Result<i32> {
        let x = self.num_key(m, key, key)?;
        if x.fract() != 0.0 || !(0.0..=2.0).contains(&x) {
            return Err(self.err(key, format!("`{x}` is not one of 0, 1, 2")));
        }
        Ok(x as i32)
    }

    fn nums(&self, v: &Value, field: &str) -> Result<Vec<f64>> {
        let a = v
            .as_array()
            .ok_or_else(|| self.err(field, format!("expected a list, found {}", kind_of(v))))?;
        a.iter()
            .enumerate()
            .map(|(i, x)| self.num(x, &format!("{field}[{i}]")))
            .collect()
    }

    fn string(&self, m: &Map<String, Value>, key: &str) -> Result<String> {
        match self.get(m, key, key)? {
            Value::String(s) => Ok(s.clone()),
            other => Err(self.err(key, format!("expected a string, found {}", kind_of(other)))),
        }
    }
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

fn extras(m: &Map<String, Value>, known: &[&str]) -> Map<String, Value> {
    m.iter()
        .filter(|(k, _)| !known.contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

/// serde_json formatter reproducing Python's `json.dump` defaults (`", "`, `": "`).
struct PyFormatter;

impl serde_json::ser::Formatter for PyFormatter {
    fn begin_array_value<W: ?Sized + io::Write>(
        &mut self,
        w: &mut W,
        first: bool,
    ) -> io::Result<()> {
        if first {
            Ok(())
        } else {
            w.write_all(b", ")
        }
    }
    fn begin_object_key<W: ?Sized + io::Write>(
        &mut self,
        w: &mut W,
        first: bool,
    ) -> io::Result<()> {
        if first {
            Ok(())
        } else {
            w.write_all(b", ")
        }
    }
    fn begin_object_value<W: ?Sized + io::Write>(&mut self, w: &mut W) -> io::Result<()> {
        w.write_all(b": ")
    }
}

fn to_py_json<T: Serialize + ?Sized>(v: &T, path: &Path) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut ser = serde_json::Serializer::with_formatter(&mut out, PyFormatter);
    v.serialize(&mut ser)
        .map_err(|e| DataError::invalid(path, format!("cannot serialise: {e}")))?;
    Ok(out)
}

fn write_py_json<T: Serialize + ?Sized>(path: &Path, v: &T) -> Result<()> {
    write_atomic(path, &to_py_json(v, path)?)
}

/// Serialises `(key, value)` pairs in the given order, then the extra keys (sorted).
struct Ordered<'a> {
    fields: Vec<(&'a str, Value)>,
    extra: &'a Map<String, Value>,
}

impl Serialize for Ordered<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.fields.len() + self.extra.len()))?;
        for (k, v) in &self.fields {
            m.serialize_entry(k, v)?;
        }
        for (k, v) in self.extra {
            if !self.fields.iter().any(|(f, _)| f == k) {
                m.serialize_entry(k, v)?;
            }
        }
        m.end()
    }
}

fn jnum(x: f64) -> Value {
    serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number)
}

fn jobj(pairs: &[(&str, f64)]) -> Value {
    Value::Object(
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), jnum(*v)))
            .collect(),
    )
}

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

/// Largest |RᵀR − I| entry accepted for a rotation read from a file.
pub const ROTATION_TOLERANCE: f64 = 1e-3;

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
    let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
    if ortho > ROTATION_TOLERANCE || r.determinant() <= 0.0 {
        return Err(at.err(
            "rotation",
            format!(
                "not a rotation (|RᵀR − I| = {ortho:.2e}, det = {:.6})",
                r.determinant()
            ),
        ));
    }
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

// ---------------------------------------------------------------------------------------------
// Split json

/// A split file `{"train": [ids], "val": [ids], "test": [ids], …}`: any set of named splits,
/// kept in file order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Splits {
    pub splits: Vec<(String, Vec<String>)>,
}

impl Splits {
    pub fn get(&self, name: &str) -> Option<&[String]> {
        self.splits
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.splits.iter().map(|(n, _)| n.as_str())
    }

    /// Adds or replaces a split.
    pub fn set(&mut self, name: &str, ids: Vec<String>) {
        match self.splits.iter_mut().find(|(n, _)| n == name) {
            Some(slot) => slot.1 = ids,
            None => self.splits.push((name.to_string(), ids)),
        }
    }
}

struct SplitsVisitor;

impl<'de> serde::de::Visitor<'de> for SplitsVisitor {
    type Value = Splits;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an object mapping split names to lists of id strings")
    }
    fn visit_map<A: serde::de::MapAccess<'de>>(
        self,
        mut a: A,
    ) -> std::result::Result<Splits, A::Error> {
        let mut s = Splits::default();
        while let Some((k, v)) = a.next_entry::<String, Vec<String>>()? {
            if s.get(&k).is_some() {
                return Err(serde::de::Error::custom(format!(
                    "split `{k}` appears twice"
                )));
            }
            s.splits.push((k, v));
        }
        Ok(s)
    }
}

impl<'de> serde::Deserialize<'de> for Splits {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        d.deserialize_map(SplitsVisitor)
    }
}

impl Serialize for Splits {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.splits.len()))?;
        for (k, v) in &self.splits {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

/// Reads a split file. Ids must be strings, unique within a split (a duplicate is an error
/// naming both positions).
pub fn read_splits(path: impl AsRef<Path>) -> Result<Splits> {
    let path = path.as_ref();
    let s: Splits = serde_json::from_str(&read_text(path)?).map_err(|e| json_err(path, e))?;
    for (name, ids) in &s.splits {
        let mut seen: HashMap<&str, usize> = HashMap::with_capacity(ids.len());
        for (i, id) in ids.iter().enumerate() {
            if let Some(first) = seen.insert(id.as_str(), i) {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "split `{name}`: frame `{id}` is listed twice (entries {first} and {i}, \
                         0-based); ids must be unique"
                    ),
                ));
            }
        }
    }
    Ok(s)
}

/// Writes a split file atomically, byte-compatible with the official one (Python style).
pub fn write_splits(path: impl AsRef<Path>, s: &Splits) -> Result<()> {
    write_py_json(path.as_ref(), s)
}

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

// ---------------------------------------------------------------------------------------------
// KITTI conversion (BEVHeight/CoBEV `scripts/data_converter`)

/// How `rotation_y` (and with it alpha) is produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RyConvention {
    /// The reference converter: ry = −π/2 − rotation ([`crate::frames::ry_bevheight_dair`]);
    /// alpha from the camera-frame heading (corner 3 → 0), remapped into [−π/2, 3π/2). The two
    /// are mutually inconsistent, exactly as in the reference files.
    #[default]
    BevHeight,
    /// ry from [`EgoBox::to_cam`] (heading in the camera's ground-aligned frame), alpha =
    /// [`crate::frames::CamBox::alpha`]: a consistent pair.
    Geometric,
    /// The label converter's pair applied to a physical heading: what `BevHeight` writes here,
    /// and what detections of the physical box convention are exported with
    /// (`cobev_model::head::decode::to_kitti`), so that their headings read like the benchmark's
    /// labels. (The converter's ry ignores the camera's yaw about the ego z axis: a label's ry
    /// differs from the geometric one by that yaw, up to 6° on the synthetic cameras, and
    /// detections must share the quirk to overlap their labels.)
    LabelConverter,
}

/// Options of [`objects_to_kitti`].
#[derive(Debug, Clone, PartialEq)]
pub struct KittiConversion {
    /// Class merge; default preset `dair-kitti`.
    pub class_map: ClassMap,
    pub ry: RyConvention,
    /// Keep types the map does not cover, written `title()`-cased as the reference does
    /// (`TrafficCone` → `Trafficcone`). KITTI evaluators ignore such classes.
    pub keep_unmapped: bool,
}

impl Default for KittiConversion {
    fn default() -> Self {
        KittiConversion {
            class_map: ClassMap::preset("dair-kitti").expect("built-in preset"),
            ry: RyConvention::BevHeight,
            keep_unmapped: true,
        }
    }
}

/// Python's `str.title()` for ASCII: upper-case the first letter of each run of letters,
/// lower-case the rest.
pub fn title_case(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut prev_alpha = false;
    for c in s.chars() {
        if c.is_alphabetic() {
            if prev_alpha {
                out.extend(c.to_lowercase());
            } else {
                out.extend(c.to_uppercase());
            }
            prev_alpha = true;
        } else {
            out.push(c);
            prev_alpha = false;
        }
    }
    out
}

/// The reference's `normalize_angle`: `arctan(tan a)`, plus π where cos a < 0, i.e. a mapped into
/// [−π/2, 3π/2).
pub fn normalize_angle_bevheight(a: f64) -> f64 {
    let t = a.tan().atan();
    if a.cos() < 0.0 {
        t + std::f64::consts::PI
    } else {
        t
    }
}

/// The reference converter's alpha: camera yaw of the heading vector (corner 3 → corner 0 of
/// the box mapped to the camera) minus the viewing angle of the bottom centre, wrapped to
/// (−π, π], then [`normalize_angle_bevheight`].
pub fn alpha_bevheight(b: &EgoBox, ego2cam: &Mat4) -> f64 {
    use std::f64::consts::PI;
    let c = b.corners();
    let (c0, c3) = (
        transform_point(ego2cam, &c[0]),
        transform_point(ego2cam, &c[3]),
    );
    let (dx, dz) = (c0.x - c3.x, c0.z - c3.z);
    let yaw = (-dz).atan2(dx);
    let bc = transform_point(ego2cam, &b.bottom_center());
    let mut alpha = yaw - bc.x.atan2(bc.z);
    if alpha > PI {
        alpha -= 2.0 * PI;
    }
    if alpha <= -PI {
        alpha += 2.0 * PI;
    }
    normalize_angle_bevheight(alpha)
}

/// Converts DAIR objects to KITTI label rows as BEVHeight/CoBEV's converter does: class merge,
/// bottom centre in camera coordinates, dims h w l, truncated = the integer state, occluded =
/// the occluded state, the 2D box unchanged, ry and alpha per [`RyConvention`]; rows with
/// w ≤ 0 are dropped (the reference keeps a line only if its field 9 is > 0).
pub fn objects_to_kitti(
    objs: &[DairObject],
    ego2cam: &Mat4,
    conv: &KittiConversion,
) -> Vec<KittiObject> {
    // `EgoBox::to_cam` reads only cam→ego; K and the image size play no part.
    let calib = CameraCalib {
        k: Matrix3::identity(),
        cam2ego: rigid_inverse(ego2cam),
        image_size: (0, 0),
    };
    let mut out = Vec::with_capacity(objs.len());
    for o in objs {
        let kind = match conv.class_map.get(&o.kind) {
            Some(k) => k.to_string(),
            None if conv.keep_unmapped => title_case(&o.kind),
            None => continue,
        };
        if o.w <= 0.0 {
            continue;
        }
        let b = o.ego_box();
        let bottom = transform_point(ego2cam, &b.bottom_center());
        let (alpha, ry) = match conv.ry {
            RyConvention::BevHeight | RyConvention::LabelConverter => (
                alpha_bevheight(&b, ego2cam),
                crate::frames::ry_bevheight_dair(o.rotation),
            ),
            RyConvention::Geometric => {
                let cb = b.to_cam(&calib);
                (cb.alpha(), cb.ry)
            }
        };
        out.push(KittiObject {
            kind,
            truncated: o.truncated_state as f64,
            occluded: o.occluded_state,
            alpha,
            bbox: o.bbox,
            h: o.h,
            w: o.w,
            l: o.l,
            location: [bottom.x, bottom.y, bottom.z],
            rotation_y: ry,
            score: None,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::{rot_y, rot_z, wrap_angle};

    fn camera() -> CameraCalib {
        let r0 = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let r = rot_z(2f64.to_radians()) * rot_y(12.5f64.to_radians()) * r0;
        CameraCalib {
            k: Matrix3::new(2181.2, 0.0, 958.2, 0.0, 2176.5, 542.8, 0.0, 0.0, 1.0),
            cam2ego: rigid(&r, &Vec3::new(0.3, -0.2, 6.5)),
            image_size: (1920, 1080),
        }
    }

    #[test]
    fn numbers_as_strings_are_parsed() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("l.json");
        std::fs::write(
            &p,
            r#"[{"type": "Car", "truncated_state": "1", "occluded_state": 0, "alpha": "-1.5",
                "2d_box": {"xmin": "10", "ymin": 20.5, "xmax": 30, "ymax": "40"},
                "3d_dimensions": {"h": "1.5", "w": 1.8, "l": "4.2"},
                "3d_location": {"x": "30.1", "y": -2, "z": "0.75"},
                "rotation": "0.25", "world_8_points": [[1, 2, 3]]}]"#,
        )
        .unwrap();
        let o = &read_objects(&p).unwrap()[0];
        assert_eq!(o.truncated_state, 1);
        assert_eq!(o.bbox, [10.0, 20.5, 30.0, 40.0]);
        assert_eq!(o.location, Vec3::new(30.1, -2.0, 0.75));
        assert_eq!(o.rotation, 0.25);
        assert!(o.extra.contains_key("world_8_points"));
        let b = o.ego_box();
        assert_eq!((b.l, b.w, b.h, b.yaw), (4.2, 1.8, 1.5, 0.25));
    }

    #[test]
    fn object_errors_name_index_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("000007.json");
        let good = r#"{"type": "Car", "truncated_state": 0, "occluded_state": 0, "alpha": 0,
            "2d_box": {"xmin": 1, "ymin": 2, "xmax": 3, "ymax": 4},
            "3d_dimensions": {"h": 1, "w": 1, "l": 1}, "3d_location": {"x": 1, "y": 2, "z": 3},
            "rotation": 0}"#;
        for (bad, field) in [
            (
                good.replace(r#""y": 2, "z""#, r#""y": "NaN", "z""#),
                "3d_location.y",
            ),
            (
                good.replace(r#""xmax": 3"#, r#""xmax": "three""#),
                "2d_box.xmax",
            ),
            (
                good.replace(r#""truncated_state": 0"#, r#""truncated_state": 5"#),
                "truncated_state",
            ),
            (good.replace(r#""rotation": 0"#, r#""rot": 0"#), "rotation"),
        ] {
            std::fs::write(&p, format!("[{good}, {bad}]")).unwrap();
            let e = read_objects(&p).unwrap_err().to_string();
            assert!(e.contains("000007.json"), "{e}");
            assert!(e.contains("object 1"), "{e}");
            assert!(e.contains(field), "{field}: {e}");
        }
        std::fs::write(&p, "[{").unwrap();
        let e = read_objects(&p).unwrap_err().to_string();
        assert!(e.contains("000007.json:1"), "{e}");
    }

    #[test]
    fn std_path_keys_are_accepted() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(DATA_INFO);
        std::fs::write(
            &p,
            r#"[{"image_path": "image/000003.jpg", "label_camera_std_path": "label/camera/000003.json",
                 "label_lidar_std_path": "label/virtuallidar/000003.json", "batch_id": "x"}]"#,
        )
        .unwrap();
        let r = &read_data_info(&p).unwrap()[0];
        assert_eq!(r.id(), "000003");
        assert_eq!(
            r.label_camera_path.as_deref(),
            Some("label/camera/000003.json")
        );
        assert_eq!(
            r.label_virtuallidar_path.as_deref(),
            Some("label/virtuallidar/000003.json")
        );
        // The std keys are consumed (the writer emits both spellings); other keys are kept.
        assert_eq!(r.extra.len(), 1);
        assert_eq!(r.extra.get("batch_id"), Some(&Value::from("x")));
        write_data_info(&p, std::slice::from_ref(r)).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains(r#""label_camera_std_path": "label/camera/000003.json""#));
        assert!(text.contains(r#""label_camera_path": "label/camera/000003.json""#));
        assert_eq!(&read_data_info(&p).unwrap()[0], r);
    }

    #[test]
    fn rotation_must_be_orthonormal() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.json");
        std::fs::write(
            &p,
            r#"{"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 2]], "translation": [[0], [0], [0]]}"#,
        )
        .unwrap();
        let e = read_extrinsic(&p).unwrap_err().to_string();
        assert!(e.contains("e.json") && e.contains("rotation"), "{e}");
    }

    #[test]
    fn kitti_conversion_matches_the_reference_formulas() {
        let c = camera();
        let ego2cam = c.ego2cam();
        let obj = DairObject::from_ego_box(
            "Van",
            &EgoBox {
                center: Vec3::new(35.0, 3.0, -1.2),
                l: 4.6,
                w: 1.9,
                h: 1.7,
                yaw: 0.4,
            },
            [100.0, 200.0, 300.0, 400.0],
            0.0,
        );
        let mut cone = obj.clone();
        cone.kind = "TrafficCone".into();
        let mut flat = obj.clone();
        flat.w = 0.0;
        let rows = objects_to_kitti(&[obj.clone(), cone, flat], &ego2cam, &Default::default());
        assert_eq!(rows.len(), 2);
        let r = &rows[0];
        assert_eq!(r.kind, "Car");
        assert_eq!(rows[1].kind, "Trafficcone");
        assert_eq!((r.h, r.w, r.l), (1.7, 1.9, 4.6));
        let bottom = transform_point(&ego2cam, &Vec3::new(35.0, 3.0, -1.2 - 0.85));
        assert!((Vec3::from(r.location) - bottom).norm() < 1e-12);
        assert_eq!(r.rotation_y, -std::f64::consts::FRAC_PI_2 - 0.4);
        assert!(r.alpha >= -std::f64::consts::FRAC_PI_2 && r.alpha < 1.5 * std::f64::consts::PI);
        // The reference alpha is the camera-frame yaw of the heading minus the viewing angle.
        let h = rotation_part(&ego2cam) * obj.ego_box().heading();
        let expect = wrap_angle((-h.z).atan2(h.x) - bottom.x.atan2(bottom.z));
        assert!(wrap_angle(r.alpha - expect).abs() < 1e-12);
        // The geometric convention is self-consistent.
        let conv = KittiConversion {
            ry: RyConvention::Geometric,
            keep_unmapped: false,
            ..Default::default()
        };
        let g = objects_to_kitti(std::slice::from_ref(&obj), &ego2cam, &conv);
        let cb = obj.ego_box().to_cam(&c);
        assert_eq!(g[0].rotation_y, cb.ry);
        assert_eq!(g[0].alpha, cb.alpha());
        assert!(wrap_angle(g[0].rotation_y - (-std::f64::consts::FRAC_PI_2 - 0.4)).abs() < 0.1);
    }

    #[test]
    fn normalize_angle_range() {
        use std::f64::consts::PI;
        for a in [-3.1, -2.0, -1.0, 0.0, 1.0, 1.6, 2.5, 3.1] {
            let n = normalize_angle_bevheight(a);
            assert!((-PI / 2.0..1.5 * PI).contains(&n), "{a} -> {n}");
            assert!(wrap_angle(n - a).abs() < 1e-12);
        }
    }

    #[test]
    fn title_case_like_python() {
        assert_eq!(title_case("TrafficCone"), "Trafficcone");
        assert_eq!(title_case("car"), "Car");
        assert_eq!(title_case("big_vehicle"), "Big_Vehicle");
    }
}
