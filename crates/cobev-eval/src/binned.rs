//! AP binned by object distance (paper Fig. depth-ap) or by camera height (Fig. height-ap),
//! with sample counts per bin, as JSON and as a PNG plot.
//!
//! **Bins** are centred on multiples of the width: the bin of value v is
//! `k = ⌊v/width + 1/2⌋` (with a 1e-9 guard against round-off), covering
//! `[(k − ½)·width, (k + ½)·width)` — the value at 50 m covers [45, 55).
//!
//! **Distance** ([`DistanceMeasure`]) is measured on each object's own box (bottom centre):
//! the camera range √(x² + z²) (default), the ego-frame forward distance x, or the ego BEV
//! radius √(x² + y²). GT and predictions are binned by the same measure.
//!
//! **Per-bin rule** (range): a GT outside the bin is *ignored* — neither a miss nor a match
//! target that could turn a prediction into a TP for this bin; a prediction outside the bin is
//! *dropped*. A prediction therefore counts in exactly one bin, the bin of its own distance,
//! and a GT is missed only in its own bin. A prediction matched to a GT just across a bin
//! edge is matched to an ignored GT in its bin (neither TP nor FP) while that GT is a miss in
//! its own bin: a depth error that crosses an edge costs one miss, once. Dropping the
//! out-of-bin GT instead would make such predictions FPs (counted twice); keeping all
//! predictions would count every prediction in every bin. With the rule chosen, the bins' TP
//! and FN partition the overall ones, so per-bin AP is the AP of that bin's objects.
//!
//! **Camera height**: whole frames are binned by their camera height (denorm `|d|/‖n‖`, or
//! the ego z = 0 plane of the calib); each bin is evaluated on its frames only.

use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};

use cobev_data::frames::transform_point;

use crate::config::{ApMetric, EvalConfig, Metric};
use crate::error::{EvalError, Result};
use crate::evaluate::decide_aos;
use crate::kitti_ap::{evaluate_ap, prepare_frames, ApResult, ClassNames, FrameScope};
use crate::labels::FrameLabels;

/// How far an object is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DistanceMeasure {
    /// √(x² + z²) of the camera-frame bottom centre (horizontal range from the camera).
    Camera,
    /// Ego-frame x of the bottom centre (DAIR-V2X-I virtual LiDAR forward axis; needs calib
    /// `Tr_velo_to_cam` or a denorm).
    EgoX,
    /// Ego-frame √(x² + y²) of the bottom centre (BEV radius from the ego origin).
    BevRadius,
}

impl DistanceMeasure {
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "camera" => DistanceMeasure::Camera,
            "ego-x" => DistanceMeasure::EgoX,
            "bev-radius" => DistanceMeasure::BevRadius,
            _ => return None,
        })
    }

    /// The distance of a camera-frame bottom centre `loc` by this measure; the ego-frame
    /// measures need the frame's camera→ego transform (`frame` names it in the error).
    pub fn distance(
        self,
        loc: &[f64; 3],
        cam2ego: Option<&cobev_data::frames::Mat4>,
        frame: &str,
    ) -> Result<f64> {
        object_distance(loc, self, cam2ego, frame)
    }

    pub fn name(self) -> &'static str {
        match self {
            DistanceMeasure::Camera => "camera",
            DistanceMeasure::EgoX => "ego-x",
            DistanceMeasure::BevRadius => "bev-radius",
        }
    }
}

/// What the bins are over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BinBy {
    Range,
    Height,
}

/// The binning of one analysis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BinSpec {
    pub by: BinBy,
    /// Only for [`BinBy::Range`].
    pub measure: DistanceMeasure,
    /// Bin width (m): 10 for range, 0.1 for height by default.
    pub width: f64,
    /// Lowest and highest bin centres; from the data when `None`.
    pub min_centre: Option<f64>,
    pub max_centre: Option<f64>,
}

/// Allowed bin widths (m).
pub const MIN_WIDTH: f64 = 1e-3;
pub const MAX_WIDTH: f64 = 1e4;
/// Allowed |min_centre|, |max_centre| (m).
pub const MAX_CENTRE: f64 = 1e6;

