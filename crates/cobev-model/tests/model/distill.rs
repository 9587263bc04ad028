//! BEV feature distillation (paper §III-D): the Gaussian foreground mask, the distill adapter,
//! the three losses (zero when the student matches the teacher, f64 finite-difference gradients)
//! and the LiDAR branch (voxelisation on the detector's grid, encoder gradients).

use crate::module_gradcheck::{assert_all_touched, check_module};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::frames::{EgoBox, Vec3};
use cobev_model::config::{DetectorConfig, GridConfig};
use cobev_model::distillation::bev_distillation::{
    decode_row, decoded_bev_iou, distillation_loss, foreground_mask, masked_mse,
    quality_focal_loss, response_loss, smooth_l1, BevLevels, DistillAdapter, DistillConfig,
    DistillInputs,
};
use cobev_model::distillation::lidar_branch::{
    LidarBranchConfig, LidarEncoder, LidarVoxelizer, VOXEL_FEATURES,
};
use cobev_model::head::centerpoint_head::{HeadOutput, TaskOutput};
use cobev_model::head::decode::{decode_task, DecodeSpec};
use cobev_model::head::losses::detection_loss;
use cobev_model::head::targets::{box_code, build_targets, GtObject, TargetSpec, Targets};
use cobev_model::Convention;
use cobev_ops::gradcheck::{check_gradients, seeded_randn, seeded_uniform, GradCheckConfig};

/// A 25.6 m × 25.6 m grid of 0.8 m cells (32 × 32), two head tasks.
fn small_cfg() -> DetectorConfig {
    let mut c = DetectorConfig::default();
    c.grid.x_bound = [0.0, 25.6, 0.8];
    c.grid.y_bound = [-12.8, 12.8, 0.8];
    c.head.tasks = vec![
        vec!["car".into()],
        vec!["pedestrian".into(), "bicycle".into()],
    ];
    c.head.velocity = false;
    c.loss.code_weights.truncate(8);
    c.decode.nms_min_radius = vec![4.0, 0.175];
    c.validate().unwrap();
    c
}

fn obj(x: f64, y: f64, l: f64, w: f64, yaw: f64, label: usize) -> GtObject {
    GtObject {
        ego_box: EgoBox {
            center: Vec3::new(x, y, 0.8),
            l,
            w,
            h: 1.6,
            yaw,
        },
        label,
        velocity: [0.0, 0.0],
    }
}

fn objects() -> Vec<Vec<GtObject>> {
    vec![
        vec![
            obj(10.3, 2.1, 4.5, 1.9, 0.3, 0),
            obj(6.1, -3.3, 0.6, 0.6, 0.0, 1),
        ],
        vec![
            obj(20.2, -6.5, 4.0, 1.8, -1.1, 0),
            obj(12.0, 5.0, 1.8, 0.6, 0.7, 2),
            obj(13.1, 5.4, 0.7, 0.6, 2.0, 1),
        ],
    ]
}

fn cell_of(cfg: &DetectorConfig, x: f64, y: f64) -> (usize, usize) {
    let (x0, y0, cell) = cfg.bev_origin_and_cell();
    (((x - x0) / cell) as usize, ((y - y0) / cell) as usize)
}

