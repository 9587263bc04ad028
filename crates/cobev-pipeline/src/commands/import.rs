//! `cobev import`: PyTorch weights people already have, read without Python, written as a
//! project checkpoint (`cobev-checkpoint/1`, weights only) for `cobev train --init-from` and
//! every `--checkpoint` option.
//!
//! Inputs (recognised by content, see [`Source`]):
//!
//! * a PyTorch-Lightning `.ckpt` of the official CoBEV (`models/cobev.py`,
//!   `models/cobev_ablations.py`) or BEVHeight (`models/bev_height.py`) code: the weights are
//!   the `state_dict` entry, every key prefixed `model.`. The model config is derived from the
//!   checkpoint ([`derive`]) or given (`--config`) and checked against it;
//! * the same models' own state_dict (`torch.save(model.state_dict())`: no `model.` prefix, no
//!   hyper-parameters);
//! * a torchvision ResNet `.pth` (a plain state_dict): the image backbone of a given config,
//!   the rest of the detector initialised from the seed.
//!
//! Names (data-specs/weight-import.md lists them all): the project's parameter names are the
//! official state_dict keys, so the mapping is the identity after `model.` is removed, except
//! BEVHeight's `backbone.height_net.` (→ `backbone.depth_height_net.`) and torchvision's
//! top-level keys (→ `backbone.img_backbone.`). Not carried over: BatchNorm
//! `num_batches_tracked`, torchvision's `fc.*`, and the official geometry buffers
//! (`backbone.voxel_*`, `backbone.frustum*`), which are checked against the config instead.
//!
//! Every problem is reported together (missing keys, keys without a place, shape mismatches,
//! each with its official name) and nothing is written then.

mod derive;
pub mod reader;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Var};
use candle_nn::VarMap;
use cobev_model::config::DetectorConfig;
use cobev_model::detector::Detector;
use cobev_model::param_count::shape_only;
use serde::Serialize;

use crate::error::{PipelineError, Result};
use crate::training::checkpoint::{self, CheckpointState};
use derive::{Hparams, Mapped};
use reader::TorchFile;

/// The key prefix the Lightning module's `self.model` gives every weight.
pub const LIGHTNING_PREFIX: &str = "model.";
const IMG_BACKBONE_PREFIX: &str = "backbone.img_backbone.";
const IMG_NECK_PREFIX: &str = "backbone.img_neck.";
const PROJECT_LIFTING_PREFIX: &str = "backbone.depth_height_net.";
const BEVHEIGHT_LIFTING_PREFIX: &str = "backbone.height_net.";
const FUSION_PREFIX: &str = "backbone.depth_height_feature_fuse.";
const BEV_TRUNK_PREFIX: &str = "head.trunk.";
const BEV_NECK_PREFIX: &str = "head.neck.";
const HEAD_PREFIX: &str = "head.";

/// The top-level entries of a Lightning checkpoint kept in the imported checkpoint's record.
const RECORDED: [&str; 5] = [
    "epoch",
    "global_step",
    "pytorch-lightning_version",
    "hparams_name",
    "hyper_parameters",
];

/// Problems listed in an error (a wrong config can mismatch hundreds of keys).
const MAX_LISTED: usize = 40;

/// The official geometry buffers (`LSSFPNHD3D` / `LSSFPN` `register_buffer`s), by attribute.
const GEOMETRY_BUFFERS: [&str; 6] = [
    "voxel_size",
    "voxel_coord",
    "voxel_num",
    "frustum_depth",
    "frustum_height",
    "frustum",
];

/// The output folder of `cobev import`: a checkpoint folder (see [`crate::outdir`]).
pub const OUTPUT: crate::outdir::Owned<'static> = crate::outdir::Owned {
    command: "import",
    files: &[checkpoint::MODEL_FILE, checkpoint::STATE_FILE],
    extensions: &[],
    dirs: &[],
};

/// Which code wrote the weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Source {
    /// CoBEV's `LSSFPNHD3D` / `LSSFPNHD3DAblations` + `BEVHeightHead`: `backbone.depth_height_net`
    /// and a fuser under `backbone.depth_height_feature_fuse`.
    #[serde(rename = "cobev")]
    CoBev,
    /// BEVHeight's `LSSFPN` + `BEVHeightHead`: `backbone.height_net`, no fuser
    /// (`lifting.mode = height_only`).
    #[serde(rename = "bevheight")]
    BevHeight,
    /// A torchvision ResNet (`conv1.weight`, `layer1.0.conv1.weight`, …, `fc.*`).
    #[serde(rename = "torchvision_resnet")]
    TorchvisionResNet,
}

