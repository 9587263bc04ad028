//! Partial-pillar pooling parity with `fixtures/voxel_pooling` (README §2): the reference's
//! integer voxel coordinates, kept mask and pooled sums, for both branches, for one camera and
//! for a batch of two samples with two cameras each (one with a non-trivial bda).
//!
//! The fixture's features are random `[B, N, bins, H, W, C]` tensors, not an outer product
//! `prob ⊗ ctx`, so they cannot be factored into the op's two inputs. The op computes
//! `out[c, vox] = Σ prob[point] · ctx[c, pixel(point)]` over any grouping of points, so the
//! general sum is the special case with one "bin" whose "pixels" are all `(bin, pixel)` pairs:
//! `prob ≡ 1`, `ctx[c, (bin, pixel)] = feat[bin, pixel, c]`, and the very same voxel index
//! array (its `(bin, pixel)` flat order is unchanged by the relabelling). The kernel, the plan
//! and the index rule under test are the production ones.

use std::sync::Arc;

use crate::common::*;
use candle_core::{DType, Device, Tensor};
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::frames::{camera_rotation, rigid, CameraCalib, Vec3};
use cobev_model::bev::partial_pillar_pooling::{LiftingPlanner, VoxelGrid};
use cobev_model::lifting::lifting_geometry::LiftingCamera;
use cobev_model::Convention;
use cobev_ops::voxel_pooling::{voxel_pooling, PoolingPlan, DROPPED};
use nalgebra::Matrix3;
use serde_json::Value;

/// The fixture's camera `[b][n]` from its design parameters (README §1: cam→ego
/// R = Rz(yaw)·Ry(pitch)·R0·Rz(roll), t = (x, y, height)), with the test-time ida of a
/// 200×120 image → 96×160 input and the sample's bda.
fn camera(meta: &Value, b: usize, n: usize) -> LiftingCamera {
    let c = &meta["cameras"][b][n];
    let deg = |k: &str| c[k].as_f64().unwrap().to_radians();
    let r = camera_rotation(deg("yaw_deg"), deg("pitch_down_deg"), deg("roll_deg"));
    let xy: Vec<f64> = serde_json::from_value(c["cam_xy"].clone()).unwrap();
    let t = Vec3::new(xy[0], xy[1], c["height"].as_f64().unwrap());
    let kv: Vec<Vec<f64>> = serde_json::from_value(meta["K"].clone()).unwrap();
    let k = Matrix3::from_fn(|i, j| kv[i][j]);
    let wh: Vec<u32> = serde_json::from_value(meta["image_wh"].clone()).unwrap();
    let calib = CameraCalib {
        k,
        cam2ego: rigid(&r, &t),
        image_size: (wh[0], wh[1]),
    };
    let ida = IdaParams::test_time((wh[0], wh[1]), [96, 160], [0.0, 0.0]);
    let bda = &c["bda"];
    let bda = BdaParams {
        rotate_deg: bda[0].as_f64().unwrap(),
        scale: bda[1].as_f64().unwrap(),
        flip_dx: bda[2].as_bool().unwrap(),
        flip_dy: bda[3].as_bool().unwrap(),
    };
    LiftingCamera::new(calib, ida.matrix(), bda.matrix()).unwrap()
}

/// Pools given per-point features `[B, N, P, C]` (P = bins·pixels) with per-view voxel indices,
/// through the production op (see the module docs).
fn pool_points(feat: &Tensor, index: Vec<Vec<Vec<u32>>>, voxels: usize) -> Tensor {
    let (b, n, p, _) = feat.dims4().unwrap();
    let plans: Vec<Arc<PoolingPlan>> = index
        .into_iter()
        .map(|views| Arc::new(PoolingPlan::new(views, 1, p, voxels).unwrap()))
        .collect();
    let prob = Tensor::ones((b, n, 1, p), feat.dtype(), feat.device()).unwrap();
    let ctx = feat.transpose(2, 3).unwrap();
    voxel_pooling(&prob, &ctx, &plans).unwrap()
}

