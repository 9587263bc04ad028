//! The generic training loop and its building blocks; nothing here knows the detector.
//!
//! * [`optim`]: AdamW (PyTorch's update) whose moments can be saved and restored.
//! * [`schedule`]: the reference's LR scaling rule, step milestones (absolute or as fractions of
//!   the run) and the cosine.
//! * [`clip`]: global gradient-norm clipping (`clip_grad_norm_`).
//! * [`init`]: seeded parameter initialisation (candle cannot seed its CPU generator).
//! * [`checkpoint`]: atomic checkpoint folders (weights, optimizer moments, JSON state).
//! * [`metrics`]: the JSONL metrics log and the loss-curve PNG.
//! * [`loader`]: seeded epoch order, augmentation seeds, background batch loading.
//! * [`train`]: the loop, with NaN/inf guard, validation and exact resume.

pub mod checkpoint;
pub mod clip;
pub mod init;
pub mod loader;
pub mod metrics;
pub mod optim;
pub mod schedule;
pub mod train;
