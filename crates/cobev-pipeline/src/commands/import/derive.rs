//! The model config an official checkpoint implies: from its tensor shapes, its geometry
//! buffers (frustums, voxel grid) and, for what no tensor records (class names, NMS radii,
//! target and loss settings), the Lightning `hyper_parameters` the exps save.
//!
//! Shapes and buffers decide; a hyper-parameter that disagrees with them is reported and
//! dropped. Everything the official code hard-wires is set as that code has it: the reference
//! frustum bins (`convention: reference`), the reference CFS (F2 only), the dx = w box quirk,
//! BGR input with ImageNet statistics, ASPP dropout 0.5.

use std::collections::BTreeMap;

use candle_core::{DType, Tensor};
use cobev_model::config::{
    nuscenes_tasks, BoxConvention, CfsVariant, ChannelOrder, DetectorConfig, FusionMethod,
    LiftingMode,
};
use cobev_model::lifting::frustum::{DepthBins, Frustum, HeightBins};
use cobev_model::vocabulary::Convention;
use serde_json::Value;

use super::Source;
use crate::error::{PipelineError, Result};

/// The weights of a checkpoint under the project's names, with the official key of each (for
/// messages), and the official geometry buffers by their attribute name.
#[derive(Debug, Default)]
pub struct Mapped {
    pub weights: BTreeMap<String, Tensor>,
    pub official: BTreeMap<String, String>,
    pub buffers: BTreeMap<String, Tensor>,
    /// The key prefix the official names carry (`model.` in Lightning checkpoints).
    pub prefix: String,
}

impl Mapped {
    /// The official name of a project name (for messages), also for names the file lacks.
    pub fn official_name(&self, name: &str, source: Source) -> String {
        if let Some(k) = self.official.get(name) {
            return k.clone();
        }
        let k = match source {
            Source::BevHeight => name.replacen(
                super::PROJECT_LIFTING_PREFIX,
                super::BEVHEIGHT_LIFTING_PREFIX,
                1,
            ),
            Source::TorchvisionResNet => name
                .strip_prefix(super::IMG_BACKBONE_PREFIX)
                .unwrap_or(name)
                .to_string(),
            Source::CoBev => name.to_string(),
        };
        format!("{}{k}", self.prefix)
    }

    /// The shape of a weight the config is read from: present and not a scalar (its first
    /// dimension is always one of the numbers looked for).
    fn dims(&self, name: &str, source: Source, what: &str) -> Result<&[usize]> {
        match self.weights.get(name).map(|t| t.dims()) {
            Some(d) if !d.is_empty() => Ok(d),
            Some(_) => Err(PipelineError::invalid(format!(
                "`{}` is a scalar: a weight tensor was expected (it tells {what})",
                self.official_name(name, source)
            ))),
            None => Err(PipelineError::invalid(format!(
                "`{}` is missing: it tells {what}",
                self.official_name(name, source)
            ))),
        }
    }

    fn has_prefix(&self, prefix: &str) -> bool {
        self.weights.keys().any(|k| k.starts_with(prefix))
    }

    /// Blocks per stage of a ResNet under `prefix` (`…layer1.0.…` → stage 1 block 0).
    fn blocks_per_stage(&self, prefix: &str) -> Vec<usize> {
        let mut stages: BTreeMap<usize, usize> = BTreeMap::new();
        for k in self.weights.keys() {
            let Some(rest) = k.strip_prefix(prefix).and_then(|r| r.strip_prefix("layer")) else {
                continue;
            };
            let mut parts = rest.split('.');
            if let (Some(Ok(s)), Some(Ok(b))) = (
                parts.next().map(str::parse::<usize>),
                parts.next().map(str::parse::<usize>),
            ) {
                let e = stages.entry(s).or_default();
                *e = (*e).max(b + 1);
            }
        }
        // Stages must be 1, 2, … without gaps.
        let mut out = Vec::new();
        for (i, (s, n)) in stages.into_iter().enumerate() {
            if s != i + 1 {
                break;
            }
            out.push(n);
        }
        out
    }
}

/// Looks up dotted paths in the `hyper_parameters` the checkpoint holds (if any); a value of
/// the wrong type is an error naming its path.
pub struct Hparams<'a> {
    root: Option<&'a Value>,
}

impl<'a> Hparams<'a> {
    pub fn new(root: Option<&'a Value>) -> Self {
        Hparams { root }
    }

    pub fn present(&self) -> bool {
        self.root.is_some_and(|v| v.is_object())
    }

