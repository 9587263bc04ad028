//! Deformable convolution v1 (no modulation mask), as mmcv's `DeformConv2d` / torchvision's
//! `deform_conv2d(x, offset, weight, mask=None)` compute it, as a candle custom op with forward
//! and backward on the CPU.
//!
//! Semantics (`tests/fixtures/README.md` §4):
//! - `x` [B, C_in, H, W], `offset` [B, 2·dg·kh·kw, H_out, W_out], `weight` [C_out, C_in/groups,
//!   kh, kw]; no bias (add it outside).
//! - Offset channel `(g·K + k)·2` is Δy and `+1` is Δx of tap `k = i·kw + j` for deform group `g`.
//!   Tap `k` of output pixel (ho, wo) samples `x` at
//!   `(ho·sh − ph + i·dh + Δy, wo·sw − pw + j·dw + Δx)` with bilinear interpolation; the sample is
//!   0 outside `(−1, H) × (−1, W)` and each of its 4 corners is read only if it lies inside.
//! - Input channel `c` uses the offsets of deform group `c / (C_in / dg)`.
//!
//! Implementation: per image, the bilinear corner indices and weights of every (deform group,
//! tap, output pixel) are tabulated once (they don't depend on the channel), the column buffer
//! `[C_in·K, P]` is filled from the table in parallel over channels (bilinear im2col), and the
//! output is one GEMM per group. The backward recomputes the columns, accumulates
//! `grad_weight += grad_out · colᵀ`, forms `grad_col = weightᵀ · grad_out`, scatters it into
//! `grad_x` with the same bilinear weights (col2im; one channel plane per task, so no races), and
//! contracts it with the bilinear coordinate derivatives for `grad_offset`. The sampling passes
//! walk the tap table in L1-sized chunks shared by a block of channels. Only f32 and f64 are
//! supported; there is no CUDA kernel.
//!
//! Speed (`examples/dcn_bench.rs`, 512 channels, 54×96, groups 4, release, 2 loaded cores): the
//! forward takes 2.4–2.9× and forward + backward 1.8–2.7× the time of the plain grouped
//! convolution of the same shape (`cobev_ops::conv2d`). A channels-last variant (vectorised
//! corner blends) measured the same on this machine and was not kept.
//!
//! The gradient is the exact adjoint of the forward. torchvision's col2im tests neighbours with
//! `|y − y_p| < 1` instead of reusing the forward's corner masks; the two agree except on a set
//! of measure zero (sample coordinates exactly on an integer at the border).

use crate::kernel::{contiguous_slice, Real};
use crate::matmul::{gemm_parallel, MatMut, MatRef};
use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

/// Geometry of a deformable convolution (per-axis, `(h, w)` order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeformConv2dConfig {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub dilation: (usize, usize),
    pub groups: usize,
    pub deform_groups: usize,
}

impl Default for DeformConv2dConfig {
    fn default() -> Self {
        DeformConv2dConfig {
            stride: (1, 1),
            padding: (0, 0),
            dilation: (1, 1),
            groups: 1,
            deform_groups: 1,
        }
    }
}

impl DeformConv2dConfig {
    /// Square kernel settings, the usual case (`DeformConv2dPack(k, stride, padding, dilation,
    /// groups, deform_groups)`).
    pub fn square(
        stride: usize,
        padding: usize,
        dilation: usize,
        groups: usize,
        deform_groups: usize,
    ) -> Self {
        DeformConv2dConfig {
            stride: (stride, stride),
            padding: (padding, padding),
            dilation: (dilation, dilation),
            groups,
            deform_groups,
        }
    }

