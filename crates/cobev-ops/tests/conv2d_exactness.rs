//! Exactness of the fast conv2d / conv_transpose2d against float64 loops written from the
//! definitions, forward and both gradients (and the bias gradient), in f32 and f64, on shapes
//! covering stride 1/2, padding 0/1/3 (and ASPP's padding = dilation), dilation 1/6/12/18,
//! groups 1/4, kernels 1/3/7, odd and even sizes, including the stride-2 shapes on which stock
//! candle's backward fails. Also: the f64 finite-difference gradient check,
//! the stock-candle fallback path, and the backend switch.

use candle_core::{DType, Device, Result, Tensor, Var};
use cobev_ops::conv2d::{
    conv2d_candle, conv2d_fast, conv2d_with, conv_transpose2d_candle, conv_transpose2d_fast,
    Conv2dParams, ConvBackend, ConvTranspose2dParams,
};
use cobev_ops::gradcheck::{check_gradients, seeded_randn, GradCheckConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One conv case: input `[n, c, h, w]`, `o` output channels, kernel `[kh, kw]`, params.
#[derive(Debug, Clone, Copy)]
struct Case {
    x: [usize; 4],
    o: usize,
    k: [usize; 2],
    p: Conv2dParams,
}

fn case(
    x: [usize; 4],
    o: usize,
    k: [usize; 2],
    s: [usize; 2],
    pad: [usize; 2],
    d: [usize; 2],
    g: usize,
) -> Case {
    Case {
        x,
        o,
        k,
        p: Conv2dParams {
            stride: s,
            padding: pad,
            dilation: d,
            groups: g,
        },
    }
}

/// Hand-picked cases: every value the issue names, in the combinations the model uses.
fn fixed_cases() -> Vec<Case> {
    vec![
        // 3x3 stride 1 pad 1 (BasicBlock), odd and even sizes
        case([2, 5, 9, 8], 6, [3, 3], [1, 1], [1, 1], [1, 1], 1),
        // stride 2 on odd × even: stock candle's backward fails here
        case([1, 4, 7, 8], 5, [3, 3], [2, 2], [1, 1], [1, 1], 1),
        case([2, 3, 15, 22], 4, [3, 3], [2, 2], [1, 1], [1, 1], 1),
        // ResNet stem: 7x7 s2 p3, odd size
        case([1, 3, 19, 24], 8, [7, 7], [2, 2], [3, 3], [1, 1], 1),
        // 1x1: pointwise (s1 p0), strided downsample (s2), padded
        case([2, 12, 6, 7], 9, [1, 1], [1, 1], [0, 0], [1, 1], 1),
        case([1, 8, 9, 10], 6, [1, 1], [2, 2], [0, 0], [1, 1], 1),
        case([1, 4, 5, 4], 3, [1, 1], [1, 1], [1, 1], [1, 1], 1),
        // ASPP: dilation 6/12/18 with padding = dilation
        case([1, 4, 20, 23], 4, [3, 3], [1, 1], [6, 6], [6, 6], 1),
        case([1, 4, 27, 30], 3, [3, 3], [1, 1], [12, 12], [12, 12], 1),
        case([1, 3, 38, 41], 3, [3, 3], [1, 1], [18, 18], [18, 18], 1),
        // dilation without padding (taps far apart, small output)
        case([1, 2, 40, 39], 2, [3, 3], [1, 1], [0, 0], [18, 18], 1),
        // groups 4: DCN-style grouped 3x3, and a grouped pointwise conv
        case([2, 8, 9, 11], 12, [3, 3], [1, 1], [1, 1], [1, 1], 4),
        case([1, 16, 6, 5], 8, [1, 1], [1, 1], [0, 0], [1, 1], 4),
        case([1, 8, 13, 10], 4, [3, 3], [2, 2], [3, 3], [1, 1], 4),
        // SECONDFPN k = s downsampling convs (4x4 s4, 2x2 s2) on sizes they don't divide
        case([1, 6, 17, 16], 5, [4, 4], [4, 4], [0, 0], [1, 1], 1),
        case([1, 6, 9, 12], 5, [2, 2], [2, 2], [0, 0], [1, 1], 1),
        // 7x7 stride 1 pad 3 (volume encoders on a Z of 1), padding 3 on a 3x3
        case([1, 3, 10, 9], 2, [7, 7], [1, 1], [3, 3], [1, 1], 1),
        case([1, 3, 6, 7], 4, [3, 3], [2, 2], [3, 3], [1, 1], 1),
        // per-axis stride / padding / dilation / kernel
        case([2, 3, 11, 8], 4, [3, 1], [1, 2], [1, 0], [2, 1], 1),
        case([1, 4, 9, 13], 4, [1, 3], [2, 1], [0, 3], [1, 6], 4),
        // output of a single pixel, and a 1x1 input
        case([1, 2, 3, 3], 3, [3, 3], [1, 1], [0, 0], [1, 1], 1),
        case([3, 5, 1, 1], 4, [1, 1], [1, 1], [0, 0], [1, 1], 1),
    ]
}

/// Random cases over the same menu of values.
fn random_cases(count: usize, seed: u64) -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    while out.len() < count {
        let g: usize = [1, 1, 4][rng.gen_range(0..3)];
        let cg = rng.gen_range(1..4);
        let og = rng.gen_range(1..4);
        let k: usize = [1, 3, 3, 7][rng.gen_range(0..4)];
        let s = rng.gen_range(1..3);
        let d = if k == 1 {
            1
        } else {
            [1, 1, 6, 12, 18][rng.gen_range(0..5)]
        };
        let pad = if d > 1 && rng.gen_bool(0.5) {
            d
        } else {
            [0, 1, 3][rng.gen_range(0..3)]
        };
        let span = d * (k - 1) + 1;
        let lo = span.saturating_sub(2 * pad).max(1);
        let h = rng.gen_range(lo..lo + 12);
        let w = rng.gen_range(lo..lo + 12);
        out.push(case(
            [rng.gen_range(1..3), cg * g, h, w],
            og * g,
            [k, k],
            [s, s],
            [pad, pad],
            [d, d],
            g,
        ));
    }
    out
}

