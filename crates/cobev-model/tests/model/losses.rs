//! The detection loss: values against a direct transcription of mmdet's formulas, and
//! finite-difference gradient checks (f64) of every piece.

use candle_core::{DType, Device, Tensor};
use cobev_data::frames::{EgoBox, Vec3};
use cobev_model::config::{DetectorConfig, LossConfig};
use cobev_model::head::centerpoint_head::{HeadOutput, TaskOutput};
use cobev_model::head::losses::{box_l1_loss, detection_loss, heatmap_loss};
use cobev_model::head::targets::{build_targets, GtObject, TargetSpec, Targets};
use cobev_ops::gradcheck::{check_gradients, seeded_randn, seeded_uniform, GradCheckConfig};

fn small_cfg() -> DetectorConfig {
    let mut c = DetectorConfig::default();
    c.grid.x_bound = [0.0, 25.6, 0.8];
    c.grid.y_bound = [-12.8, 12.8, 0.8];
    c.head.tasks = vec![
        vec!["car".into()],
        vec!["pedestrian".into(), "bicycle".into()],
    ];
    c.decode.nms_min_radius = vec![4.0, 0.175];
    c.validate().unwrap();
    c
}

fn objects() -> Vec<Vec<GtObject>> {
    let o = |x, y, l, w, label| GtObject {
        ego_box: EgoBox {
            center: Vec3::new(x, y, 0.8),
            l,
            w,
            h: 1.6,
            yaw: 0.3,
        },
        label,
        velocity: [0.0, 0.0],
    };
    vec![
        vec![o(10.3, 2.1, 4.5, 1.9, 0), o(6.1, -3.3, 0.6, 0.6, 1)],
        vec![
            o(20.2, -6.5, 4.0, 1.8, 0),
            o(12.0, 5.0, 1.8, 0.6, 2),
            o(13.1, 5.4, 0.7, 0.6, 1),
        ],
    ]
}

fn targets(cfg: &DetectorConfig) -> Targets {
    build_targets(&TargetSpec::from_config(cfg), &objects())
}

/// mmdet's gaussian_focal_loss + clip_sigmoid + avg_factor, element by element in f64.
fn focal_reference(logits: &[f64], target: &[f32], cfg: &LossConfig) -> f64 {
    let mut s = 0.0;
    let mut pos = 0;
    for (&x, &t) in logits.iter().zip(target) {
        let p = (1.0 / (1.0 + (-x).exp())).clamp(1e-4, 1.0 - 1e-4);
        let t = t as f64;
        let pw = if t == 1.0 { 1.0 } else { 0.0 };
        pos += (t == 1.0) as usize;
        s += -(p + 1e-12).ln() * (1.0 - p).powf(cfg.focal_alpha) * pw
            - (1.0 - p + 1e-12).ln() * p.powf(cfg.focal_alpha) * (1.0 - t).powf(cfg.focal_gamma);
    }
    s / pos.max(1) as f64
}

#[test]
fn heatmap_loss_matches_the_formula() {
    let cfg = small_cfg();
    let t = targets(&cfg);
    let task = &t.tasks[1];
    let shape = (t.batch, task.num_classes, t.map_h, t.map_w);
    let logits = seeded_randn(&[shape.0, shape.1, shape.2, shape.3], 1, &Device::Cpu).unwrap();
    // Saturate a few logits so the clamp is exercised.
    let mut lv: Vec<f64> = logits.flatten_all().unwrap().to_vec1().unwrap();
    lv[0] = 30.0;
    lv[1] = -30.0;
    let logits = Tensor::from_vec(lv.clone(), shape, &Device::Cpu).unwrap();
    let target = Tensor::from_slice(&task.heatmap, shape, &Device::Cpu).unwrap();
    let got = heatmap_loss(&logits, &target, task.num_peaks(), &cfg.loss)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    let want = focal_reference(&lv, &task.heatmap, &cfg.loss);
    assert_eq!(task.num_peaks(), 3);
    assert!((got - want).abs() < 1e-10 * want.abs(), "{got} vs {want}");
}

#[test]
fn box_loss_matches_the_formula() {
    let cfg = small_cfg();
    let t = targets(&cfg);
    let task = &t.tasks[0];
    let (b, c, h, w) = (t.batch, t.code_size, t.map_h, t.map_w);
    let maps = seeded_randn(&[b, c, h, w], 2, &Device::Cpu).unwrap();
    let got = box_l1_loss(&maps, task, &t, &cfg.loss)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    let mv: Vec<f64> = maps.flatten_all().unwrap().to_vec1().unwrap();
    let mut s = 0.0;
    for slot in 0..b * t.max_objs {
        if task.mask[slot] == 0 {
            continue;
        }
        let (bi, cell) = (slot / t.max_objs, task.ind[slot] as usize);
        for k in 0..c {
            let pred = mv[(bi * c + k) * h * w + cell];
            s += (pred - task.anno_box[slot * c + k] as f64).abs() * cfg.loss.code_weights[k];
        }
    }
    let want = 0.25 * s / task.num_objects() as f64;
    assert_eq!(task.num_objects(), 2);
    assert!((got - want).abs() < 1e-12, "{got} vs {want}");
}

