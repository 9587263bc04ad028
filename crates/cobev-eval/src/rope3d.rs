//! Rope3D similarity metrics (ACS, AOS, AAS, AGD) as the official tool
//! `rope3d-tools/eval_tools/run_eval_distance_v2x_ground_4categories.py` computes them, and the
//! Rope score.
//!
//! Per frame and class: objects of the class with `h > 1 m` and `z > 0` (GT and predictions
//! alike, no score threshold) are matched on the 2D-IoU table (`calc_iou`: −1 for degenerate
//! boxes): prediction i takes the first GT of maximal IoU, and it is a match when that IoU is
//! `> thr`, i is the first prediction of maximal IoU for that GT and the types are equal. Per
//! match, with a pedestrian's ry replaced by the GT's:
//! * bottom corners `R2·R_y(ry)·[±l/2, 0, ±w/2] + loc` with `R2` from the raw denorm
//!   ([`GroundPlane::rope3d_tilt`]);
//! * `d4 = min(D(ry), D(ry'))`, `ry' = ry ± π` when the raw `|ry − ry_gt| > π/2`, with `D` the
//!   tool's `compute_min_dist` (per-axis L2 norm over the 4 corners, averaged over the axes,
//!   minimised over cyclic shifts of the coordinate columns — replicated as coded);
//! * ACS = 1 − min(1, ‖loc_gt − loc‖/‖loc_gt‖); AOS = (1 + (1 + cos Δ)/2)/2 with Δ the wrapped
//!   |ry_gt − ry'|; AAS = 1 − min(1, |w_gt l_gt − w l|/(w_gt l_gt));
//!   AGD = 1 − min(1, d4/(√(x_gt² + z_gt²) + 1e-7)).
//!
//! Each term is a mean over all matches of the set.

use std::f64::consts::PI;

use cobev_data::classes::ClassMap;
use cobev_data::formats::kitti::KittiObject;
use cobev_data::frames::{CamBox, GroundPlane, Vec3};
use serde::{Deserialize, Serialize};

use crate::config::{Metric, Rope3dConfig};
use crate::error::{EvalError, Result};
use crate::kitti_ap::ApResult;
use crate::labels::FrameLabels;

/// `calc_iou` of the Rope3D tools: −1 if either box is degenerate, 0 if they do not overlap.
pub fn calc_iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let [x_min1, y_min1, x_max1, y_max1] = *a;
    let [x_min2, y_min2, x_max2, y_max2] = *b;
    if x_min1 >= x_max1 || y_min1 >= y_max1 || x_min2 >= x_max2 || y_min2 >= y_max2 {
        return -1.0;
    }
    if x_max1 <= x_min2 || x_max2 <= x_min1 || y_max1 <= y_min2 || y_max2 <= y_min1 {
        return 0.0;
    }
    let area1 = (x_max1 - x_min1) * (y_max1 - y_min1);
    let area2 = (x_max2 - x_min2) * (y_max2 - y_min2);
    let area_inter =
        (x_max1.min(x_max2) - x_min1.max(x_min2)) * (y_max1.min(y_max2) - y_min1.max(y_min2));
    area_inter / (area1 + area2 - area_inter)
}

/// `compute_min_dist` as coded: for 4×3 corner arrays, the L2 norm over the corners of each
/// coordinate column, averaged over the columns, minimised over cyclic shifts of the
/// prediction's columns.
#[allow(clippy::needless_range_loop)]
pub fn compute_min_dist(res: &[Vec3; 4], gt: &[Vec3; 4]) -> f64 {
    let mut best = f64::INFINITY;
    for shift in 0..3 {
        let mut sum = 0.0;
        for k in 0..3 {
            let kr = (k + shift) % 3;
            let mut sq = 0.0;
            for i in 0..4 {
                let d = res[i][kr] - gt[i][k];
                sq += d * d;
            }
            sum += sq.sqrt();
        }
        best = best.min(sum / 3.0);
    }
    best
}

fn bottom_corners(o: &KittiObject, ry: f64, tilt: &nalgebra::Matrix3<f64>) -> [Vec3; 4] {
    let b = CamBox {
        bottom: o.location.into(),
        h: o.h,
        w: o.w,
        l: o.l,
        ry,
    };
    let c = b.corners(tilt);
    [c[0], c[1], c[2], c[3]]
}