fn check_case(case: &str) {
    let dir = format!("voxel_pooling/{case}");
    let meta = meta(&format!("{dir}/meta.json"));
    let inp = load(&format!("{dir}/inputs.safetensors"));
    let out = load(&format!("{dir}/outputs.safetensors"));
    let (fcfg, gcfg) = fixture_configs(&meta);
    let grid = VoxelGrid::new(&gcfg, Convention::Reference);
    let [nx, ny, nz] = grid.dims;
    let voxels = nx * ny * nz;
    let planner = LiftingPlanner::new(&fcfg, &gcfg, Convention::Reference, 0).unwrap();

    for branch in ["depth", "height"] {
        let geom = get(&inp, &format!("geom_xyz_{branch}"));
        let d = geom.dims();
        let (b, n, bins, fh, fw) = (d[0], d[1], d[2], d[3], d[4]);
        let per_view = bins * fh * fw;
        let g = f64s(geom);
        let coords_ref = f64s(get(&out, &format!("coords_{branch}")));
        let kept_ref = f64s(get(&out, &format!("kept_{branch}")));

        // 1. The index rule on the reference's own float32 points: every integer coordinate and
        //    every kept flag exactly.
        let mut index = vec![vec![Vec::with_capacity(per_view); n]; b];
        let mut below_lower = 0;
        for (pt, xyz) in g.chunks(3).enumerate() {
            let p = Vec3::new(xyz[0], xyz[1], xyz[2]);
            let cc = grid.cell_coords(&p).unwrap();
            let (bi, rest) = (pt / (n * per_view), pt % (n * per_view));
            assert_eq!(
                [cc[0], cc[1], cc[2], bi as i64],
                [0, 1, 2, 3].map(|a| coords_ref[pt * 4 + a] as i64),
                "{case} {branch} point {pt}: coords"
            );
            let vox = grid.voxel_of(&p);
            assert_eq!(
                vox != DROPPED,
                kept_ref[pt] == 1.0,
                "{case} {branch} point {pt}: kept"
            );
            if vox != DROPPED
                && [p.x, p.y, p.z].iter().zip([0usize, 1, 2]).any(|(v, a)| {
                    let lo = [gcfg.x_bound[0], gcfg.y_bound[0], gcfg.z_bound[0]][a];
                    *v < lo
                })
            {
                below_lower += 1;
            }
            index[bi][rest / per_view].push(vox);
        }
        let expect_below = meta["counts"][format!("kept_with_coord_below_lower_bound_{branch}")]
            .as_u64()
            .unwrap();
        assert_eq!(
            below_lower, expect_below,
            "{case} {branch}: truncation-rule points"
        );

        // 2. The pooled volume through the op.
        let feat = get(&inp, &format!("feat_{branch}"));
        let ch = feat.dim(5).unwrap();
        let feat = feat.reshape((b, n, per_view, ch)).unwrap();
        let pooled = pool_points(&feat, index.clone(), voxels)
            .reshape((b, ch, nx, ny, nz))
            .unwrap();
        let reference = get(&out, &format!("pooled_{branch}"));
        let acc64 = get(&out, &format!("pooled_{branch}_f64acc"));
        let d32 = max_abs_diff(&pooled, reference);
        let d64 = max_abs_diff(&pooled.to_dtype(DType::F64).unwrap(), acc64);
        let rel = max_rel_diff(&pooled, reference);
        assert!(
            d64 < 2e-6 && rel < 1e-4,
            "{case} {branch}: pooled differs by {d32:.2e} (f64-acc {d64:.2e})"
        );
        // In f64 the same sums agree with the float64-accumulated reference to rounding.
        let pooled64 = pool_points(&feat.to_dtype(DType::F64).unwrap(), index.clone(), voxels)
            .reshape((b, ch, nx, ny, nz))
            .unwrap();
        let d64x = max_abs_diff(&pooled64, acc64);
        assert!(
            d64x < 1e-6,
            "{case} {branch}: f64 pooling vs f64-acc {d64x:.2e}"
        );

        // 3. The same indices from our own geometry (cameras from their design parameters).
        let mut moved = 0;
        for (bi, views) in index.iter().enumerate() {
            for (vi, theirs) in views.iter().enumerate() {
                let cam = camera(&meta, bi, vi);
                let ours = match branch {
                    "depth" => planner.depth_index(&cam),
                    _ => planner.height_index(&cam),
                };
                moved += ours.iter().zip(theirs).filter(|(a, b)| a != b).count();
            }
        }
        assert!(
            moved <= 2,
            "{case} {branch}: {moved} points change voxel with our geometry"
        );
        eprintln!(
            "{case} {branch}: coords/kept exact ({} points, {below_lower} via truncation), pooled \
             max |Δ| {d32:.2e} vs f32 ref ({rel:.2e} rel), {d64:.2e} vs f64-acc; f64 op vs \
             f64-acc {d64x:.2e}; own geometry moves {moved} points",
            g.len() / 3
        );
    }
}

#[test]
fn b1n1() {
    check_case("b1n1");
}

#[test]
fn b2n2() {
    check_case("b2n2");
}

/// The module wrapper: `LiftingPlanner::pool` on softmax-like probabilities equals the
/// materialised outer product pooled with the same plans.
#[test]
fn planner_pool_equals_outer_product() {
    let meta = meta("voxel_pooling/b2n2/meta.json");
    let (fcfg, gcfg) = fixture_configs(&meta);
    let planner = LiftingPlanner::new(&fcfg, &gcfg, Convention::Paper, 8).unwrap();
    let cams: Vec<Vec<LiftingCamera>> = (0..2)
        .map(|b| (0..2).map(|n| camera(&meta, b, n)).collect())
        .collect();
    let plans: Vec<_> = cams.iter().map(|c| planner.plans(c).unwrap()).collect();
    let dev = Device::Cpu;
    let (fh, fw) = fcfg.feature_size();
    let bins = planner.frustum.depth.len();
    let logits = cobev_ops::gradcheck::seeded_randn(&[2, 2, bins, fh, fw], 1, &dev).unwrap();
    let prob = candle_nn::ops::softmax(&logits, 2).unwrap();
    let ctx = cobev_ops::gradcheck::seeded_randn(&[2, 2, 5, fh, fw], 2, &dev).unwrap();
    let depth_plans: Vec<_> = plans.iter().map(|p| p.depth.clone()).collect();
    let vol = planner.pool(&prob, &ctx, &depth_plans).unwrap();
    let [nx, ny, nz] = planner.volume_dims();
    assert_eq!(vol.dims(), &[2, 5, nx, ny, nz]);
    let naive = cobev_ops::voxel_pooling::voxel_pooling_naive(&prob, &ctx, &depth_plans)
        .unwrap()
        .reshape((2, 5, nx, ny, nz))
        .unwrap();
    assert!(max_abs_diff(&vol, &naive) < 1e-12);
    // The paper convention drops what the reference keeps below the grid's lower bounds.
    assert!(plans[0].depth.kept() > 0);
}