fn f64s(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

// ---------------------------------------------------------------------------------------------
// Mask
// ---------------------------------------------------------------------------------------------

#[test]
fn gaussian_mask_peaks_at_box_centres() {
    let cfg = small_cfg();
    let spec = TargetSpec::from_config(&cfg);
    let dc = DistillConfig::default();
    let gts = objects();
    let m = foreground_mask(&spec, &gts, &dc, DType::F32, &Device::Cpu).unwrap();
    let (ny, nx) = cfg.bev_size();
    assert_eq!(m.dims(), [2, 1, ny, nx]);
    let v = f64s(&m);
    let at = |b: usize, col: usize, row: usize| v[(b * ny + row) * nx + col];
    for (b, objs) in gts.iter().enumerate() {
        for o in objs {
            let (col, row) = cell_of(&cfg, o.ego_box.center.x, o.ego_box.center.y);
            assert_eq!(
                at(b, col, row),
                1.0,
                "sample {b} box at {:?}",
                o.ego_box.center
            );
            // Strictly lower one cell away (unless that is another box's centre).
            for (dc_, dr) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
                let (c2, r2) = ((col as i64 + dc_) as usize, (row as i64 + dr) as usize);
                let other = objs
                    .iter()
                    .any(|q| cell_of(&cfg, q.ego_box.center.x, q.ego_box.center.y) == (c2, r2));
                if !other {
                    assert!(at(b, c2, r2) < 1.0 && at(b, c2, r2) > 0.0);
                }
            }
        }
    }
    // Exactly the box centres are 1; far from every box the mask is 0.
    let ones = v.iter().filter(|&&x| x == 1.0).count();
    assert_eq!(ones, 5);
    assert_eq!(at(0, 31, 31), 0.0);
    assert!(v.iter().all(|&x| (0.0..=1.0).contains(&x)));
    // Max-combined, not summed: the two close boxes of sample 1 overlap without exceeding 1,
    // and between them the mask is the larger of the two Gaussians.
    let single = |o: GtObject| {
        f64s(&foreground_mask(&spec, &[vec![o]], &dc, DType::F32, &Device::Cpu).unwrap())
    };
    let a = single(gts[1][1]);
    let c = single(gts[1][2]);
    let both = f64s(
        &foreground_mask(
            &spec,
            &[vec![gts[1][1], gts[1][2]]],
            &dc,
            DType::F32,
            &Device::Cpu,
        )
        .unwrap(),
    );
    for i in 0..both.len() {
        assert_eq!(both[i], a[i].max(c[i]));
    }
    assert!((0..both.len()).any(|i| a[i] > 0.0 && c[i] > 0.0));
}

#[test]
fn mask_radius_follows_the_config() {
    let cfg = small_cfg();
    let spec = TargetSpec::from_config(&cfg);
    let count = |r: usize| {
        let dc = DistillConfig {
            mask_min_radius: r,
            ..Default::default()
        };
        let m = foreground_mask(
            &spec,
            &[vec![obj(10.0, 0.0, 0.5, 0.5, 0.0, 1)]],
            &dc,
            DType::F64,
            &Device::Cpu,
        )
        .unwrap();
        f64s(&m).iter().filter(|&&v| v > 0.0).count()
    };
    // A pedestrian-sized box: the radius is the minimum, a (2r + 1)² square minus the corners
    // the Gaussian's ε cut removes (none at these radii).
    assert_eq!(count(1), 9);
    assert_eq!(count(2), 25);
    assert_eq!(count(4), 81);
}

// ---------------------------------------------------------------------------------------------
// Adapter
// ---------------------------------------------------------------------------------------------

#[test]
fn adapter_shapes_names_and_identity_init() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let a = DistillAdapter::new(6, vb.pp("distill_adapter")).unwrap();
    let mut names: Vec<(String, Vec<usize>)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().dims().to_vec()))
        .collect();
    names.sort();
    let want: Vec<(String, Vec<usize>)> = [0, 2, 4]
        .iter()
        .flat_map(|i| {
            [
                (format!("distill_adapter.{i}.bias"), vec![6]),
                (format!("distill_adapter.{i}.weight"), vec![6, 6, 3, 3]),
            ]
        })
        .collect();
    assert_eq!(names, want);
    assert_eq!(
        cobev_model::nn::CountParams::num_params(&a),
        3 * (6 * 6 * 9 + 6)
    );

    let x = seeded_uniform(&[2, 6, 5, 7], 0.0, 2.0, 3, &dev)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let y = a.forward(&x).unwrap();
    assert_eq!(y.dims(), [2, 6, 5, 7]);
    // Random init: not the identity.
    assert!(
        (&y - &x)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            > 0.1
    );
    DistillAdapter::init_identity(&vm, "distill_adapter").unwrap();
    // The same module sees the new values (the conv holds the variable's storage).
    let y = a.forward(&x).unwrap();
    assert_eq!(f64s(&y), f64s(&x));
}

#[test]
fn adapter_gradients_match_finite_differences() {
    let x = seeded_randn(&[2, 3, 4, 5], 11, &Device::Cpu).unwrap();
    let (rep, names) = check_module(
        &|vb| DistillAdapter::new(3, vb),
        &|m, x| m.forward(x),
        x,
        40,
        5,
    );
    assert_eq!(names.len(), 7);
    assert_all_touched(&rep, &names);
}

// ---------------------------------------------------------------------------------------------
// Feature losses
// ---------------------------------------------------------------------------------------------

fn mask_f64(cfg: &DetectorConfig) -> Tensor {
    foreground_mask(
        &TargetSpec::from_config(cfg),
        &objects(),
        &DistillConfig::default(),
        DType::F64,
        &Device::Cpu,
    )
    .unwrap()
}

