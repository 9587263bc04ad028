use std::path::PathBuf;

use cobev_data::augmentation::perturb::PerturbConfig;
use cobev_pipeline::commands::run::perturb_checkpoint;
use cobev_pipeline::config::TrainConfig;
use cobev_pipeline::evaluation::inference::InferOptions;
use cobev_pipeline::evaluation::robustness::{conditions, SweepOptions};

/// The paper's robustness sweep: evaluate a checkpoint under seeded calibration noise (focal
/// scale ~ N(1, 0.2), roll and pitch ~ N(0°, 1.67°), image warped consistently).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The training config of the checkpoint.
    #[arg(long)]
    pub config: PathBuf,
    /// Disturb the focal length. With none of --focal/--roll/--pitch, the paper's six rows.
    #[arg(long)]
    pub focal: bool,
    #[arg(long)]
    pub roll: bool,
    #[arg(long)]
    pub pitch: bool,
    /// σ of the focal scale around 1, in [0, 1] [the paper's 0.2]. With --roll-std-deg and
    /// --pitch-std-deg, a noise-magnitude sweep runs one command per magnitude.
    #[arg(long)]
    pub focal_std: Option<f64>,
    /// σ of the roll around 0°, degrees, in [0, 10] [the paper's 1.67].
    #[arg(long)]
    pub roll_std_deg: Option<f64>,
    /// σ of the pitch around 0°, degrees, in [0, 10] [the paper's 1.67].
    #[arg(long)]
    pub pitch_std_deg: Option<f64>,
    /// Independent draws per disturbed row (the table shows their mean).
    #[arg(long, default_value_t = 1)]
    pub trials: usize,
    /// Seed of the draws (trial t uses seed + t).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Only the first N frames of the split.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Folder for robustness.json and robustness.txt: empty, or a previous output of
    /// `cobev perturb`.
    #[arg(long, default_value = "runs/perturb")]
    pub out: PathBuf,
    /// Write into --out even if it holds other files (a previous table is replaced).
    #[arg(long)]
    pub force: bool,
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    a.device.select()?;
    // Before the sweep, not after it: a refused folder costs nothing.
    cobev_pipeline::outdir::PERTURB.check(&a.out, a.force)?;
    let paper = PerturbConfig::default();
    let noise = PerturbConfig {
        focal_std: a.focal_std.unwrap_or(paper.focal_std),
        roll_std_deg: a.roll_std_deg.unwrap_or(paper.roll_std_deg),
        pitch_std_deg: a.pitch_std_deg.unwrap_or(paper.pitch_std_deg),
        ..paper
    };
    // Before the model loads: the field named is the flag's (`focal_std` = --focal-std).
    noise.validate().map_err(|e| {
        anyhow::anyhow!("noise magnitude (--focal-std, --roll-std-deg, --pitch-std-deg): {e}")
    })?;
    let cfg = TrainConfig::from_file(&a.config)?;
    let opts = SweepOptions {
        conditions: conditions(a.focal, a.roll, a.pitch),
        trials: a.trials,
        seed: a.seed,
        noise,
        infer: InferOptions {
            limit: a.limit,
            progress: !a.quiet,
            ..Default::default()
        },
    };
    let r = perturb_checkpoint(&cfg, &a.checkpoint, &a.split, &opts, &a.out)?;
    print!("{}", r.table());
    println!(
        "written: {} and {}",
        a.out.join("robustness.json").display(),
        a.out.join("robustness.txt").display()
    );
    Ok(())
}
