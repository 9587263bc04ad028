//! Typed evaluation configuration with the benchmark presets (see `docs/evaluation.md`).
//!
//! Presets reproduce the evaluators the benchmarks use: [`EvalConfig::dair_v2x_i`] and
//! [`EvalConfig::kitti`] are `kitti_eval` of BEVHeight/CoBEV with classes Car, Pedestrian,
//! Cyclist; [`EvalConfig::rope3d`] is the same AP evaluator with classes Car, Bus plus the
//! official Rope3D similarity metrics. Every value can be changed; [`EvalConfig::validate`]
//! names the first bad field and its allowed range.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{EvalError, Result};

/// Which benchmark a config reproduces (recorded in the output; `Custom` for edited configs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Protocol {
    #[serde(rename = "dair-v2x-i")]
    DairV2xI,
    #[serde(rename = "rope3d")]
    Rope3d,
    #[serde(rename = "kitti")]
    Kitti,
    #[serde(rename = "custom")]
    Custom,
}

impl Protocol {
    pub fn name(self) -> &'static str {
        match self {
            Protocol::DairV2xI => "dair-v2x-i",
            Protocol::Rope3d => "rope3d",
            Protocol::Kitti => "kitti",
            Protocol::Custom => "custom",
        }
    }

    pub fn parse(s: &str) -> Option<Protocol> {
        Some(match s.to_ascii_lowercase().as_str() {
            "dair-v2x-i" | "dair" | "dair-v2x" => Protocol::DairV2xI,
            "rope3d" => Protocol::Rope3d,
            "kitti" => Protocol::Kitti,
            "custom" => Protocol::Custom,
            _ => return None,
        })
    }
}

/// The three overlap measures of the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Metric {
    /// Axis-aligned 2D image boxes.
    #[serde(rename = "bbox")]
    Bbox,
    /// Rotated bird's-eye-view footprints on camera (x, z).
    #[serde(rename = "bev")]
    Bev,
    /// Rotated BEV intersection × vertical overlap, over the union volume.
    #[serde(rename = "3d")]
    D3,
}

impl Metric {
    pub const ALL: [Metric; 3] = [Metric::Bbox, Metric::Bev, Metric::D3];

    pub fn name(self) -> &'static str {
        match self {
            Metric::Bbox => "bbox",
            Metric::Bev => "bev",
            Metric::D3 => "3d",
        }
    }

    pub fn parse(s: &str) -> Option<Metric> {
        Some(match s.to_ascii_lowercase().as_str() {
            "bbox" | "2d" => Metric::Bbox,
            "bev" => Metric::Bev,
            "3d" => Metric::D3,
            _ => return None,
        })
    }

    pub(crate) fn index(self) -> usize {
        self as usize
    }
}

/// How AP is read off the 41-point precision curve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum ApMetric {
    /// Mean of the precision at recall positions 1…40 (position 0 excluded).
    R40,
    /// Mean of the precision at positions 0, 4, …, 40.
    R11,
}

impl ApMetric {
    pub fn name(self) -> &'static str {
        match self {
            ApMetric::R40 => "R40",
            ApMetric::R11 => "R11",
        }
    }

    pub fn parse(s: &str) -> Option<ApMetric> {
        Some(match s.to_ascii_uppercase().as_str() {
            "R40" => ApMetric::R40,
            "R11" => ApMetric::R11,
            _ => return None,
        })
    }
}

/// Minimum overlaps of one class; a match needs overlap **>** the value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Overlaps {
    pub bbox: f64,
    pub bev: f64,
    #[serde(rename = "3d")]
    pub d3: f64,
}

impl Overlaps {
    pub fn get(&self, m: Metric) -> f64 {
        match m {
            Metric::Bbox => self.bbox,
            Metric::Bev => self.bev,
            Metric::D3 => self.d3,
        }
    }
}

/// A named set of per-class minimum overlaps (`kitti_eval`'s "strict" and "loose").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OverlapSetting {
    pub name: String,
    /// Class name (as in [`EvalConfig::classes`]) → thresholds.
    pub overlaps: BTreeMap<String, Overlaps>,
}

