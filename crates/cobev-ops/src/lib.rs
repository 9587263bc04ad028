//! CoBEV's candle custom ops. Each file holds one op with its forward, its backward and its
//! finite-difference gradient test side by side; [`gradcheck`] is the shared f64 checker.
//!
//! Each op has CPU kernels (f32 for training, f64 for gradient checks) and a device-generic path
//! of stock candle ops, which CUDA and other dtypes take ([`dispatch`]).

pub mod alloc;
pub mod autocast;
pub mod channel_affine;
pub mod channel_moments;
pub mod conv2d;
pub mod conv3d;
pub mod dcn;
pub mod dispatch;
pub mod gradcheck;
pub mod kernel;
pub mod matmul;
pub mod maxpool;
pub mod parity_cases;
pub mod relu;
pub mod voxel_pooling;
