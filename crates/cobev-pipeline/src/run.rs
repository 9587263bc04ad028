//! The pipeline's entry points, one per `cobev` subcommand: train a config, evaluate a
//! checkpoint on a split, sweep calibration noise, analyse by range or camera height. The CLI
//! only parses arguments and calls these.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use cobev_data::kitti_layout::read_id_list;
use cobev_data::rope3d::Rope3dProtocol;
use cobev_data::sample::{Dataset, DatasetFormat, DatasetSpec, DepthSource, Source};
use cobev_data::DataError;
use cobev_eval::binned::{ApSelect, BinSpec};
use cobev_eval::{EvalConfig, EvalResult};
use serde_json::json;

use crate::analysis::{analyze_run, camera_heights, write_analysis, AnalysisRun};
use crate::config::TrainConfig;
use crate::error::{PipelineError, Result};
use crate::evaluation::{evaluate, evaluate_in_range, headline_table, write_report, RangeBand};
use crate::inference::{run_inference, InferOptions};
use crate::model::{build, from_checkpoint, DetectorPredictor, DetectorTrainee, SampleLoader};
use crate::robustness::{sweep, SweepOptions, SweepResult};
use crate::train::{train, RunSpec, RunSummary, TrainOptions};
use cobev_model::config::CameraNorm;

/// Tells glibc's allocator to keep freed memory in the process instead of returning it to the
/// OS (no trimming of the heap top, no mmap for large blocks). A training step frees nearly
/// all it allocated; returned to the OS, the next step maps it afresh: tens of thousands of
/// page faults per step at cpu_r18 scale (docs/performance.md, "Training step against
/// PyTorch"), and for the paper-scale configs whose activations exceed glibc's 32 MB mmap
/// threshold, every large activation. The cost: the resident size stays at its high-water
/// mark until the process exits. Call it first thing in `main`; it leaves a setting the user
/// made with `MALLOC_TRIM_THRESHOLD_` / `MALLOC_MMAP_MAX_` alone. A no-op off glibc.
pub fn configure_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let set = |k: &str| std::env::var_os(k).is_some();
        // SAFETY: mallopt only changes allocator parameters; called before other threads.
        unsafe {
            if !set("MALLOC_TRIM_THRESHOLD_") {
                libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
            }
            if !set("MALLOC_MMAP_MAX_") {
                libc::mallopt(libc::M_MMAP_MAX, 0);
            }
        }
    }
}

/// On a machine of at most two cores, runs candle's own element-wise ops on the calling thread
/// (`CANDLE_NUM_THREADS=1`) unless the environment says otherwise. candle 0.11 has a pool of
/// its own for them beside rayon's, whose worker spins after each op: with two cores it took
/// the core the project's rayon kernels (convolutions, pooling) needed next. Measured on the
/// cpu_r18 training step at 2 threads, 3 alternating rounds: 1.39 s per step with candle's
/// pool, 1.08 s without (docs/performance.md). Not measured on more cores, so left alone
/// there. Call it in `main` before any tensor op (candle reads the variable once).
pub fn configure_candle_threads() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    if cores <= 2 && std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// Turns `train.precision` into the ops' autocast: on a GPU the convolutions then run in
/// bf16 / f16; on the CPU (where candle's half convs are slower, and bf16 ones missing) the run
/// stays f32, with a warning.
pub fn configure_precision(p: crate::train::Precision) -> Result<()> {
    let half = p.half();
    if half.is_some() && !crate::device::on_gpu() {
        tracing::warn!(
            "train.precision = {p:?} applies on a GPU (--device cuda); this CPU run trains in f32"
        );
        cobev_ops::autocast::set_autocast(None)?;
        return Ok(());
    }
    cobev_ops::autocast::set_autocast(half)?;
    if let Some(d) = half {
        tracing::info!("mixed precision: convolutions in {d:?}, weights and losses in f32");
    }
    Ok(())
}

/// Sizes the thread pools (rayon for loading and candle's elementwise ops, gemm through
/// `RAYON_NUM_THREADS`). Only the first call in a process has an effect.
pub fn configure_threads(n: Option<usize>) {
    let Some(n) = n else { return };
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    if rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .is_err()
    {
        tracing::debug!("the rayon pool was already configured");
    }
}