/// One difficulty level of `clean_data`. A GT of the class is ignored when
/// `occluded > max_occlusion`, `truncated > max_truncation` or `2D height <= min_height`; a
/// detection is ignored when its 2D height `< min_height`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Difficulty {
    pub name: String,
    pub min_height: f64,
    pub max_occlusion: i32,
    pub max_truncation: f64,
}

/// When orientation similarity (AOS) is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AosMode {
    /// The reference's switch: some prediction frame is non-empty and the first GT frame whose
    /// first object has alpha ≠ −10 exists.
    Auto,
    Always,
    Never,
}

/// Precision of the box parameters fed to the rotated IoU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IouInput {
    /// (x, z, l, w, ry) rounded to float32 first, as `rotate_iou_gpu_eval` does
    /// (`astype(np.float32)`); the geometry itself stays exact f64. Matches the reference's
    /// overlaps to ~1e-8 away from its float32 kernel noise.
    F32,
    /// The parameters as read (f64): the exact IoU of the labelled boxes.
    F64,
}

/// Which folder decides the evaluated frames when loading prediction/GT folders.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IdsFrom {
    /// Every GT file is a frame; a missing prediction file means no detections (warned).
    Gt,
    /// The reference rule (`get_label_annos`): ids are the `^\d{6}.txt$` files of the
    /// prediction folder and GT is read for those; a GT frame without a prediction file is
    /// silently not evaluated, a prediction without GT is an error.
    Pred,
}

/// One (AP class, similarity class) pair of the Rope score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RopePair {
    pub ap_class: String,
    pub similarity_class: String,
}

/// The official Rope3D similarity tool (`run_eval_distance_v2x_ground_4categories.py`) and the
/// Rope score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rope3dConfig {
    /// 2D-IoU thresholds of the match (strict `>`), one similarity evaluation each.
    pub iou_thresholds: Vec<f64>,
    /// Coarse classes evaluated one at a time.
    pub classes: Vec<String>,
    /// Class map (preset name or JSON path) folding type names into `classes`; a name that is
    /// already one of `classes` (case-insensitive) is kept as is.
    pub class_map: String,
    /// Objects need `h > min_height_m` (every class) and `z > 0`, GT and predictions alike.
    pub min_height_m: f64,
    /// The class whose predictions get the GT's ry before any term is computed.
    pub pedestrian_class: String,
    /// Edges of the per-distance table on √(x_gt² + z_gt²); bins are (lo, hi].
    pub distance_edges: Vec<f64>,
    /// Rope = (w_ap·AP + w_s·S)/(w_ap + w_s). 8:2 is from the Rope3D paper (from memory in the
    /// fixtures' README; not verifiable from any source here).
    pub rope_weights: [f64; 2],
    pub rope_pairs: Vec<RopePair>,
    /// Which difficulty's 3D AP enters the Rope score (the papers do not say).
    pub rope_difficulty: String,
    pub rope_ap_metric: ApMetric,
    /// Optional ROI mask: one mask image for every frame, or the official `mask/` folder whose
    /// `<fx>*.jpg` file is picked per frame from the calib's first value. `None` (the CoBEV
    /// pipeline) applies no ROI filter.
    pub roi_mask: Option<PathBuf>,
}

impl Default for Rope3dConfig {
    fn default() -> Self {
        Rope3dConfig {
            iou_thresholds: vec![0.5, 0.7],
            classes: ["car", "big_vehicle", "cyclist", "pedestrian"]
                .map(String::from)
                .to_vec(),
            class_map: "rope3d-coarse".into(),
            min_height_m: 1.0,
            pedestrian_class: "pedestrian".into(),
            distance_edges: vec![0.0, 30.0, 60.0, 90.0, 120.0],
            rope_weights: [8.0, 2.0],
            rope_pairs: vec![
                RopePair {
                    ap_class: "Car".into(),
                    similarity_class: "car".into(),
                },
                RopePair {
                    ap_class: "Bus".into(),
                    similarity_class: "big_vehicle".into(),
                },
            ],
            rope_difficulty: "moderate".into(),
            rope_ap_metric: ApMetric::R40,
            roi_mask: None,
        }
    }
}

