use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use cobev_data::error::write_atomic;
use cobev_eval::config::IdsFrom;
use cobev_eval::{evaluate, load_for_config, EvalConfig, FolderSpec, FrameLabels, Protocol};

/// Inputs shared by `cobev eval` and `cobev analyze`.
#[derive(clap::Args)]
pub struct InputArgs {
    /// Prediction folder: one KITTI label file per frame (16 columns, score last). Not with
    /// --checkpoint, which predicts itself.
    #[arg(
        long,
        required_unless_present = "checkpoint",
        conflicts_with = "checkpoint"
    )]
    pub pred: Option<PathBuf>,
    /// Ground-truth folder (label_2), same file names. Not with --checkpoint, which reads the
    /// dataset of its training config.
    #[arg(
        long,
        required_unless_present = "checkpoint",
        conflicts_with = "checkpoint"
    )]
    pub gt: Option<PathBuf>,
    /// Benchmark protocol: dair-v2x-i, rope3d or kitti.
    #[arg(long, default_value = "dair-v2x-i")]
    pub protocol: String,
    /// A JSON evaluation config (see data-specs/eval-json.md); replaces the protocol preset.
    /// With --checkpoint: the checkpoint's *training* config instead (its `data` section gives
    /// the splits and its `eval` section the protocol).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Rope3D denorm folder (`<id>.txt` = `a b c d`): needed by the similarity metrics and
    /// the camera-height analysis.
    #[arg(long)]
    pub denorm: Option<PathBuf>,
    /// Calib folder (`<id>.txt`): cam→ego from Tr_velo_to_cam (ego distances, camera height)
    /// and the ROI-mask key.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Which folder lists the frames: `gt` (a missing prediction file = no detections,
    /// warned) or `pred` (the reference evaluator's rule).
    #[arg(long)]
    pub ids_from: Option<String>,
    /// Class map (preset or JSON file) applied to GT and prediction types before the AP,
    /// e.g. rope3d-kitti for raw Rope3D labels.
    #[arg(long)]
    pub class_map: Option<String>,
}

impl InputArgs {
    /// The protocol preset or the config file, with the flags applied, validated.
    pub fn config(&self) -> anyhow::Result<EvalConfig> {
        let mut cfg = match &self.config {
            Some(p) => EvalConfig::from_json_file(p)?,
            None => {
                let p = Protocol::parse(&self.protocol).with_context(|| {
                    format!(
                        "--protocol {}: expected dair-v2x-i, rope3d or kitti",
                        self.protocol
                    )
                })?;
                EvalConfig::preset(p)
            }
        };
        if let Some(ids) = &self.ids_from {
            cfg.ids_from = match ids.as_str() {
                "gt" => IdsFrom::Gt,
                "pred" => IdsFrom::Pred,
                other => bail!("--ids-from {other}: expected gt or pred"),
            };
        }
        if let Some(m) = &self.class_map {
            cfg.class_map = Some(m.clone());
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// The prediction and GT folders (folder mode; clap makes them required there).
    fn folders(&self) -> anyhow::Result<(&PathBuf, &PathBuf)> {
        match (&self.pred, &self.gt) {
            (Some(p), Some(g)) => Ok((p, g)),
            _ => bail!("--pred and --gt are needed (or --checkpoint with --config)"),
        }
    }

    pub fn spec(&self, cfg: &EvalConfig) -> anyhow::Result<FolderSpec> {
        let (pred, gt) = self.folders()?;
        Ok(FolderSpec {
            gt: gt.clone(),
            pred: pred.clone(),
            denorm: self.denorm.clone(),
            calib: self.calib.clone(),
            ids_from: cfg.ids_from,
        })
    }

    /// Loads the folders with a progress bar; loader warnings are logged and returned.
    pub fn load(&self, cfg: &EvalConfig) -> anyhow::Result<(Vec<FrameLabels>, Vec<String>)> {
        let (pred, gt) = self.folders()?;
        let list_dir = match cfg.ids_from {
            IdsFrom::Gt => gt,
            IdsFrom::Pred => pred,
        };
        let n = count_txt(list_dir);
        let pb = indicatif::ProgressBar::new(n as u64);
        pb.set_style(
            indicatif::ProgressStyle::with_template(
                "loading {bar:40} {pos}/{len} frames {elapsed}",
            )
            .unwrap(),
        );
        let r = load_for_config(&self.spec(cfg)?, cfg, &|| pb.inc(1));
        pb.finish_and_clear();
        let (frames, warnings) = r?;
        for w in &warnings {
            tracing::warn!("{w}");
        }
        Ok((frames, warnings))
    }
}

fn count_txt(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter(|e| e.file_name().to_string_lossy().ends_with(".txt"))
                .count()
        })
        .unwrap_or(0)
}

