//! The image branch (paper App. A): input normalisation, the ResNet backbone, the SECONDFPN
//! neck.

pub mod backbone;
pub mod image_norm;
pub mod neck;
