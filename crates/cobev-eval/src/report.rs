//! Output of an [`EvalResult`]: the JSON of `data-specs/eval-json.md` and the printed tables
//! (the reference's `result_text` layout for AP, the official tool's columns for Rope3D).

use std::fmt::Write as _;

use serde_json::{json, Map, Value};

use crate::config::{ApMetric, Metric};
use crate::evaluate::EvalResult;
use crate::kitti_ap::ApResult;

/// Version of the JSON layout written by [`EvalResult::to_json`].
pub const SCHEMA_VERSION: u32 = 1;

fn num(v: f64) -> Value {
    // NaN/inf become null (JSON has no NaN).
    serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)
}

fn per_difficulty(ap: &ApResult, f: impl Fn(usize) -> f64) -> Value {
    let mut m = Map::new();
    for (d, name) in ap.difficulties.iter().enumerate() {
        m.insert(name.clone(), num(f(d)));
    }
    Value::Object(m)
}

impl ApResult {
    /// `{CLASS: {SETTING: {min_overlap, bbox, bev, 3d, aos?}}}` for one AP metric.
    pub fn ap_json(&self, am: ApMetric) -> Value {
        let mut classes = Map::new();
        for (c, cname) in self.classes.iter().enumerate() {
            let mut settings = Map::new();
            for (k, sname) in self.settings.iter().enumerate() {
                let o = self.min_overlaps[c][k];
                let mut s = Map::new();
                s.insert(
                    "min_overlap".into(),
                    json!({"bbox": o.bbox, "bev": o.bev, "3d": o.d3}),
                );
                for m in Metric::ALL {
                    s.insert(
                        m.name().into(),
                        per_difficulty(self, |d| self.ap(c, d, k, m, am)),
                    );
                }
                if self.aos_computed {
                    s.insert(
                        "aos".into(),
                        per_difficulty(self, |d| self.aos(c, d, k, am).unwrap_or(f64::NAN)),
                    );
                }
                settings.insert(sname.clone(), Value::Object(s));
            }
            classes.insert(cname.clone(), Value::Object(settings));
        }
        Value::Object(classes)
    }

    /// Mean over classes of the first setting (`Overall` of `kitti_eval`).
    pub fn overall_json(&self, am: ApMetric) -> Value {
        let mut m = Map::new();
        for metric in Metric::ALL {
            m.insert(
                metric.name().into(),
                per_difficulty(self, |d| self.overall(d, metric, am)),
            );
        }
        if self.aos_computed {
            m.insert(
                "aos".into(),
                per_difficulty(self, |d| self.overall_aos(d, am).unwrap_or(f64::NAN)),
            );
        }
        Value::Object(m)
    }

    /// The second return value of `kitti_eval` (`KITTI/Car_3D_moderate_strict`, …). The
    /// reference names setting 0 `strict` and every other `loose`; other setting names are
    /// used as they are.
    pub fn ret_dict(&self, am: ApMetric) -> Map<String, Value> {
        let mut r = Map::new();
        let tag = |m: Metric| match m {
            Metric::Bbox => "2D",
            Metric::Bev => "BEV",
            Metric::D3 => "3D",
        };
        for (c, cname) in self.classes.iter().enumerate() {
            for (k, sname) in self.settings.iter().enumerate() {
                for (d, dname) in self.difficulties.iter().enumerate() {
                    for m in Metric::ALL {
                        r.insert(
                            format!("KITTI/{cname}_{}_{dname}_{sname}", tag(m)),
                            num(self.ap(c, d, k, m, am)),
                        );
                    }
                }
            }
        }
        if self.classes.len() > 1 {
            for (d, dname) in self.difficulties.iter().enumerate() {
                for m in Metric::ALL {
                    r.insert(
                        format!("KITTI/Overall_{}_{dname}", tag(m)),
                        num(self.overall(d, m, am)),
                    );
                }
            }
        }
        r
    }

    /// Counts per class and difficulty.
    pub fn counts_json(&self) -> Value {
        let mut classes = Map::new();
        for (c, cname) in self.classes.iter().enumerate() {
            let mut ds = Map::new();
            for (d, dname) in self.difficulties.iter().enumerate() {
                ds.insert(
                    dname.clone(),
                    serde_json::to_value(self.counts[c][d]).unwrap(),
                );
            }
            classes.insert(cname.clone(), Value::Object(ds));
        }
        Value::Object(classes)
    }

