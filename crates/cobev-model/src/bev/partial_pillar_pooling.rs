//! Partial-pillar voxel pooling (paper §III-C, Eq. `partial_pooling_v2`): the lifted depth and
//! height point clouds summed into two `[B, C, X, Y, Z′]` volumes that keep a coarse height axis
//! (Z′ > 1 "partial pillars"; Z′ = 1 is the usual full pillar).
//!
//! This module owns the voxel grid and the voxel index of every frustum point, and wraps the
//! custom op `cobev_ops::voxel_pooling`. Since the index depends only on the cameras of a sample
//! (calibration, ida, bda), it is computed once per camera set and cached ([`LiftingPlanner`]):
//! only the pooling kernel runs per forward pass, and the frustum-shaped point cloud (bins × C ×
//! pixels) is never materialised.
//!
//! Voxel assignment ([`Convention`]):
//! * `Reference` (`openocc_voxel_pooling`): in float32, `lower = f32(min + step/2) − f32(step)/2`,
//!   `idx = trunc((p − lower)/size)` (`.long()`, toward zero, so points up to one cell *below* a
//!   lower bound land in cell 0), kept iff `0 ≤ idx < n` on every axis.
//! * `Paper` (default; the paper does not spell voxelisation out): in float64,
//!   `idx = ⌊(p − min)/step⌋`, kept iff inside — every point lands in the cell that contains it.
//!
//! Non-finite points (dropped rays of the paper's height branch; NaN in general) are always
//! dropped. (A naive port of the reference rule would keep a NaN in cell 0, since Rust's `as`
//! maps NaN to 0 where torch's `.long()` gives INT64_MIN.)

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use candle_core::{bail, Result, Tensor};
use cobev_data::frames::Vec3;
use cobev_ops::voxel_pooling::{voxel_pooling, PoolingPlan, DROPPED};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::lifting::frustum::{Frustum, FrustumConfig};
use crate::lifting::lifting_geometry::{LiftingCamera, LiftingTransform};
use crate::vocabulary::{ConfigError, Convention};

// ---------------------------------------------------------------------------------------------
// Config section (re-exported by `crate::config`)
// ---------------------------------------------------------------------------------------------

/// The voxel grid of the partial-pillar pooling; its x/y cells are the BEV cells.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GridConfig {
    /// [lower, upper, cell] per axis (ego frame, metres).
    pub x_bound: [f64; 3],
    pub y_bound: [f64; 3],
    pub z_bound: [f64; 3],
}

impl Default for GridConfig {
    fn default() -> Self {
        GridConfig {
            x_bound: [0.0, 102.4, 0.4],
            y_bound: [-51.2, 51.2, 0.4],
            z_bound: [-5.0, 3.0, 1.0],
        }
    }
}

impl GridConfig {
    /// (nx, ny, nz) as the reference's `voxel_num` (`LongTensor((upper − lower)/cell)`).
    pub fn size(&self) -> [usize; 3] {
        [
            axis_cells(&self.x_bound),
            axis_cells(&self.y_bound),
            axis_cells(&self.z_bound),
        ]
    }

    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        for (name, b) in [
            ("x_bound", self.x_bound),
            ("y_bound", self.y_bound),
            ("z_bound", self.z_bound),
        ] {
            let [lo, hi, c] = b;
            if !(lo.is_finite() && hi.is_finite() && c.is_finite() && hi > lo && c > 0.0) {
                return Err(ConfigError::new(
                    name,
                    format!("{b:?}"),
                    "[lower, upper, cell] with lower < upper and cell > 0",
                ));
            }
            let n = (hi - lo) / c;
            if (n - n.round()).abs() > 1e-6 || !(1.0..=4096.0).contains(&n.round()) {
                return Err(ConfigError::new(
                    name,
                    format!("{b:?}"),
                    "a range that is a whole number (1..4096) of cells",
                ));
            }
        }
        Ok(())
    }
}

/// Truncating like `LongTensor`, after absorbing the rounding of (hi − lo)/cell (e.g. 0.8 m
/// cells over 102.4 m give 127.99999999999999 in f64 but exactly 128 in the reference's f32).
fn axis_cells(b: &[f64; 3]) -> usize {
    let n = (b[1] - b[0]) / b[2];
    (n + 1e-6).floor() as usize
}

/// The voxel grid ([`GridConfig`]: X and Y span the BEV plane, Z the height; Z′ = nz is the
/// number of partial pillars) with its index rule.
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelGrid {
    pub config: GridConfig,
    pub dims: [usize; 3],
    convention: Convention,
    /// The reference's float32 `voxel_coord − voxel_size/2` and `voxel_size`.
    lower_f32: [f32; 3],
    size_f32: [f32; 3],
}

