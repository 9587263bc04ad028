//! Side-by-side timing of stock candle's convolutions against this module's, on the conv
//! shapes of the DAIR-V2X-I ResNet-50 configuration at 864×1536.
//! Used by `cobev bench`; the figures go to docs/performance.md. Nothing here asserts a time.
//!
//! Each repetition runs candle and the fast op back to back on the same tensors (fwd, then
//! fwd+bwd), so a load spike on the shared machine hits both; the report gives medians and
//! minima over the repetitions and the ratio of the medians.

use super::{conv2d_with, conv_transpose2d_with, Conv2dParams, ConvBackend, ConvTranspose2dParams};
use candle_core::{DType, Device, Result, Tensor, Var};
use std::time::Instant;

/// Convolution (`Conv`) or transposed convolution (`Transpose`, SECONDFPN's upsamplers).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvKind {
    Conv,
    Transpose,
}

/// One benchmarked layer shape (batch 1) and how often it occurs in the network.
#[derive(Debug, Clone)]
pub struct ConvShape {
    pub name: String,
    pub kind: ConvKind,
    pub c_in: usize,
    pub c_out: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
    pub stride: usize,
    pub padding: usize,
    pub dilation: usize,
    pub groups: usize,
    /// Number of layers of this shape in the network.
    pub count: usize,
}

impl ConvShape {
    #[allow(clippy::too_many_arguments)]
    fn conv(
        name: &str,
        c_in: usize,
        c_out: usize,
        hw: (usize, usize),
        k: usize,
        stride: usize,
        padding: usize,
        dilation: usize,
        groups: usize,
        count: usize,
    ) -> Self {
        ConvShape {
            name: name.to_string(),
            kind: ConvKind::Conv,
            c_in,
            c_out,
            h: hw.0,
            w: hw.1,
            k,
            stride,
            padding,
            dilation,
            groups,
            count,
        }
    }

    fn up(
        name: &str,
        c_in: usize,
        c_out: usize,
        hw: (usize, usize),
        s: usize,
        count: usize,
    ) -> Self {
        ConvShape {
            kind: ConvKind::Transpose,
            ..Self::conv(name, c_in, c_out, hw, s, s, 0, 1, 1, count)
        }
    }

    /// Output spatial size.
    pub fn out_hw(&self) -> (usize, usize) {
        match self.kind {
            ConvKind::Conv => {
                let span = self.dilation * (self.k - 1) + 1;
                let f = |n: usize| (n + 2 * self.padding - span) / self.stride + 1;
                (f(self.h), f(self.w))
            }
            ConvKind::Transpose => (self.h * self.stride, self.w * self.stride),
        }
    }

    /// Multiply-adds ×2 of one forward pass; the backward costs twice that (dx and dw).
    pub fn fwd_flops(&self) -> f64 {
        let (oh, ow) = self.out_hw();
        let macs = match self.kind {
            ConvKind::Conv => self.c_out * oh * ow * (self.c_in / self.groups) * self.k * self.k,
            ConvKind::Transpose => self.c_in * self.h * self.w * self.c_out * self.k * self.k,
        };
        2.0 * macs as f64
    }

    /// A short description, e.g. `3x3 s2 d6 g4 256→256 @54x96`.
    pub fn describe(&self) -> String {
        let mut s = format!("{}x{}", self.k, self.k);
        if self.kind == ConvKind::Transpose {
            s = format!("up{s}");
        }
        if self.stride > 1 {
            s += &format!(" s{}", self.stride);
        }
        if self.dilation > 1 {
            s += &format!(" d{}", self.dilation);
        }
        if self.groups > 1 {
            s += &format!(" g{}", self.groups);
        }
        format!("{s} {}→{} @{}x{}", self.c_in, self.c_out, self.h, self.w)
    }
}

