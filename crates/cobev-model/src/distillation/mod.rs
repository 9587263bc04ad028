//! BEV feature distillation (§III-D, App. B; training only): the LiDAR branch, the teacher, the
//! distillation losses.

pub mod bev_distillation;
pub mod lidar_branch;
pub mod teacher;
