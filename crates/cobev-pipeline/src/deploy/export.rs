//! Deployment bundles (`cobev export`, `cobev infer`).
//!
//! ```text
//! BUNDLE/
//!   bundle.json                format, weight dtype, source checkpoint, config fingerprint,
//!                              the folded (conv, BatchNorm) pairs, the unfolded BatchNorms,
//!                              the fixed camera (if any), the benchmark export
//!   model.json                 the DetectorConfig
//!   weights.safetensors        every weight with BatchNorm folded into its convolution
//!                              (f32, or f16 with --f16); folded BatchNorms have no entries
//!   camera_tables.safetensors  with a fixed camera: the voxel index of every depth- and
//!                              height-frustum point (u32 `depth_index`, `height_index`)
//! ```
//!
//! **Folding.** Every BatchNorm that directly follows a 2-D convolution (or transposed
//! convolution) in the image backbone, the image neck, the lifting network, the BEV encoder and
//! the head is folded ([`crate::deploy::bn_fold`]): the convolution gets `W·s` and the bias
//! `(b − μ)·s + β`. The 3-D fusion encoders keep their BatchNorms (their modules do not expose
//! the layers), as does the BatchNorm1d on the camera vector (no convolution before it); both
//! are listed in `bundle.json`.
//!
//! **Running a bundle.** [`load_bundle`] builds the detector of `model.json` and sets each
//! folded pair's convolution to the folded weight and its BatchNorm to the folded bias with unit
//! scale (γ = 1, μ = 0, σ² = 1 − ε), so the network computes `W′∗x + b′`. With camera tables
//! the planner's index for that camera is checked against them and cached once, so frames of
//! the fixed camera run without per-frame geometry.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor, TensorId};
use candle_nn::VarMap;
use cobev_data::augmentation::augment::BdaParams;
use cobev_data::frames::CameraCalib;
use cobev_model::batch::SampleAugmentation;
use cobev_model::config::DetectorConfig;
use cobev_model::detector::Detector;
use cobev_model::image::backbone::{ResBlock, ResNet};
use cobev_model::image::neck::{Resample, SecondFpn};
use cobev_model::lifting::lifting_geometry::LiftingCamera;
use cobev_model::nn::{BatchNorm, Conv2d};
use serde::{Deserialize, Serialize};

use crate::deploy::bn_fold::{fold_conv_bn, BnParams};
use crate::error::{PipelineError, Result};
use crate::training::checkpoint::{self, load_tensors, varmap_tensors};

pub const BUNDLE_FORMAT: &str = "cobev-bundle/1";
pub const BUNDLE_INFO: &str = "bundle.json";
pub const BUNDLE_MODEL: &str = "model.json";
pub const BUNDLE_WEIGHTS: &str = "weights.safetensors";
pub const BUNDLE_TABLES: &str = "camera_tables.safetensors";

/// One folded (convolution, BatchNorm) pair, by parameter prefix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FoldPair {
    pub conv: String,
    pub bn: String,
    pub eps: f64,
    /// Output-channel axis of the convolution weight (0, or 1 for a transposed convolution).
    pub out_axis: usize,
    /// Whether the convolution has its own bias parameter.
    pub conv_bias: bool,
}

/// A fixed camera: intrinsics at the original resolution, camera → ego, image size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    pub k: [[f64; 3]; 3],
    pub cam2ego: [[f64; 4]; 4],
    pub image_size: (u32, u32),
}

impl CameraSpec {
    pub fn from_calib(c: &CameraCalib) -> Self {
        CameraSpec {
            k: std::array::from_fn(|r| std::array::from_fn(|col| c.k[(r, col)])),
            cam2ego: std::array::from_fn(|r| std::array::from_fn(|col| c.cam2ego[(r, col)])),
            image_size: c.image_size,
        }
    }

    pub fn calib(&self) -> CameraCalib {
        CameraCalib {
            k: nalgebra::Matrix3::from_fn(|r, c| self.k[r][c]),
            cam2ego: nalgebra::Matrix4::from_fn(|r, c| self.cam2ego[r][c]),
            image_size: self.image_size,
        }
    }
}

/// `bundle.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BundleInfo {
    pub format: String,
    /// `f32` or `f16`.
    pub dtype: String,
    pub source_checkpoint: String,
    /// [`checkpoint::fingerprint`] of `model.json`'s config: loading checks it, so an edited
    /// model.json (or bundle.json) is noticed.
    pub config_hash: String,
    pub folded: Vec<FoldPair>,
    /// BatchNorms kept as they are (prefixes).
    pub unfolded_batchnorms: Vec<String>,
    pub camera: Option<CameraSpec>,
    /// Benchmark whose KITTI export `cobev infer` writes (class map, score threshold).
    pub protocol: String,
}

