//! Roadside camera datasets for CoBEV: readers and writers for DAIR-V2X-I (native layout and
//! its KITTI export) and Rope3D, one set of frame conventions, and the augmentation and
//! camera-perturbation transforms the detector consumes.
//!
//! Every reader returns a [`DataError`] naming the file (and line) of a malformed input; nothing
//! in this crate panics on bad data.

pub mod augmentation;
pub mod classes;
pub mod dataset;
pub mod error;
pub mod footprint;
pub mod formats;
pub mod frames;
pub mod policy;
pub mod sample;

pub use error::{DataError, Result};