/// At most this many bins (a guard against a tiny width).
pub const MAX_BINS: usize = 2000;

impl BinSpec {
    pub fn range() -> Self {
        BinSpec {
            by: BinBy::Range,
            measure: DistanceMeasure::Camera,
            width: 10.0,
            min_centre: None,
            max_centre: None,
        }
    }

    pub fn height() -> Self {
        BinSpec {
            by: BinBy::Height,
            measure: DistanceMeasure::Camera,
            width: 0.1,
            min_centre: None,
            max_centre: None,
        }
    }

    pub fn validate(&self) -> Result<()> {
        // A width so small that v / width saturates the bin index would put every value in
        // one bin; ranges and camera heights are metres, so a millimetre is the floor.
        if !(MIN_WIDTH..=MAX_WIDTH).contains(&self.width) {
            return Err(EvalError::config(
                "width",
                format!("{} is outside [{MIN_WIDTH}, {MAX_WIDTH}] m", self.width),
            ));
        }
        for (f, v) in [
            ("min_centre", self.min_centre),
            ("max_centre", self.max_centre),
        ] {
            if let Some(v) = v {
                if !(v.is_finite() && v.abs() <= MAX_CENTRE) {
                    return Err(EvalError::config(
                        f,
                        format!("{v} is outside [-{MAX_CENTRE}, {MAX_CENTRE}] m"),
                    ));
                }
            }
        }
        if let (Some(a), Some(b)) = (self.min_centre, self.max_centre) {
            if b < a {
                return Err(EvalError::config(
                    "max_centre",
                    format!("{b} is below min_centre {a}"),
                ));
            }
        }
        Ok(())
    }

    /// Index of the bin holding `v`.
    pub fn bin_of(&self, v: f64) -> i64 {
        (v / self.width + 0.5 + 1e-9).floor() as i64
    }
}

/// One bin's evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct BinResult {
    pub centre: f64,
    pub lo: f64,
    pub hi: f64,
    /// Frames with at least one GT or prediction of an evaluated class in the bin (range) or
    /// frames in the bin (height).
    pub num_frames: usize,
    /// GT objects of each evaluated class in the bin (any difficulty).
    pub num_gt: Vec<usize>,
    /// Predictions of each evaluated class in the bin.
    pub num_pred: Vec<usize>,
    /// Reference frequency (e.g. training frames per camera-height bin), if given.
    pub frequency: Option<usize>,
    pub ap: ApResult,
}

/// A binned analysis.
#[derive(Debug, Clone, PartialEq)]
pub struct BinnedResult {
    pub spec: BinSpec,
    pub protocol: String,
    pub classes: Vec<String>,
    pub bins: Vec<BinResult>,
    /// Objects (range) or frames (height) outside the configured bin range.
    pub num_outside: usize,
    pub warnings: Vec<String>,
}

fn object_distance(
    loc: &[f64; 3],
    m: DistanceMeasure,
    cam2ego: Option<&cobev_data::frames::Mat4>,
    frame: &str,
) -> Result<f64> {
    Ok(match m {
        DistanceMeasure::Camera => (loc[0] * loc[0] + loc[2] * loc[2]).sqrt(),
        DistanceMeasure::EgoX | DistanceMeasure::BevRadius => {
            let c2e = cam2ego.ok_or_else(|| {
                EvalError::Missing(format!(
                    "frame {frame}: the `{}` distance needs the camera→ego transform (calib \
                     with Tr_velo_to_cam, or a denorm)",
                    m.name()
                ))
            })?;
            let p = transform_point(c2e, &(*loc).into());
            if m == DistanceMeasure::EgoX {
                p.x
            } else {
                (p.x * p.x + p.y * p.y).sqrt()
            }
        }
    })
}

