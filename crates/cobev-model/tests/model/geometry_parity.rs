//! Geometry parity with the reference implementation (`fixtures/geometry`, README §1): the
//! matrices, frustums, lifted points, 27-d camera vector and per-voxel point counts, all
//! computed here from the *raw* calibration (DAIR JSON / Rope3D P2 + denorm) and the ida/bda
//! parameters, never from the fixture's own matrices.

use crate::common::*;
use candle_core::Tensor;
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::formats::{dair, rope3d};
use cobev_data::frames::{CameraCalib, Mat4};
use cobev_model::bev::partial_pillar_pooling::LiftingPlanner;
use cobev_model::lifting::lifting_geometry::{
    lift_depth, lift_height, LiftingCamera, LiftingTransform,
};
use cobev_model::Convention;
use cobev_ops::voxel_pooling::DROPPED;
use serde_json::Value;

const ROPE3D_TOKEN: &str = "148711_yz2n151d20211124air_420_1637216135_1637217683_60_obstacle";

fn planner(meta: &Value, cache: usize) -> LiftingPlanner {
    let (f, g) = fixture_configs(meta);
    LiftingPlanner::new(&f, &g, Convention::Reference, cache).unwrap()
}

/// The camera from the raw calibration files, through the project's own readers.
fn raw_calib(case: &str, meta: &Value) -> CameraCalib {
    let wh: Vec<u32> = serde_json::from_value(meta["raw"]["image_wh"].clone()).unwrap();
    if case.starts_with("rope3d") {
        let real = cobev_testkit::fixtures::fixture_path("real/rope3d-demo");
        let k = rope3d::read_k(real.join(format!("calib/{ROPE3D_TOKEN}.txt"))).unwrap();
        let ground = rope3d::read_denorm(real.join(format!("denorm/{ROPE3D_TOKEN}.txt"))).unwrap();
        CameraCalib {
            k,
            cam2ego: ground.cam2ego(),
            image_size: (wh[0], wh[1]),
        }
    } else {
        // The DAIR JSONs are stored in meta.json; write them out as the dataset has them.
        let dir = tempfile::tempdir().unwrap();
        let cj = &meta["raw"]["calib_json"];
        let ext = dir.path().join("virtuallidar_to_camera.json");
        let int = dir.path().join("camera_intrinsic.json");
        std::fs::write(&ext, cj["virtuallidar_to_camera"].to_string()).unwrap();
        std::fs::write(&int, cj["camera_intrinsic"].to_string()).unwrap();
        let e = dair::read_extrinsic(&ext).unwrap();
        let i = dair::read_intrinsic(&int).unwrap();
        CameraCalib {
            k: i.cam_k,
            cam2ego: e.cam2ego(),
            image_size: (wh[0], wh[1]),
        }
    }
}

fn camera(case: &str, meta: &Value) -> LiftingCamera {
    let ida: IdaParams = serde_json::from_value(meta["raw"]["ida_params"].clone()).unwrap();
    let bda: BdaParams = serde_json::from_value(meta["raw"]["bda_params"].clone()).unwrap();
    LiftingCamera::new(raw_calib(case, meta), ida.matrix(), bda.matrix()).unwrap()
}

fn mat4_tensor(m: &Mat4) -> Tensor {
    let v: Vec<f64> = (0..4)
        .flat_map(|r| (0..4).map(move |c| m[(r, c)]))
        .collect();
    Tensor::from_vec(v, (4, 4), &candle_core::Device::Cpu).unwrap()
}

/// |a − b| ≤ atol + 2e-7·|b| elementwise (the reference matrices are float32).
fn assert_close_f32(what: &str, ours: &Tensor, reference: &Tensor, atol: f64) -> f64 {
    let (a, b) = (f64s(ours), f64s(reference));
    assert_eq!(a.len(), b.len(), "{what}: length");
    let mut worst: f64 = 0.0;
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        let d = (x - y).abs();
        assert!(
            d <= atol + 2e-7 * y.abs(),
            "{what}[{i}]: ours {x}, reference {y}"
        );
        worst = worst.max(d);
    }
    worst
}

