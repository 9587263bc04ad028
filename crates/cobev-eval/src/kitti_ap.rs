//! The KITTI object-detection AP protocol exactly as `kitti_eval` (BEVHeight/CoBEV
//! `evaluators/kitti_utils/eval.py`, the evaluator of the DAIR-V2X-I and Rope3D monocular
//! benchmarks) computes it: `clean_data`, the two matching passes of
//! `compute_statistics_jit`, `get_thresholds`, the 41-point precision curve and R40/R11.
//!
//! What is replicated (each is tested against `tests/fixtures/reference/kitti-eval`):
//! * difficulty flags: a GT of the class is ignored when occluded > max, truncated > max or
//!   2D height ≤ min; neighbour types (Van for Car, Person_sitting for Pedestrian) are
//!   ignored; a detection shorter than the min height is ignored **whatever its class**, and
//!   other-class detections are dropped;
//! * pass 1 (score thresholds): each GT in file order takes the unassigned detection with the
//!   highest score among those with overlap > thr;
//! * PR pass: each GT takes the highest-overlap valid detection, an ignored one only if no
//!   valid one qualifies; a valid GT matched by an ignored detection or an ignored GT matched
//!   by anything is neither TP, FP nor FN;
//! * DontCare regions remove FPs only in the bbox metric (intersection / detection area > thr);
//! * `get_thresholds`' small-sample behaviour (each TP adds at most one sample point);
//! * precision made monotone by a max over higher indices (NaN propagates as in numpy);
//! * AOS from the bbox pass, `(1 + cos Δα)/2` summed over TPs, divided by TP + FP.
//!
//! The only intended difference is the rotated IoU, which is exact here (see [`crate::iou`]).

use cobev_data::formats::kitti::KittiObject;
use rayon::prelude::*;

use crate::config::{ApMetric, Difficulty, EvalConfig, Metric};
use crate::error::{EvalError, Result};
use crate::iou::{bev_and_3d_iou, image_box_overlap, Box3d};
use crate::labels::FrameLabels;

/// Number of points of the precision curve (`N_SAMPLE_PTS`).
pub const N_SAMPLE_PTS: usize = 41;

/// `NO_DETECTION` of the reference: pass 1 compares scores against it.
const NO_DETECTION: f64 = -10_000_000.0;

/// One frame reduced to what the protocol needs, with its three overlap matrices computed once.
#[derive(Debug, Clone)]
pub struct PreparedFrame {
    pub(crate) ng: usize,
    pub(crate) nd: usize,
    /// Index of the evaluated class the GT type equals (case-insensitive), or −1.
    pub(crate) gt_cls: Vec<i16>,
    /// Bit c: the GT type is a neighbour of class c.
    pub(crate) gt_neigh: Vec<u64>,
    pub(crate) gt_height: Vec<f64>,
    pub(crate) gt_occ: Vec<i32>,
    pub(crate) gt_trunc: Vec<f64>,
    pub(crate) gt_alpha: Vec<f64>,
    pub(crate) dt_cls: Vec<i16>,
    pub(crate) dt_height: Vec<f64>,
    pub(crate) dt_alpha: Vec<f64>,
    pub(crate) dt_score: Vec<f64>,
    pub(crate) n_dc: usize,
    /// Overlaps `[metric][dt * ng + gt]`, as `calculate_iou_partly(dt, gt, metric)`.
    pub(crate) ov: [Vec<f64>; 3],
    /// `image_box_overlap(dt, dontcare, criterion 0)`, `[dt * n_dc + k]`.
    pub(crate) dt_dc: Vec<f64>,
}

pub(crate) fn check_finite(frame: &str, side: &str, i: usize, o: &KittiObject) -> Result<()> {
    let vals = [
        ("truncated", o.truncated),
        ("alpha", o.alpha),
        ("x1", o.bbox[0]),
        ("y1", o.bbox[1]),
        ("x2", o.bbox[2]),
        ("y2", o.bbox[3]),
        ("h", o.h),
        ("w", o.w),
        ("l", o.l),
        ("x", o.location[0]),
        ("y", o.location[1]),
        ("z", o.location[2]),
        ("ry", o.rotation_y),
    ];
    for (name, v) in vals {
        if !v.is_finite() {
            return Err(EvalError::input(
                frame,
                format!("{side} object {i} (`{}`): field `{name}` is {v}", o.kind),
            ));
        }
    }
    Ok(())
}

