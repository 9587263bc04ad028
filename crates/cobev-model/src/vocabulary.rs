//! The shared vocabulary of every config section in this crate (the sections live beside the
//! code they configure: `frustum.rs`, `lidar_branch.rs`, `config/`, ...): the error of a value
//! outside its range, the range checks, and which of the paper and the reference code a
//! component follows.

use serde::{Deserialize, Serialize};

/// A config value outside its allowed range: `field` is the dotted path of the key
/// (`head.tasks`, `frustum.depth.step`), `allowed` says what would be accepted. The data
/// crate's field error, so every config section reports alike.
pub use cobev_data::error::ParamError as ConfigError;

/// Where the paper and the reference code differ, which one a component follows. The paper is
/// the default; the reference variant exists for parity with `tests/fixtures/reference` and
/// weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Convention {
    #[default]
    Paper,
    Reference,
}

/// `v` must be finite.
pub fn finite(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::new(field, v, "a finite number"))
    }
}

/// `lo ≤ v ≤ hi`.
pub fn in_range(field: &str, v: usize, lo: usize, hi: usize) -> Result<(), ConfigError> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            v,
            format!("an integer in [{lo}, {hi}]"),
        ))
    }
}

/// `lo ≤ v ≤ hi`, finite.
pub fn in_range_f64(field: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            v,
            format!("a value in [{lo}, {hi}]"),
        ))
    }
}

/// `0 < v ≤ hi`, finite.
pub(crate) fn check_pos(field: &str, v: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 && v <= hi {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            v.to_string(),
            format!("a value in (0, {hi}]"),
        ))
    }
}

/// How a physical box (l along the heading, w across) is written into the head's
/// (dx, dy, dz) regression channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BoxConvention {
    /// dx = l (along the heading), dy = w: the geometric meaning of the channels.
    #[default]
    Physical,
    /// The reference's quirk (datasets.md §3): dx = w, dy = l, yaw unchanged, so the training
    /// footprint is the physical one turned by 90°. Needed to use reference weights.
    ReferenceDxW,
}