#[test]
fn masked_mse_value_and_zero_at_equality() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let mask = mask_f64(&cfg);
    let s = seeded_randn(&[2, 4, 32, 32], 1, &dev).unwrap();
    let t = seeded_randn(&[2, 4, 32, 32], 2, &dev).unwrap();
    let l = masked_mse(&s, &t, &mask)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    let (sv, tv, mv) = (f64s(&s), f64s(&t), f64s(&mask));
    let mut num = 0.0;
    for b in 0..2 {
        for c in 0..4 {
            for p in 0..1024 {
                let i = (b * 4 + c) * 1024 + p;
                num += mv[b * 1024 + p] * (tv[i] - sv[i]).powi(2);
            }
        }
    }
    let want = num / (4.0 * mv.iter().sum::<f64>());
    assert!((l - want).abs() < 1e-12 * want, "{l} vs {want}");
    assert_eq!(
        masked_mse(&s, &s, &mask)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap(),
        0.0
    );
    // Only the foreground counts: changing the teacher where M = 0 changes nothing.
    let zero = mask.eq(0.0).unwrap().to_dtype(DType::F64).unwrap();
    let t2 = (&t
        + zero
            .broadcast_mul(&seeded_randn(&[2, 4, 32, 32], 9, &dev).unwrap())
            .unwrap())
    .unwrap();
    let l2 = masked_mse(&s, &t2, &mask)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert_eq!(l, l2);
    // No boxes: zero, not NaN.
    let empty = mask.zeros_like().unwrap();
    assert_eq!(
        masked_mse(&s, &t, &empty)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap(),
        0.0
    );
}

#[test]
fn masked_mse_gradients_reach_the_student_only() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let mask = mask_f64(&cfg);
    let s = seeded_randn(&[2, 2, 32, 32], 4, &dev).unwrap();
    let t = seeded_randn(&[2, 2, 32, 32], 5, &dev).unwrap();
    let gc = GradCheckConfig {
        max_elems_per_input: Some(200),
        ..Default::default()
    };
    let rep = check_gradients(
        |x| masked_mse(&x[0], &t, &mask),
        std::slice::from_ref(&s),
        &gc,
    )
    .unwrap();
    assert!(rep.inputs[0].max_abs_grad > 0.0);
    // The teacher is detached inside the loss.
    let sv = candle_core::Var::from_tensor(&s).unwrap();
    let tv = candle_core::Var::from_tensor(&t).unwrap();
    let g = masked_mse(sv.as_tensor(), tv.as_tensor(), &mask)
        .unwrap()
        .backward()
        .unwrap();
    assert!(g.get(sv.as_tensor()).is_some());
    assert!(g.get(tv.as_tensor()).is_none());
}

// ---------------------------------------------------------------------------------------------
// Response loss
// ---------------------------------------------------------------------------------------------

fn random_head(targets: &Targets, cfg: &DetectorConfig, seed: u64, dtype: DType) -> HeadOutput {
    let dev = Device::Cpu;
    let (b, h, w) = (targets.batch, targets.map_h, targets.map_w);
    let r = |c: usize, k: u64, scale: f64| {
        (seeded_randn(&[b, c, h, w], seed * 100 + k, &dev).unwrap() * scale)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    };
    let tasks = cfg
        .head
        .tasks
        .iter()
        .enumerate()
        .map(|(t, classes)| {
            let k = 10 * t as u64;
            TaskOutput {
                reg: r(2, k, 0.3).affine(1.0, 0.5).unwrap(),
                height: r(1, k + 1, 0.3).affine(1.0, 0.8).unwrap(),
                dim: r(3, k + 2, 0.3),
                rot: r(2, k + 3, 1.0),
                vel: None,
                heatmap: r(classes.len(), k + 4, 2.0),
            }
        })
        .collect();
    HeadOutput { tasks }
}

/// A teacher whose regression maps are exactly the ground truth at every positive location.
fn oracle_head(targets: &Targets, cfg: &DetectorConfig) -> HeadOutput {
    let mut out = random_head(targets, cfg, 7, DType::F64);
    let (h, w) = (targets.map_h, targets.map_w);
    for (o, t) in out.tasks.iter_mut().zip(&targets.tasks) {
        let mut maps = f64s(&o.box_maps().unwrap());
        let code = targets.code_size;
        for (slot, &used) in t.mask.iter().enumerate() {
            if used == 0 {
                continue;
            }
            let b = slot / targets.max_objs;
            for c in 0..code {
                maps[((b * code + c) * h * w) + t.ind[slot] as usize] =
                    t.anno_box[slot * code + c] as f64;
            }
        }
        let m = Tensor::from_vec(maps, (targets.batch, code, h, w), &Device::Cpu).unwrap();
        o.reg = m.narrow(1, 0, 2).unwrap();
        o.height = m.narrow(1, 2, 1).unwrap();
        o.dim = m.narrow(1, 3, 3).unwrap();
        o.rot = m.narrow(1, 6, 2).unwrap();
    }
    out
}

