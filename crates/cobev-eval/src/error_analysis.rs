//! Where a detector's AP goes: each kind of error is measured by the AP it costs.
//!
//! The predictions of every frame are first **matched** to the ground truth, class by class:
//! in decreasing score, each prediction takes the nearest still-free GT of its evaluation class
//! (after the config's class map) whose bottom centre lies within
//! `max(min_radius + ½·max(l, w), radius_fraction · range)` of its own in the horizontal
//! camera plane (x, z), the GT's size and range deciding. The radius grows with range on
//! purpose: a car at 60 m predicted 5 m short is a localisation error, not a false positive.
//!
//! Then one **oracle** at a time replaces a part of every matched prediction by its GT's, and
//! the frames are evaluated again with the benchmark's own protocol (overall, and per range
//! bin with the rule of [`crate::binned`]). The AP an oracle gains is the AP that error costs:
//!
//! | oracle | what of the matched predictions becomes the GT's |
//! |---|---|
//! | `range` | the horizontal distance of the bottom centre from the camera (direction kept) |
//! | `lateral` | the direction of the bottom centre seen from the camera (distance kept) |
//! | `centre` | the whole bottom centre (range, direction and elevation) |
//! | `size` | h, w, l |
//! | `yaw` | the heading (`rotation_y`, and `alpha` with it) |
//! | `geometry` | centre, size and yaw |
//! | `no-fp` | nothing; the unmatched predictions are removed (false positives and duplicates) |
//! | `geometry+no-fp` | both: what is left is the AP of the objects found at all (misses) |
//!
//! Beside the APs, per class and GT range bin: GT count, matched count, and the median signed
//! and absolute range error, absolute lateral and elevation errors, absolute heading error (with
//! the fractions within 30° and reversed) and relative size error of the matched pairs: the
//! errors behind the lost AP.

use serde_json::{json, Value};

use crate::binned::{analyze, ApSelect, BinSpec, BinnedResult};
use crate::config::EvalConfig;
use crate::error::{EvalError, Result};
use crate::evaluate::evaluate;
use crate::kitti_ap::ClassNames;
use crate::labels::FrameLabels;
use cobev_data::formats::kitti::KittiObject;
use cobev_data::frames::wrap_angle;

/// The substitutions, in the order of the report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Oracle {
    /// The predictions as they are.
    Predicted,
    Range,
    Lateral,
    Centre,
    Size,
    Yaw,
    Geometry,
    NoFalsePositives,
    GeometryNoFalsePositives,
}

impl Oracle {
    pub const ALL: [Oracle; 9] = [
        Oracle::Predicted,
        Oracle::Range,
        Oracle::Lateral,
        Oracle::Centre,
        Oracle::Size,
        Oracle::Yaw,
        Oracle::Geometry,
        Oracle::NoFalsePositives,
        Oracle::GeometryNoFalsePositives,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Oracle::Predicted => "predicted",
            Oracle::Range => "range",
            Oracle::Lateral => "lateral",
            Oracle::Centre => "centre",
            Oracle::Size => "size",
            Oracle::Yaw => "yaw",
            Oracle::Geometry => "geometry",
            Oracle::NoFalsePositives => "no-fp",
            Oracle::GeometryNoFalsePositives => "geometry+no-fp",
        }
    }

    fn replaces_range(self) -> bool {
        matches!(
            self,
            Oracle::Range | Oracle::Centre | Oracle::Geometry | Oracle::GeometryNoFalsePositives
        )
    }

    fn replaces_direction(self) -> bool {
        matches!(
            self,
            Oracle::Lateral | Oracle::Centre | Oracle::Geometry | Oracle::GeometryNoFalsePositives
        )
    }

    fn replaces_elevation(self) -> bool {
        matches!(
            self,
            Oracle::Centre | Oracle::Geometry | Oracle::GeometryNoFalsePositives
        )
    }

    fn replaces_size(self) -> bool {
        matches!(
            self,
            Oracle::Size | Oracle::Geometry | Oracle::GeometryNoFalsePositives
        )
    }

    fn replaces_yaw(self) -> bool {
        matches!(
            self,
            Oracle::Yaw | Oracle::Geometry | Oracle::GeometryNoFalsePositives
        )
    }

    fn drops_unmatched(self) -> bool {
        matches!(
            self,
            Oracle::NoFalsePositives | Oracle::GeometryNoFalsePositives
        )
    }
}