impl Source {
    pub fn describe(self) -> &'static str {
        match self {
            Source::CoBev => "a CoBEV Lightning checkpoint",
            Source::BevHeight => "a BEVHeight Lightning checkpoint",
            Source::TorchvisionResNet => "a torchvision ResNet state_dict",
        }
    }
}

/// Options of [`import`].
#[derive(Debug, Clone, Default)]
pub struct ImportOptions {
    /// The model config to import into; `None` derives it from the checkpoint (Lightning
    /// checkpoints only).
    pub config: Option<DetectorConfig>,
    /// Seed of the weights the file does not hold (everything but the backbone of a
    /// torchvision `.pth`); recorded in the checkpoint.
    pub seed: u64,
}

/// What [`import`] did.
#[derive(Debug, Clone)]
pub struct ImportReport {
    pub source: Source,
    /// The config written into the checkpoint.
    pub config: DetectorConfig,
    /// Whether `config` was derived from the checkpoint (no `--config`).
    pub derived: bool,
    /// Weights taken from the file.
    pub imported: usize,
    /// Weights initialised from the seed (torchvision: everything outside the backbone).
    pub initialised: usize,
    /// Official keys read but not written, with why (`num_batches_tracked`, buffers, `fc`).
    pub skipped: Vec<(String, &'static str)>,
    /// Differences from what the official code computes, and disagreements between the
    /// hyper-parameters and the weights (all also logged as warnings).
    pub warnings: Vec<String>,
    /// The checkpoint folder written.
    pub checkpoint: PathBuf,
}

/// Reads `input`, maps and checks it, and writes the checkpoint folder `out` (atomically;
/// nothing is written on any error).
pub fn import(input: &Path, opts: &ImportOptions, out: &Path) -> Result<ImportReport> {
    let file = TorchFile::open(input)?;
    tracing::info!(
        "{}: {} tensors{}",
        input.display(),
        file.tensors.len(),
        if file.nested {
            " under `state_dict`"
        } else {
            ""
        }
    );
    if !file.non_tensors.is_empty() {
        tracing::warn!(
            "{}: state_dict entries that are not tensors, ignored: {}",
            input.display(),
            file.non_tensors.join(", ")
        );
    }
    let (source, prefix) = detect(&file)?;
    let (mut mapped, mut skipped, unplaced) = map_keys(&file, source, prefix);
    let mut warnings = Vec::new();
    let hparams = file.extra.get("hyper_parameters");
    let hp = Hparams::new(hparams);
    let fail = |e: PipelineError| match e {
        PipelineError::Invalid(m) => PipelineError::checkpoint(input, m),
        other => other,
    };
    let file_name = input
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let (cfg, derived) = match (&opts.config, source) {
        (Some(c), _) => (c.clone(), false),
        (None, Source::TorchvisionResNet) => {
            return Err(PipelineError::checkpoint(
                input,
                "a torchvision ResNet state_dict holds only the image backbone: pass --config \
                 (the detector whose backbone it initialises)",
            ))
        }
        (None, _) => (
            derive::derive_config(
                &mapped,
                source,
                &hp,
                format!("imported from {file_name}"),
                &mut warnings,
            )
            .map_err(fail)?,
            true,
        ),
    };
    if source != Source::TorchvisionResNet {
        if !derived {
            let mut scratch = Vec::new();
            match derive::derive_config(&mapped, source, &hp, String::new(), &mut scratch) {
                Ok(implied) => {
                    for d in derive::convention_differences(&cfg, &implied) {
                        warnings.push(format!("the config sets {d}"));
                    }
                }
                Err(e) => tracing::debug!("no implied config to compare with: {e}"),
            }
        }
        derive::check_geometry(&cfg, &mapped, source, derive::Geometry::Both).map_err(fail)?;
    }
    for w in &warnings {
        tracing::warn!("{}: {w}", input.display());
    }

    // Every tensor the detector has, against the file.
    let (_, expected) = shape_only(|vb| Detector::new(cfg.clone(), vb))
        .map_err(|e| PipelineError::invalid(format!("model config: {e}")))?;
    let only_backbone = source == Source::TorchvisionResNet;
    let mut problems = Vec::new();
    for (name, shape) in &expected {
        if only_backbone && !name.starts_with(IMG_BACKBONE_PREFIX) {
            continue;
        }
        let official = mapped.official_name(name, source);
        match mapped.weights.get(name) {
            None => problems.push(format!("`{official}` is missing")),
            Some(t) if t.dims() != shape.as_slice() => problems.push(format!(
                "`{official}`: checkpoint {:?}, model {shape:?}",
                t.dims()
            )),
            Some(t) if !is_float(t.dtype()) => problems.push(format!(
                "`{official}` is {}, a weight must be a float tensor",
                reader::torch_dtype_name(t.dtype())
            )),
            Some(_) => {}
        }
    }
    for name in mapped.weights.keys().filter(|k| !expected.contains_key(*k)) {
        problems.push(format!(
            "`{}` has no place in the model",
            mapped.official_name(name, source)
        ));
    }
    for k in &unplaced {
        problems.push(format!("`{k}` has no place in the model"));
    }
    if !problems.is_empty() {
        let n = problems.len();
        let hint = fusion_hint(&cfg, &mapped);
        problems.truncate(MAX_LISTED);
        return Err(PipelineError::checkpoint(
            input,
            format!(
                "{} does not fit the model config{} ({n} problems): {}{}{hint}",
                source.describe(),
                if derived { " it implies" } else { "" },
                problems.join("; "),
                if n > MAX_LISTED { "; …" } else { "" }
            ),
        ));
    }

    // The weights in f32, moved into one VarMap: each file tensor is dropped once copied into
    // its variable, so the peak stays near one copy of the model. The rest of the detector is
    // initialised from the seed (torchvision).
    let kept = file
        .extra
        .iter()
        .filter(|(k, _)| RECORDED.contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect::<serde_json::Map<_, _>>();
    drop(file);
    let weights = std::mem::take(&mut mapped.weights);
    checkpoint::check_values(
        &weights
            .iter()
            .map(|(k, t)| (k.clone(), t.clone()))
            .collect::<HashMap<_, _>>(),
        input,
    )?;
    let imported = weights.len();
    let vm = VarMap::new();
    let mut initialised = 0;
    if only_backbone {
        // Seeded initialisation of everything, then the backbone from the file. (Not
        // `model::build`: no forward pass runs here, so its activation-memory check does not
        // apply.)
        let vb = crate::training::init::seeded_var_builder(
            &vm,
            opts.seed,
            DType::F32,
            &candle_core::Device::Cpu,
        );
        Detector::new(cfg.clone(), vb)?;
        let data = vm.data().lock().unwrap_or_else(|p| p.into_inner());
        for (name, var) in data.iter() {
            match weights.get(name) {
                Some(t) => var.set(&t.to_dtype(DType::F32)?)?,
                None => initialised += 1,
            }
        }
    } else {
        let mut data = vm.data().lock().unwrap_or_else(|p| p.into_inner());
        for (name, t) in weights {
            data.insert(name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
        }
    }
    skipped.sort();
    let model_config = serde_json::to_value(&cfg)
        .map_err(|e| PipelineError::invalid(format!("model config: {e}")))?;
    let record = serde_json::json!({
        "imported_from": {
            "file": input.display().to_string(),
            "source": source,
            "config": if derived { "derived from the checkpoint" } else { "given" },
            "skipped": skipped.len(),
            "checkpoint": kept,
        }
    });
    let state = CheckpointState {
        format: checkpoint::FORMAT.into(),
        epoch: 0,
        batch_in_epoch: 0,
        global_step: 0,
        seed: opts.seed,
        config_hash: checkpoint::fingerprint(&model_config),
        model_config,
        train_config: record,
        optimizer: None,
        last_loss: None,
        progress: None,
    };
    checkpoint::save(out, &vm, None, &state)?;
    Ok(ImportReport {
        source,
        config: cfg,
        derived,
        imported,
        initialised,
        skipped,
        warnings,
        checkpoint: out.to_path_buf(),
    })
}

fn is_float(d: DType) -> bool {
    matches!(d, DType::F16 | DType::BF16 | DType::F32 | DType::F64)
}

/// Which code wrote `file` (see [`Source`]).
fn detect(file: &TorchFile) -> Result<(Source, &'static str)> {
    let keys: Vec<&str> = file.tensors.keys().map(String::as_str).collect();
    // A Lightning checkpoint's keys carry `model.`; a state_dict saved from the model itself
    // (`torch.save(model.state_dict())`) has the same keys without it.
    for prefix in [LIGHTNING_PREFIX, ""] {
        let has = |p: &str| {
            keys.iter()
                .any(|k| k.strip_prefix(prefix).is_some_and(|s| s.starts_with(p)))
        };
        if has(PROJECT_LIFTING_PREFIX) {
            return Ok((Source::CoBev, prefix));
        }
        if has(BEVHEIGHT_LIFTING_PREFIX) {
            return Ok((Source::BevHeight, prefix));
        }
    }
    if keys.contains(&"conv1.weight") && keys.iter().any(|k| k.starts_with("layer1.0.")) {
        return Ok((Source::TorchvisionResNet, ""));
    }
    let mut prefixes: Vec<String> = keys
        .iter()
        .map(|k| format!("`{}`", k.split('.').next().unwrap_or_default()))
        .collect();
    prefixes.dedup();
    prefixes.truncate(8);
    Err(PipelineError::checkpoint(
        &file.path,
        if keys.is_empty() {
            "holds no tensors (expected a state_dict, or a Lightning checkpoint with one under \
             `state_dict`)"
                .to_string()
        } else {
            format!(
                "neither a CoBEV / BEVHeight Lightning checkpoint (keys `model.backbone.\
                 depth_height_net.*` / `model.backbone.height_net.*`) nor a torchvision ResNet \
                 (`conv1.weight`, `layer1.0.*`): its keys start with {}",
                prefixes.join(", ")
            )
        },
    ))
}

/// The official key → project name mapping (module docs). Returns the mapped weights, the keys
/// skipped with the reason, and keys without any place (not under the Lightning prefix).
fn map_keys(
    file: &TorchFile,
    source: Source,
    prefix: &str,
) -> (Mapped, Vec<(String, &'static str)>, Vec<String>) {
    let mut m = Mapped {
        prefix: prefix.to_string(),
        ..Mapped::default()
    };
    let mut skipped = Vec::new();
    let mut unplaced = Vec::new();
    for (key, t) in &file.tensors {
        let Some(k) = key.strip_prefix(&m.prefix) else {
            unplaced.push(key.clone());
            continue;
        };
        if k.ends_with("num_batches_tracked") {
            skipped.push((
                key.clone(),
                "a BatchNorm step counter (momentum is set, so unused)",
            ));
            continue;
        }
        let name = match source {
            Source::TorchvisionResNet => {
                if k.starts_with("fc.") {
                    skipped.push((key.clone(), "the ImageNet classifier"));
                    continue;
                }
                format!("{IMG_BACKBONE_PREFIX}{k}")
            }
            _ => {
                if let Some(attr) = k
                    .strip_prefix("backbone.")
                    .filter(|a| GEOMETRY_BUFFERS.contains(a))
                {
                    m.buffers.insert(attr.to_string(), t.clone());
                    skipped.push((
                        key.clone(),
                        "a geometry buffer (checked against the config)",
                    ));
                    continue;
                }
                match k.strip_prefix(BEVHEIGHT_LIFTING_PREFIX) {
                    Some(rest) if source == Source::BevHeight => {
                        format!("{PROJECT_LIFTING_PREFIX}{rest}")
                    }
                    _ => k.to_string(),
                }
            }
        };
        m.official.insert(name.clone(), key.clone());
        m.weights.insert(name, t.clone());
    }
    (m, skipped, unplaced)
}

/// A hint when the file's fuser is not the config's (its keys then all show as missing and
/// unplaced).
fn fusion_hint(cfg: &DetectorConfig, m: &Mapped) -> String {
    use cobev_model::config::FusionMethod;
    let has = |p: &str| {
        m.weights
            .keys()
            .any(|k| k.starts_with(&format!("{FUSION_PREFIX}{p}")))
    };
    let (file, method) = if has("vis_enc.") {
        ("a VisFuser", FusionMethod::VisFuser)
    } else if has("cbam3d_fusion.") {
        ("a CFSFusion", FusionMethod::Cfs)
    } else {
        return String::new();
    };
    if cfg.fusion.method == method {
        return String::new();
    }
    format!(
        " (the checkpoint's fuser is {file}; the config's fusion.method is {:?})",
        cfg.fusion.method
    )
}
