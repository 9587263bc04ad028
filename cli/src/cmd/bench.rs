//! `cobev bench`: stock candle against the project's convolutions, side by side in one run, on
//! the conv shapes of the DAIR-V2X-I R50 configuration at 864×1536 (forward, and forward +
//! backward of input and weight), or (`--model`) on whole networks of the detector. The
//! measurements are `cobev_pipeline::bench::conv_bench` and `cobev_pipeline::bench::step_bench`; this prints
//! their markdown tables (docs/performance.md keeps the figures).

use anyhow::Context;
use cobev_pipeline::bench::conv_bench::{bench_layers, bench_network, load_average};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    /// Repetitions per shape and backend (after one warm-up).
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Only the layers whose name contains this (e.g. `r50.l3.3x3`, `dhn`, `head`).
    #[arg(long)]
    filter: Option<String>,
    /// Instead of the comparison, time the fast op's forward, grad-input and grad-weight
    /// passes separately (minimum over the repetitions).
    #[arg(long)]
    passes: bool,
    /// Force every tile of the fast kernels to this many output pixels (tuning only; 0 keeps
    /// the automatic choice).
    #[arg(long, default_value_t = 0)]
    tile_px: usize,
    /// Instead of single layers, time a whole network at 864×1536, batch 1: `r50` (the image
    /// backbone) or `image` (backbone + SECONDFPN + DepthHeightNet, everything before the
    /// voxel pooling). Forward in eval mode, and forward + backward in train mode (no warm-up
    /// round: the passes take seconds to minutes); or `detector`, the whole DAIR-V2X-I R50
    /// detector (configs/dair_r50_128x128.json: image branch, voxel pooling, CFS, BEV encoder,
    /// head), forward in eval mode only; or `train-step`, the training step of `--config` (a
    /// training config): forward with the losses, backward and AdamW on one batch of its
    /// training split, `--warmup` + `--steps` times.
    #[arg(long, value_parser = ["r50", "image", "detector", "train-step"])]
    model: Option<String>,
    /// The training config of `--model train-step` (e.g. configs/train/cpu_r18_synth.json).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Batch size of `--model train-step` (default: the config's).
    #[arg(long)]
    batch: Option<usize>,
    /// Timed steps of `--model train-step` (after the warm-up).
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Untimed warm-up steps of `--model train-step`.
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Write the `--model train-step` timings (every step, medians, peak RSS) to this JSON file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also write the markdown table to this file.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    a.device.select()?;
    anyhow::ensure!(a.reps > 0, "--reps must be at least 1");
    if a.model.as_deref() == Some("train-step") {
        return run_train_step(&a);
    }
    anyhow::ensure!(
        a.config.is_none(),
        "--config is for --model train-step (the other benchmarks build fixed networks)"
    );
    let report = match &a.model {
        Some(m) => bench_network(m, a.reps, true)?,
        None => bench_layers(a.filter.as_deref(), a.reps, a.passes, a.tile_px, true)?,
    };
    println!("{report}");
    if let Some(path) = &a.out {
        cobev_data::error::write_atomic(path, report.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// `--model train-step`: the project's training step (`cobev_pipeline::bench::step_bench`).
fn run_train_step(a: &Args) -> anyhow::Result<()> {
    let path = a
        .config
        .as_ref()
        .context("--model train-step needs --config (a training config)")?;
    let cfg = cobev_pipeline::config::TrainConfig::from_file(path)?;
    let load_before = load_average();
    let r = cobev_pipeline::bench::step_bench::bench_train_step(&cfg, a.batch, a.steps, a.warmup)?;
    let m = &r.median;
    println!(
        "{}: {} parameters, batch {}, {} rayon threads; load average {load_before} before, {} after\n\
         median of {} steps: step {:.3} s (forward {:.3}, backward {:.3}, optimizer {:.3}), \
         {:.0} minor faults per step, peak RSS {:.0} MiB",
        path.display(),
        r.parameters,
        r.batch,
        r.threads,
        load_average(),
        a.steps,
        m.step_s,
        m.forward_s,
        m.backward_s,
        m.optimizer_s,
        m.minor_faults,
        r.peak_rss_bytes as f64 / (1u64 << 20) as f64
    );
    if let Some(p) = &a.json {
        cobev_data::error::write_atomic(p, serde_json::to_string_pretty(&r)?.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