/// How predictions are matched to GT, and the bins of the report.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorSpec {
    /// Range bins (`BinSpec::range()` by default: 10 m, camera range).
    pub bins: BinSpec,
    /// Metres added to half the GT's larger footprint side.
    pub min_radius: f64,
    /// Fraction of the GT's range (camera x–z distance of its bottom centre).
    pub radius_fraction: f64,
}

impl Default for ErrorSpec {
    fn default() -> Self {
        ErrorSpec {
            bins: BinSpec::range(),
            min_radius: 1.0,
            radius_fraction: 0.15,
        }
    }
}

impl ErrorSpec {
    pub fn validate(&self) -> Result<()> {
        self.bins.validate()?;
        if !(self.min_radius.is_finite() && (0.0..=100.0).contains(&self.min_radius)) {
            return Err(EvalError::config(
                "min_radius",
                format!("{}: expected 0 to 100 m", self.min_radius),
            ));
        }
        if !(self.radius_fraction.is_finite() && (0.0..=1.0).contains(&self.radius_fraction)) {
            return Err(EvalError::config(
                "radius_fraction",
                format!("{}: expected 0 to 1", self.radius_fraction),
            ));
        }
        Ok(())
    }
}

fn horizontal(o: &KittiObject) -> (f64, f64) {
    (o.location[0], o.location[2])
}

fn range_of(o: &KittiObject) -> f64 {
    let (x, z) = horizontal(o);
    (x * x + z * z).sqrt()
}

/// The matched GT index of every prediction of one frame (`None`: unmatched).
pub fn match_frame(
    f: &FrameLabels,
    names_of: &dyn Fn(&str) -> Option<usize>,
    spec: &ErrorSpec,
) -> Vec<Option<usize>> {
    let mut order: Vec<usize> = (0..f.pred.len()).collect();
    order.sort_by(|&a, &b| {
        let (sa, sb) = (
            f.pred[a].score.unwrap_or(0.0),
            f.pred[b].score.unwrap_or(0.0),
        );
        sb.total_cmp(&sa).then(a.cmp(&b))
    });
    let gt_class: Vec<Option<usize>> =
        f.gt.iter()
            .map(|g| {
                if g.is_2d_only() {
                    None
                } else {
                    names_of(&g.kind)
                }
            })
            .collect();
    let mut taken = vec![false; f.gt.len()];
    let mut out = vec![None; f.pred.len()];
    for j in order {
        let p = &f.pred[j];
        let Some(c) = names_of(&p.kind) else { continue };
        let (px, pz) = horizontal(p);
        let mut best: Option<(f64, usize)> = None;
        for (i, g) in f.gt.iter().enumerate() {
            if taken[i] || gt_class[i] != Some(c) {
                continue;
            }
            let (gx, gz) = horizontal(g);
            let d = ((px - gx).powi(2) + (pz - gz).powi(2)).sqrt();
            let radius =
                (spec.min_radius + 0.5 * g.l.max(g.w)).max(spec.radius_fraction * range_of(g));
            if d <= radius && best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, i));
            }
        }
        if let Some((_, i)) = best {
            taken[i] = true;
            out[j] = Some(i);
        }
    }
    out
}

/// `pred` with the parts of `oracle` taken from `gt`.
fn substitute(pred: &KittiObject, gt: &KittiObject, oracle: Oracle) -> KittiObject {
    let mut o = pred.clone();
    let (px, pz) = horizontal(pred);
    let (gx, gz) = horizontal(gt);
    let (pr, gr) = ((px * px + pz * pz).sqrt(), (gx * gx + gz * gz).sqrt());
    let range = if oracle.replaces_range() { gr } else { pr };
    let (dx, dz) = if oracle.replaces_direction() || pr < 1e-9 {
        if gr < 1e-9 {
            (0.0, 1.0)
        } else {
            (gx / gr, gz / gr)
        }
    } else {
        (px / pr, pz / pr)
    };
    o.location[0] = dx * range;
    o.location[2] = dz * range;
    if oracle.replaces_elevation() {
        o.location[1] = gt.location[1];
    }
    if oracle.replaces_size() {
        o.h = gt.h;
        o.w = gt.w;
        o.l = gt.l;
    }
    if oracle.replaces_yaw() {
        o.rotation_y = gt.rotation_y;
        o.alpha = gt.alpha;
    }
    o
}

