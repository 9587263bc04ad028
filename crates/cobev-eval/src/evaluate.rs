//! The evaluation entry points: [`evaluate`] on in-memory frames and [`evaluate_folders`] on
//! KITTI-format folders.

use std::collections::BTreeMap;

use crate::config::{AosMode, EvalConfig, IdsFrom, Metric, Protocol};
use crate::error::Result;
use crate::kitti_ap::{aos_switch, evaluate_ap, prepare_frames, ApResult, ClassNames};
use crate::labels::{load_folders, FolderSpec, FrameLabels};
use crate::roi::RoiMasks;
use crate::rope3d::{evaluate_similarity, rope_scores, RopeScore, SimilarityResult};

/// Everything one evaluation produces.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalResult {
    pub protocol: Protocol,
    pub config: EvalConfig,
    pub num_frames: usize,
    pub num_gt_lines: usize,
    pub num_pred_lines: usize,
    pub ap: ApResult,
    /// Rope3D similarity per (IoU threshold, class); empty unless `config.rope3d` is set.
    pub similarity: Vec<SimilarityResult>,
    pub rope_scores: Vec<RopeScore>,
    /// Documented skips and reference quirks met on the way (also logged with `tracing`).
    pub warnings: Vec<String>,
}

/// Warns about prediction types that no evaluated class (after the class map) takes: they are
/// dropped from the AP, as the reference drops them.
pub(crate) fn unknown_prediction_classes(
    frames: &[FrameLabels],
    cfg: &EvalConfig,
    names: &ClassNames,
    warnings: &mut Vec<String>,
) {
    let mut unknown: BTreeMap<String, usize> = BTreeMap::new();
    for f in frames {
        for o in &f.pred {
            let n = names.mapped(&o.kind);
            if cfg.class_index(n).is_none() {
                *unknown.entry(n.to_string()).or_default() += 1;
            }
        }
    }
    if !unknown.is_empty() {
        let list: Vec<String> = unknown.iter().map(|(k, v)| format!("{k} ×{v}")).collect();
        warnings.push(format!(
            "predictions of types outside the evaluated classes {:?} take no part in the AP: {}",
            cfg.classes,
            list.join(", ")
        ));
    }
}

/// Decides whether AOS is computed, per the config's mode.
pub(crate) fn decide_aos(
    frames: &[FrameLabels],
    cfg: &EvalConfig,
    warnings: &mut Vec<String>,
) -> bool {
    match cfg.aos {
        AosMode::Auto => aos_switch(frames, warnings),
        AosMode::Always => true,
        AosMode::Never => false,
    }
}

/// Evaluates in-memory frames (in the order given). No I/O: an ROI filter, if wanted, is
/// applied beforehand with [`RoiMasks::filter`].
pub fn evaluate(frames: &[FrameLabels], cfg: &EvalConfig) -> Result<EvalResult> {
    cfg.validate()?;
    let mut warnings = Vec::new();
    let names = ClassNames::new(cfg)?;
    unknown_prediction_classes(frames, cfg, &names, &mut warnings);
    let compute_aos = decide_aos(frames, cfg, &mut warnings);
    let prepared = prepare_frames(frames, cfg)?;
    let ap = evaluate_ap(&prepared, cfg, None, None, compute_aos)?;
    for (c, class) in ap.classes.iter().enumerate() {
        for (d, diff) in ap.difficulties.iter().enumerate() {
            for (k, set) in ap.settings.iter().enumerate() {
                for m in Metric::ALL {
                    let v = ap.ap(c, d, k, m, cfg.ap_metrics[0]);
                    if v.is_nan() {
                        warnings.push(format!(
                            "{class} {} {diff} {set}: AP is NaN (a score threshold with no TP \
                             and no FP, 0/0 in the precision, as in the reference)",
                            m.name()
                        ));
                    }
                }
            }
        }
    }
    let (similarity, rope) = match &cfg.rope3d {
        Some(r) => {
            let sims = evaluate_similarity(frames, r)?;
            let rope = rope_scores(&ap, &sims, r, &mut warnings);
            (sims, rope)
        }
        None => (Vec::new(), Vec::new()),
    };
    for w in &warnings {
        tracing::warn!("{w}");
    }
    Ok(EvalResult {
        protocol: cfg.protocol,
        config: cfg.clone(),
        num_frames: frames.len(),
        num_gt_lines: frames.iter().map(|f| f.gt.len()).sum(),
        num_pred_lines: frames.iter().map(|f| f.pred.len()).sum(),
        ap,
        similarity,
        rope_scores: rope,
        warnings,
    })
}

/// Loads frames from folders and applies the configured ROI filter (Rope3D), collecting the
/// loader's warnings. `cfg.ids_from` overrides `spec.ids_from`.
pub fn load_for_config(
    spec: &FolderSpec,
    cfg: &EvalConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<(Vec<FrameLabels>, Vec<String>)> {
    let spec = FolderSpec {
        ids_from: cfg.ids_from,
        ..spec.clone()
    };
    let loaded = load_folders(&spec, progress)?;
    let mut frames = loaded.frames;
    let mut warnings = loaded.warnings;
    if let Some(mask) = cfg.rope3d.as_ref().and_then(|r| r.roi_mask.as_ref()) {
        let mut masks = RoiMasks::open(mask)?;
        let removed = masks.filter(&mut frames)?;
        warnings.push(format!(
            "ROI mask {}: {removed} GT and prediction objects outside the ROI removed",
            mask.display()
        ));
    }
    if spec.ids_from == IdsFrom::Pred && frames.is_empty() {
        warnings.push("no prediction files named NNNNNN.txt".into());
    }
    Ok((frames, warnings))
}

/// [`load_for_config`] then [`evaluate`]; the loader's warnings come first.
pub fn evaluate_folders(
    spec: &FolderSpec,
    cfg: &EvalConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<EvalResult> {
    cfg.validate()?;
    let (frames, mut warnings) = load_for_config(spec, cfg, progress)?;
    for w in &warnings {
        tracing::warn!("{w}");
    }
    let mut r = evaluate(&frames, cfg)?;
    warnings.append(&mut r.warnings);
    r.warnings = warnings;
    Ok(r)
}
