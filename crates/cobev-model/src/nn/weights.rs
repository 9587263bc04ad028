//! Loading safetensors weights (converted PyTorch checkpoints, fixtures, our own checkpoints)
//! into the `Var`s of a `VarMap`, with a complete report of what did not fit.
//!
//! The model is built first on a `VarMap` (so its parameters are trainable `Var`s), then the file
//! is copied in. Names map as `model_prefix + key ↔ file_prefix + key`, so a torchvision ResNet
//! (`layer1.0.conv1.weight`) can be loaded under `img_backbone.`. BatchNorm's
//! `num_batches_tracked` is ignored wherever it appears. Every missing, unexpected and mis-shaped
//! key is listed in the error, not just the first one.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

/// How strictly a file must match the model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadOptions {
    /// Only the model variables under this prefix take part ("" = all).
    pub model_prefix: String,
    /// Prefix of the corresponding keys in the file ("" = none).
    pub file_prefix: String,
    /// A model variable without a key in the file is an error.
    pub require_all: bool,
    /// A file key (under `file_prefix`) without a model variable is an error.
    pub reject_unexpected: bool,
}

impl Default for LoadOptions {
    /// Strict both ways, no prefixes (fixtures, our own checkpoints).
    fn default() -> Self {
        LoadOptions {
            model_prefix: String::new(),
            file_prefix: String::new(),
            require_all: true,
            reject_unexpected: true,
        }
    }
}

/// One key whose shapes disagree.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShapeMismatch {
    pub name: String,
    pub model: Vec<usize>,
    pub file: Vec<usize>,
}

/// What a load found (model names for `matched` / `missing` / mismatches, file keys for
/// `unexpected`), each sorted.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct WeightsReport {
    /// Variables whose key is in the file with the same shape (all of them were set when the
    /// load succeeded; none when it failed).
    pub matched: Vec<String>,
    pub missing: Vec<String>,
    pub unexpected: Vec<String>,
    pub shape_mismatch: Vec<ShapeMismatch>,
}

impl WeightsReport {
    fn list(f: &mut fmt::Formatter<'_>, what: &str, names: &[String]) -> fmt::Result {
        const SHOW: usize = 25;
        if names.is_empty() {
            return Ok(());
        }
        write!(f, "; {} {what}: ", names.len())?;
        for (i, n) in names.iter().take(SHOW).enumerate() {
            write!(f, "{}{n}", if i > 0 { ", " } else { "" })?;
        }
        if names.len() > SHOW {
            write!(f, ", … ({} more)", names.len() - SHOW)?;
        }
        Ok(())
    }
}

impl fmt::Display for WeightsReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} matching", self.matched.len())?;
        let shapes: Vec<String> = self
            .shape_mismatch
            .iter()
            .map(|m| format!("{} (model {:?}, file {:?})", m.name, m.model, m.file))
            .collect();
        Self::list(f, "with mismatched shapes", &shapes)?;
        Self::list(f, "missing from the file", &self.missing)?;
        Self::list(f, "in the file but not in the model", &self.unexpected)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("cannot read weights file {path}: {source}")]
    Read {
        path: PathBuf,
        source: Box<candle_core::Error>,
    },
    /// The path is missing or is not a regular file.
    #[error(transparent)]
    File(#[from] cobev_data::DataError),
    #[error("weights from {source_name} do not fit the model: {report}")]
    Mismatch {
        source_name: String,
        report: Box<WeightsReport>,
    },
    #[error("cannot set `{name}` from {source_name}: {source}")]
    Set {
        source_name: String,
        name: String,
        source: Box<candle_core::Error>,
    },
}

fn is_buffer_to_skip(key: &str) -> bool {
    key.ends_with("num_batches_tracked")
}

/// Loads a safetensors file into `varmap` (see the module docs).
pub fn load_safetensors(
    varmap: &VarMap,
    path: impl AsRef<Path>,
    opts: &LoadOptions,
) -> Result<WeightsReport, WeightsError> {
    let path = path.as_ref();
    cobev_data::error::check_regular_file(path)?;
    let tensors =
        candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| WeightsError::Read {
            path: path.to_path_buf(),
            source: Box::new(e),
        })?;
    load_tensors(varmap, &tensors, opts, &path.display().to_string())
}

/// Loads named tensors into `varmap`; `source_name` names them in errors.
pub fn load_tensors(
    varmap: &VarMap,
    tensors: &HashMap<String, Tensor>,
    opts: &LoadOptions,
    source_name: &str,
) -> Result<WeightsReport, WeightsError> {
    let data = match varmap.data().lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    let vars: BTreeMap<&String, _> = data
        .iter()
        .filter(|(k, _)| k.starts_with(&opts.model_prefix))
        .collect();
    let mut report = WeightsReport::default();
    let mut plan = Vec::new();
    for (name, var) in &vars {
        let key = format!("{}{}", opts.file_prefix, &name[opts.model_prefix.len()..]);
        match tensors.get(&key) {
            None => report.missing.push((*name).clone()),
            Some(t) if t.dims() != var.dims() => report.shape_mismatch.push(ShapeMismatch {
                name: (*name).clone(),
                model: var.dims().to_vec(),
                file: t.dims().to_vec(),
            }),
            Some(t) => {
                report.matched.push((*name).clone());
                plan.push(((*name).clone(), *var, t))
            }
        }
    }
    let model_keys: std::collections::HashSet<String> = vars
        .keys()
        .map(|n| format!("{}{}", opts.file_prefix, &n[opts.model_prefix.len()..]))
        .collect();
    let mut unexpected: Vec<String> = tensors
        .keys()
        .filter(|k| k.starts_with(&opts.file_prefix) && !is_buffer_to_skip(k))
        .filter(|k| !model_keys.contains(*k))
        .cloned()
        .collect();
    unexpected.sort();
    report.unexpected = unexpected;
    let bad = !report.shape_mismatch.is_empty()
        || (opts.require_all && !report.missing.is_empty())
        || (opts.reject_unexpected && !report.unexpected.is_empty());
    if bad {
        return Err(WeightsError::Mismatch {
            source_name: source_name.to_string(),
            report: Box::new(report),
        });
    }
    for (name, var, t) in plan {
        let set = |t: &Tensor| -> candle_core::Result<()> {
            let t = if t.dtype() == var.dtype() {
                t.clone()
            } else if matches!(
                t.dtype(),
                DType::F16 | DType::BF16 | DType::F32 | DType::F64
            ) {
                t.to_dtype(var.dtype())?
            } else {
                candle_core::bail!("file dtype {:?} is not a float type", t.dtype())
            };
            var.set(&t.to_device(var.device())?)
        };
        set(t).map_err(|e| WeightsError::Set {
            source_name: source_name.to_string(),
            name: name.clone(),
            source: Box::new(e),
        })?;
    }
    Ok(report)
}