    /// Output spatial size for an input of `(h, w)` and a kernel of `(kh, kw)`.
    pub fn output_size(&self, hw: (usize, usize), k: (usize, usize)) -> Result<(usize, usize)> {
        let one = |n: usize, k: usize, s: usize, p: usize, d: usize, axis: &str| -> Result<usize> {
            if s == 0 || d == 0 {
                bail!("deform_conv2d: stride and dilation must be >= 1 (axis {axis})");
            }
            let span = d * (k - 1) + 1;
            if n + 2 * p < span {
                bail!(
                    "deform_conv2d: input {axis} {n} with padding {p} is smaller than the \
                     dilated kernel span {span}"
                );
            }
            Ok((n + 2 * p - span) / s + 1)
        };
        Ok((
            one(
                hw.0,
                k.0,
                self.stride.0,
                self.padding.0,
                self.dilation.0,
                "H",
            )?,
            one(
                hw.1,
                k.1,
                self.stride.1,
                self.padding.1,
                self.dilation.1,
                "W",
            )?,
        ))
    }
}

/// All sizes of one call, validated.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    b: usize,
    cin: usize,
    h: usize,
    w: usize,
    cout: usize,
    kh: usize,
    kw: usize,
    ho: usize,
    wo: usize,
    cfg: DeformConv2dConfig,
}

impl Geometry {
    fn new(x: &Shape, off: &Shape, wt: &Shape, cfg: DeformConv2dConfig) -> Result<Self> {
        let (b, cin, h, w) = x.dims4().map_err(|_| {
            candle_core::Error::Msg(format!("deform_conv2d: x must be [B, C, H, W], got {x:?}"))
        })?;
        let (cout, cin_g, kh, kw) = wt.dims4().map_err(|_| {
            candle_core::Error::Msg(format!(
                "deform_conv2d: weight must be [C_out, C_in/groups, kh, kw], got {wt:?}"
            ))
        })?;
        let (g, dg) = (cfg.groups, cfg.deform_groups);
        if g == 0 || dg == 0 {
            bail!("deform_conv2d: groups and deform_groups must be >= 1");
        }
        if cin % g != 0 || cout % g != 0 {
            bail!("deform_conv2d: C_in {cin} and C_out {cout} must be divisible by groups {g}");
        }
        if cin % dg != 0 {
            bail!("deform_conv2d: C_in {cin} must be divisible by deform_groups {dg}");
        }
        if cin_g * g != cin {
            bail!(
                "deform_conv2d: weight {wt:?} expects {} input channels with groups {g}, x has {cin}",
                cin_g * g
            );
        }
        if kh == 0 || kw == 0 {
            bail!("deform_conv2d: empty kernel {wt:?}");
        }
        if b == 0 || h == 0 || w == 0 || cout == 0 {
            bail!("deform_conv2d: empty input {x:?} or weight {wt:?}");
        }
        let (ho, wo) = cfg.output_size((h, w), (kh, kw))?;
        let want = [b, 2 * dg * kh * kw, ho, wo];
        if off.dims() != want {
            bail!(
                "deform_conv2d: offset must be {want:?} for x {x:?} and weight {wt:?}, got {off:?}"
            );
        }
        if (h * w) > u32::MAX as usize {
            bail!("deform_conv2d: feature plane {h}x{w} too large");
        }
        Ok(Geometry {
            b,
            cin,
            h,
            w,
            cout,
            kh,
            kw,
            ho,
            wo,
            cfg,
        })
    }
    fn k(&self) -> usize {
        self.kh * self.kw
    }
    fn p(&self) -> usize {
        self.ho * self.wo
    }
    fn hw(&self) -> usize {
        self.h * self.w
    }
    fn cin_g(&self) -> usize {
        self.cin / self.cfg.groups
    }
    fn cout_g(&self) -> usize {
        self.cout / self.cfg.groups
    }
    fn dg(&self) -> usize {
        self.cfg.deform_groups
    }
    fn out_shape(&self) -> Shape {
        Shape::from((self.b, self.cout, self.ho, self.wo))
    }
}

/// The bilinear sample of one (deform group, tap, output pixel): 4 corner indices into the
/// channel plane, their weights, and the derivatives of the weights with respect to the sample
/// coordinates. Corners outside the image have all three set to 0 (and index 0).
#[derive(Clone, Copy)]
struct Tap<T> {
    idx: [u32; 4],
    w: [T; 4],
    dy: [T; 4],
    dx: [T; 4],
}

