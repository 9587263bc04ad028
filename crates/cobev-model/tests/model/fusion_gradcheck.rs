//! f64 finite-difference checks of CFS and the other fusers: the gradient of every parameter
//! and of both input volumes, in eval and train mode (train: BatchNorm on batch statistics).
//! The two volumes travel as one input `cat[D, H]` split inside the forward. Every parameter
//! value comes from the seeded RNG (`check_module_gradients`), so the checks are reproducible.

use candle_core::ModuleT;
use candle_core::{Result, Tensor};
use cobev_model::bev::cfs::{Cfs3d, CfsFusion};
use cobev_model::bev::fusion::Fusion;
use cobev_model::bev::volume_reduction::VolumeReduce;
use cobev_model::config::{CfsVariant, FusionConfig, FusionMethod};
use cobev_ops::gradcheck::{
    check_module_gradients, seeded_randn, GradCheckConfig, GradCheckReport,
};

fn check_module<M>(
    build: &dyn Fn(candle_nn::VarBuilder) -> Result<M>,
    forward: &dyn Fn(&M, &Tensor) -> Result<Tensor>,
    x: Tensor,
    max_elems: usize,
    seed: u64,
) -> (GradCheckReport, Vec<String>) {
    let cfg = GradCheckConfig {
        max_elems_per_input: Some(max_elems),
        seed,
        ..Default::default()
    };
    check_module_gradients(build, forward, &x, &cfg).unwrap_or_else(|e| panic!("{e}"))
}

/// Every input must have received a non-zero gradient (a check of zeros proves nothing).
fn assert_all_touched(rep: &GradCheckReport, names: &[String]) {
    for (r, n) in rep.inputs.iter().zip(names) {
        assert!(r.max_abs_grad > 0.0, "`{n}` got no gradient: {r:?}");
    }
}

fn split(x: &Tensor) -> Result<(Tensor, Tensor)> {
    let c = x.dim(1)? / 2;
    Ok((x.narrow(1, 0, c)?, x.narrow(1, c, c)?))
}

fn volumes(c: usize, dims: [usize; 3], seed: u64) -> Tensor {
    seeded_randn(
        &[2, 2 * c, dims[0], dims[1], dims[2]],
        seed,
        &candle_core::Device::Cpu,
    )
    .unwrap()
}

#[test]
fn cfs3d_gradients() {
    for (i, variant) in [CfsVariant::Paper, CfsVariant::Reference]
        .into_iter()
        .enumerate()
    {
        for train in [false, true] {
            let (rep, names) = check_module(
                &|vb| Cfs3d::new(6, 2, variant, vb),
                &|m, x| {
                    let (d, h) = split(x)?;
                    m.forward_t(&d, &h, train)
                },
                volumes(3, [3, 4, 3], 10 + i as u64),
                40,
                i as u64 + 2 * train as u64,
            );
            assert_all_touched(&rep, &names);
            eprintln!(
                "Cfs3d {variant:?} train={train}: {} inputs, max abs err {:.2e}, max rel err {:.2e}",
                names.len(),
                rep.max_abs_err(),
                rep.max_rel_err()
            );
        }
    }
}

#[test]
fn cfs_fusion_gradients() {
    for (i, variant) in [CfsVariant::Paper, CfsVariant::Reference]
        .into_iter()
        .enumerate()
    {
        let (rep, names) = check_module(
            &|vb| CfsFusion::new(2, 2, variant, vb),
            &|m, x| {
                let (d, h) = split(x)?;
                m.forward_t(&d, &h, true)
            },
            volumes(2, [3, 3, 2], 20 + i as u64),
            8,
            7 + i as u64,
        );
        assert_all_touched(&rep, &names);
        eprintln!(
            "CfsFusion {variant:?} (train): {} inputs, max abs err {:.2e}, max rel err {:.2e}",
            names.len(),
            rep.max_abs_err(),
            rep.max_rel_err()
        );
    }
}

#[test]
fn other_fusers_gradients() {
    for (i, method) in [
        FusionMethod::Add,
        FusionMethod::Concat,
        FusionMethod::Ca3d,
        FusionMethod::Sa3d,
        FusionMethod::VisFuser,
        FusionMethod::Cbam2d,
        FusionMethod::Aff,
    ]
    .into_iter()
    .enumerate()
    {
        let cfg = FusionConfig {
            method,
            cfs_variant: CfsVariant::Paper,
            cfs_reduction_ratio: 2,
        };
        let (rep, names) = check_module(
            &|vb| Fusion::new(&cfg, 2, vb),
            &|m, x| {
                let (d, h) = split(x)?;
                m.forward_t(&d, &h, true)
            },
            volumes(2, [3, 2, 2], 30 + i as u64),
            6,
            11 + i as u64,
        );
        assert_all_touched(&rep, &names);
        eprintln!(
            "{method:?} (train): {} inputs, max abs err {:.2e}",
            names.len(),
            rep.max_abs_err()
        );
    }
}

#[test]
fn volume_reduction_gradients() {
    let (rep, names) = check_module(
        &|vb| VolumeReduce::new(2, 3, vb),
        &|m, x| m.forward_t(x, true),
        seeded_randn(&[2, 2, 3, 2, 4], 40, &candle_core::Device::Cpu).unwrap(),
        10,
        3,
    );
    assert_all_touched(&rep, &names);
    eprintln!(
        "VolumeReduce (train): max abs err {:.2e}",
        rep.max_abs_err()
    );
}
