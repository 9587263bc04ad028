//! The two frustums of the camera-aware hybrid lifting (paper §III-B): the depth frustum (uniform
//! depth bins, Eq. `delta_d`) and the height frustum (height bins with the dynamic α partition,
//! Eq. `delta_h`), both over the stride-`downsample` feature grid, in pixels of the augmented
//! (post-ida) input image.
//!
//! Where the paper and the reference code differ ([`Convention`]):
//!
//! | | `Paper` (default) | `Reference` (`create_frustum_depth/_height`) |
//! |---|---|---|
//! | depth bins | `D_i = D₀ + i·δD`, i = 1..N_D, δD = (D_max − D₀)/N_D | `d₀ + i·step`, i = 0..N_D−1 (`arange`) |
//! | height bins | `H_j = H₀ + (j/N_H)^α (H_max − H₀)`, j = 1..N_H | the same with j = 0..N_H−1, f64 → f32 |
//! | values | f64 | the float32 registered buffers, bit for bit |
//!
//! * The paper writes `D_i = i·δD`; without the `D₀` offset the bins would not cover the stated
//!   range `D₀ ~ D_max`, so the offset is read as implied.
//! * The paper's height Eq. wraps the expression in `⌊·⌋`. Taken literally that collapses every
//!   bin of the 2 m DAIR range onto the integers −2, −1, 0, which cannot be what the α partition
//!   is for, so the floor is not applied (it is read as the discretisation itself).
//! * In both conventions N_D = ⌈(D_max − D₀)/step⌉ (`arange`'s count).
//! * **Rays** (the pixel each feature cell is lifted along; the paper does not say): the
//!   reference casts them at `linspace(0, W − 1, fW)` × `linspace(0, H − 1, fH)`, a grid
//!   spaced `(W − 1)/(fW − 1)` instead of the stride s. Feature k of a stride-s map does not
//!   sit there: through ResNet's padded convolutions (7×7/2 pad 3, max pool 3×3/2 pad 1, 3×3/2
//!   pad 1 or 1×1/2) the receptive field of output k is centred on input pixel s·k, pixel
//!   centres at integer coordinates (the convention of K and of the ida warp). The linspace
//!   grid drifts from it by k·((W − 1)/(fW − 1) − s): 0 at the left and top, (s − 1) pixels at
//!   the right and bottom edges (7 px at stride 8) — half a metre and more of lateral error at
//!   60 m, and through the height branch, where a pixel row is a distance, metres of range.
//!   `frustum.rays = receptive_field` casts each ray at its receptive-field centre,
//!   `u_k = s·k`, `v_m = s·m` (not at the cell centre s·k + (s − 1)/2, which the convolutions
//!   do not centre on); `linspace` (the default of both conventions for now) keeps the
//!   reference's grid, bit for bit in the reference convention.
//!
//! So the paper's bins are the upper edges of the reference's cells, shifted by one bin.

use serde::{Deserialize, Serialize};

use crate::vocabulary::{finite, in_range, ConfigError, Convention};

/// Uniform depth bins over `[min, max)` with spacing `step`, metres along the optical axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthBins {
    pub min: f64,
    pub max: f64,
    pub step: f64,
}

impl DepthBins {
    /// N_D = ⌈(max − min)/step⌉, as `torch.arange` counts.
    pub fn count(&self) -> usize {
        ((self.max - self.min) / self.step).ceil() as usize
    }

    pub fn validate(&self, field: &str) -> Result<(), ConfigError> {
        finite(&format!("{field}.min"), self.min)?;
        finite(&format!("{field}.max"), self.max)?;
        finite(&format!("{field}.step"), self.step)?;
        if self.min <= 0.0 {
            return Err(ConfigError::new(
                format!("{field}.min"),
                self.min,
                "> 0 (metres)",
            ));
        }
        if self.max <= self.min {
            return Err(ConfigError::new(
                format!("{field}.max"),
                self.max,
                format!("> min = {}", self.min),
            ));
        }
        if self.step <= 0.0 {
            return Err(ConfigError::new(format!("{field}.step"), self.step, "> 0"));
        }
        in_range(&format!("{field} bin count"), self.count(), 1, 4096)?;
        Ok(())
    }