    fn get(&self, path: &str) -> Option<&'a Value> {
        let mut v = self.root?;
        for p in path.split('.') {
            v = v.get(p)?;
        }
        (!v.is_null()).then_some(v)
    }

    fn bad(path: &str, v: &Value, want: &str) -> PipelineError {
        PipelineError::invalid(format!("`hyper_parameters.{path}` = {v}: expected {want}"))
    }

    fn f64(&self, path: &str) -> Result<Option<f64>> {
        match self.get(path) {
            None => Ok(None),
            Some(v) => v
                .as_f64()
                .map(Some)
                .ok_or_else(|| Self::bad(path, v, "a number")),
        }
    }

    fn usize(&self, path: &str) -> Result<Option<usize>> {
        match self.get(path) {
            None => Ok(None),
            Some(v) => v
                .as_u64()
                .map(|x| Some(x as usize))
                .ok_or_else(|| Self::bad(path, v, "a non-negative integer")),
        }
    }

    fn bool(&self, path: &str) -> Result<Option<bool>> {
        match self.get(path) {
            None => Ok(None),
            Some(v) => v
                .as_bool()
                .map(Some)
                .ok_or_else(|| Self::bad(path, v, "true or false")),
        }
    }

    fn str(&self, path: &str) -> Result<Option<&'a str>> {
        match self.get(path) {
            None => Ok(None),
            Some(v) => v
                .as_str()
                .map(Some)
                .ok_or_else(|| Self::bad(path, v, "a string")),
        }
    }

    fn f64s(&self, path: &str, len: Option<usize>) -> Result<Option<Vec<f64>>> {
        let Some(v) = self.get(path) else {
            return Ok(None);
        };
        let want = match len {
            Some(n) => format!("a list of {n} numbers"),
            None => "a list of numbers".to_string(),
        };
        let a = v.as_array().ok_or_else(|| Self::bad(path, v, &want))?;
        let xs: Option<Vec<f64>> = a.iter().map(Value::as_f64).collect();
        match xs {
            Some(xs) if len.is_none_or(|n| xs.len() == n) => Ok(Some(xs)),
            _ => Err(Self::bad(path, v, &want)),
        }
    }

    fn bound(&self, path: &str) -> Result<Option<[f64; 3]>> {
        Ok(self.f64s(path, Some(3))?.map(|v| [v[0], v[1], v[2]]))
    }

    /// `head_conf.tasks[i].class_names`.
    fn tasks(&self) -> Result<Option<Vec<Vec<String>>>> {
        let path = "head_conf.tasks";
        let Some(v) = self.get(path) else {
            return Ok(None);
        };
        let want = "a list of {num_class, class_names} dicts";
        let a = v.as_array().ok_or_else(|| Self::bad(path, v, want))?;
        a.iter()
            .map(|t| {
                let names = t
                    .get("class_names")
                    .and_then(Value::as_array)
                    .ok_or_else(|| Self::bad(path, v, want))?;
                names
                    .iter()
                    .map(|n| {
                        n.as_str()
                            .map(String::from)
                            .ok_or_else(|| Self::bad(path, v, want))
                    })
                    .collect()
            })
            .collect::<Result<Vec<Vec<String>>>>()
            .map(Some)
    }
}

/// The value with the fewest decimals (0 to 6) near `v` for which `fits` holds (`v` itself
/// when none does): a config's `0.8`, not the `0.800000011920929` a float32 buffer holds.
fn shortest(v: f64, fits: impl Fn(f64) -> bool) -> f64 {
    (0..=6)
        .map(|p| {
            let s = 10f64.powi(p);
            // `+ 0.0` turns a rounded −0 into 0.
            (v * s).round() / s + 0.0
        })
        .find(|&r| fits(r))
        .unwrap_or(v)
}

/// Within float32 rounding of a buffer value (relative, or absolute below 1).
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 2e-6 * b.abs().max(1.0)
}

fn all_close(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| close(*x, *y))
}

fn f64s(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?)
}

/// A frustum buffer `[N, fH, fW, 4]`: (x coords, y coords, bin values).
struct FrustumBuffer {
    name: String,
    x: Vec<f64>,
    y: Vec<f64>,
    bins: Vec<f64>,
}

fn frustum_buffer(m: &Mapped, attr: &str) -> Result<FrustumBuffer> {
    let name = format!("{}backbone.{attr}", m.prefix);
    let t = m.buffers.get(attr).ok_or_else(|| {
        PipelineError::invalid(format!(
            "`{name}` is missing: the frustum buffer tells the input size, the stride and the bins"
        ))
    })?;
    let (n, fh, fw, four) = t.dims4().map_err(|_| {
        PipelineError::invalid(format!("`{name}` is {:?}, not [N, fH, fW, 4]", t.dims()))
    })?;
    if four != 4 || n == 0 || fh == 0 || fw == 0 {
        return Err(PipelineError::invalid(format!(
            "`{name}` is {:?}, not [N, fH, fW, 4]",
            t.dims()
        )));
    }
    let t = t.to_dtype(DType::F64)?;
    Ok(FrustumBuffer {
        x: f64s(&t.get(0)?.get(0)?.narrow(1, 0, 1)?)?,
        y: f64s(&t.get(0)?.narrow(1, 0, 1)?.narrow(2, 1, 1)?)?,
        bins: f64s(&t.narrow(1, 0, 1)?.narrow(2, 0, 1)?.narrow(3, 2, 1)?)?,
        name,
    })
}

