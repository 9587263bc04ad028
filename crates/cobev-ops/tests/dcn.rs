//! Deformable convolution (DCNv1): parity with the reference fixture (`fixtures/dcn`, mmcv
//! `DeformConv2dPack` computed by torchvision), equality with a plain convolution at zero
//! offsets, and finite-difference gradient checks in f64.

use candle_core::{DType, Device, Tensor, Var};
use cobev_ops::dcn::{deform_conv2d, DeformConv2dConfig};
use cobev_ops::gradcheck::{check_gradients, seeded_randn, seeded_uniform, GradCheckConfig};
use cobev_testkit::fixtures::fixture_path;
use std::collections::HashMap;

fn load(rel: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture_path(rel), &Device::Cpu).unwrap()
}

/// (max |a − b|, max |a − b| / max |b|).
fn errors(a: &Tensor, b: &Tensor) -> (f64, f64) {
    assert_eq!(a.dims(), b.dims());
    let a: Vec<f64> = a
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let b: Vec<f64> = b
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let max_abs = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    let scale = b.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1e-30);
    (max_abs, max_abs / scale)
}

fn assert_close(name: &str, a: &Tensor, b: &Tensor, rel: f64) {
    let (abs, r) = errors(a, b);
    println!("{name}: max abs {abs:.3e}, rel (to max |ref|) {r:.3e}");
    assert!(
        r <= rel,
        "{name}: max abs error {abs:.3e} = {r:.3e} of the reference's max"
    );
}

fn fixture_cfg() -> DeformConv2dConfig {
    DeformConv2dConfig::square(1, 1, 1, 4, 1)
}

fn conv_offset(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    x.conv2d(w, 1, 1, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, 18, 1, 1)).unwrap())
        .unwrap()
}

#[test]
fn fixture_forward_and_functional_gradients() {
    let w = load("reference/dcn/weights.safetensors");
    let i = load("reference/dcn/inputs.safetensors");
    let o = load("reference/dcn/outputs.safetensors");
    let x = &i["x"];
    let offset = conv_offset(x, &w["conv_offset.weight"], &w["conv_offset.bias"]);
    assert_close("offset", &offset, &o["offset"], 1e-5);

    // Functional gradients: offset is an independent input.
    let xv = Var::from_tensor(x).unwrap();
    let ov = Var::from_tensor(&o["offset"]).unwrap();
    let wv = Var::from_tensor(&w["weight"]).unwrap();
    let out = deform_conv2d(
        xv.as_tensor(),
        ov.as_tensor(),
        wv.as_tensor(),
        &fixture_cfg(),
    )
    .unwrap();
    assert_close("out", &out, &o["out"], 1e-5);
    for (suffix, loss) in [
        ("sum", out.sum_all().unwrap()),
        ("cot", (&out * &i["cotangent"]).unwrap().sum_all().unwrap()),
    ] {
        let g = loss.backward().unwrap();
        assert_close(
            &format!("grad_x_{suffix}"),
            g.get(xv.as_tensor()).unwrap(),
            &o[&format!("grad_x_{suffix}")],
            1e-5,
        );
        assert_close(
            &format!("grad_weight_{suffix}"),
            g.get(wv.as_tensor()).unwrap(),
            &o[&format!("grad_weight_{suffix}")],
            1e-5,
        );
        assert_close(
            &format!("grad_offset_{suffix}"),
            g.get(ov.as_tensor()).unwrap(),
            &o[&format!("grad_offset_{suffix}")],
            1e-5,
        );
    }
}