/// Direct loops from the definition, in f64: `y[n,o,oy,ox] = b[o] + Σ x[n, g·cg + c, iy, ix] ·
/// w[o, c, i, j]` with `iy = oy·sh − ph + i·dh`; the gradients are the same sums transposed.
struct Naive {
    y: Vec<f64>,
    dx: Vec<f64>,
    dw: Vec<f64>,
    db: Vec<f64>,
    out: [usize; 4],
}

fn naive(cs: &Case, x: &[f64], w: &[f64], b: &[f64], dy: Option<&[f64]>) -> Naive {
    let [n, c, h, wi] = cs.x;
    let (o, [kh, kw], p) = (cs.o, cs.k, cs.p);
    let (oh, ow) = p.out_size(h, wi, kh, kw).unwrap();
    let (cg, og) = (c / p.groups, o / p.groups);
    let mut y = vec![0.0; n * o * oh * ow];
    let (mut dx, mut dw, mut db) = (vec![0.0; x.len()], vec![0.0; w.len()], vec![0.0; o]);
    for ni in 0..n {
        for oi in 0..o {
            let gi = oi / og;
            for oy in 0..oh {
                for ox in 0..ow {
                    let yi = ((ni * o + oi) * oh + oy) * ow + ox;
                    let g = dy.map_or(0.0, |d| d[yi]);
                    let mut acc = b[oi];
                    db[oi] += g;
                    for cl in 0..cg {
                        let ci = gi * cg + cl;
                        for i in 0..kh {
                            let iy = (oy * p.stride[0] + i * p.dilation[0]) as isize
                                - p.padding[0] as isize;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            for j in 0..kw {
                                let ix = (ox * p.stride[1] + j * p.dilation[1]) as isize
                                    - p.padding[1] as isize;
                                if ix < 0 || ix >= wi as isize {
                                    continue;
                                }
                                let xi = ((ni * c + ci) * h + iy as usize) * wi + ix as usize;
                                let wj = ((oi * cg + cl) * kh + i) * kw + j;
                                acc += x[xi] * w[wj];
                                dx[xi] += g * w[wj];
                                dw[wj] += g * x[xi];
                            }
                        }
                    }
                    y[yi] = acc;
                }
            }
        }
    }
    Naive {
        y,
        dx,
        dw,
        db,
        out: [n, o, oh, ow],
    }
}

