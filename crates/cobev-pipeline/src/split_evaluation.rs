//! A predictor over a split, evaluated with the benchmark's protocol: the periodic validation
//! of a training run and the body of `cobev eval` (prediction files, report files), for the
//! detector and a distillation teacher alike.

use std::path::PathBuf;
use std::sync::Arc;

use cobev_data::dataset::Dataset;
use cobev_eval::{EvalConfig, EvalResult};
use serde_json::json;

use crate::error::Result;
use crate::evaluation::inference::{run_inference, InferOptions, Predictor};
use crate::evaluation::protocol::{
    evaluate, evaluate_in_range, headline_table, write_report, RangeBand,
};
use crate::model::DetectorPredictor;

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
pub(crate) fn validate_with<P: Predictor>(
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

/// The part of `cobev eval --checkpoint` after the model is loaded, for any predictor (the
/// detector, a distillation teacher): KITTI predictions under `<out>/pred`, the protocol's
/// evaluation (in the run's range band), `eval.json` / `eval.txt` under `<out>`.
pub(crate) fn evaluate_split<P: Predictor>(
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
