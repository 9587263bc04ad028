//! Dense depth and height supervision of the lifting (BEVDepth's depth loss, extended to the
//! height branch). The paper trains CoBEV without it (its lifting learns only through the
//! voxel pooling); its "point-cloud supervision" ablation row and a CPU budget both want it.
//! Off unless `loss.depth_weight` / `loss.height_weight` > 0.
//!
//! **Targets** ([`LiftTargets::build`]): points with known 3D positions (LiDAR returns or an
//! unprojected dense depth map, ego frame, `Sample::depth_points`) are moved into the camera,
//! projected with K and moved by the sample's ida exactly as `IdaParams::apply_image` moves the
//! image. Each point inside the augmented image belongs to the feature cell whose frustum ray
//! (`Frustum::u`, `Frustum::v`) is nearest. Per cell the **nearest point** (smallest camera
//! depth, as BEVDepth's `get_downsampled_gt_depth`) gives
//! * the depth target: the depth bin nearest its camera depth, and
//! * the height target: the height bin nearest its height above the ground plane the height
//!   branch lifts onto (`calib.ground()`),
//!
//! each only if the value lies in the bins' range widened by half a bin at both ends (cells
//! outside get no target). The bda does not enter: both branches lift at pre-bda camera depth
//! and pre-bda height, and the bda moves the lifted points afterwards.
//!
//! **Loss** ([`bin_bce_loss`]): binary cross-entropy between the softmax distribution over the
//! bins and the one-hot target, summed over the bins, averaged over the cells that have a
//! target (BEVDepth's `get_depth_loss`), times the weight.

use candle_core::{bail, Result, Tensor};
use cobev_data::frames::{transform_point, Vec3};

use crate::lifting::frustum::{Frustum, FrustumConfig};
use crate::lifting::lifting_geometry::LiftingCamera;

/// No target in this cell.
pub const NO_TARGET: i32 = -1;
/// The clamp of the probabilities inside the logarithms.
const PROB_EPS: f64 = 1e-6;

/// Per-cell bin targets of a batch, row-major `[B, fH, fW]`, [`NO_TARGET`] where none.
#[derive(Debug, Clone, PartialEq)]
pub struct LiftTargets {
    pub batch: usize,
    pub feat_h: usize,
    pub feat_w: usize,
    pub depth_bins: Vec<i32>,
    pub height_bins: Vec<i32>,
}

/// The index of the bin value nearest `x`, if `x` lies within half a bin (the first or last
/// gap) of the configured `range` (min, max) or of the first or last value. (The paper's bins
/// are the upper edges of the cells, so its first height bin sits above the range's minimum:
/// the ground, at the minimum, belongs to it, rounding and sensor noise included.)
pub fn nearest_bin(values: &[f64], x: f64, range: (f64, f64)) -> Option<usize> {
    let n = values.len();
    if n == 0 || !x.is_finite() {
        return None;
    }
    let half_gap = |i: usize, j: usize| (values[j] - values[i]).abs() / 2.0;
    let (lo_pad, hi_pad) = if n == 1 {
        (0.5, 0.5)
    } else {
        (half_gap(0, 1), half_gap(n - 2, n - 1))
    };
    let lo = (values[0] - lo_pad).min(range.0 - lo_pad);
    let hi = (values[n - 1] + hi_pad).max(range.1 + hi_pad);
    if x < lo || x > hi {
        return None;
    }
    // Bin values are increasing: binary search, then the nearer neighbour.
    let i = values.partition_point(|&v| v < x);
    Some(match i {
        0 => 0,
        i if i >= n => n - 1,
        i if (x - values[i - 1]) <= (values[i] - x) => i - 1,
        i => i,
    })
}

/// The feature cell (row, column) whose frustum ray is nearest the pixel where camera-frame
/// point `pc` lands in the network input (projected with K, moved by the camera's ida);
/// `None` behind the camera or outside the input ([`Frustum::nearest_ray`]).
pub fn frustum_cell(
    pc: &Vec3,
    cam: &LiftingCamera,
    frustum: &Frustum,
    final_dim: [usize; 2],
) -> Option<(usize, usize)> {
    if pc.z <= 1e-3 {
        return None;
    }
    let q = cam.calib.k * pc;
    let (u, v) = (q.x / q.z, q.y / q.z);
    let ida = &cam.ida;
    let ua = ida[(0, 0)] * u + ida[(0, 1)] * v + ida[(0, 3)];
    let va = ida[(1, 0)] * u + ida[(1, 1)] * v + ida[(1, 3)];
    let (h, w) = (final_dim[0] as f64, final_dim[1] as f64);
    if !(ua >= -0.5 && ua < w - 0.5 && va >= -0.5 && va < h - 0.5) {
        return None;
    }
    Some(frustum.nearest_ray(ua, va))
}