/// The whole evaluation configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    pub protocol: Protocol,
    /// Evaluated classes; GT and prediction types are compared case-insensitively.
    pub classes: Vec<String>,
    /// Overlap settings, evaluated one after the other (`strict`, `loose`). The first one is
    /// the setting the `Overall` means use, as in `kitti_eval`.
    pub settings: Vec<OverlapSetting>,
    /// Class → GT type names ignored (neither missed nor matched) for it: Van for Car,
    /// Person_sitting for Pedestrian.
    pub neighbours: BTreeMap<String, Vec<String>>,
    pub difficulties: Vec<Difficulty>,
    /// GT type (exact, case-sensitive) of don't-care regions; they only act in the bbox metric.
    pub dontcare: String,
    pub ap_metrics: Vec<ApMetric>,
    pub aos: AosMode,
    pub ids_from: IdsFrom,
    /// Optional class map (preset or JSON path) applied to GT and prediction types before the
    /// AP evaluation; names without an entry are kept unchanged.
    pub class_map: Option<String>,
    /// Precision of the rotated-IoU inputs (BEV and the BEV part of 3D).
    pub rotated_iou_input: IouInput,
    /// The setting/metric/difficulty of the benchmark's headline number.
    pub headline: Headline,
    /// Rope3D similarity metrics; `None` for DAIR-V2X-I and KITTI.
    pub rope3d: Option<Rope3dConfig>,
}

/// Which AP a benchmark reports (printed first, recorded in the JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Headline {
    pub setting: String,
    pub metric: Metric,
    pub ap_metric: ApMetric,
}

fn kitti_difficulties() -> Vec<Difficulty> {
    [
        ("easy", 40.0, 0, 0.15),
        ("moderate", 25.0, 1, 0.3),
        ("hard", 25.0, 2, 0.5),
    ]
    .iter()
    .map(|&(n, h, o, t)| Difficulty {
        name: n.into(),
        min_height: h,
        max_occlusion: o,
        max_truncation: t,
    })
    .collect()
}

fn ov(bbox: f64, bev: f64, d3: f64) -> Overlaps {
    Overlaps { bbox, bev, d3 }
}

/// `kitti_eval`'s `min_overlaps` columns (Car, Pedestrian, Cyclist, Bus, Person_sitting):
/// strict = overlap_0_7, loose = overlap_0_5.
fn kitti_eval_overlaps(class: &str) -> Option<(Overlaps, Overlaps)> {
    Some(match class {
        "Car" | "Bus" => (ov(0.7, 0.7, 0.7), ov(0.7, 0.5, 0.5)),
        "Pedestrian" | "Cyclist" | "Person_sitting" => (ov(0.5, 0.5, 0.5), ov(0.5, 0.25, 0.25)),
        _ => return None,
    })
}

fn kitti_eval_settings(classes: &[&str]) -> Vec<OverlapSetting> {
    let mut strict = BTreeMap::new();
    let mut loose = BTreeMap::new();
    for c in classes {
        let (s, l) = kitti_eval_overlaps(c).expect("preset class has kitti_eval overlaps");
        strict.insert(c.to_string(), s);
        loose.insert(c.to_string(), l);
    }
    vec![
        OverlapSetting {
            name: "strict".into(),
            overlaps: strict,
        },
        OverlapSetting {
            name: "loose".into(),
            overlaps: loose,
        },
    ]
}

fn kitti_neighbours() -> BTreeMap<String, Vec<String>> {
    BTreeMap::from([
        ("Car".to_string(), vec!["Van".to_string()]),
        ("Pedestrian".to_string(), vec!["Person_sitting".to_string()]),
    ])
}

