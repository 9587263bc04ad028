use std::path::PathBuf;

use anyhow::Context;
use cobev_pipeline::commands::run::train_config;
use cobev_pipeline::config::TrainConfig;
use cobev_pipeline::setup::{deadline_in, TrainRun};

/// Train the detector of a config (AdamW, the reference LR schedule, gradient clipping,
/// ida/bda/camera-perturbation augmentation, periodic validation, atomic checkpoints).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    /// Training config (JSON; see docs/cli.md and configs/).
    #[arg(long)]
    pub config: PathBuf,
    /// Run folder: checkpoints/, metrics.jsonl, loss.png, train_config.json.
    #[arg(long, default_value = "runs/train")]
    pub out: PathBuf,
    /// Continue from the run folder's latest checkpoint (same loss trace as without the
    /// interruption).
    #[arg(long)]
    pub resume: bool,
    /// With --resume: continue although the config changed in fields that alter the loss
    /// trace (learning rate, batch size, augmentation, loss weights, ...).
    #[arg(long, requires = "resume")]
    pub allow_config_change: bool,
    /// Stop after this many optimizer steps in total (overrides `train.max_steps`).
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Start from the weights of this checkpoint (same model config) with a fresh optimizer.
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// Wall-clock budget in minutes: stop (with a checkpoint) after the step that uses it up.
    #[arg(long)]
    pub minutes: Option<f64>,
    /// No progress bar (logs only).
    #[arg(long)]
    pub quiet: bool,
    /// Distil from this teacher (a teacher run's checkpoint folder, or its run folder for the
    /// latest checkpoint): the config's detector trains as the student (docs/distillation.md).
    #[arg(long)]
    pub teacher: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    a.device.select()?;
    let cfg = TrainConfig::from_file(&a.config)?;
    // A head class the training set does not have would silently stay untrained.
    let train_set = cfg.data.train.open()?;
    cfg.model
        .check_classes(&train_set.options().classes.names)
        .map_err(|e| e.within("model").in_file(&a.config))?;
    drop(train_set);
    let deadline = a.minutes.map(|m| deadline_in(m, "--minutes")).transpose()?;
    let run = TrainRun {
        out_dir: a.out.clone(),
        resume: a.resume,
        progress: !a.quiet,
        max_steps: a.max_steps,
        init_from: a.init_from.clone(),
        deadline,
        allow_config_change: a.allow_config_change,
    };
    let s = match &a.teacher {
        Some(t) => cobev_pipeline::commands::distill::train_student(&cfg, &run, t),
        None => train_config(&cfg, &run),
    }
    .with_context(|| format!("training {}", a.config.display()))?;
    println!(
        "trained to step {} in {:.1} s ({:.2} samples/s)",
        s.global_step, s.wall_s, s.samples_per_s
    );
    if let Some(c) = &s.last_checkpoint {
        println!("checkpoint:  {}", c.display());
    }
    println!("metrics log: {}", s.metrics_log.display());
    println!("loss curve:  {}", s.loss_curve.display());
    Ok(())
}
