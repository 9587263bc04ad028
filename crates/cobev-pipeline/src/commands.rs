//! The command layer: what `cobev`'s subcommands run (the CLI only parses and prints).
//!
//! * [`run`]: train, eval, ceiling, perturb, analyze.
//! * [`distill`]: BEV feature distillation — the LiDAR + camera teacher's training, and a
//!   student's training against a frozen teacher (docs/distillation.md).
//! * [`import`]: official PyTorch weights (Lightning `.ckpt`, torchvision `.pth`) read without
//!   Python, mapped, checked and written as a checkpoint.
//! * [`ceiling`]: a config's geometric ceiling (ground truth snapped to its frustum and bins).
//! * [`learning_curve`]: every checkpoint of a run evaluated, AP against the step (JSON, PNG).
//! * [`plot`]: a line plot PNG from a JSON spec (curves across several runs).

pub mod ceiling;
pub mod distill;
pub mod import;
pub mod learning_curve;
pub mod plot;
pub mod run;
