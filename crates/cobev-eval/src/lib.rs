//! Benchmark metrics of roadside monocular 3D detection, usable without the model or the CLI.
//!
//! * [`kitti_ap`]: the KITTI object-detection AP protocol as the python `kitti_eval` of the
//!   DAIR-V2X-I and Rope3D benchmarks computes it (2D, BEV, 3D, AOS; R40 and R11; strict and
//!   loose overlaps), with exact rotated IoU ([`iou`]).
//! * [`rope3d`]: the official Rope3D similarity terms (ACS, AOS, AAS, AGD) and the Rope score.
//! * [`binned`]: AP by object distance or camera height; [`error_analysis`]: the AP each kind
//!   of error costs (oracle substitution on matched predictions), by range.
//! * [`labels`]: in-memory frames ([`FrameLabels`]) and the folder loader with the reference's
//!   file-level rules; [`roi`]: the optional Rope3D ROI-mask filter.
//!
//! ```no_run
//! use cobev_eval::{evaluate, EvalConfig, FrameLabels};
//! let frames: Vec<FrameLabels> = Vec::new(); // GT and predictions as `KittiObject`s
//! let result = evaluate(&frames, &EvalConfig::dair_v2x_i()).unwrap();
//! println!("{}", result.table());
//! let json = result.to_json();
//! # let _ = json;
//! ```

pub mod binned;
pub mod config;
pub mod error;
pub mod error_analysis;
pub mod evaluate;
pub mod iou;
pub mod kitti_ap;
pub mod labels;
pub mod report;
pub mod roi;
pub mod rope3d;

pub use config::{ApMetric, EvalConfig, Metric, Protocol};
pub use error::{EvalError, Result};
pub use evaluate::{evaluate, evaluate_folders, load_for_config, EvalResult};
pub use labels::{FolderSpec, FrameLabels};
