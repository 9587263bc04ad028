//! Partial-pillar voxel pooling (paper Eq. `partial_pooling_v2`) as a candle custom op.
//!
//! For every frustum point `(view, bin, pixel)` of one sample, the lifting geometry fixes a voxel
//! (or drops the point). The pooled volume is
//!
//! ```text
//! out[b, c, vox] = Σ_{(view, bin, pix) → vox} prob[b, view, bin, pix] · ctx[b, view, c, pix]
//! ```
//!
//! which is the reference's "outer product, then sum per voxel" (`openocc_voxel_pooling` +
//! `occ_pool`) **without ever building the `bins × C × pixels` outer product**: at paper scale
//! that product is ~0.4 GB per image and branch, while this op reads `prob` and `ctx` directly.
//!
//! Design (all of it measured on 2 cores, see `docs/performance.md`):
//! * The voxel of every point is a pure function of the camera, so it is precomputed once into a
//!   [`PoolingPlan`]: the points grouped by voxel (CSR, built with a stable counting sort, so the
//!   summation order inside a voxel is the reference's flatten order).
//! * Forward runs voxel-major: each voxel's channel vector is accumulated in a small
//!   channels-last tile (`prob · ctx[pix, :]`, with `ctx` transposed to channels-last once) and
//!   written to the channels-first output. Voxel tiles are independent, so the threads never
//!   write to the same memory and no atomics or partial volumes are needed.
//! * Backward runs voxel-major too: it streams `grad_out` once (tile by tile), gives every kept
//!   point its `grad_prob = ⟨ctx[pix, :], grad_out[:, vox]⟩` (each point belongs to one voxel, so
//!   these writes are disjoint) and accumulates `grad_ctx[pix, :] += prob · grad_out[:, vox]` in
//!   one small per-thread buffer (`views × pixels × C`) that is summed at the end.
//!
//! The op is a `CustomOp2` on `(prob, ctx)`; its backward calls a second, gradient-free
//! `CustomOp3` kernel. f32 and f64 are supported (f64 for the gradient checks). CPU only.

use crate::kernel::{storage_slice, DisjointWrites};
use std::sync::{Arc, OnceLock};

use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, WithDType,
};
use rayon::prelude::*;

/// Voxel index of a point that falls outside the grid (or is not finite).
pub const DROPPED: u32 = u32::MAX;

/// Voxels per tile of the kernels. A tile's channels-last accumulator (`TILE × C`) stays in L1/L2
/// for the 80 channels of the paper.
const TILE: usize = 64;

/// The points of one sample grouped by voxel: everything the kernels need that depends only on
/// the cameras of the sample, the frustum and the voxel grid. Build it once per camera set and
/// share it (`Arc`).
#[derive(Debug, Clone)]
pub struct PoolingPlan {
    views: usize,
    bins: usize,
    pixels: usize,
    voxels: usize,
    /// Per view, the voxel of every `(bin, pixel)` (`bin * pixels + pixel`), or [`DROPPED`].
    index: Vec<Vec<u32>>,
    /// CSR offsets into `point`/`ctx_row`, `voxels + 1` entries.
    offsets: Vec<u32>,
    /// Flat `(view, bin, pixel)` id of each kept point, grouped by voxel.
    point: Vec<u32>,
    /// Row `view * pixels + pixel` of the channels-last context for each kept point.
    ctx_row: Vec<u32>,
    /// `point`, `ctx_row` and each kept point's voxel as index tensors of the device the
    /// generic path ran on, made on its first use there: plans are cached per camera set, so a
    /// fixed camera uploads them once instead of every forward.
    device_ids: OnceLock<(candle_core::DeviceLocation, [Tensor; 3])>,
}

