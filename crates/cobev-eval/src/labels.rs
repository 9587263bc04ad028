//! Evaluation inputs: [`FrameLabels`] (GT and predictions of one frame, in memory) and the
//! folder loader with the python evaluator's file-level rules (see `data-specs/eval-json.md`
//! and `docs/evaluation.md`).
//!
//! Rows are parsed by [`cobev_data::formats::kitti::parse_labels`]; on top of it this module applies
//! what `kitti_common.get_label_anno` does to a whole file:
//! * a file that is empty or whose first line (with its newline) is shorter than 15
//!   characters is an empty frame — whatever follows (warned when something does);
//! * the score column is read only when the first row has 16 fields: otherwise every score is
//!   0 (warned); a later row without a score, where the reference crashes, is an error.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use cobev_data::error::{parse_f64, read_text, DataError};
use cobev_data::formats::kitti::{parse_calib, parse_labels, KittiObject};
use cobev_data::frames::{rigid, GroundPlane, Mat4};
use nalgebra::Matrix3;
use rayon::prelude::*;

use crate::config::IdsFrom;
use crate::error::{EvalError, Result};

/// GT and predictions of one frame, plus the camera data some metrics need.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameLabels {
    /// Frame id (file stem); frames are evaluated in the order given.
    pub id: String,
    pub gt: Vec<KittiObject>,
    /// Predictions; every one needs a score.
    pub pred: Vec<KittiObject>,
    /// Ground plane in camera coordinates (Rope3D `denorm`): needed by the Rope3D similarity
    /// metrics and by the camera-height analysis.
    pub ground: Option<GroundPlane>,
    /// Camera → ego (DAIR-V2X-I virtual LiDAR, or the Rope3D ground frame): needed by the
    /// ego-frame distance measures; camera height falls back to it.
    pub cam2ego: Option<Mat4>,
    /// Raw first value of the calib file (`fx` as written): picks the Rope3D ROI mask.
    pub roi_key: Option<String>,
}

impl FrameLabels {
    /// Camera height above the ground: `|d|/‖n‖` of the denorm, else of the ego z = 0 plane.
    pub fn camera_height(&self) -> Option<f64> {
        if let Some(g) = &self.ground {
            return Some(g.camera_height());
        }
        let c2e = self.cam2ego?;
        let e2c = cobev_data::frames::rigid_inverse(&c2e);
        Some(GroundPlane::from_ego2cam(&e2c).camera_height())
    }
}

/// Which side of the evaluation a label file is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    Gt,
    Pred,
}

/// Length in characters of the first line as python's `readlines()[0]` returns it
/// (universal newlines: `\r\n` and `\r` count as one `\n`).
fn first_line_len(text: &str) -> usize {
    let mut n = 0;
    for ch in text.chars() {
        n += 1;
        if ch == '\n' || ch == '\r' {
            break;
        }
    }
    n
}

/// 1-based line numbers of the non-blank rows, in order (what `parse_labels` returns rows for).
fn row_lines(text: &str) -> Vec<usize> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, _)| i + 1)
        .collect()
}

/// Parses one label file with the evaluator's file-level rules. Warnings (in words a user can
/// act on) are appended to `warnings`.
pub fn parse_label_file(
    text: &str,
    path: &Path,
    kind: FileKind,
    warnings: &mut Vec<String>,
) -> std::result::Result<Vec<KittiObject>, DataError> {
    if text.is_empty() {
        return Ok(Vec::new());
    }
    if first_line_len(text) < 15 {
        if !text.trim().is_empty() {
            warnings.push(format!(
                "{}: first line is shorter than 15 characters, so the file counts as empty \
                 (the reference evaluator's rule); its other lines are ignored",
                path.display()
            ));
        }
        return Ok(Vec::new());
    }
    let mut rows = parse_labels(text, path)?;
    match kind {
        FileKind::Gt => {}
        FileKind::Pred => {
            let lines = row_lines(text);
            if rows.first().is_some_and(|r| r.score.is_none()) {
                warnings.push(format!(
                    "{}: first row has no score column, so every score of the file is 0 (the \
                     reference evaluator's rule)",
                    path.display()
                ));
                for r in &mut rows {
                    r.score = Some(0.0);
                }
            } else if let Some(i) = rows.iter().position(|r| r.score.is_none()) {
                return Err(DataError::parse(
                    path,
                    lines.get(i).copied().unwrap_or(0),
                    "prediction row without score (16th field), while the first row has one",
                ));
            }
        }
    }
    Ok(rows)
}

/// Reads a label file; a missing file is an I/O error naming it.
pub fn read_label_file(
    path: &Path,
    kind: FileKind,
    warnings: &mut Vec<String>,
) -> std::result::Result<Vec<KittiObject>, DataError> {
    parse_label_file(&read_text(path)?, path, kind, warnings)
}