/// Checks that every file a split needs exists before anything is written, so a dataset with
/// missing files fails at once with the list of what is missing (at most 10 named).
pub fn check_files(ds: &Dataset) -> Result<()> {
    let mut missing = Vec::new();
    let mut count = 0usize;
    let mut note = |p: PathBuf| {
        if !p.is_file() {
            count += 1;
            if missing.len() < 10 {
                missing.push(p.display().to_string());
            }
        }
    };
    for id in ds.ids() {
        match ds.source() {
            Source::Dair(d) => {
                note(d.image_path(id)?);
                note(d.intrinsic_path(id)?);
                note(d.extrinsic_path(id)?);
                note(d.label_path(id, ds.options().dair_labels)?);
            }
            Source::Rope3d(d) => {
                // `image_path` itself fails when no image folder holds the frame.
                note(d.image_path(id)?);
                note(d.calib_path(id)?);
                note(d.denorm_path(id)?);
                note(d.label_path(id)?);
            }
            Source::Kitti(d) => {
                note(d.image_path(id));
                note(d.calib_path(id));
                note(d.label_path(id));
            }
        }
    }
    if count > 0 {
        return Err(DataError::invalid(
            ds.source().root(),
            format!(
                "{count} file(s) of the split are missing: {}{}",
                missing.join(", "),
                if count > missing.len() { ", …" } else { "" }
            ),
        )
        .into());
    }
    Ok(())
}

