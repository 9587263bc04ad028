//! SECONDFPN (mmdet3d): parameter counts of the image neck and of the BEV neck that reuses it
//! (architecture.md §6), output shapes and channel order of the concatenation, parameter names,
//! and an f64 finite-difference check through strided convs and transposed convs.

use crate::module_gradcheck::{assert_all_touched, check_module};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_model::image::neck::{SecondFpn, SecondFpnConfig};
use cobev_model::nn::{BatchNormConfig, CountParams};
use cobev_ops::gradcheck::seeded_randn;

#[test]
fn image_and_bev_neck_parameter_counts() {
    let dev = Device::Cpu;
    let img = SecondFpn::new(
        SecondFpnConfig::image_neck([256, 512, 1024, 2048]),
        VarBuilder::zeros(DType::F32, &dev),
    )
    .unwrap();
    assert_eq!(img.num_params(), 1_967_104); // 1.967 M
    let bev = SecondFpn::new(
        SecondFpnConfig {
            in_channels: vec![80, 160, 320, 640],
            out_channels: vec![64; 4],
            upsample_strides: vec![1.0, 2.0, 4.0, 8.0],
            use_conv_for_no_stride: false,
            bn: BatchNormConfig::EPS1E3_MOM001,
        },
        VarBuilder::zeros(DType::F32, &dev),
    )
    .unwrap();
    assert_eq!(bev.num_params(), 2_995_712); // 2.996 M
}

#[test]
fn image_neck_shapes_and_names() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let neck = SecondFpn::new(
        SecondFpnConfig {
            out_channels: vec![2, 3, 4, 5],
            ..SecondFpnConfig::image_neck([4, 6, 8, 10])
        },
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
    )
    .unwrap();
    // C2..C5 of a 64×96 image: strides 4, 8, 16, 32.
    let xs: Vec<Tensor> = [(4, 16, 24), (6, 8, 12), (8, 4, 6), (10, 2, 3)]
        .iter()
        .map(|&(c, h, w)| Tensor::ones((2, c, h, w), DType::F32, &dev).unwrap())
        .collect();
    let y = neck.forward_t(&xs, false).unwrap();
    assert_eq!(y.dims(), &[2, 14, 4, 6]);
    let data = vm.data().lock().unwrap();
    // Level 0 (stride 0.25) is a Conv2d k = s = 4: [out, in, 4, 4]; level 3 a ConvTranspose2d
    // k = s = 2: [in, out, 2, 2]; no biases.
    assert_eq!(data["deblocks.0.0.weight"].dims(), &[2, 4, 4, 4]);
    assert_eq!(data["deblocks.1.0.weight"].dims(), &[3, 6, 2, 2]);
    assert_eq!(data["deblocks.2.0.weight"].dims(), &[8, 4, 1, 1]);
    assert_eq!(data["deblocks.3.0.weight"].dims(), &[10, 5, 2, 2]);
    assert!(data.contains_key("deblocks.3.1.running_var"));
    assert!(!data.keys().any(|k| k.ends_with("0.bias")));
    drop(data);
    // Inputs that don't meet at one size are an error naming the level.
    let mut bad = xs.clone();
    bad[3] = Tensor::ones((2, 10, 3, 3), DType::F32, &dev).unwrap();
    assert!(neck
        .forward_t(&bad, false)
        .unwrap_err()
        .to_string()
        .contains("level 3"));
    assert!(SecondFpnConfig {
        upsample_strides: vec![0.3, 0.5, 1.0, 2.0],
        ..SecondFpnConfig::image_neck([4, 6, 8, 10])
    }
    .validate()
    .is_err());
}

#[test]
fn second_fpn_gradcheck_train_mode() {
    let dev = Device::Cpu;
    let cfg = SecondFpnConfig {
        in_channels: vec![2, 3, 3],
        out_channels: vec![2, 2, 3],
        upsample_strides: vec![0.5, 1.0, 2.0],
        use_conv_for_no_stride: false,
        bn: BatchNormConfig::EPS1E3_MOM001,
    };
    // The checked input is the finest level; the other two are derived from it so one input
    // drives every deblock.
    let (rep, names) = check_module(
        &|vb| SecondFpn::new(cfg.clone(), vb),
        &|m, x| {
            let l1 = Tensor::cat(&[x, &x.narrow(1, 0, 1)?], 1)?; // 3 channels
            let l1 = l1.reshape((2, 3, 4, 2, 6, 2))?.mean(5)?.mean(3)?; // stride 2
            let l2 = l1.reshape((2, 3, 2, 2, 3, 2))?.mean(5)?.mean(3)?; // stride 4
            m.forward_t(&[x.narrow(1, 0, 2)?, l1, l2], true)
        },
        seeded_randn(&[2, 2, 8, 12], 3, &dev).unwrap(),
        30,
        9,
    );
    assert_all_touched(&rep, &names);
}