/// Runs the binned analysis.
pub fn analyze(frames: &[FrameLabels], cfg: &EvalConfig, spec: &BinSpec) -> Result<BinnedResult> {
    cfg.validate()?;
    spec.validate()?;
    let mut warnings = Vec::new();
    let names = ClassNames::new(cfg)?;
    let aos = decide_aos(frames, cfg, &mut warnings);
    let prepared = prepare_frames(frames, cfg)?;
    let nc = cfg.classes.len();
    let class_of = |kind: &str| cfg.class_index(names.mapped(kind));

    // Bin index of every GT and prediction (range) or of every frame (height).
    let (gt_bins, dt_bins, frame_bins): (Vec<Vec<i64>>, Vec<Vec<i64>>, Vec<i64>) = match spec.by {
        BinBy::Range => {
            let mut g = Vec::with_capacity(frames.len());
            let mut d = Vec::with_capacity(frames.len());
            for f in frames {
                let c2e = f.cam2ego.as_ref();
                let mut gb = Vec::with_capacity(f.gt.len());
                for o in &f.gt {
                    // Only objects that can be valid GT need a distance.
                    gb.push(if class_of(&o.kind).is_some() {
                        spec.bin_of(object_distance(&o.location, spec.measure, c2e, &f.id)?)
                    } else {
                        i64::MIN
                    });
                }
                let mut db = Vec::with_capacity(f.pred.len());
                for o in &f.pred {
                    db.push(spec.bin_of(object_distance(&o.location, spec.measure, c2e, &f.id)?));
                }
                g.push(gb);
                d.push(db);
            }
            (g, d, Vec::new())
        }
        BinBy::Height => {
            let mut fb = Vec::with_capacity(frames.len());
            for f in frames {
                let h = f.camera_height().ok_or_else(|| {
                    EvalError::Missing(format!(
                        "frame {}: the camera-height analysis needs the frame's denorm or calib \
                         (pass --denorm DIR or --calib DIR)",
                        f.id
                    ))
                })?;
                fb.push(spec.bin_of(h));
            }
            (Vec::new(), Vec::new(), fb)
        }
    };

    // The bin range: configured, else from the evaluated-class objects / the frames.
    let mut lo = spec.min_centre.map(|c| spec.bin_of(c));
    let mut hi = spec.max_centre.map(|c| spec.bin_of(c));
    if lo.is_none() || hi.is_none() {
        let mut seen: Vec<i64> = Vec::new();
        match spec.by {
            BinBy::Range => {
                for (fi, f) in frames.iter().enumerate() {
                    for (i, o) in f.gt.iter().enumerate() {
                        if class_of(&o.kind).is_some() {
                            seen.push(gt_bins[fi][i]);
                        }
                    }
                    for (j, o) in f.pred.iter().enumerate() {
                        if class_of(&o.kind).is_some() {
                            seen.push(dt_bins[fi][j]);
                        }
                    }
                }
            }
            BinBy::Height => seen.extend(&frame_bins),
        }
        let (mn, mx) = (seen.iter().min().copied(), seen.iter().max().copied());
        lo = lo.or(mn);
        hi = hi.or(mx);
    }
    let (Some(lo), Some(hi)) = (lo, hi) else {
        return Err(EvalError::Missing(
            "nothing to bin: no GT or prediction of an evaluated class".into(),
        ));
    };
    if hi < lo {
        return Err(EvalError::config(
            "min_centre",
            "no bin lies in the configured range",
        ));
    }
    let nbins = (hi - lo + 1) as usize;
    if nbins > MAX_BINS {
        return Err(EvalError::config(
            "width",
            format!(
                "{nbins} bins of width {} (at most {MAX_BINS}); use a larger width or a range",
                spec.width
            ),
        ));
    }

    let mut num_outside = 0;
    match spec.by {
        BinBy::Range => {
            for (fi, f) in frames.iter().enumerate() {
                for (i, o) in f.gt.iter().enumerate() {
                    if class_of(&o.kind).is_some() && !(lo..=hi).contains(&gt_bins[fi][i]) {
                        num_outside += 1;
                    }
                }
                for (j, o) in f.pred.iter().enumerate() {
                    if class_of(&o.kind).is_some() && !(lo..=hi).contains(&dt_bins[fi][j]) {
                        num_outside += 1;
                    }
                }
            }
        }
        BinBy::Height => num_outside = frame_bins.iter().filter(|b| !(lo..=hi).contains(b)).count(),
    }

    let mut bins = Vec::with_capacity(nbins);
    for k in lo..=hi {
        let centre = k as f64 * spec.width;
        let mut num_gt = vec![0; nc];
        let mut num_pred = vec![0; nc];
        let (ap, num_frames) = match spec.by {
            BinBy::Range => {
                let mut nf = 0;
                let scopes: Vec<FrameScope> = frames
                    .iter()
                    .enumerate()
                    .map(|(fi, f)| {
                        let gt: Vec<bool> = gt_bins[fi].iter().map(|&b| b == k).collect();
                        let dt: Vec<bool> = dt_bins[fi].iter().map(|&b| b == k).collect();
                        let mut any = false;
                        for (i, o) in f.gt.iter().enumerate() {
                            if let (true, Some(c)) = (gt[i], class_of(&o.kind)) {
                                num_gt[c] += 1;
                                any = true;
                            }
                        }
                        for (j, o) in f.pred.iter().enumerate() {
                            if let (true, Some(c)) = (dt[j], class_of(&o.kind)) {
                                num_pred[c] += 1;
                                any = true;
                            }
                        }
                        nf += usize::from(any);
                        FrameScope { gt, dt }
                    })
                    .collect();
                (evaluate_ap(&prepared, cfg, None, Some(&scopes), aos)?, nf)
            }
            BinBy::Height => {
                let subset: Vec<usize> = (0..frames.len())
                    .filter(|&fi| frame_bins[fi] == k)
                    .collect();
                for &fi in &subset {
                    for o in &frames[fi].gt {
                        if let Some(c) = class_of(&o.kind) {
                            num_gt[c] += 1;
                        }
                    }
                    for o in &frames[fi].pred {
                        if let Some(c) = class_of(&o.kind) {
                            num_pred[c] += 1;
                        }
                    }
                }
                let n = subset.len();
                (evaluate_ap(&prepared, cfg, Some(&subset), None, aos)?, n)
            }
        };
        bins.push(BinResult {
            centre,
            lo: centre - spec.width / 2.0,
            hi: centre + spec.width / 2.0,
            num_frames,
            num_gt,
            num_pred,
            frequency: None,
            ap,
        });
    }
    if num_outside > 0 {
        warnings.push(format!(
            "{num_outside} {} outside the bins {}…{} are not counted",
            if spec.by == BinBy::Range {
                "objects"
            } else {
                "frames"
            },
            lo as f64 * spec.width,
            hi as f64 * spec.width
        ));
    }
    for w in &warnings {
        tracing::warn!("{w}");
    }
    Ok(BinnedResult {
        spec: spec.clone(),
        protocol: cfg.protocol.name().to_string(),
        classes: cfg.classes.clone(),
        bins,
        num_outside,
        warnings,
    })
}

