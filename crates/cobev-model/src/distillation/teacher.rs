//! The distillation teacher (paper §III-D): the CoBEV detector with a LiDAR branch and a fusion
//! layer. "The key difference between the teacher and the student model lies in the sparse LiDAR
//! encoder and the fusion layer for point clouds and image features, which simply consists of
//! two layers of 2D convolution"; everything else is the student's structure, so the two models'
//! BEV maps align level for level.
//!
//! * camera branch: the student's, unchanged (image backbone and neck, camera-aware hybrid
//!   lifting, partial-pillar pooling, CFS, volume reduction) → camera BEV map `[B, C, Y, X]`;
//! * LiDAR branch ([`crate::distillation::lidar_branch`]) → LiDAR BEV map `[B, C_L, Y, X]` on the same cells;
//! * fusion layer [`BevFuser`] (`fuser.0`, `fuser.1`): Conv 3×3 (C + C_L → C, no bias) + BN +
//!   ReLU, then Conv 3×3 (C → C, no bias) + BN + ReLU on `cat[camera, LiDAR]` — the fused map
//!   has the camera map's shape and is the teacher's *low-level* feature;
//! * BEV encoder and CenterPoint head: the student's, reading the fused map.
//!
//! The teacher is generic over the detector through [`BevDetector`] (the two halves of a
//! detector's forward pass, split at the BEV map), so it *is* the student's structure rather
//! than a copy of it. Parameter names: the detector's at the root (as in a student checkpoint),
//! plus `lidar_encoder.*` and `fuser.*`.

use candle_core::{bail, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;
use cobev_data::frames::Point;
use serde::{Deserialize, Serialize};

use crate::batch::Batch;
use crate::config::GridConfig;
use crate::detector::Detector;
use crate::distillation::bev_distillation::BevLevels;
use crate::distillation::lidar_branch::{LidarBranchConfig, LidarEncoder, LidarVoxelizer};
use crate::head::centerpoint_head::{ConvModule, HeadOutput};
use crate::nn::CountParams;
use crate::vocabulary::{in_range, ConfigError, Convention};

/// A detector's forward pass split at the BEV map: what the teacher shares with the student and
/// what distillation reads from both.
pub trait BevDetector {
    /// Everything the camera branch consumes for a batch (images, cameras, …).
    type Input;
    /// The camera branch: input → the BEV map entering the BEV encoder, `[B, C, Y, X]`.
    fn camera_bev(&self, input: &Self::Input, train: bool) -> Result<Tensor>;
    /// BEV encoder + head on a BEV map: (the encoder's output `[B, C′, Y, X]`, head outputs).
    fn encode_bev(&self, bev: &Tensor, train: bool) -> Result<(Tensor, HeadOutput)>;
    /// C of [`BevDetector::camera_bev`]'s output.
    fn bev_channels(&self) -> usize;
}

/// A borrowed detector is one too (a teacher can be assembled around `&Detector`, e.g. from a
/// lock guard, without moving the detector).
impl<T: BevDetector + ?Sized> BevDetector for &T {
    type Input = T::Input;
    fn camera_bev(&self, input: &Self::Input, train: bool) -> Result<Tensor> {
        (**self).camera_bev(input, train)
    }
    fn encode_bev(&self, bev: &Tensor, train: bool) -> Result<(Tensor, HeadOutput)> {
        (**self).encode_bev(bev, train)
    }
    fn bev_channels(&self) -> usize {
        (**self).bev_channels()
    }
}

/// The CoBEV detector split where [`Detector::forward`] splits it: `bev_features` (the
/// fused, volume-reduced camera map) | BEV encoder → head.
impl BevDetector for Detector {
    type Input = Batch;
    fn camera_bev(&self, input: &Batch, train: bool) -> Result<Tensor> {
        self.bev_features(input, train)
    }
    fn encode_bev(&self, bev: &Tensor, train: bool) -> Result<(Tensor, HeadOutput)> {
        let high = self.bev_encoder.forward_t(bev, train)?;
        let head = self.head.forward_t(&high, train)?;
        Ok((high, head))
    }
    fn bev_channels(&self) -> usize {
        self.config().lifting.context_channels
    }
}

/// The student's two BEV levels and head outputs (no LiDAR).
pub fn student_levels<D: BevDetector>(
    detector: &D,
    input: &D::Input,
    train: bool,
) -> Result<BevLevels> {
    let low = detector.camera_bev(input, train)?;
    let (high, head) = detector.encode_bev(&low, train)?;
    Ok(BevLevels { low, high, head })
}

/// The teacher's additions to a detector config (the `teacher` section of a training config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TeacherConfig {
    pub lidar: LidarBranchConfig,
    /// Kernel of the fuser's two convolutions (odd).
    pub fuser_kernel: usize,
}

impl Default for TeacherConfig {
    fn default() -> Self {
        TeacherConfig {
            lidar: LidarBranchConfig::default(),
            fuser_kernel: 3,
        }
    }
}

