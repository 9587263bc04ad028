//! The camera-aware hybrid lifting network (`DepthHeightNet`): parity with the reference
//! (`fixtures/depth_height_net`: exact parameter keys, every `inter.*` intermediate, the two
//! softmaxes and the outer products), the 27-d camera vector built from the fixture's matrices,
//! parameter counts at paper scale against architecture.md §6, the lifting-mode switch, seeded
//! dropout, and an f64 finite-difference check of a tiny net in training mode.

use crate::common::{fixture, get, load, max_abs_diff, max_rel_diff};
use crate::module_gradcheck::{assert_all_touched, check_module};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::frames::CameraCalib;
use cobev_model::config::LiftingMode;
use cobev_model::lifting::camera_aware_hybrid_lifting::{
    camera_vectors, DepthHeightNet, DepthHeightNetConfig, LiftingTrace,
};
use cobev_model::lifting::lifting_geometry::LiftingCamera;
use cobev_model::nn::weights::{load_safetensors, LoadOptions};
use cobev_model::nn::CountParams;
use cobev_ops::gradcheck::seeded_randn;
use nalgebra::{Matrix3, Matrix4};

fn fixture_config() -> DepthHeightNetConfig {
    DepthHeightNetConfig {
        in_channels: 32,
        mid_channels: 32,
        context_channels: 8,
        depth_channels: 16,
        height_channels: 8,
        mode: LiftingMode::Hybrid,
        aspp_dropout: 0.5,
        dropout_seed: 0,
    }
}

fn mat4(t: &Tensor) -> Matrix4<f64> {
    let v: Vec<f64> = t
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    Matrix4::from_row_slice(&v)
}

/// The fixture's two cameras as `LiftingCamera`s (from its `mats_dict`).
fn fixture_cameras(inp: &std::collections::HashMap<String, Tensor>) -> Vec<LiftingCamera> {
    (0..2)
        .map(|b| {
            let s2e = mat4(
                &get(inp, "sensor2ego_mats")
                    .get(b)
                    .unwrap()
                    .flatten_to(1)
                    .unwrap(),
            );
            let k4 = mat4(
                &get(inp, "intrin_mats")
                    .get(b)
                    .unwrap()
                    .flatten_to(1)
                    .unwrap(),
            );
            let ida = mat4(&get(inp, "ida_mats").get(b).unwrap().flatten_to(1).unwrap());
            let bda = mat4(&get(inp, "bda_mat").get(b).unwrap());
            let k: Matrix3<f64> = k4.fixed_view::<3, 3>(0, 0).into_owned();
            let calib = CameraCalib {
                k,
                cam2ego: s2e,
                image_size: (1920, 1080),
            };
            LiftingCamera::new(calib, ida, bda).unwrap()
        })
        .collect()
}

fn check(name: &str, got: &Tensor, want: &Tensor) {
    let got = got.reshape(want.shape()).unwrap();
    let (abs, rel) = (max_abs_diff(&got, want), max_rel_diff(&got, want));
    println!("{name}: max abs {abs:.3e}, rel {rel:.3e}");
    assert!(
        rel < 1e-4,
        "{name}: max abs {abs:e} = {rel:e} of the reference's max"
    );
}

fn fixture_trace() -> (LiftingTrace, std::collections::HashMap<String, Tensor>) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let net = DepthHeightNet::new(
        fixture_config(),
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
    )
    .unwrap();
    let rep = load_safetensors(
        &vm,
        fixture("depth_height_net/weights.safetensors"),
        &LoadOptions::default(),
    )
    .unwrap();
    assert_eq!(rep.matched.len(), vm.all_vars().len());
    let inp = load("depth_height_net/inputs.safetensors");
    let out = load("depth_height_net/outputs.safetensors");
    let camera = get(&out, "mlp_input").reshape((2, 27)).unwrap();
    let trace = net.forward_trace(get(&inp, "x"), &camera, false).unwrap();
    (trace, out)
}

#[test]
fn camera_vectors_match_the_reference_mlp_input() {
    let inp = load("depth_height_net/inputs.safetensors");
    let out = load("depth_height_net/outputs.safetensors");
    let cams = fixture_cameras(&inp);
    let v = camera_vectors(&cams, DType::F32, &Device::Cpu).unwrap();
    let want = get(&out, "mlp_input").reshape((2, 27)).unwrap();
    let rel = max_rel_diff(&v, &want);
    assert!(rel < 1e-6, "camera vector relative error {rel:e}");
}

