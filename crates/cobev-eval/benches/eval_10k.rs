//! Benchmark (not a test): the full DAIR-V2X-I-protocol evaluation (bbox, BEV, 3D, AOS; R40
//! and R11; strict and loose; 3 classes × 3 difficulties) of a synthetic 10,000-frame set.
//!
//! ```text
//! cargo bench -p cobev-eval --bench eval_10k            # 10,000 frames
//! cargo bench -p cobev-eval --bench eval_10k -- 2000    # another frame count
//! ```
//! Prints the time of the in-memory evaluation (what training calls after each validation)
//! and of the folder path (write KITTI files, load them, evaluate), as `cobev eval` runs it.

use std::f64::consts::PI;
use std::time::Instant;

use cobev_data::formats::kitti::{write_labels, KittiObject, Precision};
use cobev_data::frames::{image_extent, CamBox, Vec3};
use cobev_eval::labels::FolderSpec;
use cobev_eval::{evaluate, evaluate_folders, EvalConfig, FrameLabels};
use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const K: [f64; 9] = [2100.0, 0.0, 960.0, 0.0, 2100.0, 540.0, 0.0, 0.0, 1.0];

fn object(kind: &str, b: &CamBox, k: &Matrix3<f64>, occluded: i32) -> Option<KittiObject> {
    let e = image_extent(k, &b.corners(&Matrix3::identity()), (1920, 1080))?;
    if e.truncation >= 1.0 {
        return None;
    }
    Some(KittiObject {
        kind: kind.into(),
        truncated: if e.truncation > 0.0 { 1.0 } else { 0.0 },
        occluded,
        alpha: b.alpha(),
        bbox: e.clipped,
        h: b.h,
        w: b.w,
        l: b.l,
        location: [b.bottom.x, b.bottom.y, b.bottom.z],
        rotation_y: b.ry,
        score: None,
    })
}

fn synth_frame(id: usize, rng: &mut ChaCha8Rng, k: &Matrix3<f64>) -> FrameLabels {
    let classes = [
        ("Car", [1.5, 1.8, 4.3], 0.55),
        ("Pedestrian", [1.7, 0.6, 0.5], 0.2),
        ("Cyclist", [1.6, 0.6, 1.7], 0.13),
        ("Van", [2.0, 1.9, 5.0], 0.07),
        ("Truck", [3.0, 2.5, 9.0], 0.05),
    ];
    let n = rng.gen_range(4..22);
    let mut gt = Vec::new();
    let mut pred = Vec::new();
    for _ in 0..n {
        let u: f64 = rng.gen();
        let mut acc = 0.0;
        let (kind, dims, _) = classes
            .iter()
            .find(|c| {
                acc += c.2;
                u < acc
            })
            .unwrap_or(&classes[0]);
        let z = rng.gen_range(8.0..110.0);
        let b = CamBox {
            bottom: Vec3::new(
                rng.gen_range(-0.4..0.4) * z,
                6.0 + rng.gen_range(-0.3..0.3),
                z,
            ),
            h: dims[0] * rng.gen_range(0.9..1.1),
            w: dims[1] * rng.gen_range(0.9..1.1),
            l: dims[2] * rng.gen_range(0.9..1.1),
            ry: rng.gen_range(-PI..PI),
        };
        let Some(g) = object(kind, &b, k, rng.gen_range(0..3)) else {
            continue;
        };
        gt.push(g);
        if rng.gen::<f64>() < 0.06 {
            continue; // missed
        }
        let s = 0.005 * z;
        let p = CamBox {
            bottom: b.bottom
                + Vec3::new(
                    rng.gen_range(-s..s),
                    rng.gen_range(-0.1..0.1),
                    rng.gen_range(-3.0 * s..3.0 * s),
                ),
            h: b.h * rng.gen_range(0.95..1.05),
            w: b.w * rng.gen_range(0.95..1.05),
            l: b.l * rng.gen_range(0.95..1.05),
            ry: b.ry + rng.gen_range(-0.1..0.1),
        };
        if let Some(mut o) = object(kind, &p, k, -1) {
            o.score = Some(rng.gen_range(0.3..1.0));
            pred.push(o);
        }
    }
    for _ in 0..rng.gen_range(0..5) {
        let z = rng.gen_range(8.0..110.0);
        let b = CamBox {
            bottom: Vec3::new(rng.gen_range(-0.4..0.4) * z, 6.0, z),
            h: 1.5,
            w: 1.8,
            l: 4.3,
            ry: rng.gen_range(-PI..PI),
        };
        if let Some(mut o) = object(
            ["Car", "Pedestrian", "Cyclist"][rng.gen_range(0..3)],
            &b,
            k,
            -1,
        ) {
            o.score = Some(rng.gen_range(0.0..0.7));
            pred.push(o);
        }
    }
    FrameLabels {
        id: format!("{id:06}"),
        gt,
        pred,
        ..Default::default()
    }
}