/// (final_dim, downsample) from a frustum's pixel coordinates: x = linspace(0, W − 1, fW).
fn image_size(f: &FrustumBuffer) -> Result<([usize; 2], usize)> {
    let (fh, fw) = (f.y.len(), f.x.len());
    if fh < 2 || fw < 2 {
        return Err(PipelineError::invalid(format!(
            "`{}`: a {fh}×{fw} feature map does not tell the input size",
            f.name
        )));
    }
    let w = f.x[fw - 1].round() as usize + 1;
    let h = f.y[fh - 1].round() as usize + 1;
    let ds = w / fw;
    if ds == 0 || h / ds != fh || w / ds != fw || !w.is_multiple_of(ds) {
        return Err(PipelineError::invalid(format!(
            "`{}`: pixel coordinates up to {}×{} on a {fh}×{fw} grid are not an input divided \
             by a whole stride",
            f.name,
            h - 1,
            w - 1
        )));
    }
    Ok(([h, w], ds))
}

fn depth_bins(f: &FrustumBuffer) -> Result<DepthBins> {
    if f.bins.len() < 2 {
        return Err(PipelineError::invalid(format!(
            "`{}` has one depth bin: its step is not recorded (pass --config)",
            f.name
        )));
    }
    let n = f.bins.len();
    let min = shortest(f.bins[0], |m| close(m, f.bins[0]));
    let bins = |step: f64, max: f64| DepthBins { min, max, step };
    let step = shortest(f.bins[1] - f.bins[0], |s| {
        let d = bins(s, min + s * n as f64);
        s > 0.0 && d.count() == n && all_close(&d.values(Convention::Reference), &f.bins)
    });
    let max = shortest(min + step * n as f64, |mx| bins(step, mx).count() == n);
    Ok(bins(step, max))
}

/// The official DID partition h_j = min + (j/N)^1.5·(max − min), j = 0..N−1, read back.
fn height_bins(f: &FrustumBuffer) -> Result<HeightBins> {
    let n = f.bins.len();
    if n < 2 {
        return Err(PipelineError::invalid(format!(
            "`{}` has one height bin: its range is not recorded (pass --config)",
            f.name
        )));
    }
    let alpha = 1.5;
    let min = shortest(f.bins[0], |m| close(m, f.bins[0]));
    let bins = |max: f64| HeightBins {
        min,
        max,
        count: n,
        alpha,
    };
    let estimate = min + (f.bins[1] - f.bins[0]) * (n as f64).powf(alpha);
    let max = shortest(estimate, |mx| {
        all_close(&bins(mx).values(Convention::Reference), &f.bins)
    });
    Ok(bins(max))
}

/// The largest |a − b| over two value lists (∞ when their lengths differ).
fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    a.iter().zip(b).fold(0.0, |m, (x, y)| m.max((x - y).abs()))
}

/// Buffer values are float32: a config matches when it reproduces them to this (metres or
/// pixels; f32 rounding of values below 1000 is < 1e-4).
const BUFFER_TOL: f64 = 1e-3;

/// Which parts of the geometry [`check_geometry`] compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Geometry {
    Frustum,
    Grid,
    Both,
}

/// Checks the config's frustum (in the reference convention, which is how the buffers were
/// made) against the checkpoint's frustum buffers, and its grid against the voxel buffers.
pub fn check_geometry(
    cfg: &DetectorConfig,
    m: &Mapped,
    source: Source,
    parts: Geometry,
) -> Result<()> {
    let mut problems = Vec::new();
    if parts != Geometry::Grid {
        check_frustum(cfg, m, source, &mut problems)?;
    }
    if parts != Geometry::Frustum && source != Source::TorchvisionResNet {
        check_grid(cfg, m, &mut problems)?;
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(PipelineError::invalid(format!(
            "the checkpoint's geometry does not match the model config: {}",
            problems.join("; ")
        )))
    }
}

fn check_frustum(
    cfg: &DetectorConfig,
    m: &Mapped,
    source: Source,
    problems: &mut Vec<String>,
) -> Result<()> {
    let frustum = Frustum::new(&cfg.frustum, Convention::Reference)
        .map_err(|e| PipelineError::invalid(format!("model config: {e}")))?;
    let attrs: &[(&str, bool)] = match source {
        Source::CoBev => &[("frustum_depth", true), ("frustum_height", false)],
        Source::BevHeight => &[("frustum", false)],
        Source::TorchvisionResNet => &[],
    };
    for &(attr, depth) in attrs {
        let f = frustum_buffer(m, attr)?;
        let want = if depth {
            &frustum.depth
        } else {
            &frustum.height
        };
        let field = if depth {
            "frustum.depth"
        } else {
            "frustum.height"
        };
        if max_diff(&f.x, &frustum.u) > BUFFER_TOL || max_diff(&f.y, &frustum.v) > BUFFER_TOL {
            problems.push(format!(
                "`{}` is a {}×{} grid over a {}×{} input; the config's frustum.final_dim {:?} / \
                 downsample {} give {}×{}",
                f.name,
                f.y.len(),
                f.x.len(),
                f.y.last().map_or(0.0, |v| v + 1.0),
                f.x.last().map_or(0.0, |v| v + 1.0),
                cfg.frustum.final_dim,
                cfg.frustum.downsample,
                frustum.feat_h(),
                frustum.feat_w()
            ));
        }
        if max_diff(&f.bins, want) > BUFFER_TOL {
            problems.push(format!(
                "`{}` holds {} bins {}…{}; the config's {field} gives {} bins {}…{} in the \
                 reference convention",
                f.name,
                f.bins.len(),
                f.bins[0],
                f.bins[f.bins.len() - 1],
                want.len(),
                want.first().copied().unwrap_or(f64::NAN),
                want.last().copied().unwrap_or(f64::NAN)
            ));
        }
    }
    Ok(())
}