/// The frames with `oracle` applied to every matched prediction.
pub fn apply_oracle(
    frames: &[FrameLabels],
    matches: &[Vec<Option<usize>>],
    oracle: Oracle,
) -> Vec<FrameLabels> {
    frames
        .iter()
        .zip(matches)
        .map(|(f, m)| {
            let mut g = f.clone();
            g.pred = f
                .pred
                .iter()
                .zip(m)
                .filter(|(_, mi)| mi.is_some() || !oracle.drops_unmatched())
                .map(|(p, mi)| match mi {
                    Some(i) if oracle != Oracle::Predicted => substitute(p, &f.gt[*i], oracle),
                    _ => p.clone(),
                })
                .collect();
            g
        })
        .collect()
}

/// The errors of the matched pairs of one class in one GT range bin.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PairStats {
    pub num_gt: usize,
    pub num_matched: usize,
    /// Medians over the matched pairs (NaN without pairs): predicted − GT range (m).
    pub range_bias: f64,
    pub range_abs: f64,
    /// |lateral offset| (m): the arc between the two directions at the GT's range.
    pub lateral_abs: f64,
    /// |bottom-centre elevation difference| (m, camera y).
    pub elevation_abs: f64,
    /// |heading difference| (rad, wrapped to [0, π]).
    pub yaw_abs: f64,
    /// Fractions of the pairs whose heading is within 30° of the GT's, across it (60° to 120°
    /// off: the box turned by a right angle) and reversed (more than 150° off, which costs no
    /// IoU).
    pub yaw_within_30: f64,
    pub yaw_across: f64,
    pub yaw_reversed: f64,
    /// |log(pred volume / GT volume)|.
    pub size_log_abs: f64,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// One oracle's AP: overall, and per bin (the bins of the report, `None` where a bin has no
/// valid GT of the class).
#[derive(Debug, Clone, PartialEq)]
pub struct OracleAp {
    pub oracle: Oracle,
    /// `[class]`.
    pub overall: Vec<f64>,
    /// `[class][bin]`.
    pub per_bin: Vec<Vec<Option<f64>>>,
}

/// The whole report.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorReport {
    pub spec: ErrorSpec,
    pub sel: ApSelect,
    pub classes: Vec<String>,
    /// Bin centres.
    pub centres: Vec<f64>,
    pub rows: Vec<OracleAp>,
    /// `[class][bin]`.
    pub pairs: Vec<Vec<PairStats>>,
    pub num_frames: usize,
}

fn selected_ap(r: &crate::kitti_ap::ApResult, class: &str, sel: &ApSelect) -> Option<f64> {
    r.ap_by_name(
        class,
        &sel.difficulty,
        &sel.setting,
        sel.metric,
        sel.ap_metric,
    )
}

fn bin_aps(
    b: &BinnedResult,
    classes: &[String],
    centres: &[f64],
    sel: &ApSelect,
) -> Vec<Vec<Option<f64>>> {
    classes
        .iter()
        .map(|c| {
            let s = b.series(c, sel);
            centres
                .iter()
                .map(|x| s.iter().find(|p| (p.0 - x).abs() < 1e-9).map(|p| p.1))
                .collect()
        })
        .collect()
}

