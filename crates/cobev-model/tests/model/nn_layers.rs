//! The building blocks of `cobev_model::nn` and the small layers of the lifting network:
//! finite-difference gradient checks in f64 for every layer type (candle 0.11 has silent
//! gradient bugs), PyTorch semantics of BatchNorm's statistics, seeded
//! dropout, and the weights loader's error reports.

use crate::module_gradcheck::{assert_all_touched, check_module};
use candle_core::{DType, Device, Module, ModuleT, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use cobev_model::lifting::camera_aware_hybrid_lifting::{Aspp, Mlp, SeLayer};
use cobev_model::nn::weights::{load_tensors, LoadOptions, WeightsError};
use cobev_model::nn::{
    BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig,
    CountParams, DeformConv2dPack, Dropout,
};
use cobev_ops::gradcheck::{check_gradients, seeded_randn, GradCheckConfig};
use std::collections::HashMap;

fn randn(shape: &[usize], seed: u64) -> Tensor {
    seeded_randn(shape, seed, &Device::Cpu).unwrap()
}

#[test]
fn conv2d_gradcheck_stride_dilation_groups_bias() {
    // (in, out, k, cfg, input H×W); the stride-2 cases have unequal H/W remainders, which
    // crash candle's own conv2d backward.
    let cases = [
        (
            3,
            4,
            3,
            Conv2dConfig::default().stride(2).padding(1),
            (7, 8),
        ),
        (
            3,
            4,
            7,
            Conv2dConfig::default().stride(2).padding(3).bias(false),
            (9, 12),
        ),
        (
            4,
            6,
            3,
            Conv2dConfig::default().padding(2).dilation(2).groups(2),
            (6, 7),
        ),
        (
            4,
            4,
            3,
            Conv2dConfig::default().padding(1).groups(4).bias(false),
            (5, 5),
        ),
        (5, 3, 1, Conv2dConfig::default(), (4, 6)),
        (
            4,
            2,
            2,
            Conv2dConfig::default().stride(2).bias(false),
            (6, 9),
        ),
    ];
    for (i, (cin, cout, k, cfg, (h, w))) in cases.into_iter().enumerate() {
        let (rep, names) = check_module(
            &|vb| Conv2d::new(cin, cout, k, cfg, vb),
            &|m, x| m.forward(x),
            randn(&[2, cin, h, w], 100 + i as u64),
            40,
            i as u64 + 1,
        );
        assert_all_touched(&rep, &names);
    }
}

#[test]
fn conv_transpose2d_gradcheck() {
    let up = |s: usize, p: usize, op: usize, bias: bool| ConvTranspose2dConfig {
        stride: s,
        padding: p,
        output_padding: op,
        bias,
        ..Default::default()
    };
    let cases = [
        (3, 4, 2, up(2, 0, 0, false), (3, 4)),
        (3, 2, 1, up(1, 0, 0, true), (3, 5)),
        (2, 3, 4, up(4, 0, 0, false), (2, 3)),
        (2, 3, 3, up(2, 1, 1, true), (3, 4)),
    ];
    for (i, (cin, cout, k, cfg, (h, w))) in cases.into_iter().enumerate() {
        let (rep, names) = check_module(
            &|vb| ConvTranspose2d::new(cin, cout, k, cfg, vb),
            &|m, x| m.forward(x),
            randn(&[2, cin, h, w], 200 + i as u64),
            40,
            i as u64 + 11,
        );
        assert_all_touched(&rep, &names);
    }
}

/// ConvTranspose2d with k = s (SECONDFPN) against its definition
/// `out[b, o, y·s + i, x·s + j] = Σ_c x[b, c, y, x] · W[c, o, i, j]`.
#[test]
fn conv_transpose2d_kernel_equals_stride_definition() {
    let (b, cin, cout, s, h, w) = (2, 3, 2, 2, 3, 4);
    let x = randn(&[b, cin, h, w], 1);
    let wt = randn(&[cin, cout, s, s], 2);
    let y = cobev_model::nn::conv2d::conv_transpose2d(&x, &wt, None, s, 0, 0, 1).unwrap();
    assert_eq!(y.dims(), &[b, cout, h * s, w * s]);
    let (xv, wv, yv) = (
        x.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
        wt.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
        y.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
    );
    for bi in 0..b {
        for o in 0..cout {
            for yy in 0..h * s {
                for xx in 0..w * s {
                    let (iy, ix, i, j) = (yy / s, xx / s, yy % s, xx % s);
                    let want: f64 = (0..cin)
                        .map(|c| {
                            xv[((bi * cin + c) * h + iy) * w + ix]
                                * wv[((c * cout + o) * s + i) * s + j]
                        })
                        .sum();
                    let got = yv[((bi * cout + o) * h * s + yy) * w * s + xx];
                    assert!((got - want).abs() < 1e-12, "{got} vs {want}");
                }
            }
        }
    }
}

#[test]
fn batch_norm_gradcheck_train_and_eval() {
    for (train, shape) in [
        (true, vec![3, 4, 3, 5]),
        (false, vec![2, 4, 3, 3]),
        (true, vec![5, 4]),
        (false, vec![3, 4]),
        (true, vec![2, 4, 3, 2, 2]),
    ] {
        let (rep, names) = check_module(
            &|vb| BatchNorm::new(4, BatchNormConfig::default(), vb),
            &|m, x| m.forward_t(x, train),
            randn(&shape, 7),
            60,
            3,
        );
        assert_all_touched(&rep, &names);
    }
}

/// PyTorch's train step: normalise with the biased batch variance, update the running variance
/// with the unbiased one, `running = (1 − m)·running + m·batch`.
#[test]
fn batch_norm_statistics_follow_pytorch() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let cfg = BatchNormConfig::EPS1E3_MOM001;
    let bn = BatchNorm::new(2, cfg, VarBuilder::from_varmap(&vm, DType::F64, &dev)).unwrap();
    let x = Tensor::new(
        &[[[1.0f64, 2.0], [3.0, 6.0]], [[0.0, 4.0], [8.0, -4.0]]],
        &dev,
    )
    .unwrap()
    .reshape((2, 2, 2, 1))
    .unwrap(); // channel 0: 1,2,0,4; channel 1: 3,6,8,-4
    let y = bn.forward_t(&x, true).unwrap();
    let ch = |c: usize| -> Vec<f64> {
        y.narrow(1, c, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    for (c, vals) in [(0, [1.0, 2.0, 0.0, 4.0]), (1, [3.0, 6.0, 8.0, -4.0])] {
        let mean = vals.iter().sum::<f64>() / 4.0;
        let var_b = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 4.0;
        let got = ch(c);
        for (g, v) in got.iter().zip(vals) {
            let want = (v - mean) / (var_b + 1e-3).sqrt();
            assert!((g - want).abs() < 1e-12, "channel {c}: {g} vs {want}");
        }
        let rm: Vec<f64> = bn.running_mean().to_vec1().unwrap();
        let rv: Vec<f64> = bn.running_var().to_vec1().unwrap();
        assert!((rm[c] - 0.01 * mean).abs() < 1e-12);
        assert!((rv[c] - (0.99 + 0.01 * var_b * 4.0 / 3.0)).abs() < 1e-12);
    }
    // The running statistics live in the VarMap (they are saved with the model).
    let stored = vm.data().lock().unwrap()["running_mean"]
        .as_tensor()
        .to_vec1::<f64>()
        .unwrap();
    assert_eq!(stored, bn.running_mean().to_vec1::<f64>().unwrap());
    // Eval uses them and leaves them alone.
    let before: Vec<f64> = bn.running_var().to_vec1().unwrap();
    bn.forward_t(&x, false).unwrap();
    assert_eq!(before, bn.running_var().to_vec1::<f64>().unwrap());
    // One value per channel cannot be trained on, as in PyTorch.
    assert!(bn
        .forward_t(&x.narrow(0, 0, 1).unwrap().narrow(2, 0, 1).unwrap(), true)
        .is_err());
}

#[test]
fn frozen_batch_norm_is_eval_and_gets_no_gradient() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let mut bn = BatchNorm::new(
        3,
        BatchNormConfig::default(),
        VarBuilder::from_varmap(&vm, DType::F64, &dev),
    )
    .unwrap();
    bn.freeze();
    let x = Var::from_tensor(&randn(&[2, 3, 2, 2], 5)).unwrap();
    let y_train = bn.forward_t(x.as_tensor(), true).unwrap();
    let y_eval = bn.forward_t(x.as_tensor(), false).unwrap();
    assert_eq!(
        y_train.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
        y_eval.flatten_all().unwrap().to_vec1::<f64>().unwrap()
    );
    assert_eq!(bn.running_mean().to_vec1::<f64>().unwrap(), vec![0.0; 3]);
    let g = y_train.sum_all().unwrap().backward().unwrap();
    assert!(g.get(bn.weight().unwrap()).is_none());
    assert!(g.get(bn.bias().unwrap()).is_none());
    assert!(g.get(x.as_tensor()).is_some());
    assert_eq!(bn.num_params(), 6);
}

#[test]
fn frozen_conv_gets_no_gradient() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let mut c = Conv2d::new(
        2,
        3,
        3,
        Conv2dConfig::default().padding(1),
        VarBuilder::from_varmap(&vm, DType::F64, &dev),
    )
    .unwrap();
    c.freeze();
    let x = Var::from_tensor(&randn(&[1, 2, 4, 4], 6)).unwrap();
    let g = c
        .forward(x.as_tensor())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert!(g.get(c.weight()).is_none() && g.get(c.bias().unwrap()).is_none());
    assert!(g.get(x.as_tensor()).is_some());
    assert_eq!(c.num_params(), 2 * 3 * 9 + 3);
}