/// Every conv shape of the DAIR-V2X-I R50 model at an 864×1536 input with a 128×128 BEV grid:
/// ResNet-50, image SECONDFPN, DepthHeightNet (both branches), BEV
/// ResNet-18×160, BEV SECONDFPN, CenterHead. The DCN's grouped GEMM is represented by the
/// plain grouped conv of the same shape; the SE 1×1 convs on 1×1 maps and the Conv3d volume
/// layers are left out (negligible / not conv2d-shaped).
pub fn dair_r50_shapes() -> Vec<ConvShape> {
    let c = ConvShape::conv;
    let u = ConvShape::up;
    let (s4, s8, s16, s32) = ((216, 384), (108, 192), (54, 96), (27, 48));
    vec![
        c("r50.stem", 3, 64, (864, 1536), 7, 2, 3, 1, 1, 1),
        c("r50.l1.1x1a", 64, 64, s4, 1, 1, 0, 1, 1, 1),
        c("r50.l1.1x1a'", 256, 64, s4, 1, 1, 0, 1, 1, 2),
        c("r50.l1.3x3", 64, 64, s4, 3, 1, 1, 1, 1, 3),
        c("r50.l1.1x1b+ds", 64, 256, s4, 1, 1, 0, 1, 1, 4),
        c("r50.l2.1x1a0", 256, 128, s4, 1, 1, 0, 1, 1, 1),
        c("r50.l2.3x3s2", 128, 128, s4, 3, 2, 1, 1, 1, 1),
        c("r50.l2.ds", 256, 512, s4, 1, 2, 0, 1, 1, 1),
        c("r50.l2.1x1b", 128, 512, s8, 1, 1, 0, 1, 1, 4),
        c("r50.l2.1x1a", 512, 128, s8, 1, 1, 0, 1, 1, 3),
        c("r50.l2.3x3", 128, 128, s8, 3, 1, 1, 1, 1, 3),
        c("r50.l3.1x1a0", 512, 256, s8, 1, 1, 0, 1, 1, 1),
        c("r50.l3.3x3s2", 256, 256, s8, 3, 2, 1, 1, 1, 1),
        c("r50.l3.ds", 512, 1024, s8, 1, 2, 0, 1, 1, 1),
        c("r50.l3.1x1b", 256, 1024, s16, 1, 1, 0, 1, 1, 6),
        c("r50.l3.1x1a", 1024, 256, s16, 1, 1, 0, 1, 1, 5),
        c("r50.l3.3x3", 256, 256, s16, 3, 1, 1, 1, 1, 5),
        c("r50.l4.1x1a0", 1024, 512, s16, 1, 1, 0, 1, 1, 1),
        c("r50.l4.3x3s2", 512, 512, s16, 3, 2, 1, 1, 1, 1),
        c("r50.l4.ds", 1024, 2048, s16, 1, 2, 0, 1, 1, 1),
        c("r50.l4.1x1b", 512, 2048, s32, 1, 1, 0, 1, 1, 3),
        c("r50.l4.1x1a", 2048, 512, s32, 1, 1, 0, 1, 1, 2),
        c("r50.l4.3x3", 512, 512, s32, 3, 1, 1, 1, 1, 2),
        c("fpn.down4", 256, 128, s4, 4, 4, 0, 1, 1, 1),
        c("fpn.down2", 512, 128, s8, 2, 2, 0, 1, 1, 1),
        u("fpn.up1", 1024, 128, s16, 1, 1),
        u("fpn.up2", 2048, 128, s32, 2, 1),
        c("dhn.reduce+blocks", 512, 512, s16, 3, 1, 1, 1, 1, 13),
        c("dhn.context", 512, 80, s16, 1, 1, 0, 1, 1, 1),
        c("dhn.aspp1x1", 512, 512, s16, 1, 1, 0, 1, 1, 2),
        c("dhn.aspp.d6", 512, 512, s16, 3, 1, 6, 6, 1, 2),
        c("dhn.aspp.d12", 512, 512, s16, 3, 1, 12, 12, 1, 2),
        c("dhn.aspp.d18", 512, 512, s16, 3, 1, 18, 18, 1, 2),
        c("dhn.aspp.out", 2560, 512, s16, 1, 1, 0, 1, 1, 2),
        c("dhn.dcn.offset", 512, 18, s16, 3, 1, 1, 1, 1, 2),
        c("dhn.dcn(g4 gemm)", 512, 512, s16, 3, 1, 1, 1, 4, 2),
        c("dhn.depth", 512, 240, s16, 1, 1, 0, 1, 1, 1),
        c("dhn.height", 512, 90, s16, 1, 1, 0, 1, 1, 1),
        c("bev.stem", 80, 160, (128, 128), 7, 2, 3, 1, 1, 1),
        c("bev.l1", 160, 160, (64, 64), 3, 1, 1, 1, 1, 4),
        c("bev.l2.3x3s2", 160, 320, (64, 64), 3, 2, 1, 1, 1, 1),
        c("bev.l2.ds", 160, 320, (64, 64), 1, 2, 0, 1, 1, 1),
        c("bev.l2.3x3", 320, 320, (32, 32), 3, 1, 1, 1, 1, 3),
        c("bev.l3.3x3s2", 320, 640, (32, 32), 3, 2, 1, 1, 1, 1),
        c("bev.l3.ds", 320, 640, (32, 32), 1, 2, 0, 1, 1, 1),
        c("bev.l3.3x3", 640, 640, (16, 16), 3, 1, 1, 1, 1, 3),
        u("bevfpn.up1", 80, 64, (128, 128), 1, 1),
        u("bevfpn.up2", 160, 64, (64, 64), 2, 1),
        u("bevfpn.up4", 320, 64, (32, 32), 4, 1),
        u("bevfpn.up8", 640, 64, (16, 16), 8, 1),
        c("head.shared", 256, 64, (128, 128), 3, 1, 1, 1, 1, 1),
        c("head.task3x3", 64, 64, (128, 128), 3, 1, 1, 1, 1, 36),
        c("head.out", 64, 2, (128, 128), 3, 1, 1, 1, 1, 36),
    ]
}

