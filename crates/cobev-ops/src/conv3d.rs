//! 3-D convolution with autograd, which candle 0.11 lacks.
//!
//! Layout is PyTorch's: input `[B, C, X, Y, Z]`, weight `[O, C, kx, ky, kz]`, output
//! `[B, O, X′, Y′, Z′]`, with per-axis stride and zero padding (dilation 1, groups 1: all that
//! CoBEV's 3-D layers use).
//!
//! [`conv3d_composed`] is a composition of differentiable ops: the `kz` taps along Z are separate
//! batched 2-D convolutions over (X, Y) with Z folded into the batch ([`crate::conv2d::conv2d`],
//! the project's fast CPU conv with its own checked backward, or candle's), summed. Taps whose
//! input would lie entirely in the Z padding are skipped, and every tap convolves only the Z
//! slices it really reaches, so the CoBEV cases with few Z cells (Z = 1: the 7³ encoders become
//! one 7×7 conv) cost no more than the non-zero work.
//!
//! Left to autograd, that composition keeps every tap's partial result alive until the backward
//! pass: ~3 output-sized tensors per tap, about 20× the output for a 7³ kernel (a CFS fuser at
//! 128×128×8 peaked at 5.8 GB in its forward). [`conv3d`] therefore wraps it in a custom op that
//! records one node: the forward runs the composition on detached tensors (the partial results
//! are freed as it goes), and the backward re-runs it on fresh `Var`s for this layer alone and
//! takes candle's gradient of that — a per-layer checkpoint that trades one extra forward of the
//! layer for holding only its input and output (docs/performance.md measures both). A conv
//! with a single Z tap (any kernel on Z′ = 1, the R50 configuration) has nothing to save and
//! goes through plain autograd.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Mutex;

use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Storage, Tensor, Var};

use crate::conv2d::{conv2d, conv_backend, kernels_handle, Conv2dParams, ConvBackend};

/// Stride and zero padding per axis (X, Y, Z).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv3dConfig {
    pub stride: [usize; 3],
    pub padding: [usize; 3],
}

impl Default for Conv3dConfig {
    fn default() -> Self {
        Conv3dConfig {
            stride: [1; 3],
            padding: [0; 3],
        }
    }
}

impl Conv3dConfig {
    /// The same stride and padding on every axis.
    pub fn uniform(stride: usize, padding: usize) -> Self {
        Conv3dConfig {
            stride: [stride; 3],
            padding: [padding; 3],
        }
    }

    /// Output extent of one axis, or `None` if the (padded) input is smaller than the kernel.
    pub fn out_len(&self, axis: usize, input: usize, kernel: usize) -> Option<usize> {
        let padded = input + 2 * self.padding[axis];
        if self.stride[axis] == 0 || padded < kernel {
            return None;
        }
        Some((padded - kernel) / self.stride[axis] + 1)
    }
}

/// How [`conv3d`] records its gradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Conv3dMode {
    /// One graph node, the layer recomputed in its backward (the default).
    Checkpoint,
    /// Plain autograd through the composition (every tap's partial result kept).
    Composed,
}

/// 0 = unset (read `COBEV_CONV3D`), 1 = checkpoint, 2 = composed.
static CONV3D_MODE: AtomicU8 = AtomicU8::new(0);

/// The mode: `COBEV_CONV3D` (`checkpoint`, the default, or `composed`; an unknown value:
/// [`crate::dispatch::env_switch`]), unless [`set_conv3d_mode`] chose one.
pub fn conv3d_mode() -> Conv3dMode {
    match CONV3D_MODE.load(Ordering::Relaxed) {
        1 => Conv3dMode::Checkpoint,
        2 => Conv3dMode::Composed,
        _ => {
            let m = crate::dispatch::env_switch("COBEV_CONV3D", Conv3dMode::Checkpoint);
            set_conv3d_mode(m);
            m
        }
    }
}

impl std::str::FromStr for Conv3dMode {
    type Err = candle_core::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "checkpoint" => Ok(Conv3dMode::Checkpoint),
            "composed" => Ok(Conv3dMode::Composed),
            other => {
                candle_core::bail!("COBEV_CONV3D must be 'checkpoint' or 'composed', got '{other}'")
            }
        }
    }
}

/// Overrides `COBEV_CONV3D` for this process (the benchmark compares both).
pub fn set_conv3d_mode(m: Conv3dMode) {
    let v = match m {
        Conv3dMode::Checkpoint => 1,
        Conv3dMode::Composed => 2,
    };
    CONV3D_MODE.store(v, Ordering::Relaxed);
}

