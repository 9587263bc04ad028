//! CoBEV's candle custom ops. Each file holds one op with its forward, its backward and its
//! finite-difference gradient test side by side; [`gradcheck`] is the shared f64 checker.
//!
//! All ops run on the CPU (f32 for training, f64 for gradient checks).

pub mod alloc;
pub mod channel_affine;
pub mod channel_moments;
pub mod conv2d;
pub mod conv3d;
pub mod dcn;
pub mod gradcheck;
pub mod maxpool;
pub mod relu;
pub mod voxel_pooling;
