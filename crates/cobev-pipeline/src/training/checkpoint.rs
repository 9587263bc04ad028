//! Checkpoints: one folder per checkpoint, written atomically.
//!
//! ```text
//! <run>/checkpoints/step-00000120/
//!     model.safetensors       every variable of the VarMap, BatchNorm running statistics included
//!     optimizer.safetensors   AdamW moments, `<param>.exp_avg` / `<param>.exp_avg_sq`
//!     state.json              CheckpointState: position (epoch, batch, step), seed, config
//!                             fingerprint and copy, optimizer step counts and lr, last loss
//! ```
//!
//! The three files are written into a hidden sibling folder (`.step-00000120.tmp-<pid>`),
//! flushed to disk, and the folder is renamed into place; a crash or an error therefore never
//! leaves a partial checkpoint under a checkpoint name, only a hidden temporary that
//! [`clean_temporaries`] removes and [`latest`] ignores.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::error::{PipelineError, Result};
use crate::training::init::fnv1a64;
use crate::training::optim::{AdamW, AdamWState};

pub const FORMAT: &str = "cobev-checkpoint/1";
pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const STATE_FILE: &str = "state.json";
/// The folder of a run's checkpoints.
pub const CHECKPOINT_DIR: &str = "checkpoints";

/// The JSON state of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    pub format: String,
    /// Where training continues: batch `batch_in_epoch` of (0-based) epoch `epoch`.
    pub epoch: usize,
    pub batch_in_epoch: usize,
    /// Optimizer steps taken so far.
    pub global_step: u64,
    /// The run's seed (weights, data order and augmentation draws derive from it).
    pub seed: u64,
    /// [`fingerprint`] of `model_config`.
    pub config_hash: String,
    /// The model config the weights belong to.
    pub model_config: serde_json::Value,
    /// The training config of the run (for `--resume` checks and the record).
    #[serde(default)]
    pub train_config: serde_json::Value,
    /// `None` for weight-only checkpoints (exports, converted weights).
    pub optimizer: Option<AdamWState>,
    /// Loss of the last step before the checkpoint.
    pub last_loss: Option<f64>,
    /// The learning-rate schedule's run progress at the checkpoint (`schedule` module docs);
    /// absent in older checkpoints and weight-only ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub progress: Option<f64>,
}

impl CheckpointState {
    /// The folder name of a checkpoint at `global_step`.
    pub fn dir_name(global_step: u64) -> String {
        format!("step-{global_step:08}")
    }
}

/// JSON with every object's keys sorted, so equal configs always serialise alike.
pub fn canonical_json(v: &serde_json::Value) -> String {
    fn canon(v: &serde_json::Value) -> serde_json::Value {
        match v {
            serde_json::Value::Object(m) => {
                let mut keys: Vec<&String> = m.keys().collect();
                keys.sort();
                let mut out = serde_json::Map::new();
                for k in keys {
                    out.insert(k.clone(), canon(&m[k]));
                }
                serde_json::Value::Object(out)
            }
            serde_json::Value::Array(a) => serde_json::Value::Array(a.iter().map(canon).collect()),
            other => other.clone(),
        }
    }
    canon(v).to_string()
}

/// A short fingerprint of a config (FNV-1a 64 of its canonical JSON, hex).
pub fn fingerprint(v: &serde_json::Value) -> String {
    format!("{:016x}", fnv1a64(canonical_json(v).as_bytes()))
}

/// The dotted paths at which two JSON values differ (at most `limit`).
pub fn json_diff(a: &serde_json::Value, b: &serde_json::Value, limit: usize) -> Vec<String> {
    fn walk(a: &serde_json::Value, b: &serde_json::Value, path: &str, out: &mut Vec<String>) {
        use serde_json::Value::{Array, Object};
        match (a, b) {
            (Object(x), Object(y)) => {
                let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                keys.sort();
                keys.dedup();
                for k in keys {
                    let p = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    match (x.get(k), y.get(k)) {
                        (Some(u), Some(v)) => walk(u, v, &p, out),
                        _ => out.push(p),
                    }
                }
            }
            (Array(x), Array(y)) if x.len() == y.len() => {
                for (i, (u, v)) in x.iter().zip(y).enumerate() {
                    walk(u, v, &format!("{path}[{i}]"), out);
                }
            }
            _ if a != b => out.push(if path.is_empty() {
                "(root)".into()
            } else {
                path.to_string()
            }),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(a, b, "", &mut out);
    out.truncate(limit);
    out
}

/// The checkpoint folder `path` names: the folder itself, or any file inside it.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    let dir = if path.is_dir() {
        path.to_path_buf()
    } else if path.is_file() {
        path.parent().map(Path::to_path_buf).unwrap_or_default()
    } else {
        return Err(PipelineError::checkpoint(path, "no such checkpoint"));
    };
    for f in [STATE_FILE, MODEL_FILE] {
        if !dir.join(f).is_file() {
            return Err(PipelineError::checkpoint(
                &dir,
                format!("not a checkpoint folder: `{f}` is missing"),
            ));
        }
    }
    Ok(dir)
}

