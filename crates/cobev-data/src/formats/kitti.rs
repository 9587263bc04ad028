//! KITTI-format object labels (`label_2/*.txt`) and calibration files (`calib/*.txt`), as the
//! DAIR-V2X-I and Rope3D KITTI exports and every monocular benchmark evaluator use them.
//!
//! Label rows have 15 space-separated fields (16 with a detection score):
//! `type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry [score]`, with (x, y, z) the
//! bottom centre of the box in camera coordinates. Numbers are kept as `f64`; writing with
//! [`Precision::Shortest`] prints the shortest string that parses back to the same `f64`, so a
//! write/read round trip is exact. See `data-specs/kitti.md`.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Matrix3, Matrix3x4};

use crate::error::{parse_f64, read_text, write_atomic, DataError, Result};
use crate::frames::CamBox;

/// One row of a KITTI label file.
#[derive(Debug, Clone, PartialEq)]
pub struct KittiObject {
    /// Class name exactly as written (`Car`, `car`, `DontCare`, `trafficcone`, …).
    pub kind: String,
    /// KITTI: fraction in [0, 1]. DAIR-V2X-I and Rope3D exports write the integer state 0/1/2.
    pub truncated: f64,
    /// 0 visible, 1 partly, 2 largely occluded, 3 unknown.
    pub occluded: i32,
    /// Observation angle in radians.
    pub alpha: f64,
    /// 2D box (x1, y1, x2, y2) in pixels.
    pub bbox: [f64; 4],
    /// Height, width, length in metres (file order h w l).
    pub h: f64,
    pub w: f64,
    pub l: f64,
    /// Bottom centre (x, y, z) in camera coordinates, metres.
    pub location: [f64; 3],
    /// Rotation about the camera y axis, radians.
    pub rotation_y: f64,
    /// Detection score (16th field); `None` for ground truth.
    pub score: Option<f64>,
}

impl KittiObject {
    /// Rope3D (and some exports) keep rows whose 3D fields are all zero: the object was only
    /// annotated in 2D. Such rows are never 3D boxes.
    pub fn is_2d_only(&self) -> bool {
        crate::policy::is_2d_only([self.h, self.w, self.l], self.location)
    }

    pub fn is_dontcare(&self) -> bool {
        self.kind == "DontCare"
    }

    /// The 3D box of the row, or `None` for a 2D-only row.
    pub fn cam_box(&self) -> Option<CamBox> {
        if self.is_2d_only() {
            return None;
        }
        Some(CamBox {
            bottom: self.location.into(),
            h: self.h,
            w: self.w,
            l: self.l,
            ry: self.rotation_y,
        })
    }

    pub fn bbox_height(&self) -> f64 {
        self.bbox[3] - self.bbox[1]
    }
}

/// How numbers are printed by the writers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// Shortest representation that parses back to the identical `f64` (exact round trip).
    #[default]
    Shortest,
    /// A fixed number of decimals (the reference `result2kitti` writes 4).
    Decimals(usize),
}

fn push_num(out: &mut String, v: f64, p: Precision) {
    match p {
        Precision::Shortest => write!(out, "{v}").unwrap(),
        Precision::Decimals(d) => write!(out, "{v:.d$}").unwrap(),
    }
}

/// Parses label text. `path` is only used in error messages. Empty lines are skipped; any other
/// row must have 15 or 16 fields.
pub fn parse_labels(text: &str, path: &Path) -> Result<Vec<KittiObject>> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let toks: Vec<&str> = raw.split_whitespace().collect();
        if toks.is_empty() {
            continue;
        }
        if toks.len() != 15 && toks.len() != 16 {
            return Err(DataError::parse(
                path,
                line,
                format!(
                    "expected 15 fields (16 with score), found {}: `{}`",
                    toks.len(),
                    raw.trim()
                ),
            ));
        }
        let f = |k: usize, name: &str| parse_f64(toks[k], path, line, name);
        let occluded_f = f(2, "occluded")?;
        if occluded_f.fract() != 0.0 {
            return Err(DataError::parse(
                path,
                line,
                format!("field `occluded`: `{}` is not an integer", toks[2]),
            ));
        }
        let score = if toks.len() == 16 {
            Some(f(15, "score")?)
        } else {
            None
        };
        let o = KittiObject {
            kind: toks[0].to_string(),
            truncated: f(1, "truncated")?,
            occluded: occluded_f as i32,
            alpha: f(3, "alpha")?,
            bbox: [f(4, "x1")?, f(5, "y1")?, f(6, "x2")?, f(7, "y2")?],
            h: f(8, "h")?,
            w: f(9, "w")?,
            l: f(10, "l")?,
            location: [f(11, "x")?, f(12, "y")?, f(13, "z")?],
            rotation_y: f(14, "ry")?,
            score,
        };
        check_object(&o).map_err(|e| DataError::parse(path, line, e))?;
        out.push(o);
    }
    Ok(out)
}