fn check_case(case: &str) {
    let dir = format!("geometry/{case}");
    let meta = meta(&format!("{dir}/meta.json"));
    let inp = load(&format!("{dir}/inputs.safetensors"));
    let out = load(&format!("{dir}/outputs.safetensors"));
    let cam = camera(case, &meta);
    let planner = planner(&meta, 4);

    // 1. Matrices and scalars the dataset would hand the network.
    let calib = &cam.calib;
    let s2e = assert_close_f32(
        "sensor2ego",
        &mat4_tensor(&calib.cam2ego),
        &get(&inp, "sensor2ego_mats").reshape((4, 4)).unwrap(),
        1e-6,
    );
    assert_close_f32(
        "intrin",
        &mat4_tensor(&calib.intrin4()),
        &get(&inp, "intrin_mats").reshape((4, 4)).unwrap(),
        1e-6,
    );
    assert_close_f32(
        "ida",
        &mat4_tensor(&cam.ida),
        &get(&inp, "ida_mats").reshape((4, 4)).unwrap(),
        // The reference builds the ida in float32 from crop offsets of ~800 px (rotation about
        // the crop centre): its own rounding reaches a few 1e-5 px.
        1e-4,
    );
    assert_close_f32(
        "bda",
        &mat4_tensor(&cam.bda),
        &get(&inp, "bda_mat").reshape((4, 4)).unwrap(),
        1e-6,
    );
    assert_close_f32(
        "sensor2virtual",
        &mat4_tensor(&calib.sensor2virtual()),
        &get(&inp, "sensor2virtual_mats").reshape((4, 4)).unwrap(),
        1e-6,
    );
    let h_ref = f64s(get(&inp, "reference_heights"))[0];
    // The reference derives denorm and H from its float32 matrices (errors of ~2e-6 m).
    assert!(
        (calib.height() - h_ref).abs() < 5e-6,
        "height {} vs {h_ref}",
        calib.height()
    );
    let denorm = f64s(get(&inp, "denorm"));
    let g = calib.ground().coeffs();
    for i in 0..4 {
        assert!(
            (g[i] - denorm[i]).abs() < 5e-6,
            "denorm[{i}] {} vs {}",
            g[i],
            denorm[i]
        );
    }

    // 2. Frustums: the reference's float32 buffers, bit for bit.
    let f = &planner.frustum;
    for (name, ours) in [
        ("frustum_x_coords", &f.u),
        ("frustum_y_coords", &f.v),
        ("frustum_depth_coords", &f.depth),
        ("frustum_height_coords", &f.height),
    ] {
        let r = f64s(get(&out, name));
        assert_eq!(ours.len(), r.len(), "{case} {name} length");
        for (i, (a, b)) in ours.iter().zip(&r).enumerate() {
            assert_eq!(*a as f32, *b as f32, "{case} {name}[{i}]");
        }
    }

    // 3. The 27-d camera vector.
    let mlp = f64s(get(&out, "mlp_input"));
    let ours = cam.camera_vector();
    for i in 0..27 {
        assert!(
            // ida entries carry the reference's float32 construction error (see above)
            (ours[i] - mlp[i]).abs() <= 1e-4 + 2e-7 * mlp[i].abs(),
            "{case} mlp_input[{i}]: {} vs {}",
            ours[i],
            mlp[i]
        );
    }

    // 4. Lifted points on the stored bins.
    let tg = &meta["tolerance_guidance"];
    let tf = LiftingTransform::new(&cam, Convention::Reference);
    let (fh, fw) = (f.feat_h(), f.feat_w());
    let pix = fh * fw;
    let depth_pts = lift_depth(f, &tf);
    let sel: Vec<usize> = f64s(get(&out, "depth_bin_index"))
        .iter()
        .map(|&v| v as usize)
        .collect();
    let ref_d = f64s(get(&out, "geom_xyz_depth_sel"));
    let mut max_d: f64 = 0.0;
    for (s, &bin) in sel.iter().enumerate() {
        for p in 0..pix {
            let ours = depth_pts[bin * pix + p];
            for a in 0..3 {
                max_d = max_d.max((ours[a] - ref_d[(s * pix + p) * 3 + a]).abs());
            }
        }
    }
    let guide_d = tg["geom_xyz_depth"]["max_abs"].as_f64().unwrap();
    // Our inputs are the raw float64 calibration, the reference's its float32 matrices: allow
    // the guidance (f32 vs f64 arithmetic) twice plus the f32 rounding of the inputs at 125 m.
    let tol_d = 2.0 * guide_d + 2e-5;
    assert!(
        max_d <= tol_d,
        "{case}: depth points max error {max_d:.3e} > {tol_d:.3e}"
    );

    let height_pts = lift_height(f, &tf);
    let sel: Vec<usize> = f64s(get(&out, "height_bin_index"))
        .iter()
        .map(|&v| v as usize)
        .collect();
    let ref_h = f64s(get(&out, "geom_xyz_height_sel"));
    let ray_y = f64s(get(&out, "height_ray_y_at_depth10"));
    let (mut max_h, mut max_h_rel, mut masked): (f64, f64, usize) = (0.0, 0.0, 0);
    for (s, &bin) in sel.iter().enumerate() {
        for p in 0..pix {
            let ours = height_pts[bin * pix + p];
            let r = [0, 1, 2].map(|a| ref_h[(s * pix + p) * 3 + a]);
            // Our ray, at the reference depth 10, equals the fixture's guidance value.
            let y10 = 10.0 * tf.virtual_ray(f.u[p % fw], f.v[p / fw]).y;
            assert!(
                (y10 - ray_y[p]).abs() < 1e-4,
                "{case} ray y at pixel {p}: {y10} vs {}",
                ray_y[p]
            );
            if ray_y[p].abs() < 1e-2 {
                masked += 1; // near-horizon ray: f32 vs f64 differ arbitrarily (README §1)
                continue;
            }
            let norm = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
            for a in 0..3 {
                let d = (ours[a] - r[a]).abs();
                if norm <= 200.0 {
                    max_h = max_h.max(d);
                } else {
                    max_h_rel = max_h_rel.max(d / norm);
                }
            }
        }
    }
    let guide_h = tg["geom_xyz_height"]["max_abs_points_within_200m"]
        .as_f64()
        .unwrap();
    let tol_h = 2.0 * guide_h + 5e-5;
    assert!(
        max_h <= tol_h,
        "{case}: height points (≤ 200 m) max error {max_h:.3e} > {tol_h:.3e}"
    );
    assert!(
        max_h_rel <= 2e-2,
        "{case}: height points (> 200 m) max rel error {max_h_rel:.3e}"
    );

    // 5. Voxelisation of all points: lower bound, counts per voxel and per bin.
    let lower = f64s(get(&out, "voxel_lower"));
    let ours_lower = planner.grid.reference_lower();
    for a in 0..3 {
        assert_eq!(ours_lower[a], lower[a] as f32, "{case} voxel_lower[{a}]");
    }
    let num: Vec<usize> = f64s(get(&out, "voxel_num"))
        .iter()
        .map(|&v| v as usize)
        .collect();
    assert_eq!(planner.volume_dims().to_vec(), num);
    let plans = planner.plans(std::slice::from_ref(&cam)).unwrap();
    let allowed = meta["tolerance_guidance"]["points_changing_voxel_f32_vs_f64"].clone();
    let mut report = Vec::new();
    for (branch, plan, bins) in [
        ("depth", &plans.depth, f.depth.len()),
        ("height", &plans.height, f.height.len()),
    ] {
        let counts_ref = f64s(get(&out, &format!("voxel_count_{branch}")));
        let counts: Vec<u32> = plan.voxel_counts();
        let moved: f64 = counts
            .iter()
            .zip(&counts_ref)
            .map(|(&a, &b)| (a as f64 - b).abs())
            .sum();
        let per_bin_ref = f64s(get(&out, &format!("kept_per_bin_{branch}")));
        let idx = plan.voxel_index(0);
        let per_bin: Vec<usize> = (0..bins)
            .map(|b| {
                idx[b * pix..(b + 1) * pix]
                    .iter()
                    .filter(|&&v| v != DROPPED)
                    .count()
            })
            .collect();
        let bin_diff: f64 = per_bin
            .iter()
            .zip(&per_bin_ref)
            .map(|(&a, &b)| (a as f64 - b).abs())
            .sum();
        let kept_ref = meta["derived"][format!("kept_points_{branch}")]
            .as_u64()
            .unwrap() as usize;
        // A point that changes voxel changes two counts by one. The fixture's own f32 → f64
        // change is `allowed`; ours starts from float64 calibration, so allow the README's
        // documented range (0–26 points per case) on top.
        let budget = allowed[branch].as_f64().unwrap() + 26.0;
        assert!(
            moved <= 2.0 * budget,
            "{case} {branch}: per-voxel counts differ by {moved} (budget {budget} points)"
        );
        assert!(
            bin_diff <= budget,
            "{case} {branch}: kept-per-bin differs by {bin_diff}"
        );
        report.push(format!(
            "{branch}: kept {} (ref {kept_ref}), Σ|Δcount| {moved}, Σ|Δkept/bin| {bin_diff}",
            plan.kept()
        ));
    }
    eprintln!(
        "{case}: sensor2ego max err {s2e:.2e}; depth pts max err {max_d:.3e} m (tol {tol_d:.1e}); \
         height pts max err {max_h:.3e} m within 200 m (tol {tol_h:.1e}), {max_h_rel:.2e} rel beyond, \
         {masked} near-horizon pts masked; {}",
        report.join("; ")
    );
}

#[test]
fn rope3d_demo() {
    check_case("rope3d_demo");
}

#[test]
fn dair_like() {
    check_case("dair_like");
}

#[test]
fn dair_like_aug() {
    check_case("dair_like_aug");
}

#[test]
fn dair_like_aug_noflip() {
    check_case("dair_like_aug_noflip");
}

/// The plans are cached per camera set: a second request returns the same index.
#[test]
fn plans_are_cached_per_camera() {
    let meta = meta("geometry/dair_like/meta.json");
    let cam = camera("dair_like", &meta);
    let planner = planner(&meta, 1);
    let a = planner.plans(std::slice::from_ref(&cam)).unwrap();
    let b = planner.plans(std::slice::from_ref(&cam)).unwrap();
    assert!(std::sync::Arc::ptr_eq(&a.depth, &b.depth));
    assert_eq!(planner.cached(), 1);
    let mut other = cam.clone();
    other.bda = BdaParams {
        rotate_deg: 1.0,
        ..Default::default()
    }
    .matrix();
    let c = planner.plans(&[other]).unwrap();
    assert!(!std::sync::Arc::ptr_eq(&a.depth, &c.depth));
    assert_eq!(planner.cached(), 1, "capacity 1 evicts the first camera");
}