fn var_names(vm: &VarMap) -> HashMap<TensorId, String> {
    varmap_tensors(vm)
        .into_iter()
        .map(|(n, t)| (t.id(), n))
        .collect()
}

struct Collector<'a> {
    names: &'a HashMap<TensorId, String>,
    pairs: Vec<FoldPair>,
    missing: Vec<String>,
}

impl Collector<'_> {
    fn prefix(&self, t: &Tensor, suffix: &str) -> Option<String> {
        self.names
            .get(&t.id())
            .and_then(|n| n.strip_suffix(suffix).map(String::from))
    }

    fn add(&mut self, w: &Tensor, b: Option<&Tensor>, bn: &BatchNorm, out_axis: usize) {
        match (
            self.prefix(w, ".weight"),
            self.prefix(bn.running_mean(), ".running_mean"),
        ) {
            (Some(conv), Some(bnp)) => self.pairs.push(FoldPair {
                conv,
                bn: bnp,
                eps: bn.config().eps,
                out_axis,
                conv_bias: b.is_some(),
            }),
            _ => self.missing.push(format!("{:?}", w.dims())),
        }
    }

    fn conv(&mut self, c: &Conv2d, bn: &BatchNorm) {
        self.add(c.weight(), c.bias(), bn, 0);
    }

    fn resnet(&mut self, r: &ResNet) {
        self.conv(&r.conv1, &r.bn1);
        for layer in &r.layers {
            for b in &layer.blocks {
                match b {
                    ResBlock::Basic(b) => {
                        self.conv(&b.conv1, &b.bn1);
                        self.conv(&b.conv2, &b.bn2);
                        if let Some(d) = &b.downsample {
                            self.conv(&d.conv, &d.bn);
                        }
                    }
                    ResBlock::Bottleneck(b) => {
                        self.conv(&b.conv1, &b.bn1);
                        self.conv(&b.conv2, &b.bn2);
                        self.conv(&b.conv3, &b.bn3);
                        if let Some(d) = &b.downsample {
                            self.conv(&d.conv, &d.bn);
                        }
                    }
                }
            }
        }
    }

    fn neck(&mut self, n: &SecondFpn) {
        for d in &n.deblocks {
            match &d.resample {
                Resample::Up(t) => self.add(t.weight(), t.bias(), &d.bn, 1),
                Resample::Down(c) => self.conv(c, &d.bn),
            }
        }
    }
}

/// Every (convolution, BatchNorm) pair of the detector that is folded (see the module docs).
pub fn fold_pairs(det: &Detector, vm: &VarMap) -> Result<Vec<FoldPair>> {
    let names = var_names(vm);
    let mut c = Collector {
        names: &names,
        pairs: Vec::new(),
        missing: Vec::new(),
    };
    c.resnet(&det.img_backbone);
    c.neck(&det.img_neck);
    let net = &det.depth_height_net;
    c.conv(&net.reduce_conv, &net.reduce_bn);
    for b in [net.depth.as_ref(), net.height.as_ref()]
        .into_iter()
        .flatten()
    {
        for blk in &b.blocks {
            c.conv(&blk.conv1, &blk.bn1);
            c.conv(&blk.conv2, &blk.bn2);
            if let Some(d) = &blk.downsample {
                c.conv(&d.conv, &d.bn);
            }
        }
        for m in &b.aspp.aspp {
            c.conv(&m.atrous_conv, &m.bn);
        }
        c.conv(&b.aspp.gap_conv, &b.aspp.gap_bn);
        c.conv(&b.aspp.conv1, &b.aspp.bn1);
    }
    c.resnet(&det.bev_encoder.trunk);
    c.neck(&det.bev_encoder.neck);
    c.conv(&det.head.shared_conv.conv, &det.head.shared_conv.bn);
    for t in &det.head.task_heads {
        for br in &t.branches {
            c.conv(&br.hidden.conv, &br.hidden.bn);
        }
    }
    if !c.missing.is_empty() {
        return Err(PipelineError::invalid(format!(
            "export: {} convolution/BatchNorm pairs have parameters outside the VarMap",
            c.missing.len()
        )));
    }
    Ok(c.pairs)
}

