//! The learning curve of a training run (`cobev learning-curve`): every checkpoint of the run
//! evaluated on the given splits with the config's protocol, the headline AP per class and
//! split against the step, as `curve.json` and `curve.png`.

use std::path::{Path, PathBuf};

use cobev_viz::{LinePlot, Series};
use serde::Serialize;

use crate::commands::run::eval_checkpoint;
use crate::config::TrainConfig;
use crate::error::{PipelineError, Result};
use crate::evaluation::protocol::headline_ap;
use crate::split_evaluation::EvalRun;

/// One checkpoint's headline APs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CurvePoint {
    pub step: u64,
    pub split: String,
    pub frames: usize,
    /// (class, AP at `difficulty`) in the protocol's class order.
    pub ap: Vec<(String, f64)>,
}

/// What [`learning_curve`] measured and wrote.
#[derive(Debug, Clone, Serialize)]
pub struct Curve {
    pub difficulty: String,
    pub points: Vec<CurvePoint>,
    pub json: PathBuf,
    pub png: PathBuf,
}

/// The checkpoints of a run folder (`<run>/checkpoints/step-*`) with their steps, in order.
pub fn run_checkpoints(run_dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let dir = run_dir.join("checkpoints");
    let rd = std::fs::read_dir(&dir).map_err(|e| cobev_data::DataError::io(&dir, e))?;
    let mut v: Vec<(u64, PathBuf)> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let step = name.strip_prefix("step-")?.parse().ok()?;
            e.path()
                .join("state.json")
                .is_file()
                .then(|| (step, e.path()))
        })
        .collect();
    v.sort();
    if v.is_empty() {
        return Err(PipelineError::invalid(format!(
            "{}: no checkpoints (step-*/state.json)",
            dir.display()
        )));
    }
    Ok(v)
}

/// Evaluates every checkpoint of `run_dir` (every `every`-th, and always the last) on each of
/// `splits` (their first `limit` frames), writing the evaluations under `out/step-N/<split>`.
pub fn learning_curve(
    cfg: &TrainConfig,
    run_dir: &Path,
    splits: &[String],
    limit: Option<usize>,
    every: usize,
    difficulty: &str,
    out: &Path,
) -> Result<Curve> {
    let ckpts = run_checkpoints(run_dir)?;
    let n = ckpts.len();
    let mut points = Vec::new();
    for (i, (step, ckpt)) in ckpts.iter().enumerate() {
        if i % every.max(1) != 0 && i + 1 != n {
            continue;
        }
        for split in splits {
            let dir = out.join(format!("step-{step}")).join(split);
            // Each evaluation folder holds one evaluation (a previous curve's is replaced).
            crate::outdir::EVAL_CHECKPOINT.clear_owned(&dir, false)?;
            let e = eval_checkpoint(
                cfg,
                ckpt,
                &EvalRun {
                    split: split.clone(),
                    out_dir: dir,
                    limit,
                    ..Default::default()
                },
            )?;
            let ap = e
                .result
                .config
                .classes
                .iter()
                .map(|c| {
                    (
                        c.clone(),
                        headline_ap(&e.result, c, difficulty).unwrap_or(f64::NAN),
                    )
                })
                .collect();
            tracing::info!(step, split = %split, "evaluated");
            points.push(CurvePoint {
                step: *step,
                split: split.clone(),
                frames: e.frames.len(),
                ap,
            });
        }
    }
    let json = out.join("curve.json");
    let png = out.join("curve.png");
    let body = serde_json::to_vec_pretty(&serde_json::json!({
        "run": run_dir, "difficulty": difficulty, "points": points,
    }))
    .map_err(|e| PipelineError::invalid(format!("curve.json: {e}")))?;
    cobev_data::error::write_atomic(&json, &body)?;
    let mut plot = LinePlot::new(
        format!("learning curve: {}", run_dir.display()),
        "training step",
        format!("AP ({difficulty})"),
    );
    let classes: Vec<String> = points
        .first()
        .map(|p| p.ap.iter().map(|(c, _)| c.clone()).collect())
        .unwrap_or_default();
    for split in splits {
        for (k, class) in classes.iter().enumerate() {
            let pts: Vec<(f64, f64)> = points
                .iter()
                .filter(|p| &p.split == split)
                .map(|p| (p.step as f64, p.ap[k].1))
                .collect();
            plot = plot.with_series(Series::new(format!("{class} {split}"), pts));
        }
    }
    plot.save_png(&png, 900, 560)?;
    Ok(Curve {
        difficulty: difficulty.to_string(),
        points,
        json,
        png,
    })
}
