//! The image backbone: parity with torchvision's ResNet-18 (`fixtures/resnet`: stem, max-pool,
//! layer1, layer2 with the exact torchvision keys), parameter counts of ResNet-18/34/50/101
//! against architecture.md §6, `frozen_stages` / `norm_eval` semantics, and f64
//! finite-difference checks of whole tiny ResNets (basic and bottleneck blocks).

use crate::common::{fixture, get, load, max_abs_diff, max_rel_diff};
use crate::module_gradcheck::{assert_all_touched, check_module};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use cobev_model::image::backbone::{ResNet, ResNetConfig};
use cobev_model::nn::weights::{load_safetensors, LoadOptions, WeightsError};
use cobev_model::nn::CountParams;
use cobev_ops::gradcheck::seeded_randn;

/// torchvision resnet18 truncated after layer2, as the fixture stores it.
fn resnet18_two_stages() -> ResNetConfig {
    ResNetConfig {
        strides: vec![1, 2],
        dilations: vec![1, 1],
        out_indices: vec![0, 1],
        ..ResNetConfig::new(18)
    }
}

#[test]
fn resnet18_matches_torchvision_fixture() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let net = ResNet::new(
        resnet18_two_stages(),
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
    )
    .unwrap();
    // Strict both ways: every fixture key (bar num_batches_tracked) is a model variable.
    let rep = load_safetensors(
        &vm,
        fixture("resnet/weights.safetensors"),
        &LoadOptions::default(),
    )
    .unwrap();
    assert_eq!(rep.matched.len(), vm.all_vars().len());
    let x = get(&load("resnet/inputs.safetensors"), "x").clone();
    let o = load("resnet/outputs.safetensors");
    let f = net.forward_features(&x, false).unwrap();
    for (name, got) in [
        ("stem", &f.stem),
        ("maxpool", &f.pooled),
        ("layer1", &f.stages[0]),
        ("layer2", &f.stages[1]),
    ] {
        let want = get(&o, name);
        let (abs, rel) = (max_abs_diff(got, want), max_rel_diff(got, want));
        println!("resnet {name}: max abs {abs:.3e}, rel {rel:.3e}");
        assert!(rel < 1e-4, "{name}: max abs {abs:e}, relative {rel:e}");
    }
    let outs = net.forward_t(&x, false).unwrap();
    assert_eq!(outs.len(), 2);
    assert_eq!(net.out_channels(), vec![64, 128]);
}

/// A weights file that doesn't fit names what is missing.
#[test]
fn full_resnet18_reports_the_missing_stages() {
    let vm = VarMap::new();
    ResNet::new(
        ResNetConfig::new(18),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let err = load_safetensors(
        &vm,
        fixture("resnet/weights.safetensors"),
        &LoadOptions::default(),
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("50 missing from the file") && msg.contains("layer3.0.conv1.weight"),
        "{msg}"
    );
    match err {
        WeightsError::Mismatch { report, .. } => {
            assert_eq!(report.missing.len(), 50);
            assert!(report
                .missing
                .contains(&"layer4.1.bn2.running_var".to_string()));
            assert!(report.unexpected.is_empty() && report.shape_mismatch.is_empty());
            assert_eq!(report.matched.len(), vm.all_vars().len() - 50);
        }
        e => panic!("unexpected error {e}"),
    }
}

#[test]
fn parameter_counts_match_architecture_notes() {
    let dev = Device::Cpu;
    // torchvision's totals minus the fc head; ResNet-50/101 are architecture.md §6's 23.508 M /
    // 42.500 M.
    for (depth, want) in [
        (18, 11_176_512),
        (34, 21_284_672),
        (50, 23_508_032),
        (101, 42_500_160),
    ] {
        let net = ResNet::new(
            ResNetConfig::new(depth),
            VarBuilder::zeros(DType::F32, &dev),
        )
        .unwrap();
        assert_eq!(net.num_params(), want, "ResNet-{depth}");
        let parts: usize = net.param_breakdown().iter().map(|(_, n)| n).sum();
        assert_eq!(parts, want);
        println!(
            "ResNet-{depth}: {:.3} M {:?}",
            want as f64 / 1e6,
            net.param_breakdown()
        );
    }
    let r50 = ResNet::new(ResNetConfig::new(50), VarBuilder::zeros(DType::F32, &dev)).unwrap();
    assert_eq!(r50.out_channels(), vec![256, 512, 1024, 2048]);
}

fn tiny(depth: usize) -> ResNetConfig {
    ResNetConfig {
        stem_channels: 4,
        base_channels: 2,
        strides: vec![1, 2],
        dilations: vec![1, 1],
        out_indices: vec![1],
        ..ResNetConfig::new(depth)
    }
}

fn grads_and_stats(cfg: ResNetConfig) -> (VarMap, Vec<(String, bool, bool)>) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let net = ResNet::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let before: Vec<(String, Tensor)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().copy().unwrap()))
        .collect();
    let x = seeded_randn(&[2, 3, 17, 19], 1, &dev)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let y = net.forward_t(&x, true).unwrap();
    let loss = y[0].sqr().unwrap().sum_all().unwrap();
    let g = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let mut out = Vec::new();
    for (k, old) in before {
        let v = &data[&k];
        let changed = max_abs_diff(v.as_tensor(), &old) > 0.0;
        out.push((k, g.get(v.as_tensor()).is_some(), changed));
    }
    drop(data);
    (vm, out)
}