/// Writes pretty JSON atomically.
pub fn write_json(path: &Path, v: &serde_json::Value) -> anyhow::Result<()> {
    let mut bytes = serde_json::to_vec_pretty(v)?;
    bytes.push(b'\n');
    write_atomic(path, &bytes)?;
    Ok(())
}

/// Evaluate prediction folders with a benchmark's protocol (KITTI AP; Rope3D similarity).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    #[command(flatten)]
    pub input: InputArgs,
    /// Write the results as JSON (schema: data-specs/eval-json.md).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Rope3D: write every matched pair's similarity terms as JSON.
    #[arg(long)]
    pub matches: Option<PathBuf>,
    /// Rope3D: apply the official ROI mask (one mask image, or the tool's mask folder, which
    /// needs --calib). Off by default, like the CoBEV pipeline.
    #[arg(long)]
    pub roi_mask: Option<PathBuf>,
    /// Rope3D: skip the similarity metrics (and the Rope score); no --denorm needed then.
    #[arg(long)]
    pub no_similarity: bool,
    /// Print the effective configuration as JSON and exit (a starting point for --config).
    #[arg(long)]
    pub print_config: bool,
    #[command(flatten)]
    pub model: CheckpointArgs,
}

/// Checkpoint mode of `cobev eval`: run a trained model over a split of its dataset.
#[derive(clap::Args)]
pub struct CheckpointArgs {
    /// A checkpoint folder (or a file in it) of `cobev train`; needs --config (the training
    /// config). Predictions go to <out>/pred, the report to <out>/eval.json and eval.txt.
    #[arg(long, requires = "config")]
    pub checkpoint: Option<PathBuf>,
    /// Split: train, val, homologous, heterologous (Rope3D protocols, or the split of that
    /// name in the dataset's split file), a file of frame ids, or another split name.
    #[arg(long, default_value = "val", requires = "checkpoint")]
    pub split: String,
    /// Evaluate only objects in a distance band LO-HI metres (e.g. 0-100, 100-200 as for the
    /// paper's CoBEV* row): GT outside ignored, predictions outside dropped.
    #[arg(long, requires = "checkpoint")]
    pub range: Option<String>,
    /// Distance measure of --range: ego-x (the BEV grid's forward axis, default), camera or
    /// bev-radius.
    #[arg(long, default_value = "ego-x", requires = "range")]
    pub range_measure: String,
    /// Only the first N frames of the split.
    #[arg(long, requires = "checkpoint")]
    pub limit: Option<usize>,
    /// Output folder of checkpoint mode. It must be empty or a previous output of `cobev eval
    /// --checkpoint`, whose eval.json, eval.txt and pred/*.txt are removed first, so the folder
    /// holds this run's outputs only.
    #[arg(long, default_value = "runs/eval", requires = "checkpoint")]
    pub out: PathBuf,
    /// Before evaluating, re-estimate the BatchNorm running statistics as the average over
    /// this many training batches (augmented as in training; "precise BN"). The checkpoint is
    /// not changed.
    #[arg(long, default_value_t = 0, requires = "checkpoint")]
    pub recalibrate_bn: usize,
    /// Write into --out even if it holds other files (they are kept; only the command's own
    /// files are removed).
    #[arg(long, requires = "checkpoint")]
    pub force: bool,
}