fn bn_params(t: &HashMap<String, Tensor>, p: &FoldPair) -> Result<BnParams> {
    let get = |k: &str| {
        t.get(&format!("{}.{k}", p.bn)).cloned().ok_or_else(|| {
            PipelineError::invalid(format!("export: `{}.{k}` is not in the checkpoint", p.bn))
        })
    };
    Ok(BnParams {
        gamma: t.get(&format!("{}.weight", p.bn)).cloned(),
        beta: t.get(&format!("{}.bias", p.bn)).cloned(),
        mean: get("running_mean")?,
        var: get("running_var")?,
        eps: p.eps,
    })
}

fn bn_keys(prefix: &str) -> [String; 4] {
    ["weight", "bias", "running_mean", "running_var"].map(|k| format!("{prefix}.{k}"))
}

/// Options of [`export`].
#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub camera: Option<CameraCalib>,
    pub f16: bool,
    pub protocol: cobev_eval::Protocol,
}

/// The voxel index tables of a fixed camera at test time (ida of its image size, bda = I).
pub fn camera_tables(det: &Detector, calib: &CameraCalib) -> Result<(Vec<u32>, Vec<u32>)> {
    let aug = SampleAugmentation::test_time(calib.image_size, det.config());
    let cam = LiftingCamera::new(
        calib.clone(),
        aug.ida.matrix(),
        BdaParams::IDENTITY.matrix(),
    )
    .map_err(|e| PipelineError::invalid(format!("camera: {e}")))?;
    Ok((
        det.planner.depth_index(&cam),
        det.planner.height_index(&cam),
    ))
}

/// Writes a bundle of checkpoint `ckpt` (a detector of `cfg`) to `out` (atomically).
pub fn export(
    ckpt: &Path,
    cfg: &DetectorConfig,
    opts: &ExportOptions,
    out: &Path,
) -> Result<BundleInfo> {
    let (vm, det, _state) = crate::model::from_checkpoint(ckpt, cfg)?;
    let pairs = fold_pairs(&det, &vm)?;
    let mut tensors = varmap_tensors(&vm);
    let src = tensors.clone();
    for p in &pairs {
        let w = &src[&format!("{}.weight", p.conv)];
        let b = src.get(&format!("{}.bias", p.conv));
        let (w2, b2) = fold_conv_bn(w, b, &bn_params(&src, p)?, p.out_axis)?;
        tensors.insert(format!("{}.weight", p.conv), w2);
        tensors.insert(format!("{}.bias", p.conv), b2);
        for k in bn_keys(&p.bn) {
            tensors.remove(&k);
        }
    }
    let mut unfolded: Vec<String> = tensors
        .keys()
        .filter_map(|k| k.strip_suffix(".running_mean").map(String::from))
        .collect();
    unfolded.sort();
    if opts.f16 {
        for t in tensors.values_mut() {
            *t = t.to_dtype(DType::F16)?;
        }
    }
    let info = BundleInfo {
        format: BUNDLE_FORMAT.into(),
        dtype: if opts.f16 { "f16" } else { "f32" }.into(),
        source_checkpoint: checkpoint::resolve(ckpt)?.display().to_string(),
        config_hash: checkpoint::fingerprint(&config_value(cfg)?),
        folded: pairs,
        unfolded_batchnorms: unfolded,
        camera: opts.camera.as_ref().map(CameraSpec::from_calib),
        protocol: opts.protocol.name().to_string(),
    };
    let tables = match &opts.camera {
        Some(c) => Some(camera_tables(&det, c)?),
        None => None,
    };
    checkpoint::write_dir_atomic(out, |tmp| {
        candle_core::safetensors::save(&tensors, tmp.join(BUNDLE_WEIGHTS))?;
        if let Some((d, h)) = &tables {
            let mut t = HashMap::new();
            t.insert(
                "depth_index".to_string(),
                Tensor::from_slice(d, d.len(), &Device::Cpu)?,
            );
            t.insert(
                "height_index".to_string(),
                Tensor::from_slice(h, h.len(), &Device::Cpu)?,
            );
            candle_core::safetensors::save(&t, tmp.join(BUNDLE_TABLES))?;
        }
        let write = |name: &str, text: String| {
            let p = tmp.join(name);
            std::fs::write(&p, text).map_err(|e| cobev_data::DataError::io(&p, e).into())
        };
        write(BUNDLE_MODEL, cfg.to_json())?;
        write(
            BUNDLE_INFO,
            serde_json::to_string_pretty(&info).expect("json serialises"),
        )
    })?;
    Ok(info)
}

