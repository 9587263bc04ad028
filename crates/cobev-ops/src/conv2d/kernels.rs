//! The three convolution kernels on contiguous NCHW slices: forward, gradient of the input,
//! gradient of the weight. Each is im2col (or, for pointwise convs, the input itself) + GEMM,
//! with the GEMM calls single-threaded and rayon parallelism over independent pieces of work:
//!
//! - forward: over (image, output-pixel tile). A tile's im2col buffer (all input channels × the
//!   tile) feeds one GEMM per group, `Y_g[:, tile] = W_g · col_g`, written straight into the
//!   output. Tiles write disjoint column ranges, so no synchronisation.
//! - grad-input: over (image, group, block of input channels). The block's rows of
//!   `W_gᵀ · dY_g[:, tile]` are exactly the column-buffer rows of those channels, so col2im
//!   scatters only into the block's own channels of `dX`: disjoint writes, no atomics, no
//!   per-thread copies of `dX`. (Parallelising over output tiles instead would make neighbouring
//!   tiles' halos collide.)
//! - grad-weight: over contiguous runs of (image, tile), each accumulating `dY_g · col_gᵀ` into
//!   a private `dW`; the few private copies are summed at the end.
//!
//! Grouped convolutions are G GEMMs per tile on slices of the same column buffer (not G
//! separate convolutions), so a 4-group conv costs what its FLOPs say.

pub(crate) use super::geom::Geom;
use super::im2col::{col2im_add, im2col};
use super::scratch::Float;
use crate::kernel::DisjointWrites;
use crate::matmul::{gemm, MatMut, MatRef};
use rayon::prelude::*;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Output pixels per tile of each pass, chosen by measurement (`cobev bench --passes
/// --tile-px N`, docs/performance.md): single-threaded on the R50 shapes, 256-pixel tiles were
/// best for the forward and grad-weight (the column tile, `C·kh·kw × 256`, stays within the
/// 2 MiB L2 for up to 512 channels, and for grad-weight the dW block is revisited per tile
/// anyway), while grad-input preferred 1024 (its GEMM re-packs the weight block per tile, and
/// the dilated ASPP convs' scattered col2im ran 1.3–1.7× faster than with 128–256). Pointwise
/// convs (no im2col) prefer longer tiles too.
const FWD_TILE: usize = 256;
const DGRAD_TILE: usize = 1024;
const WGRAD_TILE: usize = 256;
const POINTWISE_TILE: usize = 1024;
/// Upper bound of one column buffer, so a huge `C·kh·kw` can't blow the memory.
const MAX_COL_BYTES: usize = 16 << 20;

/// Forced tile length in output pixels (0: automatic); see [`set_tile_pixels_override`].
static TILE_OVERRIDE: AtomicUsize = AtomicUsize::new(0);

/// Forces every tile to `pixels` output pixels (0 restores the automatic choice). For tests
/// (tiny tiles make every tile boundary cross output rows) and tuning. Results don't depend on
/// it beyond float rounding.
pub fn set_tile_pixels_override(pixels: usize) {
    TILE_OVERRIDE.store(pixels, Ordering::Relaxed);
}

/// Output pixels per tile: `target`, shrunk (to a multiple of 16, at least 16) if a column
/// buffer of `rows` rows would exceed [`MAX_COL_BYTES`], at most the whole map.
fn tile_len<T>(target: usize, rows: usize, pixels: usize) -> usize {
    let forced = TILE_OVERRIDE.load(Ordering::Relaxed);
    let t = if forced > 0 {
        forced
    } else {
        let cap = MAX_COL_BYTES / (rows.max(1) * std::mem::size_of::<T>());
        target.min(cap / 16 * 16).max(16)
    };
    t.min(pixels).max(1)
}

/// `(t0, len)` of tile `t` of `tile` pixels over `pixels`.
fn tile_range(t: usize, tile: usize, pixels: usize) -> (usize, usize) {
    let t0 = t * tile;
    (t0, tile.min(pixels - t0))
}

