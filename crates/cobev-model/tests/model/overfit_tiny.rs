//! The tiny config learns two synthetic frames by heart: the whole CoBEV network (ResNet-18,
//! SECONDFPN, DepthHeightNet with both branches, partial-pillar pooling, CFS, volume
//! reduction, BEV encoder, CenterPoint head) trained end to end with AdamW on two frames from
//! `cobev-synth` until every ground-truth box inside the BEV grid is decoded (eval-mode
//! BatchNorm, the config's score threshold and circle NMS) by a box of its class with 3D IoU
//! > 0.5. The loss must fall by a large factor on the way.
//!
//! Two departures from plain training, both about memorising two frames rather than
//! learning: the ASPP dropout is off (a 0.5 dropout in the lifting keeps the regression
//! from ever fitting exactly), and the check while training runs BatchNorm on the batch's own
//! statistics — the two training frames themselves — because the running averages of the
//! momentum-0.01 BatchNorms (SECONDFPN, the 3-D encoders) lag hundreds of steps behind
//! weights that change this fast. The final check is in inference mode (running statistics),
//! after `Detector::recalibrate_batch_norm` has re-estimated them on the training frames.
//!
//! Sized for CI on 2 cores (a few minutes in the dev profile). The numbers it prints (steps,
//! loss curve, IoUs, wall time) are those of the final report.

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use cobev_data::classes::ClassMap;
use cobev_data::dataset::Source;
use cobev_data::formats::dair::DairDataset;
use cobev_data::frames::{level_camera_axes, rigid, CameraCalib, EgoBox, Vec3};
use cobev_data::sample::SampleOptions;
use cobev_eval::iou::{bev_and_3d_iou, Box3d};
use cobev_model::batch::{Batch, SampleAugmentation};
use cobev_model::config::DetectorConfig;
use cobev_model::detector::Detector;
use cobev_model::head::decode::{decode, Detection};
use cobev_model::head::targets::GtObject;
use cobev_synth::config::SynthConfig;
use nalgebra::Matrix3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const MAX_STEPS: usize = 250;
const EVAL_FROM: usize = 100;
const EVAL_EVERY: usize = 25;
const IOU: f64 = 0.5;
const LR: f64 = 2e-3;
const LR_DROP: usize = 120;

fn tiny() -> DetectorConfig {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.json");
    DetectorConfig::from_json_file(p).unwrap()
}

/// candle cannot seed its CPU generator, so the initial weights are redrawn from a seeded
/// generator: every non-constant tensor with the mean and spread candle's initialiser gave
/// it, every constant one (BN γ/β, the heatmap bias, zero-init residual γ) kept. The draws
/// are fixed; only that per-tensor spread (estimated from candle's sample) varies a little
/// between runs, so runs differ slightly (100–125 steps in the runs so far).
fn reseed(vm: &VarMap, seed: u64) {
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for n in names {
        let v = &data[n];
        let x: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let mean = x.iter().map(|&a| a as f64).sum::<f64>() / x.len() as f64;
        let var = x.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / x.len() as f64;
        if var == 0.0 {
            continue;
        }
        let d = Normal::new(mean, var.sqrt()).unwrap();
        let y: Vec<f32> = (0..x.len()).map(|_| d.sample(&mut rng) as f32).collect();
        v.set(&Tensor::from_vec(y, v.as_tensor().dims(), &Device::Cpu).unwrap())
            .unwrap();
    }
}

/// A level camera looking along ego +x: its KITTI boxes are the ego boxes with exactly
/// vertical y, so the camera-frame 3D IoU of `cobev-eval` is the ego-frame 3D IoU.
fn level_view() -> CameraCalib {
    CameraCalib {
        k: Matrix3::identity(),
        cam2ego: rigid(&level_camera_axes(), &Vec3::new(0.0, 0.0, 10.0)),
        image_size: (1, 1),
    }
}

fn iou3d(a: &EgoBox, b: &EgoBox) -> f64 {
    let v = level_view();
    let ka = Box3d::new(&a.to_cam(&v), false);
    let kb = Box3d::new(&b.to_cam(&v), false);
    bev_and_3d_iou(&ka, &kb).1
}

/// For every ground-truth object, the best 3D IoU of a detection of its class.
fn best_ious(dets: &[Detection], gts: &[GtObject]) -> Vec<f64> {
    gts.iter()
        .map(|g| {
            dets.iter()
                .filter(|d| d.label == g.label)
                .map(|d| iou3d(&d.ego_box, &g.ego_box))
                .fold(0.0, f64::max)
        })
        .collect()
}

