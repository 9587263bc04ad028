//! The pipeline's entry points, one per `cobev` subcommand: train a config, evaluate a
//! checkpoint on a split, sweep calibration noise, analyse by range or camera height. The CLI
//! only parses arguments and calls these.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use cobev_eval::binned::{ApSelect, BinSpec};

use crate::config::TrainConfig;
use crate::error::{PipelineError, Result};
use crate::evaluation::analysis::{analyze_run, camera_heights, write_analysis, AnalysisRun};
use crate::evaluation::inference::{run_inference, InferOptions};
use crate::evaluation::robustness::{sweep, SweepOptions, SweepResult};
use crate::model::{build, from_checkpoint, DetectorPredictor, DetectorTrainee, SampleLoader};
use crate::setup::{
    check_files, configure_threads, eval_config, open_split, run_spec, Lidar, TrainRun,
    TrainingSetup,
};
use crate::split_evaluation::{evaluate_split, validate_detector, EvalOutcome, EvalRun};
use crate::training::train::{train, RunSummary};

/// `cobev train`: trains the detector of `cfg` (see the `train` module for the loop).
pub fn train_config(cfg: &TrainConfig, run: &TrainRun) -> Result<RunSummary> {
    if cfg.teacher.is_some() {
        // A distillation teacher (LiDAR branch + fuser around the detector).
        return crate::commands::distill::train_teacher(cfg, run);
    }
    if cfg.distill.is_some() {
        tracing::warn!(
            "{}: the `distill` section is used only with --teacher; training without distillation",
            cfg.path.display()
        );
    }
    let setup = TrainingSetup::open(cfg, run, Lidar::No)?;
    let (varmap, det) = build(&cfg.model, setup.opts.seed)?;
    let loader = Arc::new(SampleLoader::new(
        Arc::clone(&setup.train_ds),
        cfg.augmentation,
        cfg.model.clone(),
    ));
    setup.init_weights(cfg, run, &varmap, &loader)?;
    let trainee = DetectorTrainee::new(det, setup.opts.seed);
    let spec = run_spec(run, cfg.model_json(), cfg.raw.clone());
    let TrainingSetup {
        val_ds,
        eval_cfg,
        opts,
        ..
    } = setup;
    let (val_limit, batch) = (cfg.data.val_limit, opts.batch_size);
    let validate = |m: &DetectorTrainee, epoch: usize, step: u64| {
        let Some(ds) = &val_ds else { return Ok(None) };
        validate_detector(&m.detector(), ds, &eval_cfg, batch, val_limit, epoch, step)
    };
    train(&trainee, &varmap, loader, &opts, &spec, validate)
}

/// `cobev eval --checkpoint`: inference over a split, KITTI predictions under
/// `<out>/pred`, the benchmark's evaluation, `eval.json` / `eval.txt` under `<out>`.
pub fn eval_checkpoint(cfg: &TrainConfig, ckpt: &Path, run: &EvalRun) -> Result<EvalOutcome> {
    if cfg.teacher.is_some() {
        // A distillation teacher's checkpoint (it also reads the frames' LiDAR).
        return crate::commands::distill::eval_teacher_checkpoint(cfg, ckpt, run);
    }
    configure_threads(cfg.threads);
    let (_vm, det, state) = from_checkpoint(ckpt, &cfg.model)?;
    if run.recalibrate_bn > 0 {
        recalibrate_bn(cfg, &det, run.recalibrate_bn, state.seed)?;
    }
    let ds = open_split(cfg, &run.split)?;
    check_files(&ds)?;
    let eval_cfg = eval_config(cfg)?;
    let p = DetectorPredictor::new(
        &det,
        &ds,
        eval_cfg.protocol,
        run.batch_size.unwrap_or(cfg.train.batch_size),
    );
    evaluate_split(&ds, &p, &eval_cfg, run)
}