/// The per-match terms, in the tool's order (frames in order, predictions in file order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MatchTerms {
    pub frame: String,
    pub pred_index: usize,
    pub gt_index: usize,
    pub iou_2d: f64,
    /// √(x_gt² + z_gt²).
    pub dist_gt: f64,
    /// d4 in metres.
    pub delta_bottom4: f64,
    #[serde(rename = "ACS")]
    pub acs: f64,
    #[serde(rename = "AOS")]
    pub aos: f64,
    #[serde(rename = "AAS")]
    pub aas: f64,
    #[serde(rename = "AGD")]
    pub agd: f64,
}

/// Similarity of one matched pair (`calc_relative_error_of_objects_Surver_ground`).
pub fn match_terms(
    res: &KittiObject,
    gt: &KittiObject,
    ground: &GroundPlane,
    is_pedestrian: bool,
) -> (f64, f64, f64, f64, f64, f64) {
    let tilt = ground.rope3d_tilt();
    let [xg, yg, zg] = gt.location;
    let dist_gt = (xg * xg + zg * zg).sqrt();
    let mut ry = if is_pedestrian {
        gt.rotation_y
    } else {
        res.rotation_y
    };
    let c_gt = bottom_corners(gt, gt.rotation_y, &tilt);
    let mut d4 = compute_min_dist(&bottom_corners(res, ry, &tilt), &c_gt);
    if (ry - gt.rotation_y).abs() > PI / 2.0 {
        ry += if ry >= 0.0 { PI } else { -PI };
    }
    d4 = d4.min(compute_min_dist(&bottom_corners(res, ry, &tilt), &c_gt));
    let loc_gt = Vec3::new(xg, yg, zg);
    let loc = Vec3::from(res.location);
    let acs = 1.0 - ((loc_gt - loc).norm() / loc_gt.norm()).min(1.0);
    let dr = (gt.rotation_y - ry).abs();
    let delta = dr.min(2.0 * PI - dr);
    let cos_orientation = (1.0 + delta.cos()) / 2.0;
    let aos = (1.0 + cos_orientation) / 2.0;
    let area_gt = gt.w * gt.l;
    // A GT footprint of zero area (the tool divides by it) counts as the largest error.
    let rel_lw = if area_gt > 0.0 {
        ((area_gt - res.w * res.l).abs() / area_gt).min(1.0)
    } else {
        1.0
    };
    let aas = 1.0 - rel_lw;
    let agd = 1.0 - (d4 / (dist_gt + 1e-7)).min(1.0);
    (dist_gt, d4, acs, aos, aas, agd)
}

/// Means of the terms over a set of matches (`compute_similarity`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimilarityTerms {
    pub count: usize,
    #[serde(rename = "ACS")]
    pub acs: f64,
    #[serde(rename = "AOS")]
    pub aos: f64,
    #[serde(rename = "AAS")]
    pub aas: f64,
    /// Printed "AGS" by the tool: the mean of 1 − relative d4 (AGD4_relative).
    #[serde(rename = "AGD")]
    pub agd: f64,
    /// (ACS + AOS + AAS + AGD)/4, the tool's "Added" column: S of the Rope score.
    pub mean_s: f64,
    pub agd4_abs_m: f64,
    pub agd4_abs_q90_m: f64,
    pub agd4_abs_q99_m: f64,
}

/// numpy's `percentile` with the default linear method.
pub fn percentile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    let pos = q / 100.0 * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let t = pos - lo as f64;
    let (a, b) = (v[lo], v[hi]);
    // numpy's _lerp: a + (b − a)·t, computed from the upper end for t ≥ 0.5.
    if t >= 0.5 {
        b - (b - a) * (1.0 - t)
    } else {
        a + (b - a) * t
    }
}

fn mean(v: impl Iterator<Item = f64>) -> (f64, usize) {
    let mut s = 0.0;
    let mut n = 0;
    for x in v {
        s += x;
        n += 1;
    }
    (s / n as f64, n)
}