#[test]
fn fixture_module_gradients_through_conv_offset() {
    let w = load("reference/dcn/weights.safetensors");
    let i = load("reference/dcn/inputs.safetensors");
    let o = load("reference/dcn/outputs.safetensors");
    let xv = Var::from_tensor(&i["x"]).unwrap();
    let wv = Var::from_tensor(&w["weight"]).unwrap();
    let owv = Var::from_tensor(&w["conv_offset.weight"]).unwrap();
    let obv = Var::from_tensor(&w["conv_offset.bias"]).unwrap();
    let offset = conv_offset(xv.as_tensor(), owv.as_tensor(), obv.as_tensor());
    let out = deform_conv2d(xv.as_tensor(), &offset, wv.as_tensor(), &fixture_cfg()).unwrap();
    assert_close("module out", &out, &o["out"], 1e-5);
    let g = out.sum_all().unwrap().backward().unwrap();
    for (name, v) in [
        ("module_grad_x_total_sum", &xv),
        ("module_grad_weight_sum", &wv),
        ("module_grad_conv_offset_weight_sum", &owv),
        ("module_grad_conv_offset_bias_sum", &obv),
    ] {
        assert_close(name, g.get(v.as_tensor()).unwrap(), &o[name], 1e-5);
    }
}

/// With zero offsets every tap samples its grid point exactly: a plain (grouped, strided,
/// dilated) convolution.
#[test]
fn zero_offsets_equal_plain_convolution() {
    let dev = Device::Cpu;
    for (cin, cout, h, w, k, stride, pad, dil, groups) in [
        (8, 8, 7, 9, 3, 1, 1, 1, 4),
        (6, 4, 9, 8, 3, 2, 1, 1, 2),
        (4, 6, 10, 11, 3, 1, 2, 2, 1),
        (3, 5, 6, 7, 1, 1, 0, 1, 1),
        (4, 4, 8, 8, 5, 2, 2, 1, 1),
    ] {
        let x = seeded_randn(&[2, cin, h, w], 1, &dev).unwrap();
        let wt = seeded_randn(&[cout, cin / groups, k, k], 2, &dev).unwrap();
        let cfg = DeformConv2dConfig::square(stride, pad, dil, groups, 1);
        let (ho, wo) = cfg.output_size((h, w), (k, k)).unwrap();
        let off = Tensor::zeros((2, 2 * k * k, ho, wo), DType::F64, &dev).unwrap();
        let got = deform_conv2d(&x, &off, &wt, &cfg).unwrap();
        let want = x.conv2d(&wt, pad, stride, dil, groups).unwrap();
        let (abs, _) = errors(&got, &want);
        assert!(
            abs < 1e-12,
            "k{k} s{stride} p{pad} d{dil} g{groups}: max diff {abs:e}"
        );
        // Integer offsets shift the sampling grid exactly: offset (dy, dx) = (1, 0) on every tap
        // equals the plain conv (padding 0) of the zero-padded input shifted up by one row.
        let mut ov = vec![0f64; 2 * k * k * ho * wo * 2];
        for b in 0..2 {
            for t in 0..k * k {
                for p in 0..ho * wo {
                    ov[((b * k * k + t) * 2) * ho * wo + p] = 1.0;
                }
            }
        }
        let off1 = Tensor::from_vec(ov, (2, 2 * k * k, ho, wo), &dev).unwrap();
        let got1 = deform_conv2d(&x, &off1, &wt, &cfg).unwrap();
        let xp = x
            .pad_with_zeros(2, pad, pad)
            .unwrap()
            .pad_with_zeros(3, pad, pad)
            .unwrap();
        let shifted = xp
            .narrow(2, 1, h + 2 * pad - 1)
            .unwrap()
            .pad_with_zeros(2, 0, 1)
            .unwrap();
        let want1 = shifted.conv2d(&wt, 0, stride, dil, groups).unwrap();
        let (abs1, _) = errors(&got1, &want1);
        assert!(abs1 < 1e-12, "shifted: max diff {abs1:e}");
    }
}