    /// The bin values (see the module docs for the two conventions).
    pub fn values(&self, convention: Convention) -> Vec<f64> {
        let n = self.count();
        match convention {
            Convention::Paper => {
                let delta = (self.max - self.min) / n as f64;
                (1..=n).map(|i| self.min + i as f64 * delta).collect()
            }
            Convention::Reference => (0..n)
                .map(|i| f64::from(torch_arange_f32(self.min, self.step, n, i)))
                .collect(),
        }
    }
}

/// Element `i` of `torch.arange(start, …, step, dtype=torch.float32)` on the CPU, bit for bit
/// (checked against the fixtures' buffers): the AVX2 kernel fills blocks of 8 lanes as
/// `f32(start + step·i₀) + (i − i₀)·f32(step)` (one fused multiply-add, i₀ the block start), two
/// blocks per iteration, and the tail `f32(start + step·i)` in double. It differs from
/// `f32(start + i·step)` by at most one ulp (e.g. 4.7999997 instead of 4.8 at 2 + 14·0.2).
fn torch_arange_f32(start: f64, step: f64, n: usize, i: usize) -> f32 {
    const LANES: usize = 8;
    if i < n - n % (2 * LANES) {
        let i0 = i / LANES * LANES;
        let base = (start + step * i0 as f64) as f32;
        (step as f32).mul_add((i - i0) as f32, base)
    } else {
        (start + step * i as f64) as f32
    }
}

/// Height bins over `[min, max]` (metres above the ego ground plane z = 0) with the dynamic
/// partition `(j/N)^alpha`: dense near `min`, coarse near `max` for α > 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeightBins {
    pub min: f64,
    pub max: f64,
    pub count: usize,
    #[serde(default = "default_alpha")]
    pub alpha: f64,
}

fn default_alpha() -> f64 {
    1.5
}

impl HeightBins {
    pub fn validate(&self, field: &str) -> Result<(), ConfigError> {
        finite(&format!("{field}.min"), self.min)?;
        finite(&format!("{field}.max"), self.max)?;
        finite(&format!("{field}.alpha"), self.alpha)?;
        if self.max <= self.min {
            return Err(ConfigError::new(
                format!("{field}.max"),
                self.max,
                format!("> min = {}", self.min),
            ));
        }
        in_range(&format!("{field}.count"), self.count, 1, 4096)?;
        if !(self.alpha > 0.0 && self.alpha <= 10.0) {
            return Err(ConfigError::new(
                format!("{field}.alpha"),
                self.alpha,
                "(0, 10]",
            ));
        }
        Ok(())
    }

    pub fn values(&self, convention: Convention) -> Vec<f64> {
        let n = self.count as f64;
        let at = |j: usize| self.min + (j as f64 / n).powf(self.alpha) * (self.max - self.min);
        match convention {
            Convention::Paper => (1..=self.count).map(at).collect(),
            Convention::Reference => (0..self.count).map(|j| at(j) as f32 as f64).collect(),
        }
    }
}

/// Everything that fixes the two frustums.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrustumConfig {
    /// Network input size (height, width) after the ida: the reference's `final_dim`.
    pub final_dim: [usize; 2],
    /// Stride of the feature map that is lifted.
    pub downsample: usize,
    pub depth: DepthBins,
    pub height: HeightBins,
    /// Where the rays are cast (module docs); absent: the convention's choice.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rays: Option<RayPlacement>,
}

/// The pixel grid the frustum's rays go through.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RayPlacement {
    /// `u_k = s·k`: the receptive-field centres of a stride-s feature map (paper convention).
    ReceptiveField,
    /// `linspace(0, W − 1, fW)` (the reference's `create_frustum`).
    Linspace,
}

impl RayPlacement {
    /// The convention's choice: for now `linspace` in both (the receptive-field rays are being
    /// A/B-tested on the CPU config before they become the paper convention's).
    pub fn of(_convention: Convention) -> Self {
        RayPlacement::Linspace
    }
}