impl SimilarityTerms {
    pub fn of(matches: &[&MatchTerms]) -> Option<Self> {
        if matches.is_empty() {
            return None;
        }
        let (acs, n) = mean(matches.iter().map(|m| m.acs));
        let (aos, _) = mean(matches.iter().map(|m| m.aos));
        let (aas, _) = mean(matches.iter().map(|m| m.aas));
        let (agd, _) = mean(matches.iter().map(|m| m.agd));
        let abs: Vec<f64> = matches.iter().map(|m| m.delta_bottom4).collect();
        let (agd4_abs_m, _) = mean(abs.iter().copied());
        // The tool's per-bin "Added" sums the four lists together before dividing.
        let all_four = matches
            .iter()
            .map(|m| m.acs)
            .chain(matches.iter().map(|m| m.aos))
            .chain(matches.iter().map(|m| m.aas))
            .chain(matches.iter().map(|m| m.agd))
            .sum::<f64>();
        Some(SimilarityTerms {
            count: n,
            acs,
            aos,
            aas,
            agd,
            mean_s: all_four / n as f64 / 4.0,
            agd4_abs_m,
            agd4_abs_q90_m: percentile(&abs, 90.0),
            agd4_abs_q99_m: percentile(&abs, 99.0),
        })
    }
}

/// One row of the per-distance table, (lo, hi] on √(x_gt² + z_gt²).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DistanceRow {
    pub lo: f64,
    pub hi: f64,
    pub count: usize,
    pub terms: Option<SimilarityTerms>,
}

/// The similarity evaluation of one class at one 2D-IoU threshold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimilarityResult {
    pub class: String,
    pub iou_threshold: f64,
    pub matched_count: usize,
    /// Over all matches; `None` when nothing matched (the tool prints nothing then).
    pub all: Option<SimilarityTerms>,
    /// The "all" row's total: matches with first edge < dist_gt ≤ last edge.
    pub count_in_range: usize,
    /// The "all" row's `mean-m` and `Q99-m`: d4 over the matches in range.
    pub range_mean_m: Option<f64>,
    pub range_q99_m: Option<f64>,
    pub by_distance: Vec<DistanceRow>,
    pub matches: Vec<MatchTerms>,
}

/// Folds type names into the Rope3D coarse classes: the class map, else the name itself when
/// it already is one of the classes.
pub(crate) struct CoarseNames {
    map: ClassMap,
    classes_lc: Vec<String>,
}

impl CoarseNames {
    pub(crate) fn new(cfg: &Rope3dConfig) -> Result<Self> {
        let map = ClassMap::load(&cfg.class_map)
            .map_err(|e| EvalError::config("rope3d.class_map", e.to_string()))?;
        Ok(CoarseNames {
            map,
            classes_lc: cfg.classes.iter().map(|c| c.to_lowercase()).collect(),
        })
    }

    pub(crate) fn coarse(&self, raw: &str) -> Option<String> {
        let lc = raw.to_lowercase();
        if self.classes_lc.contains(&lc) {
            return Some(lc);
        }
        self.map.get(raw).map(str::to_lowercase)
    }
}

/// Runs the similarity evaluation of every configured class and threshold.
pub fn evaluate_similarity(
    frames: &[FrameLabels],
    cfg: &Rope3dConfig,
) -> Result<Vec<SimilarityResult>> {
    let names = CoarseNames::new(cfg)?;
    for f in frames {
        for (i, o) in f.gt.iter().enumerate() {
            crate::kitti_ap::check_finite(&f.id, "GT", i, o)?;
        }
        for (i, o) in f.pred.iter().enumerate() {
            crate::kitti_ap::check_finite(&f.id, "prediction", i, o)?;
        }
        if f.ground.is_none() && (!f.gt.is_empty() || !f.pred.is_empty()) {
            return Err(EvalError::Missing(format!(
                "frame {}: the Rope3D similarity metrics need the frame's ground plane \
                 (denorm file; pass --denorm DIR)",
                f.id
            )));
        }
    }
    let ped = cfg.pedestrian_class.to_lowercase();
    let keep = |o: &KittiObject, cls: &str| {
        names.coarse(&o.kind).as_deref() == Some(cls)
            && o.h > cfg.min_height_m
            && o.location[2] > 0.0
    };
    let mut out = Vec::new();
    for &thr in &cfg.iou_thresholds {
        for cls in &cfg.classes {
            let cls_lc = cls.to_lowercase();
            let mut matches = Vec::new();
            for f in frames {
                let res: Vec<(usize, &KittiObject)> = f
                    .pred
                    .iter()
                    .enumerate()
                    .filter(|(_, o)| keep(o, &cls_lc))
                    .collect();
                let gts: Vec<(usize, &KittiObject)> =
                    f.gt.iter()
                        .enumerate()
                        .filter(|(_, o)| keep(o, &cls_lc))
                        .collect();
                if res.is_empty() || gts.is_empty() {
                    continue;
                }
                let table: Vec<Vec<f64>> = res
                    .iter()
                    .map(|(_, r)| {
                        gts.iter()
                            .map(|(_, g)| calc_iou(&r.bbox, &g.bbox))
                            .collect()
                    })
                    .collect();
                let Some(ground) = f.ground.as_ref() else {
                    continue;
                };
                for i in 0..res.len() {
                    let (ind_max, iou_max) = first_max(table[i].iter().copied());
                    if iou_max <= thr {
                        continue;
                    }
                    let (ind_max_inv, _) = first_max(table.iter().map(|row| row[ind_max]));
                    if ind_max_inv != i {
                        continue;
                    }
                    let (r, g) = (res[i].1, gts[ind_max].1);
                    // Types are equal by construction (one class at a time).
                    let (dist_gt, d4, acs, aos, aas, agd) =
                        match_terms(r, g, ground, cls_lc == ped);
                    matches.push(MatchTerms {
                        frame: f.id.clone(),
                        pred_index: res[i].0,
                        gt_index: gts[ind_max].0,
                        iou_2d: iou_max,
                        dist_gt,
                        delta_bottom4: d4,
                        acs,
                        aos,
                        aas,
                        agd,
                    });
                }
            }
            out.push(summarise(cls, thr, matches, &cfg.distance_edges));
        }
    }
    Ok(out)
}