/// Writes a weights-only copy of checkpoint `ckpt` to `out` (a checkpoint folder without
/// optimizer state, usable with `cobev train --init-from` and every `--checkpoint` option),
/// with the weights in f16 when `f16` (half the size; BatchNorm statistics included).
pub fn export_weights_checkpoint(ckpt: &Path, f16: bool, out: &Path) -> Result<()> {
    let dir = checkpoint::resolve(ckpt)?;
    let mut state = checkpoint::read_state(&dir)?;
    let mut tensors = load_tensors(&dir.join(checkpoint::MODEL_FILE))?;
    if f16 {
        for t in tensors.values_mut() {
            *t = t.to_dtype(DType::F16)?;
        }
    }
    state.optimizer = None;
    checkpoint::write_dir_atomic(out, |tmp| {
        candle_core::safetensors::save(&tensors, tmp.join(checkpoint::MODEL_FILE))?;
        let p = tmp.join(checkpoint::STATE_FILE);
        let text = serde_json::to_string_pretty(&state).expect("json serialises");
        std::fs::write(&p, text).map_err(|e| cobev_data::DataError::io(&p, e).into())
    })
}

/// A loaded bundle, ready to run.
pub struct Bundle {
    pub dir: PathBuf,
    pub info: BundleInfo,
    pub model: DetectorConfig,
    pub varmap: VarMap,
    pub detector: Detector,
}

/// A config as the JSON value its fingerprint is taken of.
fn config_value(cfg: &DetectorConfig) -> Result<serde_json::Value> {
    serde_json::to_value(cfg).map_err(|e| PipelineError::invalid(format!("model config: {e}")))
}

/// Loads a bundle (see the module docs): strict on names and shapes, like checkpoints.
pub fn load_bundle(dir: &Path) -> Result<Bundle> {
    let info_path = dir.join(BUNDLE_INFO);
    if !info_path.is_file() {
        return Err(PipelineError::checkpoint(
            dir,
            format!("not a bundle folder: `{BUNDLE_INFO}` is missing"),
        ));
    }
    let text = cobev_data::error::read_text(&info_path)?;
    let info: BundleInfo = serde_json::from_str(&text).map_err(|e| {
        PipelineError::Data(cobev_data::DataError::parse(
            &info_path,
            e.line(),
            e.to_string(),
        ))
    })?;
    if info.format != BUNDLE_FORMAT {
        return Err(PipelineError::checkpoint(
            dir,
            format!(
                "format `{}`, this build reads `{BUNDLE_FORMAT}`",
                info.format
            ),
        ));
    }
    let model = DetectorConfig::from_json_file(dir.join(BUNDLE_MODEL))?;
    let hash = checkpoint::fingerprint(&config_value(&model)?);
    if hash != info.config_hash {
        return Err(PipelineError::checkpoint(
            &info_path,
            format!(
                "`config_hash` {} does not match {BUNDLE_MODEL} (fingerprint {hash}): one of \
                 them was edited after the export",
                info.config_hash
            ),
        ));
    }
    let (vm, det) = crate::model::build(&model, 0)?;
    let wpath = dir.join(BUNDLE_WEIGHTS);
    let file = load_tensors(&wpath)?;
    checkpoint::check_values(&file, &wpath)?;
    // Rebuild the checkpoint-shaped map: folded convs, unit-scale BatchNorms with the bias.
    let mut full: HashMap<String, Tensor> = file
        .iter()
        .map(|(k, t)| Ok((k.clone(), t.to_dtype(DType::F32)?)))
        .collect::<Result<_>>()?;
    let model_names: std::collections::HashSet<String> = varmap_tensors(&vm).into_keys().collect();
    for p in &info.folded {
        let bias_key = format!("{}.bias", p.conv);
        let b = full.remove(&bias_key).ok_or_else(|| {
            PipelineError::checkpoint(&wpath, format!("`{bias_key}` (a folded bias) is missing"))
        })?;
        let c = b.dim(0)?;
        if p.conv_bias {
            full.insert(bias_key, Tensor::zeros(c, DType::F32, &Device::Cpu)?);
        }
        let id = crate::deploy::bn_fold::identity_bn(c, p.eps, DType::F32)?;
        let [w, bb, m, v] = bn_keys(&p.bn);
        if model_names.contains(&w) {
            full.insert(w, id.gamma.expect("identity has γ"));
        }
        full.insert(bb, b);
        full.insert(m, id.mean);
        full.insert(v, id.var);
    }
    checkpoint::set_vars_strict(&vm, &full, &wpath)?;
    if let Some(cam) = &info.camera {
        let tp = dir.join(BUNDLE_TABLES);
        let t = load_tensors(&tp)?;
        let calib = cam.calib();
        let (d, h) = camera_tables(&det, &calib)
            .map_err(|e| PipelineError::checkpoint(&info_path, e.to_string()))?;
        for (name, want) in [("depth_index", &d), ("height_index", &h)] {
            let got: Vec<u32> = t
                .get(name)
                .ok_or_else(|| PipelineError::checkpoint(&tp, format!("`{name}` is missing")))?
                .to_vec1()?;
            if &got != want {
                return Err(PipelineError::checkpoint(
                    &tp,
                    format!(
                        "`{name}` does not match this build's lifting geometry for the bundle's \
                         camera (re-export the bundle)"
                    ),
                ));
            }
        }
        // Cache the camera's plan once: frames of the fixed camera then skip the geometry.
        let aug = SampleAugmentation::test_time(calib.image_size, &model);
        let lc = LiftingCamera::new(calib, aug.ida.matrix(), BdaParams::IDENTITY.matrix())
            .map_err(|e| PipelineError::checkpoint(&info_path, format!("camera: {e}")))?;
        det.planner.plans(std::slice::from_ref(&lc))?;
    }
    Ok(Bundle {
        dir: dir.to_path_buf(),
        info,
        model,
        varmap: vm,
        detector: det,
    })
}

