//! Where a training step of a detector config spends its time: forward and backward of each
//! stage (image backbone, image neck, DepthHeightNet, pooling + fusion, BEV encoder, head) on
//! a random batch, each stage timed on detached inputs so its backward is its own. Used to
//! choose the CPU config (docs/performance.md, "Choosing the CPU config").
//!
//! ```sh
//! cargo run --release -p cobev-model --example step_breakdown -- configs/cpu_r18.json 4
//! ```

use std::time::Instant;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::frames::{CameraCalib, Vec3};
use cobev_model::config::DetectorConfig;
use cobev_model::detector::Detector;
use cobev_model::lifting::lifting_geometry::LiftingCamera;
use nalgebra::Matrix3;

const REPS: usize = 3;

fn camera() -> CameraCalib {
    // A roadside camera 6.5 m up, pitched 12° down, looking along ego +x.
    CameraCalib::roadside(
        Matrix3::new(700.0, 0.0, 320.0, 0.0, 700.0, 180.0, 0.0, 0.0, 1.0),
        (640, 360),
        Vec3::new(0.0, 0.0, 6.5),
        0.0,
        12f64.to_radians(),
        0.0,
    )
}

/// Median forward and backward seconds of `f` on a detached copy of `x`.
fn time(
    name: &str,
    x: &[Tensor],
    f: impl Fn(&[Tensor]) -> Result<Vec<Tensor>>,
) -> Result<Vec<Tensor>> {
    let mut fwd = Vec::new();
    let mut bwd = Vec::new();
    let mut out = Vec::new();
    for _ in 0..REPS {
        let vars: Vec<Var> = x
            .iter()
            .map(|t| Var::from_tensor(&t.detach()))
            .collect::<Result<_>>()?;
        let inputs: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let t0 = Instant::now();
        let ys = f(&inputs)?;
        fwd.push(t0.elapsed().as_secs_f64());
        let mut loss = Tensor::zeros((), DType::F32, &Device::Cpu)?;
        for y in &ys {
            loss = (loss + y.sqr()?.mean_all()?)?;
        }
        let t1 = Instant::now();
        let _g = loss.backward()?;
        bwd.push(t1.elapsed().as_secs_f64());
        out = ys.iter().map(|y| y.detach()).collect();
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (f, b) = (med(&mut fwd), med(&mut bwd));
    println!(
        "| {name:<28} | {:>8.1} | {:>8.1} | {:>8.1} |",
        f * 1e3,
        b * 1e3,
        (f + b) * 1e3
    );
    Ok(out)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .map(String::as_str)
        .unwrap_or("configs/cpu_r18.json");
    let b: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(4);
    let cfg =
        DetectorConfig::from_json_file(path).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    let vm = VarMap::new();
    let det = Detector::new(
        cfg.clone(),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )?;
    let [h, w] = cfg.frustum.final_dim;
    let ida = IdaParams::test_time((640, 360), [h as u32, w as u32], [0.0, 0.0]);
    let cams: Vec<LiftingCamera> = (0..b)
        .map(|_| LiftingCamera::new(camera(), ida.matrix(), BdaParams::IDENTITY.matrix()))
        .collect::<std::result::Result<_, _>>()?;
    let vecs: Vec<f32> = cams
        .iter()
        .flat_map(|c| c.camera_vector().map(|v| v as f32))
        .collect();
    let camera = Tensor::from_vec(vecs, (b, 27), &Device::Cpu)?;
    let img = Tensor::randn(0f32, 1.0, (b, 3, h, w), &Device::Cpu)?;
    println!(
        "{path}, batch {b}, {} rayon threads, median of {REPS}",
        rayon::current_num_threads()
    );
    println!("| stage | fwd ms | bwd ms | total ms |\n|---|---:|---:|---:|");
    let feats = time("image backbone", &[img], |x| {
        det.img_backbone.forward_t(&x[0], true)
    })?;
    let neck = time("image neck", &feats, |x| {
        Ok(vec![det.img_neck.forward_t(x, true)?])
    })?;
    let lift = time("DepthHeightNet", &neck, |x| {
        let o = det.depth_height_net.forward_t(&x[0], &camera, true)?;
        let mut v = vec![o.context];
        v.extend(o.depth_logits);
        v.extend(o.height_logits);
        Ok(v)
    })?;
    let plans: Vec<_> = cams
        .iter()
        .map(|c| det.planner.plans(std::slice::from_ref(c)))
        .collect::<Result<_>>()?;
    let mode = cfg.lifting.mode;
    let pooled = time("softmax + pooling", &lift, |x| {
        let ctx = x[0].unsqueeze(1)?;
        let mut out = Vec::new();
        let mut k = 1;
        for (depth, on) in [(true, mode.has_depth()), (false, mode.has_height())] {
            if !on {
                continue;
            }
            let p = candle_nn::ops::softmax(&x[k], 1)?.unsqueeze(1)?;
            k += 1;
            let ps: Vec<_> = plans
                .iter()
                .map(|s| {
                    if depth {
                        s.depth.clone()
                    } else {
                        s.height.clone()
                    }
                })
                .collect();
            out.push(det.planner.pool(&p, &ctx, &ps)?);
        }
        Ok(out)
    })?;
    let bev = time("fusion (or pillar squeeze)", &pooled, |x| {
        Ok(vec![match &det.fuser {
            Some(f) => f.forward_t(&x[0], &x[1], true)?,
            None => x[0].squeeze(4)?.transpose(2, 3)?.contiguous()?,
        }])
    })?;
    let enc = time("BEV encoder", &bev, |x| {
        Ok(vec![det.bev_encoder.forward_t(&x[0], true)?])
    })?;
    time("CenterPoint head", &enc, |x| {
        let o = det.head.forward_t(&x[0], true)?;
        let mut v = Vec::new();
        for t in o.tasks {
            v.push(t.box_maps()?);
            v.push(t.heatmap);
        }
        Ok(v)
    })?;
    Ok(())
}
