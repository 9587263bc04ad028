//! Mixed precision (`cobev_ops::autocast`): with f16 set, the f32 convs and the generic
//! DCN compute in half precision and hand back f32 values and f32 gradients close to the f32
//! ones; off, nothing changes. The switch is process-wide: one test holds it at a time.

use std::sync::Mutex;

use candle_core::{DType, Device, Result, Tensor, Var};
use cobev_ops::autocast::{autocast, set_autocast};
use cobev_ops::conv2d::{conv2d, conv_transpose2d, Conv2dParams, ConvTranspose2dParams};
use cobev_ops::dcn::{deform_conv2d_generic, DeformConv2dConfig};
use cobev_ops::gradcheck::{max_abs_diff, seeded_randn};
use cobev_ops::parity_cases::dcn_inputs;

static LOCK: Mutex<()> = Mutex::new(());

fn f32s(shape: &[usize], seed: u64) -> Tensor {
    seeded_randn(shape, seed, &Device::Cpu)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
}

/// Output and gradients of `f` (all f32), with the autocast dtype `half` set during the call.
fn run(
    half: Option<DType>,
    f: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    xs: &[Tensor],
) -> (Tensor, Vec<Tensor>) {
    let vars: Vec<Var> = xs.iter().map(|x| Var::from_tensor(x).unwrap()).collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    set_autocast(half).unwrap();
    let y = f(&ts);
    set_autocast(None).unwrap();
    let y = y.unwrap();
    let r = f32s(y.dims(), 99);
    let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let grads = vars
        .iter()
        .map(|v| g.get(v.as_tensor()).unwrap().clone())
        .collect();
    (y, grads)
}

fn rel(a: &Tensor, b: &Tensor) -> f64 {
    let scale = a
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    max_abs_diff(a, b).unwrap() / scale
}

fn check(what: &str, f: &dyn Fn(&[Tensor]) -> Result<Tensor>, xs: &[Tensor]) {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let (y, g) = run(None, f, xs);
    // f16 only: candle's CPU matmul has no bf16 kernel (its convs fail there), so bf16 is
    // checked on a GPU, by `cobev device-check`.
    for (half, tol) in [(DType::F16, 4e-3)] {
        let (yh, gh) = run(Some(half), f, xs);
        assert_eq!(yh.dtype(), DType::F32, "{what}: output dtype");
        let e = rel(&y, &yh);
        // Half precision really was used (the result is not the f32 one) ...
        assert!(
            e > 0.0,
            "{what} {half:?}: identical to f32, autocast did nothing"
        );
        // ... and it stays within its rounding.
        assert!(
            e < tol,
            "{what} {half:?}: value off by {e:.2e} of the scale"
        );
        for (i, (a, b)) in g.iter().zip(&gh).enumerate() {
            assert_eq!(b.dtype(), DType::F32, "{what}: gradient {i} dtype");
            let e = rel(a, b);
            assert!(
                e < tol,
                "{what} {half:?}: gradient {i} off by {e:.2e} of the scale"
            );
        }
    }
    assert_eq!(autocast(), None);
    // Off again: bit-identical to the first run.
    let (y2, _) = run(None, f, xs);
    assert_eq!(max_abs_diff(&y, &y2).unwrap(), 0.0, "{what}");
}

#[test]
fn convs_and_dcn_in_half_precision_stay_close_to_f32() {
    let p = Conv2dParams::new(1, 2, 1, 2);
    check(
        "conv2d",
        &|v| conv2d(&v[0], &v[1], Some(&v[2]), &p),
        &[
            f32s(&[2, 8, 12, 10], 1),
            f32s(&[6, 4, 3, 3], 2),
            f32s(&[6], 3),
        ],
    );
    let pt = ConvTranspose2dParams::new(0, 0, 2, 1);
    check(
        "conv_transpose2d",
        &|v| conv_transpose2d(&v[0], &v[1], None, &pt),
        &[f32s(&[2, 6, 5, 4], 4), f32s(&[6, 4, 2, 2], 5)],
    );
    let cfg = DeformConv2dConfig::square(1, 1, 1, 2, 1);
    let xs: Vec<Tensor> = dcn_inputs(2, 8, (9, 11), 8, &cfg, 6)
        .unwrap()
        .iter()
        .map(|t| t.to_dtype(DType::F32).unwrap())
        .collect();
    check(
        "deform_conv2d (generic)",
        &|v| deform_conv2d_generic(&v[0], &v[1], &v[2], &cfg),
        &xs,
    );
}

#[test]
fn only_half_dtypes_autocast() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let e = set_autocast(Some(DType::F32)).unwrap_err().to_string();
    assert!(e.contains("bf16 and f16"), "{e}");
    assert_eq!(autocast(), None);
}