/// f32 and f64 give the same result (the f32 path is the training path).
#[test]
fn f32_matches_f64() {
    let dev = Device::Cpu;
    let x = seeded_randn(&[1, 8, 9, 10], 3, &dev).unwrap();
    let off = (seeded_randn(&[1, 18, 9, 10], 4, &dev).unwrap() * 1.5).unwrap();
    let wt = seeded_randn(&[8, 2, 3, 3], 5, &dev).unwrap();
    let cfg = DeformConv2dConfig::square(1, 1, 1, 4, 1);
    let a = deform_conv2d(&x, &off, &wt, &cfg).unwrap();
    let f = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
    let b = deform_conv2d(&f(&x), &f(&off), &f(&wt), &cfg).unwrap();
    let (_, rel) = errors(&b, &a);
    assert!(rel < 1e-5, "f32 vs f64 relative error {rel:e}");
}

#[allow(clippy::too_many_arguments)]
fn gradcheck_case(
    b: usize,
    cin: usize,
    cout: usize,
    hw: (usize, usize),
    k: usize,
    cfg: DeformConv2dConfig,
    offset_scale: f64,
    seed: u64,
) {
    let dev = Device::Cpu;
    let (ho, wo) = cfg.output_size(hw, (k, k)).unwrap();
    let x = seeded_randn(&[b, cin, hw.0, hw.1], seed, &dev).unwrap();
    // Offsets with fractional parts away from integers (the bilinear kinks), some large enough
    // to leave the image.
    let frac = seeded_uniform(
        &[b, 2 * cfg.deform_groups * k * k, ho, wo],
        0.1,
        0.9,
        seed + 1,
        &dev,
    )
    .unwrap();
    let whole = (seeded_randn(frac.dims(), seed + 2, &dev).unwrap() * offset_scale)
        .unwrap()
        .round()
        .unwrap();
    let off = (whole + frac).unwrap();
    let wt = seeded_randn(&[cout, cin / cfg.groups, k, k], seed + 3, &dev).unwrap();
    let rep = check_gradients(
        |t| deform_conv2d(&t[0], &t[1], &t[2], &cfg),
        &[x, off, wt],
        &GradCheckConfig {
            atol: 1e-7,
            rtol: 1e-6,
            ..Default::default()
        },
    )
    .unwrap();
    println!("{cfg:?}: {rep:?}");
    for r in &rep.inputs {
        assert!(r.max_abs_grad > 1e-3, "a gradient is all zero: {rep:?}");
    }
}

#[test]
fn gradcheck_grouped_like_depth_height_net() {
    gradcheck_case(
        2,
        8,
        8,
        (5, 6),
        3,
        DeformConv2dConfig::square(1, 1, 1, 4, 1),
        1.5,
        10,
    );
}

#[test]
fn gradcheck_strided_dilated_deform_groups() {
    gradcheck_case(
        1,
        4,
        6,
        (7, 6),
        3,
        DeformConv2dConfig::square(2, 2, 2, 2, 2),
        2.0,
        20,
    );
}

#[test]
fn gradcheck_offsets_leaving_the_image() {
    gradcheck_case(
        1,
        3,
        2,
        (4, 5),
        3,
        DeformConv2dConfig::square(1, 0, 1, 1, 1),
        4.0,
        30,
    );
}

#[test]
fn bad_shapes_are_errors() {
    let dev = Device::Cpu;
    let x = Tensor::zeros((1, 8, 6, 6), DType::F32, &dev).unwrap();
    let wt = Tensor::zeros((8, 2, 3, 3), DType::F32, &dev).unwrap();
    let cfg = DeformConv2dConfig::square(1, 1, 1, 4, 1);
    let wrong_off = Tensor::zeros((1, 18, 5, 6), DType::F32, &dev).unwrap();
    let e = deform_conv2d(&x, &wrong_off, &wt, &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("offset must be"), "{e}");
    let off = Tensor::zeros((1, 18, 6, 6), DType::F32, &dev).unwrap();
    let e = deform_conv2d(&x, &off, &wt, &DeformConv2dConfig::square(1, 1, 1, 3, 1))
        .unwrap_err()
        .to_string();
    assert!(e.contains("divisible by groups"), "{e}");
    let e = deform_conv2d(&x, &off, &wt.to_dtype(DType::F64).unwrap(), &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("f32 or all f64"), "{e}");
}
