//! The BEV encoder (ResNet-18×160 trunk without max-pool + SECONDFPN on [input, L1, L2, L3]):
//! parameter counts and names against the reference (architecture.md §4, §6), shapes, and a
//! finite-difference gradient check through every layer (strided convs, residual blocks, the
//! transposed-conv upsampling of the neck, and the fan-out of the BEV input into both the trunk
//! and the neck).

use crate::module_gradcheck::{assert_all_touched, check_module};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_model::bev::bev_encoder::BevEncoder;
use cobev_model::config::BevEncoderConfig;
use cobev_model::nn::CountParams;
use cobev_ops::gradcheck::seeded_randn;

#[test]
fn reference_encoder_parameter_counts_and_names() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let enc = BevEncoder::new(&BevEncoderConfig::default(), 80, vb.pp("head")).unwrap();
    // architecture.md §6: BEV ResNet-18×160 17.944 M, BEV SECONDFPN 2.996 M.
    assert_eq!(enc.trunk.num_params(), 17_944_000);
    assert_eq!(enc.neck.num_params(), 2_995_712);
    assert_eq!(enc.out_channels(), 256);
    let d = vm.data().lock().unwrap();
    let shape = |k: &str| {
        d.get(k)
            .unwrap_or_else(|| panic!("missing {k}"))
            .as_tensor()
            .dims()
            .to_vec()
    };
    assert_eq!(shape("head.trunk.conv1.weight"), [160, 80, 7, 7]);
    assert_eq!(shape("head.trunk.bn1.weight"), [160]);
    assert_eq!(shape("head.trunk.layer1.0.conv1.weight"), [160, 160, 3, 3]);
    assert_eq!(shape("head.trunk.layer2.0.conv1.weight"), [320, 160, 3, 3]);
    assert_eq!(
        shape("head.trunk.layer2.0.downsample.0.weight"),
        [320, 160, 1, 1]
    );
    assert_eq!(shape("head.trunk.layer3.1.bn2.running_var"), [640]);
    assert!(!d.contains_key("head.trunk.layer1.0.downsample.0.weight"));
    assert!(!d.keys().any(|k| k.contains("layer4")));
    // ConvTranspose2d weights are [C_in, C_out, k, k]; stride 1 is a 1×1 transposed conv.
    assert_eq!(shape("head.neck.deblocks.0.0.weight"), [80, 64, 1, 1]);
    assert_eq!(shape("head.neck.deblocks.1.0.weight"), [160, 64, 2, 2]);
    assert_eq!(shape("head.neck.deblocks.2.0.weight"), [320, 64, 4, 4]);
    assert_eq!(shape("head.neck.deblocks.3.0.weight"), [640, 64, 8, 8]);
    assert_eq!(shape("head.neck.deblocks.3.1.running_mean"), [64]);
    // mmdet's zero_init_residual: each BasicBlock's second BN starts at γ = 0.
    let g = d["head.trunk.layer2.1.bn2.weight"].as_tensor();
    assert_eq!(
        g.abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        0.0
    );
}

#[test]
fn output_is_at_the_bev_resolution() {
    let cfg = BevEncoderConfig {
        base_channels: 8,
        neck_out_channels: vec![4, 4, 4, 4],
        ..Default::default()
    };
    let vm = VarMap::new();
    let enc = BevEncoder::new(
        &cfg,
        6,
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let x = Tensor::randn(0f32, 1.0, (2, 6, 32, 48), &Device::Cpu).unwrap();
    let y = enc.forward_t(&x, true).unwrap();
    assert_eq!(y.dims(), [2, 16, 32, 48]);
    // The stem has no max-pool: L1 is at half, L3 at 1/8 of the BEV resolution.
    let f = enc.trunk.forward_features(&x, false).unwrap();
    assert_eq!(f.stages[0].dims(), [2, 8, 16, 24]);
    assert_eq!(f.stages[2].dims(), [2, 32, 4, 6]);
    // A map that the stride-8 trunk cannot reproduce is refused, not mis-shaped.
    let bad = Tensor::randn(0f32, 1.0, (1, 6, 30, 48), &Device::Cpu).unwrap();
    assert!(enc.forward_t(&bad, false).is_err());
}

#[test]
fn encoder_gradients_match_finite_differences() {
    let cfg = BevEncoderConfig {
        base_channels: 2,
        neck_out_channels: vec![2, 2, 2, 2],
        ..Default::default()
    };
    let x = seeded_randn(&[2, 3, 16, 16], 5, &Device::Cpu).unwrap();
    let build = |vb: VarBuilder| BevEncoder::new(&cfg, 3, vb);
    let fwd = |e: &BevEncoder, x: &Tensor| e.forward_t(x, true);
    let (rep, names) = check_module(&build, &fwd, x, 10, 7);
    assert!(names.iter().any(|n| n == "neck.deblocks.3.0.weight"));
    assert!(names
        .iter()
        .any(|n| n == "trunk.layer3.0.downsample.0.weight"));
    assert_all_touched(&rep, &names);
    assert!(rep.max_abs_err() < 1e-6, "{rep:?}");
}