fn check_grid(cfg: &DetectorConfig, m: &Mapped, problems: &mut Vec<String>) -> Result<()> {
    let (lower, size, num) = voxel_buffers(m)?;
    let have = cfg.grid.size();
    // In the single-branch modes only the z range counts: BEVHeight's voxel pooling sums
    // every z cell into one BEV cell, as the project's full pillars do.
    let pillars = cfg.lifting.mode != LiftingMode::Hybrid;
    for (i, axis) in ["x", "y", "z"].iter().enumerate() {
        let b = [cfg.grid.x_bound, cfg.grid.y_bound, cfg.grid.z_bound][i];
        let upper = lower[i] + size[i] * num[i] as f64;
        let fits = if pillars && i == 2 {
            (b[0] - lower[i]).abs() <= BUFFER_TOL && (b[1] - upper).abs() <= BUFFER_TOL
        } else {
            (b[0] - lower[i]).abs() <= BUFFER_TOL
                && (b[2] - size[i]).abs() <= BUFFER_TOL
                && have[i] == num[i]
        };
        if !fits {
            problems.push(format!(
                "the voxel buffers (`{p}backbone.voxel_size` / `voxel_coord` / `voxel_num`) \
                 give {axis} from {} in {} cells of {}; the config's grid.{axis}_bound {:?} \
                 gives {} cells",
                lower[i],
                num[i],
                size[i],
                b,
                have[i],
                p = m.prefix
            ));
        }
    }
    Ok(())
}

/// (lower corner, cell size, cells) per axis from the voxel buffers:
/// lower = voxel_coord − voxel_size / 2 (how `openocc_voxel_pooling` computes it).
fn voxel_buffers(m: &Mapped) -> Result<([f64; 3], [f64; 3], [usize; 3])> {
    let get = |attr: &str| -> Result<Vec<f64>> {
        let name = format!("{}backbone.{attr}", m.prefix);
        let t = m.buffers.get(attr).ok_or_else(|| {
            PipelineError::invalid(format!(
                "`{name}` is missing: the voxel buffers tell the BEV grid"
            ))
        })?;
        let v = f64s(t)?;
        if v.len() != 3 || v.iter().any(|x| !x.is_finite()) {
            return Err(PipelineError::invalid(format!(
                "`{name}` is {v:?}, not three finite values (x, y, z)"
            )));
        }
        Ok(v)
    };
    let (size, coord, num) = (get("voxel_size")?, get("voxel_coord")?, get("voxel_num")?);
    let mut out = ([0.0; 3], [0.0; 3], [0usize; 3]);
    for i in 0..3 {
        if size[i] <= 0.0 || num[i] < 1.0 || num[i].fract() != 0.0 {
            return Err(PipelineError::invalid(format!(
                "the voxel buffers give axis {i} {} cells of {}: not a grid",
                num[i], size[i]
            )));
        }
        let lower = coord[i] - size[i] / 2.0;
        out.0[i] = shortest(lower, |v| close(v, lower));
        out.1[i] = shortest(size[i], |v| close(v, size[i]));
        out.2[i] = num[i] as usize;
    }
    Ok(out)
}

/// ResNet depths by (blocks per stage, bottleneck): mmdet's and torchvision's tables.
const RESNETS: [(usize, [usize; 4], bool); 5] = [
    (18, [2, 2, 2, 2], false),
    (34, [3, 4, 6, 3], false),
    (50, [3, 4, 6, 3], true),
    (101, [3, 4, 23, 3], true),
    (152, [3, 8, 36, 3], true),
];

fn image_backbone_depth(m: &Mapped, source: Source) -> Result<usize> {
    let p = super::IMG_BACKBONE_PREFIX;
    let blocks = m.blocks_per_stage(p);
    let bottleneck = m.weights.contains_key(&format!("{p}layer1.0.conv3.weight"));
    RESNETS
        .iter()
        .find(|(_, b, bn)| blocks == b.as_slice() && *bn == bottleneck)
        .map(|r| r.0)
        .ok_or_else(|| {
            PipelineError::invalid(format!(
                "the image backbone (`{}`) has {blocks:?} blocks per stage{}: not a ResNet \
                 18/34/50/101/152",
                m.official_name(p, source).trim_end_matches('.'),
                if bottleneck { " (bottleneck)" } else { "" }
            ))
        })
}