impl VoxelGrid {
    /// `config` must be valid (`DetectorConfig::validate` checks it).
    pub fn new(config: &GridConfig, convention: Convention) -> Self {
        let axes = [config.x_bound, config.y_bound, config.z_bound];
        let size_f32 = axes.map(|[_, _, step]| step as f32);
        let lower_f32 = axes.map(|[min, _, step]| (min + step / 2.0) as f32 - (step as f32) / 2.0);
        VoxelGrid {
            config: config.clone(),
            dims: config.size(),
            convention,
            lower_f32,
            size_f32,
        }
    }

    pub fn voxels(&self) -> usize {
        self.dims.iter().product()
    }

    /// The reference's `voxel_lower` (float32).
    pub fn reference_lower(&self) -> [f32; 3] {
        self.lower_f32
    }

    /// Integer cell coordinates of a point by this grid's rule, before the bounds filter
    /// (`None` for a non-finite point). For parity tests against the reference's `coords`.
    pub fn cell_coords(&self, p: &Vec3) -> Option<[i64; 3]> {
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return None;
        }
        Some(match self.convention {
            Convention::Reference => {
                let q = [p.x as f32, p.y as f32, p.z as f32];
                // f32 arithmetic, division (not a reciprocal), truncation toward zero.
                std::array::from_fn(|a| ((q[a] - self.lower_f32[a]) / self.size_f32[a]) as i64)
            }
            Convention::Paper => {
                let c = &self.config;
                let axes = [c.x_bound, c.y_bound, c.z_bound];
                let q = [p.x, p.y, p.z];
                std::array::from_fn(|a| ((q[a] - axes[a][0]) / axes[a][2]).floor() as i64)
            }
        })
    }

    /// Flat voxel `(ix · ny + iy) · nz + iz` of a point (X, Y, Z order, the volume's layout), or
    /// [`DROPPED`].
    pub fn voxel_of(&self, p: &Vec3) -> u32 {
        match self.cell_coords(p) {
            Some([ix, iy, iz])
                if (0..self.dims[0] as i64).contains(&ix)
                    && (0..self.dims[1] as i64).contains(&iy)
                    && (0..self.dims[2] as i64).contains(&iz) =>
            {
                ((ix as usize * self.dims[1] + iy as usize) * self.dims[2] + iz as usize) as u32
            }
            _ => DROPPED,
        }
    }
}

/// The voxel index of one sample's cameras, both branches.
#[derive(Debug, Clone)]
pub struct SamplePlans {
    pub depth: Arc<PoolingPlan>,
    pub height: Arc<PoolingPlan>,
}

/// Bit pattern of everything a sample's geometry depends on.
type CameraKey = Vec<u64>;

fn camera_key(cams: &[LiftingCamera]) -> CameraKey {
    let mut key = Vec::with_capacity(cams.len() * 59);
    for c in cams {
        key.extend(c.calib.k.iter().map(|v| v.to_bits()));
        key.extend(c.calib.cam2ego.iter().map(|v| v.to_bits()));
        key.extend(c.ida.iter().map(|v| v.to_bits()));
        key.extend(c.bda.iter().map(|v| v.to_bits()));
        key.push(((c.calib.image_size.0 as u64) << 32) | c.calib.image_size.1 as u64);
    }
    key
}

#[derive(Default)]
struct PlanCache {
    map: HashMap<CameraKey, SamplePlans>,
    order: VecDeque<CameraKey>,
}

/// Camera sets whose voxel index a [`LiftingPlanner`] keeps by default.
pub const DEFAULT_PLAN_CACHE: usize = 64;

/// The lifting geometry of a model instance: frustums and grid, and a bounded cache (FIFO) of
/// the voxel index per camera set. Thread-safe.
pub struct LiftingPlanner {
    pub convention: Convention,
    pub frustum: Frustum,
    pub grid: VoxelGrid,
    cache_capacity: usize,
    cache: Mutex<PlanCache>,
}

impl LiftingPlanner {
    /// `convention` governs the frustum bins, the horizon rule of the height branch and the
    /// voxel index rule alike. A `cache_capacity` of 0 disables the cache.
    pub fn new(
        frustum: &FrustumConfig,
        grid: &GridConfig,
        convention: Convention,
        cache_capacity: usize,
    ) -> std::result::Result<Self, ConfigError> {
        Ok(LiftingPlanner {
            convention,
            frustum: Frustum::new(frustum, convention)?,
            grid: VoxelGrid::new(grid, convention),
            cache_capacity,
            cache: Mutex::new(PlanCache::default()),
        })
    }

    /// Volume shape (X, Y, Z′).
    pub fn volume_dims(&self) -> [usize; 3] {
        self.grid.dims
    }

    /// Voxel index of every depth-frustum point of one camera (`[bin][row][col]` order).
    pub fn depth_index(&self, cam: &LiftingCamera) -> Vec<u32> {
        let tf = LiftingTransform::new(cam, self.convention);
        self.index_bins(&self.frustum.depth, |u, v, d| tf.depth_point(u, v, d))
    }

