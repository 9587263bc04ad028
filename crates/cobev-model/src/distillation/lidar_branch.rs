//! The LiDAR branch of the distillation teacher (paper §III-D: "the sparse LiDAR encoder
//! [SECOND]"): point voxelisation on the detector's BEV grid and a voxel encoder that turns the
//! voxels into a LiDAR BEV map aligned cell for cell with the camera BEV map.
//!
//! **Dense, not sparse.** SECOND runs submanifold sparse 3-D convolutions over the occupied
//! voxels. This branch runs the same kind of network — 3³ convolutions over the voxel grid, with
//! stride along the height axis only, then the height folded into channels — as *dense*
//! convolutions through the project's checked `Conv3d` (`cobev_ops::conv3d`). On the grids CoBEV
//! uses the dense form costs a small fraction of the camera branch, it needs no rulebook custom
//! op with its own backward and CUDA kernel, and empty voxels stay exactly zero at the input.
//! `docs/distillation.md` gives the numbers.
//!
//! * Voxelisation ([`LidarVoxelizer`]): the grid is the detector's x/y grid with the LiDAR's own
//!   z range and cell, built and indexed by [`VoxelGrid`] (the partial-pillar pooling's grid and
//!   index rule, [`Convention`] included), so a point lands in the BEV cell whose camera feature
//!   it is fused with. Per voxel, SECOND's mean VFE (`HardSimpleVFE`) with coordinates made
//!   relative to the voxel centre: [mean (x − x_c)/cell_x, mean (y − y_c)/cell_y,
//!   mean (z − z_c)/cell_z, mean intensity · `intensity_scale`, ln(1 + #points)]; empty voxels
//!   are all zero. Points outside the grid (or non-finite) are dropped.
//! * Encoder ([`LidarEncoder`], parameter names under `lidar_encoder.`):
//!   `conv_input` Conv3d 3³ (no bias) + BN + ReLU to `channels[0]`; per further entry of
//!   `channels` a stage `encoder_layers.{i}` = [`LidarStage`]: a 3³ conv with stride (1, 1, 2)
//!   (`.0`, halving Z rounding up) and a 3³ conv (`.1`), each + BN + ReLU; then the volume
//!   `[B, C, X, Y, Z″]` is folded to `[B, C·Z″, Y, X]` (row = y, column = x, the camera BEV
//!   map's layout) and `bev_conv` (Conv 3×3, no bias, + BN + ReLU) maps it to `out_channels`.

use candle_core::{bail, DType, Device, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;
use cobev_data::frames::Point;
use cobev_data::frames::Vec3;
use cobev_ops::conv3d::Conv3dConfig;
use serde::{Deserialize, Serialize};

use crate::bev::partial_pillar_pooling::VoxelGrid;
use crate::config::GridConfig;
use crate::head::centerpoint_head::ConvModule;
use crate::nn::conv3d::Conv3d;
use crate::nn::{BatchNorm, BatchNormConfig, CountParams};
use crate::vocabulary::{in_range, in_range_f64, ConfigError, Convention};

/// Number of features [`LidarVoxelizer`] writes per voxel.
pub const VOXEL_FEATURES: usize = 5;

/// The `lidar` section of a teacher config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarBranchConfig {
    /// [lower, upper, cell] of the LiDAR voxels along ego z (x and y are the detector's grid).
    pub z_bound: [f64; 3],
    /// Output channels of `conv_input`, then of each Z-strided stage (1 to 4 entries).
    pub channels: Vec<usize>,
    /// Channels of the LiDAR BEV map handed to the fuser.
    pub out_channels: usize,
    /// Factor on the intensity column (DAIR-V2X-I and the synthetic set use 0–255).
    pub intensity_scale: f64,
}

impl Default for LidarBranchConfig {
    fn default() -> Self {
        LidarBranchConfig {
            z_bound: [-5.0, 3.0, 0.5],
            channels: vec![16, 32, 64],
            out_channels: 80,
            intensity_scale: 1.0 / 255.0,
        }
    }
}

