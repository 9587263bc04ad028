//! The CoBEV training and inference pipeline: everything between a config file and the
//! numbers of the paper's tables. The folders are its layers, each using only those above it:
//!
//! * [`training`]: the generic training loop and its parts (AdamW, schedule, clipping, seeded
//!   initialisation, checkpoints, the metrics log, the loader), model-agnostic.
//! * [`evaluation`]: the model-agnostic evaluation: the [`evaluation::inference::Predictor`] over a
//!   split, the protocol per dataset, the calibration-perturbation sweep, binned analysis and
//!   detection pictures.
//! * The detector in the loop, one file each: [`config`] (the training config file), [`device`]
//!   (`--device cpu|cuda[:N]`), [`model`] (the detector's seeded construction, checkpoint
//!   loading, training and inference adapters), [`setup`] (the process settings, a config's
//!   splits with their files checked, and the one training setup of the detector's, a teacher's
//!   and a student's runs), [`split_evaluation`] (a predictor over a split, evaluated:
//!   training-time validation, the body of `cobev eval`), [`outdir`] (which folders a command
//!   may write into).
//! * [`deploy`]: BatchNorm folding and the deployment bundles.
//! * [`commands`]: one entry point per `cobev` subcommand, with the distillation runs, the
//!   weight import, the geometric ceiling and the learning curve.
//! * [`bench`]: `cobev bench`'s measurements and `cobev device-check`.

pub mod bench;
pub mod commands;
pub mod config;
pub mod deploy;
pub mod device;
pub mod error;
pub mod evaluation;
pub mod model;
pub mod outdir;
pub mod setup;
pub mod split_evaluation;
pub mod training;

#[cfg(test)]
pub(crate) mod testutil;

pub use error::{PipelineError, Result};
