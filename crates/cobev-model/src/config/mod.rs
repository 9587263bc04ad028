//! Typed configuration of the whole CoBEV detector (`configs/*.json`).
//!
//! Every section has the paper's value as its default (`DetectorConfig::default()` is the
//! paper's main model: CoBEV-R101 on DAIR-V2X-I with 0.4 m BEV cells, CFS fusion and hybrid
//! lifting), every file is checked by [`DetectorConfig::validate`] when it is loaded, and a bad
//! value gets a [`ConfigError`] naming the dotted field path and the allowed range.
//!
//! Where the reference configs differ from the paper (see
//! `docs/paper-vs-reference.md`), the JSON files under `configs/` spell the reference numbers out
//! explicitly, so a config file reads as the experiment it reproduces.

use std::path::Path;

use cobev_data::DataError;
use serde::{Deserialize, Serialize};

use crate::lifting::frustum::FrustumConfig;
use crate::vocabulary::{ConfigError, Convention};

pub mod memory;

// The sections defined beside the code they configure, re-exported so that the whole config
// tree reads from this module.
pub use crate::bev::bev_encoder::BevEncoderConfig;
pub use crate::bev::cfs::CfsVariant;
pub use crate::bev::fusion::{FusionConfig, FusionMethod};
pub use crate::bev::partial_pillar_pooling::GridConfig;
pub use crate::head::centerpoint_head::{nuscenes_tasks, HeadConfig};
pub use crate::head::decode::DecodeConfig;
pub use crate::head::losses::LossConfig;
pub use crate::head::targets::TargetConfig;
pub use crate::image::backbone::ImageBackboneConfig;
pub use crate::image::image_norm::{ChannelOrder, ImageConfig};
pub use crate::image::neck::ImageNeckConfig;
pub use crate::lifting::camera_aware_hybrid_lifting::{
    CameraNorm, LiftingConfig, LiftingMode, SingleBranchBev,
};
pub use crate::vocabulary::BoxConvention;

use crate::head::decode::DecodeSpec;
use crate::head::targets::TargetSpec;

// ---------------------------------------------------------------------------------------------
// The whole detector
// ---------------------------------------------------------------------------------------------

/// Configuration of a CoBEV detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorConfig {
    /// A label for logs and reports.
    pub name: String,
    /// Which convention the lifting geometry follows: frustum bins, pixel grid, horizon rule of
    /// the height branch and voxel index rule (frustum.rs, lifting_geometry.rs,
    /// partial_pillar_pooling.rs). `reference` reproduces the released code bit for bit.
    pub convention: Convention,
    /// Input size, feature stride, depth and height bins.
    pub frustum: FrustumConfig,
    pub image: ImageConfig,
    pub backbone: ImageBackboneConfig,
    pub image_neck: ImageNeckConfig,
    pub lifting: LiftingConfig,
    pub grid: GridConfig,
    pub fusion: FusionConfig,
    pub bev_encoder: BevEncoderConfig,
    pub head: HeadConfig,
    pub targets: TargetConfig,
    pub loss: LossConfig,
    pub decode: DecodeConfig,
    pub box_convention: BoxConvention,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        DetectorConfig {
            name: "cobev".to_string(),
            convention: Convention::Paper,
            frustum: FrustumConfig::default(),
            image: ImageConfig::default(),
            backbone: ImageBackboneConfig::default(),
            image_neck: ImageNeckConfig::default(),
            lifting: LiftingConfig::default(),
            grid: GridConfig::default(),
            fusion: FusionConfig::default(),
            bev_encoder: BevEncoderConfig::default(),
            head: HeadConfig::default(),
            targets: TargetConfig::default(),
            loss: LossConfig::default(),
            decode: DecodeConfig::default(),
            box_convention: BoxConvention::Physical,
        }
    }
}

impl DetectorConfig {
    /// Whether the pooled volume goes through a volume reduction: the hybrid's fuser, or a
    /// single branch with `lifting.single_branch_bev = volume_reduction`. Otherwise the single
    /// branch pools full pillars.
    pub fn reduces_volume(&self) -> bool {
        self.lifting.mode == LiftingMode::Hybrid
            || self.lifting.single_branch_bev == SingleBranchBev::VolumeReduction
    }