/// The nearest point of every cell of one camera: (camera depth, height above ground) per cell.
pub fn nearest_points(
    points: &[[f32; 3]],
    cam: &LiftingCamera,
    frustum: &Frustum,
    final_dim: [usize; 2],
) -> Vec<Option<(f64, f64)>> {
    let fw = frustum.feat_w();
    let mut best: Vec<Option<(f64, f64)>> = vec![None; frustum.pixels()];
    let e2c = cam.calib.ego2cam();
    let ground = cam.calib.ground();
    for p in points {
        let pc = transform_point(&e2c, &Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        let Some((row, col)) = frustum_cell(&pc, cam, frustum, final_dim) else {
            continue;
        };
        let cell = &mut best[row * fw + col];
        if cell.is_none_or(|(d, _)| pc.z < d) {
            *cell = Some((pc.z, ground.signed_distance(&pc)));
        }
    }
    best
}

impl LiftTargets {
    /// The targets of a batch: `points[b]` are sample b's depth points (ego frame, `None` = no
    /// targets for that sample), `cams[b]` its camera with ida and bda.
    pub fn build(
        points: &[Option<&[[f32; 3]]>],
        cams: &[LiftingCamera],
        frustum: &Frustum,
        cfg: &FrustumConfig,
    ) -> Result<Self> {
        let final_dim = cfg.final_dim;
        let depth_range = (cfg.depth.min, cfg.depth.max);
        let height_range = (cfg.height.min, cfg.height.max);
        if points.len() != cams.len() {
            bail!(
                "lift targets: {} point sets for {} cameras",
                points.len(),
                cams.len()
            );
        }
        let (fh, fw) = (frustum.feat_h(), frustum.feat_w());
        let n = cams.len() * fh * fw;
        let mut depth_bins = vec![NO_TARGET; n];
        let mut height_bins = vec![NO_TARGET; n];
        for (b, (pts, cam)) in points.iter().zip(cams).enumerate() {
            let Some(pts) = pts else { continue };
            for (i, c) in nearest_points(pts, cam, frustum, final_dim)
                .into_iter()
                .enumerate()
            {
                let Some((d, hgt)) = c else { continue };
                let at = b * fh * fw + i;
                if let Some(k) = nearest_bin(&frustum.depth, d, depth_range) {
                    depth_bins[at] = k as i32;
                }
                if let Some(k) = nearest_bin(&frustum.height, hgt, height_range) {
                    height_bins[at] = k as i32;
                }
            }
        }
        Ok(LiftTargets {
            batch: cams.len(),
            feat_h: fh,
            feat_w: fw,
            depth_bins,
            height_bins,
        })
    }

    /// Cells with a depth target and with a height target.
    pub fn counts(&self) -> (usize, usize) {
        let c = |v: &[i32]| v.iter().filter(|&&k| k != NO_TARGET).count();
        (c(&self.depth_bins), c(&self.height_bins))
    }
}

/// BEVDepth's depth loss on one branch: `prob` [B, N, fH, fW] (softmax over dim 1), `bins` the
/// per-cell targets `[B, fH, fW]` row-major. Σ over target cells and bins of the binary
/// cross-entropy with the one-hot target, / max(1, #cells), × `weight`. 0 when no cell has a
/// target.
pub fn bin_bce_loss(prob: &Tensor, bins: &[i32], weight: f64) -> Result<Tensor> {
    let (b, n, h, w) = prob.dims4()?;
    if bins.len() != b * h * w {
        bail!(
            "lifting supervision: {} cell targets for probabilities {:?}",
            bins.len(),
            prob.dims()
        );
    }
    let dev = prob.device();
    let mut rows = Vec::new();
    let mut onehot = Vec::new();
    for (i, &k) in bins.iter().enumerate() {
        if k == NO_TARGET {
            continue;
        }
        if k < 0 || k as usize >= n {
            bail!("lifting supervision: bin {k} outside 0..{n}");
        }
        rows.push(i as u32);
        let mut t = vec![0f32; n];
        t[k as usize] = 1.0;
        onehot.extend(t);
    }
    if rows.is_empty() {
        return Tensor::zeros((), prob.dtype(), dev);
    }
    let m = rows.len();
    let flat = prob.permute((0, 2, 3, 1))?.reshape((b * h * w, n))?;
    let p = flat
        .index_select(&Tensor::new(rows, dev)?, 0)?
        .clamp(PROB_EPS, 1.0 - PROB_EPS)?;
    let t = Tensor::from_vec(onehot, (m, n), dev)?.to_dtype(prob.dtype())?;
    let pos = (&t * p.log()?)?;
    let neg = (t.affine(-1.0, 1.0)? * p.affine(-1.0, 1.0)?.log()?)?;
    (pos + neg)?.sum_all()?.affine(-weight / m as f64, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use cobev_ops::gradcheck::{check_gradients, seeded_randn, GradCheckConfig};

    #[test]
    fn nearest_bin_picks_the_nearer_value_and_rejects_far_values() {
        let v = [1.0, 2.0, 4.0];
        let r = (1.0, 4.0);
        assert_eq!(nearest_bin(&v, 0.5, r), Some(0));
        assert_eq!(nearest_bin(&v, 0.49, r), None);
        assert_eq!(nearest_bin(&v, 1.49, r), Some(0));
        assert_eq!(nearest_bin(&v, 1.51, r), Some(1));
        assert_eq!(nearest_bin(&v, 3.1, r), Some(2));
        assert_eq!(nearest_bin(&v, 5.0, r), Some(2));
        assert_eq!(nearest_bin(&v, 5.01, r), None);
        assert_eq!(nearest_bin(&v, f64::NAN, r), None);
        // The configured range widens the first bin (the ground below the paper's first bin).
        assert_eq!(nearest_bin(&v, 0.0, (0.0, 4.0)), Some(0));
        assert_eq!(nearest_bin(&v, -0.5, (0.0, 4.0)), Some(0));
        assert_eq!(nearest_bin(&v, -0.51, (0.0, 4.0)), None);
    }

    #[test]
    fn bce_matches_its_definition_and_ignores_cells_without_target() {
        let dev = Device::Cpu;
        let logits = seeded_randn(&[2, 3, 1, 2], 5, &dev).unwrap();
        let p = candle_nn::ops::softmax(&logits, 1).unwrap();
        let bins = [2, NO_TARGET, 0, 1];
        let l = bin_bce_loss(&p, &bins, 3.0)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let flat: Vec<f64> = p
            .permute((0, 2, 3, 1))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let mut want = 0.0;
        let mut cells = 0.0;
        for (cell, &k) in bins.iter().enumerate() {
            if k == NO_TARGET {
                continue;
            }
            cells += 1.0;
            for j in 0..3 {
                let q = flat[cell * 3 + j];
                want -= if j == k as usize {
                    q.ln()
                } else {
                    (1.0 - q).ln()
                };
            }
        }
        want *= 3.0 / cells;
        assert!((l - want).abs() < 1e-12, "{l} vs {want}");
        let none = bin_bce_loss(&p, &[NO_TARGET; 4], 3.0).unwrap();
        assert_eq!(none.to_scalar::<f64>().unwrap(), 0.0);
        assert!(bin_bce_loss(&p, &[0; 3], 1.0).is_err());
        assert!(bin_bce_loss(&p, &[0, 0, 0, 3], 1.0).is_err());
    }

    #[test]
    fn bce_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let logits = seeded_randn(&[2, 4, 2, 3], 9, &dev).unwrap();
        assert_eq!(logits.dtype(), DType::F64);
        let bins = [0, 3, NO_TARGET, 1, 2, 2, NO_TARGET, 0, 1, 3, 3, NO_TARGET];
        check_gradients(
            |x| {
                let p = candle_nn::ops::softmax(&x[0], 1)?;
                bin_bce_loss(&p, &bins, 1.5)
            },
            &[logits],
            &GradCheckConfig::default(),
        )
        .unwrap();
    }
}
