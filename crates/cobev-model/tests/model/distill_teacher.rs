//! The distillation teacher: the fusion layer (shapes, names, f64 gradients) and the gradient
//! flow of distillation through a teacher and a student built around a detector.

use crate::module_gradcheck::{assert_all_touched, check_module};
use candle_core::Module;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::frames::{EgoBox, Vec3};
use cobev_model::bev::bev_encoder::BevEncoder;
use cobev_model::config::{BevEncoderConfig, DetectorConfig, HeadConfig};
use cobev_model::distillation::bev_distillation::{
    distillation_loss, DistillAdapter, DistillConfig, DistillInputs,
};
use cobev_model::distillation::lidar_branch::LidarBranchConfig;
use cobev_model::distillation::teacher::{student_levels, BevDetector, Teacher};
use cobev_model::distillation::teacher::{BevFuser, TeacherConfig};
use cobev_model::head::centerpoint_head::{CenterPointHead, HeadOutput};
use cobev_model::head::losses::detection_loss;
use cobev_model::head::targets::{build_targets, GtObject, TargetSpec};
use cobev_model::nn::{Conv2d, Conv2dConfig};
use cobev_ops::gradcheck::seeded_randn;

#[test]
fn fuser_shapes_and_names() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let f = BevFuser::new(
        5,
        3,
        3,
        VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("fuser"),
    )
    .unwrap();
    let mut names: Vec<(String, Vec<usize>)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().dims().to_vec()))
        .collect();
    names.sort();
    let want: Vec<(String, Vec<usize>)> = vec![
        ("fuser.0.bn.bias".into(), vec![5]),
        ("fuser.0.bn.running_mean".into(), vec![5]),
        ("fuser.0.bn.running_var".into(), vec![5]),
        ("fuser.0.bn.weight".into(), vec![5]),
        ("fuser.0.conv.weight".into(), vec![5, 8, 3, 3]),
        ("fuser.1.bn.bias".into(), vec![5]),
        ("fuser.1.bn.running_mean".into(), vec![5]),
        ("fuser.1.bn.running_var".into(), vec![5]),
        ("fuser.1.bn.weight".into(), vec![5]),
        ("fuser.1.conv.weight".into(), vec![5, 5, 3, 3]),
    ];
    assert_eq!(names, want);
    let cam = Tensor::zeros((2, 5, 6, 4), DType::F32, &dev).unwrap();
    let lid = Tensor::zeros((2, 3, 6, 4), DType::F32, &dev).unwrap();
    assert_eq!(f.forward_t(&cam, &lid, true).unwrap().dims(), [2, 5, 6, 4]);
    // Mismatched grids or channels are errors, not broadcasts.
    let bad = Tensor::zeros((2, 3, 4, 6), DType::F32, &dev).unwrap();
    assert!(f.forward_t(&cam, &bad, true).is_err());
    assert!(f.forward_t(&lid, &lid, true).is_err());
}

#[test]
fn fuser_gradients_match_finite_differences() {
    // Both maps in one input tensor (channels 0..3 camera, 3..5 LiDAR) so the check covers both.
    let x = seeded_randn(&[2, 5, 4, 3], 17, &Device::Cpu).unwrap();
    let (rep, names) = check_module(
        &|vb| BevFuser::new(3, 2, 3, vb),
        &|m, x| m.forward_t(&x.narrow(1, 0, 3)?, &x.narrow(1, 3, 2)?, true),
        x,
        40,
        3,
    );
    assert_all_touched(&rep, &names);
}

#[test]
fn teacher_config_validation_names_the_field() {
    TeacherConfig::default().validate().unwrap();
    let mut c = TeacherConfig::default();
    c.lidar.channels[0] = 0;
    assert_eq!(c.validate().unwrap_err().field, "lidar.channels[0]");
    let c = TeacherConfig {
        fuser_kernel: 4,
        ..Default::default()
    };
    assert_eq!(c.validate().unwrap_err().field, "fuser_kernel");
}

// ---------------------------------------------------------------------------------------------
// Teacher around a detector: gradient flow through the distillation losses
// ---------------------------------------------------------------------------------------------

/// A small stand-in for the detector: a conv "camera branch" on a BEV-sized image, and the real
/// BEV encoder and CenterPoint head.
struct ToyDetector {
    camera: Conv2d,
    bev: BevEncoder,
    head: CenterPointHead,
    channels: usize,
}

fn toy_cfg() -> DetectorConfig {
    let mut c = DetectorConfig::default();
    c.grid.x_bound = [0.0, 12.8, 0.8];
    c.grid.y_bound = [-6.4, 6.4, 0.8];
    c.grid.z_bound = [-2.0, 2.0, 4.0];
    c.bev_encoder = BevEncoderConfig {
        depth: 18,
        base_channels: 4,
        strides: vec![1, 2],
        neck_out_channels: vec![2, 2, 2],
    };
    c.head = HeadConfig {
        tasks: vec![vec!["car".into()], vec!["pedestrian".into()]],
        share_conv_channels: 4,
        head_conv: 4,
        velocity: false,
        ..HeadConfig::default()
    };
    c.loss.code_weights.truncate(8);
    c.decode.nms_min_radius = vec![4.0, 0.175];
    c.validate().unwrap();
    c
}

