//! Fusion parity with `fixtures/fusion` (README §3): CFS3d, CFSFusion, VisFuser and
//! volume_reduce with the reference's weights loaded by their state-dict names, in eval mode,
//! plus one train-mode CFSFusion forward and the BatchNorm statistics it leaves behind. Every
//! comparison is `max |ours − ref| / max |ref|` ≤ 1e-4.

use crate::common::*;
use candle_core::ModuleT;
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_model::bev::cfs::{Cfs3d, CfsFusion};
use cobev_model::bev::fusion::{Fusion, VisFuser};
use cobev_model::bev::volume_reduction::VolumeReduce;
use cobev_model::config::{CfsVariant, FusionConfig, FusionMethod};
use cobev_model::nn::weights::{load_tensors, LoadOptions};
use cobev_model::nn::CountParams;

const TOL: f64 = 1e-4;

/// Builds a module under `prefix` on a fresh VarMap and loads the fixture weights into it
/// (every variable must be in the file and every file key under the prefix must be used).
fn build<M>(prefix: &str, f: impl FnOnce(VarBuilder) -> Result<M>) -> (M, VarMap) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let m = f(vb.pp(prefix)).unwrap();
    let weights = load("fusion/weights.safetensors");
    let opts = LoadOptions {
        model_prefix: format!("{prefix}."),
        file_prefix: format!("{prefix}."),
        require_all: true,
        reject_unexpected: true,
    };
    let report = load_tensors(&vm, &weights, &opts, "fusion/weights.safetensors").unwrap();
    assert!(!report.matched.is_empty());
    (m, vm)
}

fn check(what: &str, ours: &Tensor, reference: &Tensor) -> f64 {
    let ours = ours.broadcast_as(reference.shape()).unwrap();
    let r = max_rel_diff(&ours, reference);
    assert!(r <= TOL, "{what}: relative error {r:.3e}");
    eprintln!("{what}: max rel err {r:.2e}");
    r
}

#[test]
fn cfs3d_both_variants() {
    let inp = load("fusion/inputs.safetensors");
    let out = load("fusion/outputs.safetensors");
    let d = get(&inp, "cfs3d.img_voxel_feats");
    let h = get(&inp, "cfs3d.pts_voxel_feats");
    let (m, _vm) = build("cfs3d", |vb| Cfs3d::new(32, 10, CfsVariant::Reference, vb));
    let p = m.parts(d, h, false).unwrap();
    check("cfs3d a1", &p.a1, get(&out, "cfs3d.inter.w1_channel_gate"));
    check("cfs3d a2", &p.a2, get(&out, "cfs3d.inter.w2_spatial_gate"));
    check(
        "cfs3d out (reference = F2)",
        &p.selected,
        get(&out, "cfs3d.out"),
    );

    // The paper's variant with the same weights is F1 + F2; both parts come from the
    // reference's own gate values.
    let (m, _vm) = build("cfs3d", |vb| Cfs3d::new(32, 10, CfsVariant::Paper, vb));
    let ours = m.forward_t(d, h, false).unwrap();
    let w1 = get(&out, "cfs3d.inter.w1_channel_gate");
    let f1 = ((w1 * d).unwrap() + (w1.affine(-1.0, 1.0).unwrap() * h).unwrap()).unwrap();
    let expect = (f1 + get(&out, "cfs3d.out")).unwrap();
    check("cfs3d out (paper = F1 + F2)", &ours, &expect);
}

