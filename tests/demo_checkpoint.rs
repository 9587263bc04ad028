//! The shipped starting checkpoint (`assets/demo-checkpoint`, the CPU config trained by
//! `scripts/learning_benchmark.sh` on a synthetic set of seed 2026) detects cars on frames it
//! has never seen, from cameras it has never seen: a set generated here with another seed.
//! Near cars (ego x within 35 m, at least 25 px tall, at most partly occluded — the DAIR
//! "moderate" kind) count as found when a Car detection scoring at least 0.3 has its BEV centre
//! within 1.5 m.

use std::path::PathBuf;

use cobev_data::classes::ClassMap;
use cobev_data::dair::DairDataset;
use cobev_data::sample::{SampleOptions, Source};
use cobev_model::batch::{Batch, SampleAugmentation};
use cobev_model::config::DetectorConfig;
use cobev_synth::config::SynthConfig;

const MIN_SCORE: f32 = 0.3;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn shipped_checkpoint_finds_most_near_cars_on_new_cameras() {
    let cfg = DetectorConfig::from_json_file(repo().join("configs/cpu_r18.json")).unwrap();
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
    let car = cfg
        .head
        .class_names()
        .iter()
        .position(|c| c == "car")
        .unwrap();
    let (mut near, mut found, mut dets_total) = (0, 0, 0);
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
            if o.class_raw != "Car" || b.center.x > 35.0 || !tall || o.occluded > 1 {
                continue;
            }
            near += 1;
            let hit = dets.iter().any(|d| {
                let c = d.ego_box.center;
                d.label == car
                    && d.score >= MIN_SCORE
                    && ((c.x - b.center.x).powi(2) + (c.y - b.center.y).powi(2)).sqrt() < 1.5
            });
            found += hit as usize;
        }
    }
    println!("near cars found: {found}/{near} ({dets_total} detections scoring ≥ {MIN_SCORE} in 12 frames)");
    assert!(
        near >= 15,
        "too few near cars ({near}) for the test to mean anything"
    );
    // Not found by flooding the frames with boxes: about as many confident detections as
    // objects (a frame holds some 30 labelled objects).
    assert!(dets_total <= 12 * 60, "{dets_total} detections");
    assert!(
        found as f64 >= 0.6 * near as f64,
        "the shipped checkpoint found {found} of {near} near cars"
    );
}