/// Opens the dataset of a split: `train`, `val`, `homologous` / `heterologous` (Rope3D: that
/// protocol's val split; other layouts: the split of that name, e.g. the synthetic set's
/// held-out intersections), the path of a file listing frame ids (one per line, any frames of
/// the dataset), or another split name of the layout.
pub fn open_split(cfg: &TrainConfig, split: &str) -> Result<Arc<Dataset>> {
    let as_file = Path::new(split);
    if as_file.is_file() {
        let base = cfg
            .split_spec("val")
            .unwrap_or_else(|_| cfg.data.train.clone());
        let all = cobev_data::sample::DatasetSpec {
            split: "all".into(),
            ..base
        }
        .open()?;
        let ids = read_id_list(as_file)?;
        let known: std::collections::HashSet<&str> = all.ids().iter().map(String::as_str).collect();
        let unknown: Vec<&String> = ids.iter().filter(|i| !known.contains(i.as_str())).collect();
        if !unknown.is_empty() {
            return Err(DataError::invalid(
                as_file,
                format!(
                    "{} id(s) not in the dataset {}: {}",
                    unknown.len(),
                    all.source().root().display(),
                    unknown
                        .iter()
                        .take(10)
                        .map(|s| s.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
            .into());
        }
        return Ok(Arc::new(Dataset::new(
            all.source().clone(),
            ids,
            all.options().clone(),
        )));
    }
    let spec = match split {
        "homologous" | "heterologous" => {
            let base = cfg
                .split_spec("val")
                .unwrap_or_else(|_| cfg.data.train.clone());
            if base.format == DatasetFormat::Rope3d {
                cobev_data::sample::DatasetSpec {
                    split: "val".into(),
                    rope3d_protocol: if split == "homologous" {
                        Rope3dProtocol::Homologous
                    } else {
                        Rope3dProtocol::Heterologous
                    },
                    ..base
                }
            } else {
                cobev_data::sample::DatasetSpec {
                    split: split.into(),
                    ..base
                }
            }
        }
        other => cfg.split_spec(other)?,
    };
    Ok(Arc::new(spec.open()?))
}

/// The evaluation config of a training config.
pub fn eval_config(cfg: &TrainConfig) -> Result<EvalConfig> {
    cfg.eval.resolve(cfg.data.train.format, &cfg.base_dir())
}

/// The headline numbers of a result as JSON (`{class: [easy, moderate, hard]}` and a label).
pub fn headline_json(r: &EvalResult) -> serde_json::Value {
    let h = &r.config.headline;
    let mut m = serde_json::Map::new();
    for (c, row) in r.ap.classes.iter().zip(headline_table(r)) {
        m.insert(c.clone(), json!(row));
    }
    json!({
        "protocol": r.protocol.name(),
        "headline": format!("{} {} AP|{}", h.setting, h.metric.name(), h.ap_metric.name()),
        "difficulties": r.ap.difficulties,
        "ap": m,
        "num_frames": r.num_frames,
    })
}

/// Options of [`train_config`].
#[derive(Debug, Clone)]
pub struct TrainRun {
    pub out_dir: PathBuf,
    pub resume: bool,
    pub progress: bool,
    /// Overrides `train.max_steps` (budgeted runs).
    pub max_steps: Option<u64>,
    /// Start from these weights (a checkpoint) instead of the seeded initialisation; the
    /// optimizer starts fresh. Ignored on `resume`.
    pub init_from: Option<PathBuf>,
    /// Wall-clock budget: stop with a checkpoint after the step that passes it.
    pub deadline: Option<std::time::Instant>,
    /// `--allow-config-change`: resume although the config changed in fields that alter the
    /// loss trace.
    pub allow_config_change: bool,
}

/// `cobev train`: trains the detector of `cfg` (see the `train` module for the loop).
pub fn train_config(cfg: &TrainConfig, run: &TrainRun) -> Result<RunSummary> {
    if cfg.teacher.is_some() {
        // A distillation teacher (LiDAR branch + fuser around the detector).
        return crate::distill::train_teacher(cfg, run);
    }
    if cfg.distill.is_some() {
        tracing::warn!(
            "{}: the `distill` section is used only with --teacher; training without distillation",
            cfg.path.display()
        );
    }
    configure_threads(cfg.threads);
    configure_precision(cfg.train.precision)?;
    let train_ds = Arc::new(supervised_spec(cfg).open()?);
    check_files(&train_ds)?;
    let val_ds = match &cfg.data.val {
        Some(v) => {
            let ds = Arc::new(v.open()?);
            check_files(&ds)?;
            Some(ds)
        }
        None => None,
    };
    let eval_cfg = eval_config(cfg)?;
    check_batch_size(cfg, train_ds.len())?;
    let opts = train_options(cfg, run);
    let (varmap, det) = build(&cfg.model, opts.seed)?;
    crate::model::check_training_memory(&cfg.model, &varmap, opts.batch_size)?;
    if let (Some(init), false) = (&run.init_from, run.resume) {
        let dir = crate::checkpoint::resolve(init)?;
        let st = crate::checkpoint::read_state(&dir)?;
        crate::checkpoint::check_config_ignoring(
            &dir,
            &st,
            &cfg.model_json(),
            &crate::config::NOT_IN_WEIGHTS,
        )?;
        crate::checkpoint::load_model(&dir, &varmap)?;
        tracing::info!("initialised from {}", dir.display());
    }
    if let (Some(p), None, false) = (&cfg.model.backbone.pretrained, &run.init_from, run.resume) {
        let r =
            cobev_model::backbone::load_torchvision_weights(&varmap, p, "backbone.img_backbone.")
                .map_err(|e| PipelineError::invalid(format!("backbone.pretrained: {e}")))?;
        tracing::info!(
            "backbone initialised from {} ({} tensors)",
            p.display(),
            r.matched.len()
        );
    } else if cfg.model.backbone.pretrained.is_none() && cfg.model.backbone.frozen_stages >= 0 {
        tracing::info!(
            "no backbone.pretrained: frozen_stages = {} is not applied (the stem trains)",
            cfg.model.backbone.frozen_stages
        );
    }
    let trainee = DetectorTrainee::new(det, opts.seed);
    let loader = Arc::new(SampleLoader::new(
        Arc::clone(&train_ds),
        cfg.augmentation,
        cfg.model.clone(),
    ));
    if cfg.model.lifting.camera_norm == CameraNorm::Frozen && run.init_from.is_none() && !run.resume
    {
        let seed0 = crate::loader::epoch_seed(opts.seed, 0);
        loader.set_camera_norm_stats(&varmap, CAMERA_NORM_SAMPLES, seed0)?;
    }
    let spec = run_spec(run, cfg.model_json(), cfg.raw.clone());
    let val_limit = cfg.data.val_limit;
    let batch = opts.batch_size;
    let validate = |m: &DetectorTrainee, epoch: usize, step: u64| {
        let Some(ds) = &val_ds else { return Ok(None) };
        validate_detector(&m.detector(), ds, &eval_cfg, batch, val_limit, epoch, step)
    };
    train(&trainee, &varmap, loader, &opts, &spec, validate)
}

/// Training samples whose camera vectors set a frozen camera normalisation.
const CAMERA_NORM_SAMPLES: usize = 256;

/// The training split's spec; with the lifting supervised (`loss.depth_weight` or
/// `loss.height_weight` > 0) and no `depth_points` source named, the frames' depth maps or
/// LiDAR clouds (`auto`).
pub(crate) fn supervised_spec(cfg: &TrainConfig) -> DatasetSpec {
    let mut spec = cfg.data.train.clone();
    let l = &cfg.model.loss;
    if (l.depth_weight > 0.0 || l.height_weight > 0.0) && spec.depth_points == DepthSource::None {
        tracing::info!(
            "lifting supervision on: reading each training frame's depth map or LiDAR cloud"
        );
        spec.depth_points = DepthSource::Auto;
    }
    spec
}

/// The optimisation settings of a run: the config's, with the run's step budget.
pub(crate) fn train_options(cfg: &TrainConfig, run: &TrainRun) -> TrainOptions {
    let mut opts = cfg.train.clone();
    if run.max_steps.is_some() {
        opts.max_steps = run.max_steps;
    }
    opts
}

/// Where and how a run writes: `model_config` is what its checkpoints fingerprint,
/// `train_config` what they store for the record.
pub(crate) fn run_spec(
    run: &TrainRun,
    model_config: serde_json::Value,
    train_config: serde_json::Value,
) -> RunSpec {
    RunSpec {
        out_dir: run.out_dir.clone(),
        resume: run.resume,
        model_config,
        train_config,
        progress: run.progress,
        deadline: run.deadline,
        ignore_keys: crate::config::NOT_IN_WEIGHTS.to_vec(),
        allow_config_change: run.allow_config_change,
    }
}

/// BatchNorm1d on the camera vectors (and BatchNorm in general) needs more than one value per
/// channel in training, as in PyTorch: every training batch must hold at least 2 samples.
pub fn check_batch_size(cfg: &TrainConfig, n: usize) -> Result<()> {
    let bs = cfg.train.batch_size;
    if bs < 2 || (!cfg.train.drop_last && n % bs == 1) {
        return Err(DataError::invalid(
            &cfg.path,
            format!(
                "`train.batch_size` = {bs}{}: training batches need at least 2 samples (the \
                 detector's BatchNorm layers normalise over the batch)",
                if bs >= 2 {
                    format!(" with drop_last = false leaves a last batch of 1 of {n} samples")
                } else {
                    String::new()
                }
            ),
        )
        .into());
    }
    Ok(())
}

/// Periodic validation of a detector during training: inference on (the first `limit` frames
/// of) `ds`, the benchmark's evaluation, the headline numbers for the metrics log.
pub fn validate_detector(
    det: &cobev_model::detector::Detector,
    ds: &Arc<Dataset>,
    eval_cfg: &EvalConfig,
    batch: usize,
    limit: Option<usize>,
    epoch: usize,
    step: u64,
) -> Result<Option<serde_json::Value>> {
    let p = DetectorPredictor::new(det, ds, eval_cfg.protocol, batch);
    validate_with(ds, &p, eval_cfg, limit, "validation", epoch, step)
}

/// [`validate_detector`] for any predictor (a distillation teacher's too); `what` names it in
/// the log.
pub(crate) fn validate_with<P: crate::inference::Predictor>(
    ds: &Arc<Dataset>,
    predictor: &P,
    eval_cfg: &EvalConfig,
    limit: Option<usize>,
    what: &str,
    epoch: usize,
    step: u64,
) -> Result<Option<serde_json::Value>> {
    let opts = InferOptions {
        limit,
        progress: false,
        ..Default::default()
    };
    let out = run_inference(ds, predictor, &opts)?;
    let r = evaluate(&out.frames, eval_cfg)?;
    let mut v = headline_json(&r);
    tracing::info!(
        "{what} after epoch {} (step {step}): {}",
        epoch + 1,
        v["ap"]
    );
    v["frames_per_s"] = json!(out.frames_per_s());
    Ok(Some(v))
}

/// What [`eval_checkpoint`] produced.
pub struct EvalOutcome {
    pub result: EvalResult,
    /// GT and predictions per frame (what was evaluated).
    pub frames: Vec<cobev_eval::FrameLabels>,
    pub pred_dir: PathBuf,
    pub report_json: PathBuf,
    pub report_txt: PathBuf,
    pub frames_per_s: f64,
}

/// Options of [`eval_checkpoint`].
#[derive(Debug, Clone, Default)]
pub struct EvalRun {
    pub split: String,
    pub out_dir: PathBuf,
    pub range: Option<RangeBand>,
    pub limit: Option<usize>,
    pub batch_size: Option<usize>,
    pub progress: bool,
    /// Re-estimate the BatchNorm statistics over this many training batches first (0 = no).
    pub recalibrate_bn: usize,
}

/// `cobev eval --checkpoint`: inference over a split, KITTI predictions under
/// `<out>/pred`, the benchmark's evaluation, `eval.json` / `eval.txt` under `<out>`.
pub fn eval_checkpoint(cfg: &TrainConfig, ckpt: &Path, run: &EvalRun) -> Result<EvalOutcome> {
    if cfg.teacher.is_some() {
        // A distillation teacher's checkpoint (it also reads the frames' LiDAR).
        return crate::distill::eval_teacher_checkpoint(cfg, ckpt, run);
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
) -> Result<(EvalOutcome, crate::ceiling::CeilingCounts)> {
    configure_threads(cfg.threads);
    let model = model.unwrap_or(&cfg.model);
    let ds = open_split(cfg, &run.split)?;
    check_files(&ds)?;
    let eval_cfg = eval_config(cfg)?;
    let oracle = crate::ceiling::GeometricOracle::new(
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
    use crate::train::BatchLoader;
    let ds = Arc::new(cfg.data.train.open()?);
    let b = cfg.train.batch_size.min(ds.len()).max(1);
    let loader = SampleLoader::new(Arc::clone(&ds), cfg.augmentation, cfg.model.clone());
    let order = crate::loader::epoch_order(ds.len(), seed ^ 0xB4, 0, true);
    let eseed = crate::loader::epoch_seed(seed ^ 0xB4, 0);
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

/// The part of `cobev eval --checkpoint` after the model is loaded, for any predictor (the
/// detector, a distillation teacher): KITTI predictions under `<out>/pred`, the protocol's
/// evaluation (in the run's range band), `eval.json` / `eval.txt` under `<out>`.
pub(crate) fn evaluate_split<P: crate::inference::Predictor>(
    ds: &Arc<Dataset>,
    predictor: &P,
    eval_cfg: &EvalConfig,
    run: &EvalRun,
) -> Result<EvalOutcome> {
    let pred_dir = run.out_dir.join("pred");
    let opts = InferOptions {
        pred_dir: Some(pred_dir.clone()),
        limit: run.limit,
        progress: run.progress,
        ..Default::default()
    };
    let out = run_inference(ds, predictor, &opts)?;
    let result = match &run.range {
        Some(b) => evaluate_in_range(&out.frames, eval_cfg, b)?,
        None => evaluate(&out.frames, eval_cfg)?,
    };
    let (report_json, report_txt) = write_report(&result, &run.out_dir)?;
    let frames_per_s = out.frames_per_s();
    Ok(EvalOutcome {
        result,
        frames: out.frames,
        pred_dir,
        report_json,
        report_txt,
        frames_per_s,
    })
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
    let written = crate::analysis::write_error_analysis(&report, out_dir)?;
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