impl TeacherConfig {
    /// Checks every field; errors carry the dotted path (`lidar.channels[1]`).
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        self.lidar.validate().map_err(|e| e.within("lidar"))?;
        if self.fuser_kernel.is_multiple_of(2) {
            return Err(ConfigError::new(
                "fuser_kernel",
                self.fuser_kernel,
                "an odd kernel size (1, 3, 5 or 7)",
            ));
        }
        in_range("fuser_kernel", self.fuser_kernel, 1, 7)
    }
}

/// The fusion layer: two ConvModules on `cat[camera BEV, LiDAR BEV]` (channel order camera
/// first).
#[derive(Debug, Clone)]
pub struct BevFuser {
    pub layers: [ConvModule; 2],
    camera_channels: usize,
    lidar_channels: usize,
}

impl BevFuser {
    /// `vb` is the fuser's root (`fuser` in the teacher).
    pub fn new(
        camera_channels: usize,
        lidar_channels: usize,
        kernel: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let c = camera_channels;
        Ok(BevFuser {
            layers: [
                ConvModule::new(c + lidar_channels, c, kernel, vb.pp(0))?,
                ConvModule::new(c, c, kernel, vb.pp(1))?,
            ],
            camera_channels,
            lidar_channels,
        })
    }

    /// `[B, C, Y, X]` + `[B, C_L, Y, X]` → `[B, C, Y, X]`.
    pub fn forward_t(&self, camera: &Tensor, lidar: &Tensor, train: bool) -> Result<Tensor> {
        let (b, c, h, w) = camera.dims4()?;
        let (bl, cl, hl, wl) = lidar.dims4()?;
        if c != self.camera_channels || cl != self.lidar_channels || (b, h, w) != (bl, hl, wl) {
            bail!(
                "BEV fuser: camera {:?} and LiDAR {:?}, expected [B, {}, Y, X] and [B, {}, Y, X]",
                camera.dims(),
                lidar.dims(),
                self.camera_channels,
                self.lidar_channels
            );
        }
        let x = Tensor::cat(&[camera, lidar], 1)?;
        let x = self.layers[0].forward_t(&x, train)?;
        self.layers[1].forward_t(&x, train)
    }
}

impl CountParams for BevFuser {
    fn num_params(&self) -> usize {
        self.layers.iter().map(|l| l.num_params()).sum()
    }
}

/// The LiDAR + camera teacher around a detector `D` (see the module docs).
pub struct Teacher<D> {
    pub detector: D,
    pub voxelizer: LidarVoxelizer,
    pub lidar_encoder: LidarEncoder,
    pub fuser: BevFuser,
}

impl<D: BevDetector> Teacher<D> {
    /// `grid` and `convention` are the detector's (the LiDAR voxels share its x/y cells and index
    /// rule); `vb` is the model's root, the one `detector` was built on.
    pub fn new(
        detector: D,
        cfg: &TeacherConfig,
        grid: &GridConfig,
        convention: Convention,
        vb: VarBuilder,
    ) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(format!("teacher config: {e}")))?;
        let voxelizer = LidarVoxelizer::new(grid, &cfg.lidar, convention);
        let lidar_encoder =
            LidarEncoder::new(&cfg.lidar, voxelizer.dims()[2], vb.pp("lidar_encoder"))?;
        let fuser = BevFuser::new(
            detector.bev_channels(),
            cfg.lidar.out_channels,
            cfg.fuser_kernel,
            vb.pp("fuser"),
        )?;
        Ok(Teacher {
            detector,
            voxelizer,
            lidar_encoder,
            fuser,
        })
    }

    /// The LiDAR BEV map of a batch of clouds (ego frame, after bda), `[B, C_L, Y, X]`, in the
    /// dtype and on the device of `like`.
    pub fn lidar_bev(&self, clouds: &[&[Point]], like: &Tensor, train: bool) -> Result<Tensor> {
        let v = self
            .voxelizer
            .voxelize(clouds, like.dtype(), like.device())?;
        self.lidar_encoder.forward_t(&v, train)
    }

    /// The teacher's levels: low = the fused map entering the BEV encoder, high = the encoder's
    /// output, and the head outputs. `clouds[b]` belongs to sample b of `input`.
    pub fn forward_t(
        &self,
        input: &D::Input,
        clouds: &[&[Point]],
        train: bool,
    ) -> Result<BevLevels> {
        let camera = self.detector.camera_bev(input, train)?;
        if camera.dim(0)? != clouds.len() {
            bail!(
                "teacher: {} camera samples but {} point clouds",
                camera.dim(0)?,
                clouds.len()
            );
        }
        let lidar = self.lidar_bev(clouds, &camera, train)?;
        let low = self.fuser.forward_t(&camera, &lidar, train)?;
        let (high, head) = self.detector.encode_bev(&low, train)?;
        Ok(BevLevels { low, high, head })
    }
}

impl<D: CountParams> CountParams for Teacher<D> {
    fn num_params(&self) -> usize {
        self.detector.num_params() + self.lidar_encoder.num_params() + self.fuser.num_params()
    }
}