impl KittiObject {
    /// KITTI's placeholder of rows without a 3D box (DontCare): h w l = −1 and x y z = −1000.
    pub fn is_placeholder_3d(&self) -> bool {
        self.h == -1.0 && self.w == -1.0 && self.l == -1.0 && self.location == [-1000.0; 3]
    }
}

/// The input policy of a label row (data-specs/README.md): plausible dimensions, location,
/// angles and 2D box; the placeholder 3D fields of DontCare rows are accepted as written.
fn check_object(o: &KittiObject) -> std::result::Result<(), String> {
    if !o.is_placeholder_3d() {
        let dims = if o.score.is_some() {
            crate::policy::PRED_DIM_RANGE_M
        } else {
            crate::policy::BOX_DIM_RANGE_M
        };
        crate::policy::check_box_in(
            dims,
            [("h", o.h), ("w", o.w), ("l", o.l)],
            [
                ("x", o.location[0]),
                ("y", o.location[1]),
                ("z", o.location[2]),
            ],
            &[],
        )?;
    }
    if o.score.is_none() && !o.is_placeholder_3d() {
        crate::policy::check_ground_truth_extent(
            (!o.is_2d_only()).then_some([("h", o.h), ("w", o.w), ("l", o.l)]),
            [
                ("x1", o.bbox[0]),
                ("y1", o.bbox[1]),
                ("x2", o.bbox[2]),
                ("y2", o.bbox[3]),
            ],
        )?;
    }
    crate::policy::check_angles(&[("alpha", o.alpha), ("ry", o.rotation_y)])?;
    crate::policy::check_pixels(&[
        ("x1", o.bbox[0]),
        ("y1", o.bbox[1]),
        ("x2", o.bbox[2]),
        ("y2", o.bbox[3]),
    ])
}

/// Reads a label file.
pub fn read_labels(path: impl AsRef<Path>) -> Result<Vec<KittiObject>> {
    let path = path.as_ref();
    parse_labels(&read_text(path)?, path)
}

/// Formats label rows. Integers of the `truncated` field are printed without decimals when
/// they are integral under [`Precision::Shortest`], which matches the exports.
pub fn format_labels(objs: &[KittiObject], p: Precision) -> String {
    let mut s = String::new();
    for o in objs {
        s.push_str(&o.kind);
        s.push(' ');
        push_num(&mut s, o.truncated, p);
        write!(s, " {}", o.occluded).unwrap();
        let nums = [
            o.alpha,
            o.bbox[0],
            o.bbox[1],
            o.bbox[2],
            o.bbox[3],
            o.h,
            o.w,
            o.l,
            o.location[0],
            o.location[1],
            o.location[2],
            o.rotation_y,
        ];
        for v in nums.into_iter().chain(o.score) {
            s.push(' ');
            push_num(&mut s, v, p);
        }
        s.push('\n');
    }
    s
}

/// Writes a label file atomically.
pub fn write_labels(path: impl AsRef<Path>, objs: &[KittiObject], p: Precision) -> Result<()> {
    write_atomic(path, format_labels(objs, p).as_bytes())
}

/// A KITTI calibration file: `key: v1 … vn` per line.
///
/// DAIR-V2X-I exports have P0..P3, R0_rect, Tr_velo_to_cam and Tr_imu_to_velo; Rope3D calib
/// files have only P2. Keys the crate does not know are kept in `extra` so they survive a round
/// trip.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct KittiCalib {
    pub p: [Option<Matrix3x4<f64>>; 4],
    pub r0_rect: Option<Matrix3<f64>>,
    pub tr_velo_to_cam: Option<Matrix3x4<f64>>,
    pub tr_imu_to_velo: Option<Matrix3x4<f64>>,
    pub extra: Vec<(String, Vec<f64>)>,
}

