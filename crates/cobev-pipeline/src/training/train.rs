//! The training loop, generic over the model ([`TrainModel`]) and the data ([`BatchLoader`]):
//! seeded data order and augmentation, background loading, the LR schedule, AdamW, gradient
//! clipping, a NaN/inf guard, the JSONL metrics log, the loss-curve PNG, periodic validation and
//! atomic checkpoints with exact resume.
//!
//! Reproducibility: with the same seed, config and thread count, two runs produce the same loss
//! trace bit for bit, and a run resumed from any checkpoint continues the trace of the run that
//! wrote it. Everything random is a function of (seed, epoch, sample, step): the weights
//! (`init::seeded_var_builder`), the order ([`crate::training::loader::epoch_order`]), the augmentation
//! ([`crate::training::loader::epoch_seed`]) and whatever the model draws in
//! [`TrainModel::begin_step`]. What is not a function of those, the parameters, the BatchNorm
//! statistics and the optimizer moments, is in the checkpoint.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::Tensor;
use candle_nn::VarMap;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::error::{PipelineError, Result};
use crate::training::checkpoint::{self, CheckpointState, CHECKPOINT_DIR};
use crate::training::clip::clip_grad_norm;
use crate::training::loader::{batches, epoch_order, epoch_seed, Prefetcher};
use crate::training::metrics::{
    plot_loss_curve, read_log, MetricsLog, Record, TrainRecord, ValRecord,
};
use crate::training::optim::{AdamW, AdamWConfig};
use crate::training::schedule::{scaled_lr, MultiStepLr, REFERENCE_LR_PER_IMAGE};

/// The losses of one forward pass: the total that is back-propagated and its named parts (for
/// the log).
pub struct Losses {
    pub total: Tensor,
    pub parts: BTreeMap<String, Tensor>,
}

/// A model the loop can train.
pub trait TrainModel {
    type Batch: Send + 'static;
    /// The forward pass in training mode and its losses.
    fn losses(&self, batch: &Self::Batch) -> Result<Losses>;
    /// Called before the forward pass of every optimizer step (0-based `global_step`), e.g. to
    /// key dropout masks by the step so that a resumed run draws the same masks.
    fn begin_step(&self, _global_step: u64) {}
    /// The variables the optimizer updates (default: every variable but the BatchNorm
    /// statistics).
    fn trainable_vars(&self, varmap: &VarMap) -> Vec<(String, candle_core::Var)> {
        crate::training::optim::trainable_vars(varmap)
    }
}

/// Loads batches for the loop (called on the loader thread).
pub trait BatchLoader: Send + Sync + 'static {
    type Batch: Send + 'static;
    /// Samples in the training split.
    fn num_samples(&self) -> usize;
    /// Loads and augments the samples `indices` (split positions) into one batch;
    /// `epoch_seed` keys the augmentation draws of this epoch.
    fn load(&self, indices: &[usize], epoch_seed: u64) -> Result<Self::Batch>;
}

/// The `train` section of a training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainOptions {
    pub epochs: usize,
    /// Samples per optimizer step.
    pub batch_size: usize,
    /// Drop the last, shorter batch of an epoch (the reference's loader does).
    pub drop_last: bool,
    /// Shuffle the order every epoch (seeded). The reference sets `shuffle=False` but trains
    /// with DDP, whose sampler shuffles.
    pub shuffle: bool,
    pub seed: u64,
    /// Fixed learning rate; `None` = `lr_per_image · batch_size` (the reference's rule).
    pub lr: Option<f64>,
    pub lr_per_image: f64,
    pub optimizer: AdamWConfig,
    pub schedule: MultiStepLr,
    /// Clip the global gradient norm to this (the reference: 5); `None` = no clipping.
    pub grad_clip_norm: Option<f64>,
    /// Write a checkpoint every this many epochs (0 = only at the end).
    pub checkpoint_every_epochs: usize,
    /// Also write one every this many optimizer steps.
    pub checkpoint_every_steps: Option<u64>,
    /// Validate every this many epochs (0 = never; the reference does not validate while
    /// training).
    pub val_every_epochs: usize,
    /// Stop after this many optimizer steps in total (a budgeted run); a checkpoint is written
    /// there.
    pub max_steps: Option<u64>,
    /// Loaded batches kept ready ahead of the loop.
    pub prefetch: usize,
    /// `f32`, or mixed precision `bf16` / `f16`: the convolutions in half precision, weights,
    /// losses and gradients in f32 (`cobev_ops::autocast`). On a GPU only; the CPU trains in f32.
    #[serde(skip_serializing_if = "Precision::is_f32")]
    pub precision: Precision,
}