#[test]
fn cfs_fusion_eval() {
    let inp = load("fusion/inputs.safetensors");
    let out = load("fusion/outputs.safetensors");
    let d = get(&inp, "cfs_fusion.img_voxel_feats");
    let h = get(&inp, "cfs_fusion.pts_voxel_feats");
    let (m, _vm) = build("cfs_fusion", |vb| {
        CfsFusion::new(12, 10, CfsVariant::Reference, vb)
    });
    let p = m.parts(d, h, false).unwrap();
    let i = |k: &str| get(&out, &format!("cfs_fusion.inter.{k}"));
    check("cfs_fusion img_enc", &p.depth_encoded, i("img_enc"));
    check("cfs_fusion pts_enc", &p.height_encoded, i("pts_enc"));
    check(
        "cfs_fusion ChannelGate3d",
        &p.cfs.a1,
        i("cbam3d_fusion.ChannelGate3d"),
    );
    check(
        "cfs_fusion SpatialGate3d",
        &p.cfs.a2,
        i("cbam3d_fusion.SpatialGate3d"),
    );
    check(
        "cfs_fusion cbam3d_fusion",
        &p.cfs.selected,
        i("cbam3d_fusion"),
    );
    check(
        "cfs_fusion out [B, C, Y, X]",
        &p.bev,
        get(&out, "cfs_fusion.out"),
    );
    // The same module through the config-selected enum.
    let (f, _vm) = build("cfs_fusion", |vb| {
        Fusion::new(
            &FusionConfig {
                method: FusionMethod::Cfs,
                cfs_variant: CfsVariant::Reference,
                cfs_reduction_ratio: 10,
            },
            12,
            vb,
        )
    });
    check(
        "Fusion::Cfs out",
        &f.forward_t(d, h, false).unwrap(),
        get(&out, "cfs_fusion.out"),
    );
}

#[test]
fn cfs_fusion_train_mode_and_running_stats() {
    let inp = load("fusion/inputs.safetensors");
    let out = load("fusion/outputs.safetensors");
    let d = get(&inp, "cfs_fusion.img_voxel_feats");
    let h = get(&inp, "cfs_fusion.pts_voxel_feats");
    let (m, vm) = build("cfs_fusion", |vb| {
        CfsFusion::new(12, 10, CfsVariant::Reference, vb)
    });
    let y = m.forward_t(d, h, true).unwrap();
    check(
        "cfs_fusion train_out",
        &y,
        get(&out, "cfs_fusion.train_out"),
    );
    let vars = vm.data().lock().unwrap();
    let prefix = "cfs_fusion.train_state_after.";
    let mut checked = 0;
    for (k, reference) in out.iter().filter(|(k, _)| k.starts_with(prefix)) {
        let key = &k[prefix.len()..];
        if key.ends_with("num_batches_tracked") {
            continue; // a counter; momentum is set, so PyTorch never reads it
        }
        let ours = vars
            .get(&format!("cfs_fusion.{key}"))
            .unwrap_or_else(|| panic!("no variable for {key}"));
        let r = max_rel_diff(ours.as_tensor(), reference);
        assert!(r <= TOL, "running stat {key}: {r:.3e}");
        checked += 1;
    }
    // 12 BNs: two encoders, the spatial gate, nine in volume_reduce.
    assert_eq!(checked, 2 * 12, "every BN of CFSFusion has mean and var");
}

#[test]
fn vis_fuser_eval() {
    let inp = load("fusion/inputs.safetensors");
    let out = load("fusion/outputs.safetensors");
    let d = get(&inp, "vis_fuser.img_voxel_feats");
    let h = get(&inp, "vis_fuser.pts_voxel_feats");
    let (m, _vm) = build("vis_fuser", |vb| VisFuser::new(12, vb));
    let p = m.parts(d, h, false).unwrap();
    let i = |k: &str| get(&out, &format!("vis_fuser.inter.{k}"));
    check("vis_fuser img_enc", &p.depth_encoded, i("img_enc"));
    check("vis_fuser pts_enc", &p.height_encoded, i("pts_enc"));
    check("vis_fuser vis_enc (w)", &p.weight, i("vis_enc"));
    check("vis_fuser out", &p.bev, get(&out, "vis_fuser.out"));
}

