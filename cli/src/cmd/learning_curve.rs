use std::path::PathBuf;

use cobev_pipeline::commands::learning_curve::learning_curve;
use cobev_pipeline::config::TrainConfig;

/// Evaluate every checkpoint of a training run: headline AP against the step (curve.json,
/// curve.png), per split.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    /// The run's training config.
    #[arg(long)]
    pub config: PathBuf,
    /// The run folder (`cobev train --out`).
    #[arg(long)]
    pub run: PathBuf,
    /// Splits to evaluate (repeat) [default: val].
    #[arg(long)]
    pub split: Vec<String>,
    /// Only the first N frames of each split.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Every k-th checkpoint (the last always).
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    #[arg(long, default_value = "moderate")]
    pub difficulty: String,
    /// Folder for the evaluations, curve.json and curve.png.
    #[arg(long, default_value = "runs/learning-curve")]
    pub out: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    a.device.select()?;
    let cfg = TrainConfig::from_file(&a.config)?;
    let splits = if a.split.is_empty() {
        vec!["val".to_string()]
    } else {
        a.split.clone()
    };
    let c = learning_curve(
        &cfg,
        &a.run,
        &splits,
        a.limit,
        a.every,
        &a.difficulty,
        &a.out,
    )?;
    println!(
        "step  split         frames  {}",
        c.points
            .first()
            .map(|p| p
                .ap
                .iter()
                .map(|(k, _)| format!("{k:>11}"))
                .collect::<Vec<_>>()
                .join(" "))
            .unwrap_or_default()
    );
    for p in &c.points {
        let aps: Vec<String> = p.ap.iter().map(|(_, v)| format!("{v:11.2}")).collect();
        println!(
            "{:<5} {:<13} {:>6}  {}",
            p.step,
            p.split,
            p.frames,
            aps.join(" ")
        );
    }
    println!("written: {} and {}", c.json.display(), c.png.display());
    Ok(())
}