/// `conv3d(x, w) (+ bias)` with a per-layer checkpointed backward (module docs).
pub fn conv3d(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, cfg: Conv3dConfig) -> Result<Tensor> {
    // One tap covering every output slice (e.g. any kernel on Z′ = 1): the composition is a
    // single conv2d, whose autograd keeps nothing extra, so a checkpoint would only add work.
    let single_tap = match (x.dims5(), w.dims5()) {
        (Ok((_, _, _, _, nz)), Ok((_, _, _, _, kz))) => match cfg.out_len(2, nz, kz) {
            Some(oz) => matches!(
                z_taps(nz, kz, cfg.stride[2], cfg.padding[2], oz).as_slice(),
                [(_, 0, hi)] if *hi == oz
            ),
            None => false,
        },
        _ => false,
    };
    // The checkpoint node's forward hands out a CPU tensor; on other devices (and down the
    // generic path) the composition runs under plain autograd.
    if single_tap || conv3d_mode() == Conv3dMode::Composed || !crate::dispatch::use_kernels(x) {
        return conv3d_composed(x, w, bias, cfg);
    }
    let out = if x.track_op() || w.track_op() {
        let y = conv3d_composed(&x.detach(), &w.detach(), None, cfg)?.contiguous()?;
        x.apply_op2(
            w,
            Conv3dCheckpoint {
                cfg,
                y: Mutex::new(Some(y)),
            },
        )?
    } else {
        conv3d_composed(x, w, None, cfg)?
    };
    match bias {
        None => Ok(out),
        Some(bias) => {
            let o = out.dim(1)?;
            out.broadcast_add(&bias.reshape((1, o, 1, 1, 1))?)
        }
    }
}

/// The graph node of [`conv3d`]: hands out the output computed without a graph, and
/// recomputes this layer with one in its backward.
struct Conv3dCheckpoint {
    cfg: Conv3dConfig,
    /// The forward's result, taken by `cpu_fwd` (so the node does not keep a second copy).
    y: Mutex<Option<Tensor>>,
}

impl CustomOp2 for Conv3dCheckpoint {
    fn name(&self) -> &'static str {
        "conv3d"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = self
            .y
            .lock()
            .map_err(|_| candle_core::Error::Msg("conv3d: poisoned lock".into()))?
            .take()
            .ok_or_else(|| candle_core::Error::Msg("conv3d: forward run twice".into()))?;
        let (storage, layout) = y.storage_and_layout();
        match (&*storage, layout.contiguous_offsets()) {
            (Storage::Cpu(cs), Some((0, n))) if n == cs_len(cs) => {
                Ok((cs.clone(), layout.shape().clone()))
            }
            _ => bail!("conv3d: the checkpointed op runs on the CPU only"),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let xv = if x.track_op() {
            Some(Var::from_tensor(&x.detach())?)
        } else {
            None
        };
        let wv = if w.track_op() {
            Some(Var::from_tensor(&w.detach())?)
        } else {
            None
        };
        let xt = xv
            .as_ref()
            .map_or_else(|| x.detach(), |v| v.as_tensor().clone());
        let wt = wv
            .as_ref()
            .map_or_else(|| w.detach(), |v| v.as_tensor().clone());
        let y = conv3d_composed(&xt, &wt, None, self.cfg)?;
        let grads = (y * grad.detach())?.sum_all()?.backward()?;
        let get = |v: &Option<Var>| v.as_ref().and_then(|v| grads.get(v.as_tensor()).cloned());
        Ok((get(&xv), get(&wv)))
    }
}

fn cs_len(cs: &CpuStorage) -> usize {
    use candle_core::backend::BackendStorage;
    match cs.dtype() {
        candle_core::DType::F32 => cs.as_slice::<f32>().map_or(0, |s| s.len()),
        candle_core::DType::F64 => cs.as_slice::<f64>().map_or(0, |s| s.len()),
        _ => 0,
    }
}