fn io_err(path: &Path, e: std::io::Error) -> PipelineError {
    PipelineError::Data(cobev_data::DataError::io(path, e))
}

fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| io_err(path, e))
}

fn save_tensors(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    candle_core::safetensors::save(tensors, path)
        .map_err(|e| PipelineError::checkpoint(path, format!("cannot write: {e}")))
}

/// Every variable of `varmap` by name.
pub fn varmap_tensors(varmap: &VarMap) -> HashMap<String, Tensor> {
    let data = match varmap.data().lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    data.iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect()
}

/// Writes a folder atomically: `fill` writes its files into a hidden sibling temporary, which
/// is renamed to `dir` only when `fill` succeeded (an existing `dir` is replaced then). Files
/// are flushed to disk first; on error the temporary is removed.
pub fn write_dir_atomic(dir: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = dir
        .file_name()
        .ok_or_else(|| PipelineError::checkpoint(dir, "not a folder name"))?
        .to_string_lossy()
        .to_string();
    std::fs::create_dir_all(parent).map_err(|e| io_err(parent, e))?;
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
    }
    let write = || -> Result<()> {
        std::fs::create_dir(&tmp).map_err(|e| io_err(&tmp, e))?;
        fill(&tmp)?;
        for e in std::fs::read_dir(&tmp).map_err(|e| io_err(&tmp, e))? {
            let p = e.map_err(|e| io_err(&tmp, e))?.path();
            if p.is_file() {
                sync_file(&p)?;
            }
        }
        Ok(())
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let old = parent.join(format!(".{name}.old-{}", std::process::id()));
    let replaced = dir.exists();
    if replaced {
        std::fs::rename(dir, &old).map_err(|e| {
            let _ = std::fs::remove_dir_all(&tmp);
            io_err(dir, e)
        })?;
    }
    if let Err(e) = std::fs::rename(&tmp, dir) {
        if replaced {
            let _ = std::fs::rename(&old, dir);
        }
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(io_err(dir, e));
    }
    if replaced {
        let _ = std::fs::remove_dir_all(&old);
    }
    // Make the rename itself durable.
    if let Ok(f) = std::fs::File::open(parent) {
        let _ = f.sync_all();
    }
    Ok(())
}

/// Writes a checkpoint folder `dir` atomically ([`write_dir_atomic`]). An existing checkpoint
/// of the same name is replaced only once the new one is complete.
pub fn save(
    dir: &Path,
    varmap: &VarMap,
    optimizer: Option<&AdamW>,
    state: &CheckpointState,
) -> Result<()> {
    write_dir_atomic(dir, |tmp| {
        save_tensors(&varmap_tensors(varmap), &tmp.join(MODEL_FILE))?;
        #[cfg(test)]
        if tests::FAIL_AFTER_MODEL.with(|f| f.get()) {
            return Err(PipelineError::invalid("injected failure"));
        }
        if let Some(opt) = optimizer {
            save_tensors(&opt.state_tensors(), &tmp.join(OPTIMIZER_FILE))?;
        }
        let json = serde_json::to_string_pretty(state)
            .map_err(|e| PipelineError::checkpoint(dir, format!("cannot serialise state: {e}")))?;
        let sp = tmp.join(STATE_FILE);
        std::fs::write(&sp, json).map_err(|e| io_err(&sp, e))
    })
}

