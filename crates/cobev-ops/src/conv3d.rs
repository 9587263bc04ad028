//! 3-D convolution with autograd, which candle 0.11 lacks.
//!
//! Layout is PyTorch's: input `[B, C, X, Y, Z]`, weight `[O, C, kx, ky, kz]`, output
//! `[B, O, X′, Y′, Z′]`, with per-axis stride and zero padding (dilation 1, groups 1: all that
//! CoBEV's 3-D layers use).
//!
//! It is a composition of differentiable ops, so its backward is theirs: the `kz` taps along Z
//! are separate batched 2-D convolutions over (X, Y) with Z folded into the batch
//! ([`crate::conv2d::conv2d`], the project's fast CPU conv with its own checked backward, or
//! candle's), summed. Taps whose input would lie entirely in the Z padding are skipped, and
//! every tap convolves only the Z slices it really reaches, so the CoBEV cases with few Z cells
//! (Z = 1: the 7³ encoders become one 7×7 conv) cost no more than the non-zero work.

use candle_core::{bail, Result, Tensor};

use crate::conv2d::{conv2d, conv_backend, fast_path_supported, Conv2dParams, ConvBackend};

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

/// `conv3d(x, w) (+ bias)`; see the module docs for the layout.
pub fn conv3d(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, cfg: Conv3dConfig) -> Result<Tensor> {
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
    let per_axis_ok =
        sx == sy || (conv_backend()? == ConvBackend::Fast && fast_path_supported(&xz, w));
    let plane = Conv2dParams {
        stride: if per_axis_ok { [sx, sy] } else { [1, 1] },
        padding: [px, py],
        dilation: [1, 1],
        groups: 1,
    };

    let mut out: Option<Tensor> = None;
    for t in 0..kz {
        // Output slice j reads input z = j·sz + t − pz; keep the j for which that is inside.
        let j_lo = if pz > t { (pz - t).div_ceil(sz) } else { 0 };
        let j_hi = if nz + pz > t {
            ((nz - 1 + pz - t) / sz + 1).min(oz)
        } else {
            0
        };
        if j_lo >= j_hi {
            continue;
        }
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
    use candle_core::Device;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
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
