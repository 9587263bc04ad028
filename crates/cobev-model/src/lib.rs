//! The CoBEV detector (the paper "CoBEV: Elevating Roadside 3D Object Detection with
//! Depth and Height Complementarity"), one paper component per module.
//!
//! The folders follow the pipeline (docs/architecture.md, "The model, file by file"):
//! * [`image`]: the reference's input normalisation, ResNet-18..152 (mmdet / torchvision names,
//!   `frozen_stages`, `norm_eval`), SECONDFPN (also the BEV neck).
//! * [`lifting`]: the depth frustum and the height frustum with the dynamic α partition
//!   ([`lifting::frustum`]); depth- and height-based lifting of every frustum point into the ego
//!   frame and the 27-d camera vector of the camera-aware MLPs ([`lifting::lifting_geometry`]);
//!   `DepthHeightNet`, the camera-aware depth / height / context network (paper §III-B,
//!   [`lifting::camera_aware_hybrid_lifting`]); the optional dense depth/height targets and
//!   BEVDepth's bin cross-entropy ([`lifting::depth_height_supervision`], off in the paper's
//!   configs).
//! * [`bev`]: the voxel grid and the pooling into `[B, C, X, Y, Z′]` volumes
//!   ([`bev::partial_pillar_pooling`]; the op itself is `cobev_ops::voxel_pooling`);
//!   Complementary Feature Selection ([`bev::cfs`]) and every fuser of the fusion ablation
//!   behind [`bev::fusion::Fusion`]; G_fuse, the volume reduction down to the `[B, C, Y, X]` BEV
//!   map ([`bev::volume_reduction`]); the BEV encoder ([`bev::bev_encoder`]).
//! * [`head`]: the CenterPoint head, its targets, losses and decoding.
//! * [`distillation`]: the LiDAR branch, the teacher and the distillation losses (training only).
//! * [`detector`] assembles them; [`config`] and [`vocabulary`] configure them; [`nn`] holds the
//!   layers with PyTorch parameter names (Conv2d / ConvTranspose2d, BatchNorm, DCN, seeded
//!   dropout, the weights loader and the [`nn::CountParams`] trait).
//!
//! Where the paper and the released code differ, [`Convention`] selects (`Paper` by
//! default, `Reference` for parity with the PyTorch code and its trained weights).

pub mod batch;
pub mod bev;
pub mod config;
pub mod detector;
pub mod distillation;
pub mod head;
pub mod image;
pub mod lifting;
pub mod nn;
pub mod param_count;
pub mod vocabulary;

pub use vocabulary::{ConfigError, Convention};