/// Largest absolute difference between two runs' head outputs, per output name.
pub fn head_output_diff(
    a: &cobev_model::head::centerpoint_head::HeadOutput,
    b: &cobev_model::head::centerpoint_head::HeadOutput,
) -> Result<BTreeMap<String, f64>> {
    let mut out = BTreeMap::new();
    for (i, (x, y)) in a.tasks.iter().zip(&b.tasks).enumerate() {
        for (name, p, q) in [
            ("heatmap", &x.heatmap, &y.heatmap),
            ("reg", &x.reg, &y.reg),
            ("height", &x.height, &y.height),
            ("dim", &x.dim, &y.dim),
            ("rot", &x.rot, &y.rot),
        ] {
            let d = (p.to_dtype(DType::F64)? - q.to_dtype(DType::F64)?)?
                .abs()?
                .flatten_all()?
                .max(0)?
                .to_scalar::<f64>()?;
            out.insert(format!("task{i}.{name}"), d);
        }
    }
    Ok(out)
}

/// The camera of `cobev export --camera` / `cobev infer --camera`: a KITTI calib file (`P2`,
/// and `Tr_velo_to_cam` or a `denorm` file beside it via [`cobev_data::formats::kitti_layout`]) with the
/// image size given, or a frame id of a dataset (its calibration and image size).
pub fn camera_from_kitti(path: &Path, image_size: (u32, u32)) -> Result<CameraCalib> {
    let c = cobev_data::formats::kitti::read_calib(path)?;
    let k = c
        .k()
        .ok_or_else(|| cobev_data::DataError::invalid(path, "no P2 line"))?;
    // The image size comes from the command line: K must fit it, as it must fit a dataset
    // frame's image (`--image-size 1x1` with a 1920×1080 K is no camera).
    cobev_data::policy::check_intrinsics(&k, Some(image_size)).map_err(|e| {
        cobev_data::DataError::invalid(
            path,
            format!(
                "`P2` with --image-size {}x{}: {e}",
                image_size.0, image_size.1
            ),
        )
    })?;
    let ego2cam = cobev_data::formats::kitti_layout::ego2cam_of(&c).ok_or_else(|| {
        cobev_data::DataError::invalid(path, "no Tr_velo_to_cam line: the camera pose is unknown")
    })?;
    Ok(CameraCalib {
        k,
        cam2ego: cobev_data::frames::rigid_inverse(&ego2cam),
        image_size,
    })
}

/// The calibration of frame `id` of a dataset (read from its files; the image header gives the
/// size).
pub fn camera_of_frame(ds: &cobev_data::dataset::Dataset, id: &str) -> Result<CameraCalib> {
    use cobev_data::dataset::Source;
    if !ds.ids().iter().any(|i| i == id) {
        return Err(PipelineError::invalid(format!(
            "frame `{id}` is not in the split of {}",
            ds.source().root().display()
        )));
    }
    Ok(match ds.source() {
        Source::Dair(d) => d.calib(id)?,
        Source::Rope3d(d) => d.calib(id)?,
        Source::Kitti(d) => d.calib(id)?,
    })
}

/// What [`infer_images`] wrote for one image.
#[derive(Debug, Clone)]
pub struct InferredImage {
    pub image: PathBuf,
    pub rows: Vec<cobev_data::formats::kitti::KittiObject>,
    pub labels: PathBuf,
    pub overlay: PathBuf,
}

