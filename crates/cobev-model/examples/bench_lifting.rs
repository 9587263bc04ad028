//! Benchmark of the lifting step at paper scale (docs/performance.md, "Lifting, pooling and
//! fusion"): the per-camera plan (geometry + voxel index), partial-pillar pooling forward and
//! forward + backward against the materialising reference formulation, and the CFS fuser.
//!
//! ```sh
//! cargo run --release -p cobev-model --example bench_lifting            # every case
//! cargo run --release -p cobev-model --example bench_lifting -- pool-fast-128
//! ```
//!
//! Each case runs in its own child process so that its peak memory (`VmHWM` above the RSS at
//! the start of the case, reset through `/proc/self/clear_refs`) is its own. Times are medians
//! of `REPS` repetitions after one warm-up (the fusion cases: one cold run); the machine is
//! shared, so compare ratios.

use std::process::Command;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::frames::{CameraCalib, Mat4};
use cobev_model::bev::cfs::{Cfs3d, CfsFusion};
use cobev_model::bev::partial_pillar_pooling::LiftingPlanner;
use cobev_model::config::{CfsVariant, GridConfig};
use cobev_model::lifting::frustum::FrustumConfig;
use cobev_model::lifting::lifting_geometry::LiftingCamera;
use cobev_model::Convention;
use cobev_ops::voxel_pooling::{voxel_pooling, voxel_pooling_naive};
use rand::{Rng, SeedableRng};

const REPS: usize = 3;

const CASES: &[&str] = &[
    "plan-128",
    "pool-fast-128",
    "pool-fast-128@1",
    "pool-naive-128",
    "pool-fast-256",
    "pool-naive-256",
    "cfs3d-128x8",
    "cfs-fusion-128x1",
    "cfs-fusion-128x1-candle",
    "cfs-fusion-128x1-composed",
    "cfs-fusion-128x8",
    "cfs-fusion-128x8-composed",
];

/// The DAIR-V2X-I-like camera of the fixtures: 6.5 m up, 12.5° down, yaw 2°, roll 0.8°, the
/// released ida (0.8) and bda = I.
fn camera() -> LiftingCamera {
    let calib = CameraCalib::dair_like();
    let mut ida = Mat4::identity();
    ida[(0, 0)] = 0.8;
    ida[(1, 1)] = 0.8;
    LiftingCamera::new(calib, ida, Mat4::identity()).unwrap()
}

/// 0.8 m (paper CoBEV-R50) or 0.4 m (R101 configs) BEV cells, 8 partial pillars of 1 m.
fn grid(cells: usize) -> GridConfig {
    let step = 102.4 / cells as f64;
    GridConfig {
        x_bound: [0.0, 102.4, step],
        y_bound: [-51.2, 51.2, step],
        z_bound: [-5.0, 3.0, 1.0],
    }
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.gen::<f32>() * 2.0 - 1.0).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn time<F: FnMut()>(mut f: F) -> f64 {
    f(); // warm-up
    median(
        (0..REPS)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

fn kb(field: &str) -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    s.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN)
}

/// Runs `f` after resetting the peak RSS; returns the peak above the starting RSS, MiB.
fn peak_mib<F: FnOnce()>(f: F) -> f64 {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let base = kb("VmRSS:");
    f();
    (kb("VmHWM:") - base) / 1024.0
}

/// Depth + height pooling of one image at paper scale (the probabilities are given: the
/// softmax is not part of the pooling); `train` adds the backward to prob and ctx.
fn pooling(cells: usize, naive: bool, train: bool) -> (f64, f64) {
    let planner = LiftingPlanner::new(
        &FrustumConfig::default(),
        &grid(cells),
        Convention::Paper,
        4,
    )
    .unwrap();
    let plans = planner.plans(&[camera()]).unwrap();
    let (fh, fw) = FrustumConfig::default().feature_size();
    let (nd, nh) = (planner.frustum.depth.len(), planner.frustum.height.len());
    let c = 80;
    let pd = candle_nn::ops::softmax(&randn(&[1, 1, nd, fh, fw], 1), 2).unwrap();
    let ph = candle_nn::ops::softmax(&randn(&[1, 1, nh, fh, fw], 2), 2).unwrap();
    let cx = randn(&[1, 1, c, fh, fw], 3);
    let (vd, vh, vc) = (
        candle_core::Var::from_tensor(&pd).unwrap(),
        candle_core::Var::from_tensor(&ph).unwrap(),
        candle_core::Var::from_tensor(&cx).unwrap(),
    );
    let run = || {
        let (pd, ph, cx) = if train {
            (vd.as_tensor(), vh.as_tensor(), vc.as_tensor())
        } else {
            (&pd, &ph, &cx)
        };
        let pool = |p: &Tensor, plan| {
            if naive {
                voxel_pooling_naive(p, cx, &[plan]).unwrap()
            } else {
                voxel_pooling(p, cx, &[plan]).unwrap()
            }
        };
        let a = pool(pd, plans.depth.clone());
        let b = pool(ph, plans.height.clone());
        if train {
            let loss = (a.sum_all().unwrap() + b.sum_all().unwrap()).unwrap();
            let g = loss.backward().unwrap();
            assert!(g.get(vc.as_tensor()).is_some() && g.get(vd.as_tensor()).is_some());
        }
    };
    let mib = peak_mib(run);
    let ms = time(run);
    (ms, mib)
}

