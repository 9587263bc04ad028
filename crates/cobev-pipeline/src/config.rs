//! The training config file (`cobev train --config FILE`): the detector, the data, the
//! augmentation, the optimisation and the evaluation protocol in one typed JSON document.
//!
//! ```json
//! {
//!   "model": "models/tiny.json",
//!   "data": {
//!     "train": {"format": "dair", "root": "../data/synth", "split": "train",
//!               "split_file": "../data/synth/split.json"},
//!     "val":   {"format": "dair", "root": "../data/synth", "split": "val",
//!               "split_file": "../data/synth/split.json"}
//!   },
//!   "augmentation": {"ida": {"random": {"resize_lim": [0.38, 0.55], "rot_lim_deg": [-5.4, 5.4],
//!                                        "flip_prob": 0.0}},
//!                    "perturbation": {"prob": 0.5}},
//!   "train": {"epochs": 20, "batch_size": 4, "seed": 0},
//!   "eval": {"protocol": "dair-v2x-i"}
//! }
//! ```
//!
//! * `model`: a `cobev_model` `DetectorConfig` inline, or the path of a JSON file holding one.
//! * Relative paths (model file, dataset roots and split files, eval config) are relative to the
//!   config file's folder.
//! * `augmentation.ida.final_dim` defaults to the model's `frustum.final_dim`; set explicitly
//!   it must equal it.
//!
//! Every value is validated when the file is loaded; an error names the file and the field.

use std::path::{Path, PathBuf};

use cobev_data::augmentation::augment::{AugmentConfig, IdaAugConfig};
use cobev_data::dataset::DatasetSpec;
use cobev_data::DataError;
use cobev_model::config::DetectorConfig;
use cobev_model::distillation::bev_distillation::DistillConfig;
use cobev_model::distillation::teacher::TeacherConfig;
use serde::{Deserialize, Serialize};

use crate::error::{PipelineError, Result};
use crate::evaluation::protocol::EvalSpec;
use crate::training::train::{within, TrainOptions};

/// The data section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    pub train: DatasetSpec,
    /// Validation split (periodic validation, `cobev eval --split val`).
    #[serde(default)]
    pub val: Option<DatasetSpec>,
    /// Validate on the first `val_limit` frames only (periodic validation while training).
    #[serde(default)]
    pub val_limit: Option<usize>,
}

/// The file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfigFile {
    /// Inline `DetectorConfig`, or a path to one.
    pub model: serde_json::Value,
    pub data: DataConfig,
    #[serde(default)]
    pub augmentation: AugmentConfig,
    #[serde(default)]
    pub train: TrainOptions,
    #[serde(default)]
    pub eval: EvalSpec,
    /// Worker threads for candle and the loaders (default: every core).
    #[serde(default)]
    pub threads: Option<usize>,
    /// Train the LiDAR + camera distillation teacher (docs/distillation.md) instead of the
    /// detector: its LiDAR branch and fuser.
    #[serde(default)]
    pub teacher: Option<TeacherConfig>,
    /// Distillation loss settings of a student run (`cobev train --teacher CKPT`); absent: the
    /// paper's defaults.
    #[serde(default)]
    pub distill: Option<DistillConfig>,
}

/// A loaded, validated config with its paths resolved.
#[derive(Debug, Clone)]
pub struct TrainConfig {
    /// The file it came from.
    pub path: PathBuf,
    pub model: DetectorConfig,
    pub data: DataConfig,
    pub augmentation: AugmentConfig,
    pub train: TrainOptions,
    pub eval: EvalSpec,
    pub threads: Option<usize>,
    /// The teacher's LiDAR branch and fuser (a teacher run).
    pub teacher: Option<TeacherConfig>,
    /// The distillation losses (a student run with `--teacher`).
    pub distill: Option<DistillConfig>,
    /// The whole file as JSON (stored in checkpoints).
    pub raw: serde_json::Value,
}