/// The case-folded names the preparation compares against.
#[derive(Debug, Clone)]
pub(crate) struct ClassNames {
    classes_lc: Vec<String>,
    /// Per class, the lower-cased neighbour GT types.
    neighbours_lc: Vec<Vec<String>>,
    dontcare: String,
    map: Option<cobev_data::classes::ClassMap>,
    round_f32: bool,
}

impl ClassNames {
    pub(crate) fn new(cfg: &EvalConfig) -> Result<Self> {
        if cfg.classes.len() > 64 {
            return Err(EvalError::config(
                "classes",
                "at most 64 classes are supported",
            ));
        }
        let map = match &cfg.class_map {
            Some(spec) => Some(
                cobev_data::classes::ClassMap::load(spec)
                    .map_err(|e| EvalError::config("class_map", e.to_string()))?,
            ),
            None => None,
        };
        Ok(ClassNames {
            classes_lc: cfg.classes.iter().map(|c| c.to_lowercase()).collect(),
            neighbours_lc: cfg
                .classes
                .iter()
                .map(|c| {
                    cfg.neighbours
                        .get(c)
                        .map(|v| v.iter().map(|n| n.to_lowercase()).collect())
                        .unwrap_or_default()
                })
                .collect(),
            dontcare: cfg.dontcare.clone(),
            map,
            round_f32: cfg.rotated_iou_input == crate::config::IouInput::F32,
        })
    }

    /// The type after the optional class map (names without an entry are kept).
    pub(crate) fn mapped<'a>(&'a self, raw: &'a str) -> &'a str {
        match &self.map {
            Some(m) => m.get(raw).unwrap_or(raw),
            None => raw,
        }
    }

    fn class_of(&self, name: &str) -> i16 {
        let lc = name.to_lowercase();
        self.classes_lc
            .iter()
            .position(|c| *c == lc)
            .map_or(-1, |i| i as i16)
    }

    fn neighbour_mask(&self, name: &str) -> u64 {
        let lc = name.to_lowercase();
        let mut m = 0u64;
        for (c, ns) in self.neighbours_lc.iter().enumerate() {
            if ns.contains(&lc) {
                m |= 1 << c;
            }
        }
        m
    }
}

impl PreparedFrame {
    pub(crate) fn new(f: &FrameLabels, names: &ClassNames) -> Result<Self> {
        for (i, o) in f.gt.iter().enumerate() {
            check_finite(&f.id, "GT", i, o)?;
        }
        let mut dt_score = Vec::with_capacity(f.pred.len());
        for (i, o) in f.pred.iter().enumerate() {
            check_finite(&f.id, "prediction", i, o)?;
            match o.score {
                Some(s) if s.is_finite() => dt_score.push(s),
                Some(s) => {
                    return Err(EvalError::input(
                        &f.id,
                        format!("prediction object {i} (`{}`): score is {s}", o.kind),
                    ))
                }
                None => {
                    return Err(EvalError::input(
                        &f.id,
                        format!("prediction object {i} (`{}`) has no score", o.kind),
                    ))
                }
            }
        }
        let (ng, nd) = (f.gt.len(), f.pred.len());
        let gt_names: Vec<&str> = f.gt.iter().map(|o| names.mapped(&o.kind)).collect();
        let dt_names: Vec<&str> = f.pred.iter().map(|o| names.mapped(&o.kind)).collect();
        let dc: Vec<usize> = (0..ng).filter(|&i| gt_names[i] == names.dontcare).collect();

        let mut ov = [vec![0.0; nd * ng], vec![0.0; nd * ng], vec![0.0; nd * ng]];
        let r = names.round_f32;
        let gt_boxes: Vec<Box3d> = f.gt.iter().map(|o| Box3d::new(&cam_box(o), r)).collect();
        let dt_boxes: Vec<Box3d> = f.pred.iter().map(|o| Box3d::new(&cam_box(o), r)).collect();
        for (j, (db, dp)) in dt_boxes.iter().zip(&f.pred).enumerate() {
            for (i, (gb, gp)) in gt_boxes.iter().zip(&f.gt).enumerate() {
                let k = j * ng + i;
                ov[0][k] = image_box_overlap(&dp.bbox, &gp.bbox, -1);
                let (bev, d3) = bev_and_3d_iou(db, gb);
                ov[1][k] = bev;
                ov[2][k] = d3;
            }
        }
        let mut dt_dc = vec![0.0; nd * dc.len()];
        for j in 0..nd {
            for (k, &g) in dc.iter().enumerate() {
                dt_dc[j * dc.len() + k] = image_box_overlap(&f.pred[j].bbox, &f.gt[g].bbox, 0);
            }
        }
        Ok(PreparedFrame {
            ng,
            nd,
            gt_cls: gt_names.iter().map(|n| names.class_of(n)).collect(),
            gt_neigh: gt_names.iter().map(|n| names.neighbour_mask(n)).collect(),
            gt_height: f.gt.iter().map(|o| o.bbox[3] - o.bbox[1]).collect(),
            gt_occ: f.gt.iter().map(|o| o.occluded).collect(),
            gt_trunc: f.gt.iter().map(|o| o.truncated).collect(),
            gt_alpha: f.gt.iter().map(|o| o.alpha).collect(),
            dt_cls: dt_names.iter().map(|n| names.class_of(n)).collect(),
            dt_height: f
                .pred
                .iter()
                .map(|o| (o.bbox[3] - o.bbox[1]).abs())
                .collect(),
            dt_alpha: f.pred.iter().map(|o| o.alpha).collect(),
            dt_score,
            n_dc: dc.len(),
            ov,
            dt_dc,
        })
    }