/// Everything a Lightning checkpoint of the official code implies (see the module docs).
pub fn derive_config(
    m: &Mapped,
    source: Source,
    hp: &Hparams,
    name: String,
    warnings: &mut Vec<String>,
) -> Result<DetectorConfig> {
    let mut cfg = DetectorConfig {
        name,
        convention: Convention::Reference,
        box_convention: BoxConvention::ReferenceDxW,
        ..DetectorConfig::default()
    };
    cfg.image.channel_order = ChannelOrder::Bgr;
    cfg.fusion.cfs_variant = CfsVariant::Reference;
    cfg.lifting.mode = match source {
        Source::CoBev => LiftingMode::Hybrid,
        _ => LiftingMode::HeightOnly,
    };
    let dims = |name: &str, what: &str| m.dims(name, source, what);
    let mut note = |w: String| warnings.push(w);

    // Frustum (input size, stride, bins) from the buffers; the hyper-parameters' exact
    // decimals where they reproduce them.
    let (frustum_attr, height_attr) = match source {
        Source::CoBev => (Some("frustum_depth"), "frustum_height"),
        _ => (None, "frustum"),
    };
    let fh = frustum_buffer(m, height_attr)?;
    let (final_dim, downsample) = image_size(&fh)?;
    cfg.frustum.final_dim = final_dim;
    cfg.frustum.downsample = downsample;
    cfg.frustum.height = height_bins(&fh)?;
    if let Some(attr) = frustum_attr {
        cfg.frustum.depth = depth_bins(&frustum_buffer(m, attr)?)?;
    }
    let (d_key, h_key) = match source {
        Source::CoBev => ("backbone_conf.d_bound", "backbone_conf.height_bound"),
        _ => ("", "backbone_conf.d_bound"),
    };
    if let Some([lo, hi, n]) = hp.bound(h_key)? {
        let alt = HeightBins {
            min: lo,
            max: hi,
            count: n as usize,
            alpha: 1.5,
        };
        prefer(
            &mut cfg,
            &mut note,
            (m, source, Geometry::Frustum),
            h_key,
            |c| c.frustum.height = alt,
        );
    }
    if !d_key.is_empty() {
        if let Some([lo, hi, step]) = hp.bound(d_key)? {
            let alt = DepthBins {
                min: lo,
                max: hi,
                step,
            };
            prefer(
                &mut cfg,
                &mut note,
                (m, source, Geometry::Frustum),
                d_key,
                |c| c.frustum.depth = alt,
            );
        }
    }
    // The BEV grid from the voxel buffers (the z range is one cell per pillar for BEVHeight).
    let (lower, size, num) = voxel_buffers(m)?;
    let bound = |i: usize| {
        let b = |upper: f64| [lower[i], upper, size[i]];
        let upper = shortest(lower[i] + size[i] * num[i] as f64, |u| {
            let g = cobev_model::config::GridConfig {
                x_bound: b(u),
                ..cobev_model::config::GridConfig::default()
            };
            g.validate().is_ok() && g.size()[0] == num[i]
        });
        b(upper)
    };
    cfg.grid.x_bound = bound(0);
    cfg.grid.y_bound = bound(1);
    cfg.grid.z_bound = bound(2);
    let hp_grid = (
        hp.bound("backbone_conf.x_bound")?,
        hp.bound("backbone_conf.y_bound")?,
        hp.bound("backbone_conf.z_bound")?,
    );
    if let (Some(x), Some(y), Some(z)) = hp_grid {
        prefer(
            &mut cfg,
            &mut note,
            (m, source, Geometry::Grid),
            "backbone_conf.x/y/z_bound",
            |c| {
                c.grid.x_bound = x;
                c.grid.y_bound = y;
                c.grid.z_bound = z;
            },
        );
    }

    // Image backbone and neck.
    cfg.backbone.depth = image_backbone_depth(m, source)?;
    if let Some(d) = hp.usize("backbone_conf.img_backbone_conf.depth")? {
        if d != cfg.backbone.depth {
            note(format!(
                "hyper_parameters say a ResNet-{d} image backbone, the weights are a ResNet-{}",
                cfg.backbone.depth
            ));
        }
    }
    if let Some(f) = hp.get("backbone_conf.img_backbone_conf.frozen_stages") {
        match f.as_i64().filter(|v| (-1..=4).contains(v)) {
            Some(v) => cfg.backbone.frozen_stages = v as i32,
            None => {
                return Err(Hparams::bad(
                    "backbone_conf.img_backbone_conf.frozen_stages",
                    f,
                    "an integer in [-1, 4]",
                ))
            }
        }
    }
    if let Some(b) = hp.bool("backbone_conf.img_backbone_conf.norm_eval")? {
        cfg.backbone.norm_eval = b;
    }
    let mut strides = Vec::new();
    let mut outs = Vec::new();
    for i in 0..4 {
        // SECONDFPN level i (stride 4·2^i) lands on the stride-`downsample` map.
        let s = (4usize << i) as f64 / downsample as f64;
        let w = dims(
            &format!("{}deblocks.{i}.0.weight", super::IMG_NECK_PREFIX),
            "the image neck's channels",
        )?;
        if w.len() != 4 {
            return Err(PipelineError::invalid(format!(
                "`{}` is {w:?}, not a 2-D (transposed) convolution",
                m.official_name(
                    &format!("{}deblocks.{i}.0.weight", super::IMG_NECK_PREFIX),
                    source
                )
            )));
        }
        // Conv2d weights are [out, in, k, k], ConvTranspose2d [in, out, k, k].
        let out = if s >= 1.0 { w[1] } else { w[0] };
        strides.push(s);
        outs.push(out);
    }
    cfg.image_neck.upsample_strides = strides;
    cfg.image_neck.out_channels = outs;

    // DepthHeightNet / HeightNet.
    let l = super::PROJECT_LIFTING_PREFIX;
    cfg.lifting.mid_channels = dims(&format!("{l}reduce_conv.0.weight"), "mid_channels")?[0];
    cfg.lifting.context_channels =
        dims(&format!("{l}context_conv.weight"), "the context channels")?[0];
    let n_h = dims(&format!("{l}height_layer.weight"), "the height bins")?[0];
    if n_h != cfg.frustum.height.count {
        return Err(PipelineError::invalid(format!(
            "`{}` predicts {n_h} height bins, the frustum buffer has {}",
            m.official_name(&format!("{l}height_layer.weight"), source),
            cfg.frustum.height.count
        )));
    }
    match source {
        Source::CoBev => {
            let name = format!("{l}depth_conv.5.weight");
            let n_d = dims(&name, "the depth bins")?[0];
            if n_d != cfg.frustum.depth.count() {
                return Err(PipelineError::invalid(format!(
                    "`{}` predicts {n_d} depth bins, the frustum buffer has {}",
                    m.official_name(&name, source),
                    cfg.frustum.depth.count()
                )));
            }
        }
        _ => {
            if num[2] != 1 {
                note(format!(
                    "the BEVHeight voxel grid has {} z cells; the height-only model pools full \
                     pillars over z {:?}",
                    num[2], cfg.grid.z_bound
                ));
            }
        }
    }
    if source == Source::CoBev {
        fusion(&mut cfg, m, source, hp, &mut note)?;
    }

    // BEV encoder: trunk widths and depth from the trunk, strides from the neck's kernels
    // (ConvTranspose2d with k = s = the level's stride, level 0 being the trunk's input).
    let t = super::BEV_TRUNK_PREFIX;
    cfg.bev_encoder.base_channels = dims(&format!("{t}conv1.weight"), "the BEV trunk's width")?[0];
    let blocks = m.blocks_per_stage(t);
    cfg.bev_encoder.depth = if blocks.iter().all(|&b| b == 2) {
        18
    } else if blocks.as_slice() == &[3, 4, 6, 3][..blocks.len().min(4)] {
        34
    } else {
        return Err(PipelineError::invalid(format!(
            "the BEV trunk (`{}`) has {blocks:?} blocks per stage: not a ResNet-18/34",
            m.official_name(t, source).trim_end_matches('.')
        )));
    };
    let mut level = Vec::new();
    let mut neck_out = Vec::new();
    for i in 0..=blocks.len() {
        let name = format!("{}deblocks.{i}.0.weight", super::BEV_NECK_PREFIX);
        let w = dims(&name, "the BEV neck's strides and channels")?;
        if w.len() != 4 {
            return Err(PipelineError::invalid(format!(
                "`{}` is {w:?}, not a transposed convolution",
                m.official_name(&name, source)
            )));
        }
        level.push(w[2]);
        neck_out.push(w[1]);
    }
    let mut trunk_strides = Vec::new();
    for i in 1..level.len() {
        let prev = if i == 1 { 2 } else { level[i - 1] };
        if level[i] == 0
            || prev == 0
            || level[i] % prev != 0
            || !(1..=2).contains(&(level[i] / prev))
        {
            return Err(PipelineError::invalid(format!(
                "the BEV neck's kernels {level:?} are not the strides of a trunk with a stride-2 \
                 stem and stages of stride 1 or 2"
            )));
        }
        trunk_strides.push(level[i] / prev);
    }
    cfg.bev_encoder.strides = trunk_strides;
    cfg.bev_encoder.neck_out_channels = neck_out;

    // CenterHead.
    let h = super::HEAD_PREFIX;
    cfg.head.share_conv_channels = dims(
        &format!("{h}shared_conv.conv.weight"),
        "share_conv_channels",
    )?[0];
    let reg = dims(&format!("{h}task_heads.0.reg.1.weight"), "final_kernel")?;
    if reg.len() != 4 {
        return Err(PipelineError::invalid(format!(
            "`{}` is {reg:?}, not a 2-D convolution",
            m.official_name(&format!("{h}task_heads.0.reg.1.weight"), source)
        )));
    }
    cfg.head.final_kernel = reg[2];
    cfg.head.head_conv = dims(&format!("{h}task_heads.0.reg.0.conv.weight"), "head_conv")?[0];
    cfg.head.velocity = m.has_prefix(&format!("{h}task_heads.0.vel."));
    let mut counts = Vec::new();
    while m.has_prefix(&format!("{h}task_heads.{}.", counts.len())) {
        let t = counts.len();
        counts.push(
            dims(
                &format!("{h}task_heads.{t}.heatmap.1.weight"),
                "the task's class count",
            )?[0],
        );
    }
    cfg.head.tasks = match hp.tasks()? {
        Some(t) if t.iter().map(Vec::len).eq(counts.iter().copied()) => t,
        found => {
            let default = nuscenes_tasks();
            if let Some(t) = found {
                note(format!(
                    "hyper_parameters.head_conf.tasks have {:?} classes per task, the heads {counts:?}: ignored",
                    t.iter().map(Vec::len).collect::<Vec<_>>()
                ));
            }
            if default.iter().map(Vec::len).eq(counts.iter().copied()) {
                note("class names not recorded: the reference's six nuScenes tasks, which have these class counts".into());
                default
            } else {
                return Err(PipelineError::invalid(format!(
                    "the head has {counts:?} classes per task and the checkpoint names none of \
                     them (no hyper_parameters.head_conf.tasks): pass --config"
                )));
            }
        }
    };
    if let Some(b) = hp.f64("head_conf.separate_head.init_bias")? {
        cfg.head.init_bias = b;
    }
    if let Some(f) = hp.usize("head_conf.train_cfg.out_size_factor")? {
        cfg.head.out_size_factor = f;
    }
    targets_and_decode(&mut cfg, hp, counts.len(), &mut note)?;
    cfg.validate().map_err(|e| {
        PipelineError::invalid(format!(
            "the model config the checkpoint implies is not valid: {e}"
        ))
    })?;
    Ok(cfg)
}

