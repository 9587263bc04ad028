//! Mixed precision: f32 convolutions (and the DCN's matmul) computed in bf16 or f16.
//!
//! While a half dtype is set ([`set_autocast`]), [`crate::conv2d::conv2d`],
//! [`crate::conv2d::conv_transpose2d`] and the generic DCN cast their f32 inputs and weights to
//! it, run stock candle's op (tensor cores on a GPU), and cast the result back to f32. The
//! weights stay f32 (the master copy the optimizer updates), so do every other op, the losses
//! and the gradients that reach the weights (the cast's backward converts them back). The
//! pipeline sets it from the training config on a GPU only (`train.precision`); on a CPU
//! candle's half convs are slower than its f32 ones and it stays off.

use candle_core::{DType, Result, Tensor};
use std::sync::atomic::{AtomicU8, Ordering};

/// 0: off, 1: bf16, 2: f16.
static AUTOCAST: AtomicU8 = AtomicU8::new(0);

/// Sets the process-wide autocast dtype (`None`: off). Only BF16 and F16 are accepted.
pub fn set_autocast(dtype: Option<DType>) -> Result<()> {
    let code = match dtype {
        None => 0,
        Some(DType::BF16) => 1,
        Some(DType::F16) => 2,
        Some(d) => candle_core::bail!("autocast to {d:?}: only bf16 and f16 are supported"),
    };
    AUTOCAST.store(code, Ordering::Relaxed);
    Ok(())
}

/// The autocast dtype, if one is set.
pub fn autocast() -> Option<DType> {
    match AUTOCAST.load(Ordering::Relaxed) {
        1 => Some(DType::BF16),
        2 => Some(DType::F16),
        _ => None,
    }
}

/// The half dtype that an op on `x` should compute in: the autocast dtype when one is set and
/// `x` is f32.
pub fn half_for(x: &Tensor) -> Option<DType> {
    autocast().filter(|_| x.dtype() == DType::F32)
}