/// Which AP a plot or a summary shows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ApSelect {
    pub difficulty: String,
    pub setting: String,
    pub metric: Metric,
    pub ap_metric: ApMetric,
}

impl ApSelect {
    /// The headline AP of a config at the moderate difficulty (the paper figures' choice).
    pub fn headline(cfg: &EvalConfig) -> Self {
        ApSelect {
            difficulty: "moderate".into(),
            setting: cfg.headline.setting.clone(),
            metric: cfg.headline.metric,
            ap_metric: cfg.headline.ap_metric,
        }
    }
}

impl BinnedResult {
    /// Adds reference frequencies: `values` are binned like the analysis (e.g. the camera
    /// heights of the training frames).
    pub fn set_frequency(&mut self, values: &[f64]) {
        for b in &mut self.bins {
            let k = self.spec.bin_of(b.centre);
            b.frequency = Some(values.iter().filter(|&&v| self.spec.bin_of(v) == k).count());
        }
    }

    /// (bin centre, AP) of one class; bins without valid GT of the class are left out.
    pub fn series(&self, class: &str, sel: &ApSelect) -> Vec<(f64, f64)> {
        let mut out = Vec::new();
        for b in &self.bins {
            let Some(c) =
                b.ap.classes
                    .iter()
                    .position(|x| x.eq_ignore_ascii_case(class))
            else {
                continue;
            };
            let Some(d) = b.ap.difficulties.iter().position(|x| *x == sel.difficulty) else {
                continue;
            };
            if b.ap.counts[c][d].num_valid_gt == 0 {
                continue;
            }
            if let Some(v) = b.ap.ap_by_name(
                class,
                &sel.difficulty,
                &sel.setting,
                sel.metric,
                sel.ap_metric,
            ) {
                out.push((b.centre, v));
            }
        }
        out
    }

