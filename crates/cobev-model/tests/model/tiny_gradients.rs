//! A training step of the tiny config reaches every trainable parameter: after one AdamW step
//! (which moves the BEV trunk's zero-initialised residual γ off 0, behind which mmdet's init
//! hides the blocks), a forward + backward gives every trainable tensor a non-zero gradient,
//! and the frozen stem of the image backbone none.

use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::frames::{CameraCalib, EgoBox, Vec3};
use cobev_model::batch::Batch;
use cobev_model::config::DetectorConfig;
use cobev_model::detector::Detector;
use cobev_model::head::targets::GtObject;
use cobev_model::lifting::lifting_geometry::LiftingCamera;

fn obj(x: f64, y: f64, l: f64, w: f64, h: f64, label: usize) -> GtObject {
    GtObject {
        ego_box: EgoBox {
            center: Vec3::new(x, y, h / 2.0),
            l,
            w,
            h,
            yaw: 0.4,
        },
        label,
        velocity: [0.0, 0.0],
    }
}

#[test]
fn one_step_reaches_every_trainable_parameter() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.json");
    let cfg = DetectorConfig::from_json_file(path).unwrap();
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let det = Detector::new(cfg.clone(), VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let [h, w] = cfg.frustum.final_dim;
    let ida = IdaParams::test_time((1920, 1080), [h as u32, w as u32], [0.0, 0.0]);
    let cams: Vec<LiftingCamera> = (0..2)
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
    // Every class of every task has an object, so every regression branch has a target; each
    // task has an odd number of them, since a bias's L1 gradient is a sum of ±1 per object and
    // two objects can cancel exactly.
    let names = cfg.head.class_names();
    let label = |n: &str| names.iter().position(|c| c == n).unwrap();
    let gt = vec![
        vec![
            obj(20.0, -3.0, 4.5, 1.9, 1.5, label("car")),
            obj(30.0, 4.0, 9.0, 2.5, 3.2, label("truck")),
            obj(25.0, 1.0, 0.6, 0.6, 1.7, label("pedestrian")),
        ],
        vec![
            obj(35.0, -6.0, 11.0, 2.6, 3.1, label("bus")),
            obj(18.0, 2.0, 1.8, 0.6, 1.6, label("bicycle")),
            obj(42.0, 8.0, 7.5, 2.4, 3.0, label("truck")),
        ],
    ];
    let batch = Batch {
        ids: vec!["a".into(), "b".into()],
        images: Tensor::randn(0f32, 1.0, (2, 3, h, w), &dev).unwrap(),
        cameras: cams,
        camera_vectors: Tensor::from_vec(vecs, (2, 27), &dev).unwrap(),
        gt,
        lift_targets: None,
    };
    let trainable = det.trainable_vars(&vm);
    let vars: Vec<_> = trainable.iter().map(|(_, v)| v.clone()).collect();
    let mut opt = AdamW::new(vars, ParamsAdamW::default()).unwrap();
    let loss = det.forward_train(&batch).unwrap();
    opt.backward_step(&loss.total).unwrap();

    let loss = det.forward_train(&batch).unwrap();
    let grads = loss.total.backward().unwrap();
    let mut missing = Vec::new();
    for (name, v) in &trainable {
        let g = grads.get(v).map(|g| {
            g.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        });
        match g {
            Some(m) if m > 0.0 && m.is_finite() => {}
            other => missing.push(format!("{name}: {other:?}")),
        }
    }
    assert!(
        missing.is_empty(),
        "no gradient for:\n{}",
        missing.join("\n")
    );
    // Every module of the network is among the trainable tensors.
    for prefix in [
        "backbone.img_backbone.layer1",
        "backbone.img_neck",
        "backbone.depth_height_net.depth_conv",
        "backbone.depth_height_net.height_conv",
        "backbone.depth_height_feature_fuse",
        "head.trunk",
        "head.neck",
        "head.shared_conv",
        "head.task_heads.3",
    ] {
        assert!(
            trainable.iter().any(|(n, _)| n.starts_with(prefix)),
            "nothing trainable under {prefix}"
        );
    }
    // Without pretrained weights `frozen_stages = 0` freezes nothing: the random stem trains
    // and gets a gradient.
    assert_eq!(cfg.backbone.frozen_stages, 0);
    assert!(cfg.backbone.pretrained.is_none());
    let d = vm.data().lock().unwrap();
    let stem = &d["backbone.img_backbone.conv1.weight"];
    assert!(trainable
        .iter()
        .any(|(n, _)| n.starts_with("backbone.img_backbone.conv1.")));
    assert!(grads.get(stem.as_tensor()).is_some());
    assert!(!trainable.iter().any(|(n, _)| n.ends_with("running_mean")));
    drop(d);
    // With pretrained weights the same setting freezes the stem (conv1 + bn1).
    let mut pre = cfg.clone();
    pre.backbone.pretrained = Some("resnet18.pth".into());
    let vm2 = VarMap::new();
    let det2 = Detector::new(pre, VarBuilder::from_varmap(&vm2, DType::F32, &dev)).unwrap();
    let frozen: Vec<String> = det2
        .trainable_vars(&vm2)
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    assert!(!frozen
        .iter()
        .any(|n| n.starts_with("backbone.img_backbone.conv1.")
            || n.starts_with("backbone.img_backbone.bn1.")));
    assert!(frozen
        .iter()
        .any(|n| n.starts_with("backbone.img_backbone.layer1.")));
}