impl KittiCalib {
    /// The intrinsic matrix K = P2[:, :3], as every roadside pipeline takes it.
    pub fn k(&self) -> Option<Matrix3<f64>> {
        self.p[2].map(|p| p.fixed_view::<3, 3>(0, 0).into_owned())
    }
}

fn mat3x4(v: &[f64]) -> Matrix3x4<f64> {
    Matrix3x4::from_row_slice(v)
}

/// Parses calibration text. `path` is only used in error messages.
pub fn parse_calib(text: &str, path: &Path) -> Result<KittiCalib> {
    let mut c = KittiCalib::default();
    let mut seen: Vec<(String, usize)> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let raw = raw.trim();
        if raw.is_empty() {
            continue;
        }
        let (key, rest) = raw.split_once(':').ok_or_else(|| {
            DataError::parse(path, line, format!("expected `key: values`, found `{raw}`"))
        })?;
        let key = key.trim();
        // Two values for one key: which one a tool takes is arbitrary.
        if let Some((_, first)) = seen.iter().find(|(k, _)| k == key) {
            return Err(DataError::parse(
                path,
                line,
                format!("`{key}` is given twice (first on line {first})"),
            ));
        }
        seen.push((key.to_string(), line));
        let vals = rest
            .split_whitespace()
            .enumerate()
            .map(|(k, t)| parse_f64(t, path, line, &format!("{key}[{k}]")))
            .collect::<Result<Vec<f64>>>()?;
        let need = |n: usize| -> Result<()> {
            if vals.len() == n {
                Ok(())
            } else {
                Err(DataError::parse(
                    path,
                    line,
                    format!("`{key}` needs {n} values, found {}", vals.len()),
                ))
            }
        };
        match key {
            "P0" | "P1" | "P2" | "P3" => {
                need(12)?;
                let idx = (key.as_bytes()[1] - b'0') as usize;
                let m = mat3x4(&vals);
                if idx == 2 {
                    // K = P2[:, :3] is what every tool uses: it must be a usable camera.
                    crate::policy::check_intrinsics(&m.fixed_view::<3, 3>(0, 0).into_owned(), None)
                        .map_err(|e| DataError::parse(path, line, format!("`P2`: {e}")))?;
                }
                c.p[idx] = Some(m);
            }
            "R0_rect" | "R_rect" => {
                need(9)?;
                let r = Matrix3::from_row_slice(&vals);
                crate::policy::check_rotation(&r)
                    .map_err(|e| DataError::parse(path, line, format!("`{key}`: {e}")))?;
                c.r0_rect = Some(r);
            }
            "Tr_velo_to_cam" => {
                need(12)?;
                let m = mat3x4(&vals);
                crate::policy::check_rigid(
                    &m.fixed_view::<3, 3>(0, 0).into_owned(),
                    &m.column(3).into_owned(),
                )
                .map_err(|e| DataError::parse(path, line, format!("`Tr_velo_to_cam`: {e}")))?;
                c.tr_velo_to_cam = Some(m);
            }
            "Tr_imu_to_velo" => {
                need(12)?;
                c.tr_imu_to_velo = Some(mat3x4(&vals));
            }
            _ => c.extra.push((key.to_string(), vals)),
        }
    }
    if c.p.iter().all(Option::is_none) {
        return Err(DataError::invalid(
            path,
            "no projection matrix (P0..P3) found",
        ));
    }
    Ok(c)
}

pub fn read_calib(path: impl AsRef<Path>) -> Result<KittiCalib> {
    let path = path.as_ref();
    parse_calib(&read_text(path)?, path)
}

fn push_row(s: &mut String, key: &str, vals: impl IntoIterator<Item = f64>, p: Precision) {
    s.push_str(key);
    s.push(':');
    for v in vals {
        s.push(' ');
        push_num(s, v, p);
    }
    s.push('\n');
}

fn row_major<const R: usize, const C: usize>(
    m: &nalgebra::SMatrix<f64, R, C>,
) -> impl Iterator<Item = f64> + '_ {
    (0..R).flat_map(move |r| (0..C).map(move |c| m[(r, c)]))
}

