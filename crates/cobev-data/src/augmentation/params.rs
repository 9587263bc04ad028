//! What the augmentations and the camera perturbation share: the error of a parameter outside
//! its range, the range checks, and the seeding scheme of their random draws (one independent
//! stream per sample and augmentation).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use crate::error::ParamError;

/// `lo ≤ v[0] ≤ v[1] ≤ hi` (with `lo` excluded when `open_lo`), all finite.
pub(crate) fn check_range(
    field: &str,
    v: [f64; 2],
    lo: f64,
    hi: f64,
    open_lo: bool,
) -> Result<(), ParamError> {
    let lo_ok = if open_lo { v[0] > lo } else { v[0] >= lo };
    if v.iter().all(|x| x.is_finite()) && lo_ok && v[0] <= v[1] && v[1] <= hi {
        return Ok(());
    }
    let bracket = if open_lo { "(" } else { "[" };
    Err(ParamError::new(
        field,
        format!("[{}, {}]", v[0], v[1]),
        format!("[min, max] with min ≤ max, both in {bracket}{lo}, {hi}]"),
    ))
}

/// One finite value in `[lo, hi]` (or `(lo, hi]` / `(lo, hi)` as flagged).
pub(crate) fn check_value(
    field: &str,
    v: f64,
    lo: f64,
    hi: f64,
    open_lo: bool,
    open_hi: bool,
) -> Result<(), ParamError> {
    let lo_ok = if open_lo { v > lo } else { v >= lo };
    let hi_ok = if open_hi { v < hi } else { v <= hi };
    if v.is_finite() && lo_ok && hi_ok {
        return Ok(());
    }
    let (a, b) = (
        if open_lo { "(" } else { "[" },
        if open_hi { ")" } else { "]" },
    );
    Err(ParamError::new(
        field,
        v.to_string(),
        format!("a value in {a}{lo}, {hi}{b}"),
    ))
}

pub(crate) fn check_prob(field: &str, p: f64) -> Result<(), ParamError> {
    check_value(field, p, 0.0, 1.0, false, false)
}

/// Independent random streams of one sample: each augmentation draws from its own stream, so
/// enabling one never changes the draws of another.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RngStream {
    Ida,
    Bda,
    Perturbation,
}

impl RngStream {
    fn tag(self) -> u64 {
        match self {
            RngStream::Ida => 1,
            RngStream::Bda => 2,
            RngStream::Perturbation => 3,
        }
    }
}

/// The generator for one (seed, sample index, stream): ChaCha8 keyed by the 32 bytes
/// `seed (u64 LE) ‖ stream tag (u64 LE) ‖ 0…`, with the ChaCha stream number set to the sample
/// index. Draws are therefore a pure function of (seed, index, stream), independent of the order
/// in which samples are visited or of the number of worker threads. For different draws per
/// epoch, fold the epoch into `seed`.
pub fn aug_rng(seed: u64, sample_index: u64, stream: RngStream) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&stream.tag().to_le_bytes());
    let mut rng = ChaCha8Rng::from_seed(key);
    rng.set_stream(sample_index);
    rng
}

/// A uniform draw in [lo, hi); always consumes exactly one `u64`, also when lo = hi, so the
/// sequence of later draws does not depend on the ranges.
pub(crate) fn uniform<R: Rng + ?Sized>(rng: &mut R, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.gen::<f64>()
}