#[test]
fn tiny_config_overfits_two_synthetic_frames() {
    let t0 = Instant::now();
    let mut cfg = tiny();
    cfg.lifting.aspp_dropout = 0.0;
    let dir = tempfile::tempdir().unwrap();
    let synth = SynthConfig {
        intersections: 1,
        frames_per_intersection: 2,
        image_scale: 0.5,
        heterologous_every: 0,
        val_every: 0,
        ..SynthConfig::default()
    };
    cobev_synth::dataset::generate(&synth, dir.path()).unwrap();
    let ds = DairDataset::open(dir.path()).unwrap();
    let opts = SampleOptions::with_map(ClassMap::preset("dair-train").unwrap());
    let src = Source::Dair(ds.clone());
    let samples: Vec<_> = ds.ids().map(|id| src.load(id, &opts).unwrap()).collect();
    assert_eq!(samples.len(), 2);
    let augs: Vec<_> = samples
        .iter()
        .map(|s| SampleAugmentation::test_time(s.image.dimensions(), &cfg))
        .collect();
    let dev = Device::Cpu;
    let batch = Batch::from_samples(&samples, &augs, &opts.classes, &cfg, &dev).unwrap();

    let vm = VarMap::new();
    let det = Detector::new(cfg.clone(), VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    reseed(&vm, 7);
    // The objects the heatmap can represent: class of the head, centre cell inside the grid.
    let spec = det.target_spec().clone();
    let inside = |o: &GtObject| {
        let (cx, cy) = spec.map_coords(o.ego_box.center.x as f32, o.ego_box.center.y as f32);
        (0..spec.map_w as i32).contains(&(cx as i32))
            && (0..spec.map_h as i32).contains(&(cy as i32))
    };
    let gts: Vec<Vec<GtObject>> = batch
        .gt
        .iter()
        .map(|g| g.iter().copied().filter(inside).collect())
        .collect();
    let n_gt: usize = gts.iter().map(Vec::len).sum();
    println!(
        "frames {:?}: {} labelled, {n_gt} inside the {}×{} grid ({:.1}s setup)",
        batch.ids,
        batch.gt.iter().map(Vec::len).sum::<usize>(),
        spec.map_w,
        spec.map_h,
        t0.elapsed().as_secs_f64()
    );
    assert!(n_gt >= 8, "too few objects to make the test meaningful");

    let vars: Vec<Var> = det
        .trainable_vars(&vm)
        .into_iter()
        .map(|(_, v)| v)
        .collect();
    let mut opt = AdamW::new(
        vars.clone(),
        ParamsAdamW {
            lr: LR,
            weight_decay: 1e-7,
            ..Default::default()
        },
    )
    .unwrap();
    let mut losses = Vec::new();
    let mut solved_at = None;
    let mut ious = Vec::new();
    // Inference mode: the running statistics as training left them (for the record), and
    // re-estimated on the training frames (precise BN), which is what is asserted.
    let eval_hits = |det: &Detector| {
        det.forward_infer(&batch)
            .unwrap()
            .iter()
            .zip(&gts)
            .flat_map(|(d, g)| best_ious(d, g))
            .filter(|&i| i > IOU)
            .count()
    };
    let mut lagging = 0;
    let mut recalibrated = 0;
    let mut used = 0;
    let t_train = Instant::now();
    for step in 1..=MAX_STEPS {
        let loss = det.forward_train(&batch).unwrap();
        let total = loss.total.to_scalar::<f32>().unwrap() as f64;
        assert!(total.is_finite(), "step {step}: loss {total}");
        losses.push(total);
        let mut grads = loss.total.backward().unwrap();
        // The reference clips the gradient norm at 5.
        let mut sq = 0.0;
        for v in &vars {
            if let Some(g) = grads.get(v) {
                sq += g
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap() as f64;
            }
        }
        let norm = sq.sqrt();
        if norm > 5.0 {
            for v in &vars {
                if let Some(g) = grads.get(v) {
                    let g = (g * (5.0 / norm)).unwrap();
                    grads.insert(v, g);
                }
            }
        }
        if step == LR_DROP {
            opt.set_learning_rate(LR / 4.0);
        }
        opt.step(&grads).unwrap();
        if step % 25 == 0 || step == 1 {
            let (h, b) = loss.parts().unwrap();
            println!(
                "step {step:4} loss {total:.4} (heatmap {h:.4}, bbox {b:.4}) |g| {norm:.2} {:.1}s",
                t_train.elapsed().as_secs_f64()
            );
        }
        if step >= EVAL_FROM && step % EVAL_EVERY == 0 {
            let dets = decode(&det.forward(&batch, true).unwrap(), det.decode_spec()).unwrap();
            ious = dets
                .iter()
                .zip(&gts)
                .flat_map(|(d, g)| best_ious(d, g))
                .collect();
            let hit = ious.iter().filter(|&&i| i > IOU).count();
            println!("  eval: {hit}/{n_gt} ground-truth boxes with 3D IoU > {IOU}");
            if hit == n_gt {
                // Solved with batch statistics; inference mode must find them all too, or a
                // box right at the IoU threshold can fall below it: train on until it does.
                lagging = eval_hits(&det);
                used = det
                    .recalibrate_batch_norm(std::iter::once(Ok(batch.clone())))
                    .unwrap();
                recalibrated = eval_hits(&det);
                if recalibrated == n_gt {
                    solved_at = Some(step);
                    break;
                }
                println!("  inference mode finds {recalibrated}/{n_gt}: training on");
            }
        }
    }
    println!("  with the momentum running statistics: {lagging}/{n_gt} boxes with 3D IoU > {IOU}");
    println!(
        "  with statistics re-estimated over {used} batch: {recalibrated}/{n_gt} boxes with 3D IoU > {IOU}"
    );
    let (first, last) = (losses[0], *losses.last().unwrap());
    let min_iou = ious.iter().cloned().fold(f64::INFINITY, f64::min);
    let mean_iou = ious.iter().sum::<f64>() / ious.len().max(1) as f64;
    println!(
        "overfit: {} steps, loss {first:.4} → {last:.4}, 3D IoU min {min_iou:.3} mean {mean_iou:.3}, \
         training {:.1}s, total {:.1}s",
        losses.len(),
        t_train.elapsed().as_secs_f64(),
        t0.elapsed().as_secs_f64()
    );
    assert!(
        last < 0.1 * first,
        "the loss did not fall: {first} → {last}"
    );
    assert!(
        solved_at.is_some(),
        "after {MAX_STEPS} steps only {}/{n_gt} boxes reach 3D IoU > {IOU}: {ious:?}",
        ious.iter().filter(|&&i| i > IOU).count()
    );
    assert_eq!(
        recalibrated, n_gt,
        "inference mode (recalibrated running statistics) finds {recalibrated}/{n_gt}"
    );
}