/// `y = conv(x, w) (+ bias)`, `[n, o, oh, ow]`.
pub(crate) fn forward<T: Float>(
    g: &Geom,
    x: &[T],
    w: &[T],
    bias: Option<&[T]>,
) -> candle_core::Result<Vec<T>> {
    let (p, kg, og, cg) = (g.out_pixels(), g.kg(), g.og(), g.cg());
    let img = g.c * g.in_pixels();
    let mut y = crate::alloc::filled(g.n * g.o * p, T::ZERO)?;
    if y.is_empty() {
        return Ok(y);
    }
    let target = if g.pointwise() {
        POINTWISE_TILE
    } else {
        FWD_TILE
    };
    let tile = tile_len::<T>(target, g.c * g.kh * g.kw, p);
    let ntiles = p.div_ceil(tile);
    let y_ptr = DisjointWrites(y.as_mut_ptr());
    let col_len = if g.pointwise() {
        0
    } else {
        g.c * g.kh * g.kw * tile
    };
    (0..g.n * ntiles).into_par_iter().for_each(|item| {
        T::with_scratch(col_len, |col| {
            let (n, (t0, len)) = (item / ntiles, tile_range(item % ntiles, tile, p));
            let x_img = &x[n * img..(n + 1) * img];
            let col = &mut col[..col_len / tile * len];
            if !g.pointwise() {
                im2col(g, x_img, 0, g.c, t0, len, col);
            }
            for gi in 0..g.groups {
                let a = MatRef::row_major(&w[gi * og * kg..(gi + 1) * og * kg], og, kg, kg);
                let b = if g.pointwise() {
                    MatRef::new(&x_img[gi * cg * p + t0..], cg, len, p, 1)
                } else {
                    MatRef::row_major(&col[gi * kg * len..(gi + 1) * kg * len], kg, len, len)
                };
                // SAFETY: item (n, tile) is the only writer of columns t0..t0+len of image n's
                // output rows, and `y` outlives the parallel loop.
                let y0 = unsafe { y_ptr.get().add((n * g.o + gi * og) * p + t0) };
                if let Some(bias) = bias {
                    for r in 0..og {
                        // SAFETY: as above, one row of this item's columns.
                        let row = unsafe { std::slice::from_raw_parts_mut(y0.add(r * p), len) };
                        row.fill(bias[gi * og + r]);
                    }
                }
                // SAFETY: as above.
                let c = unsafe { MatMut::from_raw(y0, og, len, p, 1) };
                gemm(c, bias.is_some(), a, b);
            }
        })
    });
    Ok(y)
}

/// Input channels per grad-input work item: a divisor of `c/groups`, small enough to give each
/// core about 2 items (load balance on a busy machine), but with at least ~256 GEMM rows
/// (`block · kh · kw`) where the group allows, since every block re-reads the whole `dY`.
fn channel_block(cg: usize, taps: usize, other_items: usize) -> usize {
    let want_blocks = (2 * rayon::current_num_threads()).div_ceil(other_items.max(1));
    let max_cb = cg
        .div_ceil(want_blocks.max(1))
        .max(256usize.div_ceil(taps))
        .clamp(1, cg.max(1));
    (1..=max_cb)
        .rev()
        .find(|&d| cg.is_multiple_of(d))
        .unwrap_or(1)
}

/// `dx = ∂(Σ y·dy)/∂x`, `[n, c, h, w]`; `dy` is `[n, o, oh, ow]`.
pub(crate) fn grad_input<T: Float>(g: &Geom, dy: &[T], w: &[T]) -> candle_core::Result<Vec<T>> {
    let (p, kg, og, cg) = (g.out_pixels(), g.kg(), g.og(), g.cg());
    let (plane, taps) = (g.in_pixels(), g.kh * g.kw);
    let mut dx = crate::alloc::filled(g.n * g.c * plane, T::ZERO)?;
    if dx.is_empty() {
        return Ok(dx);
    }
    if g.pointwise() {
        pointwise_grad_input(g, dy, w, &mut dx);
        return Ok(dx);
    }
    let cb = channel_block(cg, taps, g.n * g.groups);
    let bpg = cg / cb;
    let m = cb * taps;
    let tile = tile_len::<T>(DGRAD_TILE, m, p);
    dx.par_chunks_mut(cb * plane)
        .enumerate()
        .for_each(|(item, dx_blk)| {
            // Blocks never straddle a group (cb divides c/groups), groups never an image.
            let (n, gi, cl0) = (
                item / (g.groups * bpg),
                (item / bpg) % g.groups,
                item % bpg * cb,
            );
            // Rows cl0·taps.. of W_gᵀ (kg × og): the taps of this block's channels.
            let wt = MatRef::new(&w[gi * og * kg + cl0 * taps..], m, og, 1, kg);
            let dy_g = &dy[(n * g.o + gi * og) * p..(n * g.o + (gi + 1) * og) * p];
            let c0 = gi * cg + cl0;
            T::with_scratch(m * tile, |dcol| {
                for t in 0..p.div_ceil(tile) {
                    let (t0, len) = tile_range(t, tile, p);
                    let dcol = &mut dcol[..m * len];
                    gemm(
                        MatMut::row_major(dcol, m, len, len),
                        false,
                        wt,
                        MatRef::new(&dy_g[t0..], og, len, p, 1),
                    );
                    col2im_add(g, dcol, c0, c0 + cb, t0, len, dx_blk);
                }
            });
        });
    Ok(dx)
}

