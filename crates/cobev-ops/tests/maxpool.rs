//! Padded max pooling: parity with torchvision's ResNet stem pool (`fixtures/resnet`), PyTorch's
//! tie rule, and finite-difference gradient checks in f64 (candle's own max_pool2d fails them).

use candle_core::{DType, Device, Tensor, Var};
use cobev_ops::gradcheck::{check_gradients, seeded_randn, GradCheckConfig};
use cobev_ops::maxpool::{max_pool2d, MaxPool2dConfig};
use cobev_testkit::fixtures::fixture_path;

#[test]
fn resnet_stem_pool_matches_torchvision() {
    let o = candle_core::safetensors::load(
        fixture_path("reference/resnet/outputs.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let got = max_pool2d(&o["stem"], &MaxPool2dConfig::RESNET_STEM).unwrap();
    assert_eq!(got.dims(), o["maxpool"].dims());
    let diff = (got - &o["maxpool"])
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    // A max selects an input element: the result is exact.
    assert_eq!(diff, 0.0);
}

#[test]
fn output_sizes_follow_pytorch() {
    let c = MaxPool2dConfig::RESNET_STEM;
    // floor((n + 2 − 3)/2) + 1
    for (n, want) in [(32, 16), (33, 17), (7, 4), (1, 1), (2, 1)] {
        assert_eq!(c.output_len(n).unwrap(), want, "n = {n}");
    }
    let bad = MaxPool2dConfig {
        kernel: 2,
        stride: 2,
        padding: 2,
    };
    assert!(bad.output_len(8).is_err());
}

/// A tie sends the whole gradient to the first maximum in row-major window order.
#[test]
fn ties_go_to_the_first_maximum() {
    let x =
        Var::from_tensor(&Tensor::ones((1, 1, 2, 2), DType::F64, &Device::Cpu).unwrap()).unwrap();
    let cfg = MaxPool2dConfig {
        kernel: 2,
        stride: 2,
        padding: 0,
    };
    let y = max_pool2d(x.as_tensor(), &cfg).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    let g: Vec<f64> = g
        .get(x.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(g, vec![1.0, 0.0, 0.0, 0.0]);
}

fn gradcheck(shape: &[usize], cfg: MaxPool2dConfig, seed: u64) {
    let x = seeded_randn(shape, seed, &Device::Cpu).unwrap();
    let rep = check_gradients(
        |t| max_pool2d(&t[0], &cfg),
        &[x],
        &GradCheckConfig::default(),
    )
    .unwrap();
    assert!(rep.inputs[0].max_abs_grad > 0.1);
}

#[test]
fn gradcheck_resnet_stem_odd_and_even() {
    gradcheck(&[2, 3, 7, 8], MaxPool2dConfig::RESNET_STEM, 1);
    gradcheck(&[1, 2, 9, 5], MaxPool2dConfig::RESNET_STEM, 2);
}

/// kernel == stride is where candle's built-in gradient is 1/(k·k) too small.
#[test]
fn gradcheck_kernel_equal_stride() {
    let cfg = MaxPool2dConfig {
        kernel: 2,
        stride: 2,
        padding: 0,
    };
    gradcheck(&[1, 2, 6, 5], cfg, 3);
}

#[test]
fn f32_input_gives_f32_and_rejects_bad_input() {
    let x = Tensor::zeros((1, 1, 4, 4), DType::F32, &Device::Cpu).unwrap();
    let y = max_pool2d(&x, &MaxPool2dConfig::RESNET_STEM).unwrap();
    assert_eq!((y.dtype(), y.dims()), (DType::F32, &[1, 1, 2, 2][..]));
    let x3 = Tensor::zeros((1, 4, 4), DType::F32, &Device::Cpu).unwrap();
    assert!(max_pool2d(&x3, &MaxPool2dConfig::RESNET_STEM).is_err());
}
