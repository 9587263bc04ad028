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

use super::gemm::{gemm, Float, MatMut, MatRef};
use super::im2col::{col2im_add, im2col};
use rayon::prelude::*;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;

/// Shapes and hyper-parameters of one 2-D convolution, input `[n, c, h, w]`, weight
/// `[o, c/groups, kh, kw]`, output `[n, o, oh, ow]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Geom {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub pw: usize,
    pub dh: usize,
    pub dw: usize,
    pub groups: usize,
    pub oh: usize,
    pub ow: usize,
}

impl Geom {
    fn cg(&self) -> usize {
        self.c / self.groups
    }
    fn og(&self) -> usize {
        self.o / self.groups
    }
    /// GEMM inner dimension of one group: `c/groups · kh · kw`.
    fn kg(&self) -> usize {
        self.cg() * self.kh * self.kw
    }
    fn out_pixels(&self) -> usize {
        self.oh * self.ow
    }
    fn in_pixels(&self) -> usize {
        self.h * self.w
    }
    /// 1×1, stride 1, no padding: the input image is already the column matrix (`C × H·W`).
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.sh == 1 && self.sw == 1 && self.ph == 0 && self.pw == 0
    }
}

/// A raw output pointer shared by parallel tiles that write disjoint elements.
struct SyncPtr<T>(*mut T);
// SAFETY: only used for disjoint writes, see the call sites.
unsafe impl<T: Send> Send for SyncPtr<T> {}
unsafe impl<T: Send> Sync for SyncPtr<T> {}
impl<T> SyncPtr<T> {
    fn get(&self) -> *mut T {
        self.0
    }
}

/// Bytes of one im2col tile (`rows × tile` elements). Chosen by measurement
/// (docs/performance.md): a few hundred KiB keeps the tile in the core's 2 MiB L2 next to the
/// GEMM's packed panels; the GEMM blocks its own loops, so the exact value matters little.
/// `COBEV_CONV_TILE_KIB` overrides it (for tuning only).
fn tile_budget_bytes() -> usize {
    static BUDGET: OnceLock<usize> = OnceLock::new();
    *BUDGET.get_or_init(|| {
        std::env::var("COBEV_CONV_TILE_KIB")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&k| k > 0)
            .unwrap_or(512)
            * 1024
    })
}

/// Forced tile length in output pixels (0: automatic); see [`set_tile_pixels_override`].
static TILE_OVERRIDE: AtomicUsize = AtomicUsize::new(0);

/// Forces every tile to `pixels` output pixels (0 restores the automatic choice). For tests:
/// tiny tiles make every tile boundary cross output rows. Results don't depend on it beyond
/// float rounding.
pub fn set_tile_pixels_override(pixels: usize) {
    TILE_OVERRIDE.store(pixels, Ordering::Relaxed);
}

/// Output pixels per tile for a column buffer of `rows` rows: the budget, at least 64 pixels
/// (so the GEMM's N stays efficient), at most the whole map, a multiple of 16 (AVX-512 lanes).
fn tile_len<T>(rows: usize, pixels: usize) -> usize {
    let forced = TILE_OVERRIDE.load(Ordering::Relaxed);
    if forced > 0 {
        return forced.min(pixels).max(1);
    }
    let per_pixel = rows.max(1) * std::mem::size_of::<T>();
    let t = (tile_budget_bytes() / per_pixel).clamp(64, 8192) / 16 * 16;
    t.min(pixels).max(1)
}

/// `(t0, len)` of tile `t` of `tile` pixels over `pixels`.
fn tile_range(t: usize, tile: usize, pixels: usize) -> (usize, usize) {
    let t0 = t * tile;
    (t0, tile.min(pixels - t0))
}

