//! The training step of a training config, timed (issue 13; `cobev bench --model train-step`):
//! forward with the losses, backward, and the optimizer (gradient clipping + AdamW) of
//! `train`'s loop, on one batch loaded once from the config's training split, repeated. Each step
//! also reports the minor page faults it caused (freshly mapped memory) and the run its peak
//! resident size. `scripts/bench/train_step_vs_pytorch.sh` runs it beside the PyTorch peer.

use std::sync::Arc;
use std::time::Instant;

use candle_core::Var;
use candle_nn::VarMap;
use cobev_model::batch::Batch;
use serde::Serialize;

use cobev_ops::conv2d::bench::median;

use crate::config::TrainConfig;
use crate::model::{build, DetectorTrainee, SampleLoader};
use crate::training::clip::{clip_grad_norm, grad_norm};
use crate::training::optim::AdamW;
use crate::training::train::{BatchLoader, TrainModel};
use crate::{PipelineError, Result};

/// One timed step.
#[derive(Debug, Clone, Serialize)]
pub struct StepTiming {
    pub step: usize,
    pub warmup: bool,
    pub forward_s: f64,
    pub backward_s: f64,
    pub optimizer_s: f64,
    pub step_s: f64,
    pub minor_faults: u64,
    pub loss: f64,
    pub grad_norm: f64,
}

/// Medians over the steps after the warm-up.
#[derive(Debug, Clone, Serialize)]
pub struct StepMedians {
    pub forward_s: f64,
    pub backward_s: f64,
    pub optimizer_s: f64,
    pub step_s: f64,
    pub minor_faults: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct StepBenchReport {
    pub peer: &'static str,
    pub config: String,
    pub parameters: usize,
    pub batch: usize,
    pub threads: usize,
    pub median: StepMedians,
    /// `VmHWM` of the process at the end (bytes; 0 where /proc is missing).
    pub peak_rss_bytes: u64,
    pub steps: Vec<StepTiming>,
}

/// Minor page faults of this process so far (all threads; 0 where /proc is missing).
pub fn minor_faults() -> u64 {
    // /proc/self/stat: "pid (comm) state ppid …"; minflt is the 10th field, the 8th after the
    // parenthesised name (which may hold spaces).
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let rest = &s[s.rfind(')')? + 1..];
            rest.split_whitespace().nth(7)?.parse().ok()
        })
        .unwrap_or(0)
}

/// Peak resident set size of this process in bytes (`VmHWM`; 0 where /proc is missing).
pub fn peak_rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
            let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
            Some(kb * 1024)
        })
        .unwrap_or(0)
}

/// A detector seeded by the config on the selected device and the first `bs` samples of its
/// training split as one augmented batch: what a step benchmark or check repeats. `what` names
/// the caller in errors.
pub(crate) fn seeded_batch(
    cfg: &TrainConfig,
    bs: usize,
    what: &str,
) -> Result<(VarMap, DetectorTrainee, Batch)> {
    crate::setup::configure_threads(cfg.threads);
    let ds = Arc::new(crate::setup::supervised_spec(cfg).open()?);
    if ds.len() < bs {
        return Err(PipelineError::invalid(format!(
            "{what}: the training split of {} has {} samples, fewer than a batch of {bs}",
            cfg.path.display(),
            ds.len()
        )));
    }
    let seed = cfg.train.seed;
    let (varmap, det) = build(&cfg.model, seed)?;
    crate::model::check_training_memory(&cfg.model, &varmap, bs)?;
    let loader = SampleLoader::new(Arc::clone(&ds), cfg.augmentation, cfg.model.clone());
    let seed0 = crate::training::loader::epoch_seed(seed, 0);
    if cfg.model.lifting.camera_norm == cobev_model::config::CameraNorm::Frozen {
        // A few samples suffice: the statistics change the values, not the work.
        loader.set_camera_norm_stats(&varmap, ds.len().min(32), seed0)?;
    }
    let batch = loader.load(&(0..bs).collect::<Vec<_>>(), seed0)?;
    Ok((varmap, DetectorTrainee::new(det, seed), batch))
}

