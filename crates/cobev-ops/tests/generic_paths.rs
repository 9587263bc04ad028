//! The device-generic path of every op (what a GPU runs, `cobev_ops::dispatch`) against the CPU
//! kernels, on the CPU: values and gradients for one random cotangent, in f64 and f32, on
//! `cobev_ops::parity_cases` (which `cobev device-check` runs on a GPU), plus finite-difference
//! checks of the compositions that the kernels' own checks do not cover.
//!
//! The path is a process-wide switch, so every test here holds [`PATH_LOCK`] while it flips it.

use std::sync::Mutex;

use candle_core::{DType, Device, Result, Tensor};
use cobev_ops::dcn::{deform_conv2d_generic, DeformConv2dConfig};
use cobev_ops::dispatch::{set_ops_path, OpsPath};
use cobev_ops::gradcheck::{
    check_gradients, compare_paths, seeded_randn, seeded_uniform, GradCheckConfig,
};
use cobev_ops::maxpool::{max_pool2d_generic, MaxPool2dConfig};
use cobev_ops::parity_cases::{dcn_inputs, op_cases, test_plans};
use cobev_ops::voxel_pooling::voxel_pooling_generic;

static PATH_LOCK: Mutex<()> = Mutex::new(());

#[test]
fn every_op_case_matches_the_kernels() {
    let _guard = PATH_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let cases = op_cases().unwrap();
    assert!(cases.len() >= 25, "{} cases", cases.len());
    for case in &cases {
        let kernels = |xs: &[Tensor]| {
            set_ops_path(OpsPath::Kernels);
            (case.run)(xs)
        };
        // The backward of the generic graph is stock candle autograd: no dispatch happens in it.
        let generic = |xs: &[Tensor]| {
            set_ops_path(OpsPath::Generic);
            let y = (case.run)(xs);
            set_ops_path(OpsPath::Kernels);
            y
        };
        for (dtype, rel) in [(DType::F64, 1e-10), (DType::F32, case.f32_rel)] {
            let xs: Vec<Tensor> = case
                .inputs
                .iter()
                .map(|x| x.to_dtype(dtype).unwrap())
                .collect();
            let d = compare_paths(kernels, generic, &xs, &Device::Cpu, 7).unwrap();
            assert!(
                d.max_rel() <= rel,
                "{} {dtype:?}: the generic path differs from the kernels by {:.3e} of the scale \
                 (allowed {rel:.0e}): {d:?}",
                case.name,
                d.max_rel()
            );
        }
    }
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    seeded_randn(shape, seed, &Device::Cpu).unwrap()
}

#[test]
fn generic_max_pool_gradient_matches_finite_differences() {
    // Distinct values, no ties.
    check_gradients(
        |v: &[Tensor]| -> Result<Tensor> {
            max_pool2d_generic(&v[0], &MaxPool2dConfig::RESNET_STEM)
        },
        &[randn(&[1, 2, 7, 9], 6)],
        &GradCheckConfig::default(),
    )
    .unwrap();
}

#[test]
fn generic_dcn_gradient_matches_finite_differences() {
    let cfg = DeformConv2dConfig::square(1, 1, 1, 2, 1);
    let v = dcn_inputs(1, 4, (5, 6), 4, &cfg, 30).unwrap();
    // Sample coordinates 0.1 px or more away from integers, where the bilinear weights kink.
    let frac = (&v[1] - v[1].floor().unwrap()).unwrap();
    let off = (v[1].floor().unwrap() + frac.affine(0.8, 0.1).unwrap()).unwrap();
    check_gradients(
        |v| deform_conv2d_generic(&v[0], &v[1], &v[2], &cfg),
        &[v[0].clone(), off, v[2].clone()],
        &GradCheckConfig::default(),
    )
    .unwrap();
}

#[test]
fn generic_voxel_pooling_gradient_matches_finite_differences() {
    let plans = test_plans(2, 1, 6, 12, 17).unwrap();
    let prob = seeded_uniform(&[2, 1, 6, 4, 3], 0.0, 1.0, 40, &Device::Cpu).unwrap();
    check_gradients(
        |x| voxel_pooling_generic(&x[0], &x[1], &plans),
        &[prob, randn(&[2, 1, 5, 4, 3], 41)],
        &GradCheckConfig::default(),
    )
    .unwrap();
}

#[test]
fn the_switch_reads_cobev_ops_and_rejects_typos() {
    assert_eq!("generic".parse::<OpsPath>().unwrap(), OpsPath::Generic);
    assert_eq!("Kernels".parse::<OpsPath>().unwrap(), OpsPath::Kernels);
    let e = "gpu".parse::<OpsPath>().unwrap_err().to_string();
    assert!(e.contains("COBEV_OPS") && e.contains("generic"), "{e}");
}