/// Grad-input of a pointwise conv: `dX_g[:, tile] = W_gᵀ · dY_g[:, tile]` straight into `dx`,
/// parallel over (image, tile) like the forward (no col2im, so tiles never overlap).
fn pointwise_grad_input<T: Float>(g: &Geom, dy: &[T], w: &[T], dx: &mut [T]) {
    let (p, og, cg) = (g.out_pixels(), g.og(), g.cg());
    let tile = tile_len::<T>(POINTWISE_TILE, g.o, p);
    let ntiles = p.div_ceil(tile);
    let dx_ptr = DisjointWrites(dx.as_mut_ptr());
    (0..g.n * ntiles).into_par_iter().for_each(|item| {
        let (n, (t0, len)) = (item / ntiles, tile_range(item % ntiles, tile, p));
        for gi in 0..g.groups {
            let wt = MatRef::row_major(&w[gi * og * cg..(gi + 1) * og * cg], og, cg, cg).t();
            let dy_t = MatRef::new(&dy[(n * g.o + gi * og) * p + t0..], og, len, p, 1);
            // SAFETY: item (n, tile) is the only writer of columns t0..t0+len of image n's
            // rows of `dx`, which outlives the parallel loop.
            let c = unsafe {
                MatMut::from_raw(
                    dx_ptr.get().add((n * g.c + gi * cg) * p + t0),
                    cg,
                    len,
                    p,
                    1,
                )
            };
            gemm(c, false, wt, dy_t);
        }
    });
}

/// `dw = ∂(Σ y·dy)/∂w`, `[o, c/groups, kh, kw]`.
pub(crate) fn grad_weight<T: Float>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
    let (p, kg, og, cg) = (g.out_pixels(), g.kg(), g.og(), g.cg());
    let img = g.c * g.in_pixels();
    let wlen = g.o * kg;
    let tile = tile_len::<T>(WGRAD_TILE, g.c * g.kh * g.kw, p);
    let ntiles = p.div_ceil(tile);
    let items = g.n * ntiles;
    if items == 0 || wlen == 0 {
        return vec![T::ZERO; wlen];
    }
    // Private dW copies: two per core for load balance, fewer when dW is large.
    let max_copies = ((64 << 20) / (wlen * std::mem::size_of::<T>())).max(1);
    let chunks = items
        .min(2 * rayon::current_num_threads())
        .min(max_copies)
        .max(1);
    let mut partials: Vec<Vec<T>> = (0..chunks)
        .into_par_iter()
        .map(|ch| {
            let mut dw = vec![T::ZERO; wlen];
            let rows = if g.pointwise() { 0 } else { g.c * g.kh * g.kw };
            T::with_scratch(rows * tile, |col| {
                for item in items * ch / chunks..items * (ch + 1) / chunks {
                    let (n, (t0, len)) = (item / ntiles, tile_range(item % ntiles, tile, p));
                    let x_img = &x[n * img..(n + 1) * img];
                    if !g.pointwise() {
                        im2col(g, x_img, 0, g.c, t0, len, &mut col[..rows * len]);
                    }
                    for gi in 0..g.groups {
                        let colt = if g.pointwise() {
                            MatRef::new(&x_img[gi * cg * p + t0..], cg, len, p, 1).t()
                        } else {
                            MatRef::row_major(
                                &col[gi * kg * len..(gi + 1) * kg * len],
                                kg,
                                len,
                                len,
                            )
                            .t()
                        };
                        gemm(
                            MatMut::row_major(
                                &mut dw[gi * og * kg..(gi + 1) * og * kg],
                                og,
                                kg,
                                kg,
                            ),
                            true,
                            MatRef::new(&dy[(n * g.o + gi * og) * p + t0..], og, len, p, 1),
                            colt,
                        );
                    }
                }
            });
            dw
        })
        .collect();
    let mut dw = partials.pop().expect("at least one chunk");
    for part in &partials {
        dw.par_chunks_mut(1 << 14)
            .zip(part.par_chunks(1 << 14))
            .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, &s)| *d += s));
    }
    dw
}