impl LidarBranchConfig {
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        // The grid rule (whole number of cells, 1..4096) is GridConfig's; check z through it.
        let probe = GridConfig {
            z_bound: self.z_bound,
            ..GridConfig::default()
        };
        if let Err(e) = probe.validate() {
            if e.field == "z_bound" {
                return Err(e);
            }
        }
        if !(1..=4).contains(&self.channels.len()) {
            return Err(ConfigError::new(
                "channels",
                format!("{:?}", self.channels),
                "1 to 4 channel counts (conv_input, then one per Z-strided stage)",
            ));
        }
        for (i, c) in self.channels.iter().enumerate() {
            in_range(&format!("channels[{i}]"), *c, 1, 1024)?;
        }
        in_range("out_channels", self.out_channels, 1, 1024)?;
        in_range_f64("intensity_scale", self.intensity_scale, 0.0, 1e3)
    }

    /// Z cells of the voxel grid and after the encoder's stages (each halves, rounding up).
    pub fn z_cells(&self) -> (usize, usize) {
        let nz = self.grid(&GridConfig::default()).size()[2];
        let mut z = nz;
        for _ in 1..self.channels.len() {
            z = z.div_ceil(2);
        }
        (nz, z)
    }

    /// The LiDAR voxel grid: the detector's x/y bounds with this z.
    pub fn grid(&self, detector_grid: &GridConfig) -> GridConfig {
        GridConfig {
            z_bound: self.z_bound,
            ..detector_grid.clone()
        }
    }
}

/// Scatters point clouds into the dense voxel features the encoder reads.
#[derive(Debug, Clone)]
pub struct LidarVoxelizer {
    pub grid: VoxelGrid,
    intensity_scale: f64,
}

impl LidarVoxelizer {
    pub fn new(
        detector_grid: &GridConfig,
        cfg: &LidarBranchConfig,
        convention: Convention,
    ) -> Self {
        LidarVoxelizer {
            grid: VoxelGrid::new(&cfg.grid(detector_grid), convention),
            intensity_scale: cfg.intensity_scale,
        }
    }

    /// (X, Y, Z) cells.
    pub fn dims(&self) -> [usize; 3] {
        self.grid.dims
    }

    /// The features of one cloud, `[VOXEL_FEATURES, X, Y, Z]` row-major (f64), and the number of
    /// points that landed in the grid.
    pub fn voxelize_one(&self, points: &[Point]) -> (Vec<f64>, usize) {
        let [nx, ny, nz] = self.grid.dims;
        let nv = nx * ny * nz;
        let c = &self.grid.config;
        let axes = [c.x_bound, c.y_bound, c.z_bound];
        // Per voxel: Σ offsets (3), Σ intensity, count.
        let mut acc = vec![0.0f64; nv * 5];
        let mut kept = 0;
        for p in points {
            let q = Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let Some(cell) = self.grid.cell_coords(&q) else {
                continue;
            };
            if cell
                .iter()
                .zip(self.grid.dims)
                .any(|(&i, n)| i < 0 || i >= n as i64)
            {
                continue;
            }
            let v = (cell[0] as usize * ny + cell[1] as usize) * nz + cell[2] as usize;
            let a = &mut acc[v * 5..v * 5 + 5];
            for k in 0..3 {
                let centre = axes[k][0] + (cell[k] as f64 + 0.5) * axes[k][2];
                a[k] += (q[k] - centre) / axes[k][2];
            }
            a[3] += p[3] as f64 * self.intensity_scale;
            a[4] += 1.0;
            kept += 1;
        }
        let mut out = vec![0.0f64; VOXEL_FEATURES * nv];
        for v in 0..nv {
            let a = &acc[v * 5..v * 5 + 5];
            let n = a[4];
            if n == 0.0 {
                continue;
            }
            for k in 0..4 {
                out[k * nv + v] = a[k] / n;
            }
            out[4 * nv + v] = n.ln_1p();
        }
        (out, kept)
    }