impl<T: Real> Tap<T> {
    const EMPTY: Tap<T> = Tap {
        idx: [0; 4],
        w: [T::ZERO; 4],
        dy: [T::ZERO; 4],
        dx: [T::ZERO; 4],
    };

    #[inline]
    fn sample(&self, plane: &[T]) -> T {
        self.w[0] * plane[self.idx[0] as usize]
            + self.w[1] * plane[self.idx[1] as usize]
            + self.w[2] * plane[self.idx[2] as usize]
            + self.w[3] * plane[self.idx[3] as usize]
    }
}

/// Tabulates the bilinear taps of one image: `[dg][K][P]`. `off` is that image's offsets,
/// `[dg·2K, P]`.
fn build_taps<T: Real>(off: &[T], geo: &Geometry) -> Vec<Tap<T>> {
    let (k, p) = (geo.k(), geo.p());
    let (h, w) = (geo.h as isize, geo.w as isize);
    let (hf, wf) = (T::from_isize(h), T::from_isize(w));
    let minus_one = T::from_isize(-1);
    let cfg = geo.cfg;
    let mut taps = vec![Tap::<T>::EMPTY; geo.dg() * k * p];
    taps.par_chunks_mut(p).enumerate().for_each(|(q, row)| {
        // q = g·K + tap
        let tap = q % k;
        let (i, j) = ((tap / geo.kw) as isize, (tap % geo.kw) as isize);
        let off_y = &off[(2 * q) * p..(2 * q + 1) * p];
        let off_x = &off[(2 * q + 1) * p..(2 * q + 2) * p];
        for (pix, t) in row.iter_mut().enumerate() {
            let oy = (pix / geo.wo) as isize;
            let ox = (pix % geo.wo) as isize;
            let by =
                oy * cfg.stride.0 as isize - cfg.padding.0 as isize + i * cfg.dilation.0 as isize;
            let bx =
                ox * cfg.stride.1 as isize - cfg.padding.1 as isize + j * cfg.dilation.1 as isize;
            // Same arithmetic order as torchvision: integer base + offset in T.
            let y = T::from_isize(by) + off_y[pix];
            let x = T::from_isize(bx) + off_x[pix];
            // `!(a > b)` also rejects NaN.
            if !(y > minus_one && y < hf && x > minus_one && x < wf) {
                continue;
            }
            let y0f = y.floor_();
            let x0f = x.floor_();
            let (y0, x0) = (y0f.to_isize(), x0f.to_isize());
            let (y1, x1) = (y0 + 1, x0 + 1);
            let ly = y - y0f;
            let lx = x - x0f;
            let hy = T::ONE - ly;
            let hx = T::ONE - lx;
            let corners = [(y0, x0), (y0, x1), (y1, x0), (y1, x1)];
            let wts = [hy * hx, hy * lx, ly * hx, ly * lx];
            // ∂w/∂y and ∂w/∂x of the four corner weights.
            let dys = [T::ZERO - hx, T::ZERO - lx, hx, lx];
            let dxs = [T::ZERO - hy, hy, T::ZERO - ly, ly];
            for c in 0..4 {
                let (cy, cx) = corners[c];
                if cy >= 0 && cy < h && cx >= 0 && cx < w {
                    t.idx[c] = (cy * w + cx) as u32;
                    t.w[c] = wts[c];
                    t.dy[c] = dys[c];
                    t.dx[c] = dxs[c];
                }
            }
        }
    });
    taps
}

/// Taps per inner chunk: the chunk of the tap table (64 B per tap in f32) stays in L1 while a
/// block of channels reads it.
const TAP_CHUNK: usize = 256;
/// Channels per parallel task in the im2col / col2im passes.
const CHANNEL_BLOCK: usize = 8;