/// `y = conv(x, w) (+ bias)`, `[n, o, oh, ow]`.
pub(crate) fn forward<T: Float>(g: &Geom, x: &[T], w: &[T], bias: Option<&[T]>) -> Vec<T> {
    let (p, kg, og, cg) = (g.out_pixels(), g.kg(), g.og(), g.cg());
    let img = g.c * g.in_pixels();
    let mut y = vec![T::ZERO; g.n * g.o * p];
    if y.is_empty() {
        return y;
    }
    let tile = tile_len::<T>(g.c * g.kh * g.kw, p);
    let ntiles = p.div_ceil(tile);
    let y_ptr = SyncPtr(y.as_mut_ptr());
    (0..g.n * ntiles)
        .into_par_iter()
        .for_each_init(Vec::new, |col: &mut Vec<T>, item| {
            let (n, (t0, len)) = (item / ntiles, tile_range(item % ntiles, tile, p));
            let x_img = &x[n * img..(n + 1) * img];
            if !g.pointwise() {
                col.resize(g.c * g.kh * g.kw * len, T::ZERO);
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
        });
    y
}

/// Input channels per grad-input work item: a divisor of `c/groups`, small enough to give the
/// cores about 4 items each (load balance on a busy machine), as large as that allows (the
/// GEMM's M is `block · kh · kw`).
fn channel_block(cg: usize, other_items: usize) -> usize {
    let want_blocks = (4 * rayon::current_num_threads()).div_ceil(other_items.max(1));
    let max_cb = cg.div_ceil(want_blocks.max(1)).max(1);
    (1..=max_cb).rev().find(|&d| cg.is_multiple_of(d)).unwrap_or(1)
}

/// `dx = ∂(Σ y·dy)/∂x`, `[n, c, h, w]`; `dy` is `[n, o, oh, ow]`.
pub(crate) fn grad_input<T: Float>(g: &Geom, dy: &[T], w: &[T]) -> Vec<T> {
    let (p, kg, og, cg) = (g.out_pixels(), g.kg(), g.og(), g.cg());
    let (plane, taps) = (g.in_pixels(), g.kh * g.kw);
    let mut dx = vec![T::ZERO; g.n * g.c * plane];
    if dx.is_empty() {
        return dx;
    }
    let cb = channel_block(cg, g.n * g.groups);
    let bpg = cg / cb;
    let m = cb * taps;
    let tile = tile_len::<T>(m, p);
    dx.par_chunks_mut(cb * plane).enumerate().for_each_init(
        Vec::new,
        |dcol: &mut Vec<T>, (item, dx_blk)| {
            // Blocks never straddle a group (cb divides c/groups), groups never an image.
            let (n, gi, cl0) = (
                item / (g.groups * bpg),
                (item / bpg) % g.groups,
                item % bpg * cb,
            );
            // Rows cl0·taps.. of W_gᵀ (kg × og): the taps of this block's channels.
            let wt = MatRef::new(&w[gi * og * kg + cl0 * taps..], m, og, 1, kg);
            let dy_g = &dy[(n * g.o + gi * og) * p..(n * g.o + (gi + 1) * og) * p];
            if g.pointwise() {
                gemm(
                    MatMut::row_major(dx_blk, cb, p, p),
                    false,
                    wt,
                    MatRef::row_major(dy_g, og, p, p),
                );
                return;
            }
            let c0 = gi * cg + cl0;
            for t in 0..p.div_ceil(tile) {
                let (t0, len) = tile_range(t, tile, p);
                dcol.resize(m * len, T::ZERO);
                gemm(
                    MatMut::row_major(dcol, m, len, len),
                    false,
                    wt,
                    MatRef::new(&dy_g[t0..], og, len, p, 1),
                );
                col2im_add(g, dcol, c0, c0 + cb, t0, len, dx_blk);
            }
        },
    );
    dx
}

/// `dw = ∂(Σ y·dy)/∂w`, `[o, c/groups, kh, kw]`.
pub(crate) fn grad_weight<T: Float>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
    let (p, kg, og, cg) = (g.out_pixels(), g.kg(), g.og(), g.cg());
    let img = g.c * g.in_pixels();
    let wlen = g.o * kg;
    // The tile is the GEMM's inner dimension here: the larger, the fewer passes over dW.
    let tile = tile_len::<T>(g.c * g.kh * g.kw, p);
    let ntiles = p.div_ceil(tile.max(1));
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
            let mut col = Vec::new();
            for item in items * ch / chunks..items * (ch + 1) / chunks {
                let (n, (t0, len)) = (item / ntiles, tile_range(item % ntiles, tile, p));
                let x_img = &x[n * img..(n + 1) * img];
                if !g.pointwise() {
                    col.resize(g.c * g.kh * g.kw * len, T::ZERO);
                    im2col(g, x_img, 0, g.c, t0, len, &mut col);
                }
                for gi in 0..g.groups {
                    let colt = if g.pointwise() {
                        MatRef::new(&x_img[gi * cg * p + t0..], cg, len, p, 1).t()
                    } else {
                        MatRef::row_major(&col[gi * kg * len..(gi + 1) * kg * len], kg, len, len)
                            .t()
                    };
                    gemm(
                        MatMut::row_major(&mut dw[gi * og * kg..(gi + 1) * og * kg], og, kg, kg),
                        true,
                        MatRef::new(&dy[(n * g.o + gi * og) * p + t0..], og, len, p, 1),
                        colt,
                    );
                }
            }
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
