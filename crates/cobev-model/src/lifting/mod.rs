//! Camera-aware hybrid lifting (paper §III-B): the frustum and its bins, the lifting geometry
//! (camera vector, frustum → ego), DepthHeightNet, and the optional dense depth/height
//! supervision.

pub mod camera_aware_hybrid_lifting;
pub mod depth_height_supervision;
pub mod frustum;
pub mod lifting_geometry;