fn to_f64(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// Largest error relative to the reference's largest magnitude (so a zero entry can't blow up).
fn rel_err(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-30);
    got.iter()
        .zip(want)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

type ConvFn = fn(&Tensor, &Tensor, Option<&Tensor>, &Conv2dParams) -> Result<Tensor>;

/// Runs `conv` forward and backward on the case and returns the worst relative error of
/// (y, dx, dw, db) against the naive f64 loops.
fn errors(cs: &Case, dtype: DType, seed: u64, conv: ConvFn) -> [f64; 4] {
    let dev = Device::Cpu;
    let [n, c, _, _] = cs.x;
    let wdims = [cs.o, c / cs.p.groups, cs.k[0], cs.k[1]];
    let x64 = seeded_randn(&cs.x, seed, &dev).unwrap();
    let w64 = seeded_randn(&wdims, seed + 1, &dev).unwrap();
    let b64 = seeded_randn(&[cs.o], seed + 2, &dev).unwrap();
    let (x, w, b) = (
        Var::from_tensor(&x64.to_dtype(dtype).unwrap()).unwrap(),
        Var::from_tensor(&w64.to_dtype(dtype).unwrap()).unwrap(),
        Var::from_tensor(&b64.to_dtype(dtype).unwrap()).unwrap(),
    );
    let y = conv(&x, &w, Some(&b), &cs.p).unwrap_or_else(|e| panic!("{cs:?}: {e}"));
    let r64 = seeded_randn(y.dims(), seed + 3, &dev).unwrap();
    let grads = (&y * r64.to_dtype(dtype).unwrap())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap_or_else(|e| panic!("{cs:?}: backward: {e}"));
    // The reference sees exactly the values the op saw (rounded to `dtype`).
    let want = naive(
        cs,
        &to_f64(&x),
        &to_f64(&w),
        &to_f64(&b),
        Some(&to_f64(&r64)),
    );
    assert_eq!(y.dims(), want.out, "{cs:?}");
    assert_eq!(n, want.out[0]);
    let g = |v: &Var| to_f64(grads.get(v.as_tensor()).expect("gradient"));
    [
        rel_err(&to_f64(&y), &want.y),
        rel_err(&g(&x), &want.dx),
        rel_err(&g(&w), &want.dw),
        rel_err(&g(&b), &want.db),
    ]
}

fn check_all(cases: &[Case], dtype: DType, tol: f64, conv: ConvFn, label: &str) {
    let mut worst = [0.0f64; 4];
    for (i, cs) in cases.iter().enumerate() {
        let e = errors(cs, dtype, 1000 + 10 * i as u64, conv);
        for (k, name) in ["y", "dx", "dw", "db"].iter().enumerate() {
            assert!(
                e[k] <= tol,
                "{label} {dtype:?} case {i} {cs:?}: {name} relative error {:.3e}",
                e[k]
            );
            worst[k] = worst[k].max(e[k]);
        }
    }
    eprintln!(
        "{label} {dtype:?}, {} cases: worst relative error y {:.2e}, dx {:.2e}, dw {:.2e}, db {:.2e}",
        cases.len(),
        worst[0],
        worst[1],
        worst[2],
        worst[3]
    );
}

#[test]
fn fast_f32_matches_f64_loops_on_fixed_cases() {
    check_all(&fixed_cases(), DType::F32, 1e-4, conv2d_fast, "fast");
}

/// Tiles of 5 and 37 output pixels: tile boundaries fall mid-row and tiles span several rows, so
/// im2col/col2im's row walking and the grad-weight accumulation over tiles are exercised. (The
/// override is process-wide; other tests running meanwhile only get different tiling.)
#[test]
fn fast_matches_f64_loops_with_small_tiles() {
    for tile in [5, 37] {
        cobev_ops::conv2d::set_tile_pixels_override(tile);
        check_all(
            &fixed_cases(),
            DType::F32,
            1e-4,
            conv2d_fast,
            "fast small tiles",
        );
        check_all(
            &random_cases(10, 17),
            DType::F64,
            1e-12,
            conv2d_fast,
            "fast small tiles",
        );
    }
    cobev_ops::conv2d::set_tile_pixels_override(0);
}

#[test]
fn fast_f32_matches_f64_loops_on_random_cases() {
    check_all(
        &random_cases(40, 7),
        DType::F32,
        1e-4,
        conv2d_fast,
        "fast random",
    );
}

#[test]
fn fast_f64_matches_f64_loops() {
    let mut cases = fixed_cases();
    cases.extend(random_cases(15, 11));
    check_all(&cases, DType::F64, 1e-12, conv2d_fast, "fast");
}

/// The stock-candle path (COBEV_CONV=candle, GPU builds) must give right gradients too,
/// including on the stride-2 odd-size shapes where plain `Tensor::conv2d` fails in backward.
#[test]
fn candle_fallback_matches_f64_loops() {
    let cases: Vec<Case> = fixed_cases()
        .into_iter()
        .chain(random_cases(10, 13))
        .collect();
    check_all(&cases, DType::F32, 1e-4, conv2d_candle, "candle");
    check_all(&cases, DType::F64, 1e-12, conv2d_candle, "candle");
}

#[test]
fn plain_candle_still_fails_on_the_stride2_shape() {
    // Guards the reason for the padding workaround: if a future candle fixes its backward, this
    // test says so and the workaround can go.
    let dev = Device::Cpu;
    let x = Var::from_tensor(&seeded_randn(&[1, 2, 7, 8], 1, &dev).unwrap()).unwrap();
    let w = Var::from_tensor(&seeded_randn(&[2, 2, 3, 3], 2, &dev).unwrap()).unwrap();
    let y = x.conv2d(&w, 1, 2, 1, 1).unwrap();
    assert!(y.sum_all().unwrap().backward().is_err());
}

#[test]
fn fast_gradients_pass_the_finite_difference_check() {
    let dev = Device::Cpu;
    let cases = [
        case([1, 4, 7, 8], 4, [3, 3], [2, 2], [1, 1], [1, 1], 4),
        case([2, 3, 9, 6], 2, [3, 3], [1, 1], [3, 3], [2, 2], 1),
        case([1, 3, 6, 5], 2, [1, 1], [1, 1], [0, 0], [1, 1], 1),
    ];
    for (i, cs) in cases.iter().enumerate() {
        let wdims = [cs.o, cs.x[1] / cs.p.groups, cs.k[0], cs.k[1]];
        let x = seeded_randn(&cs.x, 50 + i as u64, &dev).unwrap();
        let w = seeded_randn(&wdims, 60 + i as u64, &dev).unwrap();
        let b = seeded_randn(&[cs.o], 70 + i as u64, &dev).unwrap();
        let p = cs.p;
        check_gradients(
            |t| conv2d_fast(&t[0], &t[1], Some(&t[2]), &p),
            &[x, w, b],
            &GradCheckConfig {
                max_elems_per_input: Some(40),
                seed: i as u64,
                ..Default::default()
            },
        )
        .unwrap_or_else(|e| panic!("{cs:?}: {e}"));
    }
}

/// conv_transpose2d from its definition: every input pixel scatters `x · w` into the output.
fn naive_transpose(
    x: &[f64],
    xd: [usize; 4],
    w: &[f64],
    wd: [usize; 4],
    b: &[f64],
    p: &ConvTranspose2dParams,
    out: [usize; 2],
) -> Vec<f64> {
    let [n, cin, h, wi] = xd;
    let [_, coutg, kh, kw] = wd;
    let (g, cout) = (p.groups, wd[1] * p.groups);
    let cing = cin / g;
    let [oh, ow] = out;
    let mut y = vec![0.0; n * cout * oh * ow];
    for ni in 0..n {
        for co in 0..cout {
            for v in 0..oh * ow {
                y[(ni * cout + co) * oh * ow + v] = b[co];
            }
        }
        for ci in 0..cin {
            let gi = ci / cing;
            for iy in 0..h {
                for ix in 0..wi {
                    let xv = x[((ni * cin + ci) * h + iy) * wi + ix];
                    for col in 0..coutg {
                        let co = gi * coutg + col;
                        for i in 0..kh {
                            let oy = (iy * p.stride[0] + i * p.dilation[0]) as isize
                                - p.padding[0] as isize;
                            for j in 0..kw {
                                let ox = (ix * p.stride[1] + j * p.dilation[1]) as isize
                                    - p.padding[1] as isize;
                                if oy < 0 || ox < 0 || oy >= oh as isize || ox >= ow as isize {
                                    continue;
                                }
                                y[((ni * cout + co) * oh + oy as usize) * ow + ox as usize] +=
                                    xv * w[((ci * coutg + col) * kh + i) * kw + j];
                            }
                        }
                    }
                }
            }
        }
    }
    y
}

#[test]
fn conv_transpose_matches_definition_and_gradients() {
    let dev = Device::Cpu;
    // (input, out channels per group, kernel, params): SECONDFPN's k = s upsamplers (1, 2, 4, 8),
    // and general ones with padding, output padding, dilation and groups.
    let tp = |s: usize, pad: usize, op: usize, d: usize, g: usize| ConvTranspose2dParams {
        stride: [s; 2],
        padding: [pad; 2],
        output_padding: [op; 2],
        dilation: [d; 2],
        groups: g,
    };
    let cases: Vec<([usize; 4], usize, usize, ConvTranspose2dParams)> = vec![
        ([1, 6, 5, 7], 4, 1, tp(1, 0, 0, 1, 1)),
        ([2, 6, 5, 4], 3, 2, tp(2, 0, 0, 1, 1)),
        ([1, 4, 3, 5], 2, 4, tp(4, 0, 0, 1, 1)),
        ([1, 3, 2, 3], 2, 8, tp(8, 0, 0, 1, 1)),
        ([1, 4, 6, 5], 3, 3, tp(2, 1, 1, 1, 1)),
        ([2, 8, 5, 6], 2, 3, tp(1, 2, 0, 2, 4)),
        ([1, 4, 4, 7], 3, 3, tp(3, 1, 2, 1, 2)),
        // output padding ≥ stride (allowed below the dilation)
        ([1, 3, 5, 4], 2, 3, tp(1, 0, 1, 2, 1)),
        ([1, 2, 4, 5], 2, 2, tp(2, 1, 2, 3, 1)),
    ];
    for (i, &(xd, coutg, k, p)) in cases.iter().enumerate() {
        let wd = [xd[1], coutg, k, k];
        let x = seeded_randn(&xd, 80 + i as u64, &dev).unwrap();
        let w = seeded_randn(&wd, 90 + i as u64, &dev).unwrap();
        let b = seeded_randn(&[coutg * p.groups], 95 + i as u64, &dev).unwrap();
        let y = conv_transpose2d_fast(&x, &w, Some(&b), &p).unwrap();
        let (_, _, oh, ow) = y.dims4().unwrap();
        let want = naive_transpose(&to_f64(&x), xd, &to_f64(&w), wd, &to_f64(&b), &p, [oh, ow]);
        assert!(rel_err(&to_f64(&y), &want) < 1e-12, "case {i}");
        // Stock candle agrees on shape and values.
        let yc = conv_transpose2d_candle(&x, &w, Some(&b), &p).unwrap();
        assert_eq!(yc.dims(), y.dims(), "case {i}");
        assert!(rel_err(&to_f64(&yc), &want) < 1e-12, "case {i}");
        // f32 within 1e-4 of the f64 definition.
        let y32 = conv_transpose2d_fast(
            &x.to_dtype(DType::F32).unwrap(),
            &w.to_dtype(DType::F32).unwrap(),
            Some(&b.to_dtype(DType::F32).unwrap()),
            &p,
        )
        .unwrap();
        assert!(rel_err(&to_f64(&y32), &want) < 1e-4, "case {i}");
        check_gradients(
            |t| conv_transpose2d_fast(&t[0], &t[1], Some(&t[2]), &p),
            &[x, w, b],
            &GradCheckConfig {
                max_elems_per_input: Some(40),
                seed: i as u64,
                ..Default::default()
            },
        )
        .unwrap_or_else(|e| panic!("transpose case {i}: {e}"));
    }
}

#[test]
fn gradients_only_for_tracked_operands() {
    // A frozen layer (plain weight) on a trained input still gets dx, and vice versa.
    let dev = Device::Cpu;
    let x = seeded_randn(&[1, 2, 5, 5], 1, &dev).unwrap();
    let w = seeded_randn(&[3, 2, 3, 3], 2, &dev).unwrap();
    let xv = Var::from_tensor(&x).unwrap();
    let y = conv2d_fast(&xv, &w, None, &Conv2dParams::new(1, 1, 1, 1)).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(xv.as_tensor()).is_some());
    assert!(g.get(&w).is_none());
}