#[test]
fn mlp_and_se_layer_gradcheck() {
    let (rep, names) = check_module(
        &|vb| Mlp::new(27, 6, 5, vb),
        &|m, x| m.forward(x),
        randn(&[3, 27], 8),
        30,
        4,
    );
    assert_all_touched(&rep, &names);
    // SE: x ⊙ σ(expand(relu(reduce(x_se)))); x_se is built from the checked input so both
    // paths are exercised.
    let (rep, names) = check_module(
        &|vb| SeLayer::new(4, vb),
        &|m, x| {
            let x_se = x.mean_keepdim(3)?.mean_keepdim(2)?.affine(2.0, 0.1)?;
            m.forward(x, &x_se)
        },
        randn(&[2, 4, 3, 3], 9),
        40,
        5,
    );
    assert_all_touched(&rep, &names);
}

/// The lifting's softmax over the bins (dim 1), with `candle_nn::ops::softmax` (the
/// `softmax_last_dim` kernel has no gradient).
#[test]
fn softmax_over_channels_gradcheck() {
    let x = randn(&[2, 5, 3, 4], 10);
    check_gradients(
        |t| candle_nn::ops::softmax(&t[0], 1),
        &[x],
        &GradCheckConfig::default(),
    )
    .unwrap();
}

/// ASPP in training mode: the four atrous branches (dilations larger than the map, so most taps
/// read padding), the image-pooling branch (global mean → 1×1 conv → BN → ReLU → broadcast back,
/// the align_corners bilinear upsample of a 1×1 map) and the dropout (the module is rebuilt
/// from its seed for every evaluation, so the mask is fixed).
#[test]
fn aspp_gradcheck_train_mode() {
    let (rep, names) = check_module(
        &|vb| Aspp::new(3, 4, 0.5, 11, vb),
        &|m, x| m.forward_t(x, true),
        randn(&[2, 3, 5, 7], 13),
        25,
        8,
    );
    assert_all_touched(&rep, &names);
    // Dropout really is active in that forward (some outputs zeroed), and absent in eval.
    let vm = VarMap::new();
    let a = Aspp::new(
        3,
        4,
        0.5,
        11,
        VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu),
    )
    .unwrap();
    let x = randn(&[2, 3, 5, 7], 13);
    let feats = a.forward_features(&x, true).unwrap();
    let y = a.forward_t(&x, true).unwrap();
    let zeroed = (y
        .eq(0.0)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .sum_all()
        .unwrap())
    .to_scalar::<f64>()
    .unwrap();
    let zero_feats = (feats
        .eq(0.0)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .sum_all()
        .unwrap())
    .to_scalar::<f64>()
    .unwrap();
    assert!(zeroed > zero_feats, "dropout zeroed nothing");
    // aspp1 (1×1 + BN), aspp2..4 (3×3 + BN), image pooling (1×1 + BN), conv1 (5·4 → 4) + bn1.
    assert_eq!(
        a.num_params(),
        (3 * 4 + 8) + 3 * (4 * 3 * 9 + 8) + (3 * 4 + 8) + (20 * 4 + 8)
    );
}

