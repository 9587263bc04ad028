//! Evaluation that needs no detector: anything implementing [`inference::Predictor`] is run
//! over a split and scored here.
//!
//! * [`inference`]: the predictor over a split (optionally perturbed), KITTI prediction files,
//!   frames for the evaluator.
//! * [`protocol`]: the protocol per dataset, headline numbers, report files.
//! * [`robustness`]: the paper's calibration-perturbation sweep.
//! * [`analysis`]: range- and camera-height-binned AP of one or several models on one figure,
//!   and the error analysis's files.
//! * [`overlay`]: detection pictures (display threshold, out-of-range ground truth).

pub mod analysis;
pub mod inference;
pub mod overlay;
pub mod protocol;
pub mod robustness;