/// Reads `state.json` of the checkpoint `path` names ([`resolve`]).
pub fn read_state(path: &Path) -> Result<CheckpointState> {
    let dir = resolve(path)?;
    let sp = dir.join(STATE_FILE);
    let text = cobev_data::error::read_text(&sp)?;
    let st: CheckpointState = serde_json::from_str(&text).map_err(|e| {
        PipelineError::Data(cobev_data::DataError::parse(&sp, e.line(), e.to_string()))
    })?;
    if st.format != FORMAT {
        return Err(PipelineError::checkpoint(
            &dir,
            format!("format `{}`, this build reads `{FORMAT}`", st.format),
        ));
    }
    // A position past any real run would overflow the step arithmetic of a resume.
    for (field, v) in [
        ("global_step", st.global_step),
        ("epoch", st.epoch as u64),
        ("batch_in_epoch", st.batch_in_epoch as u64),
    ] {
        if v > MAX_POSITION {
            return Err(PipelineError::Data(cobev_data::DataError::invalid(
                &sp,
                format!("`{field}` = {v}, allowed 0..={MAX_POSITION}"),
            )));
        }
    }
    if st.last_loss.is_some_and(|l| !l.is_finite()) {
        return Err(PipelineError::Data(cobev_data::DataError::invalid(
            &sp,
            format!("`last_loss` = {:?}, expected a finite number", st.last_loss),
        )));
    }
    Ok(st)
}

/// The largest step, epoch or batch index a checkpoint may record (2^40: a million times
/// more than any run of this toolkit takes).
pub const MAX_POSITION: u64 = 1 << 40;

/// Training-config fields a resumed run may change without changing its loss trace (run
/// length, checkpoint and validation cadence, prefetching, evaluation, threads). `model` is
/// compared on its own ([`check_config_ignoring`], [`TRACE_NEUTRAL_MODEL_KEYS`]).
pub const TRACE_NEUTRAL_TRAIN_FIELDS: [&str; 10] = [
    "train.max_steps",
    "train.checkpoint_every_epochs",
    "train.checkpoint_every_steps",
    "train.val_every_epochs",
    "train.prefetch",
    "data.val",
    "data.val_limit",
    "eval",
    "threads",
    "model",
];

/// Model-config sections whose change leaves the loss trace as it is (names, box decoding).
pub const TRACE_NEUTRAL_MODEL_KEYS: [&str; 2] = ["name", "decode"];

/// The dotted paths at which `current` differs from `stored` in a way that changes a run's loss
/// trace: every difference except under the `neutral` paths.
pub fn trace_changes(
    stored: &serde_json::Value,
    current: &serde_json::Value,
    neutral: &[&str],
) -> Vec<String> {
    json_diff(stored, current, usize::MAX)
        .into_iter()
        .filter(|p| {
            !neutral.iter().any(|n| {
                p == n || p.starts_with(&format!("{n}.")) || p.starts_with(&format!("{n}["))
            })
        })
        .collect()
}

/// Checks that a checkpoint was made for `model_config`; the error lists the differing fields.
pub fn check_config(
    dir: &Path,
    state: &CheckpointState,
    model_config: &serde_json::Value,
) -> Result<()> {
    check_config_ignoring(dir, state, model_config, &[])
}

/// [`check_config`] with some top-level sections left out of the comparison (settings that do
/// not change what the weights mean). The stored copy of the config is compared, so the result
/// does not depend on which sections the fingerprint covered when the checkpoint was written.
pub fn check_config_ignoring(
    dir: &Path,
    state: &CheckpointState,
    model_config: &serde_json::Value,
    ignore: &[&str],
) -> Result<()> {
    let strip = |v: &serde_json::Value| {
        let mut v = v.clone();
        if let Some(m) = v.as_object_mut() {
            for k in ignore {
                m.remove(*k);
            }
            // Where the backbone's starting weights were read from does not change what
            // trained weights mean.
            if let Some(b) = m.get_mut("backbone").and_then(|b| b.as_object_mut()) {
                b.remove("pretrained");
            }
        }
        v
    };
    let stored_fp = fingerprint(&state.model_config);
    if stored_fp != state.config_hash {
        return Err(PipelineError::checkpoint(
            dir,
            format!(
                "state.json was edited: its config copy has fingerprint {stored_fp}, its \
                 `config_hash` says {}",
                state.config_hash
            ),
        ));
    }
    let (stored, current) = (strip(&state.model_config), strip(model_config));
    if canonical_json(&stored) == canonical_json(&current) {
        return Ok(());
    }
    let diff = json_diff(&stored, &current, 12);
    Err(PipelineError::checkpoint(
        dir,
        format!(
            "was made for another model config (fingerprint {stored_fp}, this config's {}); \
             differing fields: {}",
            fingerprint(model_config),
            diff.join(", ")
        ),
    ))
}

