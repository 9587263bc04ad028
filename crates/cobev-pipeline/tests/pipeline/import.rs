//! `cobev_pipeline::commands::import` on the PyTorch files of `tests/fixtures/import` (made by
//! `scripts/make_reference_checkpoint.py` with torch on the CPU; see that folder's README):
//! a CoBEV Lightning checkpoint is imported, the checkpoint is loaded as `eval --checkpoint`
//! loads it, and its image backbone (stem..layer2), camera-aware hybrid lifting network and
//! VisFuser are run on the reference fixtures' inputs and compared with their outputs, at the
//! parity tests' tolerance (max |ours − ref| / max |ref| < 1e-4). Also: the CFS and BEVHeight
//! layouts, a torchvision `.pth`, every tensor layout torch writes, and the errors for a
//! missing key, a wrong shape, a wrong config, a wrong geometry and files that are no
//! checkpoints.

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use cobev_model::config::{BoxConvention, CfsVariant, DetectorConfig, FusionMethod, LiftingMode};
use cobev_model::vocabulary::Convention;
use cobev_pipeline::commands::import::reader::TorchFile;
use cobev_pipeline::commands::import::{import, ImportOptions, ImportReport, Source};
use cobev_pipeline::training::checkpoint;
use cobev_testkit::fixtures::fixture_path;

use cobev_testkit::fixtures::{f64s, get, load as reference, max_rel_diff as rel_diff};

const TOL: f64 = 1e-4;

fn input(name: &str) -> PathBuf {
    fixture_path(format!("import/{name}"))
}

fn check(what: &str, ours: &Tensor, reference: &Tensor) {
    let r = rel_diff(ours, reference);
    println!("{what}: max rel err {r:.2e}");
    assert!(r < TOL, "{what}: relative error {r:.3e}");
}

fn import_to(dir: &Path, file: &str, config: Option<DetectorConfig>) -> ImportReport {
    import(
        &input(file),
        &ImportOptions { config, seed: 0 },
        &dir.join("ck"),
    )
    .unwrap_or_else(|e| panic!("importing {file}: {e}"))
}

fn import_err(dir: &Path, file: &Path, config: Option<DetectorConfig>) -> String {
    let out = dir.join("refused");
    let e = import(file, &ImportOptions { config, seed: 0 }, &out)
        .err()
        .unwrap_or_else(|| panic!("importing {} should fail", file.display()))
        .to_string();
    assert!(!out.exists(), "nothing is written on an error");
    e
}