/// `train.precision`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    Bf16,
    F16,
}

impl Precision {
    pub fn is_f32(&self) -> bool {
        *self == Precision::F32
    }

    /// The autocast dtype (`None` for f32).
    pub fn half(self) -> Option<candle_core::DType> {
        match self {
            Precision::F32 => None,
            Precision::Bf16 => Some(candle_core::DType::BF16),
            Precision::F16 => Some(candle_core::DType::F16),
        }
    }
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            epochs: 100,
            batch_size: 8,
            drop_last: true,
            shuffle: true,
            seed: 0,
            lr: None,
            lr_per_image: REFERENCE_LR_PER_IMAGE,
            optimizer: AdamWConfig::default(),
            schedule: MultiStepLr::default(),
            grad_clip_norm: Some(5.0),
            checkpoint_every_epochs: 1,
            checkpoint_every_steps: None,
            val_every_epochs: 1,
            max_steps: None,
            prefetch: 2,
            precision: Precision::F32,
        }
    }
}

impl TrainOptions {
    /// Checks every field; the error names it (`train.batch_size`, …) and the allowed range.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(1..=100_000).contains(&self.epochs) {
            return Err(format!("`epochs` = {}: expected 1 to 100000", self.epochs));
        }
        if !(1..=4096).contains(&self.batch_size) {
            return Err(format!(
                "`batch_size` = {}: expected 1 to 4096",
                self.batch_size
            ));
        }
        if let Some(lr) = self.lr {
            if !(lr.is_finite() && lr > 0.0 && lr <= 10.0) {
                return Err(format!("`lr` = {lr}: expected a value in (0, 10]"));
            }
        }
        if !(self.lr_per_image.is_finite() && self.lr_per_image > 0.0 && self.lr_per_image <= 1.0) {
            return Err(format!(
                "`lr_per_image` = {}: expected a value in (0, 1]",
                self.lr_per_image
            ));
        }
        self.optimizer
            .validate()
            .map_err(|e| within("optimizer", &e))?;
        self.schedule
            .validate()
            .map_err(|e| within("schedule", &e))?;
        if let Some(c) = self.grad_clip_norm {
            if !(c.is_finite() && c > 0.0) {
                return Err(format!(
                    "`grad_clip_norm` = {c}: expected a positive value (or null for none)"
                ));
            }
        }
        if self.checkpoint_every_steps == Some(0) {
            return Err("`checkpoint_every_steps` = 0: expected ≥ 1 (or null)".into());
        }
        if self.max_steps == Some(0) {
            return Err("`max_steps` = 0: expected ≥ 1 (or null)".into());
        }
        if !(1..=64).contains(&self.prefetch) {
            return Err(format!("`prefetch` = {}: expected 1 to 64", self.prefetch));
        }
        Ok(())
    }

    /// The base learning rate (before the schedule).
    pub fn base_lr(&self) -> f64 {
        self.lr
            .unwrap_or_else(|| scaled_lr(self.lr_per_image, self.batch_size))
    }
}

/// "`field` = …" → "`section.field` = …".
pub(crate) fn within(section: &str, e: &str) -> String {
    match e.strip_prefix('`') {
        Some(rest) => format!("`{section}.{rest}"),
        None => format!("{section}: {e}"),
    }
}