#[test]
fn dcn_module_gradcheck() {
    // conv_offset starts at zero weights (mmcv); the checker gives it random biases, so the
    // offsets are fractional and every path is exercised.
    let (rep, names) = check_module(
        &|vb| DeformConv2dPack::new(4, 4, 3, 1, 1, 1, 2, 1, vb),
        &|m, x| m.forward(x),
        randn(&[1, 4, 5, 6], 11),
        40,
        6,
    );
    assert_all_touched(&rep, &names);
}

#[test]
fn dropout_is_seeded_scaled_and_differentiable() {
    let x = Tensor::ones((4, 1000), DType::F32, &Device::Cpu).unwrap();
    let d1 = Dropout::new(0.5, 7).unwrap();
    let d2 = Dropout::new(0.5, 7).unwrap();
    let a: Vec<f32> = d1
        .forward_t(&x, true)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let b: Vec<f32> = d2
        .forward_t(&x, true)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(a, b, "same seed, same mask");
    let c: Vec<f32> = d1
        .forward_t(&x, true)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_ne!(a, c, "the stream advances");
    assert!(a.iter().all(|&v| v == 0.0 || v == 2.0));
    let kept = a.iter().filter(|&&v| v > 0.0).count() as f64 / a.len() as f64;
    assert!((kept - 0.5).abs() < 0.04, "kept fraction {kept}");
    let e = d1.forward_t(&x, false).unwrap();
    assert_eq!(
        e.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        vec![1.0; 4000]
    );
    assert!(Dropout::new(1.5, 0).is_err());
    // Gradient with a fixed mask.
    let xs = randn(&[3, 4], 12);
    let mask = Dropout::new(0.3, 1).unwrap().next_mask(&xs).unwrap();
    check_gradients(
        |t| Dropout::forward_with_mask(&t[0], &mask),
        &[xs],
        &GradCheckConfig::default(),
    )
    .unwrap();
}

