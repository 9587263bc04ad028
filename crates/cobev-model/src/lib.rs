//! The CoBEV detector (paper `shared/paper/cobev.tex`), one paper component per module.
//!
//! View transformation and fusion (paper §III-B, §III-C):
//! * [`frustum`]: the depth frustum and the height frustum with the dynamic α partition.
//! * [`lifting_geometry`]: depth- and height-based lifting of every frustum point into the ego
//!   frame (ida⁻¹, calibration, bda), and the 27-d camera vector of the camera-aware MLPs
//!   ([`lifting_geometry::LiftingCamera::camera_vector`]).
//! * [`partial_pillar_pooling`]: the voxel grid, the cached per-camera voxel index and the
//!   pooling into `[B, C, X, Y, Z′]` volumes (the op itself is `cobev_ops::voxel_pooling`).
//!
//! Where the paper and the released code differ, [`config::Convention`] selects (`Paper` by
//! default, `Reference` for parity with the PyTorch code and its trained weights).

pub mod backbone;
pub mod camera_aware_hybrid_lifting;
pub mod config;
pub mod frustum;
pub mod image_norm;
pub mod lifting_geometry;
pub mod neck;
pub mod nn;
pub mod partial_pillar_pooling;

pub use config::{ConfigError, Convention};