    /// The JSON of `data-specs/eval-json.md` (binned analysis section).
    pub fn to_json(&self, sel: &ApSelect) -> Value {
        let bins: Vec<Value> = self
            .bins
            .iter()
            .map(|b| {
                let mut results = Map::new();
                for &am in &b.ap.ap_metrics {
                    results.insert(am.name().into(), b.ap.ap_json(am));
                }
                let mut selected = Map::new();
                for (c, cname) in b.ap.classes.iter().enumerate() {
                    let d = b.ap.difficulties.iter().position(|x| *x == sel.difficulty);
                    let k = b.ap.settings.iter().position(|x| *x == sel.setting);
                    let v = match (d, k) {
                        (Some(d), Some(k)) if b.ap.counts[c][d].num_valid_gt > 0 => {
                            json!(b.ap.ap(c, d, k, sel.metric, sel.ap_metric))
                        }
                        _ => Value::Null,
                    };
                    selected.insert(cname.clone(), v);
                }
                json!({
                    "centre": b.centre,
                    "lo": b.lo,
                    "hi": b.hi,
                    "num_frames": b.num_frames,
                    "num_gt": self.classes.iter().cloned().zip(b.num_gt.iter().map(|&n| json!(n))).collect::<Map<String, Value>>(),
                    "num_pred": self.classes.iter().cloned().zip(b.num_pred.iter().map(|&n| json!(n))).collect::<Map<String, Value>>(),
                    "frequency": b.frequency,
                    "counts": b.ap.counts_json(),
                    "selected_ap": Value::Object(selected),
                    "results": Value::Object(results),
                })
            })
            .collect();
        json!({
            "schema_version": crate::report::SCHEMA_VERSION,
            "tool": format!("cobev-eval {}", env!("CARGO_PKG_VERSION")),
            "analysis": match self.spec.by { BinBy::Range => "range", BinBy::Height => "height" },
            "protocol": self.protocol,
            "measure": match self.spec.by {
                BinBy::Range => Value::String(self.spec.measure.name().into()),
                BinBy::Height => Value::String("camera-height".into()),
            },
            "width": self.spec.width,
            "bin_rule": match self.spec.by {
                BinBy::Range => "bins [c - w/2, c + w/2) on each object's own distance; GT outside the bin ignored (not missed), predictions outside dropped",
                BinBy::Height => "frames binned by camera height [c - w/2, c + w/2); each bin evaluated on its frames",
            },
            "selected": serde_json::to_value(sel).unwrap(),
            "num_outside": self.num_outside,
            "bins": bins,
            "warnings": self.warnings,
        })
    }

