//! The distillation teacher: the fusion layer (shapes, names, f64 gradients).

mod module_gradcheck;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_model::teacher::{BevFuser, TeacherConfig};
use cobev_ops::gradcheck::seeded_randn;
use module_gradcheck::{assert_all_touched, check_module};

#[test]
fn fuser_shapes_and_names() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let f = BevFuser::new(
        5,
        3,
        3,
        VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("fuser"),
    )
    .unwrap();
    let mut names: Vec<(String, Vec<usize>)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().dims().to_vec()))
        .collect();
    names.sort();
    let want: Vec<(String, Vec<usize>)> = vec![
        ("fuser.0.bn.bias".into(), vec![5]),
        ("fuser.0.bn.running_mean".into(), vec![5]),
        ("fuser.0.bn.running_var".into(), vec![5]),
        ("fuser.0.bn.weight".into(), vec![5]),
        ("fuser.0.conv.weight".into(), vec![5, 8, 3, 3]),
        ("fuser.1.bn.bias".into(), vec![5]),
        ("fuser.1.bn.running_mean".into(), vec![5]),
        ("fuser.1.bn.running_var".into(), vec![5]),
        ("fuser.1.bn.weight".into(), vec![5]),
        ("fuser.1.conv.weight".into(), vec![5, 5, 3, 3]),
    ];
    assert_eq!(names, want);
    let cam = Tensor::zeros((2, 5, 6, 4), DType::F32, &dev).unwrap();
    let lid = Tensor::zeros((2, 3, 6, 4), DType::F32, &dev).unwrap();
    assert_eq!(f.forward_t(&cam, &lid, true).unwrap().dims(), [2, 5, 6, 4]);
    // Mismatched grids or channels are errors, not broadcasts.
    let bad = Tensor::zeros((2, 3, 4, 6), DType::F32, &dev).unwrap();
    assert!(f.forward_t(&cam, &bad, true).is_err());
    assert!(f.forward_t(&lid, &lid, true).is_err());
}

#[test]
fn fuser_gradients_match_finite_differences() {
    // Both maps in one input tensor (channels 0..3 camera, 3..5 LiDAR) so the check covers both.
    let x = seeded_randn(&[2, 5, 4, 3], 17, &Device::Cpu).unwrap();
    let (rep, names) = check_module(
        &|vb| BevFuser::new(3, 2, 3, vb),
        &|m, x| m.forward_t(&x.narrow(1, 0, 3)?, &x.narrow(1, 3, 2)?, true),
        x,
        40,
        3,
    );
    assert_all_touched(&rep, &names);
}

#[test]
fn teacher_config_validation_names_the_field() {
    TeacherConfig::default().validate().unwrap();
    let mut c = TeacherConfig::default();
    c.lidar.channels[0] = 0;
    assert_eq!(c.validate().unwrap_err().field, "lidar.channels[0]");
    let c = TeacherConfig {
        fuser_kernel: 4,
        ..Default::default()
    };
    assert_eq!(c.validate().unwrap_err().field, "fuser_kernel");
}
