//! The CoBEV training and inference pipeline: everything between a config file and the
//! numbers of the paper's tables.
//!
//! * [`optim`]: AdamW (PyTorch's update) whose moments can be saved and restored.
//! * [`schedule`]: the reference's LR scaling rule and per-epoch MultiStepLR.
//! * [`clip`]: global gradient-norm clipping (`clip_grad_norm_`).
//! * [`init`]: seeded parameter initialisation (candle cannot seed its CPU generator).
//! * [`checkpoint`]: atomic checkpoint folders (weights, optimizer moments, JSON state).
//! * [`metrics`]: the JSONL metrics log and the loss-curve PNG.
//! * [`loader`]: seeded epoch order, augmentation seeds, background batch loading.
//! * [`train`]: the generic training loop with NaN/inf guard, validation and exact resume.
//! * [`inference`]: a [`inference::Predictor`] over a split (optionally perturbed), KITTI
//!   prediction files, frames for the evaluator.
//! * [`evaluation`]: protocol per dataset, headline numbers, report files.
//! * [`robustness`]: the paper's calibration-perturbation sweep.
//! * [`bn_fold`]: folding eval-mode BatchNorm into the preceding convolution (export).
//! * [`config`]: the training config file (model, data, augmentation, optimisation, eval).
//! * [`conv_bench`]: `cobev bench`, stock candle's convolutions against the project's, per
//!   layer and per network.
//! * [`device`]: the compute device (`--device cpu|cuda[:N]`).
//! * [`device_check`]: `cobev device-check`, a device against the CPU kernels (ops, a step, timings).
//! * [`distill`]: BEV feature distillation — the LiDAR + camera teacher's training, and a
//!   student's training against a frozen teacher (docs/distillation.md).
//! * [`model`]: the detector's seeded construction, checkpoint loading, training, loading and
//!   inference adapters.
//! * [`setup`]: the process settings, a config's splits (files checked first), and the one
//!   training setup of the detector's, a teacher's and a student's runs.
//! * [`split_evaluation`]: a predictor over a split, evaluated (training-time validation, the
//!   body of `cobev eval`).
//! * [`run`]: one entry point per `cobev` subcommand.
//! * [`export`]: deployment bundles (folded BatchNorm, f32/f16 weights, fixed-camera index
//!   tables) and running them on images.
//! * [`import`]: official PyTorch weights (Lightning `.ckpt`, torchvision `.pth`) read without
//!   Python, mapped, checked and written as a checkpoint.
//! * [`ceiling`]: a config's geometric ceiling (ground truth snapped to its frustum and bins).
//! * [`learning_curve`]: every checkpoint of a run evaluated, AP against the step (JSON, PNG).
//! * [`analysis`]: range- and camera-height-binned AP of one or several models on one figure,
//!   and the error analysis's files.
//! * [`overlay`]: detection pictures (display threshold, out-of-range ground truth).

pub mod analysis;
pub mod bn_fold;
pub mod ceiling;
pub mod checkpoint;
pub mod clip;
pub mod config;
pub mod conv_bench;
pub mod device;
pub mod device_check;
pub mod distill;
pub mod error;
pub mod evaluation;
pub mod export;
pub mod import;
pub mod inference;
pub mod init;
pub mod learning_curve;
pub mod loader;
pub mod metrics;
pub mod model;
pub mod optim;
pub mod outdir;
pub mod overlay;
pub mod robustness;
pub mod run;
pub mod schedule;
pub mod setup;
pub mod split_evaluation;
pub mod step_bench;
pub mod train;

#[cfg(test)]
pub(crate) mod testutil;

pub use error::{PipelineError, Result};
