//! What the training applies to a sample: image-space (ida) and BEV (bda) augmentation, the
//! camera perturbation, the image warps, and their shared range checks and seeding.

pub mod augment;
pub mod params;
pub mod perturb;
pub mod warp;