/// Loads a safetensors file as named tensors, naming the file in errors.
pub fn load_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    cobev_data::error::check_regular_file(path)?;
    candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| PipelineError::checkpoint(path, format!("cannot read: {e}")))
}

/// Copies the weights of checkpoint `dir` into `varmap`, strictly: every variable must be in
/// the file with its shape and nothing else may be; otherwise nothing is changed and the error
/// lists the mismatches.
pub fn load_model(dir: &Path, varmap: &VarMap) -> Result<()> {
    let path = dir.join(MODEL_FILE);
    let tensors = load_tensors(&path)?;
    set_vars_strict(varmap, &tensors, &path)
}

/// Variable-name prefix of the distill adapter in a student's `VarMap`.
pub const ADAPTER_PREFIX: &str = "distill_adapter";

/// Whether a checkpoint tensor exists only for training (the distill adapter): a detector
/// built for evaluation or export has no such variable.
pub fn is_training_only(name: &str) -> bool {
    name.strip_prefix(ADAPTER_PREFIX)
        .is_some_and(|r| r.starts_with('.'))
}

/// Loads a checkpoint's detector weights into `vm`: strict both ways (every detector variable
/// present with its shape, no unknown tensor), except that training-only tensors are skipped on
/// both sides: the file's (a distilled student's adapter) are not loaded, and `vm`'s (a
/// student's own adapter, when a student starts `--init-from` a checkpoint) keep their values.
pub fn load_detector_weights(dir: &Path, vm: &VarMap) -> Result<()> {
    let path = dir.join(MODEL_FILE);
    let mut tensors = load_tensors(&path)?;
    tensors.retain(|k, _| !is_training_only(k));
    let detector = VarMap::new();
    {
        let all = vm.data().lock().unwrap_or_else(|p| p.into_inner());
        let mut d = detector.data().lock().unwrap_or_else(|p| p.into_inner());
        for (k, v) in all.iter().filter(|(k, _)| !is_training_only(k)) {
            d.insert(k.clone(), v.clone());
        }
    }
    set_vars_strict(&detector, &tensors, &path)
}

/// Sets every variable of `varmap` from `tensors` (strict both ways; see [`load_model`]).
pub fn set_vars_strict(
    varmap: &VarMap,
    tensors: &HashMap<String, Tensor>,
    source: &Path,
) -> Result<()> {
    let data = match varmap.data().lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    let mut problems = Vec::new();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for n in &names {
        match tensors.get(*n) {
            None => problems.push(format!("`{n}` missing from the file")),
            Some(t) if t.dims() != data[*n].dims() => problems.push(format!(
                "`{n}`: file {:?}, model {:?}",
                t.dims(),
                data[*n].dims()
            )),
            // An integer tensor would be converted without a word (a float written as I32
            // bits is another number).
            Some(t) if !t.dtype().is_float() => problems.push(format!(
                "`{n}`: dtype {:?} in the file, the model's is {:?}",
                t.dtype(),
                data[*n].dtype()
            )),
            Some(_) => {}
        }
    }
    let mut extra: Vec<&String> = tensors.keys().filter(|k| !data.contains_key(*k)).collect();
    extra.sort();
    for k in extra {
        problems.push(format!("`{k}` in the file but not in the model"));
    }
    if !problems.is_empty() {
        let n = problems.len();
        problems.truncate(20);
        return Err(PipelineError::checkpoint(
            source,
            format!(
                "weights do not fit the model ({n} problems): {}{}",
                problems.join("; "),
                if n > 20 { "; …" } else { "" }
            ),
        ));
    }
    check_values(tensors, source)?;
    for n in names {
        let var = &data[n];
        let t = tensors[n].to_dtype(var.dtype())?.to_device(var.device())?;
        var.set(&t)?;
    }
    Ok(())
}

/// Largest |value| a weight file may hold. No trained weight, moment or BatchNorm statistic
/// comes near it, and a weight of 1e38 — finite — overflows f32 in the first layer it touches:
/// the network would run and detect nothing.
pub const MAX_ABS_WEIGHT: f64 = 1e15;