    /// Overlap of detection `j` with GT `i` for a metric.
    pub fn overlap(&self, m: Metric, j: usize, i: usize) -> f64 {
        self.ov[m.index()][j * self.ng + i]
    }

    pub fn num_gt(&self) -> usize {
        self.ng
    }

    pub fn num_pred(&self) -> usize {
        self.nd
    }
}

/// The box of a label row as the reference reads it (2D-only rows are zero-size boxes).
fn cam_box(o: &KittiObject) -> cobev_data::frames::CamBox {
    cobev_data::frames::CamBox {
        bottom: o.location.into(),
        h: o.h,
        w: o.w,
        l: o.l,
        ry: o.rotation_y,
    }
}

/// Prepares frames in parallel (overlaps are the expensive part).
pub fn prepare_frames(frames: &[FrameLabels], cfg: &EvalConfig) -> Result<Vec<PreparedFrame>> {
    let names = ClassNames::new(cfg)?;
    frames
        .par_iter()
        .map(|f| PreparedFrame::new(f, &names))
        .collect()
}

/// Restricts a frame's objects for the binned analyses: a GT outside the scope is ignored
/// (never missed), a prediction outside it is dropped.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameScope {
    pub gt: Vec<bool>,
    pub dt: Vec<bool>,
}

/// The flags of one frame for one (class, difficulty): the objects that take part (flag ≠ −1),
/// in file order, with their flag (0 valid, 1 ignored).
#[derive(Debug, Clone, Default)]
struct Flags {
    gt: Vec<(u32, i8)>,
    dt: Vec<(u32, i8)>,
    num_valid_gt: usize,
    /// Scores of `dt`, descending (to count the detections above a threshold).
    dt_scores_desc: Vec<f64>,
}

/// Evaluation-wide counts of one (class, difficulty), as `_prepare_data` sees them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Counts {
    pub num_valid_gt: usize,
    pub num_ignored_gt: usize,
    pub num_valid_dt: usize,
    pub num_ignored_dt: usize,
    pub num_dontcare: usize,
}

