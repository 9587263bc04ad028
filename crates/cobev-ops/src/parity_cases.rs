//! The cases on which every op's device-generic path is held to its CPU kernels: the test
//! `tests/generic_paths.rs` runs them on the CPU (generic path forced), `cobev device-check`
//! runs them on a GPU against the CPU. Inputs are f64 on the host; a runner converts them.

use std::sync::Arc;

use candle_core::{Device, Result, Tensor};

use crate::channel_affine::{channel_affine, channel_affine_relu};
use crate::channel_moments::channel_moments;
use crate::conv2d::{conv2d, conv_transpose2d, Conv2dParams, ConvTranspose2dParams};
use crate::conv3d::{conv3d, Conv3dConfig};
use crate::dcn::{deform_conv2d, DeformConv2dConfig};
use crate::gradcheck::{seeded_randn, seeded_uniform};
use crate::maxpool::{max_pool2d, MaxPool2dConfig};
use crate::relu::relu;
use crate::voxel_pooling::{voxel_pooling, PoolingPlan, DROPPED};

/// An op applied to its inputs.
pub type OpFn = Box<dyn Fn(&[Tensor]) -> Result<Tensor> + Send + Sync>;

/// One op on one input.
pub struct OpCase {
    pub name: String,
    /// f64 on the CPU.
    pub inputs: Vec<Tensor>,
    pub run: OpFn,
    /// Allowed `PathDiff::max_rel` in f32 on the CPU (f64: 1e-10). Reductions and overlapping
    /// gradients sum in another order on the two paths.
    pub f32_rel: f64,
}

fn randn(shape: &[usize], seed: u64) -> Result<Tensor> {
    seeded_randn(shape, seed, &Device::Cpu)
}

fn case(name: String, inputs: Vec<Tensor>, f32_rel: f64, run: OpFn) -> OpCase {
    OpCase {
        name,
        inputs,
        run,
        f32_rel,
    }
}

/// A deterministic pooling plan with dropped points and voxels that collect several points.
pub fn test_plans(
    b: usize,
    views: usize,
    bins: usize,
    pixels: usize,
    voxels: usize,
) -> Result<Vec<Arc<PoolingPlan>>> {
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
            Ok(Arc::new(PoolingPlan::new(index, bins, pixels, voxels)?))
        })
        .collect()
}

/// DCN inputs: offsets up to ±4 px (as the fixture's), so samples leave the image.
pub fn dcn_inputs(
    b: usize,
    c: usize,
    hw: (usize, usize),
    o: usize,
    cfg: &DeformConv2dConfig,
    seed: u64,
) -> Result<Vec<Tensor>> {
    let (ho, wo) = cfg.output_size(hw, (3, 3))?;
    Ok(vec![
        randn(&[b, c, hw.0, hw.1], seed)?,
        seeded_uniform(
            &[b, 2 * cfg.deform_groups * 9, ho, wo],
            -4.0,
            4.0,
            seed + 2,
            &Device::Cpu,
        )?,
        randn(&[o, c / cfg.groups, 3, 3], seed + 1)?,
    ])
}

