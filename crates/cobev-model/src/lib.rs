//! The CoBEV detector (the paper "CoBEV: Elevating Roadside 3D Object Detection with
//! Depth and Height Complementarity"), one paper component per module.
//!
//! Image side (architecture.md §1–2):
//! * [`image_norm`]: the reference's input normalisation (RGB → B, G, R, mean/std).
//! * [`backbone`]: ResNet-18..152 (mmdet / torchvision names, `frozen_stages`, `norm_eval`).
//! * [`neck`]: SECONDFPN (also the BEV neck).
//! * [`camera_aware_hybrid_lifting`]: `DepthHeightNet`, the camera-aware depth / height /
//!   context network (paper §III-B, "CHL").
//! * [`nn`]: Conv2d / ConvTranspose2d (every conv goes through them), BatchNorm, DCN, seeded
//!   dropout, the weights loader and the [`nn::CountParams`] trait.
//!
//! View transformation and fusion (paper §III-B, §III-C):
//! * [`frustum`]: the depth frustum and the height frustum with the dynamic α partition.
//! * [`lifting_geometry`]: depth- and height-based lifting of every frustum point into the ego
//!   frame (ida⁻¹, calibration, bda), and the 27-d camera vector of the camera-aware MLPs
//!   ([`lifting_geometry::LiftingCamera::camera_vector`]).
//! * [`partial_pillar_pooling`]: the voxel grid, the cached per-camera voxel index and the
//!   pooling into `[B, C, X, Y, Z′]` volumes (the op itself is `cobev_ops::voxel_pooling`).
//! * [`cfs`]: Complementary Feature Selection (two selection stages, paper or reference output).
//! * [`fusion`]: every fuser of the fusion ablation behind one enum, [`fusion::Fusion`], built
//!   from `config::FusionConfig` (CFS, Add, Concat, Channel/Spatial Attention₃D, VisFuser).
//! * [`depth_height_supervision`]: optional dense depth/height targets from LiDAR or depth maps
//!   and BEVDepth's bin cross-entropy (off in the paper's configs).
//! * [`volume_reduction`]: G_fuse, the 3-D residual blocks and height-strided convs down to the
//!   `[B, C, Y, X]` BEV map.
//!
//! Where the paper and the released code differ, [`Convention`] selects (`Paper` by
//! default, `Reference` for parity with the PyTorch code and its trained weights).

pub mod backbone;
pub mod batch;
pub mod bev_distillation;
pub mod bev_encoder;
pub mod camera_aware_hybrid_lifting;
pub mod centerpoint_head;
pub mod cfs;
pub mod config;
pub mod decode;
pub mod depth_height_supervision;
pub mod detector;
pub mod frustum;
pub mod fusion;
pub mod image_norm;
pub mod lidar_branch;
pub mod lifting_geometry;
pub mod losses;
pub mod neck;
pub mod nn;
pub mod param_count;
pub mod partial_pillar_pooling;
pub mod targets;
pub mod teacher;
pub mod vocabulary;
pub mod volume_reduction;

pub use vocabulary::{ConfigError, Convention};