/// Timings of one shape: `[candle, fast]`, each over the repetitions, in seconds.
#[derive(Debug, Clone)]
pub struct ShapeTiming {
    pub shape: ConvShape,
    pub fwd: [Vec<f64>; 2],
    pub fwd_bwd: [Vec<f64>; 2],
}

/// Median of a sample.
pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => 0.5 * (s[n / 2 - 1] + s[n / 2]),
    }
}

/// Minimum of a sample.
pub fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

fn seeded(shape: &[usize], seed: u64) -> Result<Tensor> {
    crate::gradcheck::seeded_uniform(shape, -1.0, 1.0, seed, &Device::Cpu)?.to_dtype(DType::F32)
}

/// Runs one forward (`with_bwd = false`) or forward + backward of both operands.
fn run_once(s: &ConvShape, b: ConvBackend, x: &Var, w: &Var, with_bwd: bool) -> Result<f64> {
    let t = Instant::now();
    let (xt, wt) = if with_bwd {
        (x.as_tensor().clone(), w.as_tensor().clone())
    } else {
        (x.as_tensor().detach(), w.as_tensor().detach())
    };
    let y = match s.kind {
        ConvKind::Conv => {
            let p = Conv2dParams::new(s.padding, s.stride, s.dilation, s.groups);
            conv2d_with(b, &xt, &wt, None, &p)?
        }
        ConvKind::Transpose => {
            let p = ConvTranspose2dParams::new(0, 0, s.stride, 1);
            conv_transpose2d_with(b, &xt, &wt, None, &p)?
        }
    };
    if with_bwd {
        let g = y.sum_all()?.backward()?;
        // Touch the gradients so nothing is left lazily undone.
        for v in [x, w] {
            if g.get(v.as_tensor()).is_none() {
                candle_core::bail!("bench: missing gradient for {}", s.name);
            }
        }
    } else {
        // Forces nothing: candle is eager; the output exists once conv returns.
        drop(y);
    }
    Ok(t.elapsed().as_secs_f64())
}

/// Times `shape` `reps` times (after one warm-up each) with candle and the fast op interleaved.
pub fn time_shape(shape: &ConvShape, reps: usize) -> Result<ShapeTiming> {
    let (xs, ws) = match shape.kind {
        ConvKind::Conv => (
            [1, shape.c_in, shape.h, shape.w],
            [shape.c_out, shape.c_in / shape.groups, shape.k, shape.k],
        ),
        ConvKind::Transpose => (
            [1, shape.c_in, shape.h, shape.w],
            [shape.c_in, shape.c_out, shape.k, shape.k],
        ),
    };
    let x = Var::from_tensor(&seeded(&xs, 1)?)?;
    let w = Var::from_tensor(&(seeded(&ws, 2)? * 0.05)?)?;
    let backends = [ConvBackend::Candle, ConvBackend::Fast];
    for &b in &backends {
        run_once(shape, b, &x, &w, false)?;
        run_once(shape, b, &x, &w, true)?;
    }
    let mut fwd = [Vec::new(), Vec::new()];
    let mut fwd_bwd = [Vec::new(), Vec::new()];
    for _ in 0..reps {
        for (i, &b) in backends.iter().enumerate() {
            fwd[i].push(run_once(shape, b, &x, &w, false)?);
        }
        for (i, &b) in backends.iter().enumerate() {
            fwd_bwd[i].push(run_once(shape, b, &x, &w, true)?);
        }
    }
    Ok(ShapeTiming {
        shape: shape.clone(),
        fwd,
        fwd_bwd,
    })
}