/// Runs every oracle on `frames` and gathers the pair statistics.
pub fn error_analysis(
    frames: &[FrameLabels],
    cfg: &EvalConfig,
    spec: &ErrorSpec,
    sel: &ApSelect,
) -> Result<ErrorReport> {
    spec.validate()?;
    let mut cfg = cfg.clone();
    // AP only: the Rope3D similarity terms do not take part.
    cfg.rope3d = None;
    if !cfg.ap_metrics.contains(&sel.ap_metric) {
        cfg.ap_metrics.push(sel.ap_metric);
    }
    let names = ClassNames::new(&cfg)?;
    let class_of = |kind: &str| cfg.class_index(names.mapped(kind));
    let matches: Vec<Vec<Option<usize>>> = frames
        .iter()
        .map(|f| match_frame(f, &class_of, spec))
        .collect();

    // The bins: those the predicted analysis finds, fixed for every oracle.
    let base = analyze(frames, &cfg, &spec.bins)?;
    let centres: Vec<f64> = base.bins.iter().map(|b| b.centre).collect();
    let mut bins = spec.bins.clone();
    if let (Some(lo), Some(hi)) = (centres.first(), centres.last()) {
        bins.min_centre = Some(*lo);
        bins.max_centre = Some(*hi);
    }
    let classes = cfg.classes.clone();
    let mut rows = Vec::new();
    for oracle in Oracle::ALL {
        let fr = apply_oracle(frames, &matches, oracle);
        let overall = evaluate(&fr, &cfg)?;
        let binned = if oracle == Oracle::Predicted {
            base.clone()
        } else {
            analyze(&fr, &cfg, &bins)?
        };
        rows.push(OracleAp {
            oracle,
            overall: classes
                .iter()
                .map(|c| selected_ap(&overall.ap, c, sel).unwrap_or(f64::NAN))
                .collect(),
            per_bin: bin_aps(&binned, &classes, &centres, sel),
        });
    }

    // Pair statistics by the GT's bin.
    let nb = centres.len();
    let bin_index = |d: f64| -> Option<usize> {
        let k = bins.bin_of(d);
        centres.iter().position(|c| bins.bin_of(*c) == k)
    };
    #[derive(Default, Clone)]
    struct Acc {
        num_gt: usize,
        range_err: Vec<f64>,
        lateral: Vec<f64>,
        elevation: Vec<f64>,
        yaw: Vec<f64>,
        size: Vec<f64>,
    }
    let mut acc: Vec<Vec<Acc>> = vec![vec![Acc::default(); nb]; classes.len()];
    for (f, m) in frames.iter().zip(&matches) {
        let dist = |o: &KittiObject| {
            bins.measure
                .distance(&o.location, f.cam2ego.as_ref(), &f.id)
        };
        for g in &f.gt {
            if g.is_2d_only() {
                continue;
            }
            if let (Some(c), Some(b)) = (class_of(&g.kind), bin_index(dist(g)?)) {
                acc[c][b].num_gt += 1;
            }
        }
        for (p, mi) in f.pred.iter().zip(m) {
            let Some(i) = *mi else { continue };
            let g = &f.gt[i];
            let (Some(c), Some(b)) = (class_of(&g.kind), bin_index(dist(g)?)) else {
                continue;
            };
            let a = &mut acc[c][b];
            let (pr, gr) = (range_of(p), range_of(g));
            a.range_err.push(pr - gr);
            let (px, pz) = horizontal(p);
            let (gx, gz) = horizontal(g);
            a.lateral
                .push(wrap_angle(px.atan2(pz) - gx.atan2(gz)).abs() * gr);
            a.elevation.push((p.location[1] - g.location[1]).abs());
            a.yaw.push(wrap_angle(p.rotation_y - g.rotation_y).abs());
            let vol = |o: &KittiObject| (o.h * o.w * o.l).max(1e-9);
            a.size.push((vol(p) / vol(g)).ln().abs());
        }
    }
    let pairs = acc
        .into_iter()
        .map(|row| {
            row.into_iter()
                .map(|mut a| {
                    let n = a.yaw.len();
                    let frac = |f: &dyn Fn(f64) -> bool| {
                        if n == 0 {
                            f64::NAN
                        } else {
                            a.yaw.iter().filter(|&&y| f(y)).count() as f64 / n as f64
                        }
                    };
                    let (within, across, reversed) = (
                        frac(&|y| y < 30f64.to_radians()),
                        frac(&|y| y > 60f64.to_radians() && y < 120f64.to_radians()),
                        frac(&|y| y > 150f64.to_radians()),
                    );
                    let mut abs_range: Vec<f64> = a.range_err.iter().map(|v| v.abs()).collect();
                    PairStats {
                        num_gt: a.num_gt,
                        num_matched: n,
                        range_bias: median(&mut a.range_err),
                        range_abs: median(&mut abs_range),
                        lateral_abs: median(&mut a.lateral),
                        elevation_abs: median(&mut a.elevation),
                        yaw_abs: median(&mut a.yaw),
                        yaw_within_30: within,
                        yaw_across: across,
                        yaw_reversed: reversed,
                        size_log_abs: median(&mut a.size),
                    }
                })
                .collect()
        })
        .collect();
    Ok(ErrorReport {
        spec: spec.clone(),
        sel: sel.clone(),
        classes,
        centres,
        rows,
        pairs,
        num_frames: frames.len(),
    })
}