/// Formats calibration text in the standard key order (present keys only, `extra` last).
pub fn format_calib(c: &KittiCalib, p: Precision) -> String {
    let mut s = String::new();
    for (i, m) in c.p.iter().enumerate() {
        if let Some(m) = m {
            push_row(&mut s, &format!("P{i}"), row_major(m), p);
        }
    }
    if let Some(m) = &c.r0_rect {
        push_row(&mut s, "R0_rect", row_major(m), p);
    }
    if let Some(m) = &c.tr_velo_to_cam {
        push_row(&mut s, "Tr_velo_to_cam", row_major(m), p);
    }
    if let Some(m) = &c.tr_imu_to_velo {
        push_row(&mut s, "Tr_imu_to_velo", row_major(m), p);
    }
    for (k, v) in &c.extra {
        push_row(&mut s, k, v.iter().copied(), p);
    }
    s
}

pub fn write_calib(path: impl AsRef<Path>, c: &KittiCalib, p: Precision) -> Result<()> {
    write_atomic(path, format_calib(c, p).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROW: &str = "car 0 0 4.6186385288763105 970.65387 592.088684 1233.723389 874.641296 1.050537 1.840151 4.396938 1.04055703866 1.88766092789 23.8994780405 4.66214995109";

    #[test]
    fn parses_rope3d_row() {
        let o = &parse_labels(ROW, Path::new("x.txt")).unwrap()[0];
        assert_eq!(o.kind, "car");
        assert_eq!(o.occluded, 0);
        assert_eq!(o.location, [1.04055703866, 1.88766092789, 23.8994780405]);
        assert_eq!(o.score, None);
        assert!(!o.is_2d_only());
    }

    #[test]
    fn shortest_round_trip_is_exact() {
        let mut objs = parse_labels(ROW, Path::new("x.txt")).unwrap();
        objs[0].score = Some(0.123456789012345);
        let text = format_labels(&objs, Precision::Shortest);
        let back = parse_labels(&text, Path::new("x.txt")).unwrap();
        assert_eq!(objs, back);
    }

    #[test]
    fn decimals_round_trip_to_printed_precision() {
        let objs = parse_labels(ROW, Path::new("x.txt")).unwrap();
        let text = format_labels(&objs, Precision::Decimals(4));
        let back = parse_labels(&text, Path::new("x.txt")).unwrap();
        assert_eq!(format_labels(&back, Precision::Decimals(4)), text);
        assert!((back[0].alpha - 4.6186).abs() < 1e-12);
    }

    #[test]
    fn bad_rows_name_file_and_line() {
        let text = format!("{ROW}\ncar 0 0 1 2 3\n");
        let e = parse_labels(&text, Path::new("lab/000001.txt")).unwrap_err();
        assert_eq!(
            e.to_string().split(": ").next().unwrap(),
            "lab/000001.txt:2"
        );
        let e = parse_labels(&ROW.replace("970.65387", "abc"), Path::new("f.txt")).unwrap_err();
        assert!(e.to_string().contains("f.txt:1"), "{e}");
        assert!(e.to_string().contains("x1"), "{e}");
        let e = parse_labels(&ROW.replace("970.65387", "nan"), Path::new("f.txt")).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
    }

    #[test]
    fn calib_round_trip() {
        let text = "P2: 2763.176803 0.000000 970.573255 0 0.000000 2946.604873 550.709977 0 0.000000 0.000000 1.000000 0";
        let c = parse_calib(text, Path::new("c.txt")).unwrap();
        let k = c.k().unwrap();
        assert_eq!(k[(0, 0)], 2763.176803);
        assert_eq!(k[(1, 2)], 550.709977);
        assert!(c.p[0].is_none());
        let back = parse_calib(&format_calib(&c, Precision::Shortest), Path::new("c.txt")).unwrap();
        assert_eq!(back, c);
        let e = parse_calib("P2: 1 2 3", Path::new("c.txt")).unwrap_err();
        assert!(e.to_string().contains("c.txt:1"), "{e}");
        let e = parse_calib("P2: 1 2 3 4 5 6 7 8 9 10 11 NaN", Path::new("c.txt")).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
    }
}