/// `cobev ceiling`: the geometric ceiling of `model` (default: the training config's) on a
/// split of the config's data, evaluated with its protocol (`ceiling` module docs).
pub fn ceiling(
    cfg: &TrainConfig,
    model: Option<&cobev_model::config::DetectorConfig>,
    snap_bev: bool,
    run: &EvalRun,
) -> Result<(EvalOutcome, crate::commands::ceiling::CeilingCounts)> {
    configure_threads(cfg.threads);
    let model = model.unwrap_or(&cfg.model);
    let ds = open_split(cfg, &run.split)?;
    check_files(&ds)?;
    let eval_cfg = eval_config(cfg)?;
    let oracle = crate::commands::ceiling::GeometricOracle::new(
        model,
        ds.options().classes.clone(),
        eval_cfg.protocol,
        snap_bev,
    )?;
    let out = evaluate_split(&ds, &oracle, &eval_cfg, run)?;
    Ok((out, oracle.counts()))
}

/// Re-estimates the detector's BatchNorm statistics over `batches` training batches of the
/// config's augmentation, spread over the split (a fixed, seeded draw: the same every time).
pub fn recalibrate_bn(
    cfg: &TrainConfig,
    det: &cobev_model::detector::Detector,
    batches: usize,
    seed: u64,
) -> Result<usize> {
    use crate::training::train::BatchLoader;
    let ds = Arc::new(cfg.data.train.open()?);
    let b = cfg.train.batch_size.min(ds.len()).max(1);
    let available = ds.len().div_ceil(b);
    if batches > available {
        return Err(PipelineError::invalid(format!(
            "--recalibrate-bn {batches}: the training split holds {available} batch(es) of {b} \
             frames; allowed 1..={available}"
        )));
    }
    let loader = SampleLoader::new(Arc::clone(&ds), cfg.augmentation, cfg.model.clone());
    let order = crate::training::loader::epoch_order(ds.len(), seed ^ 0xB4, 0, true);
    let eseed = crate::training::loader::epoch_seed(seed ^ 0xB4, 0);
    let chunks: Vec<Vec<usize>> = order.chunks(b).take(batches).map(|c| c.to_vec()).collect();
    let n = det.recalibrate_batch_norm(chunks.iter().map(|c| {
        loader
            .load(c, eseed)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))
    }))?;
    tracing::info!(
        batches = n,
        "BatchNorm statistics re-estimated on the training split"
    );
    Ok(n)
}

/// `cobev perturb`: the robustness table of a checkpoint on a split; `robustness.json` and
/// `robustness.txt` under `out_dir`.
pub fn perturb_checkpoint(
    cfg: &TrainConfig,
    ckpt: &Path,
    split: &str,
    opts: &SweepOptions,
    out_dir: &Path,
) -> Result<SweepResult> {
    configure_threads(cfg.threads);
    let (_vm, det, _) = from_checkpoint(ckpt, &cfg.model)?;
    let ds = open_split(cfg, split)?;
    check_files(&ds)?;
    let eval_cfg = eval_config(cfg)?;
    let p = DetectorPredictor::new(&det, &ds, eval_cfg.protocol, cfg.train.batch_size);
    let r = sweep(&ds, &p, &eval_cfg, opts)?;
    let text = serde_json::to_string_pretty(&r).expect("json serialises");
    cobev_data::error::write_atomic(out_dir.join("robustness.json"), text.as_bytes())?;
    cobev_data::error::write_atomic(out_dir.join("robustness.txt"), r.table().as_bytes())?;
    Ok(r)
}

/// One checkpoint of an analysis: its label in the figure, its weights, its config.
#[derive(Debug, Clone)]
pub struct AnalysisInput {
    pub label: String,
    pub checkpoint: PathBuf,
    pub config: TrainConfig,
}

/// One checkpoint's predictions on the first `limit` frames of a split of its config.
fn checkpoint_frames(
    inp: &AnalysisInput,
    split: &str,
    protocol: cobev_eval::Protocol,
    limit: Option<usize>,
    progress: bool,
) -> Result<Vec<cobev_eval::FrameLabels>> {
    let (_vm, det, _) = from_checkpoint(&inp.checkpoint, &inp.config.model)?;
    let ds = open_split(&inp.config, split)?;
    check_files(&ds)?;
    let p = DetectorPredictor::new(&det, &ds, protocol, inp.config.train.batch_size);
    let opts = InferOptions {
        limit,
        progress,
        ..Default::default()
    };
    Ok(run_inference(&ds, &p, &opts)?.frames)
}