fn num(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}

impl ErrorReport {
    /// The report as JSON (`data-specs/eval-json.md`, error analysis).
    pub fn to_json(&self) -> Value {
        let classes: Vec<Value> = self
            .classes
            .iter()
            .enumerate()
            .map(|(c, name)| {
                let rows: Vec<Value> = self
                    .rows
                    .iter()
                    .map(|r| {
                        json!({
                            "oracle": r.oracle.name(),
                            "ap": num(r.overall[c]),
                            "gain": num(r.overall[c] - self.rows[0].overall[c]),
                            "ap_per_bin": r.per_bin[c].iter().map(|v| v.map_or(Value::Null, num)).collect::<Vec<_>>(),
                        })
                    })
                    .collect();
                let pairs: Vec<Value> = self.pairs[c]
                    .iter()
                    .map(|p| {
                        json!({
                            "num_gt": p.num_gt,
                            "num_matched": p.num_matched,
                            "median_range_error_m": num(p.range_bias),
                            "median_abs_range_error_m": num(p.range_abs),
                            "median_abs_lateral_error_m": num(p.lateral_abs),
                            "median_abs_elevation_error_m": num(p.elevation_abs),
                            "median_abs_yaw_error_rad": num(p.yaw_abs),
                            "yaw_within_30deg": num(p.yaw_within_30),
                            "yaw_across_60_120deg": num(p.yaw_across),
                            "yaw_reversed": num(p.yaw_reversed),
                            "median_abs_log_volume_ratio": num(p.size_log_abs),
                        })
                    })
                    .collect();
                json!({"class": name, "oracles": rows, "pairs_per_bin": pairs})
            })
            .collect();
        json!({
            "analysis": "errors",
            "difficulty": self.sel.difficulty,
            "setting": self.sel.setting,
            "metric": self.sel.metric.name(),
            "ap_metric": self.sel.ap_metric.name(),
            "num_frames": self.num_frames,
            "bins": {
                "measure": self.spec.bins.measure.name(),
                "width": self.spec.bins.width,
                "centres": self.centres,
            },
            "matching": {
                "min_radius_m": self.spec.min_radius,
                "radius_fraction": self.spec.radius_fraction,
            },
            "classes": classes,
        })
    }