/// Bilinear im2col of one image: `col[c·K + k, p]`. Parallel over channel blocks; within a
/// block the tap table is walked in chunks, each chunk serving every channel of the block.
fn fill_columns<T: Real>(xb: &[T], taps: &[Tap<T>], col: &mut [T], geo: &Geometry) {
    let (kp, hw) = (geo.k() * geo.p(), geo.hw());
    let ch_per_dg = geo.cin / geo.dg();
    col.par_chunks_mut(CHANNEL_BLOCK * kp)
        .enumerate()
        .for_each(|(blk, cols)| {
            let c0 = blk * CHANNEL_BLOCK;
            for start in (0..kp).step_by(TAP_CHUNK) {
                let end = (start + TAP_CHUNK).min(kp);
                for (ci, colc) in cols.chunks_mut(kp).enumerate() {
                    let c = c0 + ci;
                    let plane = &xb[c * hw..(c + 1) * hw];
                    let t0 = (c / ch_per_dg) * kp;
                    for (v, tap) in colc[start..end].iter_mut().zip(&taps[t0 + start..t0 + end]) {
                        *v = tap.sample(plane);
                    }
                }
            }
        });
}

/// col2im of one image: `gx[c, ·] += Σ_{k,p} w · grad_col[c·K + k, p]` at the tap corners.
/// Every channel plane belongs to one task (no races).
fn scatter_columns<T: Real>(gxb: &mut [T], taps: &[Tap<T>], gcol: &[T], geo: &Geometry) {
    let (kp, hw) = (geo.k() * geo.p(), geo.hw());
    let ch_per_dg = geo.cin / geo.dg();
    gxb.par_chunks_mut(CHANNEL_BLOCK * hw)
        .enumerate()
        .for_each(|(blk, planes)| {
            let c0 = blk * CHANNEL_BLOCK;
            for start in (0..kp).step_by(TAP_CHUNK) {
                let end = (start + TAP_CHUNK).min(kp);
                for (ci, plane) in planes.chunks_mut(hw).enumerate() {
                    let c = c0 + ci;
                    let t0 = (c / ch_per_dg) * kp;
                    let gc = &gcol[c * kp + start..c * kp + end];
                    for (tap, &g) in taps[t0 + start..t0 + end].iter().zip(gc) {
                        for q in 0..4 {
                            plane[tap.idx[q] as usize] += tap.w[q] * g;
                        }
                    }
                }
            }
        });
}

/// Offset gradient of one image, `[dg·2K, P]`: for tap row q = g·K + k,
/// `∂L/∂Δy[q, p] = Σ_{c ∈ g} grad_col[c·K + k, p] · Σ_corners ∂w/∂y · x[c, corner]` (Δx alike).
/// Parallel over (q, pixel chunk); each chunk of the table serves all channels of the group.
fn offset_gradient<T: Real>(xb: &[T], taps: &[Tap<T>], gcol: &[T], goff: &mut [T], geo: &Geometry) {
    let (k, p, hw) = (geo.k(), geo.p(), geo.hw());
    let kp = k * p;
    let ch_per_dg = geo.cin / geo.dg();
    let chunks = p.div_ceil(TAP_CHUNK);
    let parts: Vec<(Vec<T>, Vec<T>)> = (0..geo.dg() * k * chunks)
        .into_par_iter()
        .map(|task| {
            let (q, ch) = (task / chunks, task % chunks);
            let (dgi, tap) = (q / k, q % k);
            let (start, end) = (ch * TAP_CHUNK, ((ch + 1) * TAP_CHUNK).min(p));
            let t = &taps[q * p + start..q * p + end];
            let mut gy = vec![T::ZERO; end - start];
            let mut gx = vec![T::ZERO; end - start];
            for c in dgi * ch_per_dg..(dgi + 1) * ch_per_dg {
                let plane = &xb[c * hw..(c + 1) * hw];
                let gc = &gcol[c * kp + tap * p + start..c * kp + tap * p + end];
                for (i, tp) in t.iter().enumerate() {
                    let v = [
                        plane[tp.idx[0] as usize],
                        plane[tp.idx[1] as usize],
                        plane[tp.idx[2] as usize],
                        plane[tp.idx[3] as usize],
                    ];
                    let sy = tp.dy[0] * v[0] + tp.dy[1] * v[1] + tp.dy[2] * v[2] + tp.dy[3] * v[3];
                    let sx = tp.dx[0] * v[0] + tp.dx[1] * v[1] + tp.dx[2] * v[2] + tp.dx[3] * v[3];
                    gy[i] += gc[i] * sy;
                    gx[i] += gc[i] * sx;
                }
            }
            (gy, gx)
        })
        .collect();
    for (task, (gy, gx)) in parts.into_iter().enumerate() {
        let (q, ch) = (task / chunks, task % chunks);
        let start = ch * TAP_CHUNK;
        goff[2 * q * p + start..2 * q * p + start + gy.len()].copy_from_slice(&gy);
        goff[(2 * q + 1) * p + start..(2 * q + 1) * p + start + gx.len()].copy_from_slice(&gx);
    }
}