impl Default for FrustumConfig {
    /// The paper's DAIR-V2X-I setting: 864×1536 input, stride 16, depth [2, 104.4) in 0.4 m
    /// steps (256 bins), height [−2, 0] in 90 bins with α = 1.5.
    fn default() -> Self {
        FrustumConfig {
            final_dim: [864, 1536],
            downsample: 16,
            depth: DepthBins {
                min: 2.0,
                max: 104.4,
                step: 0.4,
            },
            height: HeightBins {
                min: -2.0,
                max: 0.0,
                count: 90,
                alpha: 1.5,
            },
            rays: None,
        }
    }
}

impl FrustumConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        in_range("frustum.downsample", self.downsample, 1, 256)?;
        for (i, name) in [
            "frustum.final_dim[0] (height)",
            "frustum.final_dim[1] (width)",
        ]
        .iter()
        .enumerate()
        {
            in_range(name, self.final_dim[i], self.downsample, 16384)?;
        }
        self.depth.validate("frustum.depth")?;
        self.height.validate("frustum.height")?;
        Ok(())
    }

    /// Feature-map size (fH, fW) = final_dim / downsample (floor, as the reference).
    pub fn feature_size(&self) -> (usize, usize) {
        (
            self.final_dim[0] / self.downsample,
            self.final_dim[1] / self.downsample,
        )
    }
}

/// The two frustums as their 1-D components: the full frustums are these broadcast,
/// `depth_frustum[i, m, k] = (u[k], v[m], depth[i])` and likewise for heights (exactly how the
/// reference's buffers are built).
#[derive(Debug, Clone, PartialEq)]
pub struct Frustum {
    /// Pixel column of each feature column, augmented-image pixels (fW values).
    pub u: Vec<f64>,
    /// Pixel row of each feature row (fH values).
    pub v: Vec<f64>,
    pub depth: Vec<f64>,
    pub height: Vec<f64>,
    pub convention: Convention,
}

impl Frustum {
    pub fn new(cfg: &FrustumConfig, convention: Convention) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let (fh, fw) = cfg.feature_size();
        let [h, w] = cfg.final_dim;
        let s = cfg.downsample as f64;
        let (u, v) = match cfg.rays.unwrap_or(RayPlacement::of(convention)) {
            RayPlacement::ReceptiveField => (
                (0..fw).map(|k| s * k as f64).collect(),
                (0..fh).map(|m| s * m as f64).collect(),
            ),
            RayPlacement::Linspace => (
                linspace(0.0, (w - 1) as f64, fw, convention),
                linspace(0.0, (h - 1) as f64, fh, convention),
            ),
        };
        Ok(Frustum {
            u,
            v,
            depth: cfg.depth.values(convention),
            height: cfg.height.values(convention),
            convention,
        })
    }

    pub fn feat_h(&self) -> usize {
        self.v.len()
    }
    pub fn feat_w(&self) -> usize {
        self.u.len()
    }
    /// fH · fW.
    pub fn pixels(&self) -> usize {
        self.u.len() * self.v.len()
    }

    /// The feature (row, column) whose ray is nearest the input pixel (u, v): both grids are
    /// evenly spaced, so it is a rounding (clamped to the map).
    pub fn nearest_ray(&self, u: f64, v: f64) -> (usize, usize) {
        let nearest = |grid: &[f64], x: f64| -> usize {
            let n = grid.len();
            if n < 2 {
                return 0;
            }
            let step = (grid[n - 1] - grid[0]) / (n - 1) as f64;
            let k = ((x - grid[0]) / step).round();
            (k.max(0.0) as usize).min(n - 1)
        };
        (nearest(&self.v, v), nearest(&self.u, u))
    }
}