/// Every op of the crate, with the configurations CoBEV uses and a few more.
pub fn op_cases() -> Result<Vec<OpCase>> {
    let mut cases = Vec::new();
    // Away from the kink, so that f32 rounding cannot flip a sign between the two paths.
    let x = randn(&[2, 5, 6, 7], 1)?;
    let x = (x.sign()? * 0.05 + &x)?;
    cases.push(case(
        "relu".into(),
        vec![x.clone()],
        0.0,
        Box::new(|v| relu(&v[0])),
    ));
    let st = vec![x, randn(&[5], 2)?, randn(&[5], 3)?];
    cases.push(case(
        "channel_affine".into(),
        st.clone(),
        1e-5,
        Box::new(|v| channel_affine(&v[0], &v[1], &v[2])),
    ));
    cases.push(case(
        "channel_affine_relu".into(),
        st,
        1e-5,
        Box::new(|v| channel_affine_relu(&v[0], &v[1], &v[2])),
    ));
    cases.push(case(
        "channel_moments [2,3,4,5,2]".into(),
        vec![randn(&[2, 3, 4, 5, 2], 4)?],
        1e-5,
        Box::new(|v| channel_moments(&v[0])),
    ));

    let xp = randn(&[2, 3, 11, 14], 5)?;
    // After a ReLU about half of each window is zero: ties, which go to the first element.
    let xr = xp.relu()?;
    for cfg in [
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
    ] {
        for (what, input) in [("", &xp), (" after ReLU", &xr)] {
            // Values are exact; overlapping windows sum an element's gradient in another order.
            cases.push(case(
                format!(
                    "max_pool2d k{} s{} p{}{what}",
                    cfg.kernel, cfg.stride, cfg.padding
                ),
                vec![input.clone()],
                1e-6,
                Box::new(move |v| max_pool2d(&v[0], &cfg)),
            ));
        }
    }

    let xc = randn(&[2, 8, 13, 11], 7)?;
    for p in [
        Conv2dParams::new(1, 1, 1, 1),
        Conv2dParams::new(1, 2, 1, 1),
        Conv2dParams::new(3, 1, 3, 1), // ASPP's dilated branch
        Conv2dParams::new(1, 1, 1, 4),
        Conv2dParams {
            padding: [1, 2],
            stride: [2, 1],
            dilation: [1, 2],
            groups: 2,
        },
    ] {
        cases.push(case(
            format!("conv2d {p:?}"),
            vec![
                xc.clone(),
                randn(&[8, 8 / p.groups, 3, 3], 8)?,
                randn(&[8], 9)?,
            ],
            1e-5,
            Box::new(move |v| conv2d(&v[0], &v[1], Some(&v[2]), &p)),
        ));
    }
    // SECONDFPN's up-sampling deconv (k = s = 2) and a general one.
    let xt = randn(&[2, 6, 5, 4], 10)?;
    for (p, k) in [
        (ConvTranspose2dParams::new(0, 0, 2, 1), 2),
        (ConvTranspose2dParams::new(1, 1, 2, 1), 3),
    ] {
        cases.push(case(
            format!("conv_transpose2d k{k} {p:?}"),
            vec![xt.clone(), randn(&[6, 4, k, k], 11)?],
            1e-5,
            Box::new(move |v| conv_transpose2d(&v[0], &v[1], None, &p)),
        ));
    }

    // Z = 8 with 3 taps: the checkpointed node on the kernels' side, plain autograd through
    // stock conv2d on the generic side.
    let (x3, w3, b3) = (
        randn(&[2, 4, 6, 5, 8], 12)?,
        randn(&[3, 4, 3, 3, 3], 13)?,
        randn(&[3], 14)?,
    );
    for cfg in [
        Conv3dConfig::uniform(1, 1),
        Conv3dConfig::uniform(2, 1),
        Conv3dConfig {
            stride: [1, 2, 1],
            padding: [1, 0, 2],
        },
    ] {
        cases.push(case(
            format!("conv3d {cfg:?}"),
            vec![x3.clone(), w3.clone(), b3.clone()],
            1e-5,
            Box::new(move |v| conv3d(&v[0], &v[1], Some(&v[2]), cfg)),
        ));
    }

    for cfg in [
        DeformConv2dConfig::square(1, 1, 1, 4, 1), // DepthHeightNet's DCN
        DeformConv2dConfig::square(2, 1, 1, 1, 2),
        DeformConv2dConfig::square(1, 2, 2, 2, 2),
    ] {
        cases.push(case(
            format!("deform_conv2d {cfg:?}"),
            dcn_inputs(2, 8, (9, 11), 8, &cfg, 20)?,
            1e-5,
            Box::new(move |v| deform_conv2d(&v[0], &v[1], &v[2], &cfg)),
        ));
    }

    let (b, bins, c, h, w, voxels) = (2, 6, 5, 4, 3, 17);
    let plans = test_plans(b, 1, bins, h * w, voxels)?;
    cases.push(case(
        "voxel_pooling".into(),
        vec![
            seeded_uniform(&[b, 1, bins, h, w], 0.0, 1.0, 40, &Device::Cpu)?,
            randn(&[b, 1, c, h, w], 41)?,
        ],
        1e-5,
        Box::new(move |v| voxel_pooling(&v[0], &v[1], &plans)),
    ));
    Ok(cases)
}