/// Times `warmup + steps` training steps of `cfg` at `batch` samples (the config's batch size
/// when `None`). The weights change every step (it is training); the batch does not.
pub fn bench_train_step(
    cfg: &TrainConfig,
    batch: Option<usize>,
    steps: usize,
    warmup: usize,
) -> Result<StepBenchReport> {
    let bs = batch.unwrap_or(cfg.train.batch_size);
    if bs < 2 || steps == 0 {
        return Err(PipelineError::invalid(format!(
            "train-step bench: batch {bs} (at least 2, BatchNorm needs it) and {steps} timed \
             steps (at least 1)"
        )));
    }
    crate::setup::configure_precision(cfg.train.precision)?;
    let (varmap, trainee, data) = seeded_batch(cfg, bs, "train-step bench")?;
    // As `cobev model-info` counts them: BatchNorm statistics are not parameters.
    let parameters = cobev_model::detector::varmap_table(&varmap).total();
    let mut opt = AdamW::new(
        trainee.trainable_vars(&varmap),
        cfg.train.optimizer,
        cfg.train.base_lr(),
    )?;
    let vars: Vec<Var> = opt.vars().map(|(_, v)| v.clone()).collect();
    let mut out = Vec::with_capacity(warmup + steps);
    for i in 0..warmup + steps {
        let f0 = minor_faults();
        let t0 = Instant::now();
        trainee.begin_step(i as u64);
        let losses = trainee.losses(&data)?;
        let loss = losses
            .total
            .to_dtype(candle_core::DType::F64)?
            .to_scalar::<f64>()?;
        let t1 = Instant::now();
        let mut grads = losses.total.backward()?;
        let t2 = Instant::now();
        let gn = match cfg.train.grad_clip_norm {
            Some(c) => clip_grad_norm(&mut grads, vars.iter(), c)?,
            None => grad_norm(&grads, vars.iter())?,
        };
        opt.step(&grads)?;
        drop(grads);
        drop(losses);
        let t3 = Instant::now();
        let s = StepTiming {
            step: i + 1,
            warmup: i < warmup,
            forward_s: (t1 - t0).as_secs_f64(),
            backward_s: (t2 - t1).as_secs_f64(),
            optimizer_s: (t3 - t2).as_secs_f64(),
            step_s: (t3 - t0).as_secs_f64(),
            minor_faults: minor_faults().saturating_sub(f0),
            loss,
            grad_norm: gn,
        };
        tracing::info!(
            "step {}: forward {:.3} s, backward {:.3} s, optimizer {:.3} s, {} minor faults, loss {:.4}",
            s.step,
            s.forward_s,
            s.backward_s,
            s.optimizer_s,
            s.minor_faults,
            s.loss
        );
        out.push(s);
    }
    let timed: Vec<&StepTiming> = out.iter().filter(|s| !s.warmup).collect();
    let med = |f: fn(&StepTiming) -> f64| median(&timed.iter().map(|s| f(s)).collect::<Vec<_>>());
    Ok(StepBenchReport {
        peer: "cobev",
        config: cfg.path.display().to_string(),
        parameters,
        batch: bs,
        threads: rayon::current_num_threads(),
        median: StepMedians {
            forward_s: med(|s| s.forward_s),
            backward_s: med(|s| s.backward_s),
            optimizer_s: med(|s| s.optimizer_s),
            step_s: med(|s| s.step_s),
            minor_faults: med(|s| s.minor_faults as f64),
        },
        peak_rss_bytes: peak_rss_bytes(),
        steps: out,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn process_counters_read_from_proc() {
        let before = minor_faults();
        // Touch 64 MiB of fresh pages: at least some faults must show up.
        let mut v = vec![0u8; 64 << 20];
        for i in (0..v.len()).step_by(4096) {
            v[i] = 1;
        }
        std::hint::black_box(&v);
        assert!(minor_faults() > before, "no minor faults counted");
        assert!(peak_rss_bytes() >= 64 << 20);
    }
}