/// Whether the tensor `name` holds variances, which cannot be negative: a BatchNorm's
/// `running_var` (a negative one makes `sqrt(var + eps)` NaN) or AdamW's second moment.
fn is_variance(name: &str) -> bool {
    name.ends_with(".running_var") || name.ends_with(".exp_avg_sq")
}

/// The values of a weight (or optimizer) file: NaN or Inf, magnitudes beyond
/// [`MAX_ABS_WEIGHT`] and negative variances would all run and detect nothing, without a word.
/// An error naming the tensors that hold any.
pub fn check_values(tensors: &HashMap<String, Tensor>, source: &Path) -> Result<()> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let (mut non_finite, mut huge, mut negative) = (Vec::new(), Vec::new(), Vec::new());
    for n in names {
        let v = tensors[n]
            .flatten_all()?
            .to_dtype(candle_core::DType::F64)?
            .to_vec1::<f64>()?;
        let of = |k: usize| format!("`{n}` ({k} of {})", v.len());
        let k = v.iter().filter(|x| !x.is_finite()).count();
        if k > 0 {
            non_finite.push(of(k));
        }
        let k = v
            .iter()
            .filter(|x| x.abs() > MAX_ABS_WEIGHT && x.is_finite())
            .count();
        if k > 0 {
            huge.push(of(k));
        }
        if is_variance(n) {
            let k = v.iter().filter(|&&x| x < 0.0).count();
            if k > 0 {
                negative.push(of(k));
            }
        }
    }
    let list = |mut v: Vec<String>| {
        let n = v.len();
        v.truncate(10);
        (
            n,
            format!("{}{}", v.join(", "), if n > 10 { ", …" } else { "" }),
        )
    };
    let mut problems = Vec::new();
    if !non_finite.is_empty() {
        let (n, l) = list(non_finite);
        problems.push(format!("{n} weight tensor(s) hold NaN or Inf values: {l}"));
    }
    if !huge.is_empty() {
        let (n, l) = list(huge);
        problems.push(format!(
            "{n} weight tensor(s) hold values beyond ±{MAX_ABS_WEIGHT:e}: {l}"
        ));
    }
    if !negative.is_empty() {
        let (n, l) = list(negative);
        problems.push(format!("{n} variance tensor(s) hold negative values: {l}"));
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(PipelineError::checkpoint(source, problems.join("; ")))
    }
}

/// Restores the optimizer from checkpoint `dir` with state `state`.
pub fn load_optimizer(dir: &Path, state: &CheckpointState, opt: &mut AdamW) -> Result<()> {
    let st = state.optimizer.as_ref().ok_or_else(|| {
        PipelineError::checkpoint(dir, "has no optimizer state (a weights-only checkpoint)")
    })?;
    let path = dir.join(OPTIMIZER_FILE);
    if !path.is_file() {
        return Err(PipelineError::checkpoint(
            dir,
            format!("`{OPTIMIZER_FILE}` is missing"),
        ));
    }
    let tensors = load_tensors(&path)?;
    check_values(&tensors, &path)?;
    opt.load_state(st, &tensors, &path)
}

/// The complete checkpoints under `run_dir/checkpoints`, sorted by step.
pub fn list(run_dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let cdir = run_dir.join(CHECKPOINT_DIR);
    if !cdir.is_dir() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(&cdir).map_err(|e| io_err(&cdir, e))? {
        let e = e.map_err(|e| io_err(&cdir, e))?;
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with('.') || !e.path().is_dir() {
            continue;
        }
        match read_state(&e.path()) {
            Ok(st) => out.push((st.global_step, e.path())),
            Err(err) => tracing::warn!("ignoring {}: {err}", e.path().display()),
        }
    }
    out.sort();
    Ok(out)
}

/// The checkpoint with the most steps under `run_dir/checkpoints`, if any.
pub fn latest(run_dir: &Path) -> Result<Option<PathBuf>> {
    Ok(list(run_dir)?.pop().map(|(_, p)| p))
}