type FuseFn = dyn Fn(&Tensor, &Tensor, bool) -> Tensor;

fn fusion_case(case: &str, train: bool) -> (f64, f64) {
    let (z, full) = match case {
        "cfs3d-128x8" => (8, false),
        c if c.starts_with("cfs-fusion-128x1") => (1, true),
        _ => (8, true),
    };
    if case.ends_with("candle") {
        cobev_ops::conv2d::set_conv_backend(cobev_ops::conv2d::ConvBackend::Candle);
    }
    if case.ends_with("composed") {
        cobev_ops::conv3d::set_conv3d_mode(cobev_ops::conv3d::Conv3dMode::Composed);
    }
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let d = randn(&[1, 80, 128, 128, z], 4);
    let h = randn(&[1, 80, 128, 128, z], 5);
    let (vd, vh) = (
        candle_core::Var::from_tensor(&d).unwrap(),
        candle_core::Var::from_tensor(&h).unwrap(),
    );
    let fusion: Box<FuseFn> = if full {
        let m = CfsFusion::new(80, 10, CfsVariant::Paper, vb).unwrap();
        Box::new(move |d, h, t| m.forward_t(d, h, t).unwrap())
    } else {
        let m = Cfs3d::new(160, 10, CfsVariant::Paper, vb).unwrap();
        Box::new(move |d, h, t| m.forward_t(d, h, t).unwrap())
    };
    let run = || {
        if train {
            let y = fusion(vd.as_tensor(), vh.as_tensor(), true);
            y.sum_all().unwrap().backward().unwrap();
        } else {
            fusion(&d, &h, false);
        }
    };
    // One (cold) run: these cases take seconds to minutes on the shared 2 cores.
    let t = Instant::now();
    let mib = peak_mib(run);
    (t.elapsed().as_secs_f64() * 1e3, mib)
}

fn run_case(case: &str, train: bool) {
    match case {
        "plan-128" => {
            let planner =
                LiftingPlanner::new(&FrustumConfig::default(), &grid(128), Convention::Paper, 4)
                    .unwrap();
            let cam = camera();
            let mut n = 0.0;
            let build = || {
                let p = LiftingPlanner::new(
                    &FrustumConfig::default(),
                    &grid(128),
                    Convention::Paper,
                    0,
                )
                .unwrap();
                let plans = p.plans(std::slice::from_ref(&cam)).unwrap();
                assert!(plans.depth.kept() > 0);
            };
            let mib = peak_mib(build);
            let ms = time(build);
            planner.plans(std::slice::from_ref(&cam)).unwrap();
            let cached = time(|| {
                n += planner
                    .plans(std::slice::from_ref(&cam))
                    .unwrap()
                    .depth
                    .kept() as f64;
            });
            let p = planner.plans(std::slice::from_ref(&cam)).unwrap();
            println!(
                "| {case} | build {ms:.1} ms, peak {mib:.0} MiB; cached lookup {cached:.3} ms; \
                 plan memory {:.1} + {:.1} MiB; kept {} + {} points |",
                p.depth.memory_bytes() as f64 / 1048576.0,
                p.height.memory_bytes() as f64 / 1048576.0,
                p.depth.kept(),
                p.height.kept()
            );
        }
        c if c.starts_with("pool-") => {
            let cells: usize = c.rsplit('-').next().unwrap().parse().unwrap();
            let (ms, mib) = pooling(cells, c.contains("naive"), train);
            println!("{ms:.1} {mib:.0}");
        }
        c => {
            let (ms, mib) = fusion_case(c, train);
            println!("{ms:.0} {mib:.0}");
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if let Some(case) = args.first() {
        run_case(case, args.get(1).map(String::as_str) == Some("train"));
        return;
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "load average at start: {}; rayon threads: {}",
        load.split_whitespace().next().unwrap_or("?"),
        rayon::current_num_threads()
    );
    let exe = std::env::current_exe().unwrap();
    // `case@1`: the case on one rayon thread.
    let child = |case: &str, mode: &str| -> String {
        let (name, one) = match case.strip_suffix("@1") {
            Some(n) => (n, true),
            None => (case, false),
        };
        let mut cmd = Command::new(&exe);
        cmd.args([name, mode]);
        if one {
            cmd.env("RAYON_NUM_THREADS", "1");
        }
        let out = cmd.output().unwrap();
        if out.status.success() {
            String::from_utf8_lossy(&out.stdout).trim().to_string()
        } else {
            format!(
                "failed: {}",
                String::from_utf8_lossy(&out.stderr)
                    .lines()
                    .last()
                    .unwrap_or("")
            )
        }
    };
    println!("{}", child("plan-128", "fwd"));
    println!("| case | fwd ms | fwd peak MiB | fwd+bwd ms | fwd+bwd peak MiB |");
    println!("|---|---:|---:|---:|---:|");
    for case in &CASES[1..] {
        let f = child(case, "fwd");
        let t = child(case, "train");
        let cells = |s: &str| {
            s.split_whitespace()
                .map(str::to_string)
                .collect::<Vec<_>>()
                .join(" | ")
        };
        println!("| {case} | {} | {} |", cells(&f), cells(&t));
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "load average at end: {}",
        load.split_whitespace().next().unwrap_or("?")
    );
}