#[test]
fn visfuser_checkpoint_imports_and_its_modules_match_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let r = import_to(dir.path(), "cobev_visfuser.ckpt", None);
    assert_eq!(r.source, Source::CoBev);
    assert!(r.derived);
    // What the checkpoint implies.
    let c = &r.config;
    assert_eq!(c.convention, Convention::Reference);
    assert_eq!(c.box_convention, BoxConvention::ReferenceDxW);
    assert_eq!(c.fusion.method, FusionMethod::VisFuser);
    assert_eq!(c.lifting.mode, LiftingMode::Hybrid);
    assert_eq!(c.backbone.depth, 18);
    assert_eq!(c.image_neck.out_channels, vec![8; 4]);
    assert_eq!(c.image_neck.upsample_strides, vec![0.25, 0.5, 1.0, 2.0]);
    assert_eq!(
        (c.lifting.mid_channels, c.lifting.context_channels),
        (32, 12)
    );
    assert_eq!(c.frustum.final_dim, [96, 160]);
    assert_eq!(c.frustum.downsample, 16);
    assert_eq!(
        (
            c.frustum.depth.min,
            c.frustum.depth.max,
            c.frustum.depth.step
        ),
        (2.0, 66.0, 4.0)
    );
    assert_eq!(
        (
            c.frustum.height.min,
            c.frustum.height.max,
            c.frustum.height.count
        ),
        (0.0, 3.0, 8)
    );
    assert_eq!(c.grid.x_bound, [0.0, 51.2, 1.6]);
    assert_eq!(c.grid.y_bound, [-25.6, 25.6, 1.6]);
    assert_eq!(c.grid.z_bound, [-1.0, 3.0, 2.0]);
    assert_eq!(c.bev_encoder.base_channels, 16);
    assert_eq!(c.bev_encoder.strides, vec![1, 2, 2]);
    assert_eq!(c.bev_encoder.neck_out_channels, vec![8; 4]);
    assert_eq!((c.head.share_conv_channels, c.head.head_conv), (64, 64));
    assert!(c.head.velocity);
    assert_eq!(c.head.tasks, cobev_model::config::nuscenes_tasks());
    assert_eq!(
        c.decode.nms_min_radius,
        vec![4.0, 12.0, 10.0, 1.0, 0.85, 0.175]
    );
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
    assert!(r
        .skipped
        .iter()
        .any(|(k, _)| k == "model.backbone.frustum_depth"));
    assert!(r
        .skipped
        .iter()
        .any(|(k, _)| k.ends_with("bn1.num_batches_tracked")));

    // Loaded the way `eval --checkpoint` loads a checkpoint (strict, config-checked).
    let (_vm, det, state) = cobev_pipeline::model::from_checkpoint(&r.checkpoint, c).unwrap();
    assert!(state.optimizer.is_none());
    let rec = &state.train_config["imported_from"];
    assert_eq!(rec["source"], "cobev");
    assert_eq!(rec["checkpoint"]["epoch"], 24);
    assert_eq!(rec["checkpoint"]["pytorch-lightning_version"], "1.5.10");
    assert_eq!(
        rec["checkpoint"]["hyper_parameters"]["backbone_conf"]["final_dim"],
        serde_json::json!([96, 160])
    );

    // Image backbone, stem..layer2 (fixtures/reference/resnet).
    let out = reference("resnet/outputs.safetensors");
    let x = get(&reference("resnet/inputs.safetensors"), "x").clone();
    let f = det.img_backbone.forward_features(&x, false).unwrap();
    check("resnet stem", &f.stem, get(&out, "stem"));
    check("resnet maxpool", &f.pooled, get(&out, "maxpool"));
    check("resnet layer1", &f.stages[0], get(&out, "layer1"));
    check("resnet layer2", &f.stages[1], get(&out, "layer2"));

    // DepthHeightNet (fixtures/reference/depth_height_net): the checkpoint's context_conv has
    // the fixture's 8 output channels first, then 4 more.
    let inp = reference("depth_height_net/inputs.safetensors");
    let out = reference("depth_height_net/outputs.safetensors");
    let camera = get(&out, "mlp_input").reshape((2, 27)).unwrap();
    let lift = det
        .depth_height_net
        .forward_t(get(&inp, "x"), &camera, false)
        .unwrap();
    let want = get(&out, "out");
    check(
        "depth logits",
        lift.depth_logits.as_ref().unwrap(),
        &want.narrow(1, 0, 16).unwrap(),
    );
    check(
        "height logits",
        lift.height_logits.as_ref().unwrap(),
        &want.narrow(1, 16, 8).unwrap(),
    );
    assert_eq!(lift.context.dims(), &[2, 12, 12, 20]);
    check(
        "context (the fixture's 8 channels)",
        &lift.context.narrow(1, 0, 8).unwrap(),
        &want.narrow(1, 24, 8).unwrap(),
    );

    // VisFuser (fixtures/reference/fusion, `vis_fuser`).
    let inp = reference("fusion/inputs.safetensors");
    let out = reference("fusion/outputs.safetensors");
    let fused = det
        .fuser
        .as_ref()
        .unwrap()
        .forward_t(
            get(&inp, "vis_fuser.img_voxel_feats"),
            get(&inp, "vis_fuser.pts_voxel_feats"),
            false,
        )
        .unwrap();
    check("VisFuser", &fused, get(&out, "vis_fuser.out"));
}

#[test]
fn cfs_and_bevheight_layouts_select_their_modules() {
    let dir = tempfile::tempdir().unwrap();
    let r = import_to(dir.path(), "cobev_cfs.ckpt", None);
    assert_eq!(r.config.fusion.method, FusionMethod::Cfs);
    assert_eq!(r.config.fusion.cfs_variant, CfsVariant::Reference);
    assert_eq!(r.config.fusion.cfs_reduction_ratio, 10);
    cobev_pipeline::model::from_checkpoint(&r.checkpoint, &r.config).unwrap();
    // Every weight of the file arrived under its own name, values unchanged.
    let file = TorchFile::open(&input("cobev_cfs.ckpt")).unwrap();
    let written = checkpoint::load_tensors(&r.checkpoint.join(checkpoint::MODEL_FILE)).unwrap();
    assert_eq!(written.len(), r.imported);
    for (name, t) in &written {
        let src = &file.tensors[&format!("model.{name}")];
        assert_eq!(f64s(t), f64s(src), "{name}");
    }

    let dir = tempfile::tempdir().unwrap();
    let r = import_to(dir.path(), "bevheight.ckpt", None);
    assert_eq!(r.source, Source::BevHeight);
    assert_eq!(r.config.lifting.mode, LiftingMode::HeightOnly);
    let (vm, det, _) = cobev_pipeline::model::from_checkpoint(&r.checkpoint, &r.config).unwrap();
    assert!(det.fuser.is_none() && det.depth_height_net.depth.is_none());
    // backbone.height_net.* became backbone.depth_height_net.*.
    let file = TorchFile::open(&input("bevheight.ckpt")).unwrap();
    let vars = checkpoint::varmap_tensors(&vm);
    let k = "backbone.depth_height_net.height_conv.4.conv_offset.weight";
    assert_eq!(
        f64s(&vars[k]),
        f64s(&file.tensors["model.backbone.height_net.height_conv.4.conv_offset.weight"])
    );
}