impl PoolingPlan {
    /// Groups the points of `views` (one index array of `bins * pixels` entries per view) by
    /// voxel. Entries must be `< voxels` or [`DROPPED`].
    pub fn new(index: Vec<Vec<u32>>, bins: usize, pixels: usize, voxels: usize) -> Result<Self> {
        let views = index.len();
        if views == 0 || bins == 0 || pixels == 0 || voxels == 0 {
            bail!("pooling plan needs views, bins, pixels and voxels > 0 (got {views}, {bins}, {pixels}, {voxels})");
        }
        let per_view = bins * pixels;
        let total = views
            .checked_mul(per_view)
            .filter(|&t| t < u32::MAX as usize && views * pixels < u32::MAX as usize)
            .ok_or_else(|| candle_core::Error::Msg("pooling plan too large for u32 ids".into()))?;
        if voxels >= u32::MAX as usize {
            bail!("{voxels} voxels do not fit u32 indices");
        }
        let mut counts = vec![0u32; voxels + 1];
        for (v, idx) in index.iter().enumerate() {
            if idx.len() != per_view {
                bail!(
                    "view {v}: voxel index has {} entries, expected bins × pixels = {per_view}",
                    idx.len()
                );
            }
            for &vox in idx {
                if vox != DROPPED {
                    if vox as usize >= voxels {
                        bail!("view {v}: voxel index {vox} out of range (grid has {voxels})");
                    }
                    counts[vox as usize + 1] += 1;
                }
            }
        }
        for i in 0..voxels {
            counts[i + 1] += counts[i];
        }
        let offsets = counts;
        let kept = offsets[voxels] as usize;
        let mut cursor: Vec<u32> = offsets[..voxels].to_vec();
        let mut point = vec![0u32; kept];
        let mut ctx_row = vec![0u32; kept];
        for (v, idx) in index.iter().enumerate() {
            for (local, &vox) in idx.iter().enumerate() {
                if vox == DROPPED {
                    continue;
                }
                let slot = &mut cursor[vox as usize];
                point[*slot as usize] = (v * per_view + local) as u32;
                ctx_row[*slot as usize] = (v * pixels + local % pixels) as u32;
                *slot += 1;
            }
        }
        debug_assert!(total >= kept);
        Ok(PoolingPlan {
            views,
            bins,
            pixels,
            voxels,
            index,
            offsets,
            point,
            ctx_row,
            device_ids: OnceLock::new(),
        })
    }

    pub fn views(&self) -> usize {
        self.views
    }
    pub fn bins(&self) -> usize {
        self.bins
    }
    pub fn pixels(&self) -> usize {
        self.pixels
    }
    pub fn voxels(&self) -> usize {
        self.voxels
    }
    /// Number of points that land inside the grid.
    pub fn kept(&self) -> usize {
        self.point.len()
    }
    /// The voxel of every `(bin, pixel)` of view `v` ([`DROPPED`] outside the grid).
    pub fn voxel_index(&self, view: usize) -> &[u32] {
        &self.index[view]
    }
    /// Number of points per voxel.
    pub fn voxel_counts(&self) -> Vec<u32> {
        self.offsets.windows(2).map(|w| w[1] - w[0]).collect()
    }
    /// The kept points' `(view, bin, pixel)` ids, context rows and voxels as u32 tensors on
    /// `dev` (sample-local), cached for the first device asked.
    fn ids_on(&self, dev: &candle_core::Device) -> Result<[Tensor; 3]> {
        if let Some((loc, ids)) = self.device_ids.get() {
            if *loc == dev.location() {
                return Ok(ids.clone());
            }
        }
        let vox: Vec<u32> = self
            .offsets
            .windows(2)
            .enumerate()
            .flat_map(|(v, w)| std::iter::repeat_n(v as u32, (w[1] - w[0]) as usize))
            .collect();
        let n = self.kept();
        let ids = [
            Tensor::from_slice(&self.point, n, dev)?,
            Tensor::from_slice(&self.ctx_row, n, dev)?,
            Tensor::from_vec(vox, n, dev)?,
        ];
        let _ = self.device_ids.set((dev.location(), ids.clone()));
        Ok(ids)
    }

    /// Bytes held by the plan (index arrays included).
    pub fn memory_bytes(&self) -> usize {
        4 * (self.index.iter().map(Vec::len).sum::<usize>()
            + self.offsets.len()
            + self.point.len()
            + self.ctx_row.len())
    }
}