fn clean_data(
    f: &PreparedFrame,
    c: usize,
    d: &Difficulty,
    scope: Option<&FrameScope>,
    out: &mut Flags,
) {
    out.gt.clear();
    out.dt.clear();
    out.num_valid_gt = 0;
    out.dt_scores_desc.clear();
    for i in 0..f.ng {
        let valid_class = if f.gt_cls[i] == c as i16 {
            1
        } else if f.gt_neigh[i] & (1 << c) != 0 {
            0
        } else {
            -1
        };
        let ignore = f.gt_occ[i] > d.max_occlusion
            || f.gt_trunc[i] > d.max_truncation
            || f.gt_height[i] <= d.min_height;
        let mut flag = if valid_class == 1 && !ignore {
            0
        } else if valid_class == 0 || (ignore && valid_class == 1) {
            1
        } else {
            -1
        };
        if flag == 0 && scope.is_some_and(|s| !s.gt[i]) {
            flag = 1;
        }
        if flag == 0 {
            out.num_valid_gt += 1;
        }
        if flag != -1 {
            out.gt.push((i as u32, flag));
        }
    }
    for j in 0..f.nd {
        let valid_class = f.dt_cls[j] == c as i16;
        let mut flag = if f.dt_height[j] < d.min_height {
            1
        } else if valid_class {
            0
        } else {
            -1
        };
        if scope.is_some_and(|s| !s.dt[j]) {
            flag = -1;
        }
        if flag != -1 {
            out.dt.push((j as u32, flag));
        }
    }
    out.dt_scores_desc.clear();
    out.dt_scores_desc
        .extend(out.dt.iter().map(|&(j, _)| f.dt_score[j as usize]));
    out.dt_scores_desc.sort_unstable_by(|a, b| b.total_cmp(a));
}

/// TP/FP/FN and the AOS similarity of one frame (`compute_statistics_jit`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Stats {
    tp: u64,
    fp: u64,
    fn_: u64,
    /// −1 when the frame has neither TP nor FP (then it is not added), as in the reference.
    similarity: f64,
}

/// For one frame: per participating GT (in order), the participating detections with
/// overlap > min_overlap as (index into `Flags::dt`, overlap), in detection order.
#[derive(Clone, Copy)]
struct FrameCands<'a> {
    /// End (exclusive) of each GT's run in `items`.
    ends: &'a [u32],
    items: &'a [(u32, f64)],
}

/// The candidate lists of every frame of a task, flat.
#[derive(Default)]
struct Candidates {
    ends: Vec<u32>,
    items: Vec<(u32, f64)>,
    /// Per frame: (start in `ends`, start in `items`).
    frame_start: Vec<(usize, usize)>,
}

impl Candidates {
    fn build(
        frames: &[PreparedFrame],
        subset: &[usize],
        flags: &[Flags],
        metric: Metric,
        min_overlap: f64,
    ) -> Self {
        let mut c = Candidates::default();
        for (k, &fi) in subset.iter().enumerate() {
            let f = &frames[fi];
            let fl = &flags[k];
            let ov = &f.ov[metric.index()];
            let base = c.items.len();
            c.frame_start.push((c.ends.len(), base));
            for &(gi, _) in &fl.gt {
                for (jj, &(dj, _)) in fl.dt.iter().enumerate() {
                    let o = ov[dj as usize * f.ng + gi as usize];
                    if o > min_overlap {
                        c.items.push((jj as u32, o));
                    }
                }
                c.ends.push((c.items.len() - base) as u32);
            }
        }
        c
    }

    fn frame(&self, k: usize, n_gt: usize) -> FrameCands<'_> {
        let (e, i) = self.frame_start[k];
        FrameCands {
            ends: &self.ends[e..e + n_gt],
            items: &self.items[i..],
        }
    }
}

/// Per-detection state during one `compute_statistics` call.
const FREE: u8 = 0;
const ASSIGNED: u8 = 1;
/// Score below the PR pass's threshold (`ignored_threshold`).
const BELOW: u8 = 2;

