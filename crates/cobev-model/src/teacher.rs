//! The distillation teacher (paper §III-D): the CoBEV detector with a LiDAR branch and a fusion
//! layer. "The key difference between the teacher and the student model lies in the sparse LiDAR
//! encoder and the fusion layer for point clouds and image features, which simply consists of
//! two layers of 2D convolution"; everything else is the student's structure, so the two models'
//! BEV maps align level for level.
//!
//! * camera branch: the student's, unchanged (image backbone and neck, camera-aware hybrid
//!   lifting, partial-pillar pooling, CFS, volume reduction) → camera BEV map `[B, C, Y, X]`;
//! * LiDAR branch ([`crate::lidar_branch`]) → LiDAR BEV map `[B, C_L, Y, X]` on the same cells;
//! * fusion layer [`BevFuser`] (`fuser.0`, `fuser.1`): Conv 3×3 (C + C_L → C, no bias) + BN +
//!   ReLU, then Conv 3×3 (C → C, no bias) + BN + ReLU on `cat[camera, LiDAR]` — the fused map
//!   has the camera map's shape and is the teacher's *low-level* feature;
//! * BEV encoder and CenterPoint head: the student's, reading the fused map.

use candle_core::{bail, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::centerpoint_head::ConvModule;
use crate::config::{in_range, ConfigError};
use crate::lidar_branch::LidarBranchConfig;
use crate::nn::CountParams;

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