    /// Checks every field and the relations between sections. The error's `field` is the
    /// dotted path (`head.tasks`, `grid.x_bound`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        // FrustumConfig's errors already carry the `frustum.` prefix.
        self.frustum.validate()?;
        self.image.validate().map_err(|e| e.within("image"))?;
        self.backbone.validate().map_err(|e| e.within("backbone"))?;
        self.image_neck
            .validate()
            .map_err(|e| e.within("image_neck"))?;
        self.lifting.validate().map_err(|e| e.within("lifting"))?;
        self.grid.validate().map_err(|e| e.within("grid"))?;
        self.fusion
            .validate(self.lifting.context_channels)
            .map_err(|e| e.within("fusion"))?;
        self.bev_encoder
            .validate()
            .map_err(|e| e.within("bev_encoder"))?;
        self.head.validate().map_err(|e| e.within("head"))?;
        self.targets.validate().map_err(|e| e.within("targets"))?;
        self.loss
            .validate(self.head.code_size())
            .map_err(|e| e.within("loss"))?;
        self.decode
            .validate(self.head.tasks.len())
            .map_err(|e| e.within("decode"))?;

        // Cross-section relations.
        for (field, w, has) in [
            (
                "loss.depth_weight",
                self.loss.depth_weight,
                self.lifting.mode.has_depth(),
            ),
            (
                "loss.height_weight",
                self.loss.height_weight,
                self.lifting.mode.has_height(),
            ),
        ] {
            if w > 0.0 && !has {
                return Err(ConfigError::new(
                    field,
                    w.to_string(),
                    format!(
                        "0: lifting.mode = {:?} has no such branch to supervise",
                        self.lifting.mode
                    ),
                ));
            }
        }
        let strides = &self.image_neck.upsample_strides;
        // SECONDFPN levels must all land on the same map: C2 is at stride 4 of the input, so
        // level i (stride 4·2^i) times its upsample factor must equal `image.downsample`.
        for (i, s) in strides.iter().enumerate() {
            let level = 4.0 * (1 << i) as f64;
            if (level / s - self.frustum.downsample as f64).abs() > 1e-9 {
                return Err(ConfigError::new(
                    format!("image_neck.upsample_strides[{i}]"),
                    s.to_string(),
                    format!(
                        "{} so that stage C{} (stride {level}) lands at frustum.downsample = {}",
                        level / self.frustum.downsample as f64,
                        i + 2,
                        self.frustum.downsample
                    ),
                ));
            }
        }
        // The image must be divisible down to C5 (stride 32) for the neck to line up.
        for (i, d) in self.frustum.final_dim.iter().enumerate() {
            if d % 32 != 0 {
                return Err(ConfigError::new(
                    format!("frustum.final_dim[{i}]"),
                    d.to_string(),
                    "a multiple of 32 (the backbone's C5 stride)",
                ));
            }
        }
        let [nx, ny, nz] = self.grid.size();
        let total = *self.bev_encoder.level_strides().last().unwrap_or(&1);
        for (name, n) in [("x_bound", nx), ("y_bound", ny)] {
            if n % total != 0 {
                return Err(ConfigError::new(
                    format!("grid.{name}"),
                    format!("{n} cells"),
                    format!("a multiple of {total} cells (the BEV trunk's overall stride)"),
                ));
            }
        }
        if self.reduces_volume() && !(1..=8).contains(&nz) {
            return Err(ConfigError::new(
                "grid.z_bound",
                format!("{nz} cells"),
                "1 to 8 z cells (volume reduction's three stride-2 convs must reach 1)",
            ));
        }
        let mem = memory::MemoryEstimate::of(self);
        if mem.per_sample() > memory::MAX_SAMPLE_BYTES {
            let (stage, bytes) = mem.largest();
            let field = match stage {
                "backbone" => "frustum.final_dim",
                "image_neck" => "image_neck.out_channels",
                "depth_height_net" => "lifting.mid_channels",
                _ => "grid",
            };
            return Err(ConfigError::new(
                field,
                format!(
                    "a forward pass of about {} per sample ({stage}: {})",
                    memory::gib(mem.per_sample()),
                    memory::gib(bytes)
                ),
                format!(
                    "at most {} per sample (a smaller grid, input or width)",
                    memory::gib(memory::MAX_SAMPLE_BYTES)
                ),
            ));
        }
        if self.grid.x_bound[2] != self.grid.y_bound[2] {
            return Err(ConfigError::new(
                "grid.y_bound",
                format!("{:?}", self.grid.y_bound),
                format!(
                    "the same cell as grid.x_bound ({}): the BEV maps are square-celled",
                    self.grid.x_bound[2]
                ),
            ));
        }
        Ok(())
    }

    /// Parses and validates a JSON config. Syntax errors name the file and line; invalid
    /// values name the file and the field.
    pub fn from_json(text: &str, path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let cfg: DetectorConfig = cobev_data::error::parse_json_object(text, path)?;
        cfg.validate().map_err(|e| e.in_file(path))?;
        Ok(cfg)
    }

    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let text = cobev_data::error::read_text(path)?;
        Self::from_json(&text, path)
    }

    /// Pretty JSON (every field written out).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("configs always serialise")
    }

    /// The BEV map size (ny rows, nx columns) the head works on.
    pub fn bev_size(&self) -> (usize, usize) {
        let [nx, ny, _] = self.grid.size();
        (ny, nx)
    }

    /// Lower x, y corner of the BEV grid and its cell (the head's `pc_range[:2]` and
    /// `voxel_size · out_size_factor`).
    pub fn bev_origin_and_cell(&self) -> (f64, f64, f64) {
        (
            self.grid.x_bound[0],
            self.grid.y_bound[0],
            self.grid.x_bound[2],
        )
    }
}

