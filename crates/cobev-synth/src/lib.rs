//! The synthetic roadside dataset of cobev: deterministic from a seed, written in the
//! DAIR-V2X-I native layout through `cobev_data::formats::dair`, so every reader, the training loop and
//! the evaluation run on it as on the real dataset. See `data-specs/synthetic.md`.
//!
//! * [`camera`]: one fixed roadside camera per intersection (height 5.5–9 m, pitch 8–20° down,
//!   small roll and yaw, HFOV 38–62°, 480–800 px wide at scale 1).
//! * [`road`]: lanes, markings, zebra crossings, sidewalks and verges as a function of the
//!   ground point.
//! * [`objects`]: cars, vans, trucks, buses, pedestrians, cyclists as stacked cuboids, placed on
//!   lanes and walkways without BEV overlaps, 3–150 m from the ego origin.
//! * [`render`]: ray-traced ground, z-buffer rasterised cuboids, Lambert shading, shadows; also
//!   an object-id buffer and per-object pixel counts.
//! * [`labels`]: occlusion and truncation computed from the render, DAIR label objects.
//! * [`lidar`]: optional ray-cast point cloud from a virtual LiDAR.
//! * [`dataset`]: the whole set, its splits (`train`/`val` from some intersections,
//!   `heterologous` from held-out ones) and its files.

pub mod camera;
pub mod config;
pub mod dataset;
pub mod labels;
pub mod lidar;
pub mod objects;
pub mod raycast;
pub mod render;
pub mod road;
pub mod scene;

pub use config::SynthConfig;
pub use dataset::{
    generate, generate_frame, intersections, Frame, Intersection, SynthSummary, SPLIT_FILE,
    SYNTH_INFO,
};
pub use objects::ObjectClass;

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A config field is out of its allowed range.
    #[error("synthetic dataset config: field `{field}`: {msg}")]
    Config { field: &'static str, msg: String },
    #[error(transparent)]
    Data(#[from] cobev_data::DataError),
}
