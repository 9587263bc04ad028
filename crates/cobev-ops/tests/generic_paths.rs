//! The device-generic path of every op (what a GPU runs, `cobev_ops::dispatch`) against the CPU
//! kernels, on the CPU: values and gradients for one random cotangent, in f64 and f32, plus
//! finite-difference checks of the compositions that have no kernel-side twin to lean on.
//!
//! The path is a process-wide switch, so every test here holds [`PATH_LOCK`] while it flips it.

use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Result, Tensor};
use cobev_ops::channel_affine::{channel_affine, channel_affine_relu};
use cobev_ops::channel_moments::channel_moments;
use cobev_ops::conv2d::{conv2d, conv_transpose2d, Conv2dParams, ConvTranspose2dParams};
use cobev_ops::conv3d::{conv3d, Conv3dConfig};
use cobev_ops::dcn::{deform_conv2d, deform_conv2d_generic, DeformConv2dConfig};
use cobev_ops::dispatch::{set_ops_path, OpsPath};
use cobev_ops::gradcheck::{
    check_gradients, compare_paths, seeded_randn, seeded_uniform, GradCheckConfig,
};
use cobev_ops::maxpool::{max_pool2d, max_pool2d_generic, MaxPool2dConfig};
use cobev_ops::relu::relu;
use cobev_ops::voxel_pooling::{voxel_pooling, voxel_pooling_generic, PoolingPlan, DROPPED};

static PATH_LOCK: Mutex<()> = Mutex::new(());

/// `f` through the kernels and through the generic path, compared (f64: 1e-10 of the scale, f32:
/// `f32_rel`), for the inputs in f64 and converted to f32.
fn kernels_vs_generic<F>(what: &str, f: F, inputs: &[Tensor], f32_rel: f64)
where
    F: Fn(&[Tensor]) -> Result<Tensor>,
{
    let _guard = PATH_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let kernels = |xs: &[Tensor]| {
        set_ops_path(OpsPath::Kernels);
        f(xs)
    };
    let generic = |xs: &[Tensor]| {
        set_ops_path(OpsPath::Generic);
        let y = f(xs);
        set_ops_path(OpsPath::Kernels);
        y
    };
    for (dtype, rel) in [(DType::F64, 1e-10), (DType::F32, f32_rel)] {
        let xs: Vec<Tensor> = inputs.iter().map(|x| x.to_dtype(dtype).unwrap()).collect();
        let d = compare_paths(kernels, generic, &xs, &Device::Cpu, 7).unwrap();
        assert!(
            d.max_rel() <= rel,
            "{what} {dtype:?}: generic path differs from the kernels by {:.3e} of the scale \
             (allowed {rel:.0e}): {d:?}",
            d.max_rel()
        );
    }
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    seeded_randn(shape, seed, &Device::Cpu).unwrap()
}

#[test]
fn relu_and_the_batchnorm_ops() {
    // Away from the kink so that f32 rounding cannot flip a sign between the two paths.
    let x = randn(&[2, 5, 6, 7], 1);
    let x = (x.sign().unwrap() * 0.05 + &x).unwrap();
    kernels_vs_generic("relu", |v| relu(&v[0]), std::slice::from_ref(&x), 0.0);
    let (s, t) = (randn(&[5], 2), randn(&[5], 3));
    let inputs = [x.clone(), s, t];
    kernels_vs_generic(
        "channel_affine",
        |v| channel_affine(&v[0], &v[1], &v[2]),
        &inputs,
        1e-5,
    );
    kernels_vs_generic(
        "channel_affine_relu",
        |v| channel_affine_relu(&v[0], &v[1], &v[2]),
        &inputs,
        1e-5,
    );
    // 5-D (the BatchNorm3d of the fusion), and the statistics.
    let x5 = randn(&[2, 3, 4, 5, 2], 4);
    kernels_vs_generic("channel_moments", |v| channel_moments(&v[0]), &[x5], 1e-5);
}

#[test]
fn max_pool_with_padding_strides_and_ties() {
    let configs = [
        MaxPool2dConfig::RESNET_STEM,
        MaxPool2dConfig {
            kernel: 2,
            stride: 2,
            padding: 0,
        },
        MaxPool2dConfig {
            kernel: 3,
            stride: 1,
            padding: 1,
        },
        MaxPool2dConfig {
            kernel: 5,
            stride: 3,
            padding: 2,
        },
    ];
    let x = randn(&[2, 3, 11, 14], 5);
    // After a ReLU about half the window is zero: ties, which go to the first element.
    let xr = x.relu().unwrap();
    for cfg in configs {
        for input in [&x, &xr] {
            kernels_vs_generic(
                &format!("max_pool2d {cfg:?}"),
                |v| max_pool2d(&v[0], &cfg),
                std::slice::from_ref(input),
                // Values are exact; overlapping windows sum an element's gradient in another order.
                1e-6,
            );
        }
    }
    // The composition's own gradient against finite differences (distinct values, no ties).
    let cfg = GradCheckConfig::default();
    check_gradients(
        |v| max_pool2d_generic(&v[0], &MaxPool2dConfig::RESNET_STEM),
        &[randn(&[1, 2, 7, 9], 6)],
        &cfg,
    )
    .unwrap();
}