fn tiny_model(vb: VarBuilder) -> (Conv2d, BatchNorm) {
    (
        Conv2d::new(2, 3, 3, Conv2dConfig::default(), vb.pp("conv")).unwrap(),
        BatchNorm::new(3, BatchNormConfig::default(), vb.pp("bn")).unwrap(),
    )
}

#[test]
fn weights_loader_reports_every_problem() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let (conv, bn) = tiny_model(VarBuilder::from_varmap(&vm, DType::F32, &dev));
    let t = |shape: &[usize], v: f32| Tensor::full(v, shape, &dev).unwrap();
    let mut file: HashMap<String, Tensor> = HashMap::new();
    file.insert("conv.weight".into(), t(&[3, 2, 3, 3], 0.5));
    file.insert("conv.bias".into(), t(&[3], 0.25));
    for (k, v) in [
        ("weight", 2.0),
        ("bias", 1.0),
        ("running_mean", 3.0),
        ("running_var", 4.0),
    ] {
        file.insert(format!("bn.{k}"), t(&[3], v));
    }
    file.insert(
        "bn.num_batches_tracked".into(),
        Tensor::new(5i64, &dev).unwrap(),
    );
    let rep = load_tensors(&vm, &file, &LoadOptions::default(), "test file").unwrap();
    assert_eq!(rep.matched.len(), 6);
    assert!(
        rep.unexpected.is_empty(),
        "num_batches_tracked must be ignored"
    );
    assert_eq!(
        conv.weight()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        vec![0.5; 54]
    );
    assert_eq!(bn.running_var().to_vec1::<f32>().unwrap(), vec![4.0; 3]);

    // Missing, unexpected and mis-shaped keys are all named, with both shapes.
    let mut bad = file.clone();
    bad.remove("bn.bias");
    bad.insert("fc.weight".into(), t(&[2, 2], 0.0));
    bad.insert("conv.weight".into(), t(&[3, 2, 5, 5], 0.0));
    let err = load_tensors(&vm, &bad, &LoadOptions::default(), "bad.safetensors").unwrap_err();
    let msg = err.to_string();
    for needle in [
        "bad.safetensors",
        "bn.bias",
        "fc.weight",
        "conv.weight",
        "[3, 2, 3, 3]",
        "[3, 2, 5, 5]",
    ] {
        assert!(msg.contains(needle), "`{needle}` not in: {msg}");
    }
    match err {
        WeightsError::Mismatch { report, .. } => {
            assert_eq!(report.missing, vec!["bn.bias".to_string()]);
            assert_eq!(report.unexpected, vec!["fc.weight".to_string()]);
            assert_eq!(report.shape_mismatch.len(), 1);
        }
        e => panic!("unexpected error {e}"),
    }
    // Nothing was written by the failed load.
    assert_eq!(
        conv.weight()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        vec![0.5; 54]
    );

    // Prefix mapping and a lenient load (a torchvision file carries an `fc` head).
    let vm2 = VarMap::new();
    let _m = tiny_model(VarBuilder::from_varmap(&vm2, DType::F32, &dev).pp("img_backbone"));
    let mut with_fc = file.clone();
    with_fc.insert("fc.weight".into(), t(&[2, 2], 0.0));
    let opts = LoadOptions {
        model_prefix: "img_backbone.".into(),
        reject_unexpected: false,
        ..Default::default()
    };
    let rep = load_tensors(&vm2, &with_fc, &opts, "tv").unwrap();
    assert_eq!(rep.matched.len(), 6);
    assert_eq!(rep.unexpected, vec!["fc.weight".to_string()]);
}