/// Removes temporaries left by an interrupted [`save`] (hidden `.*.tmp-*` / `.*.old-*` folders).
pub fn clean_temporaries(run_dir: &Path) -> Result<usize> {
    let cdir = run_dir.join(CHECKPOINT_DIR);
    if !cdir.is_dir() {
        return Ok(0);
    }
    let mut n = 0;
    for e in std::fs::read_dir(&cdir).map_err(|e| io_err(&cdir, e))? {
        let e = e.map_err(|e| io_err(&cdir, e))?;
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with('.') && (name.contains(".tmp-") || name.contains(".old-")) {
            std::fs::remove_dir_all(e.path()).map_err(|err| io_err(&e.path(), err))?;
            n += 1;
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::training::optim::AdamWConfig;
    use candle_core::DType;
    use candle_nn::Init;
    use std::cell::Cell;

    thread_local! {
        pub(super) static FAIL_AFTER_MODEL: Cell<bool> = const { Cell::new(false) };
    }

    fn model(seed: u64) -> VarMap {
        let vm = VarMap::new();
        let vb = crate::training::init::seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu);
        vb.get_with_hints(
            (3, 4),
            "l1.weight",
            Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            },
        )
        .unwrap();
        vb.get_with_hints(3, "bn.running_mean", Init::Const(0.5))
            .unwrap();
        vm
    }

    fn state(cfg: &serde_json::Value) -> CheckpointState {
        CheckpointState {
            format: FORMAT.into(),
            epoch: 1,
            batch_in_epoch: 2,
            global_step: 7,
            seed: 3,
            config_hash: fingerprint(cfg),
            model_config: cfg.clone(),
            train_config: serde_json::Value::Null,
            optimizer: None,
            last_loss: Some(0.25),
            progress: None,
        }
    }

    #[test]
    fn round_trip_and_latest() {
        let dir = tempfile::tempdir().unwrap();
        let vm = model(1);
        let cfg = serde_json::json!({"a": 1, "b": {"c": [1, 2]}});
        let mut opt = AdamW::from_varmap(&vm, AdamWConfig::default(), 0.1).unwrap();
        let w = vm.data().lock().unwrap()["l1.weight"].clone();
        let l = w.as_tensor().sqr().unwrap().sum_all().unwrap();
        opt.step(&l.backward().unwrap()).unwrap();
        let mut st = state(&cfg);
        st.optimizer = Some(opt.state());
        let ck = dir.path().join(CHECKPOINT_DIR).join("step-00000007");
        save(&ck, &vm, Some(&opt), &st).unwrap();
        // Nothing hidden is left beside it.
        let names: Vec<String> = std::fs::read_dir(ck.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        assert_eq!(names, vec!["step-00000007".to_string()]);

        let back = read_state(&ck.join(MODEL_FILE)).unwrap();
        assert_eq!(back, st);
        check_config(&ck, &back, &cfg).unwrap();
        let vm2 = model(2);
        load_model(&ck, &vm2).unwrap();
        assert_eq!(
            varmap_tensors(&vm2)["l1.weight"]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            w.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        );
        let mut opt2 = AdamW::from_varmap(&vm2, AdamWConfig::default(), 0.5).unwrap();
        load_optimizer(&ck, &back, &mut opt2).unwrap();
        assert_eq!(opt2.state(), opt.state());
        assert_eq!(latest(dir.path()).unwrap(), Some(ck));
    }

    #[test]
    fn another_config_is_rejected_with_the_fields() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = serde_json::json!({"grid": {"x": 1, "y": 2}, "name": "a"});
        let ck = dir.path().join("ck");
        save(&ck, &model(0), None, &state(&cfg)).unwrap();
        let st = read_state(&ck).unwrap();
        let other = serde_json::json!({"grid": {"x": 1, "y": 3}, "name": "a"});
        let e = check_config(&ck, &st, &other).unwrap_err().to_string();
        assert!(
            e.contains("grid.y") && e.contains("another model config"),
            "{e}"
        );
        // Key order does not matter.
        let same: serde_json::Value =
            serde_json::from_str(r#"{"name": "a", "grid": {"y": 2, "x": 1}}"#).unwrap();
        check_config(&ck, &st, &same).unwrap();
    }

    #[test]
    fn tampered_or_impossible_states_are_errors_naming_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = serde_json::json!({"grid": {"x": 1}});
        let ck = dir.path().join("ck");
        let edit = |f: &dyn Fn(&mut serde_json::Value)| {
            let mut v = serde_json::to_value(state(&cfg)).unwrap();
            f(&mut v);
            std::fs::write(ck.join(STATE_FILE), v.to_string()).unwrap();
        };
        save(&ck, &model(0), None, &state(&cfg)).unwrap();
        edit(&|v| v["global_step"] = serde_json::json!(1u64 << 63));
        let e = read_state(&ck).unwrap_err().to_string();
        assert!(
            e.contains("state.json") && e.contains("`global_step` = 9223372036854775808"),
            "{e}"
        );
        edit(&|v| v["epoch"] = serde_json::json!(u64::MAX));
        let e = read_state(&ck).unwrap_err().to_string();
        assert!(e.contains("`epoch`") && e.contains("allowed 0..="), "{e}");
        // The config copy edited (the hash left as it was): named as an edit, with both
        // fingerprints, which differ.
        edit(&|v| v["model_config"]["grid"]["x"] = serde_json::json!(2));
        let st = read_state(&ck).unwrap();
        let e = check_config(&ck, &st, &serde_json::json!({"grid": {"x": 2}}))
            .unwrap_err()
            .to_string();
        assert!(e.contains("was edited"), "{e}");
        assert!(
            e.contains(&fingerprint(&st.model_config)) && e.contains(&st.config_hash),
            "{e}"
        );
    }

    #[test]
    fn non_finite_weights_are_refused_at_load() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("ck");
        let vm = model(0);
        let bad = Tensor::from_vec(
            vec![
                1.0f32,
                f32::NAN,
                2.0,
                3.0,
                f32::INFINITY,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            ],
            (3, 4),
            &Device::Cpu,
        )
        .unwrap();
        vm.data().lock().unwrap()["l1.weight"].set(&bad).unwrap();
        save(&ck, &vm, None, &state(&serde_json::json!({}))).unwrap();
        let target = model(1);
        let before = varmap_tensors(&target)["l1.weight"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let e = load_model(&ck, &target).unwrap_err().to_string();
        assert!(
            e.contains("model.safetensors") && e.contains("`l1.weight` (2 of 12)"),
            "{e}"
        );
        let after = varmap_tensors(&target)["l1.weight"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(before, after, "nothing is set");
    }

    /// Finite but impossible values and integer tensors are refused too (issue 24): a weight of
    /// 1e38, a negative BatchNorm variance or second moment, NaN moments, a tensor stored as
    /// I32; and nothing is set.
    #[test]
    fn impossible_values_and_integer_tensors_are_refused() {
        let src = Path::new("/x/model.safetensors");
        let target = model(1);
        let before = varmap_tensors(&target)["l1.weight"]
            .to_vec2::<f32>()
            .unwrap();
        let with = |name: &str, t: Tensor| {
            let mut m = varmap_tensors(&model(0));
            m.insert(name.to_string(), t);
            m
        };
        let mut w = vec![0.5f32; 12];
        w[3] = 1e38;
        let huge = with(
            "l1.weight",
            Tensor::from_vec(w, (3, 4), &Device::Cpu).unwrap(),
        );
        let e = set_vars_strict(&target, &huge, src)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("beyond")
                && e.contains("`l1.weight` (1 of 12)")
                && e.contains("/x/model.safetensors"),
            "{e}"
        );
        let ints = with(
            "l1.weight",
            Tensor::zeros((3, 4), DType::U32, &Device::Cpu).unwrap(),
        );
        let e = set_vars_strict(&target, &ints, src)
            .unwrap_err()
            .to_string();
        assert!(e.contains("`l1.weight`: dtype U32"), "{e}");
        let after = varmap_tensors(&target)["l1.weight"]
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(before, after, "nothing is set");

        let t = |v: Vec<f32>| Tensor::from_vec(v, 3, &Device::Cpu).unwrap();
        for (name, v, needle) in [
            ("bn.running_var", vec![1.0, -1.0, 1.0], "negative"),
            ("l1.weight.exp_avg_sq", vec![0.0, -1e-9, 1.0], "negative"),
            ("l1.weight.exp_avg", vec![f32::NAN, 0.0, 1.0], "NaN"),
        ] {
            let m: HashMap<String, Tensor> = [(name.to_string(), t(v))].into();
            let e = check_values(&m, src).unwrap_err().to_string();
            assert!(
                e.contains(needle) && e.contains(&format!("`{name}` (1 of 3)")),
                "{e}"
            );
        }
        // A negative mean or first moment is a value like any other.
        let m: HashMap<String, Tensor> = [
            ("bn.running_mean".to_string(), t(vec![-3.0, 0.0, 1.0])),
            ("l1.weight.exp_avg".to_string(), t(vec![-1.0, 0.0, 1.0])),
        ]
        .into();
        check_values(&m, src).unwrap();
    }

    #[test]
    fn trace_changes_skip_the_neutral_fields() {
        let a = serde_json::json!({"train": {"lr": 1, "max_steps": 4, "prefetch": 2},
            "data": {"train": {"root": "x"}, "val_limit": 3}, "model": "m.json"});
        let b = serde_json::json!({"train": {"lr": 2, "max_steps": 9},
            "data": {"train": {"root": "y"}, "val_limit": 5}, "model": {"inline": true}});
        assert_eq!(
            trace_changes(&a, &b, &TRACE_NEUTRAL_TRAIN_FIELDS),
            vec!["data.train.root".to_string(), "train.lr".to_string()]
        );
        assert!(trace_changes(&a, &a, &[]).is_empty());
    }

    #[test]
    fn mismatched_weights_are_listed_and_nothing_is_set() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("ck");
        save(&ck, &model(0), None, &state(&serde_json::json!({}))).unwrap();
        let vm = VarMap::new();
        let vb = crate::training::init::seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu);
        vb.get_with_hints((3, 5), "l1.weight", Init::Const(9.0))
            .unwrap();
        vb.get_with_hints(2, "other", Init::Const(9.0)).unwrap();
        let e = load_model(&ck, &vm).unwrap_err().to_string();
        assert!(e.contains("`l1.weight`: file [3, 4], model [3, 5]"), "{e}");
        assert!(e.contains("`other` missing"), "{e}");
        assert!(e.contains("`bn.running_mean` in the file but not"), "{e}");
        let t = varmap_tensors(&vm)["other"].to_vec1::<f32>().unwrap();
        assert_eq!(t, vec![9.0, 9.0]);
        let e = load_optimizer(&ck, &read_state(&ck).unwrap(), &mut {
            AdamW::from_varmap(&vm, AdamWConfig::default(), 0.1).unwrap()
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("no optimizer state"), "{e}");
    }

    #[test]
    fn failed_write_leaves_no_checkpoint_and_temporaries_are_cleaned() {
        let dir = tempfile::tempdir().unwrap();
        let cdir = dir.path().join(CHECKPOINT_DIR);
        std::fs::create_dir_all(&cdir).unwrap();
        // A stale temporary of a killed writer: ignored by `latest`, removed by cleaning.
        let stale = cdir.join(".step-00000009.tmp-1");
        std::fs::create_dir_all(&stale).unwrap();
        std::fs::write(stale.join(STATE_FILE), "{").unwrap();
        assert_eq!(latest(dir.path()).unwrap(), None);
        assert_eq!(clean_temporaries(dir.path()).unwrap(), 1);
        assert!(!stale.exists());
        // A write that fails after the model file: no folder under the checkpoint name.
        let ck = cdir.join("step-00000010");
        FAIL_AFTER_MODEL.with(|f| f.set(true));
        let r = save(&ck, &model(0), None, &state(&serde_json::json!({})));
        FAIL_AFTER_MODEL.with(|f| f.set(false));
        assert!(r.is_err());
        assert!(!ck.exists());
        // A failed replacement keeps the previous checkpoint intact.
        save(&ck, &model(0), None, &state(&serde_json::json!({}))).unwrap();
        FAIL_AFTER_MODEL.with(|f| f.set(true));
        let r = save(&ck, &model(5), None, &state(&serde_json::json!({"x": 1})));
        FAIL_AFTER_MODEL.with(|f| f.set(false));
        assert!(r.is_err());
        assert_eq!(read_state(&ck).unwrap().model_config, serde_json::json!({}));
        let left: Vec<String> = std::fs::read_dir(&cdir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }

    #[test]
    fn resolve_rejects_non_checkpoints() {
        let dir = tempfile::tempdir().unwrap();
        let e = resolve(dir.path()).unwrap_err().to_string();
        assert!(e.contains("state.json"), "{e}");
        let e = resolve(&dir.path().join("nope")).unwrap_err().to_string();
        assert!(e.contains("no such checkpoint"), "{e}");
    }
}