#[test]
fn iou_weight_is_one_for_a_perfect_teacher_and_drops_with_its_error() {
    let cfg = small_cfg();
    let spec = TargetSpec::from_config(&cfg);
    let targets = build_targets(&spec, &objects());
    let teacher = oracle_head(&targets, &cfg);
    let student = random_head(&targets, &cfg, 3, DType::F64);
    let dc = DistillConfig::default();
    let r = response_loss(&student, &teacher, &targets, &spec, &cfg.loss, &dc).unwrap();
    assert_eq!(r.iou_weights.len(), 2);
    assert_eq!(r.iou_weights[0].len(), 2); // two cars
    assert_eq!(r.iou_weights[1].len(), 3);
    for s in r.iou_weights.iter().flatten() {
        // f32 rounding of the encoded target only.
        assert!((s - 1.0).abs() < 1e-5, "{s}");
    }
    // A teacher box shifted by half its length along its heading overlaps 1/3.
    let b = [5.0f32, 1.0, 0.8, 4.0, 2.0, 1.5, 0.4];
    let mut shifted = b;
    shifted[0] += 2.0 * 0.4f32.cos();
    shifted[1] += 2.0 * 0.4f32.sin();
    let iou = decoded_bev_iou(&b, &shifted, &spec);
    assert!((iou - 1.0 / 3.0).abs() < 1e-5, "{iou}");
    // Rotated by 90° about its centre: a 4 × 2 box keeps a 2 × 2 overlap → 4 / 12.
    let mut turned = b;
    turned[6] += std::f32::consts::FRAC_PI_2;
    assert!((decoded_bev_iou(&b, &turned, &spec) - 1.0 / 3.0).abs() < 1e-5);
    // A random teacher gets small weights.
    let random = random_head(&targets, &cfg, 8, DType::F64);
    let r = response_loss(&student, &random, &targets, &spec, &cfg.loss, &dc).unwrap();
    assert!(r.iou_weights.iter().flatten().all(|s| *s < 0.9));
}

#[test]
fn response_loss_is_zero_when_the_student_equals_the_teacher() {
    let cfg = small_cfg();
    let spec = TargetSpec::from_config(&cfg);
    let targets = build_targets(&spec, &objects());
    let teacher = oracle_head(&targets, &cfg);
    let dc = DistillConfig::default();
    let r = response_loss(&teacher, &teacher, &targets, &spec, &cfg.loss, &dc).unwrap();
    assert_eq!(r.total.to_scalar::<f64>().unwrap(), 0.0);
    let other = random_head(&targets, &cfg, 3, DType::F64);
    let r = response_loss(&other, &teacher, &targets, &spec, &cfg.loss, &dc).unwrap();
    assert!(r.total.to_scalar::<f64>().unwrap() > 0.01);
}