/// Partial-pillar pooling of a batch: `prob` `[B, V, bins, pixels]` (any trailing split of the
/// pixels, e.g. `[B, V, bins, H, W]`, is accepted), `ctx` `[B, V, C, pixels…]`, one plan per
/// sample. Returns `[B, C, voxels]` (callers reshape the voxels to `X, Y, Z′`). Differentiable
/// with respect to both `prob` and `ctx`.
pub fn voxel_pooling(prob: &Tensor, ctx: &Tensor, plans: &[Arc<PoolingPlan>]) -> Result<Tensor> {
    let shapes = check_inputs(prob, ctx, plans)?;
    if !crate::dispatch::use_kernels(prob) {
        return voxel_pooling_generic(prob, ctx, plans);
    }
    let prob = prob
        .reshape((shapes.b, shapes.v, shapes.bins, shapes.p))?
        .contiguous()?;
    let ctx = ctx
        .reshape((shapes.b, shapes.v, shapes.c, shapes.p))?
        .contiguous()?;
    prob.apply_op2(
        &ctx,
        PoolFwd {
            plans: plans.to_vec(),
            shapes,
        },
    )
}

/// The device-generic [`voxel_pooling`]: the plan's kept points only (never the full outer
/// product), as `index_select`s of `prob` and of the channels-last `ctx`, their product, and one
/// `index_add` into the `[B·voxels, C]` volume. Its memory is `kept × C` floats (at most the
/// reference's outer product, usually far less), its gradient candle's (index_add ↔
/// index_select). The points enter in the plan's order, which is the reference's flatten order
/// within each voxel; a GPU's atomic adds may sum them in another order.
pub fn voxel_pooling_generic(
    prob: &Tensor,
    ctx: &Tensor,
    plans: &[Arc<PoolingPlan>],
) -> Result<Tensor> {
    let s = check_inputs(prob, ctx, plans)?;
    let dev = prob.device();
    // Sample b's points sit after those of the samples before it.
    let mut parts: [Vec<Tensor>; 3] = Default::default();
    for (b, plan) in plans.iter().enumerate() {
        let offsets = [b * s.v * s.bins * s.p, b * s.v * s.p, b * s.voxels];
        for ((ids, part), off) in plan.ids_on(dev)?.iter().zip(&mut parts).zip(offsets) {
            part.push(if off == 0 {
                ids.clone()
            } else {
                ids.broadcast_add(&Tensor::new(off as u32, dev)?)?
            });
        }
    }
    let [point, row, vox] = parts.map(|p| Tensor::cat(&p, 0));
    let (point, row, vox) = (point?, row?, vox?);
    let prob_k = prob.flatten_all()?.index_select(&point, 0)?;
    let ctx_rows = ctx
        .reshape((s.b, s.v, s.c, s.p))?
        .transpose(2, 3)?
        .reshape((s.b * s.v * s.p, s.c))?
        .index_select(&row, 0)?;
    let contrib = ctx_rows.broadcast_mul(&prob_k.unsqueeze(1)?)?;
    Tensor::zeros((s.b * s.voxels, s.c), prob.dtype(), dev)?
        .index_add(&vox, &contrib, 0)?
        .reshape((s.b, s.voxels, s.c))?
        .transpose(1, 2)?
        .contiguous()
}

