//! Roadside camera datasets for CoBEV: readers and writers for DAIR-V2X-I (native layout and
//! its KITTI export) and Rope3D, one set of frame conventions, and the augmentation and
//! camera-perturbation transforms the detector consumes.
//!
//! Every reader returns a [`DataError`] naming the file (and line) of a malformed input; nothing
//! in this crate panics on bad data.

pub mod augment;
pub mod classes;
pub mod dair;
pub mod dataset;
pub mod depth_map;
pub mod error;
pub mod fixtures;
pub mod footprint;
pub mod frames;
pub mod image_io;
pub mod kitti;
pub mod kitti_layout;
pub mod params;
pub mod pcd;
pub mod perturb;
pub mod policy;
pub mod rope3d;
pub mod sample;
pub mod warp;

pub use error::{DataError, Result};
