//! Glue between inference and `cobev_eval`: which benchmark protocol a dataset is evaluated
//! with, the headline numbers of a result, and the report files.

use std::path::{Path, PathBuf};

use cobev_data::dataset::DatasetFormat;
use cobev_eval::binned::DistanceMeasure;
use cobev_eval::kitti_ap::{evaluate_ap, prepare_frames, FrameScope};
use cobev_eval::{EvalConfig, EvalResult, FrameLabels, Protocol};
use serde::{Deserialize, Serialize};

use crate::error::{PipelineError, Result};

/// The `eval` section of a config: a preset protocol, or a full `cobev_eval` config file.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSpec {
    /// `dair-v2x-i`, `rope3d` or `kitti`; `None` = from the dataset format (DAIR-V2X-I native
    /// and KITTI exports → dair-v2x-i, Rope3D → rope3d).
    pub protocol: Option<String>,
    /// A `cobev_eval::EvalConfig` JSON file; overrides `protocol`.
    pub config_file: Option<PathBuf>,
}

impl EvalSpec {
    /// The evaluation config for a dataset of `format`. `base` resolves a relative
    /// `config_file` (the folder of the config that names it).
    pub fn resolve(&self, format: DatasetFormat, base: &Path) -> Result<EvalConfig> {
        if let Some(f) = &self.config_file {
            let p = if f.is_absolute() {
                f.clone()
            } else {
                base.join(f)
            };
            return Ok(EvalConfig::from_json_file(p)?);
        }
        let protocol = match &self.protocol {
            Some(name) => Protocol::parse(name).ok_or_else(|| {
                PipelineError::invalid(format!(
                    "`eval.protocol` = {name:?}: expected dair-v2x-i, rope3d or kitti"
                ))
            })?,
            None => default_protocol(format),
        };
        Ok(EvalConfig::preset(protocol))
    }
}

/// The benchmark a dataset layout is evaluated with by default.
pub fn default_protocol(format: DatasetFormat) -> Protocol {
    match format {
        DatasetFormat::Dair | DatasetFormat::Kitti => Protocol::DairV2xI,
        DatasetFormat::Rope3d => Protocol::Rope3d,
    }
}

/// The headline AP (the benchmark's setting, metric and AP metric: loose 3D AP|R40 for
/// DAIR-V2X-I and Rope3D) per class and difficulty: `table[c][d]`.
pub fn headline_table(r: &EvalResult) -> Vec<Vec<f64>> {
    let h = &r.config.headline;
    let k = r.config.setting_index(&h.setting).unwrap_or(0);
    (0..r.ap.classes.len())
        .map(|c| {
            (0..r.ap.difficulties.len())
                .map(|d| r.ap.ap(c, d, k, h.metric, h.ap_metric))
                .collect()
        })
        .collect()
}

/// The headline AP of one class and difficulty by name (`None` if either is not evaluated).
pub fn headline_ap(r: &EvalResult, class: &str, difficulty: &str) -> Option<f64> {
    let c = r.config.class_index(class)?;
    let d = r.config.difficulty_index(difficulty)?;
    Some(headline_table(r)[c][d])
}

/// Evaluates frames with `cfg`.
pub fn evaluate(frames: &[FrameLabels], cfg: &EvalConfig) -> Result<EvalResult> {
    Ok(cobev_eval::evaluate(frames, cfg)?)
}

/// A distance band `[lo, hi)` in metres (`--range 0-100`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeBand {
    pub lo: f64,
    pub hi: f64,
    pub measure: DistanceMeasure,
}

impl RangeBand {
    /// Parses `LO-HI` (metres, LO < HI).
    pub fn parse(s: &str, measure: DistanceMeasure) -> Result<Self> {
        let bad = || {
            PipelineError::invalid(format!(
                "`--range` = {s:?}: expected LO-HI in metres with 0 ≤ LO < HI (e.g. 0-100)"
            ))
        };
        let (a, b) = s.split_once('-').ok_or_else(bad)?;
        let lo: f64 = a.trim().parse().map_err(|_| bad())?;
        let hi: f64 = b.trim().parse().map_err(|_| bad())?;
        if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && lo < hi) {
            return Err(bad());
        }
        Ok(RangeBand { lo, hi, measure })
    }

    /// The distance of a camera-frame bottom centre by this band's measure (the measures of
    /// `cobev_eval::binned`; the ego-frame ones need the frame's camera→ego transform).
    pub fn distance(&self, f: &FrameLabels, loc: &[f64; 3]) -> Result<f64> {
        Ok(self.measure.distance(loc, f.cam2ego.as_ref(), &f.id)?)
    }

    pub fn contains(&self, d: f64) -> bool {
        d >= self.lo && d < self.hi
    }
}