    /// `{metric: {precision, recall, orientation: [c][d][k][41]}, num_thresholds: …}`.
    pub fn curves_json(&self) -> Value {
        let mut out = Map::new();
        for m in Metric::ALL {
            let pick = |f: &dyn Fn(&crate::kitti_ap::Curves) -> Value| -> Value {
                Value::Array(
                    self.curves
                        .iter()
                        .map(|cd| {
                            Value::Array(
                                cd.iter()
                                    .map(|ck| {
                                        Value::Array(
                                            ck.iter().map(|c4| f(&c4[m.index()])).collect(),
                                        )
                                    })
                                    .collect(),
                            )
                        })
                        .collect(),
                )
            };
            let arr = |v: &[f64]| Value::Array(v.iter().map(|&x| num(x)).collect());
            let mut mm = Map::new();
            mm.insert("precision".into(), pick(&|c| arr(&c.precision)));
            mm.insert("recall".into(), pick(&|c| arr(&c.recall)));
            if m == Metric::Bbox && self.aos_computed {
                mm.insert(
                    "orientation".into(),
                    pick(&|c| c.orientation.as_ref().map_or(Value::Null, |o| arr(o))),
                );
            }
            mm.insert("num_thresholds".into(), pick(&|c| json!(c.num_thresholds)));
            out.insert(m.name().into(), Value::Object(mm));
        }
        Value::Object(out)
    }

    /// The printed table of `kitti_eval` for one AP metric, byte for byte (`result_text`):
    /// AP with 4 decimals, AOS with 2.
    pub fn result_text(&self, am: ApMetric) -> String {
        let mut s = String::new();
        let row = |s: &mut String, label: &str, vals: Vec<f64>, dec: usize| {
            let v: Vec<String> = vals.iter().map(|x| format!("{x:.dec$}")).collect();
            let _ = writeln!(s, "{label}AP:{}", v.join(", "));
        };
        let nd = self.difficulties.len();
        for (c, cname) in self.classes.iter().enumerate() {
            for k in 0..self.settings.len() {
                let o = self.min_overlaps[c][k];
                let _ = writeln!(s, "{cname} AP@{:.2}, {:.2}, {:.2}:", o.bbox, o.bev, o.d3);
                for (m, label) in Metric::ALL.iter().zip(["bbox ", "bev  ", "3d   "]) {
                    row(
                        &mut s,
                        label,
                        (0..nd).map(|d| self.ap(c, d, k, *m, am)).collect(),
                        4,
                    );
                }
                if self.aos_computed {
                    row(
                        &mut s,
                        "aos  ",
                        (0..nd)
                            .map(|d| self.aos(c, d, k, am).unwrap_or(f64::NAN))
                            .collect(),
                        2,
                    );
                }
            }
        }
        if self.classes.len() > 1 {
            let _ = writeln!(s, "\nOverall AP@{}:", self.difficulties.join(", "));
            for (m, label) in Metric::ALL.iter().zip(["bbox ", "bev  ", "3d   "]) {
                row(
                    &mut s,
                    label,
                    (0..nd).map(|d| self.overall(d, *m, am)).collect(),
                    4,
                );
            }
            if self.aos_computed {
                row(
                    &mut s,
                    "aos  ",
                    (0..nd)
                        .map(|d| self.overall_aos(d, am).unwrap_or(f64::NAN))
                        .collect(),
                    2,
                );
            }
        }
        s
    }
}

impl EvalResult {
    /// The JSON document of `data-specs/eval-json.md` (per-match Rope3D terms excluded; see
    /// [`EvalResult::matches_json`]).
    pub fn to_json(&self) -> Value {
        let ap = &self.ap;
        let mut results = Map::new();
        for &am in &ap.ap_metrics {
            results.insert(
                am.name().into(),
                json!({
                    "ap": ap.ap_json(am),
                    "overall_strict_mean": ap.overall_json(am),
                    "ret_dict": Value::Object(ap.ret_dict(am)),
                }),
            );
        }
        let h = &self.config.headline;
        let k = self.config.setting_index(&h.setting).unwrap_or(0);
        let mut headline = Map::new();
        for (c, cname) in ap.classes.iter().enumerate() {
            headline.insert(
                cname.clone(),
                per_difficulty(ap, |d| ap.ap(c, d, k, h.metric, h.ap_metric)),
            );
        }
        let rope3d = if self.config.rope3d.is_some() {
            let sims: Vec<Value> = self
                .similarity
                .iter()
                .map(|s| {
                    let mut v = serde_json::to_value(s).unwrap();
                    if let Some(o) = v.as_object_mut() {
                        o.remove("matches");
                    }
                    v
                })
                .collect();
            json!({
                "similarity": sims,
                "rope_scores": serde_json::to_value(&self.rope_scores).unwrap(),
                "rope_weights_note": "Rope = (w_ap*AP + w_s*S)/(w_ap + w_s); the default 8:2 \
                    weights are from the Rope3D paper (CVPR 2022) and could not be verified \
                    against any source here",
            })
        } else {
            Value::Null
        };
        json!({
            "schema_version": SCHEMA_VERSION,
            "tool": format!("cobev-eval {}", env!("CARGO_PKG_VERSION")),
            "protocol": self.protocol.name(),
            "classes": ap.classes,
            "difficulties": ap.difficulties,
            "settings": ap.settings,
            "num_frames": self.num_frames,
            "num_gt_lines": self.num_gt_lines,
            "num_pred_lines": self.num_pred_lines,
            "aos_computed": ap.aos_computed,
            "rotated_iou_impl": "exact-f64",
            "headline": {
                "setting": h.setting,
                "metric": h.metric.name(),
                "ap_metric": h.ap_metric.name(),
                "ap": Value::Object(headline),
            },
            "counts": ap.counts_json(),
            "results": Value::Object(results),
            "curves": ap.curves_json(),
            "rope3d": rope3d,
            "config": serde_json::to_value(&self.config).unwrap(),
            "warnings": self.warnings,
        })
    }