impl EvalConfig {
    /// DAIR-V2X-I as BEVHeight/CoBEV evaluate it: `kitti_eval`, classes Car, Pedestrian,
    /// Cyclist, strict and loose overlaps, R40 (R11 also reported). The paper's numbers are
    /// the loose 3D AP|R40.
    pub fn dair_v2x_i() -> Self {
        let classes = ["Car", "Pedestrian", "Cyclist"];
        EvalConfig {
            protocol: Protocol::DairV2xI,
            classes: classes.map(String::from).to_vec(),
            settings: kitti_eval_settings(&classes),
            neighbours: kitti_neighbours(),
            difficulties: kitti_difficulties(),
            dontcare: "DontCare".into(),
            ap_metrics: vec![ApMetric::R40, ApMetric::R11],
            aos: AosMode::Auto,
            ids_from: IdsFrom::Gt,
            class_map: None,
            rotated_iou_input: IouInput::F32,
            headline: Headline {
                setting: "loose".into(),
                metric: Metric::D3,
                ap_metric: ApMetric::R40,
            },
            rope3d: None,
        }
    }

    /// The KITTI object benchmark settings of the same evaluator (strict = the official KITTI
    /// thresholds Car 0.7, Pedestrian/Cyclist 0.5); headline strict 3D AP|R40.
    pub fn kitti() -> Self {
        EvalConfig {
            protocol: Protocol::Kitti,
            headline: Headline {
                setting: "strict".into(),
                metric: Metric::D3,
                ap_metric: ApMetric::R40,
            },
            ..Self::dair_v2x_i()
        }
    }

    /// Rope3D as CoBEV/BEVHeight evaluate it (`kitti_eval` with classes Car, Bus on the
    /// rope3d-kitti export: strict = IoU 0.7, loose = IoU 0.5), plus the official similarity
    /// metrics and the Rope score. No ROI mask, like the CoBEV pipeline.
    pub fn rope3d() -> Self {
        let classes = ["Car", "Bus"];
        EvalConfig {
            protocol: Protocol::Rope3d,
            classes: classes.map(String::from).to_vec(),
            settings: kitti_eval_settings(&classes),
            neighbours: BTreeMap::from([("Car".to_string(), vec!["Van".to_string()])]),
            difficulties: kitti_difficulties(),
            dontcare: "DontCare".into(),
            ap_metrics: vec![ApMetric::R40, ApMetric::R11],
            aos: AosMode::Auto,
            ids_from: IdsFrom::Gt,
            class_map: None,
            rotated_iou_input: IouInput::F32,
            headline: Headline {
                setting: "loose".into(),
                metric: Metric::D3,
                ap_metric: ApMetric::R40,
            },
            rope3d: Some(Rope3dConfig::default()),
        }
    }

    pub fn preset(p: Protocol) -> Self {
        match p {
            Protocol::DairV2xI => Self::dair_v2x_i(),
            Protocol::Rope3d => Self::rope3d(),
            Protocol::Kitti => Self::kitti(),
            Protocol::Custom => EvalConfig {
                protocol: Protocol::Custom,
                ..Self::kitti()
            },
        }
    }