#[test]
fn conv2d_and_transposed_conv() {
    let x = randn(&[2, 8, 13, 11], 7);
    for (p, groups) in [
        (Conv2dParams::new(1, 1, 1, 1), 1),
        (Conv2dParams::new(1, 2, 1, 1), 1),
        (Conv2dParams::new(3, 1, 3, 1), 1), // ASPP's dilated branch
        (Conv2dParams::new(1, 1, 1, 4), 4),
        (
            Conv2dParams {
                padding: [1, 2],
                stride: [2, 1],
                dilation: [1, 2],
                groups: 2,
            },
            2,
        ),
    ] {
        let w = randn(&[8, 8 / groups, 3, 3], 8);
        let b = randn(&[8], 9);
        kernels_vs_generic(
            &format!("conv2d {p:?}"),
            |v| conv2d(&v[0], &v[1], Some(&v[2]), &p),
            &[x.clone(), w, b],
            1e-5,
        );
    }
    // SECONDFPN's up-sampling deconv (k = s = 2) and a general one.
    let xt = randn(&[2, 6, 5, 4], 10);
    for p in [
        ConvTranspose2dParams::new(0, 0, 2, 1),
        ConvTranspose2dParams::new(1, 1, 2, 1),
    ] {
        let k = if p.stride[0] == 2 && p.padding[0] == 0 {
            2
        } else {
            3
        };
        let w = randn(&[6, 4, k, k], 11);
        kernels_vs_generic(
            &format!("conv_transpose2d {p:?}"),
            |v| conv_transpose2d(&v[0], &v[1], None, &p),
            &[xt.clone(), w],
            1e-5,
        );
    }
}

#[test]
fn conv3d_checkpointed_and_composed() {
    // Z = 8 with a 3-tap kernel: the checkpointed node on the kernels' side, plain autograd
    // through candle's conv2d on the generic side.
    let x = randn(&[2, 4, 6, 5, 8], 12);
    let w = randn(&[3, 4, 3, 3, 3], 13);
    let b = randn(&[3], 14);
    for cfg in [
        Conv3dConfig::uniform(1, 1),
        Conv3dConfig::uniform(2, 1),
        Conv3dConfig {
            stride: [1, 2, 1],
            padding: [1, 0, 2],
        },
    ] {
        kernels_vs_generic(
            &format!("conv3d {cfg:?}"),
            |v| conv3d(&v[0], &v[1], Some(&v[2]), cfg),
            &[x.clone(), w.clone(), b.clone()],
            1e-5,
        );
    }
}

fn dcn_inputs(
    b: usize,
    c: usize,
    hw: (usize, usize),
    o: usize,
    cfg: &DeformConv2dConfig,
    seed: u64,
) -> [Tensor; 3] {
    let x = randn(&[b, c, hw.0, hw.1], seed);
    let w = randn(&[o, c / cfg.groups, 3, 3], seed + 1);
    let (ho, wo) = cfg.output_size(hw, (3, 3)).unwrap();
    // Offsets up to ±4 px (as the fixture's): samples leave the image and cross corners.
    let off = seeded_uniform(
        &[b, 2 * cfg.deform_groups * 9, ho, wo],
        -4.0,
        4.0,
        seed + 2,
        &Device::Cpu,
    )
    .unwrap();
    [x, off, w]
}

#[test]
fn deformable_conv() {
    for cfg in [
        DeformConv2dConfig::square(1, 1, 1, 4, 1), // DepthHeightNet's DCN
        DeformConv2dConfig::square(2, 1, 1, 1, 2),
        DeformConv2dConfig::square(1, 2, 2, 2, 2),
    ] {
        let inputs = dcn_inputs(2, 8, (9, 11), 8, &cfg, 20);
        kernels_vs_generic(
            &format!("deform_conv2d {cfg:?}"),
            |v| deform_conv2d(&v[0], &v[1], &v[2], &cfg),
            &inputs,
            1e-5,
        );
    }
    // The composition's gradient against finite differences. Offsets stay 0.1 px or more away
    // from integers (where the bilinear weights have kinks).
    let cfg = DeformConv2dConfig::square(1, 1, 1, 2, 1);
    let [x, off, w] = dcn_inputs(1, 4, (5, 6), 4, &cfg, 30);
    let frac = (&off - off.floor().unwrap()).unwrap();
    let off = (off.floor().unwrap() + frac.affine(0.8, 0.1).unwrap()).unwrap();
    check_gradients(
        |v| deform_conv2d_generic(&v[0], &v[1], &v[2], &cfg),
        &[x, off, w],
        &GradCheckConfig::default(),
    )
    .unwrap();
}

/// A plan with dropped points and voxels that collect several points.
fn plans(
    b: usize,
    views: usize,
    bins: usize,
    pixels: usize,
    voxels: usize,
) -> Vec<Arc<PoolingPlan>> {
    (0..b)
        .map(|s| {
            let index = (0..views)
                .map(|v| {
                    (0..bins * pixels)
                        .map(|i| {
                            let h = (i * 2654435761 + s * 97 + v * 31) % (voxels + voxels / 3);
                            if h >= voxels {
                                DROPPED
                            } else {
                                h as u32
                            }
                        })
                        .collect()
                })
                .collect();
            Arc::new(PoolingPlan::new(index, bins, pixels, voxels).unwrap())
        })
        .collect()
}

#[test]
fn voxel_pooling_kernels_and_generic() {
    let (b, v, bins, c, h, w, voxels) = (2, 1, 6, 5, 4, 3, 17);
    let pl = plans(b, v, bins, h * w, voxels);
    let prob = seeded_uniform(&[b, v, bins, h, w], 0.0, 1.0, 40, &Device::Cpu).unwrap();
    let ctx = randn(&[b, v, c, h, w], 41);
    kernels_vs_generic(
        "voxel_pooling",
        |x| voxel_pooling(&x[0], &x[1], &pl),
        &[prob.clone(), ctx.clone()],
        1e-5,
    );
    check_gradients(
        |x| voxel_pooling_generic(&x[0], &x[1], &pl),
        &[prob, ctx],
        &GradCheckConfig::default(),
    )
    .unwrap();
}
