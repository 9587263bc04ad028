//! The readers and writers of each dataset layout and file format: DAIR-V2X-I (native and its
//! KITTI export), KITTI label and calibration files, Rope3D, PCD and KITTI `.bin` clouds, depth
//! maps, images.

pub mod dair;
pub mod depth_map;
pub mod image_io;
pub mod kitti;
pub mod kitti_layout;
pub mod pcd;
pub mod rope3d;