#[test]
fn depth_height_net_matches_reference_intermediates() {
    let (t, o) = fixture_trace();
    let g = |k: &str| get(&o, k);
    check("inter.bn", &t.camera, g("inter.bn"));
    check("inter.reduce_conv", &t.reduce_conv, g("inter.reduce_conv"));
    check("inter.context_mlp", &t.context_mlp, g("inter.context_mlp"));
    check("inter.context_se", &t.context_se, g("inter.context_se"));
    check(
        "inter.context_conv",
        &t.output.context,
        g("inter.context_conv"),
    );
    for (name, br) in [("height", &t.height), ("depth", &t.depth)] {
        let br = br.as_ref().unwrap();
        check(
            &format!("inter.{name}_mlp"),
            &br.mlp,
            g(&format!("inter.{name}_mlp")),
        );
        check(
            &format!("inter.{name}_se"),
            &br.se,
            g(&format!("inter.{name}_se")),
        );
        for i in 0..3 {
            let k = format!("inter.{name}_conv.{i}");
            check(&k, &br.blocks[i], g(&k));
        }
        let k = format!("inter.{name}_conv.3");
        check(&k, &br.aspp, g(&k));
        let k = format!("inter.{name}_conv.4.conv_offset");
        check(&k, &br.dcn_offset, g(&k));
        let k = format!("inter.{name}_conv.4");
        check(&k, &br.dcn, g(&k));
    }
    check(
        "inter.height_layer",
        t.height.as_ref().map(|b| &b.logits).unwrap(),
        g("inter.height_layer"),
    );
    check(
        "inter.depth_conv.5",
        t.depth.as_ref().map(|b| &b.logits).unwrap(),
        g("inter.depth_conv.5"),
    );
    check("out", &t.output.concat().unwrap(), g("out"));
    let pd = t.output.depth_prob().unwrap().unwrap();
    let ph = t.output.height_prob().unwrap().unwrap();
    check("depth_softmax", &pd, g("depth_softmax"));
    check("height_softmax", &ph, g("height_softmax"));
    // The lifting's outer products F[c, bin] = context[c]·P[bin] ([B, N, C, bins, H, W]).
    let ctx = &t.output.context;
    for (name, p) in [("img_feat_with_depth", &pd), ("img_feat_with_height", &ph)] {
        let f = ctx
            .unsqueeze(2)
            .unwrap()
            .broadcast_mul(&p.unsqueeze(1).unwrap())
            .unwrap();
        check(name, &f, g(name));
    }
}

#[test]
fn parameter_counts_at_paper_scale() {
    let dev = Device::Cpu;
    let net = DepthHeightNet::new(
        DepthHeightNetConfig::paper(512, 256, 90),
        VarBuilder::zeros(DType::F32, &dev),
    )
    .unwrap();
    let total = net.num_params();
    println!("DepthHeightNet (512/512/80, N_D 256, N_H 90): {total}");
    for (k, n) in net.param_breakdown() {
        println!("  {k}: {n}");
    }
    assert_eq!(total, 52_493_828);
    assert!((total as f64 / 1e6 - 52.494).abs() < 5e-4);
    let d = net.depth.as_ref().unwrap();
    let part = |name: &str| {
        d.param_breakdown()
            .iter()
            .find(|(k, _)| *k == name)
            .unwrap()
            .1
    };
    assert_eq!(part("basic_blocks"), 14_161_920); // 14.162 M
    assert_eq!(part("aspp"), 8_919_040); // 8.919 M
    assert_eq!(part("dcn"), 672_786); // 0.673 M
                                      // The depth path the height-only BEVHeight net lacks: "+24.7 M view transformation".
    assert_eq!(d.num_params(), 24_687_378);
    let h_only = DepthHeightNet::new(
        DepthHeightNetConfig {
            mode: LiftingMode::HeightOnly,
            ..DepthHeightNetConfig::paper(512, 256, 90)
        },
        VarBuilder::zeros(DType::F32, &dev),
    )
    .unwrap();
    assert_eq!(h_only.num_params(), 27_806_450); // 27.807 M
}

