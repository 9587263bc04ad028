//! Deployment.
//!
//! * [`bn_fold`]: folding eval-mode BatchNorm into the preceding convolution.
//! * [`export`]: deployment bundles (folded BatchNorm, f32/f16 weights, fixed-camera index
//!   tables) and running them on images.

pub mod bn_fold;
pub mod export;