#[test]
fn frozen_stages_stop_gradients_and_statistics() {
    // frozen_stages = 1: stem and layer1 are frozen, layer2 trains.
    let (_, info) = grads_and_stats(ResNetConfig {
        frozen_stages: 1,
        ..tiny(18)
    });
    for (name, has_grad, stats_changed) in &info {
        let frozen =
            name.starts_with("conv1") || name.starts_with("bn1") || name.starts_with("layer1");
        let is_stat = name.ends_with("running_mean") || name.ends_with("running_var");
        if is_stat {
            assert_eq!(
                *stats_changed, !frozen,
                "{name}: running stats changed = {stats_changed}"
            );
        } else {
            assert_eq!(*has_grad, !frozen, "{name}: gradient = {has_grad}");
        }
    }
    // norm_eval: no BN statistic moves, but every parameter (γ, β included) trains.
    let (_, info) = grads_and_stats(ResNetConfig {
        norm_eval: true,
        ..tiny(50)
    });
    for (name, has_grad, stats_changed) in &info {
        if name.ends_with("running_mean") || name.ends_with("running_var") {
            assert!(!stats_changed, "{name} moved under norm_eval");
        } else {
            assert!(has_grad, "{name} got no gradient under norm_eval");
        }
    }
}

#[test]
fn maxpool_free_trunk_and_odd_sizes() {
    let dev = Device::Cpu;
    let cfg = ResNetConfig {
        in_channels: 5,
        with_maxpool: false,
        out_indices: vec![0, 1],
        ..tiny(18)
    };
    let net = ResNet::new(cfg, VarBuilder::zeros(DType::F32, &dev)).unwrap();
    // 37×50: the stride-2 convs see unequal H/W remainders (candle's backward bug).
    let x = Var::from_tensor(&Tensor::ones((1, 5, 37, 50), DType::F32, &dev).unwrap()).unwrap();
    let ys = net.forward_t(x.as_tensor(), true).unwrap();
    assert_eq!(ys[0].dims(), &[1, 2, 19, 25]);
    assert_eq!(ys[1].dims(), &[1, 4, 10, 13]);
    ys[1].sum_all().unwrap().backward().unwrap();
    assert!(ResNet::new(
        ResNetConfig {
            depth: 20,
            ..tiny(18)
        },
        VarBuilder::zeros(DType::F32, &dev)
    )
    .is_err());
}

#[test]
fn tiny_resnets_gradcheck() {
    for (depth, seed) in [(18, 1u64), (50, 2)] {
        let cfg = tiny(depth);
        let (rep, names) = check_module(
            &|vb| ResNet::new(cfg.clone(), vb),
            &|m, x| Ok(m.forward_t(x, true)?.remove(0)),
            seeded_randn(&[2, 3, 11, 13], seed, &Device::Cpu).unwrap(),
            4,
            seed,
        );
        assert_all_touched(&rep, &names);
        println!(
            "ResNet-{depth} tiny: {} inputs, max abs err {:.2e}",
            rep.inputs.len(),
            rep.max_abs_err()
        );
    }
}

/// A converted torchvision file (with its `fc` head) loads under a prefix; any other extra key
/// is refused by name.
#[test]
fn torchvision_loader_ignores_fc_and_names_extra_keys() {
    use cobev_model::image::backbone::load_torchvision_weights;
    let dev = Device::Cpu;
    let mut file = load("resnet/weights.safetensors");
    file.insert(
        "fc.weight".into(),
        Tensor::zeros((10, 512), DType::F32, &dev).unwrap(),
    );
    file.insert(
        "fc.bias".into(),
        Tensor::zeros(10, DType::F32, &dev).unwrap(),
    );
    let dir = std::env::temp_dir().join(format!("cobev-tv-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("r18.safetensors");
    candle_core::safetensors::save(&file, &path).unwrap();
    let vm = VarMap::new();
    let net = ResNet::new(
        resnet18_two_stages(),
        VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("img_backbone"),
    )
    .unwrap();
    let rep = load_torchvision_weights(&vm, &path, "img_backbone.").unwrap();
    assert_eq!(rep.matched.len(), vm.all_vars().len());
    let x = get(&load("resnet/inputs.safetensors"), "x").clone();
    let y = net.forward_t(&x, false).unwrap();
    let want = get(&load("resnet/outputs.safetensors"), "layer2").clone();
    assert!(max_rel_diff(&y[1], &want) < 1e-4);

    file.insert(
        "foo.bar".into(),
        Tensor::zeros(3, DType::F32, &dev).unwrap(),
    );
    candle_core::safetensors::save(&file, &path).unwrap();
    let msg = load_torchvision_weights(&vm, &path, "img_backbone.")
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("foo.bar") && !msg.contains("fc.weight"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