impl ToyDetector {
    fn new(cfg: &DetectorConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let channels = 3;
        Ok(ToyDetector {
            camera: Conv2d::new(
                3,
                channels,
                3,
                Conv2dConfig::default().padding(1),
                vb.pp("cam"),
            )?,
            bev: BevEncoder::new(&cfg.bev_encoder, channels, vb.pp("head"))?,
            head: CenterPointHead::new(cfg.bev_encoder.out_channels(), &cfg.head, vb.pp("head"))?,
            channels,
        })
    }
}

impl BevDetector for ToyDetector {
    type Input = Tensor;
    fn camera_bev(&self, input: &Tensor, _train: bool) -> candle_core::Result<Tensor> {
        self.camera.forward(input)?.relu()
    }
    fn encode_bev(&self, bev: &Tensor, train: bool) -> candle_core::Result<(Tensor, HeadOutput)> {
        let high = self.bev.forward_t(bev, train)?;
        let head = self.head.forward_t(&high, train)?;
        Ok((high, head))
    }
    fn bev_channels(&self) -> usize {
        self.channels
    }
}

fn toy_objects() -> Vec<Vec<GtObject>> {
    let o = |x: f64, y: f64, label| GtObject {
        ego_box: EgoBox {
            center: Vec3::new(x, y, 0.8),
            l: 4.0,
            w: 1.8,
            h: 1.5,
            yaw: 0.2,
        },
        label,
        velocity: [0.0, 0.0],
    };
    vec![vec![o(5.0, 1.0, 0), o(9.0, -3.0, 1)], vec![o(3.0, -2.0, 0)]]
}

#[test]
fn distillation_gradients_reach_student_and_adapter_never_the_teacher() {
    let dev = Device::Cpu;
    let cfg = toy_cfg();
    let (ny, nx) = cfg.bev_size();
    let tc = TeacherConfig {
        lidar: LidarBranchConfig {
            z_bound: [-2.0, 2.0, 1.0],
            channels: vec![2, 3],
            out_channels: 2,
            ..Default::default()
        },
        ..Default::default()
    };
    // The teacher on its own VarMap (Vars, as if still trainable), the student and the adapter
    // on another.
    let tvm = VarMap::new();
    let tvb = VarBuilder::from_varmap(&tvm, DType::F32, &dev);
    let teacher = Teacher::new(
        ToyDetector::new(&cfg, tvb.clone()).unwrap(),
        &tc,
        &cfg.grid,
        cfg.convention,
        tvb,
    )
    .unwrap();
    let svm = VarMap::new();
    let svb = VarBuilder::from_varmap(&svm, DType::F32, &dev);
    let student = ToyDetector::new(&cfg, svb.clone()).unwrap();
    let adapter = DistillAdapter::new(3, svb.pp("distill_adapter")).unwrap();

    let images = seeded_randn(&[2, 3, ny, nx], 1, &dev)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let clouds: Vec<Vec<[f32; 4]>> = vec![
        vec![
            [5.0, 1.0, 0.5, 30.0],
            [5.5, 1.2, 1.2, 60.0],
            [8.8, -3.1, 0.2, 10.0],
        ],
        vec![[3.1, -2.0, 0.7, 90.0]],
    ];
    let refs: Vec<&[[f32; 4]]> = clouds.iter().map(|c| c.as_slice()).collect();
    let t = teacher.forward_t(&images, &refs, false).unwrap();
    let s = student_levels(&student, &images, true).unwrap();
    assert_eq!(t.low.dims(), s.low.dims());
    assert_eq!(t.high.dims(), s.high.dims());
    assert_eq!(t.low.dims(), [2, 3, ny, nx]);

    let spec = TargetSpec::from_config(&cfg);
    let gts = toy_objects();
    let targets = build_targets(&spec, &gts);
    let det = detection_loss(&s.head, &targets, &cfg.loss).unwrap();
    let dc = DistillConfig::default();
    let inp = DistillInputs {
        targets: &targets,
        spec: &spec,
        gts: &gts,
        loss_cfg: &cfg.loss,
        cfg: &dc,
    };
    let l = distillation_loss(&s, &t, Some(&adapter), &det, &inp).unwrap();
    for x in [&l.low, &l.high, &l.total] {
        assert!(x.to_scalar::<f32>().unwrap() > 0.0);
    }
    let g = l.total.backward().unwrap();
    let is_buffer = |n: &str| n.ends_with("running_mean") || n.ends_with("running_var");
    for (n, v) in tvm.data().lock().unwrap().iter() {
        assert!(
            g.get(v.as_tensor()).is_none(),
            "teacher variable {n} got a gradient"
        );
    }
    let mut adapter_seen = 0;
    for (n, v) in svm.data().lock().unwrap().iter() {
        if is_buffer(n) {
            continue;
        }
        let gv = g.get(v.as_tensor());
        assert!(gv.is_some(), "student variable {n} got no gradient");
        if n.starts_with("distill_adapter.") {
            adapter_seen += 1;
            let m = gv
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(m > 0.0, "adapter {n}: zero gradient");
        }
    }
    assert_eq!(adapter_seen, 6);
    // Wrong cloud count is an error.
    assert!(teacher.forward_t(&images, &refs[..1], false).is_err());
}
