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
//! * In both conventions N_D = ⌈(D_max − D₀)/step⌉ (`arange`'s count) and the pixel coordinates
//!   are `linspace(0, W − 1, fW)` × `linspace(0, H − 1, fH)` (the paper does not say; this is the
//!   reference's grid, not the cell centres `16k + 7.5`).
//!
//! So the paper's bins are the upper edges of the reference's cells, shifted by one bin.

use serde::{Deserialize, Serialize};

use crate::config::{finite, in_range, ConfigError, Convention};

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
        Ok(Frustum {
            u: linspace(0.0, (w - 1) as f64, fw, convention),
            v: linspace(0.0, (h - 1) as f64, fh, convention),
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
}

/// `n` evenly spaced values from `start` to `end`. The reference convention reproduces
/// `torch.linspace` in float32 bit for bit: step `(end − start)/(n − 1)` in f32, the first half
/// counted up from `start`, the second half down from `end`, each value one fused multiply-add
/// (checked against the fixtures' buffers).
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
        let f = Frustum::new(&FrustumConfig::default(), Convention::Paper).unwrap();
        assert_eq!((f.feat_h(), f.feat_w()), (54, 96));
        assert_eq!(f.depth.len(), 256);
        assert!((f.depth[0] - 2.4).abs() < 1e-12 && (f.depth[255] - 104.4).abs() < 1e-9);
        assert_eq!(f.height.len(), 90);
        assert!((f.height[89] - 0.0).abs() < 1e-12);
        assert!((f.u[95] - 1535.0).abs() < 1e-9 && (f.v[53] - 863.0).abs() < 1e-9);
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