    /// Reads a JSON config and validates it.
    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = cobev_data::error::read_text(path)?;
        let cfg: EvalConfig = cobev_data::error::parse_json_object(&text, path)?;
        cfg.validate()
            .map_err(|e| EvalError::Data(cobev_data::DataError::invalid(path, e.to_string())))?;
        Ok(cfg)
    }

    pub fn class_index(&self, name: &str) -> Option<usize> {
        self.classes
            .iter()
            .position(|c| c.eq_ignore_ascii_case(name))
    }

    pub fn setting_index(&self, name: &str) -> Option<usize> {
        self.settings.iter().position(|s| s.name == name)
    }

    pub fn difficulty_index(&self, name: &str) -> Option<usize> {
        self.difficulties.iter().position(|d| d.name == name)
    }

    /// Checks every field; the error names the first bad one and the allowed values.
    pub fn validate(&self) -> Result<()> {
        let err = |f: String, m: String| Err(EvalError::config(f, m));
        if self.classes.is_empty() {
            return err("classes".into(), "at least one class is needed".into());
        }
        for (i, c) in self.classes.iter().enumerate() {
            if c.trim().is_empty() {
                return err(format!("classes[{i}]"), "empty class name".into());
            }
            if self.classes[..i].iter().any(|o| o.eq_ignore_ascii_case(c)) {
                return err(
                    format!("classes[{i}]"),
                    format!("`{c}` is listed twice (names are case-insensitive)"),
                );
            }
        }
        if self.settings.is_empty() {
            return err(
                "settings".into(),
                "at least one overlap setting is needed".into(),
            );
        }
        for (k, s) in self.settings.iter().enumerate() {
            if self.settings[..k].iter().any(|o| o.name == s.name) {
                return err(
                    format!("settings[{k}].name"),
                    format!("`{}` is used twice", s.name),
                );
            }
            for c in &self.classes {
                let Some(o) = s.overlaps.get(c) else {
                    return err(
                        format!("settings[{k}].overlaps"),
                        format!("no thresholds for class `{c}`"),
                    );
                };
                for m in Metric::ALL {
                    let v = o.get(m);
                    if !(0.0..1.0).contains(&v) {
                        return err(
                            format!("settings[{k}].overlaps.{c}.{}", m.name()),
                            format!("{v} is outside [0, 1)"),
                        );
                    }
                }
            }
            for c in s.overlaps.keys() {
                if !self.classes.contains(c) {
                    return err(
                        format!("settings[{k}].overlaps.{c}"),
                        format!("`{c}` is not one of classes {:?}", self.classes),
                    );
                }
            }
        }
        for c in self.neighbours.keys() {
            if !self.classes.contains(c) {
                return err(
                    format!("neighbours.{c}"),
                    format!("`{c}` is not one of classes {:?}", self.classes),
                );
            }
        }
        if self.difficulties.is_empty() {
            return err("difficulties".into(), "at least one level is needed".into());
        }
        for (d, l) in self.difficulties.iter().enumerate() {
            if !(l.min_height.is_finite() && l.min_height >= 0.0) {
                return err(
                    format!("difficulties[{d}].min_height"),
                    format!("{} is outside [0, ∞)", l.min_height),
                );
            }
            if !(l.max_truncation.is_finite() && l.max_truncation >= 0.0) {
                return err(
                    format!("difficulties[{d}].max_truncation"),
                    format!("{} is outside [0, ∞)", l.max_truncation),
                );
            }
            if l.max_occlusion < 0 {
                return err(
                    format!("difficulties[{d}].max_occlusion"),
                    format!("{} is outside [0, ∞)", l.max_occlusion),
                );
            }
            if self.difficulties[..d].iter().any(|o| o.name == l.name) {
                return err(
                    format!("difficulties[{d}].name"),
                    format!("`{}` is used twice", l.name),
                );
            }
        }
        if self.ap_metrics.is_empty() {
            return err(
                "ap_metrics".into(),
                "at least one of R40, R11 is needed".into(),
            );
        }
        if self.setting_index(&self.headline.setting).is_none() {
            return err(
                "headline.setting".into(),
                format!(
                    "`{}` is not one of the settings {:?}",
                    self.headline.setting,
                    self.settings.iter().map(|s| &s.name).collect::<Vec<_>>()
                ),
            );
        }
        if let Some(spec) = &self.class_map {
            cobev_data::classes::ClassMap::load(spec)
                .map_err(|e| EvalError::config("class_map", e.to_string()))?;
        }
        if let Some(r) = &self.rope3d {
            r.validate(self)?;
        }
        Ok(())
    }
}