/// Index and value of the first maximum (python's `max` then `list.index`).
fn first_max(v: impl Iterator<Item = f64>) -> (usize, f64) {
    let mut best = (0, f64::NEG_INFINITY);
    for (i, x) in v.enumerate() {
        if x > best.1 {
            best = (i, x);
        }
    }
    best
}

fn summarise(cls: &str, thr: f64, matches: Vec<MatchTerms>, edges: &[f64]) -> SimilarityResult {
    let refs: Vec<&MatchTerms> = matches.iter().collect();
    let (lo, hi) = (edges[0], edges[edges.len() - 1]);
    let in_range: Vec<f64> = matches
        .iter()
        .filter(|m| m.dist_gt > lo && m.dist_gt <= hi)
        .map(|m| m.delta_bottom4)
        .collect();
    let by_distance = edges
        .windows(2)
        .map(|w| {
            let sel: Vec<&MatchTerms> = matches
                .iter()
                .filter(|m| m.dist_gt > w[0] && m.dist_gt <= w[1])
                .collect();
            DistanceRow {
                lo: w[0],
                hi: w[1],
                count: sel.len(),
                terms: SimilarityTerms::of(&sel),
            }
        })
        .collect();
    SimilarityResult {
        class: cls.to_string(),
        iou_threshold: thr,
        matched_count: matches.len(),
        all: SimilarityTerms::of(&refs),
        count_in_range: in_range.len(),
        range_mean_m: (!in_range.is_empty()).then(|| mean(in_range.iter().copied()).0),
        range_q99_m: (!in_range.is_empty()).then(|| percentile(&in_range, 99.0)),
        by_distance,
        matches,
    }
}

/// The Rope score of one (AP class, similarity class) pair at one IoU threshold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RopeScore {
    pub ap_class: String,
    pub similarity_class: String,
    pub iou_threshold: f64,
    /// The overlap setting whose 3D threshold of `ap_class` equals `iou_threshold`.
    pub setting: String,
    pub difficulty: String,
    /// 3D AP in percent.
    pub ap: f64,
    /// S = mean of ACS, AOS, AAS, AGD, in percent.
    pub s: f64,
    /// (w_ap·AP + w_s·S)/(w_ap + w_s), in percent.
    pub rope: f64,
    pub weights: [f64; 2],
}