/// The same sums as [`voxel_pooling`], computed the way the reference does: materialise the
/// outer product `[B, V, bins, pixels, C]` and `index_add` it into the volume, all with candle
/// ops (so its gradient is candle's). Kept as the baseline of the tests and the benchmark; it
/// needs `bins × C × pixels` floats per view.
pub fn voxel_pooling_naive(
    prob: &Tensor,
    ctx: &Tensor,
    plans: &[Arc<PoolingPlan>],
) -> Result<Tensor> {
    let s = check_inputs(prob, ctx, plans)?;
    let prob = prob.reshape((s.b, s.v, s.bins, 1, s.p))?;
    let ctx = ctx.reshape((s.b, s.v, 1, s.c, s.p))?;
    let outer = prob
        .broadcast_mul(&ctx)?
        .permute((0, 1, 2, 4, 3))?
        .contiguous()?
        .reshape((s.b * s.v * s.bins * s.p, s.c))?;
    let mut ids = Vec::with_capacity(s.b * s.v * s.bins * s.p);
    for (b, plan) in plans.iter().enumerate() {
        for view in 0..s.v {
            ids.extend(plan.voxel_index(view).iter().map(|&vox| {
                if vox == DROPPED {
                    DROPPED
                } else {
                    (b * s.voxels) as u32 + vox
                }
            }));
        }
    }
    let ids = Tensor::from_vec(ids, s.b * s.v * s.bins * s.p, prob.device())?;
    let zeros = Tensor::zeros((s.b * s.voxels, s.c), prob.dtype(), prob.device())?;
    zeros
        .index_add(&ids, &outer, 0)?
        .reshape((s.b, s.voxels, s.c))?
        .transpose(1, 2)?
        .contiguous()
}

#[derive(Debug, Clone, Copy)]
struct Shapes {
    b: usize,
    v: usize,
    bins: usize,
    c: usize,
    p: usize,
    voxels: usize,
}

fn check_inputs(prob: &Tensor, ctx: &Tensor, plans: &[Arc<PoolingPlan>]) -> Result<Shapes> {
    if prob.rank() < 4 || ctx.rank() < 4 {
        bail!(
            "voxel pooling wants prob [B, V, bins, pixels…] and ctx [B, V, C, pixels…], got {:?} and {:?}",
            prob.dims(),
            ctx.dims()
        );
    }
    if prob.dtype() != ctx.dtype() || !matches!(prob.dtype(), DType::F32 | DType::F64) {
        bail!(
            "voxel pooling needs prob and ctx of the same float dtype (f32/f64), got {:?} and {:?}",
            prob.dtype(),
            ctx.dtype()
        );
    }
    let (pd, cd) = (prob.dims(), ctx.dims());
    let (b, v, bins) = (pd[0], pd[1], pd[2]);
    let p: usize = pd[3..].iter().product();
    let c = cd[2];
    if cd[0] != b || cd[1] != v || cd[3..].iter().product::<usize>() != p {
        bail!("voxel pooling: prob {pd:?} and ctx {cd:?} disagree on batch, views or pixels");
    }
    if plans.len() != b {
        bail!("voxel pooling: {} plans for a batch of {b}", plans.len());
    }
    let voxels = plans.first().map(|p| p.voxels).unwrap_or(0);
    for (i, plan) in plans.iter().enumerate() {
        if plan.views != v || plan.bins != bins || plan.pixels != p || plan.voxels != voxels {
            bail!(
                "voxel pooling: plan {i} is for {} views × {} bins × {} pixels → {} voxels, the \
                 input has {v} × {bins} × {p} (→ {voxels})",
                plan.views,
                plan.bins,
                plan.pixels,
                plan.voxels
            );
        }
    }
    Ok(Shapes {
        b,
        v,
        bins,
        c,
        p,
        voxels,
    })
}

impl<T> DisjointWrites<T> {
    /// # Safety
    /// `i` must be in bounds and no other thread may access element `i` concurrently.
    #[inline(always)]
    unsafe fn write(self, i: usize, v: T) {
        *self.0.add(i) = v;
    }
}

/// `[V, C, P]` → `[V, P, C]`.
fn to_channels_last<T: WithDType>(x: &[T], v: usize, c: usize, p: usize) -> Vec<T> {
    let mut out = vec![T::zero(); v * p * c];
    out.par_chunks_mut(p * c)
        .zip(x.par_chunks(c * p))
        .for_each(|(o, x)| {
            for ci in 0..c {
                let row = &x[ci * p..(ci + 1) * p];
                for (pi, &val) in row.iter().enumerate() {
                    o[pi * c + ci] = val;
                }
            }
        });
    out
}