#[test]
fn volume_reduce_eval() {
    let inp = load("fusion/inputs.safetensors");
    let out = load("fusion/outputs.safetensors");
    let x = get(&inp, "volume_reduce.x");
    let (m, _vm) = build("volume_reduce", |vb| VolumeReduce::new(8, 12, vb));
    let stages = m.stages(x, false).unwrap();
    for (i, s) in stages.iter().enumerate() {
        check(
            &format!("volume_reduce model.{i}"),
            s,
            get(&out, &format!("volume_reduce.inter.model.{i}")),
        );
    }
    check(
        "volume_reduce out",
        &m.forward_t(x, false).unwrap(),
        get(&out, "volume_reduce.out"),
    );
    // Z′ that cannot reach 1 is an error, not a panic.
    let bad = Tensor::zeros((1, 8, 4, 4, 9), DType::F32, &Device::Cpu).unwrap();
    assert!(m.forward_t(&bad, false).is_err());
}

/// Parameter counts at the paper's 80 channels (the reference's counts: VisFuser 14.141 M,
/// CFSFusion 14.076 M, of which 7³ encoders 4.391 M and volume_reduce 9.681 M).
#[test]
fn parameter_counts_at_paper_scale() {
    let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
    let count = |method, variant| {
        let cfg = FusionConfig {
            method,
            cfs_variant: variant,
            cfs_reduction_ratio: 10,
        };
        Fusion::new(&cfg, 80, vb.clone()).unwrap().num_params()
    };
    assert_eq!(count(FusionMethod::VisFuser, CfsVariant::Paper), 14_140_608);
    assert_eq!(count(FusionMethod::Cfs, CfsVariant::Paper), 14_076_064);
    assert_eq!(count(FusionMethod::Cfs, CfsVariant::Reference), 14_076_064);
    assert_eq!(
        VolumeReduce::new(80, 80, vb.clone()).unwrap().num_params(),
        9_680_720
    );
    // The other ablation fusers build and count too.
    assert_eq!(count(FusionMethod::Add, CfsVariant::Paper), 9_680_720);
    for m in [FusionMethod::Concat, FusionMethod::Ca3d, FusionMethod::Sa3d] {
        assert!(count(m, CfsVariant::Paper) > 9_000_000);
    }
}

/// The 2-D BEV fusers (no released module): counted by hand from their designs at 80 channels
/// (two volume reductions of 9 680 720 each, plus the attention), and named as the authors'
/// PyTorch code names them.
#[test]
fn bev_2d_fusers_counts_and_names() {
    let count = |method| {
        let cfg = FusionConfig {
            method,
            ..FusionConfig::default()
        };
        let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
        Fusion::new(&cfg, 80, vb).unwrap().num_params()
    };
    // CBAM on 160 channels, ratio 5: Linear 160→32 (+b), 32→160 (+b), Conv 7×7 2→1, BN(1).
    let cbam = 160 * 32 + 32 + 32 * 160 + 160 + 2 * 49 + 2;
    assert_eq!(count(FusionMethod::Cbam2d), 2 * 9_680_720 + cbam);
    // AFF on 80 channels, ratio 4, twice: 1×1 80→20 (+b), BN(20), 1×1 20→80 (+b), BN(80).
    let aff = 2 * (80 * 20 + 20 + 2 * 20 + 20 * 80 + 80 + 2 * 80);
    assert_eq!(count(FusionMethod::Aff), 2 * 9_680_720 + aff);

    for (method, expected) in [
        (
            FusionMethod::Cbam2d,
            &[
                "img_volume_pp.model.0.conv1.weight",
                "pts_volume_pp.model.0.conv1.weight",
                "cbam.ChannelGate.mlp.1.weight",
                "cbam.ChannelGate.mlp.3.bias",
                "cbam.SpatialGate.spatial.conv.weight",
                "cbam.SpatialGate.spatial.bn.running_var",
            ][..],
        ),
        (
            FusionMethod::Aff,
            &[
                "img_volume_pp.model.0.conv1.weight",
                "aff.local_att.0.weight",
                "aff.local_att.4.running_mean",
                "aff.global_att.1.bias",
                "aff.global_att.5.weight",
            ][..],
        ),
    ] {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let cfg = FusionConfig {
            method,
            ..FusionConfig::default()
        };
        Fusion::new(&cfg, 4, vb).unwrap();
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        for e in expected {
            assert!(
                names.iter().any(|n| n == e),
                "{method:?}: no `{e}` in {names:?}"
            );
        }
    }
}
