//! What every command sets up before its model runs: the process (allocator, thread pools,
//! precision), the splits of a config (their files checked first), and the one training setup
//! the three training entries share — the detector's (`cobev train`), a distillation teacher's
//! and a distilled student's (`distill.rs`): the same splits, options, memory check and weight
//! initialisation (`--init-from`, `backbone.pretrained`, the frozen camera normalisation).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_nn::VarMap;
use cobev_data::dataset::{Dataset, DatasetFormat, DatasetSpec, Source};
use cobev_data::formats::kitti_layout::read_id_list;
use cobev_data::formats::rope3d::Rope3dProtocol;
use cobev_data::sample::{DepthSource, SampleOptions};
use cobev_data::DataError;
use cobev_eval::EvalConfig;
use cobev_model::config::CameraNorm;

use crate::config::TrainConfig;
use crate::error::{PipelineError, Result};
use crate::model::SampleLoader;
use crate::training::checkpoint;
use crate::training::train::{RunSpec, TrainOptions};

/// Tells glibc's allocator to keep freed memory in the process instead of returning it to the
/// OS (no trimming of the heap top, no mmap for large blocks). A training step frees nearly
/// all it allocated; returned to the OS, the next step maps it afresh: tens of thousands of
/// page faults per step at cpu_r18 scale (docs/performance.md, "Training step against
/// PyTorch"), and for the paper-scale configs whose activations exceed glibc's 32 MB mmap
/// threshold, every large activation. The cost: the resident size stays at its high-water
/// mark until the process exits. Call it first thing in `main`; it leaves a setting the user
/// made with `MALLOC_TRIM_THRESHOLD_` / `MALLOC_MMAP_MAX_` alone. A no-op off glibc.
pub fn configure_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let set = |k: &str| std::env::var_os(k).is_some();
        // SAFETY: mallopt only changes allocator parameters; called before other threads.
        unsafe {
            if !set("MALLOC_TRIM_THRESHOLD_") {
                libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
            }
            if !set("MALLOC_MMAP_MAX_") {
                libc::mallopt(libc::M_MMAP_MAX, 0);
            }
        }
    }
}

/// On a machine of at most two cores, runs candle's own element-wise ops on the calling thread
/// (`CANDLE_NUM_THREADS=1`) unless the environment says otherwise. candle 0.11 has a pool of
/// its own for them beside rayon's, whose worker spins after each op: with two cores it took
/// the core the project's rayon kernels (convolutions, pooling) needed next. Measured on the
/// cpu_r18 training step at 2 threads, 3 alternating rounds: 1.39 s per step with candle's
/// pool, 1.08 s without (docs/performance.md). Not measured on more cores, so left alone
/// there. Call it in `main` before any tensor op (candle reads the variable once).
pub fn configure_candle_threads() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    if cores <= 2 && std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// Turns `train.precision` into the ops' autocast: on a GPU the convolutions then run in
/// bf16 / f16; on the CPU (where candle's half convs are slower, and bf16 ones missing) the run
/// stays f32, with a warning.
pub fn configure_precision(p: crate::training::train::Precision) -> Result<()> {
    let half = p.half();
    if half.is_some() && !crate::device::on_gpu() {
        tracing::warn!(
            "train.precision = {p:?} applies on a GPU (--device cuda); this CPU run trains in f32"
        );
        cobev_ops::autocast::set_autocast(None)?;
        return Ok(());
    }
    cobev_ops::autocast::set_autocast(half)?;
    if let Some(d) = half {
        tracing::info!("mixed precision: convolutions in {d:?}, weights and losses in f32");
    }
    Ok(())
}

/// Sizes the thread pools (rayon for loading and candle's elementwise ops, gemm through
/// `RAYON_NUM_THREADS`). Only the first call in a process has an effect.
pub fn configure_threads(n: Option<usize>) {
    let Some(n) = n else { return };
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    if rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .is_err()
    {
        tracing::debug!("the rayon pool was already configured");
    }
}