    /// The text tables: per class, the AP of every oracle (overall and per bin, with the gain
    /// over the predictions), then the pair statistics per bin.
    pub fn table(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let cell = |v: Option<f64>| match v {
            Some(x) if x.is_finite() => format!("{x:.2}"),
            _ => "-".into(),
        };
        for (c, name) in self.classes.iter().enumerate() {
            let _ = writeln!(
                s,
                "== {name}: {} {} AP|{} {} by oracle ({} frames; bins: {} distance, width {} m) ==",
                self.sel.setting,
                self.sel.metric.name(),
                self.sel.ap_metric.name(),
                self.sel.difficulty,
                self.num_frames,
                self.spec.bins.measure.name(),
                self.spec.bins.width
            );
            let _ = write!(s, "{:<16} {:>7} {:>7}", "oracle", "all", "gain");
            for x in &self.centres {
                let _ = write!(s, " {:>7}", format!("{x:.0}m"));
            }
            s.push('\n');
            for r in &self.rows {
                let gain = r.overall[c] - self.rows[0].overall[c];
                let _ = write!(
                    s,
                    "{:<16} {:>7} {:>7}",
                    r.oracle.name(),
                    cell(Some(r.overall[c])),
                    if r.oracle == Oracle::Predicted {
                        String::new()
                    } else {
                        format!("{gain:+.2}")
                    }
                );
                for v in &r.per_bin[c] {
                    let _ = write!(s, " {:>7}", cell(*v));
                }
                s.push('\n');
            }
            let stat = |label: &str, f: &dyn Fn(&PairStats) -> String| {
                let mut line = format!("{label:<32}");
                for p in &self.pairs[c] {
                    let _ = write!(line, " {:>7}", f(p));
                }
                line.push('\n');
                line
            };
            let _ = write!(s, "{:<32}", "matched pairs, by GT bin");
            for x in &self.centres {
                let _ = write!(s, " {:>7}", format!("{x:.0}m"));
            }
            s.push('\n');
            s.push_str(&stat("GT objects", &|p| p.num_gt.to_string()));
            s.push_str(&stat("matched", &|p| p.num_matched.to_string()));
            s.push_str(&stat("median range error (m)", &|p| {
                cell(Some(p.range_bias))
            }));
            s.push_str(&stat("median |range error| (m)", &|p| {
                cell(Some(p.range_abs))
            }));
            s.push_str(&stat("median |lateral error| (m)", &|p| {
                cell(Some(p.lateral_abs))
            }));
            s.push_str(&stat("median |elevation error| (m)", &|p| {
                cell(Some(p.elevation_abs))
            }));
            s.push_str(&stat("median |yaw error| (deg)", &|p| {
                cell(Some(p.yaw_abs.to_degrees()))
            }));
            s.push_str(&stat("yaw within 30° (%)", &|p| {
                cell(Some(100.0 * p.yaw_within_30))
            }));
            s.push_str(&stat("yaw across, 60°–120° (%)", &|p| {
                cell(Some(100.0 * p.yaw_across))
            }));
            s.push_str(&stat("yaw reversed, > 150° (%)", &|p| {
                cell(Some(100.0 * p.yaw_reversed))
            }));
            s.push_str(&stat("median |log volume ratio|", &|p| {
                cell(Some(p.size_log_abs))
            }));
            s.push('\n');
        }
        s
    }

    /// AP per range bin of one class, one curve per oracle.
    pub fn plot(&self, class: usize) -> cobev_viz::plot::LinePlot {
        let mut p = cobev_viz::plot::LinePlot::new(
            format!(
                "{}: {} AP|{} {} per oracle",
                self.classes[class],
                self.sel.metric.name(),
                self.sel.ap_metric.name(),
                self.sel.difficulty
            ),
            format!("{} distance (m)", self.spec.bins.measure.name()),
            "AP (%)",
        );
        for r in &self.rows {
            let pts: Vec<(f64, f64)> = self
                .centres
                .iter()
                .zip(&r.per_bin[class])
                .filter_map(|(x, v)| v.map(|v| (*x, v)))
                .collect();
            p.series
                .push(cobev_viz::plot::Series::new(r.oracle.name(), pts));
        }
        p.y_range = Some((0.0, 100.0));
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ApMetric, Metric};

    fn car(x: f64, z: f64) -> KittiObject {
        let u = 960.0 + 2000.0 * x / z;
        KittiObject {
            kind: "Car".into(),
            truncated: 0.0,
            occluded: 0,
            alpha: 0.2,
            bbox: [u - 40.0, 500.0, u + 40.0, 560.0],
            h: 1.5,
            w: 1.8,
            l: 4.2,
            location: [x, 1.6, z],
            rotation_y: 0.3,
            score: None,
        }
    }

    fn sel() -> ApSelect {
        ApSelect {
            difficulty: "moderate".into(),
            setting: "loose".into(),
            metric: Metric::D3,
            ap_metric: ApMetric::R40,
        }
    }

    /// 60 frames with a car at 20, 30, 40 and 50 m: the near two predicted exactly, the far
    /// two 8 % too far (range only), plus one confident false positive per frame.
    fn frames() -> Vec<FrameLabels> {
        (0..60)
            .map(|i| {
                let mut gt = Vec::new();
                let mut pred = Vec::new();
                for (k, &r) in [20.0, 30.0, 40.0, 50.0].iter().enumerate() {
                    let x = -4.0 + 2.0 * k as f64;
                    let g = car(x, r);
                    let mut p = g.clone();
                    if r > 35.0 {
                        p.location[0] *= 1.08;
                        p.location[2] *= 1.08;
                    }
                    p.score = Some(0.5 + 0.005 * i as f64 + 0.001 * k as f64);
                    gt.push(g);
                    pred.push(p);
                }
                let mut fp = car(-15.0, 25.0);
                fp.score = Some(0.9);
                pred.push(fp);
                FrameLabels {
                    id: format!("{i:06}"),
                    gt,
                    pred,
                    ..Default::default()
                }
            })
            .collect()
    }

