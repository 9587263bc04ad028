//! Measurements.
//!
//! * [`step_bench`]: the training step of `train`'s loop, phase by phase (`cobev bench --model
//!   train-step`).
//! * [`conv_bench`]: stock candle's convolutions against the project's, per layer and per
//!   network.
//! * [`device_check`]: `cobev device-check`, a device against the CPU kernels (ops, a step,
//!   timings).

pub mod conv_bench;
pub mod device_check;
pub mod step_bench;
