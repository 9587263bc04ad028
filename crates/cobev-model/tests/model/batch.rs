//! Samples → model input: image resampling by the ida, normalisation, camera geometry and
//! vector, ground truth through the class lists and the bda.

use candle_core::Device;
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::classes::ClassMap;
use cobev_data::frames::{CameraCalib, EgoBox, Vec3};
use cobev_data::sample::{ClassList, Sample, SampleObject};
use cobev_model::batch::{Batch, SampleAugmentation};
use cobev_model::config::DetectorConfig;
use image::{Rgb, RgbImage};

fn tiny() -> DetectorConfig {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.json");
    DetectorConfig::from_json_file(p).unwrap()
}

/// The fixtures' DAIR-like camera seen at w×h.
fn calib(w: u32, h: u32) -> CameraCalib {
    let mut c = CameraCalib::dair_like();
    let s = w as f64 / 1920.0;
    for j in 0..3 {
        c.k[(0, j)] *= s;
        c.k[(1, j)] *= s;
    }
    c.image_size = (w, h);
    c
}

fn object(raw: &str, classes: &ClassList, b: Option<EgoBox>) -> SampleObject {
    SampleObject {
        class_raw: raw.into(),
        class_id: classes.id(raw),
        ego_box: b,
        bbox: [0.0; 4],
        truncated: 0.0,
        occluded: 0,
        alpha: 0.0,
    }
}

fn sample(classes: &ClassList) -> Sample {
    // 320×180, one colour per quadrant so the resampled image can be checked.
    let img = RgbImage::from_fn(320, 180, |x, y| match (x < 160, y < 90) {
        (true, true) => Rgb([200, 10, 10]),
        (false, true) => Rgb([10, 200, 10]),
        (true, false) => Rgb([10, 10, 200]),
        (false, false) => Rgb([250, 250, 250]),
    });
    let c = calib(320, 180);
    let b = |x: f64, y: f64| EgoBox {
        center: Vec3::new(x, y, 0.8),
        l: 4.5,
        w: 1.9,
        h: 1.6,
        yaw: 0.3,
    };
    Sample {
        id: "000042".into(),
        image: img,
        ground: c.ground(),
        calib: c,
        objects: vec![
            object("Car", classes, Some(b(20.0, 1.0))),
            object("Cyclist", classes, Some(b(25.0, -2.0))),
            object("Van", classes, Some(b(30.0, 3.0))),
            object("TrafficCone", classes, Some(b(15.0, 0.0))), // not a tiny-head class
            object("Car", classes, None),                       // 2D-only annotation
            object("Tram", classes, Some(b(40.0, 0.0))),        // dropped by the map
        ],
        points: None,
        depth_points: None,
    }
}

#[test]
fn batch_from_samples() {
    let cfg = tiny();
    let classes = ClassList::training(ClassMap::preset("dair-train").unwrap());
    let s = sample(&classes);
    let test = SampleAugmentation::test_time((320, 180), &cfg);
    let bda = BdaParams {
        rotate_deg: 10.0,
        scale: 1.05,
        flip_dx: false,
        flip_dy: true,
    };
    let aug = SampleAugmentation { bda, ..test };
    let dev = Device::Cpu;
    let batch =
        Batch::from_samples(&[s.clone(), s.clone()], &[test, aug], &classes, &cfg, &dev).unwrap();
    assert_eq!(batch.len(), 2);
    assert_eq!(batch.images.dims(), [2, 3, 96, 160]);
    assert_eq!(batch.camera_vectors.dims(), [2, 27]);
    // The network sees B, G, R: channel 0 of the top-left (red) quadrant is blue = 10.
    let px = |c: usize, y: usize, x: usize| {
        batch
            .images
            .get(0)
            .unwrap()
            .get(c)
            .unwrap()
            .get(y)
            .unwrap()
            .get(x)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let want_b = ((10.0 - cfg.image.mean[0]) / cfg.image.std[0]) as f32;
    let want_r = ((200.0 - cfg.image.mean[2]) / cfg.image.std[2]) as f32;
    assert!((px(0, 10, 10) - want_b).abs() < 1e-5);
    assert!((px(2, 10, 10) - want_r).abs() < 1e-5);
    // Car, Cyclist (→ bicycle) and Van (→ car) are kept; the cone, the 2D-only box and the
    // unmapped class are not.
    let names = cfg.head.class_names();
    let labels: Vec<&str> = batch.gt[0]
        .iter()
        .map(|g| names[g.label].as_str())
        .collect();
    assert_eq!(labels, ["car", "bicycle", "car"]);
    // Sample 1's boxes went through its bda, sample 0's did not.
    let b0 = batch.gt[0][0].ego_box;
    let b1 = batch.gt[1][0].ego_box;
    assert_eq!(b0, s.objects[0].ego_box.unwrap());
    assert_eq!(b1, bda.apply_box(&b0));
    assert!((b1.l - 4.5 * 1.05).abs() < 1e-12);
    // The geometry carries the calibration and the two matrices; the camera vector is its.
    assert_eq!(batch.cameras[1].bda, bda.matrix());
    assert_eq!(batch.cameras[0].ida, test.ida.matrix());
    let v: Vec<f32> = batch.camera_vectors.get(1).unwrap().to_vec1().unwrap();
    let want: Vec<f32> = batch.cameras[1]
        .camera_vector()
        .iter()
        .map(|&x| x as f32)
        .collect();
    assert_eq!(v, want);
}

#[test]
fn bad_batches_are_errors() {
    let cfg = tiny();
    let classes = ClassList::training(ClassMap::preset("dair-train").unwrap());
    let s = sample(&classes);
    let dev = Device::Cpu;
    let test = SampleAugmentation::test_time((320, 180), &cfg);
    assert!(Batch::from_samples(std::slice::from_ref(&s), &[], &classes, &cfg, &dev).is_err());
    assert!(Batch::from_samples(&[], &[], &classes, &cfg, &dev).is_err());
    // An ida whose crop is not the network input size.
    let wrong = SampleAugmentation {
        ida: IdaParams::test_time((320, 180), [64, 128], [0.0, 0.0]),
        ..test
    };
    let e =
        Batch::from_samples(std::slice::from_ref(&s), &[wrong], &classes, &cfg, &dev).unwrap_err();
    assert!(e.to_string().contains("000042"), "{e}");
    // A calibration with NaN is refused with the sample's id.
    let mut bad = s;
    bad.calib.k[(0, 0)] = f64::NAN;
    let e = Batch::from_samples(&[bad], &[test], &classes, &cfg, &dev).unwrap_err();
    assert!(e.to_string().contains("000042"), "{e}");
}
