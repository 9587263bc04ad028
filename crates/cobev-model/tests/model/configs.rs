//! Every `configs/*.json`: loads and validates, its parameter table matches the reference's
//! module sizes (architecture.md §6), and the network runs forward. The paper configs run at
//! reduced spatial size — a 64×96 input and an 8×8 BEV of 12.8 m cells (same channels, bins,
//! layers and parameter count; only the maps shrink), because the full 864×1536 / 256×256×8
//! forward needs minutes and several GB on a CI machine. The tiny config runs at full size.

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::frames::CameraCalib;
use cobev_model::batch::Batch;
use cobev_model::config::{DetectorConfig, FusionMethod, LiftingMode, SingleBranchBev};
use cobev_model::detector::{parameter_table, varmap_table, Detector};
use cobev_model::lifting::lifting_geometry::LiftingCamera;
use cobev_model::nn::CountParams;

fn config(name: &str) -> DetectorConfig {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(name);
    DetectorConfig::from_json_file(&p).unwrap_or_else(|e| panic!("{e}"))
}

const PAPER: [&str; 3] = [
    "dair_r50_128x128.json",
    "dair_r101_256x256.json",
    "rope3d_r101_256x256.json",
];

#[test]
fn every_config_file_loads_and_validates() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            DetectorConfig::from_json_file(&p).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert!(n >= 4);
    let r50 = config("dair_r50_128x128.json");
    assert_eq!(r50.grid.size(), [128, 128, 1]);
    assert_eq!(r50.frustum.depth.count(), 240);
    let r101 = config("dair_r101_256x256.json");
    assert_eq!(r101.grid.size(), [256, 256, 8]);
    assert_eq!(r101.frustum.depth.count(), 256);
    let rope = config("rope3d_r101_256x256.json");
    assert_eq!(rope.frustum.depth.count(), 512);
    assert_eq!(rope.frustum.height.count, 180);
    assert_eq!(rope.fusion.method, FusionMethod::VisFuser);
}

const M: f64 = 1e6;

#[test]
fn paper_config_parameter_tables_match_the_reference_modules() {
    // (config, image backbone, DepthHeightNet) — architecture.md §6 gives ResNet-50/101
    // 23.508/42.500 M and DepthHeightNet 52.494 M for N_D 256, N_H 90.
    for (name, backbone) in [
        ("dair_r50_128x128.json", 23.508),
        ("dair_r101_256x256.json", 42.500),
        ("rope3d_r101_256x256.json", 42.500),
    ] {
        let cfg = config(name);
        let t = parameter_table(&cfg).unwrap();
        let close = |got: usize, want_m: f64, what: &str| {
            assert!(
                (got as f64 / M - want_m).abs() < 0.0005 + 1e-9,
                "{name} {what}: {got} vs {want_m} M"
            );
        };
        close(t.under("backbone.img_backbone"), backbone, "image backbone");
        close(t.under("backbone.img_neck"), 1.967, "image neck");
        close(t.under("head.trunk"), 17.944, "BEV trunk");
        close(t.under("head.neck"), 2.996, "BEV neck");
        close(
            t.under("head.shared_conv") + t.under("head.task_heads"),
            1.520,
            "head",
        );
        // DepthHeightNet: the only N_D / N_H dependence is the two 1×1 output convs
        // (513 parameters per bin).
        let dh = t.under("backbone.depth_height_net") as i64;
        let bins = cfg.frustum.depth.count() as i64 + cfg.frustum.height.count as i64;
        let at_ref = dh - 513 * (bins - (256 + 90));
        assert!(
            (at_ref as f64 / M - 52.494).abs() < 0.0005,
            "{name}: DepthHeightNet {dh}"
        );
        // Fusion: VisFuser 14.141 M, CFS 0.065 M fewer (architecture.md §6).
        let fuse = t.under("backbone.depth_height_feature_fuse") as f64 / M;
        let want = match cfg.fusion.method {
            FusionMethod::VisFuser => 14.141,
            FusionMethod::Cfs => 14.076,
            m => panic!("{m:?}"),
        };
        assert!(
            (fuse - want).abs() < 0.0015,
            "{name}: fusion {fuse} M vs {want}"
        );
        assert_eq!(t.total(), t.params.values().sum::<usize>());
    }
    // Totals: architecture.md 114.57 M (R50, VisFuser, N_D 256) → 114.56 M at N_D 240 and
    // 0.065 M less with CFS.
    let r50 = parameter_table(&config("dair_r50_128x128.json"))
        .unwrap()
        .total() as f64
        / M;
    assert!(
        (r50 - (114.57 - 0.0082 - 0.065)).abs() < 0.005,
        "R50 total {r50}"
    );
    let r101 = parameter_table(&config("dair_r101_256x256.json"))
        .unwrap()
        .total() as f64
        / M;
    assert!((r101 - (133.56 - 0.065)).abs() < 0.005, "R101 total {r101}");
}

#[test]
fn single_branch_modes_build_only_their_branch() {
    let mut cfg = config("dair_r50_128x128.json");
    let hybrid = parameter_table(&cfg).unwrap();
    cfg.lifting.mode = LiftingMode::HeightOnly;
    let bevheight = parameter_table(&cfg).unwrap();
    assert_eq!(bevheight.under("backbone.depth_height_feature_fuse"), 0);
    assert!(!bevheight
        .params
        .keys()
        .any(|k| k.contains("depth_height_net.depth")));
    // architecture.md §6: a BEVHeight R50 computes to 75.74 M (HeightNet 27.807 M).
    let total = bevheight.total() as f64 / M;
    assert!((total - 75.74).abs() < 0.01, "BEVHeight-R50 {total}");
    assert!((hybrid.total() - bevheight.total()) as f64 / M > 38.0);
    cfg.lifting.mode = LiftingMode::DepthOnly;
    let bevdepth = parameter_table(&cfg).unwrap();
    assert!(!bevdepth
        .params
        .keys()
        .any(|k| k.contains("depth_height_net.height")));
}