/// Evaluates only the objects in a distance band, with the rule of the binned analysis: a GT
/// outside the band is ignored (neither missed nor a match target), a prediction outside it is
/// dropped. The Rope3D similarity terms (if any) are computed on the objects inside the band.
pub fn evaluate_in_range(
    frames: &[FrameLabels],
    cfg: &EvalConfig,
    band: &RangeBand,
) -> Result<EvalResult> {
    let mut scopes = Vec::with_capacity(frames.len());
    let mut inside = Vec::with_capacity(frames.len());
    for f in frames {
        let flag = |o: &cobev_data::formats::kitti::KittiObject| -> Result<bool> {
            Ok(band.contains(band.distance(f, &o.location)?))
        };
        let gt: Vec<bool> = f.gt.iter().map(flag).collect::<Result<_>>()?;
        let dt: Vec<bool> = f.pred.iter().map(flag).collect::<Result<_>>()?;
        let mut g = f.clone();
        g.gt =
            f.gt.iter()
                .zip(&gt)
                .filter(|p| *p.1)
                .map(|p| p.0.clone())
                .collect();
        g.pred = f
            .pred
            .iter()
            .zip(&dt)
            .filter(|p| *p.1)
            .map(|p| p.0.clone())
            .collect();
        inside.push(g);
        scopes.push(FrameScope { gt, dt });
    }
    let mut r = cobev_eval::evaluate(&inside, cfg)?;
    let prepared = prepare_frames(frames, cfg)?;
    r.ap = evaluate_ap(&prepared, cfg, None, Some(&scopes), r.ap.aos_computed)?;
    if let Some(rc) = &cfg.rope3d {
        let mut w = Vec::new();
        r.rope_scores = cobev_eval::rope3d::rope_scores(&r.ap, &r.similarity, rc, &mut w);
        r.warnings.extend(w);
    }
    r.warnings.push(format!(
        "range {}–{} m ({} distance): GT outside ignored, predictions outside dropped",
        band.lo,
        band.hi,
        band.measure.name()
    ));
    Ok(r)
}

/// Writes `eval.json` (the `cobev_eval` JSON document) and `eval.txt` (the printed tables)
/// under `dir`; returns their paths.
pub fn write_report(r: &EvalResult, dir: &Path) -> Result<(PathBuf, PathBuf)> {
    let json = dir.join("eval.json");
    let txt = dir.join("eval.txt");
    let text = serde_json::to_string_pretty(&r.to_json()).expect("json serialises");
    cobev_data::error::write_atomic(&json, text.as_bytes())?;
    cobev_data::error::write_atomic(&txt, r.table().as_bytes())?;
    Ok((json, txt))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::inference::{run_inference, InferOptions};
    use crate::testutil::{open, write_dair, Oracle};

    #[test]
    fn range_bands_split_the_objects() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(dir.path(), 16).unwrap();
        let ds = open(dir.path(), "val");
        let opts = InferOptions {
            progress: false,
            ..Default::default()
        };
        let frames = run_inference(&ds, &Oracle::new(dir.path(), false), &opts)
            .unwrap()
            .frames;
        let cfg = EvalConfig::dair_v2x_i();
        // The fixture's cars are 11–17.5 m ahead (ego x).
        let near = RangeBand::parse("0-100", DistanceMeasure::EgoX).unwrap();
        let r = evaluate_in_range(&frames, &cfg, &near).unwrap();
        assert_eq!(headline_ap(&r, "Car", "moderate"), Some(100.0));
        assert_eq!(r.num_gt_lines, 48);
        let far = RangeBand::parse("100-200", DistanceMeasure::EgoX).unwrap();
        let r = evaluate_in_range(&frames, &cfg, &far).unwrap();
        assert_eq!(r.num_gt_lines, 0);
        assert_eq!(r.ap.counts[0][1].num_valid_gt, 0);
        // A band that cuts through the cars: the far ones are ignored, not missed.
        let cut = RangeBand::parse("0-13", DistanceMeasure::EgoX).unwrap();
        let r = evaluate_in_range(&frames, &cfg, &cut).unwrap();
        assert!(r.num_gt_lines > 0 && r.num_gt_lines < 48);
        for bad in ["100", "5-5", "-3-4", "a-b", "10-nan"] {
            let e = RangeBand::parse(bad, DistanceMeasure::Camera).unwrap_err();
            assert!(e.to_string().contains("--range"), "{bad}: {e}");
        }
    }
}
