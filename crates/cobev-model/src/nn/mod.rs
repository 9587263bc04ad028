//! Building blocks with PyTorch parameter names, shared by every module of the detector.
//!
//! - [`conv2d`]: THE convolution wrappers (`Conv2d`, `ConvTranspose2d`); every 2-D convolution
//!   of the model goes through them.
//! - [`conv3d`]: `Conv3d` on `[B, C, X, Y, Z]` volumes (`cobev_ops::conv3d` underneath).
//! - [`batch_norm`]: `BatchNorm` for any rank (1d/2d/3d), PyTorch momentum semantics.
//! - [`deform_conv2d`]: mmcv's `DeformConv2dPack` (DCNv1 with its offset conv).
//! - [`dropout`]: dropout with a seeded mask.
//! - [`weights`]: loading safetensors weights into a `VarMap` with a report of missing,
//!   unexpected and mis-shaped keys.
//!
//! [`CountParams`] is implemented by every module of this crate so `cobev model-info` can print
//! a per-module breakdown.

pub mod batch_norm;
pub mod conv2d;
pub mod conv3d;
pub mod deform_conv2d;
pub mod dropout;
pub mod weights;

pub use batch_norm::{BatchNorm, BatchNormConfig};
pub use conv2d::{Conv2d, Conv2dConfig, ConvInit, ConvTranspose2d, ConvTranspose2dConfig};
pub use conv3d::Conv3d;
pub use deform_conv2d::DeformConv2dPack;
pub use dropout::Dropout;

/// Number of trainable parameters of a module (weights and biases, BN γ/β; running statistics
/// and other buffers are not counted, as in architecture.md §6).
pub trait CountParams {
    fn num_params(&self) -> usize;
}

impl CountParams for candle_nn::Linear {
    fn num_params(&self) -> usize {
        self.weight().elem_count() + self.bias().map_or(0, |b| b.elem_count())
    }
}

impl<T: CountParams> CountParams for [T] {
    fn num_params(&self) -> usize {
        self.iter().map(|m| m.num_params()).sum()
    }
}

impl<T: CountParams> CountParams for Vec<T> {
    fn num_params(&self) -> usize {
        self.as_slice().num_params()
    }
}

impl<T: CountParams> CountParams for Option<T> {
    fn num_params(&self) -> usize {
        self.as_ref().map_or(0, |m| m.num_params())
    }
}