/// Checks that every file a split needs exists before anything is written, so a dataset with
/// missing files fails at once with the list of what is missing (at most 10 named).
pub fn check_files(ds: &Dataset) -> Result<()> {
    let mut missing = Vec::new();
    let mut count = 0usize;
    let mut note = |p: PathBuf| {
        if !p.is_file() {
            count += 1;
            if missing.len() < 10 {
                missing.push(p.display().to_string());
            }
        }
    };
    for id in ds.ids() {
        match ds.source() {
            Source::Dair(d) => {
                note(d.image_path(id)?);
                note(d.intrinsic_path(id)?);
                note(d.extrinsic_path(id)?);
                note(d.label_path(id, ds.options().dair_labels)?);
            }
            Source::Rope3d(d) => {
                // `image_path` itself fails when no image folder holds the frame.
                note(d.image_path(id)?);
                note(d.calib_path(id)?);
                note(d.denorm_path(id)?);
                note(d.label_path(id)?);
            }
            Source::Kitti(d) => {
                note(d.image_path(id));
                note(d.calib_path(id));
                note(d.label_path(id));
            }
        }
    }
    if count > 0 {
        return Err(DataError::invalid(
            ds.source().root(),
            format!(
                "{count} file(s) of the split are missing: {}{}",
                missing.join(", "),
                if count > missing.len() { ", …" } else { "" }
            ),
        )
        .into());
    }
    Ok(())
}