/// Applies a hyper-parameter alternative when the result still reproduces the buffers
/// (typically the same bins with exact decimals); otherwise notes the disagreement.
fn prefer(
    cfg: &mut DetectorConfig,
    note: &mut impl FnMut(String),
    (m, source, parts): (&Mapped, Source, Geometry),
    what: &str,
    apply: impl FnOnce(&mut DetectorConfig),
) {
    let mut alt = cfg.clone();
    apply(&mut alt);
    if alt.frustum.validate().is_ok() && alt.grid.validate().is_ok() {
        match check_geometry(&alt, m, source, parts) {
            Ok(()) => *cfg = alt,
            Err(e) => note(format!(
                "hyper_parameters.{what} disagree with the buffers; the buffers are used ({e})"
            )),
        }
    } else {
        note(format!(
            "hyper_parameters.{what} are not a valid frustum or grid: ignored"
        ));
    }
}

/// The fusion module the keys under `backbone.depth_height_feature_fuse.` belong to.
fn fusion(
    cfg: &mut DetectorConfig,
    m: &Mapped,
    source: Source,
    hp: &Hparams,
    note: &mut impl FnMut(String),
) -> Result<()> {
    let f = super::FUSION_PREFIX;
    let c = cfg.lifting.context_channels;
    let has = |p: &str| m.has_prefix(&format!("{f}{p}"));
    let method = if has("vis_enc.") {
        FusionMethod::VisFuser
    } else if has("cbam3d_fusion.ChannelGate3d.") {
        let out = format!("{f}cbam3d_fusion.ChannelGate3d.mlp.3.weight");
        let fc1 = format!("{f}cbam3d_fusion.ChannelGate3d.mlp.1.weight");
        let w3 = m.dims(&out, source, "which CBAM the fuser has")?;
        if w3.first() != Some(&c) {
            return Err(PipelineError::invalid(format!(
                "`{}` gates {:?} channels: a CBAMFusionV2 (fusion_method 'cbamv2', a full CBAM \
                 over 2C channels), which this project does not build; CFSFusion gates C = {c}",
                m.official_name(&out, source),
                w3.first()
            )));
        }
        let hidden = m.dims(&fc1, source, "CFS's reduction ratio")?[0];
        let gate = 2 * c;
        // hidden = 2C // r (integer division): 10 (the official default) when it fits.
        let r = std::iter::once(10)
            .chain(1..=gate)
            .find(|r| gate / r == hidden)
            .ok_or_else(|| {
                PipelineError::invalid(format!(
                    "`{}` has {hidden} hidden units: no reduction ratio r gives 2C // r = \
                     {hidden} for 2C = {gate}",
                    m.official_name(&fc1, source)
                ))
            })?;
        cfg.fusion.cfs_reduction_ratio = r;
        FusionMethod::Cfs
    } else if has("axial_fusion.") {
        return Err(PipelineError::invalid(
            "the fuser is an AxialAttFusion (fusion_method 'axial'), which this project does \
             not build",
        ));
    } else if has("fc.") && has("img_enc.") {
        FusionMethod::Ca3d
    } else if has("volume_pp.") {
        let w = m.dims(
            &format!("{f}volume_pp.model.0.conv1.weight"),
            source,
            "whether the fuser adds or concatenates",
        )?;
        if w.first() == Some(&(2 * c)) {
            FusionMethod::Concat
        } else {
            FusionMethod::Add
        }
    } else {
        return Err(PipelineError::invalid(format!(
            "no fusion module: nothing under `{}{f}` (LSSFPNHD3DAblations builds none for a \
             fusion_method it does not know, and that model cannot run)",
            m.prefix
        )));
    };
    cfg.fusion.method = method;
    let official = match method {
        FusionMethod::Add => "add",
        FusionMethod::Concat => "cat",
        FusionMethod::Ca3d => "channel",
        FusionMethod::Cfs => "cbam",
        _ => "",
    };
    if let Some(s) = hp.str("backbone_conf.fusion_method")? {
        if !official.is_empty() && s != official {
            note(format!(
                "hyper_parameters.backbone_conf.fusion_method = {s:?}, the weights are a {method:?} fuser ({official:?})"
            ));
        }
    }
    Ok(())
}