    /// `{threshold: {class: [match terms…]}}` like the fixtures' `matches.json`.
    pub fn matches_json(&self) -> Value {
        let mut out = Map::new();
        for s in &self.similarity {
            let t = out
                .entry(format!("{}", s.iou_threshold))
                .or_insert_with(|| Value::Object(Map::new()));
            t.as_object_mut()
                .unwrap()
                .insert(s.class.clone(), serde_json::to_value(&s.matches).unwrap());
        }
        Value::Object(out)
    }

    /// The human-readable report: the AP tables in the reference layout (one per AP metric),
    /// the headline, and for Rope3D the similarity table and the Rope scores.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let ap = &self.ap;
        let _ = writeln!(
            s,
            "protocol {} · {} frames · {} GT lines · {} prediction lines · AOS {}",
            self.protocol.name(),
            self.num_frames,
            self.num_gt_lines,
            self.num_pred_lines,
            if ap.aos_computed {
                "computed"
            } else {
                "not computed"
            }
        );
        for &am in &ap.ap_metrics {
            let _ = writeln!(s, "\n==== AP|{} ====", am.name());
            s.push_str(&ap.result_text(am));
        }
        let h = &self.config.headline;
        if let Some(k) = self.config.setting_index(&h.setting) {
            let _ = writeln!(
                s,
                "\nheadline: {} {} AP|{} ({}):",
                h.setting,
                h.metric.name(),
                h.ap_metric.name(),
                ap.difficulties.join("/")
            );
            for (c, cname) in ap.classes.iter().enumerate() {
                let o = ap.min_overlaps[c][k].get(h.metric);
                let v: Vec<String> = (0..ap.difficulties.len())
                    .map(|d| format!("{:.2}", ap.ap(c, d, k, h.metric, h.ap_metric)))
                    .collect();
                let _ = writeln!(s, "  {cname:<12} @{o:.2}  {}", v.join(" / "));
            }
        }
        if !self.similarity.is_empty() {
            let _ = writeln!(
                s,
                "\n==== Rope3D similarity (official tool's terms; AGD is printed AGS there) ===="
            );
            let _ = writeln!(
                s,
                "{:<5} {:<12} {:>7} {:>7} {:>6} {:>6} {:>6} {:>6} {:>6} {:>7} {:>7} {:>7}",
                "IoU",
                "class",
                "matched",
                "in-rng",
                "ACS",
                "AOS",
                "AAS",
                "AGD",
                "S",
                "AGD4-m",
                "Q90-m",
                "Q99-m"
            );
            for r in &self.similarity {
                match &r.all {
                    Some(t) => {
                        let _ = writeln!(
                            s,
                            "{:<5} {:<12} {:>7} {:>7} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>7.3} {:>7.3} {:>7.3}",
                            r.iou_threshold, r.class, r.matched_count, r.count_in_range, t.acs, t.aos,
                            t.aas, t.agd, t.mean_s, t.agd4_abs_m, t.agd4_abs_q90_m, t.agd4_abs_q99_m
                        );
                    }
                    None => {
                        let _ = writeln!(
                            s,
                            "{:<5} {:<12} {:>7}  (no matches)",
                            r.iou_threshold, r.class, 0
                        );
                    }
                }
            }
            for r in &self.similarity {
                if r.all.is_none() {
                    continue;
                }
                let rows: Vec<String> = r
                    .by_distance
                    .iter()
                    .filter_map(|b| {
                        b.terms.as_ref().map(|t| {
                            format!("({:.0},{:.0}] n={} S={:.3}", b.lo, b.hi, b.count, t.mean_s)
                        })
                    })
                    .collect();
                let _ = writeln!(s, "  {} @{}: {}", r.class, r.iou_threshold, rows.join("  "));
            }
        }
        if !self.rope_scores.is_empty() {
            let _ = writeln!(
                s,
                "\n==== Rope score = ({}·AP3D + {}·S)/{} (weights from the Rope3D paper; not verifiable here) ====",
                self.rope_scores[0].weights[0],
                self.rope_scores[0].weights[1],
                self.rope_scores[0].weights[0] + self.rope_scores[0].weights[1]
            );
            for r in &self.rope_scores {
                let _ = writeln!(
                    s,
                    "  {:<6} ({:<11}) IoU {}: AP {:.2} ({} {}), S {:.2} → Rope {:.2}",
                    r.ap_class,
                    r.similarity_class,
                    r.iou_threshold,
                    r.ap,
                    r.setting,
                    r.difficulty,
                    r.s,
                    r.rope
                );
            }
        }
        if !self.warnings.is_empty() {
            let _ = writeln!(s, "\n{} warning(s):", self.warnings.len());
            for w in &self.warnings {
                let _ = writeln!(s, "  - {w}");
            }
        }
        s
    }
}