fn forward_kernel<T: WithDType>(
    prob: &[T],
    ctx: &[T],
    plans: &[Arc<PoolingPlan>],
    s: Shapes,
) -> Result<Vec<T>> {
    let (c, nv) = (s.c, s.voxels);
    let mut out = crate::alloc::filled(s.b * c * nv, T::zero())?;
    for (b, plan) in plans.iter().enumerate() {
        let prob_b = &prob[b * s.v * s.bins * s.p..(b + 1) * s.v * s.bins * s.p];
        let ctx_cl = to_channels_last(
            &ctx[b * s.v * c * s.p..(b + 1) * s.v * c * s.p],
            s.v,
            c,
            s.p,
        );
        let out_b = DisjointWrites(out[b * c * nv..(b + 1) * c * nv].as_mut_ptr());
        let n_tiles = nv.div_ceil(TILE);
        (0..n_tiles).into_par_iter().with_min_len(4).for_each_init(
            || vec![T::zero(); TILE * c],
            |acc, t| {
                let v0 = t * TILE;
                let v1 = (v0 + TILE).min(nv);
                if plan.offsets[v0] == plan.offsets[v1] {
                    return; // empty tile: the output is already zero
                }
                acc.fill(T::zero());
                for vox in v0..v1 {
                    let (k0, k1) = (plan.offsets[vox] as usize, plan.offsets[vox + 1] as usize);
                    let a = &mut acc[(vox - v0) * c..(vox - v0 + 1) * c];
                    for k in k0..k1 {
                        let p = prob_b[plan.point[k] as usize];
                        let r = plan.ctx_row[k] as usize;
                        let row = &ctx_cl[r * c..(r + 1) * c];
                        for (ai, &xi) in a.iter_mut().zip(row) {
                            *ai += p * xi;
                        }
                    }
                }
                for ci in 0..c {
                    for vox in v0..v1 {
                        if plan.offsets[vox] != plan.offsets[vox + 1] {
                            // SAFETY: voxel tiles are disjoint, so (ci, vox) belongs to this tile only.
                            unsafe { out_b.write(ci * nv + vox, acc[(vox - v0) * c + ci]) };
                        }
                    }
                }
            },
        );
    }
    Ok(out)
}

/// Returns `[grad_prob (B·V·bins·P) | grad_ctx (B·V·C·P)]` in one buffer.
fn backward_kernel<T: WithDType>(
    grad: &[T],
    prob: &[T],
    ctx: &[T],
    plans: &[Arc<PoolingPlan>],
    s: Shapes,
) -> Result<Vec<T>> {
    let (c, nv) = (s.c, s.voxels);
    let n_prob = s.v * s.bins * s.p;
    let n_ctx = s.v * c * s.p;
    let mut out = crate::alloc::filled(s.b * (n_prob + n_ctx), T::zero())?;
    let (gp_all, gc_all) = out.split_at_mut(s.b * n_prob);
    for (b, plan) in plans.iter().enumerate() {
        let prob_b = &prob[b * n_prob..(b + 1) * n_prob];
        let ctx_cl = to_channels_last(&ctx[b * n_ctx..(b + 1) * n_ctx], s.v, c, s.p);
        let g_b = &grad[b * c * nv..(b + 1) * c * nv];
        let gp = DisjointWrites(gp_all[b * n_prob..(b + 1) * n_prob].as_mut_ptr());

        // Contiguous voxel ranges with about the same number of points each, one private
        // grad_ctx accumulator per range.
        let groups = (rayon::current_num_threads() * 2).max(1);
        let kept = plan.kept();
        let mut bounds = vec![0usize];
        for g in 1..groups {
            let target = (kept * g / groups) as u32;
            let vox = plan.offsets.partition_point(|&o| o < target).min(nv);
            let vox = vox.div_ceil(TILE) * TILE; // keep tiles whole
            bounds.push(vox.min(nv).max(*bounds.last().unwrap()));
        }
        bounds.push(nv);
        let partials: Vec<Vec<T>> = bounds
            .par_windows(2)
            .map(|w| {
                let mut gc = vec![T::zero(); s.v * s.p * c];
                let mut gt = vec![T::zero(); TILE * c];
                let mut v0 = w[0];
                while v0 < w[1] {
                    let v1 = (v0 + TILE).min(w[1]);
                    if plan.offsets[v0] != plan.offsets[v1] {
                        for ci in 0..c {
                            let row = &g_b[ci * nv..(ci + 1) * nv];
                            for vox in v0..v1 {
                                gt[(vox - v0) * c + ci] = row[vox];
                            }
                        }
                        for vox in v0..v1 {
                            let g = &gt[(vox - v0) * c..(vox - v0 + 1) * c];
                            let (k0, k1) =
                                (plan.offsets[vox] as usize, plan.offsets[vox + 1] as usize);
                            for k in k0..k1 {
                                let pt = plan.point[k] as usize;
                                let r = plan.ctx_row[k] as usize;
                                let x = &ctx_cl[r * c..(r + 1) * c];
                                let mut dot = T::zero();
                                for (&xi, &gi) in x.iter().zip(g) {
                                    dot += xi * gi;
                                }
                                // SAFETY: each kept point belongs to exactly one voxel, and the
                                // voxel ranges of the groups are disjoint.
                                unsafe { gp.write(pt, dot) };
                                let p = prob_b[pt];
                                for (a, &gi) in gc[r * c..(r + 1) * c].iter_mut().zip(g) {
                                    *a += p * gi;
                                }
                            }
                        }
                    }
                    v0 = v1;
                }
                gc
            })
            .collect();
        // Sum the partial accumulators and transpose [V, P, C] → [V, C, P].
        let gc_b = &mut gc_all[b * n_ctx..(b + 1) * n_ctx];
        gc_b.par_chunks_mut(c * s.p)
            .enumerate()
            .for_each(|(view, o)| {
                for part in &partials {
                    let src = &part[view * s.p * c..(view + 1) * s.p * c];
                    for pi in 0..s.p {
                        for ci in 0..c {
                            o[ci * s.p + pi] += src[pi * c + ci];
                        }
                    }
                }
            });
    }
    Ok(out)
}