#[allow(clippy::too_many_arguments)]
fn compute_statistics(
    f: &PreparedFrame,
    fl: &Flags,
    metric: Metric,
    min_overlap: f64,
    thresh: f64,
    compute_fp: bool,
    compute_aos: bool,
    cands: FrameCands<'_>,
    state: &mut Vec<u8>,
    tp_scores: &mut Vec<f64>,
) -> Stats {
    state.clear();
    state.extend(fl.dt.iter().map(|&(dj, _)| {
        if compute_fp && f.dt_score[dj as usize] < thresh {
            BELOW
        } else {
            FREE
        }
    }));
    let (mut tp, mut fp, mut fn_) = (0u64, 0u64, 0u64);
    let mut sim_sum = 0.0;
    let mut start = 0usize;
    for (g, &(gi, gflag)) in fl.gt.iter().enumerate() {
        let gi = gi as usize;
        let end = cands.ends[g] as usize;
        let mut det_idx = usize::MAX;
        let mut valid_detection = NO_DETECTION;
        let mut max_overlap = 0.0;
        let mut assigned_ignored_det = false;
        // Only detections with overlap > min_overlap can be chosen (every branch needs it);
        // they are listed in detection order, as the reference loops.
        for &(jj, overlap) in &cands.items[start..end] {
            let jj = jj as usize;
            if state[jj] != FREE {
                continue;
            }
            let (dj, dflag) = fl.dt[jj];
            let dt_score = f.dt_score[dj as usize];
            if !compute_fp && dt_score > valid_detection {
                det_idx = jj;
                valid_detection = dt_score;
            } else if compute_fp && (overlap > max_overlap || assigned_ignored_det) && dflag == 0 {
                max_overlap = overlap;
                det_idx = jj;
                valid_detection = 1.0;
                assigned_ignored_det = false;
            } else if compute_fp && valid_detection == NO_DETECTION && dflag == 1 {
                det_idx = jj;
                valid_detection = 1.0;
                assigned_ignored_det = true;
            }
        }
        start = end;
        if valid_detection == NO_DETECTION && gflag == 0 {
            fn_ += 1;
        } else if valid_detection != NO_DETECTION && (gflag == 1 || fl.dt[det_idx].1 == 1) {
            state[det_idx] = ASSIGNED;
        } else if valid_detection != NO_DETECTION {
            tp += 1;
            let dj = fl.dt[det_idx].0 as usize;
            tp_scores.push(f.dt_score[dj]);
            if compute_aos {
                let delta = f.gt_alpha[gi] - f.dt_alpha[dj];
                sim_sum += (1.0 + delta.cos()) / 2.0;
            }
            state[det_idx] = ASSIGNED;
        }
    }
    let mut similarity = 0.0;
    if compute_fp {
        for (jj, &(_, dflag)) in fl.dt.iter().enumerate() {
            if state[jj] == FREE && dflag == 0 {
                fp += 1;
            }
        }
        if metric == Metric::Bbox && f.n_dc > 0 {
            let mut nstuff = 0;
            for k in 0..f.n_dc {
                for (jj, &(dj, dflag)) in fl.dt.iter().enumerate() {
                    if state[jj] != FREE || dflag == 1 {
                        continue;
                    }
                    if f.dt_dc[dj as usize * f.n_dc + k] > min_overlap {
                        state[jj] = ASSIGNED;
                        nstuff += 1;
                    }
                }
            }
            fp -= nstuff;
        }
        if compute_aos {
            similarity = if tp > 0 || fp > 0 { sim_sum } else { -1.0 };
        }
    }
    Stats {
        tp,
        fp,
        fn_,
        similarity,
    }
}

/// `get_thresholds`: score thresholds at (up to) 41 recall sample points.
pub fn get_thresholds(scores: &mut [f64], num_gt: usize, num_sample_pts: usize) -> Vec<f64> {
    scores.sort_unstable_by(|a, b| b.total_cmp(a));
    let n = scores.len();
    let num_gt = num_gt as f64;
    let mut current_recall = 0.0;
    let mut thresholds = Vec::new();
    for (i, &score) in scores.iter().enumerate() {
        let l_recall = (i + 1) as f64 / num_gt;
        let r_recall = if i < n - 1 {
            (i + 2) as f64 / num_gt
        } else {
            l_recall
        };
        if (r_recall - current_recall) < (current_recall - l_recall) && i < n - 1 {
            continue;
        }
        thresholds.push(score);
        current_recall += 1.0 / (num_sample_pts as f64 - 1.0);
    }
    thresholds
}

/// The 41-point curves of one (class, difficulty, setting, metric), after the monotone max.
#[derive(Debug, Clone, PartialEq)]
pub struct Curves {
    pub precision: [f64; N_SAMPLE_PTS],
    pub recall: [f64; N_SAMPLE_PTS],
    /// Only for the bbox metric when AOS is computed.
    pub orientation: Option<[f64; N_SAMPLE_PTS]>,
    /// How many score thresholds `get_thresholds` produced (≤ 41).
    pub num_thresholds: usize,
}

/// numpy's `np.max` over a suffix: NaN wins.
fn suffix_max(v: &mut [f64; N_SAMPLE_PTS], n: usize) {
    let mut m = f64::NEG_INFINITY;
    for i in (0..N_SAMPLE_PTS).rev() {
        let x = v[i];
        m = if m.is_nan() || x.is_nan() {
            f64::NAN
        } else {
            m.max(x)
        };
        if i < n {
            v[i] = m;
        }
    }
}