/// Targets, loss weights and box decoding: only the hyper-parameters record them.
fn targets_and_decode(
    cfg: &mut DetectorConfig,
    hp: &Hparams,
    tasks: usize,
    note: &mut impl FnMut(String),
) -> Result<()> {
    let code = cfg.head.code_size();
    if let Some(v) = hp.usize("head_conf.train_cfg.max_objs")? {
        cfg.targets.max_objs = v;
    }
    if let Some(v) = hp.f64("head_conf.train_cfg.gaussian_overlap")? {
        cfg.targets.gaussian_overlap = v;
    }
    if let Some(v) = hp.usize("head_conf.train_cfg.min_radius")? {
        cfg.targets.min_radius = v;
    }
    if let Some(w) = hp.f64s("head_conf.train_cfg.code_weights", None)? {
        if w.len() == code {
            cfg.loss.code_weights = w;
        } else {
            note(format!(
                "hyper_parameters.head_conf.train_cfg.code_weights has {} weights, the head's \
                 boxes {code}: the defaults are used",
                w.len()
            ));
        }
    }
    cfg.loss.code_weights.truncate(code);
    if let Some(v) = hp.f64("head_conf.loss_bbox.loss_weight")? {
        cfg.loss.bbox_weight = v;
    }
    if let Some(v) = hp.f64s("head_conf.bbox_coder.post_center_range", Some(6))? {
        cfg.decode.post_center_range = [v[0], v[1], v[2], v[3], v[4], v[5]];
    }
    if let Some(v) = hp.usize("head_conf.bbox_coder.max_num")? {
        cfg.decode.max_num = v;
    }
    if let Some(v) = hp.f64("head_conf.test_cfg.score_threshold")? {
        cfg.decode.score_threshold = v;
    } else if let Some(v) = hp.f64("head_conf.bbox_coder.score_threshold")? {
        cfg.decode.score_threshold = v;
    }
    if let Some(v) = hp.usize("head_conf.test_cfg.post_max_size")? {
        cfg.decode.post_max_size = v;
    }
    match hp.f64s("head_conf.test_cfg.min_radius", None)? {
        Some(r) if r.len() == tasks => cfg.decode.nms_min_radius = r,
        Some(r) => {
            return Err(PipelineError::invalid(format!(
                "hyper_parameters.head_conf.test_cfg.min_radius has {} radii for {tasks} tasks",
                r.len()
            )))
        }
        None if cfg.decode.nms_min_radius.len() == tasks => {
            if hp.present() {
                note("no hyper_parameters.head_conf.test_cfg.min_radius: the reference's circle-NMS radii".into());
            }
        }
        None => {
            return Err(PipelineError::invalid(format!(
                "the head has {tasks} tasks and the checkpoint records no circle-NMS radius per \
                 task (hyper_parameters.head_conf.test_cfg.min_radius): pass --config"
            )))
        }
    }
    Ok(())
}