struct PoolFwd {
    plans: Vec<Arc<PoolingPlan>>,
    shapes: Shapes,
}

impl CustomOp2 for PoolFwd {
    fn name(&self) -> &'static str {
        "partial-pillar-voxel-pooling"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let s = self.shapes;
        let out = match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => CpuStorage::F32(forward_kernel::<f32>(
                storage_slice(s1, l1, "voxel pooling: prob")?,
                storage_slice(s2, l2, "voxel pooling: ctx")?,
                &self.plans,
                s,
            )?),
            (CpuStorage::F64(_), CpuStorage::F64(_)) => CpuStorage::F64(forward_kernel::<f64>(
                storage_slice(s1, l1, "voxel pooling: prob")?,
                storage_slice(s2, l2, "voxel pooling: ctx")?,
                &self.plans,
                s,
            )?),
            _ => bail!("voxel pooling supports f32 and f64 inputs of the same dtype"),
        };
        Ok((out, Shape::from((s.b, s.c, s.voxels))))
    }

    fn bwd(
        &self,
        prob: &Tensor,
        ctx: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let s = self.shapes;
        let both = grad.contiguous()?.apply_op3_no_bwd(
            prob,
            ctx,
            &PoolBwd {
                plans: self.plans.clone(),
                shapes: s,
            },
        )?;
        let n_prob = s.b * s.v * s.bins * s.p;
        let gp = both.narrow(0, 0, n_prob)?.reshape(prob.shape())?;
        let gc = both
            .narrow(0, n_prob, s.b * s.v * s.c * s.p)?
            .reshape(ctx.shape())?;
        Ok((Some(gp), Some(gc)))
    }
}

struct PoolBwd {
    plans: Vec<Arc<PoolingPlan>>,
    shapes: Shapes,
}