    /// The batch `[B, VOXEL_FEATURES, X, Y, Z]` of `dtype`.
    pub fn voxelize(&self, clouds: &[&[Point]], dtype: DType, dev: &Device) -> Result<Tensor> {
        if clouds.is_empty() {
            bail!("LiDAR voxelisation: empty batch");
        }
        let [nx, ny, nz] = self.grid.dims;
        let mut all = Vec::with_capacity(clouds.len() * VOXEL_FEATURES * nx * ny * nz);
        for pts in clouds {
            all.extend(self.voxelize_one(pts).0);
        }
        Tensor::from_vec(all, (clouds.len(), VOXEL_FEATURES, nx, ny, nz), dev)?.to_dtype(dtype)
    }
}

/// Conv3d 3³ (no bias) → BN → ReLU with the given stride.
#[derive(Debug, Clone)]
pub struct Conv3dBnRelu {
    pub conv: Conv3d,
    pub bn: BatchNorm,
}

impl Conv3dBnRelu {
    pub fn new(c_in: usize, c_out: usize, stride: [usize; 3], vb: VarBuilder) -> Result<Self> {
        let cfg = Conv3dConfig {
            stride,
            padding: [1, 1, 1],
        };
        Ok(Conv3dBnRelu {
            conv: Conv3d::new(c_in, c_out, [3, 3, 3], cfg, false, vb.pp("conv"))?,
            // mmdet3d's SparseEncoder norm: BN1d(eps 1e-3, momentum 0.01).
            bn: BatchNorm::new(c_out, BatchNormConfig::EPS1E3_MOM001, vb.pp("bn"))?,
        })
    }
}

impl ModuleT for Conv3dBnRelu {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&x.apply(&self.conv)?, train)
    }
}

impl CountParams for Conv3dBnRelu {
    fn num_params(&self) -> usize {
        self.conv.num_params() + self.bn.num_params()
    }
}

/// One encoder stage: a Z-strided conv (`.0`) then a plain one (`.1`).
#[derive(Debug, Clone)]
pub struct LidarStage {
    pub down: Conv3dBnRelu,
    pub conv: Conv3dBnRelu,
}

impl ModuleT for LidarStage {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.conv.forward_t(&self.down.forward_t(x, train)?, train)
    }
}

impl CountParams for LidarStage {
    fn num_params(&self) -> usize {
        self.down.num_params() + self.conv.num_params()
    }
}

/// Voxel features → LiDAR BEV map (see the module docs).
#[derive(Debug, Clone)]
pub struct LidarEncoder {
    pub conv_input: Conv3dBnRelu,
    pub encoder_layers: Vec<LidarStage>,
    pub bev_conv: ConvModule,
    z_in: usize,
}

impl LidarEncoder {
    /// `z_in` is the voxel grid's Z (the folded channel count depends on it).
    pub fn new(cfg: &LidarBranchConfig, z_in: usize, vb: VarBuilder) -> Result<Self> {
        if cfg.channels.is_empty() || z_in == 0 {
            bail!("LiDAR encoder: needs at least one channel count and one z cell");
        }
        let conv_input = Conv3dBnRelu::new(
            VOXEL_FEATURES,
            cfg.channels[0],
            [1, 1, 1],
            vb.pp("conv_input"),
        )?;
        let mut encoder_layers = Vec::new();
        let mut z = z_in;
        for (i, w) in cfg.channels.windows(2).enumerate() {
            let s = vb.pp("encoder_layers").pp(i);
            encoder_layers.push(LidarStage {
                down: Conv3dBnRelu::new(w[0], w[1], [1, 1, 2], s.pp(0))?,
                conv: Conv3dBnRelu::new(w[1], w[1], [1, 1, 1], s.pp(1))?,
            });
            z = z.div_ceil(2);
        }
        let folded = cfg.channels.last().copied().unwrap_or(1) * z;
        let bev_conv = ConvModule::new(folded, cfg.out_channels, 3, vb.pp("bev_conv"))?;
        Ok(LidarEncoder {
            conv_input,
            encoder_layers,
            bev_conv,
            z_in,
        })
    }

