//! cobev-model's integration tests as one test binary (each file a module; one link against
//! candle instead of one per file). Run one file's tests with `cargo test -p cobev-model --test
//! model <file>::`.

mod common;
mod module_gradcheck;

mod backbone;
mod batch;
mod bev_encoder;
mod camera_aware_hybrid_lifting;
mod centerpoint_head;
mod configs;
mod depth_height_targets;
mod detector_gradcheck;
mod distill;
mod distill_teacher;
mod fusion_gradcheck;
mod fusion_parity;
mod geometry_parity;
mod image_norm;
mod lifting_consistency;
mod losses;
mod neck;
mod nn_layers;
mod overfit_tiny;
mod pooling_parity;
mod targets_decode;
mod tiny_gradients;