/// `lifting.single_branch_bev = volume_reduction`: a single branch gets exactly the hybrid
/// AddFuser's BEV layers (same names and shapes under `depth_height_feature_fuse`), and the
/// default stays out of written configs.
#[test]
fn single_branch_volume_reduction_has_the_add_fusers_layers() {
    let mut add = config("dair_r50_128x128.json");
    add.fusion.method = FusionMethod::Add;
    let mut single = config("dair_r50_128x128.json");
    single.lifting.mode = LiftingMode::HeightOnly;
    let json = serde_json::to_string(&single).unwrap();
    assert!(!json.contains("single_branch_bev"), "{json}");
    single.lifting.single_branch_bev = SingleBranchBev::VolumeReduction;
    single.validate().unwrap();
    let under = |t: &cobev_model::param_count::ParamTable| -> Vec<(String, usize)> {
        t.params
            .iter()
            .filter(|(k, _)| k.starts_with("backbone.depth_height_feature_fuse."))
            .map(|(k, v)| (k.clone(), *v))
            .collect()
    };
    let (a, s) = (
        parameter_table(&add).unwrap(),
        parameter_table(&single).unwrap(),
    );
    assert_eq!(under(&a), under(&s));
    assert_eq!(s.under("backbone.depth_height_feature_fuse"), 9_680_720);
    let back: DetectorConfig =
        serde_json::from_str(&serde_json::to_string(&single).unwrap()).unwrap();
    assert_eq!(
        back.lifting.single_branch_bev,
        SingleBranchBev::VolumeReduction
    );
    let mut bad: serde_json::Value = serde_json::from_str(&json).unwrap();
    bad["lifting"]["single_branch_bev"] = "voxels".into();
    assert!(serde_json::from_value::<DetectorConfig>(bad).is_err());
}

/// A batch of random images for a config (no ground truth).
fn random_batch(cfg: &DetectorConfig, b: usize) -> Batch {
    let [h, w] = cfg.frustum.final_dim;
    let ida = IdaParams::test_time((1920, 1080), [h as u32, w as u32], [0.0, 0.0]);
    let cams: Vec<LiftingCamera> = (0..b)
        .map(|_| {
            LiftingCamera::new(
                CameraCalib::dair_like(),
                ida.matrix(),
                BdaParams::IDENTITY.matrix(),
            )
            .unwrap()
        })
        .collect();
    let vecs: Vec<f32> = cams
        .iter()
        .flat_map(|c| c.camera_vector().map(|v| v as f32))
        .collect();
    Batch {
        ids: (0..b).map(|i| i.to_string()).collect(),
        images: Tensor::randn(0f32, 1.0, (b, 3, h, w), &Device::Cpu).unwrap(),
        cameras: cams,
        camera_vectors: Tensor::from_vec(vecs, (b, 27), &Device::Cpu).unwrap(),
        gt: vec![Vec::new(); b],
        lift_targets: None,
    }
}

#[test]
fn paper_configs_run_forward_at_reduced_size() {
    for name in PAPER {
        let full = config(name);
        let mut cfg = full.clone();
        cfg.frustum.final_dim = [64, 96];
        cfg.grid.x_bound = [0.0, 102.4, 12.8];
        cfg.grid.y_bound = [-51.2, 51.2, 12.8];
        cfg.validate().unwrap();
        let vm = VarMap::new();
        let det = Detector::new(
            cfg.clone(),
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        // The spatial reduction changes no parameter.
        assert_eq!(varmap_table(&vm), parameter_table(&full).unwrap(), "{name}");
        assert_eq!(det.num_params(), parameter_table(&full).unwrap().total());
        let batch = random_batch(&cfg, 2);
        let bev = det.bev_features(&batch, false).unwrap();
        assert_eq!(bev.dims(), [2, 80, 8, 8], "{name}");
        let out = det.forward(&batch, false).unwrap();
        assert_eq!(out.tasks.len(), 6);
        for t in &out.tasks {
            assert_eq!(t.reg.dims(), [2, 2, 8, 8]);
            assert_eq!(t.vel.as_ref().unwrap().dims(), [2, 2, 8, 8]);
            let s = t.heatmap.sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(s.is_finite(), "{name}: non-finite heatmap");
        }
        assert_eq!(out.tasks[5].heatmap.dims(), [2, 2, 8, 8]);
    }
}

#[test]
fn tiny_config_runs_forward_at_full_size() {
    let cfg = config("tiny.json");
    let vm = VarMap::new();
    let det = Detector::new(
        cfg.clone(),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let batch = random_batch(&cfg, 2);
    let bev = det.bev_features(&batch, true).unwrap();
    assert_eq!(bev.dims(), [2, 8, 32, 32]);
    let out = det.forward(&batch, true).unwrap();
    assert_eq!(out.tasks.len(), 4);
    assert_eq!(out.tasks[1].heatmap.dims(), [2, 2, 32, 32]);
    assert!(out.tasks[0].vel.is_none());
    let dets = det.forward_infer(&batch).unwrap();
    assert_eq!(dets.len(), 2);
}