#[test]
fn response_loss_matches_a_direct_transcription() {
    let cfg = small_cfg();
    let spec = TargetSpec::from_config(&cfg);
    let targets = build_targets(&spec, &objects());
    let teacher = oracle_head(&targets, &cfg);
    // Perturb the teacher's boxes so that s < 1 somewhere.
    let mut teacher = teacher;
    teacher.tasks[0].reg = teacher.tasks[0].reg.affine(1.0, 0.3).unwrap();
    let student = random_head(&targets, &cfg, 3, DType::F64);
    let dc = DistillConfig {
        smooth_l1_beta: 0.5,
        ..Default::default()
    };
    let r = response_loss(&student, &teacher, &targets, &spec, &cfg.loss, &dc).unwrap();
    let (h, w) = (targets.map_h, targets.map_w);
    let mut want = 0.0;
    for (t, tt) in targets.tasks.iter().enumerate() {
        let (sb, tb) = (
            f64s(&student.tasks[t].box_maps().unwrap()),
            f64s(&teacher.tasks[t].box_maps().unwrap()),
        );
        let (sh, th) = (
            f64s(&student.tasks[t].heatmap),
            f64s(&teacher.tasks[t].heatmap),
        );
        let code = targets.code_size;
        let n_cls = tt.num_classes;
        let mut sum = 0.0;
        let mut n = 0;
        for (slot, &used) in tt.mask.iter().enumerate() {
            if used == 0 {
                continue;
            }
            n += 1;
            let b = slot / targets.max_objs;
            let cell = tt.ind[slot] as usize;
            let trow: Vec<f32> = (0..code)
                .map(|c| tb[(b * code + c) * h * w + cell] as f32)
                .collect();
            let grow = &tt.anno_box[slot * code..(slot + 1) * code];
            let s = decoded_bev_iou(
                &decode_row(&trow, cell % w, cell / w, &spec),
                &decode_row(grow, cell % w, cell / w, &spec),
                &spec,
            );
            let mut reg = 0.0;
            for c in 0..code {
                let d: f64 = sb[(b * code + c) * h * w + cell] - tb[(b * code + c) * h * w + cell];
                let beta = 0.5;
                let e = if d.abs() < beta {
                    0.5 * d * d / beta
                } else {
                    d.abs() - 0.5 * beta
                };
                reg += e * cfg.loss.code_weights[c];
            }
            let mut cls = 0.0;
            for c in 0..n_cls {
                let x = sh[(b * n_cls + c) * h * w + cell];
                let y = 1.0 / (1.0 + (-th[(b * n_cls + c) * h * w + cell]).exp());
                let p = 1.0 / (1.0 + (-x).exp());
                cls += (y - p).powi(2) * -(y * p.ln() + (1.0 - y) * (1.0 - p).ln());
            }
            sum += s * (reg + cls);
        }
        want += sum / n.max(1) as f64;
    }
    let got = r.total.to_scalar::<f64>().unwrap();
    assert!(
        (got - want).abs() < 1e-10 * want.abs().max(1.0),
        "{got} vs {want}"
    );
    assert!(r.iou_weights[0].iter().any(|s| *s < 0.99 && *s > 0.0));
}

