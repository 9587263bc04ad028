//! Speed of the DCN op at DepthHeightNet's size (512 channels, 54×96, 3×3, groups 4), against
//! the plain grouped convolution of the same shape (`cobev_ops::conv2d`), which is the DCN with
//! zero offsets. Prints times and ratios; nothing is asserted.
//!
//! `cargo run --release -p cobev-ops --example dcn_bench [-- C H W reps]`

use candle_core::{DType, Device, Tensor, Var};
use cobev_ops::conv2d::{conv2d, Conv2dParams};
use cobev_ops::dcn::{deform_conv2d, DeformConv2dConfig};
use cobev_ops::gradcheck::seeded_randn;
use std::time::Instant;

fn time<F: FnMut() -> candle_core::Result<()>>(reps: usize, mut f: F) -> f64 {
    f().unwrap(); // warm-up
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        f().unwrap();
        best = best.min(t.elapsed().as_secs_f64());
    }
    best
}

fn main() -> candle_core::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let (c, h, w, reps) = match args[..] {
        [c, h, w, r] => (c, h, w, r),
        _ => (512, 54, 96, 5),
    };
    let dev = Device::Cpu;
    let f32t = |t: Tensor| t.to_dtype(DType::F32);
    let x = Var::from_tensor(&f32t(seeded_randn(&[1, c, h, w], 1, &dev)?)?)?;
    let off = Var::from_tensor(&f32t(seeded_randn(&[1, 18, h, w], 2, &dev)?)?)?;
    let wt = Var::from_tensor(&f32t((seeded_randn(&[c, c / 4, 3, 3], 3, &dev)? * 0.02)?)?)?;
    let cfg = DeformConv2dConfig::square(1, 1, 1, 4, 1);
    let p = Conv2dParams::new(1, 1, 1, 4);
    let threads = candle_core::utils::get_num_threads();
    let flops = 2.0 * (c * c / 4 * 9 * h * w) as f64;
    println!("shape 1x{c}x{h}x{w}, 3x3, groups 4, {threads} threads, best of {reps}");

    let dcn_f = time(reps, || {
        deform_conv2d(x.as_tensor(), off.as_tensor(), wt.as_tensor(), &cfg).map(|_| ())
    });
    let conv_f = time(reps, || {
        conv2d(x.as_tensor(), wt.as_tensor(), None, &p).map(|_| ())
    });
    let dcn_fb = time(reps, || {
        let y = deform_conv2d(x.as_tensor(), off.as_tensor(), wt.as_tensor(), &cfg)?;
        y.sum_all()?.backward().map(|_| ())
    });
    let conv_fb = time(reps, || {
        let y = conv2d(x.as_tensor(), wt.as_tensor(), None, &p)?;
        y.sum_all()?.backward().map(|_| ())
    });
    println!(
        "forward:          DCN {:7.1} ms ({:5.1} GFLOP/s of its GEMM work)  grouped conv {:7.1} ms  ratio {:.2}",
        dcn_f * 1e3,
        flops / dcn_f / 1e9,
        conv_f * 1e3,
        dcn_f / conv_f
    );
    println!(
        "forward+backward: DCN {:7.1} ms  grouped conv {:7.1} ms  ratio {:.2}",
        dcn_fb * 1e3,
        conv_fb * 1e3,
        dcn_fb / conv_fb
    );
    Ok(())
}