/// `get_mAP_R40` / `get_mAP` of a 41-point curve, in percent.
pub fn ap_of_curve(prec: &[f64; N_SAMPLE_PTS], m: ApMetric) -> f64 {
    let mut sums = 0.0;
    match m {
        ApMetric::R40 => {
            for p in &prec[1..] {
                sums += p;
            }
            sums / 40.0 * 100.0
        }
        ApMetric::R11 => {
            for p in prec.iter().step_by(4) {
                sums += p;
            }
            sums / 11.0 * 100.0
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn eval_curves(
    frames: &[PreparedFrame],
    subset: &[usize],
    flags: &[Flags],
    num_valid_gt: usize,
    metric: Metric,
    min_overlap: f64,
    compute_aos: bool,
) -> Curves {
    let cands = Candidates::build(frames, subset, flags, metric, min_overlap);
    let mut assigned = Vec::new();
    let mut scores = Vec::new();
    for (k, &fi) in subset.iter().enumerate() {
        compute_statistics(
            &frames[fi],
            &flags[k],
            metric,
            min_overlap,
            0.0,
            false,
            false,
            cands.frame(k, flags[k].gt.len()),
            &mut assigned,
            &mut scores,
        );
    }
    let thresholds = get_thresholds(&mut scores, num_valid_gt, N_SAMPLE_PTS);
    let nt = thresholds.len();
    let mut pr = vec![[0.0f64; 4]; nt];
    let mut scratch = Vec::new();
    let mut fn_without_dt = 0u64;
    for (k, &fi) in subset.iter().enumerate() {
        let f = &frames[fi];
        let fl = &flags[k];
        if fl.dt.is_empty() {
            // No detection at any threshold: only misses (integers, so adding them at the end
            // is exact).
            fn_without_dt += fl.num_valid_gt as u64;
            continue;
        }
        // The statistics depend only on which detections pass the threshold; thresholds are
        // descending, so the set only grows and equal counts mean equal sets.
        let mut last: Option<(usize, Stats)> = None;
        let mut n_pass = 0;
        for (t, &th) in thresholds.iter().enumerate() {
            while n_pass < fl.dt_scores_desc.len() && fl.dt_scores_desc[n_pass] >= th {
                n_pass += 1;
            }
            let st = match last {
                Some((n, st)) if n == n_pass => st,
                _ => {
                    let st = if n_pass == 0 {
                        // Nothing passes: every valid GT is missed, no TP, no FP.
                        Stats {
                            tp: 0,
                            fp: 0,
                            fn_: fl.num_valid_gt as u64,
                            similarity: -1.0,
                        }
                    } else {
                        compute_statistics(
                            f,
                            fl,
                            metric,
                            min_overlap,
                            th,
                            true,
                            compute_aos,
                            cands.frame(k, fl.gt.len()),
                            &mut assigned,
                            &mut scratch,
                        )
                    };
                    scratch.clear();
                    last = Some((n_pass, st));
                    st
                }
            };
            pr[t][0] += st.tp as f64;
            pr[t][1] += st.fp as f64;
            pr[t][2] += st.fn_ as f64;
            if st.similarity != -1.0 {
                pr[t][3] += st.similarity;
            }
        }
    }
    for p in &mut pr {
        p[2] += fn_without_dt as f64;
    }
    let mut precision = [0.0; N_SAMPLE_PTS];
    let mut recall = [0.0; N_SAMPLE_PTS];
    let mut orientation = [0.0; N_SAMPLE_PTS];
    for (i, p) in pr.iter().enumerate() {
        recall[i] = p[0] / (p[0] + p[2]);
        precision[i] = p[0] / (p[0] + p[1]);
        if compute_aos {
            orientation[i] = p[3] / (p[0] + p[1]);
        }
    }
    suffix_max(&mut precision, nt);
    suffix_max(&mut recall, nt);
    suffix_max(&mut orientation, nt);
    Curves {
        precision,
        recall,
        orientation: compute_aos.then_some(orientation),
        num_thresholds: nt,
    }
}

/// AP results of one evaluation: curves per class × difficulty × setting × metric.
#[derive(Debug, Clone, PartialEq)]
pub struct ApResult {
    pub classes: Vec<String>,
    pub difficulties: Vec<String>,
    pub settings: Vec<String>,
    /// `min_overlap[c][k]` of each class and setting.
    pub min_overlaps: Vec<Vec<crate::config::Overlaps>>,
    pub ap_metrics: Vec<ApMetric>,
    pub aos_computed: bool,
    /// `curves[c][d][k][m]`.
    pub curves: Vec<Vec<Vec<[Curves; 3]>>>,
    /// `counts[c][d]`.
    pub counts: Vec<Vec<Counts>>,
    pub num_frames: usize,
}

impl ApResult {
    /// AP in percent of class `c`, difficulty `d`, setting `k`.
    pub fn ap(&self, c: usize, d: usize, k: usize, m: Metric, am: ApMetric) -> f64 {
        ap_of_curve(&self.curves[c][d][k][m.index()].precision, am)
    }

    /// AOS in percent (from the bbox pass), if computed.
    pub fn aos(&self, c: usize, d: usize, k: usize, am: ApMetric) -> Option<f64> {
        self.curves[c][d][k][Metric::Bbox.index()]
            .orientation
            .as_ref()
            .map(|o| ap_of_curve(o, am))
    }

    /// `Overall`: the mean over classes of the first (strict) setting, as `kitti_eval`.
    pub fn overall(&self, d: usize, m: Metric, am: ApMetric) -> f64 {
        let mut s = 0.0;
        for c in 0..self.classes.len() {
            s += self.ap(c, d, 0, m, am);
        }
        s / self.classes.len() as f64
    }

    pub fn overall_aos(&self, d: usize, am: ApMetric) -> Option<f64> {
        let mut s = 0.0;
        for c in 0..self.classes.len() {
            s += self.aos(c, d, 0, am)?;
        }
        Some(s / self.classes.len() as f64)
    }

    /// Looks up by names.
    pub fn ap_by_name(
        &self,
        class: &str,
        difficulty: &str,
        setting: &str,
        m: Metric,
        am: ApMetric,
    ) -> Option<f64> {
        let c = self
            .classes
            .iter()
            .position(|x| x.eq_ignore_ascii_case(class))?;
        let d = self.difficulties.iter().position(|x| x == difficulty)?;
        let k = self.settings.iter().position(|x| x == setting)?;
        Some(self.ap(c, d, k, m, am))
    }
}

/// The reference's AOS switch (`kitti_eval`): AOS is computed iff some prediction frame is
/// non-empty and, scanning the GT frames in order, a frame whose first object has alpha ≠ −10
/// is found (a first object with alpha −10 moves the scan on). The reference raises
/// IndexError on an empty GT frame met during the scan; here the scan moves on and a warning
/// says so.
pub fn aos_switch(frames: &[FrameLabels], warnings: &mut Vec<String>) -> bool {
    let pred_alpha = frames.iter().any(|f| !f.pred.is_empty());
    let mut valid_alpha_gt = false;
    for f in frames {
        match f.gt.first() {
            None => warnings.push(format!(
                "frame {}: empty GT frame reached while checking GT alphas for AOS; the \
                 reference evaluator raises IndexError here (this evaluator skips it)",
                f.id
            )),
            Some(o) if o.alpha != -10.0 => {
                valid_alpha_gt = true;
                break;
            }
            Some(_) => {}
        }
    }
    pred_alpha && valid_alpha_gt
}

/// Runs the AP protocol on prepared frames. `subset` selects frames (all when `None`);
/// `scopes` (aligned with `frames`) restricts objects for binned analyses.
pub fn evaluate_ap(
    frames: &[PreparedFrame],
    cfg: &EvalConfig,
    subset: Option<&[usize]>,
    scopes: Option<&[FrameScope]>,
    compute_aos: bool,
) -> Result<ApResult> {
    for c in &cfg.classes {
        for s in &cfg.settings {
            if !s.overlaps.contains_key(c) {
                return Err(EvalError::config(
                    format!("settings.{}.overlaps", s.name),
                    format!("no thresholds for class `{c}`"),
                ));
            }
        }
    }
    if let Some(sc) = scopes {
        if sc.len() != frames.len() {
            return Err(EvalError::config(
                "scopes",
                format!("{} scopes for {} frames", sc.len(), frames.len()),
            ));
        }
    }
    if let Some(&bad) = subset.and_then(|s| s.iter().find(|&&i| i >= frames.len())) {
        return Err(EvalError::config(
            "subset",
            format!("frame index {bad} out of {} frames", frames.len()),
        ));
    }
    let all: Vec<usize>;
    let subset = match subset {
        Some(s) => s,
        None => {
            all = (0..frames.len()).collect();
            &all
        }
    };
    let (nc, nd_, nk) = (
        cfg.classes.len(),
        cfg.difficulties.len(),
        cfg.settings.len(),
    );
    // One task per (class, difficulty): flags are shared by all metrics and settings.
    let tasks: Vec<(usize, usize)> = (0..nc)
        .flat_map(|c| (0..nd_).map(move |d| (c, d)))
        .collect();
    let per_task: Vec<(Counts, Vec<[Curves; 3]>)> = tasks
        .par_iter()
        .map(|&(c, d)| {
            let diff = &cfg.difficulties[d];
            let mut counts = Counts::default();
            let flags: Vec<Flags> = subset
                .iter()
                .map(|&fi| {
                    let mut fl = Flags::default();
                    let f = &frames[fi];
                    clean_data(f, c, diff, scopes.map(|s| &s[fi]), &mut fl);
                    counts.num_valid_gt += fl.num_valid_gt;
                    counts.num_ignored_gt += fl.gt.iter().filter(|g| g.1 == 1).count();
                    counts.num_valid_dt += fl.dt.iter().filter(|g| g.1 == 0).count();
                    counts.num_ignored_dt += fl.dt.iter().filter(|g| g.1 == 1).count();
                    counts.num_dontcare += f.n_dc;
                    fl
                })
                .collect();
            let class = &cfg.classes[c];
            let curves: Vec<[Curves; 3]> = (0..nk)
                .into_par_iter()
                .map(|k| {
                    let o = cfg.settings[k].overlaps[class];
                    Metric::ALL.map(|m| {
                        eval_curves(
                            frames,
                            subset,
                            &flags,
                            counts.num_valid_gt,
                            m,
                            o.get(m),
                            compute_aos && m == Metric::Bbox,
                        )
                    })
                })
                .collect();
            (counts, curves)
        })
        .collect();
    let mut curves = vec![Vec::with_capacity(nd_); nc];
    let mut counts = vec![Vec::with_capacity(nd_); nc];
    for ((c, _), (cnt, cv)) in tasks.iter().zip(per_task) {
        counts[*c].push(cnt);
        curves[*c].push(cv);
    }
    Ok(ApResult {
        classes: cfg.classes.clone(),
        difficulties: cfg.difficulties.iter().map(|d| d.name.clone()).collect(),
        settings: cfg.settings.iter().map(|s| s.name.clone()).collect(),
        min_overlaps: cfg
            .classes
            .iter()
            .map(|c| cfg.settings.iter().map(|s| s.overlaps[c]).collect())
            .collect(),
        ap_metrics: cfg.ap_metrics.clone(),
        aos_computed: compute_aos,
        curves,
        counts,
        num_frames: subset.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thresholds_small_sample_quirk() {
        // Two TPs with two GT: two thresholds, so R40 AP of a perfect curve is 1/40 → 2.5.
        let mut s = vec![0.9, 0.8];
        let t = get_thresholds(&mut s, 2, 41);
        assert_eq!(t, vec![0.9, 0.8]);
        let mut prec = [0.0; N_SAMPLE_PTS];
        prec[0] = 1.0;
        prec[1] = 1.0;
        assert!((ap_of_curve(&prec, ApMetric::R40) - 2.5).abs() < 1e-12);
        // Many TPs: 41 thresholds.
        let mut s: Vec<f64> = (0..200).map(|i| i as f64 / 200.0).collect();
        assert_eq!(get_thresholds(&mut s, 200, 41).len(), 41);
        // No scores: no thresholds.
        assert!(get_thresholds(&mut [], 0, 41).is_empty());
    }

    #[test]
    fn suffix_max_propagates_nan_like_numpy() {
        let mut v = [0.0; N_SAMPLE_PTS];
        v[0] = 0.5;
        v[1] = 0.9;
        v[2] = 0.7;
        suffix_max(&mut v, 3);
        assert_eq!(&v[..4], &[0.9, 0.9, 0.7, 0.0]);
        v[1] = f64::NAN;
        suffix_max(&mut v, 3);
        assert!(v[0].is_nan() && v[1].is_nan() && v[2] == 0.7);
    }
}