/// Reads a Rope3D `denorm` file as the official tool does: the last line with at least four
/// space-separated values gives `a b c d`.
pub fn read_denorm(path: &Path) -> std::result::Result<GroundPlane, DataError> {
    let text = read_text(path)?;
    let mut found = None;
    for (i, line) in text.lines().enumerate() {
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() > 3 {
            let mut c = [0.0; 4];
            for (k, t) in toks[..4].iter().enumerate() {
                c[k] = parse_f64(t, path, i + 1, ["a", "b", "c", "d"][k])?;
            }
            found = Some((i + 1, c));
        }
    }
    let (line, c) = found.ok_or_else(|| DataError::invalid(path, "no `a b c d` line"))?;
    let g = GroundPlane::from_coeffs(c);
    let n = g.normal.norm();
    if n.is_nan() || n <= 0.0 {
        return Err(DataError::parse(
            path,
            line,
            "ground normal (a, b, c) is zero",
        ));
    }
    Ok(g)
}

/// What a calib file gives the evaluation: cam→ego (from `Tr_velo_to_cam`) and the ROI key.
pub struct CalibInfo {
    pub cam2ego: Option<Mat4>,
    pub roi_key: Option<String>,
}

/// Reads a KITTI calib file (any of the DAIR-V2X-I / Rope3D variants).
pub fn read_calib_info(path: &Path) -> std::result::Result<CalibInfo, DataError> {
    let text = read_text(path)?;
    let calib = parse_calib(&text, path)?;
    // ego → camera = R0_rect · Tr_velo_to_cam (R0_rect is the identity in both exports).
    let cam2ego = calib.tr_velo_to_cam.map(|t| {
        let r: Matrix3<f64> = t.fixed_view::<3, 3>(0, 0).into_owned();
        let tr = t.fixed_view::<3, 1>(0, 3).into_owned();
        let r0 = calib.r0_rect.unwrap_or_else(Matrix3::identity);
        let ego2cam = rigid(&r0, &nalgebra::Vector3::zeros()) * rigid(&r, &tr);
        cobev_data::frames::rigid_inverse(&ego2cam)
    });
    // roi_filter.py: open(calib).readlines()[0].split(' ')[1]
    let roi_key = text
        .lines()
        .next()
        .and_then(|l| l.split(' ').nth(1))
        .map(|s| s.trim_end().to_string());
    Ok(CalibInfo { cam2ego, roi_key })
}

/// The folders of one evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct FolderSpec {
    pub gt: PathBuf,
    pub pred: PathBuf,
    /// `denorm/<id>.txt` per frame (Rope3D).
    pub denorm: Option<PathBuf>,
    /// `calib/<id>.txt` per frame.
    pub calib: Option<PathBuf>,
    pub ids_from: IdsFrom,
}

/// Frames loaded from folders, with the warnings the loading produced.
#[derive(Debug, Clone, Default)]
pub struct LoadedSet {
    pub frames: Vec<FrameLabels>,
    pub warnings: Vec<String>,
}

fn txt_stems(dir: &Path) -> Result<Vec<String>> {
    let rd = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        // Every `*.txt` entry is a frame, whatever it is: a folder, FIFO or looping link
        // under a label's name is then an error naming it when it is read, not a frame
        // silently left out of the metric.
        if let Some(stem) = name.strip_suffix(".txt") {
            out.push(stem.to_string());
        }
    }
    out.sort();
    Ok(out)
}

fn is_six_digit(stem: &str) -> bool {
    stem.len() == 6 && stem.bytes().all(|b| b.is_ascii_digit())
}

fn preview(ids: &[String]) -> String {
    let mut s = ids.iter().take(5).cloned().collect::<Vec<_>>().join(", ");
    if ids.len() > 5 {
        s.push_str(", …");
    }
    s
}