#[test]
fn a_bare_state_dict_gives_the_same_config_from_its_shapes_and_buffers_alone() {
    // The CFS weights without the Lightning wrapper: no `model.` prefix, no hyper-parameters,
    // so every number comes from the buffers (read back to the config's decimals) and the
    // shapes, and the class names and NMS radii are the reference's.
    let dir = tempfile::tempdir().unwrap();
    let with_hp = import_to(dir.path(), "cobev_cfs.ckpt", None).config;
    let dir = tempfile::tempdir().unwrap();
    let r = import_to(dir.path(), "cobev_state_dict.pth", None);
    assert_eq!(r.source, Source::CoBev);
    let mut bare = r.config.clone();
    bare.name = with_hp.name.clone();
    assert_eq!(
        serde_json::to_value(&bare).unwrap(),
        serde_json::to_value(&with_hp).unwrap()
    );
    assert_eq!(r.config.grid.y_bound, [-25.6, 25.6, 1.6]);
    assert_eq!(r.config.frustum.height.max, 3.0);
    let w = r.warnings.join("\n");
    assert!(w.contains("class names not recorded"), "{w}");
}

#[test]
fn a_given_config_is_checked_and_its_convention_differences_reported() {
    let dir = tempfile::tempdir().unwrap();
    let derived = import_to(dir.path(), "cobev_cfs.ckpt", None).config;
    // The same model with the paper's conventions: the weights fit, the differences are noted.
    let mut paper = derived.clone();
    paper.convention = Convention::Paper;
    paper.fusion.cfs_variant = CfsVariant::Paper;
    let dir = tempfile::tempdir().unwrap();
    let r = import_to(dir.path(), "cobev_cfs.ckpt", Some(paper.clone()));
    assert!(!r.derived);
    let w = r.warnings.join("\n");
    assert!(
        w.contains("convention = Paper") && w.contains("fusion.cfs_variant = Paper"),
        "{w}"
    );
    let st = checkpoint::read_state(&r.checkpoint).unwrap();
    assert_eq!(st.model_config, serde_json::to_value(&paper).unwrap());

    // Other shapes: the mismatching keys are named with both shapes (the first 40 of them,
    // and how many there are).
    let mut wide = derived.clone();
    wide.lifting.mid_channels = 64;
    let e = import_err(dir.path(), &input("cobev_cfs.ckpt"), Some(wide));
    assert!(
        e.contains("`model.backbone.depth_height_net.context_conv.weight`: checkpoint [12, 32, 1, 1], model [12, 64, 1, 1]")
            && e.contains("(157 problems)")
            && e.ends_with("; …"),
        "{e}"
    );
    // Another fuser: its keys are missing, the file's have no place, and the hint says why.
    let mut vis = derived.clone();
    vis.fusion.method = FusionMethod::VisFuser;
    let e = import_err(dir.path(), &input("cobev_cfs.ckpt"), Some(vis));
    assert!(
        e.contains("`model.backbone.depth_height_feature_fuse.vis_enc.0.weight` is missing")
            && e.contains("`model.backbone.depth_height_feature_fuse.cbam3d_fusion.SpatialGate3d.spatial.conv.weight` has no place")
            && e.contains("the checkpoint's fuser is a CFSFusion"),
        "{e}"
    );
    // Another geometry with the same shapes: the buffers tell.
    let mut moved = derived.clone();
    moved.grid.x_bound = [0.0, 25.6, 0.8];
    moved.grid.y_bound = [-12.8, 12.8, 0.8];
    let e = import_err(dir.path(), &input("cobev_cfs.ckpt"), Some(moved));
    assert!(
        e.contains("voxel_size") && e.contains("grid.x_bound"),
        "{e}"
    );
    let mut bins = derived;
    bins.frustum.height.max = 4.0;
    let e = import_err(dir.path(), &input("cobev_cfs.ckpt"), Some(bins));
    assert!(
        e.contains("`model.backbone.frustum_height`") && e.contains("frustum.height"),
        "{e}"
    );
}