/// Where and how a run writes.
#[derive(Debug, Clone)]
pub struct RunSpec {
    pub out_dir: PathBuf,
    /// Continue from the latest checkpoint under `out_dir`.
    pub resume: bool,
    /// The model config (fingerprinted into every checkpoint).
    pub model_config: serde_json::Value,
    /// The whole training config (stored for the record).
    pub train_config: serde_json::Value,
    /// Show an indicatif progress bar.
    pub progress: bool,
    /// Stop (with a checkpoint) after the first step that ends past this instant: a wall-clock
    /// budget (the demo). The stopping step then depends on the machine's speed; the steps
    /// themselves do not.
    pub deadline: Option<Instant>,
    /// Top-level model-config sections that do not change what the weights mean (see
    /// [`checkpoint::check_config_ignoring`]): a resumed run may change them with
    /// `allow_config_change`.
    pub ignore_keys: Vec<&'static str>,
    /// Resume even when the config changed in fields that alter the loss trace (learning
    /// rate, batch size, augmentation, loss weights, ...); without it such a resume is refused.
    pub allow_config_change: bool,
}

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// Optimizer steps taken in total (including those before a resume).
    pub global_step: u64,
    /// Losses of the steps this process took, in order.
    pub losses: Vec<f64>,
    pub last_checkpoint: Option<PathBuf>,
    pub metrics_log: PathBuf,
    pub loss_curve: PathBuf,
    pub wall_s: f64,
    /// Samples per second over this process's steps.
    pub samples_per_s: f64,
}

/// The metrics log of a run folder.
pub fn metrics_path(out_dir: &Path) -> PathBuf {
    out_dir.join("metrics.jsonl")
}

/// The loss-curve PNG of a run folder.
pub fn loss_curve_path(out_dir: &Path) -> PathBuf {
    out_dir.join("loss.png")
}

struct Position {
    epoch: usize,
    batch: usize,
    step: u64,
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(candle_core::DType::F64)?
        .sum_all()?
        .to_scalar::<f64>()?)
}

/// A resume continues the uninterrupted run's trace only with the settings that made it: the
/// differences between the checkpoint's configs and the run's that would change it are an
/// error (a warning with `allow_config_change`).
fn check_trace_unchanged(
    dir: &Path,
    st: &checkpoint::CheckpointState,
    run: &RunSpec,
) -> Result<()> {
    let mut changed: Vec<String> = checkpoint::trace_changes(
        &st.model_config,
        &run.model_config,
        &checkpoint::TRACE_NEUTRAL_MODEL_KEYS,
    )
    .into_iter()
    .map(|p| format!("model.{p}"))
    .collect();
    if st.train_config.is_null() {
        tracing::warn!(
            "{}: the checkpoint stores no training config; its learning rate, batch size and \
             augmentation cannot be compared with this run's",
            dir.display()
        );
    } else {
        changed.extend(checkpoint::trace_changes(
            &st.train_config,
            &run.train_config,
            &checkpoint::TRACE_NEUTRAL_TRAIN_FIELDS,
        ));
    }
    if changed.is_empty() {
        return Ok(());
    }
    let n = changed.len();
    changed.truncate(12);
    let list = format!("{}{}", changed.join(", "), if n > 12 { ", …" } else { "" });
    if run.allow_config_change {
        tracing::warn!(
            "resuming {} with a changed config ({list}): the loss trace differs from an \
             uninterrupted run's",
            dir.display()
        );
        return Ok(());
    }
    Err(PipelineError::checkpoint(
        dir,
        format!(
            "--resume: the config changed since this checkpoint in {n} field(s) that alter the \
             loss trace: {list}; restore them, or pass --allow-config-change to continue with \
             the new values"
        ),
    ))
}