/// CPU time of the whole process (all threads), seconds, from /proc/self/stat (Linux); it is
/// not inflated by other processes competing for the cores, unlike wall time.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn main() {
    let n: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(10_000);
    let k = Matrix3::from_row_slice(&K);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let t = Instant::now();
    let frames: Vec<FrameLabels> = (0..n).map(|i| synth_frame(i, &mut rng, &k)).collect();
    let gen_s = t.elapsed().as_secs_f64();
    let n_gt: usize = frames.iter().map(|f| f.gt.len()).sum();
    let n_pred: usize = frames.iter().map(|f| f.pred.len()).sum();
    let cfg = EvalConfig::dair_v2x_i();
    println!(
        "{n} frames, {n_gt} GT, {n_pred} predictions (generated in {gen_s:.2} s); rayon threads: {}",
        rayon::current_num_threads()
    );

    // Warm-up on a slice, then the timed runs.
    let _ = evaluate(&frames[..n.min(200)], &cfg).unwrap();
    let mut best = f64::INFINITY;
    let mut result = None;
    let cpu0 = process_cpu_seconds();
    for _ in 0..3 {
        let t = Instant::now();
        let r = evaluate(&frames, &cfg).unwrap();
        best = best.min(t.elapsed().as_secs_f64());
        result = Some(r);
    }
    let cpu = cpu0.zip(process_cpu_seconds()).map(|(a, b)| (b - a) / 3.0);
    let r = result.unwrap();
    let t = Instant::now();
    let prepared = cobev_eval::kitti_ap::prepare_frames(&frames, &cfg).unwrap();
    let prep_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let _ = cobev_eval::kitti_ap::evaluate_ap(&prepared, &cfg, None, None, true).unwrap();
    let ap_s = t.elapsed().as_secs_f64();
    println!("in-memory evaluate (DAIR-V2X-I protocol, R40+R11, AOS): best of 3 = {best:.3} s");
    if let Some(c) = cpu {
        println!("  CPU time per evaluate (all threads, mean of 3) = {c:.2} s");
    }
    println!("  of which: overlaps (prepare_frames) {prep_s:.3} s, AP passes {ap_s:.3} s");
    println!(
        "  Car loose 3D AP|R40 moderate = {:.2}, AOS computed: {}",
        r.ap.ap_by_name(
            "Car",
            "moderate",
            "loose",
            cobev_eval::Metric::D3,
            cobev_eval::ApMetric::R40
        )
        .unwrap(),
        r.ap.aos_computed
    );

    let dir = tempfile::tempdir().unwrap();
    let (gt_dir, pred_dir) = (dir.path().join("gt"), dir.path().join("pred"));
    for f in &frames {
        write_labels(
            gt_dir.join(format!("{}.txt", f.id)),
            &f.gt,
            Precision::Decimals(4),
        )
        .unwrap();
        write_labels(
            pred_dir.join(format!("{}.txt", f.id)),
            &f.pred,
            Precision::Decimals(4),
        )
        .unwrap();
    }
    let spec = FolderSpec {
        gt: gt_dir,
        pred: pred_dir,
        denorm: None,
        calib: None,
        ids_from: cfg.ids_from,
    };
    let t = Instant::now();
    let r2 = evaluate_folders(&spec, &cfg, &|| {}).unwrap();
    let folder_s = t.elapsed().as_secs_f64();
    println!("folders (load {n} × 2 files + evaluate): {folder_s:.3} s");
    println!(
        "  Car loose 3D AP|R40 moderate from files (4 decimals) = {:.2}",
        r2.ap
            .ap_by_name(
                "Car",
                "moderate",
                "loose",
                cobev_eval::Metric::D3,
                cobev_eval::ApMetric::R40
            )
            .unwrap()
    );
}