/// `cobev infer`: runs a bundle on images of its fixed camera (or of `calib`), writing
/// `<out>/<stem>.txt` (KITTI rows with scores, camera frame) and `<out>/<stem>.png` (the boxes
/// drawn on the image).
pub fn infer_images(
    bundle: &Bundle,
    images: &[PathBuf],
    calib: Option<&CameraCalib>,
    out: &Path,
) -> Result<Vec<InferredImage>> {
    use crate::evaluation::inference::{InferFrame, Predictor};
    use cobev_data::augmentation::perturb::CameraPerturbation;
    // Outputs are named by the image's file stem: two inputs with one stem would overwrite
    // each other's results.
    let mut stems: HashMap<String, &Path> = HashMap::new();
    for img in images {
        let stem = img
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| "image".into());
        if let Some(first) = stems.insert(stem.clone(), img) {
            return Err(PipelineError::invalid(format!(
                "{} and {} have the same file stem `{stem}`: their outputs {stem}.txt and \
                 {stem}.png would overwrite each other; run them separately (another --out)",
                first.display(),
                img.display()
            )));
        }
    }
    let base = match (calib, &bundle.info.camera) {
        (Some(c), _) => c.clone(),
        (None, Some(c)) => c.calib(),
        (None, None) => {
            return Err(PipelineError::invalid(
                "the bundle has no fixed camera: pass --camera (a KITTI calib file)",
            ))
        }
    };
    let protocol = cobev_eval::Protocol::parse(&bundle.info.protocol)
        .unwrap_or(cobev_eval::Protocol::DairV2xI);
    let classes = cobev_data::sample::ClassList::new(
        cobev_data::classes::ClassMap::preset("dair-train").expect("built-in preset"),
        bundle.model.head.class_names(),
    );
    let p = crate::model::DetectorPredictor::with_classes(&bundle.detector, classes, protocol, 1);
    std::fs::create_dir_all(out).map_err(|e| cobev_data::DataError::io(out, e))?;
    let mut written = Vec::new();
    for img_path in images {
        let image = cobev_data::formats::image_io::read_rgb(img_path)?;
        if image.dimensions() != base.image_size {
            return Err(cobev_data::DataError::invalid(
                img_path,
                format!(
                    "{}×{} image, the camera's calibration is for {}×{}",
                    image.width(),
                    image.height(),
                    base.image_size.0,
                    base.image_size.1
                ),
            )
            .into());
        }
        let stem = img_path
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| "image".into());
        let sample = cobev_data::sample::Sample {
            id: stem.clone(),
            ground: base.ground(),
            calib: base.clone(),
            image,
            objects: Vec::new(),
            points: None,
            depth_points: None,
        };
        let frame = InferFrame {
            index: written.len(),
            original_calib: base.clone(),
            perturbation: CameraPerturbation::IDENTITY,
            sample,
        };
        let rows = p
            .predict(std::slice::from_ref(&frame))?
            .pop()
            .unwrap_or_default();
        let labels = out.join(format!("{stem}.txt"));
        cobev_data::formats::kitti::write_labels(
            &labels,
            &rows,
            cobev_data::formats::kitti::Precision::Decimals(4),
        )?;
        let mut canvas = frame.sample.image.clone();
        let tilt = base.ground_tilt();
        for r in &rows {
            if let Some(cb) = r.cam_box() {
                let style = cobev_viz::BoxStyle::new(cobev_viz::class_color(&r.kind), 2.0);
                cobev_viz::draw_cam_box(&mut canvas, &base.k, &cb, &tilt, style);
            }
        }
        let overlay = out.join(format!("{stem}.png"));
        cobev_viz::save_png(&canvas, &overlay)?;
        written.push(InferredImage {
            image: img_path.clone(),
            rows,
            labels,
            overlay,
        });
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{open, write_dair};
    use crate::training::checkpoint::{CheckpointState, FORMAT};

    pub(crate) fn tiny() -> DetectorConfig {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.json");
        DetectorConfig::from_json_file(p).expect("configs/tiny.json")
    }

    /// A tiny detector whose BatchNorms have non-trivial statistics and affine parameters,
    /// saved as a weights-only checkpoint.
    fn checkpoint_with_stats(dir: &Path, cfg: &DetectorConfig) -> PathBuf {
        let (vm, _det) = crate::model::build(cfg, 3).unwrap();
        let mut rng = crate::training::init::var_rng(9, "bn");
        for (name, var) in vm.data().lock().unwrap().iter() {
            let (lo, up) = if name.ends_with("running_var") {
                (0.5, 2.0)
            } else if name.ends_with("running_mean") || name.ends_with(".bias") {
                (-0.3, 0.3)
            } else if name.ends_with(".weight") && var.rank() == 1 {
                (0.7, 1.3)
            } else {
                continue;
            };
            let v = crate::training::init::init_values(
                &candle_nn::Init::Uniform { lo, up },
                var.shape(),
                &mut rng,
            );
            let t = Tensor::from_vec(v, var.shape(), &Device::Cpu)
                .unwrap()
                .to_dtype(var.dtype())
                .unwrap();
            var.set(&t).unwrap();
        }
        let mj = serde_json::to_value(cfg).unwrap();
        let st = CheckpointState {
            format: FORMAT.into(),
            epoch: 0,
            batch_in_epoch: 0,
            global_step: 0,
            seed: 3,
            config_hash: checkpoint::fingerprint(&mj),
            model_config: mj,
            train_config: serde_json::Value::Null,
            optimizer: None,
            last_loss: None,
            progress: None,
        };
        let ck = dir.join("ck");
        checkpoint::save(&ck, &vm, None, &st).unwrap();
        ck
    }

    #[test]
    fn bundle_reproduces_the_checkpoint_and_its_camera_tables() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(&dir.path().join("data"), 2).unwrap();
        let cfg = tiny();
        let ck = checkpoint_with_stats(dir.path(), &cfg);
        let ds = open(&dir.path().join("data"), "train");
        let calib = ds.load(0).unwrap().calib;
        let out = dir.path().join("bundle");
        let info = export(
            &ck,
            &cfg,
            &ExportOptions {
                camera: Some(calib.clone()),
                f16: false,
                protocol: cobev_eval::Protocol::DairV2xI,
            },
            &out,
        )
        .unwrap();
        // Everything 2-D is folded; what is left is listed.
        assert!(info.folded.len() > 40, "{}", info.folded.len());
        assert!(info
            .unfolded_batchnorms
            .contains(&"backbone.depth_height_net.bn".to_string()));
        let w = load_tensors(&out.join(BUNDLE_WEIGHTS)).unwrap();
        assert!(!w.contains_key("backbone.img_backbone.bn1.running_mean"));
        assert!(w.contains_key("backbone.img_backbone.conv1.bias"));
        let b = load_bundle(&out).unwrap();
        assert_eq!(b.detector.planner.cached(), 1);

        // Same frames through the checkpoint and the bundle.
        let (_vm, det, _) = crate::model::from_checkpoint(&ck, &cfg).unwrap();
        let frames: Vec<crate::evaluation::inference::InferFrame> = (0..1)
            .map(|i| {
                let s = ds.load(i).unwrap();
                crate::evaluation::inference::InferFrame {
                    index: i,
                    original_calib: s.calib.clone(),
                    perturbation: cobev_data::augmentation::perturb::CameraPerturbation::IDENTITY,
                    sample: s,
                }
            })
            .collect();
        let p = crate::model::DetectorPredictor::new(&det, &ds, cobev_eval::Protocol::DairV2xI, 1);
        let batch = p.batch(&frames).unwrap();
        let a = det.forward(&batch, false).unwrap();
        let c = b.detector.forward(&batch, false).unwrap();
        let d = head_output_diff(&a, &c).unwrap();
        let worst = d.values().cloned().fold(0.0, f64::max);
        assert!(worst < 1e-4, "{d:?}");
        // The outputs are not trivially equal: the BatchNorm statistics matter.
        let (_vm0, plain) = crate::model::build(&cfg, 3).unwrap();
        let z = head_output_diff(&a, &plain.forward(&batch, false).unwrap()).unwrap();
        assert!(z.values().cloned().fold(0.0, f64::max) > 1e-2, "{z:?}");

        // f16 weights: the same up to half-precision rounding.
        let out16 = dir.path().join("bundle16");
        export(
            &ck,
            &cfg,
            &ExportOptions {
                camera: None,
                f16: true,
                protocol: cobev_eval::Protocol::DairV2xI,
            },
            &out16,
        )
        .unwrap();
        let b16 = load_bundle(&out16).unwrap();
        assert_eq!(b16.info.dtype, "f16");
        let d16 = head_output_diff(&a, &b16.detector.forward(&batch, false).unwrap()).unwrap();
        assert!(d16.values().cloned().fold(0.0, f64::max) < 0.05, "{d16:?}");

        // A tampered camera table (an index of 2^32 − 1, issue 24's input: it used to give 0
        // detections) is refused, naming the table.
        let tp = out.join(BUNDLE_TABLES);
        let mut t = load_tensors(&tp).unwrap();
        let mut idx: Vec<u32> = t["depth_index"].to_vec1().unwrap();
        // (u32::MAX is also the table's "dropped" mark: change a point that lands in the grid.)
        let kept = idx.iter().position(|&v| v != u32::MAX).unwrap();
        idx[kept] = u32::MAX;
        t.insert(
            "depth_index".into(),
            Tensor::new(idx.as_slice(), &Device::Cpu).unwrap(),
        );
        candle_core::safetensors::save(&t, &tp).unwrap();
        let e = load_bundle(&out).err().unwrap().to_string();
        assert!(
            e.contains("depth_index") && e.contains("does not match") && e.contains(BUNDLE_TABLES),
            "{e}"
        );
    }

    #[test]
    fn weights_only_f16_checkpoint_loads_as_a_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = tiny();
        let ck = checkpoint_with_stats(dir.path(), &cfg);
        let out = dir.path().join("w16");
        export_weights_checkpoint(&ck, true, &out).unwrap();
        let t = load_tensors(&out.join(checkpoint::MODEL_FILE)).unwrap();
        assert!(t.values().all(|x| x.dtype() == DType::F16));
        let (vm, _det, st) = crate::model::from_checkpoint(&out, &cfg).unwrap();
        assert!(st.optimizer.is_none());
        let (vm0, _, _) = crate::model::from_checkpoint(&ck, &cfg).unwrap();
        let (a, b) = (varmap_tensors(&vm), varmap_tensors(&vm0));
        let k = "backbone.img_backbone.conv1.weight";
        let d = (a[k].clone() - b[k].clone())
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d > 0.0 && d < 1e-2, "{d}");
    }

    /// `export --camera calib.txt --image-size W×H`: the size must be one K fits.
    #[test]
    fn a_calib_file_camera_must_fit_its_image_size() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calib.txt");
        let calib = cobev_data::formats::kitti_layout::kitti_calib_for(&CameraCalib::dair_like());
        cobev_data::formats::kitti::write_calib(&p, &calib, Default::default()).unwrap();
        let c = camera_from_kitti(&p, (1920, 1080)).unwrap();
        assert!((c.fx() - 2181.246).abs() < 1e-6);
        let e = camera_from_kitti(&p, (1, 1)).unwrap_err().to_string();
        assert!(
            e.contains("calib.txt") && e.contains("--image-size 1x1") && e.contains("cx"),
            "{e}"
        );
    }

    #[test]
    fn foreign_or_tampered_bundles_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let e = load_bundle(dir.path()).err().unwrap().to_string();
        assert!(e.contains("bundle.json"), "{e}");
        let cfg = tiny();
        let ck = checkpoint_with_stats(dir.path(), &cfg);
        let out = dir.path().join("b");
        export(
            &ck,
            &cfg,
            &ExportOptions {
                camera: None,
                f16: false,
                protocol: cobev_eval::Protocol::DairV2xI,
            },
            &out,
        )
        .unwrap();
        // A checkpoint of another config cannot be exported with this one.
        let mut other = cfg.clone();
        other.head.head_conv = 8;
        let e = export(
            &ck,
            &other,
            &ExportOptions {
                camera: None,
                f16: false,
                protocol: cobev_eval::Protocol::DairV2xI,
            },
            &dir.path().join("b2"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("head.head_conv"), "{e}");
        assert!(!dir.path().join("b2").exists());
        // A weights file missing a folded bias is named.
        let wp = out.join(BUNDLE_WEIGHTS);
        let mut w = load_tensors(&wp).unwrap();
        let bias = w.remove("backbone.img_backbone.conv1.bias").unwrap();
        candle_core::safetensors::save(&w, &wp).unwrap();
        let e = load_bundle(&out).err().unwrap().to_string();
        assert!(e.contains("backbone.img_backbone.conv1.bias"), "{e}");
        // NaN weights are refused, naming the tensor.
        let nan = (bias.zeros_like().unwrap() / 0.0).unwrap();
        w.insert("backbone.img_backbone.conv1.bias".into(), nan);
        candle_core::safetensors::save(&w, &wp).unwrap();
        let e = load_bundle(&out).err().unwrap().to_string();
        assert!(
            e.contains("NaN or Inf") && e.contains("backbone.img_backbone.conv1.bias"),
            "{e}"
        );
        // An edited model.json no longer matches the recorded hash.
        let mp = out.join(BUNDLE_MODEL);
        let mut edited = cfg.clone();
        edited.decode.score_threshold = 0.5;
        std::fs::write(&mp, edited.to_json()).unwrap();
        let e = load_bundle(&out).err().unwrap().to_string();
        assert!(
            e.contains("bundle.json") && e.contains("config_hash"),
            "{e}"
        );
    }
}