/// Trains `model` (whose variables live in `varmap`) on `loader`. `validate(model, epoch, step)`
/// runs every `val_every_epochs` epochs and at the end; what it returns goes to the log.
pub fn train<M, L, V>(
    model: &M,
    varmap: &VarMap,
    loader: Arc<L>,
    opts: &TrainOptions,
    run: &RunSpec,
    mut validate: V,
) -> Result<RunSummary>
where
    M: TrainModel,
    L: BatchLoader<Batch = M::Batch>,
    V: FnMut(&M, usize, u64) -> Result<Option<serde_json::Value>>,
{
    opts.validate()
        .map_err(|e| PipelineError::invalid(format!("train config: {e}")))?;
    let n = loader.num_samples();
    let per_epoch = batches(&(0..n).collect::<Vec<_>>(), opts.batch_size, opts.drop_last).len();
    if per_epoch == 0 {
        return Err(PipelineError::invalid(format!(
            "the training split has {n} samples, fewer than one batch of {} (drop_last)",
            opts.batch_size
        )));
    }
    let out = &run.out_dir;
    let mut opt = AdamW::new(model.trainable_vars(varmap), opts.optimizer, opts.base_lr())?;
    let mut seed = opts.seed;

    // Where to start.
    checkpoint::clean_temporaries(out)?;
    let existing = checkpoint::latest(out)?;
    let mut last_checkpoint = None;
    // The run's progress where this process starts (the schedule's p, module docs of
    // `schedule`): stored in checkpoints, so that a resumed time-budgeted run continues it.
    let mut start_progress = 0.0;
    let mut pos = Position {
        epoch: 0,
        batch: 0,
        step: 0,
    };
    match (run.resume, existing) {
        (true, None) => {
            return Err(PipelineError::invalid(format!(
                "--resume: no checkpoint under {} to resume from",
                out.join(CHECKPOINT_DIR).display()
            )))
        }
        (false, Some(p)) => {
            return Err(PipelineError::invalid(format!(
                "{} already holds checkpoints (latest {}); pass --resume to continue that run \
                 or choose another output folder",
                out.display(),
                p.display()
            )))
        }
        (true, Some(dir)) => {
            let st = checkpoint::read_state(&dir)?;
            checkpoint::check_config_ignoring(&dir, &st, &run.model_config, &run.ignore_keys)?;
            check_trace_unchanged(&dir, &st, run)?;
            if st.seed != opts.seed {
                tracing::warn!(
                    "resuming with the checkpoint's seed {} (the config says {})",
                    st.seed,
                    opts.seed
                );
            }
            checkpoint::load_model(&dir, varmap)?;
            checkpoint::load_optimizer(&dir, &st, &mut opt)?;
            seed = st.seed;
            start_progress = st.progress.unwrap_or(0.0);
            pos = Position {
                epoch: st.epoch,
                batch: st.batch_in_epoch,
                step: st.global_step,
            };
            tracing::info!(
                "resuming from {} (epoch {}, batch {}, step {})",
                dir.display(),
                pos.epoch,
                pos.batch,
                pos.step
            );
            last_checkpoint = Some(dir);
        }
        (false, None) => {}
    }
    std::fs::create_dir_all(out).map_err(|e| cobev_data::DataError::io(out, e))?;
    let config_text = serde_json::to_string_pretty(&run.train_config).expect("json serialises");
    cobev_data::error::write_atomic(out.join("train_config.json"), config_text.as_bytes())?;
    let mlog_path = metrics_path(out);
    let mut mlog = MetricsLog::open(&mlog_path, run.resume.then_some(pos.step))?;

    let total_steps = {
        let all = (opts.epochs * per_epoch) as u64;
        opts.max_steps.map_or(all, |m| m.min(all))
    };
    let bar = if run.progress {
        ProgressBar::new(total_steps)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} epoch {prefix} [{bar:30}] {pos}/{len} steps {msg} (eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_position(pos.step.min(total_steps));

    let save =
        |pos: &Position, opt: &AdamW, last_loss: Option<f64>, progress: f64| -> Result<PathBuf> {
            let dir = out
                .join(CHECKPOINT_DIR)
                .join(CheckpointState::dir_name(pos.step));
            let state = CheckpointState {
                format: checkpoint::FORMAT.into(),
                epoch: pos.epoch,
                batch_in_epoch: pos.batch,
                global_step: pos.step,
                seed,
                config_hash: checkpoint::fingerprint(&run.model_config),
                model_config: run.model_config.clone(),
                train_config: run.train_config.clone(),
                optimizer: Some(opt.state()),
                last_loss,
                progress: Some(progress),
            };
            checkpoint::save(&dir, varmap, Some(opt), &state)?;
            tracing::info!("checkpoint {}", dir.display());
            Ok(dir)
        };

    let started = Instant::now();
    let time_budget = run
        .deadline
        .map(|d| d.saturating_duration_since(started).as_secs_f64().max(1e-3));
    // p = max(step fraction, time fraction); under a time budget the time fraction runs from
    // the progress the run had when this process took it over.
    let progress_at = |step: u64| -> f64 {
        let by_steps = step as f64 / total_steps.max(1) as f64;
        let by_time = time_budget.map_or(0.0, |b| {
            start_progress + (1.0 - start_progress) * started.elapsed().as_secs_f64() / b
        });
        by_steps.max(by_time).clamp(0.0, 1.0)
    };
    let mut progress = start_progress;
    let mut losses = Vec::new();
    let mut samples_done = 0usize;
    let mut last_loss = None;
    let vars: Vec<candle_core::Var> = opt.vars().map(|(_, v)| v.clone()).collect();
    let budget_hit = |step: u64| opts.max_steps.is_some_and(|m| step >= m);

    'epochs: while pos.epoch < opts.epochs && !budget_hit(pos.step) {
        let epoch = pos.epoch;
        bar.set_prefix(format!("{}/{}", epoch + 1, opts.epochs));
        let order = epoch_order(n, seed, epoch, opts.shuffle);
        let todo: Vec<Vec<usize>> = batches(&order, opts.batch_size, opts.drop_last)
            .into_iter()
            .skip(pos.batch)
            .collect();
        let eseed = epoch_seed(seed, epoch);
        let l = Arc::clone(&loader);
        let prefetch = Prefetcher::new(todo, opts.prefetch, move |ix: &[usize]| {
            l.load(ix, eseed).map(|b| (ix.len(), b))
        });
        let mut t_step = Instant::now();
        let mut epoch_loss = 0.0;
        let mut epoch_steps = 0usize;
        for item in prefetch {
            let (bs, batch) = item?;
            let step = pos.step;
            progress = progress_at(step).max(progress);
            let lr = opts.schedule.lr(opts.base_lr(), epoch, step, progress);
            opt.set_lr(lr);
            model.begin_step(step);
            let out_losses = model.losses(&batch)?;
            let loss = scalar(&out_losses.total)?;
            let mut parts = BTreeMap::new();
            for (k, v) in &out_losses.parts {
                parts.insert(k.clone(), scalar(v)?);
            }
            let non_finite = |what: &str, value: f64| PipelineError::NonFinite {
                what: what.to_string(),
                value,
                step: step + 1,
                epoch,
                last_checkpoint: last_checkpoint.clone(),
            };
            if !loss.is_finite() {
                bar.abandon();
                let bad: Vec<String> = parts
                    .iter()
                    .filter(|(_, v)| !v.is_finite())
                    .map(|(k, _)| k.clone())
                    .collect();
                let what = if bad.is_empty() {
                    "loss".to_string()
                } else {
                    format!("loss (in {})", bad.join(", "))
                };
                return Err(non_finite(&what, loss));
            }
            let mut grads = out_losses.total.backward()?;
            let grad_norm = match opts.grad_clip_norm {
                Some(c) => clip_grad_norm(&mut grads, vars.iter(), c)?,
                None => crate::training::clip::grad_norm(&grads, vars.iter())?,
            };
            if !grad_norm.is_finite() {
                bar.abandon();
                return Err(non_finite("gradient norm", grad_norm));
            }
            opt.step(&grads)?;
            drop(grads);
            drop(out_losses);
            pos.step += 1;
            pos.batch += 1;
            let dt = t_step.elapsed().as_secs_f64();
            t_step = Instant::now();
            samples_done += bs;
            let sps = bs as f64 / dt.max(1e-9);
            losses.push(loss);
            last_loss = Some(loss);
            epoch_loss += loss;
            epoch_steps += 1;
            mlog.append(&Record::Train(TrainRecord {
                epoch,
                step: pos.step,
                loss,
                losses: parts,
                lr,
                progress: Some(progress),
                grad_norm,
                samples_per_s: sps,
                elapsed_s: started.elapsed().as_secs_f64(),
            }))?;
            bar.set_position(pos.step);
            bar.set_message(format!("loss {loss:.4} | {sps:.2} samples/s"));
            let epoch_done = pos.batch == per_epoch;
            if epoch_done {
                pos.epoch += 1;
                pos.batch = 0;
            }
            let periodic = opts
                .checkpoint_every_steps
                .is_some_and(|k| pos.step.is_multiple_of(k));
            if budget_hit(pos.step) {
                last_checkpoint = Some(save(&pos, &opt, last_loss, progress)?);
                tracing::info!("reached max_steps = {}", pos.step);
                break 'epochs;
            }
            if run.deadline.is_some_and(|d| Instant::now() >= d) {
                last_checkpoint = Some(save(&pos, &opt, last_loss, progress)?);
                tracing::info!("time budget used up at step {}", pos.step);
                break 'epochs;
            }
            if periodic && !epoch_done {
                last_checkpoint = Some(save(&pos, &opt, last_loss, progress)?);
            }
            if epoch_done {
                break;
            }
        }
        if pos.epoch == epoch {
            // The loader stopped before the epoch's end without an error: cannot happen unless
            // the loader thread died.
            return Err(PipelineError::invalid(format!(
                "the data loader stopped early in epoch {}",
                epoch + 1
            )));
        }
        if epoch_steps > 0 {
            tracing::info!(
                "epoch {}/{}: mean loss {:.5} over {epoch_steps} steps",
                epoch + 1,
                opts.epochs,
                epoch_loss / epoch_steps as f64
            );
        }
        let last_epoch = pos.epoch == opts.epochs;
        let val_due = opts.val_every_epochs > 0
            && (pos.epoch.is_multiple_of(opts.val_every_epochs) || last_epoch);
        if val_due {
            if let Some(m) = validate(model, epoch, pos.step)? {
                mlog.append(&Record::Val(ValRecord {
                    epoch,
                    step: pos.step,
                    metrics: m,
                }))?;
            }
        }
        let ck_due = last_epoch
            || (opts.checkpoint_every_epochs > 0
                && pos.epoch.is_multiple_of(opts.checkpoint_every_epochs))
            || opts
                .checkpoint_every_steps
                .is_some_and(|k| pos.step.is_multiple_of(k));
        if ck_due {
            last_checkpoint = Some(save(&pos, &opt, last_loss, progress)?);
        }
        if let Err(e) = plot_loss_curve(
            &read_log(&mlog_path)?,
            "training loss",
            &loss_curve_path(out),
        ) {
            tracing::warn!("loss curve not drawn: {e}");
        }
    }
    bar.finish_and_clear();
    let curve = loss_curve_path(out);
    plot_loss_curve(&read_log(&mlog_path)?, "training loss", &curve)?;
    let wall_s = started.elapsed().as_secs_f64();
    Ok(RunSummary {
        global_step: pos.step,
        losses,
        last_checkpoint,
        metrics_log: mlog_path,
        loss_curve: curve,
        wall_s,
        samples_per_s: samples_done as f64 / wall_s.max(1e-9),
    })
}

/// The loss trace (step, loss) of a run's metrics log.
pub fn loss_trace(out_dir: &Path) -> Result<Vec<(u64, f64)>> {
    Ok(read_log(&metrics_path(out_dir))?
        .into_iter()
        .filter_map(|r| match r {
            Record::Train(t) => Some((t.step, t.loss)),
            _ => None,
        })
        .collect())
}

#[cfg(test)]
mod tests;