    /// The plot: one AP curve per class over the bin centres, and the per-bin sample counts
    /// (GT of all evaluated classes, or the reference frequency when set) as bars.
    pub fn plot(&self, sel: &ApSelect) -> cobev_viz::plot::LinePlot {
        let what = match self.spec.by {
            BinBy::Range => format!(
                "{} distance (m), {} m bins",
                self.spec.measure.name(),
                self.spec.width
            ),
            BinBy::Height => format!("camera height (m), {} m bins", self.spec.width),
        };
        let mut p = cobev_viz::plot::LinePlot::new(
            format!(
                "{} AP{}|{} {} {} by {}",
                self.protocol,
                sel.metric.name().to_uppercase(),
                sel.ap_metric.name(),
                sel.setting,
                sel.difficulty,
                match self.spec.by {
                    BinBy::Range => "range",
                    BinBy::Height => "camera height",
                }
            ),
            what,
            "AP (%)",
        );
        for c in &self.classes {
            p.series
                .push(cobev_viz::plot::Series::new(c.clone(), self.series(c, sel)));
        }
        let freq = self.bins.iter().all(|b| b.frequency.is_some()) && !self.bins.is_empty();
        let bars: Vec<(f64, f64)> = self
            .bins
            .iter()
            .map(|b| {
                let n = if freq {
                    b.frequency.unwrap_or(0)
                } else {
                    b.num_gt.iter().sum()
                };
                (b.centre, n as f64)
            })
            .collect();
        p.bars = Some(cobev_viz::plot::Series::new(
            if freq {
                "reference frames per bin"
            } else {
                "GT objects per bin"
            },
            bars,
        ));
        p.y_range = Some((0.0, 100.0));
        p
    }

    /// Writes the plot as a PNG (atomically).
    pub fn save_png(&self, sel: &ApSelect, path: &std::path::Path) -> Result<()> {
        self.plot(sel).save_png(path, 1200, 700)?;
        Ok(())
    }

    /// A text table: one row per bin with counts and the selected AP per class.
    pub fn table(&self, sel: &ApSelect) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = write!(s, "{:>9} {:>17} {:>7}", "centre", "bin", "frames");
        for c in &self.classes {
            let _ = write!(s, " {:>8} {:>9}", format!("n_{c}"), format!("AP_{c}"));
        }
        if self.bins.iter().any(|b| b.frequency.is_some()) {
            let _ = write!(s, " {:>9}", "frequency");
        }
        s.push('\n');
        for b in &self.bins {
            let _ = write!(
                s,
                "{:>9.3} {:>17} {:>7}",
                b.centre,
                format!("[{:.2}, {:.2})", b.lo, b.hi),
                b.num_frames
            );
            for c in 0..self.classes.len() {
                let d = b.ap.difficulties.iter().position(|x| *x == sel.difficulty);
                let k = b.ap.settings.iter().position(|x| *x == sel.setting);
                let ap = match (d, k) {
                    (Some(d), Some(k)) if b.ap.counts[c][d].num_valid_gt > 0 => {
                        format!("{:.2}", b.ap.ap(c, d, k, sel.metric, sel.ap_metric))
                    }
                    _ => "-".into(),
                };
                let _ = write!(s, " {:>8} {:>9}", b.num_gt[c], ap);
            }
            if let Some(f) = b.frequency {
                let _ = write!(s, " {f:>9}");
            }
            s.push('\n');
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_are_centred_on_multiples() {
        let r = BinSpec::range();
        assert_eq!(r.bin_of(45.0), 5);
        assert_eq!(r.bin_of(54.999), 5);
        assert_eq!(r.bin_of(55.0), 6);
        assert_eq!(r.bin_of(4.9), 0);
        let h = BinSpec::height();
        assert_eq!(h.bin_of(6.95), 70);
        assert_eq!(h.bin_of(7.049), 70);
        assert_eq!(h.bin_of(7.05), 71);
        assert!(BinSpec {
            width: 0.0,
            ..BinSpec::range()
        }
        .validate()
        .is_err());
    }

    #[test]
    fn a_width_that_would_saturate_the_bin_index_is_refused() {
        // 1e-300 made every value's index i64::MAX: one bin holding everything.
        for w in [1e-300, 1e-4, 1e5, f64::NAN, f64::INFINITY, -1.0] {
            let e = BinSpec {
                width: w,
                ..BinSpec::range()
            }
            .validate()
            .unwrap_err()
            .to_string();
            assert!(
                e.contains("width") && e.contains("[0.001, 10000]"),
                "{w}: {e}"
            );
        }
        let e = BinSpec {
            max_centre: Some(1e300),
            ..BinSpec::range()
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(e.contains("max_centre") && e.contains("1000000"), "{e}");
        BinSpec {
            width: 1e-3,
            ..BinSpec::height()
        }
        .validate()
        .unwrap();
    }
}
