use std::path::PathBuf;

use cobev_model::config::DetectorConfig;
use cobev_pipeline::commands::run::ceiling;
use cobev_pipeline::config::TrainConfig;
use cobev_pipeline::split_evaluation::EvalRun;

/// The geometric ceiling of a detector config: ground-truth boxes snapped to what the config
/// can represent (frustum rays, depth and height bins, the BEV grid's range), evaluated with
/// the benchmark's protocol. A trained model cannot beat it.
#[derive(clap::Args)]
pub struct Args {
    /// Training config: the data, the protocol and (unless --model) the detector config.
    #[arg(long)]
    pub config: PathBuf,
    /// Another detector config to measure on the same data (e.g. configs/tiny.json).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Also snap each centre to its BEV cell's middle (a head without sub-cell offsets).
    #[arg(long)]
    pub snap_bev: bool,
    /// Only the first N frames of the split.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Folder for the snapped predictions (pred/), eval.json and eval.txt (empty, or a
    /// previous output of this command or `eval --checkpoint`, whose files are replaced).
    #[arg(long, default_value = "runs/ceiling")]
    pub out: PathBuf,
    /// Write into --out even if it holds other files (they are kept).
    #[arg(long)]
    pub force: bool,
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let cfg = TrainConfig::from_file(&a.config)?;
    let model = a
        .model
        .as_ref()
        .map(DetectorConfig::from_json_file)
        .transpose()?;
    let run = EvalRun {
        split: a.split.clone(),
        out_dir: a.out.clone(),
        limit: a.limit,
        progress: !a.quiet,
        ..Default::default()
    };
    cobev_pipeline::outdir::EVAL_CHECKPOINT.clear_owned(&a.out, a.force)?;
    let (out, c) = ceiling(&cfg, model.as_ref(), a.snap_bev, &run)?;
    print!("{}", out.result.table());
    let pct = |n: usize| 100.0 * n as f64 / c.boxes.max(1) as f64;
    println!(
        "{} boxes of the head's classes: {} representable ({:.1} %); outside the input image {} \
         ({:.1} %), outside the bins {} ({:.1} %), outside the BEV grid {} ({:.1} %)",
        c.boxes,
        c.kept,
        pct(c.kept),
        c.outside_image,
        pct(c.outside_image),
        c.outside_bins,
        pct(c.outside_bins),
        c.outside_grid,
        pct(c.outside_grid)
    );
    println!("written: {}", out.report_json.display());
    Ok(())
}