fn run_checkpoint(a: &Args, ckpt: &Path) -> anyhow::Result<()> {
    use cobev_pipeline::evaluation::protocol::RangeBand;
    let cfg_path = a
        .input
        .config
        .as_ref()
        .context("--checkpoint needs --config (the training config)")?;
    let cfg = cobev_pipeline::config::TrainConfig::from_file(cfg_path)?;
    let range = match &a.model.range {
        Some(r) => {
            let m = cobev_eval::binned::DistanceMeasure::parse(&a.model.range_measure)
                .with_context(|| {
                    format!(
                        "--range-measure {}: expected ego-x, camera or bev-radius",
                        a.model.range_measure
                    )
                })?;
            Some(RangeBand::parse(r, m)?)
        }
        None => None,
    };
    let run = cobev_pipeline::split_evaluation::EvalRun {
        split: a.model.split.clone(),
        out_dir: a.model.out.clone(),
        range,
        limit: a.model.limit,
        batch_size: None,
        progress: true,
        recalibrate_bn: a.model.recalibrate_bn,
    };
    cobev_pipeline::outdir::EVAL_CHECKPOINT.clear_owned(&a.model.out, a.model.force)?;
    let o = match cobev_pipeline::commands::run::eval_checkpoint(&cfg, ckpt, &run) {
        Ok(o) => o,
        Err(e) => {
            // A failed run leaves no partial predictions behind.
            let _ = cobev_pipeline::outdir::EVAL_CHECKPOINT.clear_owned(&a.model.out, true);
            let _ = std::fs::remove_dir(a.model.out.join("pred"));
            return Err(e.into());
        }
    };
    print!("{}", o.result.table());
    eprintln!(
        "{} frames at {:.2} frames/s; predictions in {}, report {} and {}",
        o.result.num_frames,
        o.frames_per_s,
        o.pred_dir.display(),
        o.report_json.display(),
        o.report_txt.display()
    );
    if let Some(p) = &a.json {
        write_json(p, &o.result.to_json())?;
        eprintln!("results written to {}", p.display());
    }
    Ok(())
}

pub fn run(a: Args) -> anyhow::Result<()> {
    a.device.select()?;
    if let Some(ckpt) = a.model.checkpoint.clone() {
        return run_checkpoint(&a, &ckpt);
    }
    let mut cfg = a.input.config()?;
    if a.no_similarity {
        cfg.rope3d = None;
    }
    if let Some(m) = &a.roi_mask {
        match cfg.rope3d.as_mut() {
            Some(r) => r.roi_mask = Some(m.clone()),
            None => bail!("--roi-mask is part of the Rope3D protocol (use --protocol rope3d)"),
        }
    }
    if a.print_config {
        println!("{}", serde_json::to_string_pretty(&cfg)?);
        return Ok(());
    }
    if cfg.rope3d.is_some() && a.input.denorm.is_none() {
        bail!(
            "the Rope3D similarity metrics need the ground planes: pass --denorm DIR (or \
             --no-similarity for AP only)"
        );
    }
    let (frames, mut warnings) = a.input.load(&cfg)?;
    let t = std::time::Instant::now();
    let mut r = evaluate(&frames, &cfg)?;
    tracing::info!(
        "evaluated {} frames in {:.2} s",
        frames.len(),
        t.elapsed().as_secs_f64()
    );
    warnings.append(&mut r.warnings);
    r.warnings = warnings;
    print!("{}", r.table());
    if let Some(p) = &a.json {
        write_json(p, &r.to_json()).with_context(|| format!("writing {}", p.display()))?;
        eprintln!("results written to {}", p.display());
    }
    if let Some(p) = &a.matches {
        write_json(p, &r.matches_json())?;
        eprintln!("matches written to {}", p.display());
    }
    Ok(())
}