#[test]
fn torchvision_resnet_initialises_the_backbone_of_a_given_config() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = import_to(dir.path(), "cobev_visfuser.ckpt", None).config;
    let e = import_err(dir.path(), &input("resnet18.pth"), None);
    assert!(e.contains("resnet18.pth") && e.contains("--config"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let r = import_to(dir.path(), "resnet18.pth", Some(cfg.clone()));
    assert_eq!(r.source, Source::TorchvisionResNet);
    assert_eq!(
        r.imported, 100,
        "resnet18 without fc: 20 convs, 20 BatchNorms × 4"
    );
    assert!(r.initialised > 100);
    assert!(r.skipped.iter().any(|(k, _)| k == "fc.weight"));
    let (_vm, det, st) = cobev_pipeline::model::from_checkpoint(&r.checkpoint, &cfg).unwrap();
    assert_eq!(st.seed, 0);
    // The file's stem is the resnet fixture's.
    let out = reference("resnet/outputs.safetensors");
    let x = get(&reference("resnet/inputs.safetensors"), "x").clone();
    let f = det.img_backbone.forward_features(&x, false).unwrap();
    check("pth stem", &f.stem, get(&out, "stem"));
    check("pth maxpool", &f.pooled, get(&out, "maxpool"));
    // A ResNet-50 config does not take a ResNet-18.
    let mut r50 = cfg;
    r50.backbone.depth = 50;
    let e = import_err(dir.path(), &input("resnet18.pth"), Some(r50));
    assert!(
        e.contains("`layer1.0.conv3.weight` is missing")
            && e.contains(
                "`layer1.0.conv1.weight`: checkpoint [64, 64, 3, 3], model [64, 64, 1, 1]"
            ),
        "{e}"
    );
}

#[test]
fn every_tensor_layout_torch_writes_is_read() {
    let f = TorchFile::open(&input("tensor_layouts.pth")).unwrap();
    assert!(!f.nested);
    for case in [
        "offset",
        "transposed",
        "permuted",
        "strided",
        "broadcast",
        "scalar",
    ] {
        let (v, c) = (
            &f.tensors[&format!("{case}.view")],
            &f.tensors[&format!("{case}.copy")],
        );
        assert_eq!(v.dims(), c.dims(), "{case}");
        assert_eq!(f64s(v), f64s(c), "{case}");
    }
    assert_eq!(f.tensors["permuted.view"].dims(), &[5, 3, 2, 4]);
    assert_eq!(f.tensors["scalar.view"].dims(), &[] as &[usize]);
    assert_eq!(f.tensors["empty"].dims(), &[0, 3]);
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(input("tensor_layouts.json")).unwrap())
            .unwrap();
    for (k, dtype) in [
        ("f16", DType::F16),
        ("bf16", DType::BF16),
        ("f64", DType::F64),
        ("i64", DType::I64),
        ("u8", DType::U8),
    ] {
        let t = &f.tensors[k];
        assert_eq!(t.dtype(), dtype, "{k}");
        let want: Vec<f64> = serde_json::from_value(expected[k].clone()).unwrap();
        assert_eq!(f64s(t), want, "{k}");
    }
}

#[test]
fn broken_and_foreign_files_are_errors_naming_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    // One key removed, one of the wrong shape: both named, with the official names.
    let e = import_err(dir.path(), &input("broken.ckpt"), None);
    assert!(e.contains("broken.ckpt"), "{e}");
    assert!(
        e.contains("`model.backbone.depth_height_net.depth_se.conv_reduce.bias` is missing"),
        "{e}"
    );
    assert!(
        e.contains(
            "`model.head.task_heads.2.dim.1.weight`: checkpoint [4, 64, 3, 3], model [3, 64, 3, 3]"
        ),
        "{e}"
    );
    // An int32 tensor: named, with what the reader cannot decode.
    let e = import_err(dir.path(), &input("unsupported_dtype.pth"), None);
    assert!(
        e.contains("unsupported_dtype.pth") && e.contains("`counts`") && e.contains("IntStorage"),
        "{e}"
    );
    // Not PyTorch files at all.
    let text = dir.path().join("notes.ckpt");
    std::fs::write(&text, "not a checkpoint\n").unwrap();
    let e = import_err(dir.path(), &text, None);
    assert!(
        e.contains("notes.ckpt") && e.contains("not a PyTorch checkpoint"),
        "{e}"
    );
    let st = fixture_path("reference/resnet/weights.safetensors");
    let e = import_err(dir.path(), &st, None);
    assert!(
        e.contains("weights.safetensors") && e.contains("not a PyTorch checkpoint"),
        "{e}"
    );
    let e = import_err(dir.path(), &dir.path().join("nope.ckpt"), None);
    assert!(e.contains("nope.ckpt") && e.contains("no such file"), "{e}");
    // A truncated checkpoint (a partial download).
    let bytes = std::fs::read(input("cobev_cfs.ckpt")).unwrap();
    let cut = dir.path().join("cut.ckpt");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = import_err(dir.path(), &cut, None);
    assert!(e.contains("cut.ckpt") && e.contains("zip"), "{e}");
    // A torch file of something else: the tensor layouts file is neither layout.
    let e = import_err(dir.path(), &input("tensor_layouts.pth"), None);
    assert!(
        e.contains("neither a CoBEV") && e.contains("`offset`"),
        "{e}"
    );
}