fn forward_kernel<T: Real>(x: &[T], off: &[T], wt: &[T], geo: &Geometry) -> Vec<T> {
    let (k, p, hw) = (geo.k(), geo.p(), geo.hw());
    let (cin_g, cout_g) = (geo.cin_g(), geo.cout_g());
    let kc = cin_g * k;
    let off_per_img = geo.dg() * 2 * k * p;
    let mut out = vec![T::ZERO; geo.b * geo.cout * p];
    let mut col = vec![T::ZERO; geo.cin * k * p];
    for bi in 0..geo.b {
        let xb = &x[bi * geo.cin * hw..(bi + 1) * geo.cin * hw];
        let taps = build_taps(&off[bi * off_per_img..(bi + 1) * off_per_img], geo);
        fill_columns(xb, &taps, &mut col, geo);
        let ob = &mut out[bi * geo.cout * p..(bi + 1) * geo.cout * p];
        for g in 0..geo.cfg.groups {
            gemm_parallel(
                MatMut::row_major(&mut ob[g * cout_g * p..(g + 1) * cout_g * p], cout_g, p, p),
                false,
                MatRef::row_major(&wt[g * cout_g * kc..(g + 1) * cout_g * kc], cout_g, kc, kc),
                MatRef::row_major(&col[g * kc * p..(g + 1) * kc * p], kc, p, p),
            );
        }
    }
    out
}

/// Returns `[grad_x | grad_offset | grad_weight]`, flattened and concatenated.
fn backward_kernel<T: Real>(x: &[T], off: &[T], wt: &[T], gout: &[T], geo: &Geometry) -> Vec<T> {
    let (k, p, hw) = (geo.k(), geo.p(), geo.hw());
    let (cin_g, cout_g) = (geo.cin_g(), geo.cout_g());
    let kc = cin_g * k;
    let kp = k * p;
    let off_per_img = geo.dg() * 2 * kp;
    let nx = geo.b * geo.cin * hw;
    let noff = geo.b * off_per_img;
    let nw = geo.cout * kc;
    let mut all = vec![T::ZERO; nx + noff + nw];
    let (gx, rest) = all.split_at_mut(nx);
    let (goff, gw) = rest.split_at_mut(noff);
    let mut col = vec![T::ZERO; geo.cin * kp];
    for bi in 0..geo.b {
        let xb = &x[bi * geo.cin * hw..(bi + 1) * geo.cin * hw];
        let gob = &gout[bi * geo.cout * p..(bi + 1) * geo.cout * p];
        let taps = build_taps(&off[bi * off_per_img..(bi + 1) * off_per_img], geo);
        fill_columns(xb, &taps, &mut col, geo);
        // grad_weight_g += grad_out_g [cout_g, P] · col_gᵀ [P, kc]
        for g in 0..geo.cfg.groups {
            gemm_parallel(
                MatMut::row_major(
                    &mut gw[g * cout_g * kc..(g + 1) * cout_g * kc],
                    cout_g,
                    kc,
                    kc,
                ),
                true,
                MatRef::row_major(&gob[g * cout_g * p..(g + 1) * cout_g * p], cout_g, p, p),
                MatRef::row_major(&col[g * kc * p..(g + 1) * kc * p], kc, p, p).t(),
            );
        }
        // grad_col_g [kc, P] = weight_gᵀ [kc, cout_g] · grad_out_g [cout_g, P]; reuses `col`.
        for g in 0..geo.cfg.groups {
            gemm_parallel(
                MatMut::row_major(&mut col[g * kc * p..(g + 1) * kc * p], kc, p, p),
                false,
                MatRef::row_major(&wt[g * cout_g * kc..(g + 1) * cout_g * kc], cout_g, kc, kc).t(),
                MatRef::row_major(&gob[g * cout_g * p..(g + 1) * cout_g * p], cout_g, p, p),
            );
        }
        scatter_columns(
            &mut gx[bi * geo.cin * hw..(bi + 1) * geo.cin * hw],
            &taps,
            &col,
            geo,
        );
        offset_gradient(
            xb,
            &taps,
            &col,
            &mut goff[bi * off_per_img..(bi + 1) * off_per_img],
            geo,
        );
    }
    all
}