#[test]
fn response_loss_gradients_match_finite_differences() {
    let cfg = small_cfg();
    let spec = TargetSpec::from_config(&cfg);
    let targets = build_targets(&spec, &objects());
    // A teacher near the ground truth, so every s is in (0, 1) (s = 0 would zero a gradient).
    let mut teacher = oracle_head(&targets, &cfg);
    for t in &mut teacher.tasks {
        t.reg = t.reg.affine(1.0, 0.15).unwrap();
    }
    let student = random_head(&targets, &cfg, 3, DType::F64);
    let dc = DistillConfig::default();
    let mut inputs = Vec::new();
    for t in &student.tasks {
        inputs.extend([
            t.reg.clone(),
            t.height.clone(),
            t.dim.clone(),
            t.rot.clone(),
            t.heatmap.clone(),
        ]);
    }
    let f = |x: &[Tensor]| {
        let tasks = (0..student.tasks.len())
            .map(|t| TaskOutput {
                reg: x[5 * t].clone(),
                height: x[5 * t + 1].clone(),
                dim: x[5 * t + 2].clone(),
                rot: x[5 * t + 3].clone(),
                vel: None,
                heatmap: x[5 * t + 4].clone(),
            })
            .collect();
        let s = HeadOutput { tasks };
        Ok(response_loss(&s, &teacher, &targets, &spec, &cfg.loss, &dc)?.total)
    };
    // Only the positive cells carry gradient: check every element of the small maps would be
    // slow, so sample; the positives are hit through the structure test below.
    let gc = GradCheckConfig {
        max_elems_per_input: Some(64),
        ..Default::default()
    };
    check_gradients(f, &inputs, &gc).unwrap();
    // Exactly at the positive cells, the analytic gradient is non-zero and matches.
    let vars: Vec<candle_core::Var> = inputs
        .iter()
        .map(|t| candle_core::Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let g = f(&ts).unwrap().backward().unwrap();
    let (h, w) = (targets.map_h, targets.map_w);
    for (t, tt) in targets.tasks.iter().enumerate() {
        let gh = f64s(g.get(&ts[5 * t + 4]).unwrap());
        let n_cls = tt.num_classes;
        let mut at_pos = vec![false; gh.len()];
        for (slot, &used) in tt.mask.iter().enumerate() {
            if used != 0 {
                let b = slot / targets.max_objs;
                for c in 0..n_cls {
                    at_pos[(b * n_cls + c) * h * w + tt.ind[slot] as usize] = true;
                }
            }
        }
        for (i, &gv) in gh.iter().enumerate() {
            if at_pos[i] {
                assert!(gv != 0.0, "task {t}: no gradient at a positive cell");
            } else {
                assert_eq!(gv, 0.0, "task {t}: gradient away from the positives");
            }
        }
        // And finite differences at those cells.
        let pos: Vec<usize> = (0..gh.len()).filter(|&i| at_pos[i]).collect();
        let eps = 1e-6;
        for &i in &pos {
            let bump = |d: f64| {
                let mut v = f64s(&ts[5 * t + 4]);
                v[i] += d;
                let mut xs = ts.clone();
                xs[5 * t + 4] = Tensor::from_vec(v, ts[5 * t + 4].dims(), &Device::Cpu).unwrap();
                f(&xs).unwrap().to_scalar::<f64>().unwrap()
            };
            let fd = (bump(eps) - bump(-eps)) / (2.0 * eps);
            assert!(
                (fd - gh[i]).abs() < 1e-6 + 1e-5 * fd.abs(),
                "{fd} vs {}",
                gh[i]
            );
        }
    }
}

#[test]
fn element_losses_have_correct_gradients() {
    let dev = Device::Cpu;
    let x = seeded_randn(&[40], 1, &dev)
        .unwrap()
        .affine(3.0, 0.0)
        .unwrap();
    let y = seeded_uniform(&[40], 0.0, 1.0, 2, &dev).unwrap();
    let gc = GradCheckConfig::default();
    check_gradients(
        |t| quality_focal_loss(&t[0], &y, 2.0)?.sum_all(),
        std::slice::from_ref(&x),
        &gc,
    )
    .unwrap();
    check_gradients(
        |t| quality_focal_loss(&t[0], &y, 1.5)?.sum_all(),
        std::slice::from_ref(&x),
        &gc,
    )
    .unwrap();
    check_gradients(
        |t| smooth_l1(&t[0], 1.0)?.sum_all(),
        std::slice::from_ref(&x),
        &gc,
    )
    .unwrap();
    check_gradients(|t| smooth_l1(&t[0], 0.3)?.sum_all(), &[x], &gc).unwrap();
}

#[test]
fn decode_row_agrees_with_the_head_decoder() {
    let cfg = small_cfg();
    let spec = TargetSpec::from_config(&cfg);
    let targets = build_targets(&spec, &objects());
    let out = random_head(&targets, &cfg, 5, DType::F32);
    let mut dspec = DecodeSpec::from_config(&cfg);
    dspec.score_threshold = 0.0;
    dspec.post_center_range = [-1e9, -1e9, -1e9, 1e9, 1e9, 1e9];
    dspec.max_num = 1;
    let task = &out.tasks[0];
    let dets = decode_task(task, 0, &dspec).unwrap();
    let heat = f64s(&task.heatmap);
    let maps: Vec<f64> = f64s(&task.box_maps().unwrap());
    let (h, w) = (targets.map_h, targets.map_w);
    for (b, d) in dets.iter().enumerate() {
        let plane = &heat[b * h * w..(b + 1) * h * w];
        let cell = (0..h * w)
            .max_by(|&i, &j| plane[i].total_cmp(&plane[j]))
            .unwrap();
        let row: Vec<f32> = (0..8)
            .map(|c| maps[(b * 8 + c) * h * w + cell] as f32)
            .collect();
        let code = decode_row(&row, cell % w, cell / w, &spec);
        let want = box_code(&d[0].ego_box, [0.0, 0.0], cfg.box_convention);
        for k in 0..6 {
            assert!((code[k] - want[k]).abs() <= 1e-5 * want[k].abs().max(1.0));
        }
        let dyaw = (code[6] - want[6]).rem_euclid(std::f32::consts::TAU);
        assert!(!(1e-5..=std::f32::consts::TAU - 1e-5).contains(&dyaw));
    }
}

// ---------------------------------------------------------------------------------------------
// Total
// ---------------------------------------------------------------------------------------------

#[test]
fn every_distillation_term_is_zero_when_student_equals_teacher() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let spec = TargetSpec::from_config(&cfg);
    let gts = objects();
    let targets = build_targets(&spec, &gts);
    let head = oracle_head(&targets, &cfg);
    let low = seeded_uniform(&[2, 4, 32, 32], 0.0, 3.0, 1, &dev).unwrap();
    let high = seeded_randn(&[2, 6, 32, 32], 2, &dev).unwrap();
    let levels = BevLevels {
        low: low.clone(),
        high,
        head: head.clone(),
    };
    let det = detection_loss(&head, &targets, &cfg.loss).unwrap();
    let vm = VarMap::new();
    let adapter =
        DistillAdapter::new(4, VarBuilder::from_varmap(&vm, DType::F64, &dev).pp("a")).unwrap();
    DistillAdapter::init_identity(&vm, "a").unwrap();
    let dc = DistillConfig::default();
    let inp = DistillInputs {
        targets: &targets,
        spec: &spec,
        gts: &gts,
        loss_cfg: &cfg.loss,
        cfg: &dc,
    };
    let l = distillation_loss(&levels, &levels, Some(&adapter), &det, &inp).unwrap();
    for (name, t) in [
        ("low", &l.low),
        ("high", &l.high),
        ("response", &l.response.total),
    ] {
        assert_eq!(t.to_scalar::<f64>().unwrap(), 0.0, "{name}");
    }
    assert_eq!(
        l.total.to_scalar::<f64>().unwrap(),
        det.total.to_scalar::<f64>().unwrap()
    );
    // A different student makes each term positive, weighted as configured.
    let other = BevLevels {
        low: seeded_uniform(&[2, 4, 32, 32], 0.0, 3.0, 5, &dev).unwrap(),
        high: seeded_randn(&[2, 6, 32, 32], 6, &dev).unwrap(),
        head: random_head(&targets, &cfg, 3, DType::F64),
    };
    let dc2 = DistillConfig {
        low_weight: 2.0,
        high_weight: 0.5,
        response_weight: 3.0,
        ..Default::default()
    };
    let inp2 = DistillInputs { cfg: &dc2, ..inp };
    let det2 = detection_loss(&other.head, &targets, &cfg.loss).unwrap();
    let l = distillation_loss(&other, &levels, Some(&adapter), &det2, &inp2).unwrap();
    let v = |t: &Tensor| t.to_scalar::<f64>().unwrap();
    assert!(v(&l.low) > 0.0 && v(&l.high) > 0.0 && v(&l.response.total) > 0.0);
    let want = v(&det2.total) + 2.0 * v(&l.low) + 0.5 * v(&l.high) + 3.0 * v(&l.response.total);
    assert!((v(&l.total) - want).abs() < 1e-12 * want);
    // The adapter is required exactly when configured.
    assert!(distillation_loss(&other, &levels, None, &det2, &inp2).is_err());
}

