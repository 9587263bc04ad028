//! End-to-end finite-difference check (f64) of the assembled detector: the detection loss of
//! a micro CoBEV (every module present, tiny widths and maps) against the input image and a
//! parameter in each module. The modules have their own checks; this one covers how they are
//! wired: the shared context feeding both lifting branches, the per-sample pooling plans, the
//! fuser's [B, C, Y, X] output, the BEV map feeding both the trunk and the neck, the loss.

use crate::module_gradcheck::{assert_all_touched, check_module_params};
use candle_core::{Device, Tensor};
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::frames::{CameraCalib, EgoBox, Vec3};
use cobev_model::batch::Batch;
use cobev_model::config::{DetectorConfig, LiftingMode, SingleBranchBev};
use cobev_model::detector::Detector;
use cobev_model::head::targets::GtObject;
use cobev_model::lifting::lifting_geometry::LiftingCamera;
use cobev_ops::gradcheck::seeded_uniform;

fn micro(mode: LiftingMode) -> DetectorConfig {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.json");
    let mut c = DetectorConfig::from_json_file(p).unwrap();
    c.frustum.final_dim = [64, 96];
    c.frustum.depth.min = 4.0;
    c.frustum.depth.max = 60.0;
    c.frustum.depth.step = 14.0;
    c.frustum.height.count = 3;
    c.grid.x_bound = [0.0, 51.2, 6.4];
    c.grid.y_bound = [-25.6, 25.6, 6.4];
    c.image_neck.out_channels = vec![2, 2, 2, 2];
    c.lifting.mode = mode;
    c.lifting.context_channels = 3;
    c.lifting.mid_channels = 4;
    // Dropout would draw a new mask per evaluation.
    c.lifting.aspp_dropout = 0.0;
    // Without pretrained weights the stem trains, so its BatchNorm would run on batch
    // statistics: every image pixel then moves every pre-ReLU value of the stem, and a central
    // difference on the image crosses a ReLU or max-pool kink somewhere (relative error 1e-4 on
    // one element). The image backbone's BatchNorms use running statistics here, as the frozen
    // stem did before; train-mode BatchNorm has its own finite-difference checks (nn_layers,
    // cobev_ops::channel_affine) and runs in every other module of this check.
    c.backbone.norm_eval = true;
    c.fusion.cfs_reduction_ratio = 2;
    c.bev_encoder.base_channels = 2;
    c.bev_encoder.neck_out_channels = vec![2, 2, 2, 2];
    c.head.tasks = vec![vec!["car".into()], vec!["pedestrian".into()]];
    c.head.share_conv_channels = 3;
    c.head.head_conv = 2;
    c.decode.nms_min_radius = vec![4.0, 0.175];
    c.validate().unwrap();
    c
}

fn batch(cfg: &DetectorConfig, images: Tensor) -> Batch {
    let [h, w] = cfg.frustum.final_dim;
    let ida = IdaParams::test_time((1920, 1080), [h as u32, w as u32], [0.0, 0.0]);
    let bdas = [
        BdaParams::IDENTITY,
        BdaParams {
            rotate_deg: 5.0,
            ..BdaParams::IDENTITY
        },
    ];
    let cams: Vec<LiftingCamera> = bdas
        .iter()
        .map(|b| LiftingCamera::new(CameraCalib::dair_like(), ida.matrix(), b.matrix()).unwrap())
        .collect();
    let vecs: Vec<f64> = cams.iter().flat_map(|c| c.camera_vector()).collect();
    let o = |x: f64, y: f64, l: f64, w: f64, label: usize| GtObject {
        ego_box: EgoBox {
            center: Vec3::new(x, y, 0.8),
            l,
            w,
            h: 1.6,
            yaw: 0.3,
        },
        label,
        velocity: [0.0, 0.0],
    };
    Batch {
        ids: vec!["a".into(), "b".into()],
        images,
        cameras: cams,
        camera_vectors: Tensor::from_vec(vecs, (2, 27), &Device::Cpu).unwrap(),
        gt: vec![
            vec![o(22.0, 1.0, 4.5, 1.9, 0), o(30.0, -4.0, 0.6, 0.6, 1)],
            vec![o(26.0, 3.0, 4.2, 1.8, 0)],
        ],
        lift_targets: None,
    }
}

fn check(mode: LiftingMode, params: &[&str]) {
    check_config(micro(mode), params)
}

fn check_config(cfg: DetectorConfig, params: &[&str]) {
    let [h, w] = cfg.frustum.final_dim;
    let x = seeded_uniform(&[2, 3, h, w], -2.0, 2.0, 1, &Device::Cpu).unwrap();
    let build = |vb: candle_nn::VarBuilder| Detector::new(cfg.clone(), vb);
    let fwd = |d: &Detector, x: &Tensor| -> candle_core::Result<Tensor> {
        let b = batch(d.config(), x.clone());
        // Pooling must have reached the BEV grid, or the image would get no gradient.
        Ok(d.forward_train(&b)?.total)
    };
    let select = |n: &str| params.contains(&n);
    let (rep, names) = check_module_params(&build, &fwd, x, 6, 3, &select);
    assert_eq!(names.len(), 1 + params.len(), "{names:?}");
    assert_all_touched(&rep, &names);
    assert!(rep.max_rel_err() < 1e-5, "{rep:?}");
}

#[test]
fn hybrid_detector_gradients_match_finite_differences() {
    check(
        LiftingMode::Hybrid,
        &[
            "backbone.img_backbone.layer4.1.conv2.weight",
            "backbone.img_neck.deblocks.3.0.weight",
            "backbone.depth_height_net.reduce_conv.0.weight",
            "backbone.depth_height_net.depth_conv.5.weight",
            "backbone.depth_height_net.height_layer.weight",
            "backbone.depth_height_net.context_conv.bias",
            "backbone.depth_height_feature_fuse.img_enc.0.weight",
            "head.trunk.conv1.weight",
            "head.neck.deblocks.0.0.weight",
            "head.task_heads.1.dim.1.weight",
        ],
    );
}

#[test]
fn single_branch_detector_gradients_match_finite_differences() {
    check(
        LiftingMode::HeightOnly,
        &[
            "backbone.depth_height_net.height_layer.weight",
            "head.neck.deblocks.0.0.weight",
        ],
    );
}

/// A single branch through the hybrid's volume reduction (`single_branch_bev =
/// volume_reduction`): partial pillars in, the reduction wired between pooling and the trunk.
#[test]
fn single_branch_volume_reduction_gradients_match_finite_differences() {
    let mut cfg = micro(LiftingMode::DepthOnly);
    cfg.lifting.single_branch_bev = SingleBranchBev::VolumeReduction;
    check_config(
        cfg,
        &[
            "backbone.depth_height_net.depth_conv.5.weight",
            "backbone.depth_height_feature_fuse.volume_pp.model.0.conv1.weight",
            "head.neck.deblocks.0.0.weight",
        ],
    );
}