#[test]
fn loss_gradients_match_finite_differences() {
    let cfg = small_cfg();
    let t = targets(&cfg);
    let dev = Device::Cpu;
    let gc = GradCheckConfig {
        max_elems_per_input: Some(300),
        ..Default::default()
    };
    for task in &t.tasks {
        let shape = [t.batch, task.num_classes, t.map_h, t.map_w];
        // |logit| < 4 keeps clear of the clamp's kinks at ±9.21.
        let logits = seeded_uniform(&shape, -4.0, 4.0, 3, &dev).unwrap();
        let target = Tensor::from_slice(&task.heatmap, &shape[..], &dev).unwrap();
        let n = task.num_peaks();
        let rep = check_gradients(
            |x| heatmap_loss(&x[0], &target, n, &cfg.loss),
            &[logits],
            &gc,
        )
        .unwrap();
        assert!(rep.inputs[0].max_abs_grad > 0.0);

        let maps = seeded_randn(&[t.batch, t.code_size, t.map_h, t.map_w], 4, &dev).unwrap();
        // All object cells are checked (the only ones with a gradient), plus a sample of others.
        let rep = check_gradients(
            |x| box_l1_loss(&x[0], task, &t, &cfg.loss),
            &[maps],
            &GradCheckConfig::default(),
        )
        .unwrap();
        assert!(rep.inputs[0].max_abs_grad > 0.0);
    }
}

fn random_outputs(t: &Targets, seed: u64) -> Vec<Tensor> {
    let mut v = Vec::new();
    for (i, task) in t.tasks.iter().enumerate() {
        let s = seed + 10 * i as u64;
        v.push(
            seeded_uniform(
                &[t.batch, task.num_classes, t.map_h, t.map_w],
                -4.0,
                4.0,
                s,
                &Device::Cpu,
            )
            .unwrap(),
        );
        v.push(
            seeded_randn(
                &[t.batch, t.code_size, t.map_h, t.map_w],
                s + 1,
                &Device::Cpu,
            )
            .unwrap(),
        );
    }
    v
}

fn as_head_output(xs: &[Tensor], velocity: bool) -> HeadOutput {
    let tasks = xs
        .chunks(2)
        .map(|p| {
            let m = &p[1];
            TaskOutput {
                reg: m.narrow(1, 0, 2).unwrap(),
                height: m.narrow(1, 2, 1).unwrap(),
                dim: m.narrow(1, 3, 3).unwrap(),
                rot: m.narrow(1, 6, 2).unwrap(),
                vel: velocity.then(|| m.narrow(1, 8, 2).unwrap()),
                heatmap: p[0].clone(),
            }
        })
        .collect();
    HeadOutput { tasks }
}

#[test]
fn total_loss_sums_the_tasks_and_its_gradient_is_exact() {
    let cfg = small_cfg();
    let t = targets(&cfg);
    let xs = random_outputs(&t, 20);
    let loss = detection_loss(&as_head_output(&xs, true), &t, &cfg.loss).unwrap();
    let total = loss.total.to_scalar::<f64>().unwrap();
    let (h, b) = loss.parts().unwrap();
    assert!((total - (h + b)).abs() < 1e-12);
    assert_eq!(loss.tasks.len(), 2);
    let gc = GradCheckConfig {
        max_elems_per_input: Some(60),
        ..Default::default()
    };
    let rep = check_gradients(
        |x| Ok(detection_loss(&as_head_output(x, true), &t, &cfg.loss)?.total),
        &xs,
        &gc,
    )
    .unwrap();
    assert_eq!(rep.inputs.len(), 4);
    // f32 works too and gives the same value.
    let xs32: Vec<Tensor> = xs.iter().map(|x| x.to_dtype(DType::F32).unwrap()).collect();
    let l32 = detection_loss(&as_head_output(&xs32, true), &t, &cfg.loss)
        .unwrap()
        .total
        .to_scalar::<f32>()
        .unwrap();
    assert!((l32 as f64 - total).abs() < 1e-4 * total.abs());
}

#[test]
fn mismatched_shapes_are_errors() {
    let cfg = small_cfg();
    let t = targets(&cfg);
    let xs = random_outputs(&t, 30);
    let mut out = as_head_output(&xs, true);
    out.tasks.pop();
    assert!(detection_loss(&out, &t, &cfg.loss).is_err());
    let wrong = Tensor::zeros((2, 10, 5, 5), DType::F64, &Device::Cpu).unwrap();
    assert!(box_l1_loss(&wrong, &t.tasks[0], &t, &cfg.loss).is_err());
}