#[test]
fn backend_switch_and_errors() {
    assert_eq!("fast".parse::<ConvBackend>().unwrap(), ConvBackend::Fast);
    assert_eq!(
        " Candle ".parse::<ConvBackend>().unwrap(),
        ConvBackend::Candle
    );
    assert!("cudnn".parse::<ConvBackend>().is_err());
    let dev = Device::Cpu;
    let x = Tensor::zeros((1, 4, 5, 5), DType::F32, &dev).unwrap();
    let w = Tensor::zeros((2, 2, 3, 3), DType::F32, &dev).unwrap();
    // Channels must match weight × groups.
    assert!(conv2d_fast(&x, &w, None, &Conv2dParams::default()).is_err());
    assert!(conv2d_fast(&x, &w, None, &Conv2dParams::new(0, 1, 1, 2)).is_ok());
    // Kernel larger than the padded input, zero stride, wrong bias.
    assert!(conv2d_fast(&x, &w, None, &Conv2dParams::new(0, 1, 3, 2)).is_err());
    assert!(conv2d_fast(&x, &w, None, &Conv2dParams::new(0, 0, 1, 2)).is_err());
    let b = Tensor::zeros(3, DType::F32, &dev).unwrap();
    assert!(conv2d_fast(&x, &w, Some(&b), &Conv2dParams::new(0, 1, 1, 2)).is_err());
    // f16 is not a fast-path dtype: conv2d_with(Fast) falls back to candle, conv2d_fast refuses.
    let (xh, wh) = (
        x.to_dtype(DType::F16).unwrap(),
        w.to_dtype(DType::F16).unwrap(),
    );
    assert!(conv2d_fast(&xh, &wh, None, &Conv2dParams::new(0, 1, 1, 2)).is_err());
    let y = conv2d_with(
        ConvBackend::Fast,
        &xh,
        &wh,
        None,
        &Conv2dParams::new(0, 1, 1, 2),
    )
    .unwrap();
    assert_eq!(y.dims(), [1, 2, 3, 3]);
}