struct DeformConv2dOp {
    cfg: DeformConv2dConfig,
}

impl CustomOp3 for DeformConv2dOp {
    fn name(&self) -> &'static str {
        "deform-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let geo = Geometry::new(l1.shape(), l2.shape(), l3.shape(), self.cfg)?;
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(o), CpuStorage::F32(w)) => {
                CpuStorage::F32(forward_kernel(
                    contiguous_slice(x, l1, "x")?,
                    contiguous_slice(o, l2, "offset")?,
                    contiguous_slice(w, l3, "weight")?,
                    &geo,
                ))
            }
            (CpuStorage::F64(x), CpuStorage::F64(o), CpuStorage::F64(w)) => {
                CpuStorage::F64(forward_kernel(
                    contiguous_slice(x, l1, "x")?,
                    contiguous_slice(o, l2, "offset")?,
                    contiguous_slice(w, l3, "weight")?,
                    &geo,
                ))
            }
            _ => bail!(
                "deform_conv2d: x, offset and weight must all be f32 or all f64, got {:?}, {:?}, {:?}",
                s1.dtype(),
                s2.dtype(),
                s3.dtype()
            ),
        };
        Ok((out, geo.out_shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        offset: &Tensor,
        weight: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let geo = Geometry::new(x.shape(), offset.shape(), weight.shape(), self.cfg)?;
        let op = DeformConv2dBackwardOp {
            cfg: self.cfg,
            grad: grad.contiguous()?,
        };
        let all = x.apply_op3_no_bwd(offset, weight, &op)?;
        let (nx, noff) = (x.elem_count(), offset.elem_count());
        let gx = all.narrow(0, 0, nx)?.reshape(x.shape())?;
        let goff = all.narrow(0, nx, noff)?.reshape(offset.shape())?;
        let gw = all
            .narrow(0, nx + noff, weight.elem_count())?
            .reshape(weight.shape())?;
        debug_assert_eq!(
            all.elem_count(),
            nx + noff + geo.cout * geo.cin_g() * geo.k()
        );
        Ok((Some(gx), Some(goff), Some(gw)))
    }
}

/// Computes `[grad_x | grad_offset | grad_weight]` flattened, for the upstream gradient it
/// holds. Applied without backward (no second-order gradients).
struct DeformConv2dBackwardOp {
    cfg: DeformConv2dConfig,
    grad: Tensor,
}

