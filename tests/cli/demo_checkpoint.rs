//! The shipped starting checkpoint (`assets/demo-checkpoint`, the CPU config trained by the
//! 30-minute recipe on a synthetic set of seed 2026) detects cars and pedestrians on frames it
//! has never seen, from cameras it has never seen: a set generated here with another seed.
//! Near cars and pedestrians (ego x within 35 m, at least 25 px tall, at most partly occluded —
//! the DAIR "moderate" kind) count as found when a detection of their class scoring at least
//! 0.3 has its BEV centre within 1.5 m (cars) or 1 m (pedestrians).

use std::path::PathBuf;

use cobev_data::classes::ClassMap;
use cobev_data::dataset::Source;
use cobev_data::formats::dair::DairDataset;
use cobev_data::sample::SampleOptions;
use cobev_model::batch::{Batch, SampleAugmentation};
use cobev_model::config::DetectorConfig;
use cobev_synth::config::SynthConfig;

const MIN_SCORE: f32 = 0.3;
/// The fractions of near cars and pedestrians the checkpoint must find. The long recipe's
/// checkpoint found 28 of 30 cars and 7 of 9 pedestrians when it was shipped (the 30-minute
/// recipe's before it: 25 of 30 and 8 of 9, with the car bar at 70 %).
const CAR_FRACTION: f64 = 0.8;
const PED_FRACTION: f64 = 0.5;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn shipped_checkpoint_finds_most_near_cars_and_pedestrians_on_new_cameras() {
    let cfg = DetectorConfig::from_json_file(repo().join("configs/cpu_r18_w32.json")).unwrap();
    let ckpt = repo().join("assets/demo-checkpoint");
    let (_vm, det, _) = cobev_pipeline::model::from_checkpoint(&ckpt, &cfg).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let synth = SynthConfig {
        seed: 4242,
        intersections: 4,
        frames_per_intersection: 3,
        heterologous_every: 0,
        val_every: 0,
        ..SynthConfig::default()
    };
    cobev_synth::dataset::generate(&synth, dir.path()).unwrap();
    let ds = DairDataset::open(dir.path()).unwrap();
    let opts = SampleOptions::with_map(ClassMap::preset("dair-train").unwrap());
    let src = Source::Dair(ds.clone());
    let names = cfg.head.class_names();
    let label = |name: &str| names.iter().position(|c| c == name).unwrap();
    let (car, ped) = (label("car"), label("pedestrian"));
    // [car, pedestrian]: near objects, and those found.
    let (mut near, mut found, mut dets_total) = ([0usize; 2], [0usize; 2], 0);
    for id in ds.ids() {
        let s = src.load(id, &opts).unwrap();
        let aug = SampleAugmentation::test_time(s.image.dimensions(), &cfg);
        let batch = Batch::from_samples(
            std::slice::from_ref(&s),
            &[aug],
            &opts.classes,
            &cfg,
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let dets = det.forward_infer(&batch).unwrap().remove(0);
        dets_total += dets.iter().filter(|d| d.score >= MIN_SCORE).count();
        for o in &s.objects {
            let Some(b) = o.ego_box else { continue };
            let tall = o.bbox[3] - o.bbox[1] >= 25.0;
            // (kind, its label, how close the centre must be)
            let (k, want, radius) = match o.class_raw.as_str() {
                "Car" => (0, car, 1.5),
                "Pedestrian" => (1, ped, 1.0),
                _ => continue,
            };
            if b.center.x > 35.0 || !tall || o.occluded > 1 {
                continue;
            }
            near[k] += 1;
            let hit = dets.iter().any(|d| {
                let c = d.ego_box.center;
                d.label == want
                    && d.score >= MIN_SCORE
                    && ((c.x - b.center.x).powi(2) + (c.y - b.center.y).powi(2)).sqrt() < radius
            });
            found[k] += hit as usize;
        }
    }
    println!(
        "near cars found: {}/{}, near pedestrians found: {}/{} ({dets_total} detections scoring ≥ {MIN_SCORE} in 12 frames)",
        found[0], near[0], found[1], near[1]
    );
    assert!(
        near[0] >= 15 && near[1] >= 8,
        "too few near cars ({}) or pedestrians ({}) for the test to mean anything",
        near[0],
        near[1]
    );
    // Not found by flooding the frames with boxes: about as many confident detections as
    // objects (a frame holds some 30 labelled objects).
    assert!(dets_total <= 12 * 60, "{dets_total} detections");
    assert!(
        found[0] as f64 >= CAR_FRACTION * near[0] as f64,
        "the shipped checkpoint found {} of {} near cars",
        found[0],
        near[0]
    );
    assert!(
        found[1] as f64 >= PED_FRACTION * near[1] as f64,
        "the shipped checkpoint found {} of {} near pedestrians",
        found[1],
        near[1]
    );
}
