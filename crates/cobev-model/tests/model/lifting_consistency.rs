//! The lifting geometry the detector builds from a real sample agrees with the sample's own
//! labels: for every labelled object of a synthetic frame, under a random ida (resize, crop,
//! flip, rotation) and bda (rotation, scale, flips), the pixel where the object's centre and
//! bottom centre project — moved by the ida the way `IdaParams::apply_image` moves the image —
//! lifts
//! * through the depth branch, at the point's camera depth, and
//! * through the height branch, at the point's height above the ground,
//!
//! to the point moved by the bda, i.e. to where the batch's (bda-augmented) ground-truth box
//! is. The reference-parity tests check the formulas on the reference's matrices; this checks
//! the matrices `Batch` assembles from a `Sample` (calibration, ida, bda) against the labels.

use candle_core::Device;
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::classes::ClassMap;
use cobev_data::dataset::Source;
use cobev_data::formats::dair::DairDataset;
use cobev_data::frames::transform_point;
use cobev_data::sample::SampleOptions;
use cobev_model::batch::{Batch, SampleAugmentation};
use cobev_model::config::DetectorConfig;
use cobev_model::lifting::lifting_geometry::LiftingTransform;
use cobev_synth::config::SynthConfig;
use nalgebra::Vector2;

fn tiny() -> DetectorConfig {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.json");
    DetectorConfig::from_json_file(p).unwrap()
}

#[test]
fn lifted_label_pixels_land_on_the_augmented_boxes() {
    let cfg = tiny();
    let dir = tempfile::tempdir().unwrap();
    let synth = SynthConfig {
        intersections: 2,
        frames_per_intersection: 1,
        image_scale: 0.5,
        heterologous_every: 0,
        val_every: 0,
        ..SynthConfig::default()
    };
    cobev_synth::dataset::generate(&synth, dir.path()).unwrap();
    let ds = DairDataset::open(dir.path()).unwrap();
    let opts = SampleOptions::with_map(ClassMap::preset("dair-train").unwrap());
    let src = Source::Dair(ds.clone());
    let [fh, fw] = cfg.frustum.final_dim;
    let mut checked = 0;
    let mut batch_boxes = 0;
    for (k, id) in ds.ids().enumerate() {
        let s = src.load(id, &opts).unwrap();
        let test = IdaParams::test_time(s.image.dimensions(), [fh as u32, fw as u32], [0.0, 0.0]);
        // A training-style ida around the test-time one, and a bda with every part active.
        let ida = IdaParams {
            resize: test.resize * 1.1,
            resize_dims: [
                (s.image.width() as f64 * test.resize * 1.1) as u32,
                (s.image.height() as f64 * test.resize * 1.1) as u32,
            ],
            crop: {
                let [x0, y0, _, _] = test.crop;
                let (x0, y0) = (x0 + 3, y0 + 5);
                [x0, y0, x0 + fw as i32, y0 + fh as i32]
            },
            flip: k % 2 == 0,
            rotate_deg: 4.0,
        };
        let bda = BdaParams {
            rotate_deg: -12.0,
            scale: 1.04,
            flip_dx: k % 2 == 1,
            flip_dy: true,
        };
        let aug = SampleAugmentation { ida, bda };
        let batch = Batch::from_samples(
            std::slice::from_ref(&s),
            &[aug],
            &opts.classes,
            &cfg,
            &Device::Cpu,
        )
        .unwrap();
        let tf = LiftingTransform::new(&batch.cameras[0], cfg.convention);
        let ego2cam = s.calib.ego2cam();
        let bda_m = bda.matrix();
        let boxes: Vec<_> = s.objects.iter().filter_map(|o| o.ego_box).collect();
        // Every box of the batch (what the targets read) is a sample box moved by the bda.
        batch_boxes += batch.gt[0].len();
        for g in &batch.gt[0] {
            let found = boxes
                .iter()
                .any(|o| (transform_point(&bda_m, &o.center) - g.ego_box.center).norm() < 1e-9);
            assert!(
                found,
                "{id}: batch box {:?} is no sample box moved by the bda",
                g.ego_box
            );
        }
        for o in &boxes {
            for p in [o.center, o.bottom_center()] {
                let pc = transform_point(&ego2cam, &p);
                if pc.z < 1.0 {
                    continue;
                }
                let Some(px) = s.calib.project_ego(&p) else {
                    continue;
                };
                let aug_px = ida.apply_pixel(&Vector2::new(px.x, px.y));
                let want = transform_point(&bda_m, &p);
                let via_depth = tf.depth_point(aug_px.x, aug_px.y, pc.z);
                assert!(
                    (via_depth - want).norm() < 1e-6 * (1.0 + want.norm()),
                    "{id}: depth branch {via_depth:?}, want {want:?}"
                );
                // Height above the ground plane (the synthetic ego ground is z = 0).
                let h = p.z;
                let via_height = tf.height_point(aug_px.x, aug_px.y, h);
                if via_height.x.is_nan() {
                    continue; // ray above the horizon for this height (paper convention)
                }
                assert!(
                    (via_height - want).norm() < 1e-6 * (1.0 + want.norm()),
                    "{id}: height branch {via_height:?}, want {want:?}"
                );
                checked += 1;
            }
        }
    }
    println!("{checked} label points lifted through both branches");
    assert!(checked >= 20, "only {checked} points checked");
    assert!(batch_boxes >= 10, "only {batch_boxes} batch boxes");
}