// ---------------------------------------------------------------------------------------------
// LiDAR branch
// ---------------------------------------------------------------------------------------------

#[test]
fn lidar_points_land_in_the_camera_bev_cell() {
    // The LiDAR voxel of a point and the camera BEV cell of the same (x, y) agree, under both
    // index rules: the LiDAR grid is the pooling's VoxelGrid with its own z.
    let cfg = small_cfg();
    let lc = LidarBranchConfig {
        z_bound: [-2.0, 2.0, 0.5],
        ..Default::default()
    };
    for conv in [Convention::Paper, Convention::Reference] {
        let vox = LidarVoxelizer::new(&cfg.grid, &lc, conv);
        let cam = cobev_model::bev::partial_pillar_pooling::VoxelGrid::new(&cfg.grid, conv);
        assert_eq!(vox.dims(), [32, 32, 8]);
        let pts: Vec<[f32; 4]> = (0..200)
            .map(|i| {
                let f = i as f32;
                [
                    (f * 0.731) % 25.0 + 0.3,
                    (f * 1.37) % 25.0 - 12.5,
                    (f * 0.11) % 3.9 - 1.95 + 0.01,
                    f,
                ]
            })
            .collect();
        let feats = vox.voxelize(&[&pts], DType::F64, &Device::Cpu).unwrap();
        assert_eq!(feats.dims(), [1, VOXEL_FEATURES, 32, 32, 8]);
        let occ = f64s(&feats.narrow(1, 4, 1).unwrap());
        for p in &pts {
            let q = Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let [cx, cy, _] = cam.cell_coords(&Vec3::new(q.x, q.y, -4.5)).unwrap();
            let [lx, ly, lz] = vox.grid.cell_coords(&q).unwrap();
            assert_eq!((cx, cy), (lx, ly), "{p:?} under {conv:?}");
            assert!(
                [lx, ly, lz].iter().all(|&i| i >= 0),
                "{p:?} → {:?}",
                [lx, ly, lz]
            );
            let v = ((lx as usize * 32 + ly as usize) * 8) + lz as usize;
            assert!(occ[v] > 0.0);
        }
    }
}