impl CustomOp3 for PoolBwd {
    fn name(&self) -> &'static str {
        "partial-pillar-voxel-pooling-backward"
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
        let s = self.shapes;
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(_), CpuStorage::F32(_), CpuStorage::F32(_)) => {
                CpuStorage::F32(backward_kernel::<f32>(
                    storage_slice(s1, l1, "voxel pooling: grad")?,
                    storage_slice(s2, l2, "voxel pooling: prob")?,
                    storage_slice(s3, l3, "voxel pooling: ctx")?,
                    &self.plans,
                    s,
                )?)
            }
            (CpuStorage::F64(_), CpuStorage::F64(_), CpuStorage::F64(_)) => {
                CpuStorage::F64(backward_kernel::<f64>(
                    storage_slice(s1, l1, "voxel pooling: grad")?,
                    storage_slice(s2, l2, "voxel pooling: prob")?,
                    storage_slice(s3, l3, "voxel pooling: ctx")?,
                    &self.plans,
                    s,
                )?)
            }
            _ => bail!("voxel pooling backward supports f32 and f64 of one dtype"),
        };
        let n = s.b * s.v * (s.bins + s.c) * s.p;
        Ok((out, Shape::from(n)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{check_gradients, max_abs_diff, seeded_randn, GradCheckConfig};
    use candle_core::Device;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Random plans: about a third of the points dropped (out of the grid), the rest piled onto
    /// few voxels so that many voxels collect several points.
    fn random_plans(
        rng: &mut ChaCha8Rng,
        b: usize,
        v: usize,
        bins: usize,
        p: usize,
        voxels: usize,
    ) -> Vec<Arc<PoolingPlan>> {
        (0..b)
            .map(|_| {
                let index = (0..v)
                    .map(|_| {
                        (0..bins * p)
                            .map(|_| {
                                if rng.gen_bool(0.35) {
                                    DROPPED
                                } else {
                                    rng.gen_range(0..voxels as u32)
                                }
                            })
                            .collect()
                    })
                    .collect();
                Arc::new(PoolingPlan::new(index, bins, p, voxels).unwrap())
            })
            .collect()
    }

    #[test]
    fn plan_groups_points_by_voxel() {
        // 1 view, 2 bins × 3 pixels.
        let idx = vec![vec![2, DROPPED, 0, 2, 1, DROPPED]];
        let plan = PoolingPlan::new(idx, 2, 3, 4).unwrap();
        assert_eq!(plan.kept(), 4);
        assert_eq!(plan.voxel_counts(), vec![1, 1, 2, 0]);
        assert_eq!(plan.offsets, vec![0, 1, 2, 4, 4]);
        assert_eq!(plan.point, vec![2, 4, 0, 3]);
        assert_eq!(plan.ctx_row, vec![2, 1, 0, 0]);
        assert!(PoolingPlan::new(vec![vec![0, 9]], 1, 2, 4).is_err());
        assert!(PoolingPlan::new(vec![vec![0; 3]], 1, 2, 4).is_err());
    }

    #[test]
    fn forward_equals_materialised_outer_product() {
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (case, &(b, v, bins, c, p, voxels)) in [
            (1, 1, 5, 3, 7, 11),
            (2, 2, 4, 6, 9, 30),
            (2, 1, 9, 130, 13, 200), // C > 128: the heap accumulator path
            (1, 3, 3, 2, 5, 257),    // several tiles, partly empty
        ]
        .iter()
        .enumerate()
        {
            let plans = random_plans(&mut rng, b, v, bins, p, voxels);
            let prob = seeded_randn(&[b, v, bins, p], 10 + case as u64, &dev).unwrap();
            let ctx = seeded_randn(&[b, v, c, p], 20 + case as u64, &dev).unwrap();
            let fast = voxel_pooling(&prob, &ctx, &plans).unwrap();
            let naive = voxel_pooling_naive(&prob, &ctx, &plans).unwrap();
            assert_eq!(fast.dims(), &[b, c, voxels]);
            let diff = max_abs_diff(&fast, &naive).unwrap();
            assert!(diff < 1e-12, "case {case}: max diff {diff}");

            // f32 too (both sum in the same per-voxel order, so only rounding of the products).
            let p32 = prob.to_dtype(DType::F32).unwrap();
            let c32 = ctx.to_dtype(DType::F32).unwrap();
            let d32 = max_abs_diff(
                &voxel_pooling(&p32, &c32, &plans).unwrap(),
                &voxel_pooling_naive(&p32, &c32, &plans).unwrap(),
            )
            .unwrap();
            assert!(d32 < 1e-5, "case {case}: f32 max diff {d32}");
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut cases = vec![(1, 1, 4, 3, 5, 9), (2, 2, 3, 5, 4, 70)];
        // Random shapes too (a third of the points out of the grid, see `random_plans`).
        for _ in 0..4 {
            cases.push((
                rng.gen_range(1..3),
                rng.gen_range(1..3),
                rng.gen_range(1..5),
                rng.gen_range(1..6),
                rng.gen_range(1..7),
                rng.gen_range(1..150),
            ));
        }
        for (case, &(b, v, bins, c, p, voxels)) in cases.iter().enumerate() {
            let plans = random_plans(&mut rng, b, v, bins, p, voxels);
            let prob = seeded_randn(&[b, v, bins, p], 30 + case as u64, &dev).unwrap();
            let ctx = seeded_randn(&[b, v, c, p], 40 + case as u64, &dev).unwrap();
            let rep = check_gradients(
                |x| voxel_pooling(&x[0], &x[1], &plans),
                &[prob, ctx],
                &GradCheckConfig {
                    seed: case as u64,
                    ..Default::default()
                },
            )
            .unwrap();
            // A point only carries gradient when it lands in the grid.
            let kept: usize = plans.iter().map(|p| p.kept()).sum();
            if kept > 0 {
                assert!(rep.inputs.iter().all(|r| r.max_abs_grad > 0.0), "{rep:?}");
            }
            eprintln!("pooling gradcheck case {case}: {rep:?}");
        }
    }

    #[test]
    fn gradients_equal_the_naive_autograd() {
        // Larger than the finite-difference case: compare with candle's own gradient of the
        // materialised version, for non-contiguous inputs and a strided cotangent.
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (b, v, bins, c, p, voxels) = (2, 1, 12, 20, 30, 300);
        let plans = random_plans(&mut rng, b, v, bins, p, voxels);
        let prob = candle_core::Var::from_tensor(&seeded_randn(&[b, v, p, bins], 1, &dev).unwrap())
            .unwrap();
        let ctx =
            candle_core::Var::from_tensor(&seeded_randn(&[b, v, c, p], 2, &dev).unwrap()).unwrap();
        let r = seeded_randn(&[b, voxels, c], 3, &dev)
            .unwrap()
            .transpose(1, 2)
            .unwrap();
        let pt = prob.as_tensor().transpose(2, 3).unwrap(); // non-contiguous input
        let g_fast = (voxel_pooling(&pt, ctx.as_tensor(), &plans).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g_naive = (voxel_pooling_naive(&pt, ctx.as_tensor(), &plans).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for var in [&prob, &ctx] {
            let a = g_fast.get(var.as_tensor()).unwrap();
            let n = g_naive.get(var.as_tensor()).unwrap();
            let d = (a - n)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            assert!(d < 1e-12, "grad diff {d}");
        }
    }

    #[test]
    fn rejects_mismatched_inputs() {
        let dev = Device::Cpu;
        let plan = Arc::new(PoolingPlan::new(vec![vec![0; 6]], 2, 3, 4).unwrap());
        let prob = Tensor::zeros((1, 1, 2, 3), DType::F32, &dev).unwrap();
        let ctx = Tensor::zeros((1, 1, 5, 4), DType::F32, &dev).unwrap();
        assert!(voxel_pooling(&prob, &ctx, std::slice::from_ref(&plan)).is_err());
        let ctx = Tensor::zeros((1, 1, 5, 3), DType::F64, &dev).unwrap();
        assert!(voxel_pooling(&prob, &ctx, std::slice::from_ref(&plan)).is_err());
        let ctx = Tensor::zeros((1, 1, 5, 3), DType::F32, &dev).unwrap();
        assert!(voxel_pooling(&prob, &ctx, &[plan.clone(), plan]).is_err());
    }
}