    /// Voxel index of every height-frustum point of one camera.
    pub fn height_index(&self, cam: &LiftingCamera) -> Vec<u32> {
        let tf = LiftingTransform::new(cam, self.convention);
        self.index_bins(&self.frustum.height, |u, v, h| tf.height_point(u, v, h))
    }

    fn index_bins(&self, bins: &[f64], point: impl Fn(f64, f64, f64) -> Vec3 + Sync) -> Vec<u32> {
        let f = &self.frustum;
        let per_bin = f.pixels();
        let mut out = vec![DROPPED; bins.len() * per_bin];
        out.par_chunks_mut(per_bin)
            .zip(bins.par_iter())
            .for_each(|(chunk, &bin)| {
                for (m, &v) in f.v.iter().enumerate() {
                    for (k, &u) in f.u.iter().enumerate() {
                        chunk[m * f.u.len() + k] = self.grid.voxel_of(&point(u, v, bin));
                    }
                }
            });
        out
    }

    /// The pooling plans of one sample (its views pooled into one volume), from the cache when
    /// these cameras were seen before.
    pub fn plans(&self, cams: &[LiftingCamera]) -> Result<SamplePlans> {
        if cams.is_empty() {
            bail!("a sample needs at least one camera");
        }
        let key = camera_key(cams);
        if let Some(p) = self
            .cache
            .lock()
            .expect("plan cache poisoned")
            .map
            .get(&key)
        {
            return Ok(p.clone());
        }
        let pixels = self.frustum.pixels();
        let voxels = self.grid.voxels();
        let depth = PoolingPlan::new(
            cams.iter().map(|c| self.depth_index(c)).collect(),
            self.frustum.depth.len(),
            pixels,
            voxels,
        )?;
        let height = PoolingPlan::new(
            cams.iter().map(|c| self.height_index(c)).collect(),
            self.frustum.height.len(),
            pixels,
            voxels,
        )?;
        let plans = SamplePlans {
            depth: Arc::new(depth),
            height: Arc::new(height),
        };
        if self.cache_capacity > 0 {
            let mut cache = self.cache.lock().expect("plan cache poisoned");
            if !cache.map.contains_key(&key) {
                while cache.order.len() >= self.cache_capacity {
                    if let Some(old) = cache.order.pop_front() {
                        cache.map.remove(&old);
                    }
                }
                cache.order.push_back(key.clone());
                cache.map.insert(key, plans.clone());
            }
        }
        Ok(plans)
    }

    /// Number of camera sets currently cached.
    pub fn cached(&self) -> usize {
        self.cache.lock().expect("plan cache poisoned").map.len()
    }

    /// Pools one branch: `prob` `[B, V, bins, fH, fW]` (softmax over bins), `ctx`
    /// `[B, V, C, fH, fW]`, one plan per sample (that branch's). Returns `[B, C, X, Y, Z′]`.
    pub fn pool(&self, prob: &Tensor, ctx: &Tensor, plans: &[Arc<PoolingPlan>]) -> Result<Tensor> {
        let [nx, ny, nz] = self.grid.dims;
        let b = prob.dim(0)?;
        let c = ctx.dim(2)?;
        voxel_pooling(prob, ctx, plans)?.reshape((b, c, nx, ny, nz))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truncation_versus_floor() {
        let cfg = GridConfig {
            x_bound: [0.0, 102.4, 0.8],
            y_bound: [-51.2, 51.2, 0.8],
            z_bound: [-5.0, 3.0, 1.0],
        };
        let r = VoxelGrid::new(&cfg, Convention::Reference);
        let p = VoxelGrid::new(&cfg, Convention::Paper);
        // 0.3 m below x_min: the reference keeps it in cell 0, the paper drops it.
        let q = Vec3::new(-0.3, 0.1, -4.5);
        assert_eq!(r.cell_coords(&q).unwrap()[0], 0);
        assert_ne!(r.voxel_of(&q), DROPPED);
        assert_eq!(p.cell_coords(&q).unwrap()[0], -1);
        assert_eq!(p.voxel_of(&q), DROPPED);
        // Inside, both agree and the flat order is (x · ny + y) · nz + z.
        let q = Vec3::new(10.1, -3.3, 0.5);
        assert_eq!(r.voxel_of(&q), p.voxel_of(&q));
        let [ix, iy, iz] = p.cell_coords(&q).unwrap();
        assert_eq!((ix, iy, iz), (12, 59, 5));
        assert_eq!(p.voxel_of(&q), ((12 * 128 + 59) * 8 + 5) as u32);
        for g in [&r, &p] {
            assert_eq!(g.voxel_of(&Vec3::new(f64::NAN, 0.0, 0.0)), DROPPED);
            assert_eq!(g.voxel_of(&Vec3::new(f64::INFINITY, 0.0, 0.0)), DROPPED);
        }
    }
}