fn tiny_lidar() -> (LidarBranchConfig, GridConfig) {
    let lc = LidarBranchConfig {
        z_bound: [0.0, 2.0, 0.5],
        channels: vec![2, 3],
        out_channels: 2,
        ..Default::default()
    };
    let g = GridConfig {
        x_bound: [0.0, 4.0, 1.0],
        y_bound: [-2.0, 3.0, 1.0],
        z_bound: [-5.0, 3.0, 8.0],
    };
    (lc, g)
}

#[test]
fn lidar_encoder_shapes_and_names() {
    let (lc, g) = tiny_lidar();
    let vox = LidarVoxelizer::new(&g, &lc, Convention::Paper);
    assert_eq!(vox.dims(), [4, 5, 4]);
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let enc = LidarEncoder::new(
        &lc,
        4,
        VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("lidar_encoder"),
    )
    .unwrap();
    let pts = [[1.5f32, 0.5, 0.7, 10.0], [3.2, 2.9, 1.9, 200.0]];
    let v = vox.voxelize(&[&pts, &pts[..1]], DType::F32, &dev).unwrap();
    let y = enc.forward_t(&v, true).unwrap();
    // [B, out, Y, X]: rows are y.
    assert_eq!(y.dims(), [2, 2, 5, 4]);
    let names: std::collections::BTreeSet<String> =
        vm.data().lock().unwrap().keys().cloned().collect();
    for n in [
        "lidar_encoder.conv_input.conv.weight",
        "lidar_encoder.conv_input.bn.running_var",
        "lidar_encoder.encoder_layers.0.0.conv.weight",
        "lidar_encoder.encoder_layers.0.1.bn.weight",
        "lidar_encoder.bev_conv.conv.weight",
    ] {
        assert!(names.contains(n), "{n} missing from {names:?}");
    }
    let w = vm.data().lock().unwrap()["lidar_encoder.bev_conv.conv.weight"]
        .as_tensor()
        .dims()
        .to_vec();
    // 3 channels × Z 2 (4 halved once) folded.
    assert_eq!(w, vec![2, 6, 3, 3]);
    assert!(enc.forward_t(&v.narrow(4, 0, 2).unwrap(), true).is_err());
}

#[test]
fn lidar_encoder_gradients_match_finite_differences() {
    let (lc, _) = tiny_lidar();
    let x = seeded_randn(&[2, VOXEL_FEATURES, 4, 5, 4], 21, &Device::Cpu).unwrap();
    let (rep, names) = check_module(
        &|vb| LidarEncoder::new(&lc, 4, vb),
        &|m, x| m.forward_t(x, true),
        x,
        30,
        9,
    );
    assert_all_touched(&rep, &names);
}

#[test]
fn voxel_features_move_with_bda() {
    // bda is applied to the points before voxelisation: a 90° turn of the cloud turns the
    // occupancy (x, y) → (−y, x) on a grid symmetric about the origin.
    let g = GridConfig {
        x_bound: [-4.0, 4.0, 1.0],
        y_bound: [-4.0, 4.0, 1.0],
        z_bound: [-5.0, 3.0, 8.0],
    };
    let lc = LidarBranchConfig {
        z_bound: [0.0, 2.0, 2.0],
        ..Default::default()
    };
    let vox = LidarVoxelizer::new(&g, &lc, Convention::Paper);
    let mut pts: Vec<f32> = vec![1.5, 0.5, 1.0, 7.0, -2.5, 3.5, 0.4, 9.0];
    let before = vox
        .voxelize_one(&[[1.5, 0.5, 1.0, 7.0], [-2.5, 3.5, 0.4, 9.0]])
        .0;
    let bda = cobev_data::augmentation::augment::BdaParams {
        rotate_deg: 90.0,
        ..Default::default()
    };
    bda.apply_points_strided(&mut pts, 4);
    let p: Vec<[f32; 4]> = pts.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
    let after = vox.voxelize_one(&p).0;
    let occ = |f: &[f64], ix: usize, iy: usize| f[4 * 64 + ix * 8 + iy];
    for ix in 0..8 {
        for iy in 0..8 {
            // (x, y) → (−y, x): cell (ix, iy) → (7 − iy, ix).
            assert_eq!(occ(&before, ix, iy), occ(&after, 7 - iy, ix));
        }
    }
}