/// Markdown table of the timings: per shape ms (median, min in brackets), fast GFLOP/s and the
/// speed-up (candle median / fast median), then the count-weighted totals.
pub fn format_table(rows: &[ShapeTiming]) -> String {
    let mut out = String::from(
        "| layer | shape | n | GFLOP fwd | candle fwd ms | fast fwd ms | fast GFLOP/s | speed-up | candle fwd+bwd ms | fast fwd+bwd ms | fast GFLOP/s | speed-up |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let ms = |v: &[f64]| format!("{:.1} ({:.1})", 1e3 * median(v), 1e3 * min(v));
    let (mut tot_flops, mut tot) = (0.0, [0.0f64; 4]);
    for r in rows {
        let f = r.shape.fwd_flops();
        let n = r.shape.count as f64;
        let m = [
            median(&r.fwd[0]),
            median(&r.fwd[1]),
            median(&r.fwd_bwd[0]),
            median(&r.fwd_bwd[1]),
        ];
        out += &format!(
            "| {} | {} | {} | {:.2} | {} | {} | {:.0} | {:.1}× | {} | {} | {:.0} | {:.1}× |\n",
            r.shape.name,
            r.shape.describe(),
            r.shape.count,
            f * 1e-9,
            ms(&r.fwd[0]),
            ms(&r.fwd[1]),
            f / m[1] * 1e-9,
            m[0] / m[1],
            ms(&r.fwd_bwd[0]),
            ms(&r.fwd_bwd[1]),
            3.0 * f / m[3] * 1e-9,
            m[2] / m[3],
        );
        tot_flops += n * f;
        for k in 0..4 {
            tot[k] += n * m[k];
        }
    }
    out += &format!(
        "| **all layers × count** | | | {:.1} | {:.0} | {:.0} | {:.0} | {:.1}× | {:.0} | {:.0} | {:.0} | {:.1}× |\n",
        tot_flops * 1e-9,
        1e3 * tot[0],
        1e3 * tot[1],
        tot_flops / tot[1] * 1e-9,
        tot[0] / tot[1],
        1e3 * tot[2],
        1e3 * tot[3],
        3.0 * tot_flops / tot[3] * 1e-9,
        tot[2] / tot[3],
    );
    out
}

/// Seconds of each pass of the fast op alone — `[forward, grad-input, grad-weight]`, minimum
/// over `reps` — on f32 tensors of the shape (conv shapes only). Says where fwd+bwd time goes.
pub fn time_passes(s: &ConvShape, reps: usize) -> Result<[f64; 3]> {
    use super::kernels;
    if s.kind != ConvKind::Conv {
        candle_core::bail!("time_passes: {} is not a conv", s.name);
    }
    let p = Conv2dParams::new(s.padding, s.stride, s.dilation, s.groups);
    let ws = [s.c_out, s.c_in / s.groups, s.k, s.k];
    let g = p.geom(&[1, s.c_in, s.h, s.w], &ws)?;
    let x: Vec<f32> = seeded(&[1, s.c_in, s.h, s.w], 1)?
        .flatten_all()?
        .to_vec1()?;
    let w: Vec<f32> = seeded(&ws, 2)?.flatten_all()?.to_vec1()?;
    let dy: Vec<f32> = seeded(&[1, s.c_out, g.oh, g.ow], 3)?
        .flatten_all()?
        .to_vec1()?;
    let mut best = [f64::INFINITY; 3];
    for _ in 0..reps + 1 {
        let t = Instant::now();
        let _ = std::hint::black_box(kernels::forward(&g, &x, &w, None));
        best[0] = best[0].min(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let _ = std::hint::black_box(kernels::grad_input(&g, &dy, &w));
        best[1] = best[1].min(t.elapsed().as_secs_f64());
        let t = Instant::now();
        std::hint::black_box(kernels::grad_weight(&g, &x, &dy));
        best[2] = best[2].min(t.elapsed().as_secs_f64());
    }
    Ok(best)
}

#[cfg(test)]
mod tests {

    #[test]
    fn median_of_even_and_odd_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
    }

    use super::*;

    #[test]
    fn shapes_are_valid_and_flops_match_known_layers() {
        for s in dair_r50_shapes() {
            let (oh, ow) = s.out_hw();
            assert!(oh > 0 && ow > 0, "{}", s.name);
            assert_eq!(s.c_in % s.groups, 0, "{}", s.name);
        }
        // 3x3 256→256 on 54x96: 2·256·256·9·5184 = 6.115 GFLOP.
        let s = ConvShape::conv("x", 256, 256, (54, 96), 3, 1, 1, 1, 1, 1);
        assert!((s.fwd_flops() - 6.115295232e9).abs() < 1.0);
        assert_eq!(s.describe(), "3x3 256→256 @54x96");
        let u = ConvShape::up("u", 2048, 128, (27, 48), 2, 1);
        assert_eq!(u.out_hw(), (54, 96));
        assert_eq!(median(&[3.0, 1.0, 2.0, 10.0]), 2.5);
    }

    #[test]
    fn timing_runs_both_backends() {
        let s = ConvShape::conv("tiny", 4, 4, (9, 10), 3, 2, 1, 1, 1, 1);
        let t = time_shape(&s, 2).unwrap();
        assert_eq!(t.fwd[0].len(), 2);
        assert_eq!(t.fwd_bwd[1].len(), 2);
        let table = format_table(&[t]);
        assert!(table.contains("tiny") && table.contains("all layers"));
    }
}