fn resolve(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

fn resolve_spec(base: &Path, s: &mut DatasetSpec) {
    s.root = resolve(base, &s.root);
    if let Some(f) = &s.split_file {
        s.split_file = Some(resolve(base, f));
    }
}

impl TrainConfig {
    /// Reads and validates a config file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = cobev_data::error::read_text(path)?;
        Self::from_json(&text, path)
    }

    /// Parses and validates config text; `path` names it in errors and anchors relative paths.
    pub fn from_json(text: &str, path: &Path) -> Result<Self> {
        let raw: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| DataError::parse(path, e.line(), e.to_string()))?;
        let file: TrainConfigFile = cobev_data::error::parse_json_object(text, path)?;
        let base = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let mut model_base = base.clone();
        let mut model = match &file.model {
            serde_json::Value::String(p) => {
                let mp = resolve(&base, Path::new(p));
                if let Some(d) = mp.parent() {
                    model_base = d.to_path_buf();
                }
                DetectorConfig::from_json_file(&mp)
                    .map_err(|e| DataError::invalid(path, format!("`model` = {p:?}: {e}")))?
            }
            v @ serde_json::Value::Object(_) => DetectorConfig::from_json(&v.to_string(), path)
                .map_err(|e| {
                    DataError::invalid(path, format!("`model`: {}", strip_path(&e, path)))
                })?,
            other => {
                return Err(DataError::invalid(
                    path,
                    format!("`model` = {other}: expected a detector config object or a file path"),
                )
                .into())
            }
        };
        // A relative `backbone.pretrained` is relative to the file that names it.
        if let Some(p) = &model.backbone.pretrained {
            let p = resolve(&model_base, p);
            if !p.is_file() {
                return Err(invalid(
                    path,
                    format!(
                        "`model.backbone.pretrained` = {}: no such file",
                        p.display()
                    ),
                ));
            }
            model.backbone.pretrained = Some(p);
        }
        let mut data = file.data;
        resolve_spec(&base, &mut data.train);
        if let Some(v) = &mut data.val {
            resolve_spec(&base, v);
        }
        for (split, spec) in [("train", Some(&data.train)), ("val", data.val.as_ref())] {
            if let Some(names) = spec.and_then(|s| s.classes.as_ref()) {
                cobev_data::dataset::check_class_list(names)
                    .map_err(|e| invalid(path, format!("`data.{split}.classes`: {e}")))?;
            }
        }
        if data.val_limit == Some(0) {
            return Err(invalid(
                path,
                "`data.val_limit` = 0: expected ≥ 1 (or null)",
            ));
        }
        let mut augmentation = file.augmentation;
        let [h, w] = model.frustum.final_dim;
        let model_dim = [h as u32, w as u32];
        if augmentation.ida.final_dim == IdaAugConfig::default().final_dim {
            augmentation.ida.final_dim = model_dim;
        } else if augmentation.ida.final_dim != model_dim {
            return Err(invalid(
                path,
                format!(
                    "`augmentation.ida.final_dim` = {:?}: expected the model's \
                     `frustum.final_dim` {model_dim:?} (or leave it out)",
                    augmentation.ida.final_dim
                ),
            ));
        }
        augmentation
            .validate()
            .map_err(|e| invalid(path, format!("augmentation: {}", e.within("augmentation"))))?;
        file.train
            .validate()
            .map_err(|e| invalid(path, within("train", &e)))?;
        if let Some(t) = file.threads {
            if !(1..=1024).contains(&t) {
                return Err(invalid(
                    path,
                    format!("`threads` = {t}: expected 1 to 1024"),
                ));
            }
        }
        if let Some(t) = &file.teacher {
            t.validate()
                .map_err(|e| invalid(path, format!("{}", e.within("teacher"))))?;
        }
        if let Some(d) = &file.distill {
            d.validate()
                .map_err(|e| invalid(path, format!("{}", e.within("distill"))))?;
        }
        let mut eval = file.eval;
        if let Some(f) = &eval.config_file {
            eval.config_file = Some(resolve(&base, f));
        }
        // The protocol must resolve now, not after training.
        eval.resolve(data.train.format, &base)
            .map_err(|e| invalid(path, format!("eval: {e}")))?;
        Ok(TrainConfig {
            path: path.to_path_buf(),
            model,
            data,
            augmentation,
            train: file.train,
            eval,
            threads: file.threads,
            teacher: file.teacher,
            distill: file.distill,
            raw,
        })
    }

    /// The model config as JSON (stored and fingerprinted in checkpoints).
    pub fn model_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.model).expect("configs serialise")
    }

    /// The folder relative paths resolve against.
    pub fn base_dir(&self) -> PathBuf {
        self.path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf()
    }

    /// The dataset of a split name: `train`, `val`, or any other split of the training
    /// dataset's layout (e.g. Rope3D's `val` under another protocol, DAIR's `test`).
    pub fn split_spec(&self, split: &str) -> Result<DatasetSpec> {
        match split {
            "train" => Ok(self.data.train.clone()),
            "val" => self.data.val.clone().ok_or_else(|| {
                PipelineError::invalid(format!(
                    "{}: `data.val` is not set, so there is no `val` split",
                    self.path.display()
                ))
            }),
            other => Ok(DatasetSpec {
                split: other.to_string(),
                ..self
                    .data
                    .val
                    .clone()
                    .unwrap_or_else(|| self.data.train.clone())
            }),
        }
    }
}