/// `cobev analyze --errors --checkpoint …`: where one checkpoint's AP goes on a split
/// (`cobev_eval::error_analysis`); `errors.json/.txt` and one `errors-<class>.png` per class
/// under the output folder.
pub fn analyze_errors_checkpoint(
    inp: &AnalysisInput,
    split: &str,
    spec: &cobev_eval::error_analysis::ErrorSpec,
    sel: Option<&ApSelect>,
    limit: Option<usize>,
    out_dir: &Path,
    progress: bool,
) -> Result<(cobev_eval::error_analysis::ErrorReport, Vec<PathBuf>)> {
    configure_threads(inp.config.threads);
    let eval_cfg = eval_config(&inp.config)?;
    let sel = sel
        .cloned()
        .unwrap_or_else(|| ApSelect::headline(&eval_cfg));
    let frames = checkpoint_frames(inp, split, eval_cfg.protocol, limit, progress)?;
    let report = cobev_eval::error_analysis::error_analysis(&frames, &eval_cfg, spec, &sel)?;
    let written = crate::evaluation::analysis::write_error_analysis(&report, out_dir)?;
    Ok((report, written))
}

/// Options of [`analyze_checkpoints`].
#[derive(Debug, Clone)]
pub struct AnalyzeRun {
    pub split: String,
    pub spec: BinSpec,
    /// The plotted AP (default: the protocol's headline at moderate difficulty).
    pub sel: Option<ApSelect>,
    pub limit: Option<usize>,
    pub out_dir: PathBuf,
    /// File stem of the outputs (`range`, `height`).
    pub stem: String,
    pub progress: bool,
}

/// `cobev analyze --checkpoint …`: each checkpoint's predictions on the split, binned,
/// drawn on one figure; `<stem>.json/.txt/.png` under the output folder. For the height
/// analysis the first config's training frames give the frequency bars.
pub fn analyze_checkpoints(
    inputs: &[AnalysisInput],
    run: &AnalyzeRun,
) -> Result<(Vec<AnalysisRun>, PathBuf, PathBuf)> {
    let (split, spec, sel, limit, progress) = (
        &run.split,
        &run.spec,
        run.sel.as_ref(),
        run.limit,
        run.progress,
    );
    let first = inputs
        .first()
        .ok_or_else(|| PipelineError::invalid("analyze: no checkpoint given"))?;
    configure_threads(first.config.threads);
    let mut eval_cfg = eval_config(&first.config)?;
    // The binned analyses are AP only.
    eval_cfg.rope3d = None;
    if let Some(s) = sel {
        if !eval_cfg.ap_metrics.contains(&s.ap_metric) {
            eval_cfg.ap_metrics.push(s.ap_metric);
        }
    }
    let heights = match spec.by {
        cobev_eval::binned::BinBy::Height => {
            Some(camera_heights(&first.config.data.train.open()?)?)
        }
        cobev_eval::binned::BinBy::Range => None,
    };
    let mut runs = Vec::new();
    for inp in inputs {
        let frames = checkpoint_frames(inp, split, eval_cfg.protocol, limit, progress)?;
        runs.push(analyze_run(
            &inp.label,
            &frames,
            &eval_cfg,
            spec,
            heights.as_deref(),
        )?);
    }
    let sel = sel
        .cloned()
        .unwrap_or_else(|| ApSelect::headline(&eval_cfg));
    // Several models on one figure: the first class only (the paper plots vehicles).
    let classes = if inputs.len() > 1 {
        eval_cfg.classes[..1].to_vec()
    } else {
        eval_cfg.classes.clone()
    };
    let (j, png) = write_analysis(&runs, &classes, &sel, &run.out_dir, &run.stem)?;
    Ok((runs, j, png))
}