/// Loads GT and prediction folders (and optional denorm/calib folders) in parallel. `progress`
/// is called once per loaded frame (from worker threads).
pub fn load_folders(spec: &FolderSpec, progress: &(dyn Fn() + Sync)) -> Result<LoadedSet> {
    for (what, d) in [("GT", &spec.gt), ("prediction", &spec.pred)] {
        if !d.is_dir() {
            return Err(EvalError::Data(DataError::invalid(
                d,
                format!("{what} folder does not exist or is not a directory"),
            )));
        }
    }
    let mut warnings = Vec::new();
    let gt_ids = txt_stems(&spec.gt)?;
    let pred_ids = txt_stems(&spec.pred)?;
    let pred_set: BTreeSet<&String> = pred_ids.iter().collect();
    let gt_set: BTreeSet<&String> = gt_ids.iter().collect();
    let ids: Vec<String> = match spec.ids_from {
        IdsFrom::Gt => {
            let missing: Vec<String> = gt_ids
                .iter()
                .filter(|i| !pred_set.contains(i))
                .cloned()
                .collect();
            if !missing.is_empty() {
                warnings.push(format!(
                    "{} GT frames have no prediction file in {} and count as frames without \
                     detections: {}",
                    missing.len(),
                    spec.pred.display(),
                    preview(&missing)
                ));
            }
            let orphans: Vec<String> = pred_ids
                .iter()
                .filter(|i| !gt_set.contains(i))
                .cloned()
                .collect();
            if !orphans.is_empty() {
                warnings.push(format!(
                    "{} prediction files have no GT file in {} and are not evaluated: {}",
                    orphans.len(),
                    spec.gt.display(),
                    preview(&orphans)
                ));
            }
            gt_ids.clone()
        }
        IdsFrom::Pred => {
            let (ok, other): (Vec<String>, Vec<String>) =
                pred_ids.iter().cloned().partition(|s| is_six_digit(s));
            if !other.is_empty() {
                warnings.push(format!(
                    "{} prediction files are not named NNNNNN.txt and are skipped, as the \
                     reference's get_label_annos does: {}",
                    other.len(),
                    preview(&other)
                ));
            }
            let unpredicted = gt_ids.iter().filter(|i| !pred_set.contains(i)).count();
            if unpredicted > 0 {
                warnings.push(format!(
                    "ids come from the prediction folder (reference rule): {unpredicted} GT \
                     frames without a prediction file are not evaluated at all"
                ));
            }
            ok
        }
    };
    if ids.is_empty() {
        return Err(EvalError::Missing(format!(
            "no frames to evaluate: no *.txt label files in {}",
            match spec.ids_from {
                IdsFrom::Gt => spec.gt.display(),
                IdsFrom::Pred => spec.pred.display(),
            }
        )));
    }
    let loaded: Vec<Result<(FrameLabels, Vec<String>)>> = ids
        .par_iter()
        .map(|id| {
            let mut w = Vec::new();
            let gt_path = spec.gt.join(format!("{id}.txt"));
            let pred_path = spec.pred.join(format!("{id}.txt"));
            let gt = read_label_file(&gt_path, FileKind::Gt, &mut w)?;
            let pred = if pred_set.contains(id) {
                read_label_file(&pred_path, FileKind::Pred, &mut w)?
            } else {
                Vec::new()
            };
            let ground = match &spec.denorm {
                Some(d) => Some(read_denorm(&d.join(format!("{id}.txt")))?),
                None => None,
            };
            let (mut cam2ego, roi_key) = match &spec.calib {
                Some(d) => {
                    let c = read_calib_info(&d.join(format!("{id}.txt")))?;
                    (c.cam2ego, c.roi_key)
                }
                None => (None, None),
            };
            if cam2ego.is_none() {
                cam2ego = ground.as_ref().map(GroundPlane::cam2ego);
            }
            progress();
            Ok((
                FrameLabels {
                    id: id.clone(),
                    gt,
                    pred,
                    ground,
                    cam2ego,
                    roi_key,
                },
                w,
            ))
        })
        .collect();
    let mut frames = Vec::with_capacity(loaded.len());
    for r in loaded {
        let (f, w) = r?;
        warnings.extend(w);
        frames.push(f);
    }
    Ok(LoadedSet { frames, warnings })
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROW: &str =
        "Car 0.00 0 0.04 833.99 177.65 939.44 221.78 1.54 1.80 3.98 -2.80 -12.36 81.04 0.01";

    #[test]
    fn first_line_rule() {
        let p = Path::new("f.txt");
        let mut w = Vec::new();
        assert!(parse_label_file("", p, FileKind::Gt, &mut w)
            .unwrap()
            .is_empty());
        assert!(w.is_empty());
        // 14 characters + newline = 15: not empty (the newline counts, as in readlines()).
        let text = format!("Car 1 2 3 4 5\n{ROW}\n");
        assert_eq!(first_line_len(&text), 14);
        let text = format!("\n{ROW}\n");
        assert!(parse_label_file(&text, p, FileKind::Gt, &mut w)
            .unwrap()
            .is_empty());
        assert_eq!(w.len(), 1);
        let text = format!("{ROW}\n{ROW}\n");
        assert_eq!(
            parse_label_file(&text, p, FileKind::Gt, &mut w)
                .unwrap()
                .len(),
            2
        );
        assert_eq!(first_line_len("abc\r\nxyz"), 4);
    }

    #[test]
    fn score_column_rules() {
        let p = Path::new("p.txt");
        let mut w = Vec::new();
        let text = format!("{ROW}\n{ROW} 0.9\n");
        let rows = parse_label_file(&text, p, FileKind::Pred, &mut w).unwrap();
        assert!(rows.iter().all(|r| r.score == Some(0.0)));
        assert_eq!(w.len(), 1);
        let text = format!("{ROW} 0.9\n\n{ROW}\n");
        let e = parse_label_file(&text, p, FileKind::Pred, &mut w).unwrap_err();
        assert!(e.to_string().starts_with("p.txt:3"), "{e}");
        let e = parse_label_file(&format!("{ROW} nan\n"), p, FileKind::Pred, &mut w).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
        let e = parse_label_file("Car 0 0 1 2 3 4 5 6 7 8 9 10\n", p, FileKind::Pred, &mut w)
            .unwrap_err();
        assert!(e.to_string().contains("p.txt:1"), "{e}");
    }
}