/// Rope = (w1·AP + w2·S)/(w1 + w2) for each configured pair and threshold; pairs without a
/// matching overlap setting or without matches are skipped with a warning.
pub fn rope_scores(
    ap: &ApResult,
    sims: &[SimilarityResult],
    cfg: &Rope3dConfig,
    warnings: &mut Vec<String>,
) -> Vec<RopeScore> {
    let mut out = Vec::new();
    let Some(d) = ap
        .difficulties
        .iter()
        .position(|x| *x == cfg.rope_difficulty)
    else {
        return out;
    };
    let [w1, w2] = cfg.rope_weights;
    for p in &cfg.rope_pairs {
        let Some(c) = ap.classes.iter().position(|x| *x == p.ap_class) else {
            continue;
        };
        for &thr in &cfg.iou_thresholds {
            let Some(k) = (0..ap.settings.len()).find(|&k| ap.min_overlaps[c][k].d3 == thr) else {
                warnings.push(format!(
                    "Rope score {}/{} at IoU {thr}: no overlap setting has a 3D threshold of \
                     {thr} for {}",
                    p.ap_class, p.similarity_class, p.ap_class
                ));
                continue;
            };
            let Some(sim) = sims.iter().find(|s| {
                s.iou_threshold == thr && s.class.eq_ignore_ascii_case(&p.similarity_class)
            }) else {
                continue;
            };
            let Some(terms) = &sim.all else {
                warnings.push(format!(
                    "Rope score {}/{} at IoU {thr}: no matched pairs, so S is undefined",
                    p.ap_class, p.similarity_class
                ));
                continue;
            };
            let a = ap.ap(c, d, k, Metric::D3, cfg.rope_ap_metric);
            let s = terms.mean_s * 100.0;
            out.push(RopeScore {
                ap_class: p.ap_class.clone(),
                similarity_class: p.similarity_class.clone(),
                iou_threshold: thr,
                setting: ap.settings[k].clone(),
                difficulty: cfg.rope_difficulty.clone(),
                ap: a,
                s,
                rope: (w1 * a + w2 * s) / (w1 + w2),
                weights: cfg.rope_weights,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_dist_is_the_tools_column_formula() {
        // Shifting all four corners by 1 m along x gives (2 + 0 + 0)/3 = 0.667, not 1.
        let gt = [
            Vec3::new(1.0, 2.0, 30.0),
            Vec3::new(1.5, 2.0, 31.0),
            Vec3::new(-1.0, 2.1, 32.0),
            Vec3::new(0.0, 2.0, 29.0),
        ];
        let res = gt.map(|p| p + Vec3::new(1.0, 0.0, 0.0));
        assert!((compute_min_dist(&res, &gt) - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(compute_min_dist(&gt, &gt), 0.0);
    }

    #[test]
    fn aos_flip_rules() {
        let g = GroundPlane::from_coeffs([0.0, -1.0, 0.0, 6.0]);
        let mk = |ry: f64| KittiObject {
            kind: "car".into(),
            truncated: 0.0,
            occluded: 0,
            alpha: 0.0,
            bbox: [0.0, 0.0, 10.0, 10.0],
            h: 1.5,
            w: 1.8,
            l: 4.0,
            location: [1.0, 6.0, 30.0],
            rotation_y: ry,
            score: Some(0.9),
        };
        // A reversed heading scores 1 (mostly forgiven), d4 = 0 via the flipped ry.
        let (_, d4, acs, aos, aas, agd) = match_terms(&mk(0.3 + PI), &mk(0.3), &g, false);
        assert!((aos - 1.0).abs() < 1e-12 && d4 < 1e-9 && acs == 1.0 && aas == 1.0 && agd > 0.999);
        // The wrap-around pair 3.1 / −3.1 is "flipped" and scores 0.5009.
        let (_, _, _, aos, _, _) = match_terms(&mk(-3.1), &mk(3.1), &g, false);
        assert!((aos - (3.0 + (6.2 - PI).cos()) / 4.0).abs() < 1e-12);
        assert!((aos - 0.5009).abs() < 1e-4, "{aos}");
        // A pedestrian takes the GT's ry: AOS 1.
        let (_, _, _, aos, _, _) = match_terms(&mk(1.0), &mk(-0.5), &g, true);
        assert_eq!(aos, 1.0);
    }

    #[test]
    fn calc_iou_rules_and_percentile() {
        assert_eq!(calc_iou(&[0.0, 0.0, 0.0, 1.0], &[0.0, 0.0, 1.0, 1.0]), -1.0);
        assert_eq!(calc_iou(&[0.0, 0.0, 1.0, 1.0], &[1.0, 0.0, 2.0, 1.0]), 0.0);
        assert!((calc_iou(&[0.0, 0.0, 2.0, 1.0], &[1.0, 0.0, 3.0, 1.0]) - 1.0 / 3.0).abs() < 1e-15);
        let v = [1.0, 2.0, 3.0, 4.0, 10.0];
        assert!((percentile(&v, 90.0) - 7.6).abs() < 1e-12);
        assert!((percentile(&v, 50.0) - 3.0).abs() < 1e-12);
        assert_eq!(percentile(&[5.0], 99.0), 5.0);
    }
}