// ---------------------------------------------------------------------------------------------
// Checks
// ---------------------------------------------------------------------------------------------

impl DetectorConfig {
    /// Checks the head's classes against the class list of the dataset it is trained or
    /// evaluated on: a task naming a class the dataset does not have (a typo, another
    /// benchmark's name) would never get a target and silently stay untrained. The error names
    /// the field `head.tasks[i][j]`, the value and the dataset's classes.
    pub fn check_classes<S: AsRef<str>>(&self, dataset_classes: &[S]) -> Result<(), ConfigError> {
        for (i, task) in self.head.tasks.iter().enumerate() {
            for (j, name) in task.iter().enumerate() {
                if !dataset_classes.iter().any(|k| k.as_ref() == name) {
                    let known: Vec<&str> = dataset_classes.iter().map(AsRef::as_ref).collect();
                    return Err(ConfigError::new(
                        format!("head.tasks[{i}][{j}]"),
                        format!("{name:?}"),
                        format!("a class of the dataset's class list ({})", known.join(", ")),
                    ));
                }
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The head's settings, gathered from several sections (kept here so that the head's files do
// not depend on the whole config)
// ---------------------------------------------------------------------------------------------

impl DecodeSpec {
    /// The settings of the whole config this part reads.
    pub fn from_config(cfg: &DetectorConfig) -> Self {
        let osf = cfg.head.out_size_factor;
        let (x0, y0, cell) = cfg.bev_origin_and_cell();
        let mut off = 0;
        let task_offsets = cfg
            .head
            .tasks
            .iter()
            .map(|t| {
                let o = off;
                off += t.len();
                o
            })
            .collect();
        let r = cfg.decode.post_center_range;
        DecodeSpec {
            x0: x0 as f32,
            y0: y0 as f32,
            voxel: [(cell / osf as f64) as f32; 2],
            out_size_factor: osf,
            max_num: cfg.decode.max_num,
            score_threshold: cfg.decode.score_threshold as f32,
            post_center_range: r.map(|v| v as f32),
            nms_min_radius: cfg.decode.nms_min_radius.clone(),
            post_max_size: cfg.decode.post_max_size,
            convention: cfg.box_convention,
            task_offsets,
        }
    }
}

impl TargetSpec {
    /// The settings of the whole config this part reads.
    pub fn from_config(cfg: &DetectorConfig) -> Self {
        let (ny, nx) = cfg.bev_size();
        let osf = cfg.head.out_size_factor;
        let (x0, y0, cell) = cfg.bev_origin_and_cell();
        TargetSpec {
            x0: x0 as f32,
            y0: y0 as f32,
            voxel: [(cell / osf as f64) as f32; 2],
            out_size_factor: osf,
            map_w: nx,
            map_h: ny,
            task_sizes: cfg.head.tasks.iter().map(Vec::len).collect(),
            max_objs: cfg.targets.max_objs,
            gaussian_overlap: cfg.targets.gaussian_overlap as f32,
            min_radius: cfg.targets.min_radius,
            velocity: cfg.head.velocity,
            convention: cfg.box_convention,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_round_trips() {
        let c = DetectorConfig::default();
        c.validate().unwrap();
        let back = DetectorConfig::from_json(&c.to_json(), "x.json").unwrap();
        assert_eq!(back, c);
        assert_eq!(c.grid.size(), [256, 256, 8]);
        assert_eq!(c.frustum.depth.count(), 256);
        assert_eq!(c.frustum.height.count, 90);
        assert_eq!(c.head.class_names().len(), 10);
    }

    #[test]
    fn reference_grid_sizes() {
        let g = GridConfig {
            x_bound: [0.0, 102.4, 0.8],
            y_bound: [-51.2, 51.2, 0.8],
            z_bound: [-5.0, 3.0, 8.0],
        };
        assert_eq!(g.size(), [128, 128, 1]);
    }

    #[test]
    fn errors_name_the_field_and_range() {
        let mut c = DetectorConfig::default();
        c.head.tasks = vec![vec!["car".into()], vec![]];
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "head.tasks");

        let mut c = DetectorConfig::default();
        c.loss.code_weights.pop();
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "loss.code_weights");
        assert!(e.allowed.contains("10 weights"), "{e}");

        let mut c = DetectorConfig::default();
        c.grid.x_bound = [0.0, 102.4, 0.7];
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "grid.x_bound");

        let mut c = DetectorConfig::default();
        c.decode.nms_min_radius = vec![1.0];
        assert_eq!(c.validate().unwrap_err().field, "decode.nms_min_radius");

        let mut c = DetectorConfig::default();
        c.image_neck.upsample_strides[3] = 4.0;
        assert_eq!(
            c.validate().unwrap_err().field,
            "image_neck.upsample_strides[3]"
        );

        let mut c = DetectorConfig::default();
        c.targets.gaussian_overlap = 1.5;
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "targets.gaussian_overlap");
        assert!(e.to_string().contains("(0, 1)"), "{e}");

        let mut c = DetectorConfig::default();
        c.backbone.width = 2;
        assert_eq!(c.validate().unwrap_err().field, "backbone.width");
        c.backbone.width = 32;
        c.validate().unwrap();
        assert_eq!(c.backbone.stage_channels(), [128, 256, 512, 1024]);
        c.backbone.pretrained = Some("r101.pth".into());
        let e = c.validate().unwrap_err();
        assert!(
            e.field == "backbone.width" && e.to_string().contains("pretrained"),
            "{e}"
        );
        // The default width is not written, so older configs keep their fingerprint.
        let j = serde_json::to_value(DetectorConfig::default()).unwrap();
        assert!(j["backbone"].get("width").is_none());

        // out_size_factor only scales the target voxel and back: a power of two keeps it exact.
        let mut c = DetectorConfig::default();
        c.head.out_size_factor = 3;
        let e = c.validate().unwrap_err();
        assert!(e.field == "head.out_size_factor" && e.allowed.contains("1, 2, 4, 8 or 16"));
        c.head.out_size_factor = 8;
        c.validate().unwrap();
    }

    #[test]
    fn file_errors_name_file_and_line() {
        let e = DetectorConfig::from_json("{\n \"head\": {\n \"velocity\": 3 }}", "bad.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.json") && e.contains('3'), "{e}");
        let e = DetectorConfig::from_json("{\"nope\": 1}", "u.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("u.json") && e.contains("nope"), "{e}");
        let e = DetectorConfig::from_json("{\"targets\": {\"min_radius\": 100}}", "r.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("r.json") && e.contains("targets.min_radius"),
            "{e}"
        );
        // serde would read a struct from an array: `[]` is no config of defaults.
        let e = DetectorConfig::from_json("[]", "a.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("a.json") && e.contains("found an array"), "{e}");
    }

    #[test]
    fn velocity_off_needs_eight_code_weights() {
        let mut c = DetectorConfig::default();
        c.head.velocity = false;
        assert_eq!(c.validate().unwrap_err().field, "loss.code_weights");
        c.loss.code_weights.truncate(8);
        c.validate().unwrap();
    }

    /// Issue 12: a head task naming an unknown class is an error naming the field.
    #[test]
    fn head_classes_must_be_the_datasets() {
        let mut c = DetectorConfig::default();
        let names = c.head.class_names();
        c.check_classes(&names).unwrap();
        c.head.tasks[1][1] = "constructoin_vehicle".into();
        let e = c.check_classes(&names).unwrap_err();
        assert_eq!(e.field, "head.tasks[1][1]");
        let m = e.to_string();
        assert!(
            m.contains("\"constructoin_vehicle\"") && m.contains("car, truck"),
            "{m}"
        );
    }

    /// Issue 12: a 4096 × 4096 grid passed validation and aborted on an allocation.
    #[test]
    fn a_config_that_cannot_fit_is_refused_with_its_estimate() {
        let mut c = DetectorConfig::default();
        c.grid.x_bound = [0.0, 409.6, 0.1];
        c.grid.y_bound = [-204.8, 204.8, 0.1];
        let e = c.validate().unwrap_err();
        assert_eq!(e.field, "grid");
        let m = e.to_string();
        assert!(
            m.contains("GiB per sample") && m.contains("at most 64.00 GiB"),
            "{m}"
        );
        let mut c = DetectorConfig::default();
        c.frustum.final_dim = [8192, 8192];
        assert_eq!(c.validate().unwrap_err().field, "frustum.final_dim");
    }
}
