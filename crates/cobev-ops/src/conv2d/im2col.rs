//! im2col / col2im for one image and a tile of output pixels.
//!
//! Layout of a column buffer for channels `c0..c1` and the output-pixel tile `t0..t0+len`
//! (pixels flattened row-major over the output map, so a tile may span several output rows):
//! row `r = ((c − c0)·kh + i)·kw + j`, column `t − t0`, rows `len` apart. Row `r` holds the input
//! value that kernel tap `(i, j)` of channel `c` sees from each output pixel of the tile, 0 where
//! the tap falls into the zero padding. These rows are exactly the K dimension of the GEMMs, so
//! a group's rows are contiguous and the weight `[O, C/g, kh, kw]` is the GEMM's row-major A.

use super::geom::Geom;
use super::scratch::Float;

/// For kernel column `j`: the output columns `ox` whose tap lands inside the input row
/// (`0 ≤ ox·sw + j·dw − pw < w`), as the half-open range `lo..hi` (clipped to the output width),
/// and the input column of `ox = 0` (possibly negative).
fn valid_cols(g: &Geom, j: usize) -> (usize, usize, isize) {
    let off = (j * g.dw) as isize - g.pw as isize;
    let sw = g.sw as isize;
    let lo = if off >= 0 { 0 } else { (-off + sw - 1) / sw };
    let hi = if g.w as isize - off <= 0 {
        0
    } else {
        (g.w as isize - off + sw - 1) / sw
    };
    let lo = (lo as usize).min(g.ow);
    let hi = (hi as usize).clamp(lo, g.ow);
    (lo, hi, off)
}

/// Walks the output rows of a tile: calls `f(oy, ox0, ox1, pos)` for each piece of output row
/// `oy` covering columns `ox0..ox1`, where `pos` is the piece's offset inside the tile.
#[inline]
fn for_row_pieces(g: &Geom, t0: usize, len: usize, mut f: impl FnMut(usize, usize, usize, usize)) {
    let end = t0 + len;
    let mut t = t0;
    while t < end {
        let (oy, ox0) = (t / g.ow, t % g.ow);
        let ox1 = g.ow.min(ox0 + (end - t));
        f(oy, ox0, ox1, t - t0);
        t += ox1 - ox0;
    }
}

/// Input row of output row `oy` under kernel row `i`, or `None` inside the padding.
#[inline]
fn input_row(g: &Geom, oy: usize, i: usize) -> Option<usize> {
    let iy = (oy * g.sh + i * g.dh) as isize - g.ph as isize;
    (iy >= 0 && (iy as usize) < g.h).then_some(iy as usize)
}

/// Fills `col` (`(c1 − c0)·kh·kw` rows of `len`) from `x_img` (one image, `C × H × W`).
pub(crate) fn im2col<T: Float>(
    g: &Geom,
    x_img: &[T],
    c0: usize,
    c1: usize,
    t0: usize,
    len: usize,
    col: &mut [T],
) {
    let cols: Vec<(usize, usize, isize)> = (0..g.kw).map(|j| valid_cols(g, j)).collect();
    let plane = g.h * g.w;
    let mut rows = col.chunks_exact_mut(len);
    for c in c0..c1 {
        let x_c = &x_img[c * plane..(c + 1) * plane];
        for i in 0..g.kh {
            for &(lo, hi, off) in &cols {
                let row = rows.next().expect("column buffer too small");
                for_row_pieces(g, t0, len, |oy, ox0, ox1, pos| {
                    let seg = &mut row[pos..pos + (ox1 - ox0)];
                    let Some(iy) = input_row(g, oy, i) else {
                        seg.fill(T::ZERO);
                        return;
                    };
                    let x_row = &x_c[iy * g.w..(iy + 1) * g.w];
                    let (a, b) = (lo.clamp(ox0, ox1), hi.clamp(ox0, ox1));
                    seg[..a - ox0].fill(T::ZERO);
                    seg[b - ox0..].fill(T::ZERO);
                    if a == b {
                        return;
                    }
                    let first = (a as isize * g.sw as isize + off) as usize;
                    let dst = &mut seg[a - ox0..b - ox0];
                    if g.sw == 1 {
                        dst.copy_from_slice(&x_row[first..first + dst.len()]);
                    } else {
                        for (k, d) in dst.iter_mut().enumerate() {
                            *d = x_row[first + k * g.sw];
                        }
                    }
                });
            }
        }
    }
}

/// The adjoint of [`im2col`]: adds every entry of `col` into the input pixel it was read from.
/// `dx_img` holds channels `c0..c1` only (`(c1 − c0) × H × W`).
pub(crate) fn col2im_add<T: Float>(
    g: &Geom,
    col: &[T],
    c0: usize,
    c1: usize,
    t0: usize,
    len: usize,
    dx_img: &mut [T],
) {
    let cols: Vec<(usize, usize, isize)> = (0..g.kw).map(|j| valid_cols(g, j)).collect();
    let plane = g.h * g.w;
    let mut rows = col.chunks_exact(len);
    for c in 0..c1 - c0 {
        let dx_c = &mut dx_img[c * plane..(c + 1) * plane];
        for i in 0..g.kh {
            for &(lo, hi, off) in &cols {
                let row = rows.next().expect("column buffer too small");
                for_row_pieces(g, t0, len, |oy, ox0, ox1, pos| {
                    let Some(iy) = input_row(g, oy, i) else {
                        return;
                    };
                    let (a, b) = (lo.clamp(ox0, ox1), hi.clamp(ox0, ox1));
                    if a == b {
                        return;
                    }
                    let src = &row[pos + a - ox0..pos + b - ox0];
                    let first = (a as isize * g.sw as isize + off) as usize;
                    let dx_row = &mut dx_c[iy * g.w..(iy + 1) * g.w];
                    if g.sw == 1 {
                        for (d, &s) in dx_row[first..first + src.len()].iter_mut().zip(src) {
                            *d += s;
                        }
                    } else {
                        for (k, &s) in src.iter().enumerate() {
                            dx_row[first + k * g.sw] += s;
                        }
                    }
                });
            }
        }
    }
}