/// The composition itself (module docs); its autograd keeps every tap's partial result.
pub fn conv3d_composed(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    cfg: Conv3dConfig,
) -> Result<Tensor> {
    let (b, c, nx, ny, nz) = x.dims5()?;
    let (o, wc, kx, ky, kz) = w.dims5()?;
    if wc != c {
        bail!(
            "conv3d: input has {c} channels, weight {:?} expects {wc}",
            w.dims()
        );
    }
    let (Some(ox), Some(oy), Some(oz)) = (
        cfg.out_len(0, nx, kx),
        cfg.out_len(1, ny, ky),
        cfg.out_len(2, nz, kz),
    ) else {
        bail!(
            "conv3d: input {:?} with padding {:?} is smaller than kernel {:?} (or a stride is 0)",
            x.dims(),
            cfg.padding,
            [kx, ky, kz]
        );
    };
    let [sx, sy, sz] = cfg.stride;
    let [px, py, pz] = cfg.padding;

    // Z first, so that a run of Z slices is a contiguous block: [Z, B, C, X, Y].
    let xz = x.permute((4, 0, 1, 2, 3))?.contiguous()?;
    // Stock candle conv2d takes one stride for both axes: with different in-plane strides on
    // that backend, convolve at stride 1 and subsample.
    let per_axis_ok = sx == sy || (conv_backend() == ConvBackend::Fast && kernels_handle(&xz, w));
    let plane = Conv2dParams {
        stride: if per_axis_ok { [sx, sy] } else { [1, 1] },
        padding: [px, py],
        dilation: [1, 1],
        groups: 1,
    };

    let mut out: Option<Tensor> = None;
    for (t, j_lo, j_hi) in z_taps(nz, kz, sz, pz, oz) {
        let n = j_hi - j_lo;
        let z0 = j_lo * sz + t - pz;
        let slab = if sz == 1 || n == 1 {
            xz.narrow(0, z0, n)?
        } else {
            let ids: Vec<u32> = (0..n).map(|j| (z0 + j * sz) as u32).collect();
            xz.index_select(&Tensor::new(ids.as_slice(), x.device())?, 0)?
        };
        let (_, _, _, hx, hy) = slab.dims5()?;
        let slab = slab.reshape((n * b, c, hx, hy))?;
        let wt = w.narrow(4, t, 1)?.squeeze(4)?.contiguous()?;
        let mut y = conv2d(&slab, &wt, None, &plane)?;
        if !per_axis_ok {
            y = subsample(&subsample(&y, 2, sx, ox)?, 3, sy, oy)?;
        }
        let y = y.reshape((n, b, o, ox, oy))?;
        let y = if n == oz {
            y
        } else {
            y.pad_with_zeros(0, j_lo, oz - j_hi)?
        };
        out = Some(match out {
            None => y,
            Some(acc) => (acc + y)?,
        });
    }
    let out = match out {
        Some(o) => o,
        // Only possible when the kernel sees nothing but padding along Z.
        None => Tensor::zeros((oz, b, o, ox, oy), x.dtype(), x.device())?,
    };
    let out = out.permute((1, 2, 3, 4, 0))?;
    match bias {
        None => Ok(out),
        Some(bias) => out.broadcast_add(&bias.reshape((1, o, 1, 1, 1))?),
    }
}

/// The Z taps that reach real input: `(t, j_lo, j_hi)` with output slices `j_lo..j_hi` reading
/// input `z = j·sz + t − pz` (all inside `0..nz`).
fn z_taps(nz: usize, kz: usize, sz: usize, pz: usize, oz: usize) -> Vec<(usize, usize, usize)> {
    (0..kz)
        .filter_map(|t| {
            let j_lo = if pz > t { (pz - t).div_ceil(sz) } else { 0 };
            let j_hi = if nz + pz > t {
                ((nz - 1 + pz - t) / sz + 1).min(oz)
            } else {
                0
            };
            (j_lo < j_hi).then_some((t, j_lo, j_hi))
        })
        .collect()
}

/// Every `stride`-th element of `dim`, `len` of them.
fn subsample(x: &Tensor, dim: usize, stride: usize, len: usize) -> Result<Tensor> {
    if stride == 1 {
        return x.narrow(dim, 0, len);
    }
    let ids: Vec<u32> = (0..len).map(|j| (j * stride) as u32).collect();
    x.index_select(&Tensor::new(ids.as_slice(), x.device())?, dim)
}

