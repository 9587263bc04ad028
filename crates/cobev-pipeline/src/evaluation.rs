//! Glue between inference and `cobev_eval`: which benchmark protocol a dataset is evaluated
//! with, the headline numbers of a result, and the report files.

use std::path::{Path, PathBuf};

use cobev_data::sample::DatasetFormat;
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