/// `n` evenly spaced values from `start` to `end`: `torch.linspace` in float32 bit for bit
/// (step `(end − start)/(n − 1)` in f32, the first half counted up from `start`, the second
/// half down from `end`, each value one fused multiply-add; checked against the fixtures'
/// buffers), or in f64.
fn linspace(start: f64, end: f64, n: usize, convention: Convention) -> Vec<f64> {
    if n == 1 {
        return vec![start];
    }
    match convention {
        Convention::Paper => {
            let step = (end - start) / (n - 1) as f64;
            (0..n).map(|i| start + step * i as f64).collect()
        }
        Convention::Reference => {
            let (s, e) = (start as f32, end as f32);
            let step = (e - s) / (n - 1) as f32;
            let half = n / 2;
            (0..n)
                .map(|i| {
                    if i < half {
                        step.mul_add(i as f32, s)
                    } else {
                        (-step).mul_add((n - i - 1) as f32, e)
                    }
                })
                .map(f64::from)
                .collect()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_defaults() {
        let rf = FrustumConfig {
            rays: Some(RayPlacement::ReceptiveField),
            ..Default::default()
        };
        let f = Frustum::new(&rf, Convention::Paper).unwrap();
        assert_eq!((f.feat_h(), f.feat_w()), (54, 96));
        assert_eq!(f.depth.len(), 256);
        assert!((f.depth[0] - 2.4).abs() < 1e-12 && (f.depth[255] - 104.4).abs() < 1e-9);
        assert_eq!(f.height.len(), 90);
        assert!((f.height[89] - 0.0).abs() < 1e-12);
        // Rays at the receptive-field centres s·k; the reference's linspace ends on W − 1.
        assert!((f.u[95] - 1520.0).abs() < 1e-9 && (f.v[53] - 848.0).abs() < 1e-9);
        let r = Frustum::new(&FrustumConfig::default(), Convention::Reference).unwrap();
        assert!((r.u[95] - 1535.0).abs() < 1e-9 && (r.v[53] - 863.0).abs() < 1e-9);
        assert_eq!(f.nearest_ray(1527.9, 7.9), (0, 95));
        assert_eq!(f.nearest_ray(24.1, -3.0), (0, 2));
        assert_eq!(r.nearest_ray(1535.0, 863.0), (53, 95));
        assert_eq!(r.nearest_ray(16.16, 16.3), (1, 1));
        // The paper's bins on the reference's rays.
        let l = Frustum::new(&FrustumConfig::default(), Convention::Paper).unwrap();
        assert!((l.u[95] - 1535.0).abs() < 1e-9 && l.depth == f.depth);
        // The dynamic partition: steps grow monotonically (α > 1).
        let steps: Vec<f64> = f.height.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(steps.windows(2).all(|s| s[1] > s[0]));
    }

    #[test]
    fn reference_bins_are_the_paper_bins_shifted_by_one() {
        let cfg = FrustumConfig::default();
        let paper = Frustum::new(&cfg, Convention::Paper).unwrap();
        let refc = Frustum::new(&cfg, Convention::Reference).unwrap();
        assert_eq!(refc.depth[0], 2.0);
        assert_eq!(refc.height[0], -2.0);
        for i in 1..paper.depth.len() {
            assert!((paper.depth[i - 1] - refc.depth[i]).abs() < 1e-5);
        }
        for j in 1..paper.height.len() {
            assert!((paper.height[j - 1] - refc.height[j]).abs() < 1e-6);
        }
    }

    #[test]
    fn validation_names_the_field() {
        let mut cfg = FrustumConfig::default();
        cfg.height.alpha = -1.0;
        let e = cfg.validate().unwrap_err();
        assert!(e.to_string().contains("frustum.height.alpha"), "{e}");
        let mut cfg = FrustumConfig::default();
        cfg.depth.step = 0.0;
        assert!(cfg.validate().unwrap_err().field.contains("depth.step"));
        let mut cfg = FrustumConfig::default();
        cfg.depth.max = f64::NAN;
        assert!(cfg.validate().unwrap_err().field.contains("depth.max"));
        let cfg = FrustumConfig {
            final_dim: [8, 1536],
            ..Default::default()
        };
        assert!(cfg.validate().unwrap_err().field.contains("final_dim[0]"));
    }

    #[test]
    fn config_round_trips_through_json() {
        let cfg = FrustumConfig::default();
        let s = serde_json::to_string(&cfg).unwrap();
        let back: FrustumConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, cfg);
        let bad = s.replace("\"downsample\"", "\"down_sample\"");
        assert!(serde_json::from_str::<FrustumConfig>(&bad).is_err());
    }
}