/// Direct 7-loop reference convolution in f64 (tests and benchmarks only).
pub fn conv3d_naive(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    cfg: Conv3dConfig,
) -> Result<Tensor> {
    let (b, c, nx, ny, nz) = x.dims5()?;
    let (o, _, kx, ky, kz) = w.dims5()?;
    let (ox, oy, oz) = (
        cfg.out_len(0, nx, kx).unwrap_or(0),
        cfg.out_len(1, ny, ky).unwrap_or(0),
        cfg.out_len(2, nz, kz).unwrap_or(0),
    );
    let xv: Vec<f64> = x
        .to_dtype(candle_core::DType::F64)?
        .flatten_all()?
        .to_vec1()?;
    let wv: Vec<f64> = w
        .to_dtype(candle_core::DType::F64)?
        .flatten_all()?
        .to_vec1()?;
    let bv: Vec<f64> = match bias {
        Some(bb) => bb.to_dtype(candle_core::DType::F64)?.to_vec1()?,
        None => vec![0.0; o],
    };
    let mut out = vec![0.0; b * o * ox * oy * oz];
    let [sx, sy, sz] = cfg.stride;
    let [px, py, pz] = cfg.padding;
    for bi in 0..b {
        for oi in 0..o {
            for i in 0..ox {
                for j in 0..oy {
                    for k in 0..oz {
                        let mut acc = bv[oi];
                        for ci in 0..c {
                            for a in 0..kx {
                                let xi = (i * sx + a) as isize - px as isize;
                                if xi < 0 || xi >= nx as isize {
                                    continue;
                                }
                                for bb in 0..ky {
                                    let yi = (j * sy + bb) as isize - py as isize;
                                    if yi < 0 || yi >= ny as isize {
                                        continue;
                                    }
                                    for cc in 0..kz {
                                        let zi = (k * sz + cc) as isize - pz as isize;
                                        if zi < 0 || zi >= nz as isize {
                                            continue;
                                        }
                                        let xo = (((bi * c + ci) * nx + xi as usize) * ny
                                            + yi as usize)
                                            * nz
                                            + zi as usize;
                                        let wo = (((oi * c + ci) * kx + a) * ky + bb) * kz + cc;
                                        acc += xv[xo] * wv[wo];
                                    }
                                }
                            }
                        }
                        out[(((bi * o + oi) * ox + i) * oy + j) * oz + k] = acc;
                    }
                }
            }
        }
    }
    Tensor::from_vec(out, (b, o, ox, oy, oz), x.device())?.to_dtype(x.dtype())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{check_gradients, seeded_randn, GradCheckConfig};
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
        crate::gradcheck::max_abs_diff(a, b).unwrap()
    }

    /// (input dims, out channels, kernel, stride, padding)
    type Case = ([usize; 5], usize, [usize; 3], [usize; 3], [usize; 3]);

    fn fixed_cases() -> Vec<Case> {
        vec![
            ([1, 2, 5, 4, 3], 3, [3, 3, 3], [1, 1, 1], [1, 1, 1]),
            // volume_reduce's Z-strided conv, Z = 8 → 4 and Z = 1 → 1
            ([2, 3, 4, 5, 8], 2, [3, 3, 3], [1, 1, 2], [1, 1, 1]),
            ([1, 3, 4, 3, 1], 2, [3, 3, 3], [1, 1, 2], [1, 1, 1]),
            // a 7³ kernel on a Z of 1 and of 2 (taps that see only padding)
            ([1, 2, 5, 6, 1], 1, [7, 7, 7], [1, 1, 1], [3, 3, 3]),
            ([1, 2, 4, 4, 2], 2, [7, 7, 7], [1, 1, 1], [3, 3, 3]),
            // stride 2 in-plane on odd, unequal sizes (candle's conv2d backward bug)
            ([1, 2, 7, 8, 3], 2, [3, 3, 1], [2, 2, 1], [1, 1, 0]),
            // per-axis kernels, strides and paddings
            ([2, 2, 6, 5, 4], 3, [3, 1, 2], [2, 1, 3], [1, 0, 2]),
            ([1, 1, 3, 3, 3], 2, [1, 1, 1], [1, 1, 1], [0, 0, 0]),
        ]
    }

    fn random_case(rng: &mut ChaCha8Rng) -> Case {
        let mut k = [0usize; 3];
        let mut s = [0; 3];
        let mut p = [0; 3];
        let mut dims = [rng.gen_range(1..3), rng.gen_range(1..4), 0, 0, 0];
        for a in 0..3 {
            k[a] = rng.gen_range(1..4);
            s[a] = rng.gen_range(1..3);
            p[a] = rng.gen_range(0..k[a]);
            dims[2 + a] = rng.gen_range(k[a].saturating_sub(2 * p[a]).max(1)..6);
        }
        (dims, rng.gen_range(1..4), k, s, p)
    }

    #[test]
    fn forward_matches_direct_loops() {
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut cases = fixed_cases();
        cases.extend((0..20).map(|_| random_case(&mut rng)));
        for (i, (dims, o, k, s, p)) in cases.into_iter().enumerate() {
            let cfg = Conv3dConfig {
                stride: s,
                padding: p,
            };
            let x = seeded_randn(&dims, 100 + i as u64, &dev).unwrap();
            let w = seeded_randn(&[o, dims[1], k[0], k[1], k[2]], 200 + i as u64, &dev).unwrap();
            let bias = seeded_randn(&[o], 300 + i as u64, &dev).unwrap();
            let fast = conv3d(&x, &w, Some(&bias), cfg).unwrap();
            let slow = conv3d_naive(&x, &w, Some(&bias), cfg).unwrap();
            assert_eq!(
                fast.dims(),
                slow.dims(),
                "case {i}: {dims:?} k{k:?} s{s:?} p{p:?}"
            );
            let d = max_abs_diff(&fast, &slow);
            assert!(d < 1e-12, "case {i}: {dims:?} k{k:?} s{s:?} p{p:?}: {d}");
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut cases = fixed_cases();
        cases.extend((0..6).map(|_| random_case(&mut rng)));
        let mut worst: f64 = 0.0;
        for (i, (dims, o, k, s, p)) in cases.into_iter().enumerate() {
            let cfg = Conv3dConfig {
                stride: s,
                padding: p,
            };
            let x = seeded_randn(&dims, 400 + i as u64, &dev).unwrap();
            let w = seeded_randn(&[o, dims[1], k[0], k[1], k[2]], 500 + i as u64, &dev).unwrap();
            let bias = seeded_randn(&[o], 600 + i as u64, &dev).unwrap();
            let rep = check_gradients(
                |t| conv3d(&t[0], &t[1], Some(&t[2]), cfg),
                &[x, w, bias],
                &GradCheckConfig {
                    max_elems_per_input: Some(60),
                    seed: i as u64,
                    ..Default::default()
                },
            )
            .unwrap_or_else(|e| panic!("case {i}: {dims:?} k{k:?} s{s:?} p{p:?}: {e}"));
            worst = worst.max(rep.max_abs_err());
        }
        eprintln!("conv3d gradcheck worst abs error {worst:.3e}");
    }

    type ConvFn<'a> = dyn Fn(&Tensor, &Tensor, Option<&Tensor>) -> Result<Tensor> + 'a;

    /// The checkpointed op gives the composition's gradients, whichever inputs are tracked,
    /// and the same forward.
    #[test]
    fn checkpoint_equals_composition() {
        let dev = Device::Cpu;
        let cfg = Conv3dConfig {
            stride: [1, 1, 2],
            padding: [1, 1, 1],
        };
        let x0 = seeded_randn(&[2, 3, 5, 4, 6], 1, &dev).unwrap();
        let w0 = seeded_randn(&[4, 3, 3, 3, 3], 2, &dev).unwrap();
        let b0 = seeded_randn(&[4], 3, &dev).unwrap();
        let r = seeded_randn(&[2, 4, 5, 4, 3], 4, &dev).unwrap();
        for (track_x, track_w) in [(true, true), (true, false), (false, true)] {
            let run = |f: &ConvFn<'_>| {
                let x = Var::from_tensor(&x0).unwrap();
                let w = Var::from_tensor(&w0).unwrap();
                let b = Var::from_tensor(&b0).unwrap();
                let xt = if track_x {
                    x.as_tensor().clone()
                } else {
                    x0.clone()
                };
                let wt = if track_w {
                    w.as_tensor().clone()
                } else {
                    w0.clone()
                };
                let y = f(&xt, &wt, Some(b.as_tensor())).unwrap();
                let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                let get = |v: &Var| g.get(v.as_tensor()).cloned();
                (y, get(&x), get(&w), get(&b))
            };
            let a = run(&|x, w, b| conv3d(x, w, b, cfg));
            let c = run(&|x, w, b| conv3d_composed(x, w, b, cfg));
            assert!(max_abs_diff(&a.0, &c.0) < 1e-13);
            for (ga, gc) in [(&a.1, &c.1), (&a.2, &c.2), (&a.3, &c.3)] {
                match (ga, gc) {
                    (Some(ga), Some(gc)) => assert!(max_abs_diff(ga, gc) < 1e-12),
                    (None, None) => {}
                    _ => panic!("gradient presence differs (x {track_x}, w {track_w})"),
                }
            }
            assert_eq!(a.1.is_some(), track_x);
            assert_eq!(a.2.is_some(), track_w);
        }
    }

    #[test]
    fn rejects_bad_shapes() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 2, 3, 3, 3), candle_core::DType::F32, &dev).unwrap();
        let w = Tensor::zeros((1, 3, 3, 3, 3), candle_core::DType::F32, &dev).unwrap();
        assert!(conv3d(&x, &w, None, Conv3dConfig::default()).is_err());
        let w = Tensor::zeros((1, 2, 5, 3, 3), candle_core::DType::F32, &dev).unwrap();
        assert!(conv3d(&x, &w, None, Conv3dConfig::default()).is_err());
        assert!(conv3d(&x, &w, None, Conv3dConfig::uniform(1, 1)).is_ok());
    }
}
