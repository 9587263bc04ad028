//! cobev-eval's integration tests as one test binary (each file a module). Run one file's tests
//! with `cargo test -p cobev-eval --test eval <file>::`.

mod binned;
mod iou_props;
mod parity_kitti;
mod parity_rope3d;
mod protocol;