/// Opens the dataset of a split: `train`, `val`, `homologous` / `heterologous` (Rope3D: that
/// protocol's val split; other layouts: the split of that name, e.g. the synthetic set's
/// held-out intersections), the path of a file listing frame ids (one per line, any frames of
/// the dataset), or another split name of the layout.
pub fn open_split(cfg: &TrainConfig, split: &str) -> Result<Arc<Dataset>> {
    let as_file = Path::new(split);
    if as_file.is_file() {
        let base = cfg
            .split_spec("val")
            .unwrap_or_else(|_| cfg.data.train.clone());
        let all = cobev_data::dataset::DatasetSpec {
            split: "all".into(),
            ..base
        }
        .open()?;
        let ids = read_id_list(as_file)?;
        let known: std::collections::HashSet<&str> = all.ids().iter().map(String::as_str).collect();
        let unknown: Vec<&String> = ids.iter().filter(|i| !known.contains(i.as_str())).collect();
        if !unknown.is_empty() {
            return Err(DataError::invalid(
                as_file,
                format!(
                    "{} id(s) not in the dataset {}: {}",
                    unknown.len(),
                    all.source().root().display(),
                    unknown
                        .iter()
                        .take(10)
                        .map(|s| s.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
            .into());
        }
        return Ok(Arc::new(Dataset::new(
            all.source().clone(),
            ids,
            all.options().clone(),
        )));
    }
    let spec = match split {
        "homologous" | "heterologous" => {
            let base = cfg
                .split_spec("val")
                .unwrap_or_else(|_| cfg.data.train.clone());
            if base.format == DatasetFormat::Rope3d {
                cobev_data::dataset::DatasetSpec {
                    split: "val".into(),
                    rope3d_protocol: if split == "homologous" {
                        Rope3dProtocol::Homologous
                    } else {
                        Rope3dProtocol::Heterologous
                    },
                    ..base
                }
            } else {
                cobev_data::dataset::DatasetSpec {
                    split: split.into(),
                    ..base
                }
            }
        }
        other => cfg.split_spec(other)?,
    };
    Ok(Arc::new(spec.open()?))
}

/// The evaluation config of a training config.
pub fn eval_config(cfg: &TrainConfig) -> Result<EvalConfig> {
    cfg.eval.resolve(cfg.data.train.format, &cfg.base_dir())
}

/// A split with LiDAR loading on; its image, calibration and label files and every frame's
/// point-cloud file must exist.
pub fn open_lidar_split(spec: &DatasetSpec) -> Result<Arc<Dataset>> {
    with_points(&spec.open()?)
}

/// `ds` with LiDAR loading on, after checking its files (point clouds included).
pub fn with_points(ds: &Dataset) -> Result<Arc<Dataset>> {
    let ds = Dataset::new(
        ds.source().clone(),
        ds.ids().to_vec(),
        SampleOptions {
            load_points: true,
            ..ds.options().clone()
        },
    );
    check_files(&ds)?;
    let mut missing = Vec::new();
    for id in ds.ids() {
        let p = match ds.source() {
            Source::Dair(d) => d.pointcloud_path(id)?,
            Source::Kitti(d) => d.velodyne_path(id),
            Source::Rope3d(_) => {
                return Err(DataError::invalid(
                    ds.source().root(),
                    "Rope3D has no LiDAR point clouds: distillation needs DAIR-V2X-I-style \
                     velodyne/*.pcd (or a KITTI export's velodyne/*.bin)",
                )
                .into())
            }
        };
        if !p.is_file() {
            missing.push(p.display().to_string());
        }
    }
    if !missing.is_empty() {
        let n = missing.len();
        missing.truncate(10);
        return Err(DataError::invalid(
            ds.source().root(),
            format!(
                "{n} point-cloud file(s) missing (distillation reads LiDAR; `cobev synth \
                 --lidar` writes them): {}",
                missing.join(", ")
            ),
        )
        .into());
    }
    Ok(Arc::new(ds))
}

/// Options of [`train_config`].
#[derive(Debug, Clone)]
pub struct TrainRun {
    pub out_dir: PathBuf,
    pub resume: bool,
    pub progress: bool,
    /// Overrides `train.max_steps` (budgeted runs).
    pub max_steps: Option<u64>,
    /// Start from these weights (a checkpoint) instead of the seeded initialisation; the
    /// optimizer starts fresh. Ignored on `resume`.
    pub init_from: Option<PathBuf>,
    /// Wall-clock budget: stop with a checkpoint after the step that passes it.
    pub deadline: Option<std::time::Instant>,
    /// `--allow-config-change`: resume although the config changed in fields that alter the
    /// loss trace.
    pub allow_config_change: bool,
}

/// The longest wall-clock budget a run takes, in minutes (one year).
pub const MAX_BUDGET_MINUTES: f64 = 525_600.0;

/// The deadline of a wall-clock budget of `minutes` from now ([`TrainRun::deadline`]); `flag`
/// names the option in the error. The budget must lie in (0, [`MAX_BUDGET_MINUTES`]]: a
/// larger one would overflow the clock.
pub fn deadline_in(minutes: f64, flag: &str) -> Result<std::time::Instant> {
    let out_of_range = || {
        PipelineError::invalid(format!(
            "{flag} {}: expected a number of minutes in (0, {MAX_BUDGET_MINUTES}] (at most a \
             year)",
            cobev_data::policy::num(minutes)
        ))
    };
    if !(minutes > 0.0 && minutes <= MAX_BUDGET_MINUTES) {
        return Err(out_of_range());
    }
    std::time::Instant::now()
        .checked_add(std::time::Duration::from_secs_f64(minutes * 60.0))
        .ok_or_else(out_of_range)
}

/// Training samples whose camera vectors set a frozen camera normalisation.
const CAMERA_NORM_SAMPLES: usize = 256;

/// The training split's spec; with the lifting supervised (`loss.depth_weight` or
/// `loss.height_weight` > 0) and no `depth_points` source named, the frames' depth maps or
/// LiDAR clouds (`auto`).
pub(crate) fn supervised_spec(cfg: &TrainConfig) -> DatasetSpec {
    let mut spec = cfg.data.train.clone();
    let l = &cfg.model.loss;
    if (l.depth_weight > 0.0 || l.height_weight > 0.0) && spec.depth_points == DepthSource::None {
        tracing::info!(
            "lifting supervision on: reading each training frame's depth map or LiDAR cloud"
        );
        spec.depth_points = DepthSource::Auto;
    }
    spec
}

/// The optimisation settings of a run: the config's, with the run's step budget.
pub(crate) fn train_options(cfg: &TrainConfig, run: &TrainRun) -> TrainOptions {
    let mut opts = cfg.train.clone();
    if run.max_steps.is_some() {
        opts.max_steps = run.max_steps;
    }
    opts
}

/// Where and how a run writes: `model_config` is what its checkpoints fingerprint,
/// `train_config` what they store for the record.
pub(crate) fn run_spec(
    run: &TrainRun,
    model_config: serde_json::Value,
    train_config: serde_json::Value,
) -> RunSpec {
    RunSpec {
        out_dir: run.out_dir.clone(),
        resume: run.resume,
        model_config,
        train_config,
        progress: run.progress,
        deadline: run.deadline,
        ignore_keys: crate::config::NOT_IN_WEIGHTS.to_vec(),
        allow_config_change: run.allow_config_change,
    }
}

/// BatchNorm1d on the camera vectors (and BatchNorm in general) needs more than one value per
/// channel in training, as in PyTorch: every training batch must hold at least 2 samples.
pub fn check_batch_size(cfg: &TrainConfig, n: usize) -> Result<()> {
    let bs = cfg.train.batch_size;
    if bs < 2 || (!cfg.train.drop_last && n % bs == 1) {
        return Err(DataError::invalid(
            &cfg.path,
            format!(
                "`train.batch_size` = {bs}{}: training batches need at least 2 samples (the \
                 detector's BatchNorm layers normalise over the batch)",
                if bs >= 2 {
                    format!(" with drop_last = false leaves a last batch of 1 of {n} samples")
                } else {
                    String::new()
                }
            ),
        )
        .into());
    }
    Ok(())
}

/// Which splits of a training run read the frames' LiDAR clouds (distillation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Lidar {
    /// Neither: the detector's own run (with the lifting supervised, the training split reads
    /// the frames' depth maps or clouds, [`supervised_spec`]).
    No,
    /// The training split: a student (its validation is camera-only).
    Train,
    /// Both: a teacher.
    TrainAndVal,
}

/// What every training entry opens before its model: the process settings, the splits (files
/// checked), the evaluation config and the optimisation settings.
pub(crate) struct TrainingSetup {
    pub train_ds: Arc<Dataset>,
    pub val_ds: Option<Arc<Dataset>>,
    pub eval_cfg: EvalConfig,
    pub opts: TrainOptions,
}

impl TrainingSetup {
    pub(crate) fn open(cfg: &TrainConfig, run: &TrainRun, lidar: Lidar) -> Result<Self> {
        configure_threads(cfg.threads);
        configure_precision(cfg.train.precision)?;
        let train_ds = if lidar == Lidar::No {
            let ds = Arc::new(supervised_spec(cfg).open()?);
            check_files(&ds)?;
            ds
        } else {
            open_lidar_split(&cfg.data.train)?
        };
        let val_ds = match &cfg.data.val {
            Some(v) if lidar == Lidar::TrainAndVal => Some(open_lidar_split(v)?),
            Some(v) => {
                let ds = Arc::new(v.open()?);
                check_files(&ds)?;
                Some(ds)
            }
            None => None,
        };
        let eval_cfg = eval_config(cfg)?;
        check_batch_size(cfg, train_ds.len())?;
        Ok(TrainingSetup {
            train_ds,
            val_ds,
            eval_cfg,
            opts: train_options(cfg, run),
        })
    }

    /// Checks that a training step of the detector whose variables (and any others of the run:
    /// a teacher's LiDAR branch, a student's adapter) are in `varmap` fits in memory, then
    /// initialises the detector's weights, in this order: `--init-from` (the detector's
    /// tensors of a checkpoint; training-only ones such as a student's adapter keep their
    /// start), else `backbone.pretrained`, and, on a fresh start, the frozen camera
    /// normalisation from the training split's cameras. A resumed run restores everything
    /// from its checkpoint instead.
    pub(crate) fn init_weights(
        &self,
        cfg: &TrainConfig,
        run: &TrainRun,
        varmap: &VarMap,
        loader: &SampleLoader,
    ) -> Result<()> {
        crate::model::check_training_memory(&cfg.model, varmap, self.opts.batch_size)?;
        if let (Some(init), false) = (&run.init_from, run.resume) {
            let (dir, _) = crate::model::checkpoint_for(init, &cfg.model)?;
            checkpoint::load_detector_weights(&dir, varmap)?;
            tracing::info!("initialised from {}", dir.display());
        }
        if let (Some(p), None, false) = (&cfg.model.backbone.pretrained, &run.init_from, run.resume)
        {
            let r = cobev_model::image::backbone::load_torchvision_weights(
                varmap,
                p,
                "backbone.img_backbone.",
            )
            .map_err(|e| PipelineError::invalid(format!("backbone.pretrained: {e}")))?;
            tracing::info!(
                "backbone initialised from {} ({} tensors)",
                p.display(),
                r.matched.len()
            );
        } else if cfg.model.backbone.pretrained.is_none() && cfg.model.backbone.frozen_stages >= 0 {
            tracing::info!(
                "no backbone.pretrained: frozen_stages = {} is not applied (the stem trains)",
                cfg.model.backbone.frozen_stages
            );
        }
        if cfg.model.lifting.camera_norm == CameraNorm::Frozen
            && run.init_from.is_none()
            && !run.resume
        {
            let seed0 = crate::training::loader::epoch_seed(self.opts.seed, 0);
            loader.set_camera_norm_stats(varmap, CAMERA_NORM_SAMPLES, seed0)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_budget_beyond_a_year_or_not_positive_is_an_error_not_a_panic() {
        // `Duration::from_secs_f64(1e300 * 60)` panics; the budget is checked first.
        for m in [
            1e300,
            f64::INFINITY,
            f64::NAN,
            0.0,
            -5.0,
            MAX_BUDGET_MINUTES * 1.01,
        ] {
            let e = deadline_in(m, "--minutes").unwrap_err().to_string();
            assert!(e.contains("--minutes") && e.contains("525600"), "{e}");
        }
        let e = deadline_in(1e300, "--minutes").unwrap_err().to_string();
        assert!(e.contains("1e300"), "the value is written short: {e}");
        let d = deadline_in(30.0, "--minutes").unwrap();
        let left = d - std::time::Instant::now();
        assert!(left <= std::time::Duration::from_secs(1800) && left.as_secs() >= 1790);
        deadline_in(MAX_BUDGET_MINUTES, "--minutes").unwrap();
    }
}