fn tiny(mode: LiftingMode) -> DepthHeightNetConfig {
    DepthHeightNetConfig {
        in_channels: 6,
        mid_channels: 8,
        context_channels: 3,
        depth_channels: 5,
        height_channels: 4,
        mode,
        aspp_dropout: 0.5,
        dropout_seed: 3,
    }
}

#[test]
fn lifting_modes_build_only_their_branch() {
    let dev = Device::Cpu;
    let x = Tensor::ones((2, 6, 5, 7), DType::F32, &dev).unwrap();
    let cam = Tensor::ones((2, 27), DType::F32, &dev).unwrap();
    for (mode, channels, has_d, has_h) in [
        (LiftingMode::Hybrid, 5 + 4 + 3, true, true),
        (LiftingMode::DepthOnly, 5 + 3, true, false),
        (LiftingMode::HeightOnly, 4 + 3, false, true),
    ] {
        let vm = VarMap::new();
        let net = DepthHeightNet::new(tiny(mode), VarBuilder::from_varmap(&vm, DType::F32, &dev))
            .unwrap();
        let out = net.forward_t(&x, &cam, false).unwrap();
        assert_eq!(
            out.concat().unwrap().dims(),
            &[2, channels, 5, 7],
            "{mode:?}"
        );
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        assert_eq!(
            names.iter().any(|n| n.starts_with("depth_")),
            has_d,
            "{mode:?}"
        );
        assert_eq!(
            names.iter().any(|n| n.starts_with("height_")),
            has_h,
            "{mode:?}"
        );
        assert_eq!(out.depth_logits.is_some(), has_d);
        assert_eq!(out.height_logits.is_some(), has_h);
    }
    // Wrong camera batch, bad config.
    let net = DepthHeightNet::new(
        tiny(LiftingMode::Hybrid),
        VarBuilder::zeros(DType::F32, &dev),
    )
    .unwrap();
    assert!(net
        .forward_t(&x, &cam.narrow(0, 0, 1).unwrap(), false)
        .is_err());
    let bad = DepthHeightNetConfig {
        mid_channels: 6,
        ..tiny(LiftingMode::Hybrid)
    };
    assert!(DepthHeightNet::new(bad, VarBuilder::zeros(DType::F32, &dev)).is_err());
}

/// ASPP dropout is reproducible: the same seed gives the same training output.
#[test]
fn training_dropout_is_seeded() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let build = |seed: u64| {
        DepthHeightNet::new(
            DepthHeightNetConfig {
                dropout_seed: seed,
                ..tiny(LiftingMode::Hybrid)
            },
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
        )
        .unwrap()
    };
    let (a, b, c) = (build(1), build(1), build(2));
    let x = seeded_randn(&[2, 6, 5, 7], 1, &dev)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let cam = seeded_randn(&[2, 27], 2, &dev)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let run = |n: &DepthHeightNet| n.forward_t(&x, &cam, true).unwrap().concat().unwrap();
    let (ya, yb, yc) = (run(&a), run(&b), run(&c));
    assert_eq!(max_abs_diff(&ya, &yb), 0.0);
    assert!(max_abs_diff(&ya, &yc) > 0.0);
}

/// Whole-network finite differences in training mode (batch statistics, dropout on): every
/// parameter tensor and the input feature get a correct gradient.
#[test]
fn tiny_depth_height_net_gradcheck_train_mode() {
    let dev = Device::Cpu;
    let cam = seeded_randn(&[2, 27], 5, &dev).unwrap();
    let (rep, names) = check_module(
        &|vb| DepthHeightNet::new(tiny(LiftingMode::Hybrid), vb),
        &|m, x| {
            let out = m.forward_t(x, &cam, true)?;
            // Through the softmaxes, as the lifting uses them.
            let pd = out.depth_prob()?.unwrap();
            let ph = out.height_prob()?.unwrap();
            Tensor::cat(&[&pd, &ph, &out.context], 1)
        },
        seeded_randn(&[2, 6, 5, 6], 6, &dev).unwrap(),
        3,
        7,
    );
    assert_all_touched(&rep, &names);
    println!(
        "tiny DepthHeightNet: {} inputs, max abs err {:.2e}, max rel err {:.2e}",
        rep.inputs.len(),
        rep.max_abs_err(),
        rep.max_rel_err()
    );
}