/// Sections of a `DetectorConfig` that do not change what the weights mean: the label, the
/// decoding and KITTI export thresholds, the training targets and the loss weights. A
/// checkpoint stays usable when only these change (e.g. a lower score threshold for an
/// evaluation, or another loss weight for fine-tuning); everything else must match.
pub const NOT_IN_WEIGHTS: [&str; 4] = ["name", "decode", "targets", "loss"];

fn invalid(path: &Path, msg: impl Into<String>) -> PipelineError {
    DataError::invalid(path, msg).into()
}

/// A `DataError` message without its leading `path: `.
fn strip_path(e: &DataError, path: &Path) -> String {
    let s = e.to_string();
    let prefix = format!("{}:", path.display());
    s.strip_prefix(&prefix)
        .map(|r| r.trim_start().to_string())
        .unwrap_or(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const DATA: &str = r#""data": {"train": {"format": "dair", "root": "ds", "split": "train",
        "split_file": "ds/split.json"}}"#;

    /// The shipped training configs (`configs/train/*.json`) stay loadable as the config
    /// schema changes; a detector-only config put there by mistake is caught too.
    #[test]
    fn every_shipped_training_config_loads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/train");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "json") {
                TrainConfig::from_file(&p).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n >= 4, "{n} training configs in {}", dir.display());
    }

    #[test]
    fn loads_with_model_file_and_resolves_paths() {
        let dir = tempfile::tempdir().unwrap();
        let m = DetectorConfig::default();
        write(dir.path(), "model.json", &m.to_json());
        let p = write(
            dir.path(),
            "train.json",
            &format!(r#"{{"model": "model.json", {DATA}, "train": {{"epochs": 3}}}}"#),
        );
        let c = TrainConfig::from_file(&p).unwrap();
        assert_eq!(c.model, m);
        assert_eq!(c.train.epochs, 3);
        assert_eq!(c.data.train.root, dir.path().join("ds"));
        assert_eq!(
            c.data.train.split_file.as_deref(),
            Some(dir.path().join("ds/split.json").as_path())
        );
        let [h, w] = m.frustum.final_dim;
        assert_eq!(c.augmentation.ida.final_dim, [h as u32, w as u32]);
        assert_eq!(c.raw["train"]["epochs"], 3);
        assert!(c
            .split_spec("val")
            .unwrap_err()
            .to_string()
            .contains("data.val"));
        assert_eq!(c.split_spec("test").unwrap().split, "test");
    }

    #[test]
    fn bad_values_name_the_file_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            (
                format!(r#"{{"model": {{}}, {DATA}, "train": {{"batch_size": 0}}}}"#),
                "`train.batch_size`",
            ),
            (
                format!(r#"{{"model": {{}}, {DATA}, "train": {{"optimizer": {{"eps": -1}}}}}}"#),
                "`train.optimizer.eps`",
            ),
            (
                format!(r#"{{"model": {{"grid": {{"x_bound": [0, 10, 0.7]}}}}, {DATA}}}"#),
                "grid.x_bound",
            ),
            (
                format!(
                    r#"{{"model": {{}}, {DATA}, "augmentation": {{"bda": {{"scale_lim": [2, 1]}}}}}}"#
                ),
                "augmentation.bda.scale_lim",
            ),
            (
                format!(
                    r#"{{"model": {{}}, {DATA}, "augmentation": {{"ida": {{"final_dim": [64, 64]}}}}}}"#
                ),
                "augmentation.ida.final_dim",
            ),
            (
                format!(r#"{{"model": {{}}, {DATA}, "eval": {{"protocol": "nope"}}}}"#),
                "eval.protocol",
            ),
            (format!(r#"{{"model": 3, {DATA}}}"#), "`model`"),
            (
                format!(r#"{{"model": "missing.json", {DATA}}}"#),
                "missing.json",
            ),
            (
                format!("{{\"model\": {{}},\n {DATA},\n \"trian\": {{}}}}"),
                "unknown field `trian`",
            ),
        ];
        for (text, want) in cases {
            let p = write(dir.path(), "c.json", &text);
            let e = TrainConfig::from_file(&p).unwrap_err().to_string();
            assert!(e.contains("c.json"), "{want}: {e}");
            assert!(e.contains(want), "{want}: {e}");
        }
    }
}
