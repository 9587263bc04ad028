//! `cobev device-check`: a device against this binary's CPU kernels (`cobev_pipeline::bench::device_check`).

use std::path::PathBuf;

use anyhow::Context;
use cobev_pipeline::bench::device_check::{run as check, DeviceCheckOptions};

/// Every custom op, one training step of each config (loss terms and gradient norm) and timings
/// on `--device`, against the CPU kernels. `--device cpu` checks the device-generic paths on the
/// CPU. Exits non-zero when a comparison is outside its tolerance.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    /// A training config whose step is compared and timed (repeatable).
    #[arg(long = "config")]
    pub configs: Vec<PathBuf>,
    /// Batch of the step (default: the config's).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Timed repetitions of the forward and of the step (0: no timings).
    #[arg(long, default_value_t = 3)]
    pub timed: usize,
    /// Skip the op cases.
    #[arg(long)]
    pub skip_ops: bool,
    /// Also write the report as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let report = check(&DeviceCheckOptions {
        device: a.device.device,
        configs: a.configs.clone(),
        batch: a.batch,
        timed: a.timed,
        skip_ops: a.skip_ops,
    })?;
    print!("{}", report.to_markdown());
    if let Some(p) = &a.json {
        let text = serde_json::to_string_pretty(&report).expect("json serialises");
        cobev_data::error::write_atomic(p, text.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    if !report.passed {
        anyhow::bail!("the device check failed (see the tables above)");
    }
    Ok(())
}