    /// `[B, VOXEL_FEATURES, X, Y, Z]` → `[B, out_channels, Y, X]`.
    pub fn forward_t(&self, voxels: &Tensor, train: bool) -> Result<Tensor> {
        let (_, c, _, _, z) = voxels.dims5()?;
        if c != VOXEL_FEATURES || z != self.z_in {
            bail!(
                "LiDAR encoder: voxels {:?}, expected [B, {VOXEL_FEATURES}, X, Y, {}]",
                voxels.dims(),
                self.z_in
            );
        }
        let mut x = self.conv_input.forward_t(voxels, train)?;
        for s in &self.encoder_layers {
            x = s.forward_t(&x, train)?;
        }
        let (b, c, nx, ny, nz) = x.dims5()?;
        // [B, C, X, Y, Z] → [B, C, Z, Y, X] → [B, C·Z, Y, X] (channel = c·Z + z).
        let bev = x
            .permute((0, 1, 4, 3, 2))?
            .contiguous()?
            .reshape((b, c * nz, ny, nx))?;
        self.bev_conv.forward_t(&bev, train)
    }
}

impl CountParams for LidarEncoder {
    fn num_params(&self) -> usize {
        self.conv_input.num_params() + self.encoder_layers.num_params() + self.bev_conv.num_params()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> GridConfig {
        GridConfig {
            x_bound: [0.0, 8.0, 1.0],
            y_bound: [-2.0, 2.0, 1.0],
            z_bound: [-5.0, 3.0, 8.0],
        }
    }

    #[test]
    fn voxel_means_are_relative_to_the_cell_centre() {
        let cfg = LidarBranchConfig {
            z_bound: [0.0, 2.0, 0.5],
            ..Default::default()
        };
        let v = LidarVoxelizer::new(&grid(), &cfg, Convention::Paper);
        assert_eq!(v.dims(), [8, 4, 4]);
        // Two points in cell (3, 1, 2): centre (3.5, −0.5, 1.25).
        let pts = [
            [3.2, -0.9, 1.1, 100.0],
            [3.6, -0.3, 1.4, 50.0],
            [100.0, 0.0, 0.0, 1.0],    // outside x
            [f32::NAN, 0.0, 0.0, 1.0], // non-finite
            [7.99, 1.99, 1.99, 255.0], // last cell
        ];
        let (f, kept) = v.voxelize_one(&pts);
        assert_eq!(kept, 3);
        let nv = 8 * 4 * 4;
        let at = |k: usize, ix: usize, iy: usize, iz: usize| f[k * nv + (ix * 4 + iy) * 4 + iz];
        let mx = ((3.2f32 as f64 - 3.5) + (3.6f32 as f64 - 3.5)) / 2.0;
        assert!((at(0, 3, 1, 2) - mx).abs() < 1e-12);
        let my = ((-0.9f32 as f64 + 0.5) + (-0.3f32 as f64 + 0.5)) / 2.0;
        assert!((at(1, 3, 1, 2) - my).abs() < 1e-12);
        let mz = ((1.1f32 as f64 - 1.25) + (1.4f32 as f64 - 1.25)) / 2.0 / 0.5;
        assert!((at(2, 3, 1, 2) - mz).abs() < 1e-12);
        assert!((at(3, 3, 1, 2) - 75.0 / 255.0).abs() < 1e-12);
        assert!((at(4, 3, 1, 2) - 3f64.ln()).abs() < 1e-12);
        assert!((at(3, 7, 3, 3) - 1.0).abs() < 1e-12);
        // Everything else is empty.
        let occupied = (0..nv).filter(|&i| f[4 * nv + i] != 0.0).count();
        assert_eq!(occupied, 2);
    }

    #[test]
    fn config_errors_name_the_field() {
        let mut c = LidarBranchConfig::default();
        c.validate().unwrap();
        assert_eq!(c.z_cells(), (16, 4));
        c.z_bound = [0.0, 1.0, 0.3];
        assert_eq!(c.validate().unwrap_err().field, "z_bound");
        let c = LidarBranchConfig {
            channels: vec![],
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "channels");
        let mut c = LidarBranchConfig::default();
        c.channels[1] = 0;
        assert_eq!(c.validate().unwrap_err().field, "channels[1]");
    }
}