    #[test]
    fn each_oracle_recovers_the_ap_of_its_error_only() {
        let cfg = EvalConfig::dair_v2x_i();
        let r = error_analysis(&frames(), &cfg, &ErrorSpec::default(), &sel()).unwrap();
        assert_eq!(r.centres, vec![20.0, 30.0, 40.0, 50.0]);
        let car = 0;
        let ap = |o: Oracle| r.rows.iter().find(|x| x.oracle == o).unwrap().overall[car];
        let bin =
            |o: Oracle, b: usize| r.rows.iter().find(|x| x.oracle == o).unwrap().per_bin[car][b];
        let base = ap(Oracle::Predicted);
        // Half the cars are misplaced in range and one detection in five is a false positive.
        assert!(base < 50.0, "{base}");
        assert!(bin(Oracle::Predicted, 2).unwrap() < 1.0);
        assert!(bin(Oracle::Predicted, 0).unwrap() > 90.0);
        // The range error costs the far bins' AP; nothing else does.
        assert!(ap(Oracle::Range) > base + 20.0, "{}", ap(Oracle::Range));
        assert!(bin(Oracle::Range, 2).unwrap() > 90.0);
        assert!(bin(Oracle::Range, 3).unwrap() > 90.0);
        for o in [Oracle::Lateral, Oracle::Size, Oracle::Yaw] {
            assert!(
                (ap(o) - base).abs() < 0.5,
                "{}: {} vs {base}",
                o.name(),
                ap(o)
            );
        }
        assert!((ap(Oracle::Centre) - ap(Oracle::Range)).abs() < 0.5);
        assert!(ap(Oracle::NoFalsePositives) > base);
        assert!(ap(Oracle::GeometryNoFalsePositives) > 99.0);
        // The pairs: all matched, +8 % range error in the far bins, none near.
        let p = &r.pairs[car];
        assert!(
            p.iter().all(|s| s.num_gt == 60 && s.num_matched == 60),
            "{p:?}"
        );
        assert!((p[2].range_bias - 0.08 * 40.0).abs() < 1e-6, "{:?}", p[2]);
        assert!(p[0].range_abs.abs() < 1e-9 && p[3].lateral_abs < 1e-6);
        let t = r.table();
        assert!(
            t.contains("geometry+no-fp") && t.contains("median range error"),
            "{t}"
        );
        let j = r.to_json();
        assert_eq!(j["classes"][0]["oracles"][1]["oracle"], "range");
        assert_eq!(j["classes"][0]["pairs_per_bin"][2]["num_matched"], 60);
    }

    #[test]
    fn matching_takes_the_nearest_free_gt_in_score_order_within_the_radius() {
        let mut f = FrameLabels {
            id: "x".into(),
            gt: vec![car(0.0, 20.0), car(3.0, 20.0)],
            ..Default::default()
        };
        let mut a = car(0.5, 20.0);
        a.score = Some(0.4);
        let mut b = car(0.4, 20.0);
        b.score = Some(0.9);
        let mut far = car(30.0, 20.0);
        far.score = Some(0.95);
        let mut ped = car(3.0, 20.0);
        ped.kind = "Pedestrian".into();
        ped.score = Some(0.99);
        f.pred = vec![a, b, far, ped];
        let cfg = EvalConfig::dair_v2x_i();
        let names = ClassNames::new(&cfg).unwrap();
        let class_of = |k: &str| cfg.class_index(names.mapped(k));
        let m = match_frame(&f, &class_of, &ErrorSpec::default());
        // b (higher score) takes the nearest GT 0; a is left with GT 1, 2.5 m away and within
        // 1 + 2.1 m; the far one and the other class match nothing.
        assert_eq!(m, vec![Some(1), Some(0), None, None]);
        let spec = ErrorSpec {
            radius_fraction: 2.0,
            ..Default::default()
        };
        assert!(spec
            .validate()
            .unwrap_err()
            .to_string()
            .contains("radius_fraction"));
    }
}