impl Rope3dConfig {
    fn validate(&self, cfg: &EvalConfig) -> Result<()> {
        let err = |f: String, m: String| Err(EvalError::config(f, m));
        if self.iou_thresholds.is_empty() {
            return err(
                "rope3d.iou_thresholds".into(),
                "at least one is needed".into(),
            );
        }
        for (i, t) in self.iou_thresholds.iter().enumerate() {
            if !(0.0..1.0).contains(t) {
                return err(
                    format!("rope3d.iou_thresholds[{i}]"),
                    format!("{t} is outside [0, 1)"),
                );
            }
        }
        if self.classes.is_empty() {
            return err(
                "rope3d.classes".into(),
                "at least one class is needed".into(),
            );
        }
        cobev_data::classes::ClassMap::load(&self.class_map)
            .map_err(|e| EvalError::config("rope3d.class_map", e.to_string()))?;
        if !(self.min_height_m.is_finite() && self.min_height_m >= 0.0) {
            return err(
                "rope3d.min_height_m".into(),
                format!("{} is outside [0, ∞)", self.min_height_m),
            );
        }
        if self.distance_edges.len() < 2
            || self.distance_edges.windows(2).any(|w| w[1] <= w[0])
            || self.distance_edges.iter().any(|v| !v.is_finite())
        {
            return err(
                "rope3d.distance_edges".into(),
                format!(
                    "{:?} must be at least 2 finite, strictly increasing values",
                    self.distance_edges
                ),
            );
        }
        let [a, b] = self.rope_weights;
        if !(a.is_finite() && b.is_finite() && a >= 0.0 && b >= 0.0 && a + b > 0.0) {
            return err(
                "rope3d.rope_weights".into(),
                format!("[{a}, {b}] must be finite, ≥ 0 and not both 0"),
            );
        }
        for (i, p) in self.rope_pairs.iter().enumerate() {
            if !cfg.classes.contains(&p.ap_class) {
                return err(
                    format!("rope3d.rope_pairs[{i}].ap_class"),
                    format!("`{}` is not one of classes {:?}", p.ap_class, cfg.classes),
                );
            }
            if !self.classes.contains(&p.similarity_class) {
                return err(
                    format!("rope3d.rope_pairs[{i}].similarity_class"),
                    format!(
                        "`{}` is not one of rope3d.classes {:?}",
                        p.similarity_class, self.classes
                    ),
                );
            }
        }
        if cfg.difficulty_index(&self.rope_difficulty).is_none() {
            return err(
                "rope3d.rope_difficulty".into(),
                format!("`{}` is not a configured difficulty", self.rope_difficulty),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for p in [
            Protocol::DairV2xI,
            Protocol::Rope3d,
            Protocol::Kitti,
            Protocol::Custom,
        ] {
            let c = EvalConfig::preset(p);
            c.validate().unwrap();
            let text = serde_json::to_string_pretty(&c).unwrap();
            let back: EvalConfig = serde_json::from_str(&text).unwrap();
            assert_eq!(back, c);
            assert_eq!(Protocol::parse(p.name()), Some(p));
        }
        let d = EvalConfig::dair_v2x_i();
        assert_eq!(d.settings[1].overlaps["Pedestrian"].d3, 0.25);
        assert_eq!(d.settings[1].overlaps["Car"].bbox, 0.7);
        let r = EvalConfig::rope3d();
        assert_eq!(r.settings[0].overlaps["Bus"].d3, 0.7);
        assert_eq!(r.settings[1].overlaps["Bus"].d3, 0.5);
    }

    #[test]
    fn bad_values_name_the_field() {
        let mut c = EvalConfig::dair_v2x_i();
        c.settings[1].overlaps.get_mut("Cyclist").unwrap().bev = 1.5;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("settings[1].overlaps.Cyclist.bev"), "{e}");
        assert!(e.contains("[0, 1)"), "{e}");

        let mut c = EvalConfig::rope3d();
        c.rope3d.as_mut().unwrap().rope_weights = [0.0, 0.0];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("rope3d.rope_weights"), "{e}");

        let mut c = EvalConfig::dair_v2x_i();
        c.settings[0].overlaps.remove("Car");
        assert!(c.validate().unwrap_err().to_string().contains("`Car`"));

        let mut c = EvalConfig::dair_v2x_i();
        c.difficulties[2].min_height = f64::NAN;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("difficulties[2].min_height"));

        let e = serde_json::from_str::<EvalConfig>(r#"{"protocol":"kitti","bogus":1}"#)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unknown field") || e.contains("missing field"),
            "{e}"
        );
    }
}
