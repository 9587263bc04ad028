//! The CenterPoint head: parameter count and names against mmdet3d (architecture.md §5, §6),
//! initialisation, output shapes, and a finite-difference gradient check of every layer.

use crate::module_gradcheck::{assert_all_touched, check_module};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_model::config::HeadConfig;
use cobev_model::head::centerpoint_head::{CenterPointHead, HeadOutput};
use cobev_model::nn::CountParams;
use cobev_ops::gradcheck::seeded_randn;

fn var_shapes(vm: &VarMap) -> std::collections::BTreeMap<String, Vec<usize>> {
    vm.data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().dims().to_vec()))
        .collect()
}

#[test]
fn reference_head_has_the_reference_parameters() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let head = CenterPointHead::new(256, &HeadConfig::default(), vb.pp("head")).unwrap();
    // shared 3·3·256·64 + BN 128; per task 6 hidden ConvModules (36 864 + 128) plus the output
    // convs 577·(2 + 1 + 3 + 2 + 2 + n_cls) over the 10 classes.
    let expect = 147_584 + 6 * 6 * 36_992 + 577 * (6 * 10 + 10);
    assert_eq!(head.num_params(), expect);
    assert_eq!(expect, 1_519_686); // architecture.md §6: 1.520 M
    let s = var_shapes(&vm);
    assert_eq!(s["head.shared_conv.conv.weight"], [64, 256, 3, 3]);
    assert!(!s.contains_key("head.shared_conv.conv.bias"));
    assert_eq!(s["head.shared_conv.bn.running_var"], [64]);
    assert_eq!(s["head.task_heads.0.reg.0.conv.weight"], [64, 64, 3, 3]);
    assert_eq!(s["head.task_heads.0.reg.0.bn.weight"], [64]);
    assert_eq!(s["head.task_heads.0.reg.1.weight"], [2, 64, 3, 3]);
    assert_eq!(s["head.task_heads.0.height.1.bias"], [1]);
    assert_eq!(s["head.task_heads.2.dim.1.weight"], [3, 64, 3, 3]);
    assert_eq!(s["head.task_heads.3.rot.1.weight"], [2, 64, 3, 3]);
    assert_eq!(s["head.task_heads.4.vel.1.weight"], [2, 64, 3, 3]);
    assert_eq!(s["head.task_heads.0.heatmap.1.weight"], [1, 64, 3, 3]);
    assert_eq!(s["head.task_heads.5.heatmap.1.bias"], [2]);
    // 1 shared ConvModule (conv + 4 BN tensors) + 6 tasks × 6 branches × (5 + weight + bias).
    assert_eq!(s.len(), 5 + 6 * 6 * 7);
}

#[test]
fn initialisation_follows_mmdet3d() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    CenterPointHead::new(256, &HeadConfig::default(), vb).unwrap();
    let d = vm.data().lock().unwrap();
    let v = |k: &str| {
        d[k].as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert!(v("task_heads.5.heatmap.1.bias").iter().all(|&b| b == -2.19));
    assert!(v("task_heads.0.reg.1.bias").iter().all(|&b| b == 0.0));
    assert!(v("task_heads.0.reg.0.bn.weight").iter().all(|&g| g == 1.0));
    // Kaiming normal, fan_out = 64·9: std √(2/576) ≈ 0.0589.
    let w = v("task_heads.1.dim.0.conv.weight");
    let std = (w.iter().map(|x| x * x).sum::<f32>() / w.len() as f32).sqrt();
    assert!((std - (2.0f32 / 576.0).sqrt()).abs() < 0.003, "{std}");
}

#[test]
fn output_shapes_per_task() {
    let cfg = HeadConfig {
        tasks: vec![vec!["car".into()], vec!["truck".into(), "bus".into()]],
        velocity: false,
        ..HeadConfig::default()
    };
    let vm = VarMap::new();
    let head = CenterPointHead::new(
        32,
        &cfg,
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let x = Tensor::randn(0f32, 1.0, (2, 32, 12, 20), &Device::Cpu).unwrap();
    let out = head.forward_t(&x, true).unwrap();
    assert_eq!(out.tasks.len(), 2);
    assert_eq!(out.tasks[1].heatmap.dims(), [2, 2, 12, 20]);
    assert_eq!(out.tasks[0].reg.dims(), [2, 2, 12, 20]);
    assert_eq!(out.tasks[0].dim.dims(), [2, 3, 12, 20]);
    assert!(out.tasks[0].vel.is_none());
    assert_eq!(out.tasks[0].box_maps().unwrap().dims(), [2, 8, 12, 20]);
    // The initial heatmap is σ(−2.19) ≈ 0.1 up to the hidden features' contribution.
    let hm = out.tasks[0]
        .heatmap
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(hm.is_finite());
}

fn flatten_outputs(o: &HeadOutput) -> candle_core::Result<Tensor> {
    let mut parts = Vec::new();
    for t in &o.tasks {
        parts.push(t.box_maps()?.flatten_all()?);
        parts.push(t.heatmap.flatten_all()?);
    }
    Tensor::cat(&parts, 0)
}

#[test]
fn head_gradients_match_finite_differences() {
    let cfg = HeadConfig {
        tasks: vec![vec!["a".into()], vec!["b".into(), "c".into()]],
        share_conv_channels: 4,
        head_conv: 3,
        velocity: true,
        ..HeadConfig::default()
    };
    let x = seeded_randn(&[2, 5, 4, 6], 11, &Device::Cpu).unwrap();
    let build = |vb: VarBuilder| CenterPointHead::new(5, &cfg, vb);
    let fwd = |h: &CenterPointHead, x: &Tensor| flatten_outputs(&h.forward_t(x, true)?);
    let (rep, names) = check_module(&build, &fwd, x, 12, 3);
    // input + shared conv/BN (3) + 2 tasks × 6 branches × (conv, γ, β, weight, bias).
    assert_eq!(names.len(), 1 + 3 + 2 * 6 * 5);
    assert_all_touched(&rep, &names);
    assert!(rep.max_abs_err() < 1e-6, "{rep:?}");
}

#[test]
fn eval_mode_uses_running_statistics() {
    let cfg = HeadConfig {
        tasks: vec![vec!["a".into()]],
        share_conv_channels: 4,
        head_conv: 4,
        ..HeadConfig::default()
    };
    let vm = VarMap::new();
    let head = CenterPointHead::new(
        3,
        &cfg,
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let x = Tensor::randn(0f32, 1.0, (1, 3, 4, 4), &Device::Cpu).unwrap();
    // With fresh running stats (0, 1) eval BN is the identity affine map.
    let a = head.forward_t(&x, false).unwrap();
    let s = head.shared_conv.conv.forward(&x).unwrap().relu().unwrap();
    let br = &head.task_heads[0].branches[0];
    assert_eq!(br.output.name(), "reg");
    let b = br
        .out
        .forward(&br.hidden.conv.forward(&s).unwrap().relu().unwrap())
        .unwrap();
    let d = (a.tasks[0].reg.clone() - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    assert!(d.to_scalar::<f32>().unwrap() < 1e-3);
}