impl CustomOp3 for DeformConv2dBackwardOp {
    fn name(&self) -> &'static str {
        "deform-conv2d-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let geo = Geometry::new(l1.shape(), l2.shape(), l3.shape(), self.cfg)?;
        if self.grad.shape() != &geo.out_shape() {
            bail!(
                "deform_conv2d backward: gradient {:?}, output {:?}",
                self.grad.shape(),
                geo.out_shape()
            );
        }
        let (gs, gl) = self.grad.storage_and_layout();
        let gs = match &*gs {
            Storage::Cpu(s) => s,
            _ => bail!("deform_conv2d backward: gradient is not on the CPU"),
        };
        let out = match (s1, s2, s3, gs) {
            (CpuStorage::F32(x), CpuStorage::F32(o), CpuStorage::F32(w), CpuStorage::F32(g)) => {
                CpuStorage::F32(backward_kernel(
                    contiguous_slice(x, l1, "x")?,
                    contiguous_slice(o, l2, "offset")?,
                    contiguous_slice(w, l3, "weight")?,
                    contiguous_slice(g, gl, "grad")?,
                    &geo,
                ))
            }
            (CpuStorage::F64(x), CpuStorage::F64(o), CpuStorage::F64(w), CpuStorage::F64(g)) => {
                CpuStorage::F64(backward_kernel(
                    contiguous_slice(x, l1, "x")?,
                    contiguous_slice(o, l2, "offset")?,
                    contiguous_slice(w, l3, "weight")?,
                    contiguous_slice(g, gl, "grad")?,
                    &geo,
                ))
            }
            _ => bail!("deform_conv2d backward: mixed dtypes"),
        };
        let n = l1.shape().elem_count() + l2.shape().elem_count() + l3.shape().elem_count();
        Ok((out, Shape::from(n)))
    }
}

/// Deformable convolution v1 (no mask, no bias): see the module docs for the exact semantics.
/// Gradients flow to `x`, `offset` and `weight`. CPU f32/f64 run the kernels, everything else
/// [`deform_conv2d_generic`].
pub fn deform_conv2d(
    x: &Tensor,
    offset: &Tensor,
    weight: &Tensor,
    cfg: &DeformConv2dConfig,
) -> Result<Tensor> {
    for (name, t) in [("x", x), ("offset", offset), ("weight", weight)] {
        if !t.dtype().is_float() {
            bail!("deform_conv2d: {name} is {:?}, not a float", t.dtype());
        }
    }
    if offset.dtype() != x.dtype() || weight.dtype() != x.dtype() {
        bail!(
            "deform_conv2d: x, offset and weight must be of one dtype (all f32 or all f64), got \
             {:?}, {:?}, {:?}",
            x.dtype(),
            offset.dtype(),
            weight.dtype()
        );
    }
    // Validate before building the graph, so shape errors name the arguments.
    Geometry::new(x.shape(), offset.shape(), weight.shape(), *cfg)?;
    if !crate::dispatch::use_kernels_all(&[x, offset, weight]) {
        return deform_conv2d_generic(x, offset, weight, cfg);
    }
    x.contiguous()?.apply_op3(
        &offset.contiguous()?,
        &weight.contiguous()?,
        DeformConv2dOp { cfg: *cfg },
    )
}