/// What the official model computes that a given config may set otherwise: a list of
/// `field = value (the checkpoint's: value)` for each difference (warnings, not errors: the
/// weights load either way, e.g. to fine-tune the paper's variant from reference weights).
pub fn convention_differences(cfg: &DetectorConfig, implied: &DetectorConfig) -> Vec<String> {
    let mut out = Vec::new();
    let mut cmp = |field: &str, a: String, b: String| {
        if a != b {
            out.push(format!("{field} = {a} (the official code computes {b})"));
        }
    };
    cmp(
        "convention",
        format!("{:?}", cfg.convention),
        format!("{:?}", implied.convention),
    );
    cmp(
        "box_convention",
        format!("{:?}", cfg.box_convention),
        format!("{:?}", implied.box_convention),
    );
    if cfg.fusion.method == FusionMethod::Cfs {
        cmp(
            "fusion.cfs_variant",
            format!("{:?}", cfg.fusion.cfs_variant),
            format!("{:?}", implied.fusion.cfs_variant),
        );
    }
    cmp(
        "image.channel_order",
        format!("{:?}", cfg.image.channel_order),
        format!("{:?}", implied.image.channel_order),
    );
    cmp(
        "lifting.camera_norm",
        format!("{:?}", cfg.lifting.camera_norm),
        format!("{:?}", implied.lifting.camera_norm),
    );
    out
}