/// The device-generic [`deform_conv2d`], from candle ops: the sample coordinates of every
/// (deform group, tap, output pixel), their four bilinear corners as `gather`s from the flat
/// feature planes (each corner's weight zeroed where the corner or the sample lies outside, the
/// module docs' rule), the `[B, C·K, P]` columns, and one batched matmul per group. The corner
/// indices come from `floor` of the detached coordinates, so the offset's gradient is the
/// derivative of the bilinear weights, as in the kernel. Memory: about five column-sized
/// tensors (the kernel keeps one).
pub fn deform_conv2d_generic(
    x: &Tensor,
    offset: &Tensor,
    weight: &Tensor,
    cfg: &DeformConv2dConfig,
) -> Result<Tensor> {
    let g = Geometry::new(x.shape(), offset.shape(), weight.shape(), *cfg)?;
    let (b, dg, k, p) = (g.b, g.dg(), g.k(), g.p());
    let cpg = g.cin / dg; // channels per deform group
    let (dev, dt) = (x.device(), x.dtype());
    let (sh, sw) = g.cfg.stride;
    let (ph, pw) = g.cfg.padding;
    let (dh, dw) = g.cfg.dilation;
    // Undeformed sample positions of tap (i, j) at output (ho, wo): [K, Ho, 1] and [K, 1, Wo].
    let mut by = Vec::with_capacity(k * g.ho);
    let mut bx = Vec::with_capacity(k * g.wo);
    for i in 0..g.kh {
        for j in 0..g.kw {
            by.extend((0..g.ho).map(|o| (o * sh + i * dh) as f64 - ph as f64));
            bx.extend((0..g.wo).map(|o| (o * sw + j * dw) as f64 - pw as f64));
        }
    }
    let by = Tensor::from_vec(by, (k, g.ho, 1), dev)?.to_dtype(dt)?;
    let bx = Tensor::from_vec(bx, (k, 1, g.wo), dev)?.to_dtype(dt)?;
    let off = offset.reshape((b, dg, k, 2, g.ho, g.wo))?;
    let py = off.narrow(3, 0, 1)?.squeeze(3)?.broadcast_add(&by)?; // [B, dg, K, Ho, Wo]
    let px = off.narrow(3, 1, 1)?.squeeze(3)?.broadcast_add(&bx)?;
    let (hf, wf) = (g.h as f64, g.w as f64);
    let inside = |t: &Tensor, lo: f64, hi: f64| -> Result<Tensor> { t.gt(lo)?.mul(&t.lt(hi)?) };
    // The sample itself must lie in (−1, H) × (−1, W).
    let sample_in = inside(&py, -1.0, hf)?.mul(&inside(&px, -1.0, wf)?)?;
    let y0 = py.detach().floor()?;
    let x0 = px.detach().floor()?;
    let ly = (&py - &y0)?;
    let lx = (&px - &x0)?;
    let (hy, hx) = (ly.affine(-1.0, 1.0)?, lx.affine(-1.0, 1.0)?);
    let planes = x.reshape((b, dg, cpg, g.hw()))?;
    let mut cols: Option<Tensor> = None;
    for (cy, wy) in [(y0.clone(), &hy), ((&y0 + 1.0)?, &ly)] {
        for (cx, wx) in [(x0.clone(), &hx), ((&x0 + 1.0)?, &lx)] {
            // A corner is read only if it lies inside the plane.
            let ok = inside(&cy, -0.5, hf - 0.5)?
                .mul(&inside(&cx, -0.5, wf - 0.5)?)?
                .mul(&sample_in)?;
            let weight_c = wy.mul(wx)?.mul(&ok.to_dtype(dt)?)?; // [B, dg, K, Ho, Wo]
            let idx = (cy.clamp(0.0, hf - 1.0)? * wf)?
                .add(&cx.clamp(0.0, wf - 1.0)?)?
                .to_dtype(DType::U32)?
                .reshape((b, dg, 1, k * p))?
                .broadcast_as((b, dg, cpg, k * p))?
                .contiguous()?;
            let v = planes
                .gather(&idx, 3)?
                .reshape((b, dg, cpg, k, p))?
                .broadcast_mul(&weight_c.reshape((b, dg, 1, k, p))?)?;
            cols = Some(match cols {
                None => v,
                Some(c) => (c + v)?,
            });
        }
    }
    let groups = g.cfg.groups;
    let cols = cols
        .expect("four corners")
        .reshape((b, groups, g.cin_g() * k, p))?;
    let w = weight
        .reshape((1, groups, g.cout_g(), g.cin_g() * k))?
        .broadcast_as((b, groups, g.cout_g(), g.cin_g() * k))?
        .contiguous()?;
    match crate::autocast::half_for(&cols) {
        Some(half) => w
            .to_dtype(half)?
            .matmul(&cols.to_dtype(half)?)?
            .to_dtype(DType::F32)?
            .reshape((b, g.cout, g.ho, g.wo)),
        None => w.matmul(&cols)?.reshape((b, g.cout, g.ho, g.wo)),
    }
}
