//! BEV feature distillation in the pipeline (paper §III-D; docs/distillation.md): training the
//! LiDAR + camera teacher, and training a camera-only student against a frozen teacher.
//!
//! * `cobev train --config teacher.json` (a config with a `teacher` section): the teacher —
//!   the config's detector plus the LiDAR branch and fuser — trains on the detection loss with
//!   the same loop, augmentation and checkpoints as the detector. Its checkpoints store the
//!   detector config with the `teacher` section inside ([`teacher_model_json`]), so a checkpoint
//!   alone rebuilds the teacher.
//! * `cobev train --config student.json --teacher CKPT`: the student is the config's detector;
//!   the teacher is rebuilt from `CKPT`, loaded into plain (non-`Var`) tensors — no gradient can
//!   reach it and it is not in the optimizer or in the student's checkpoints — and runs in eval
//!   mode on the very batch the student sees (the same ida'd images and cameras, the same bda on
//!   the boxes and on the LiDAR points). The distill adapter trains with the student and lives
//!   in the student's `VarMap` under `distill_adapter.` (saved in its checkpoints, so a resumed
//!   run continues exactly); loading a checkpoint as a detector (eval, export) skips it.
//!
//! Both runs read LiDAR: the training split is opened with `load_points` on, and each batch
//! carries the bda-transformed cloud of every sample ([`LidarBatch`]).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::dataset::Dataset;
use cobev_data::formats::kitti::KittiObject;
use cobev_data::frames::Point;
use cobev_data::sample::Sample;
use cobev_model::batch::{Batch, SampleAugmentation};
use cobev_model::config::DetectorConfig;
use cobev_model::detector::Detector;
use cobev_model::distillation::bev_distillation::{
    distillation_loss, DistillAdapter, DistillConfig, DistillInputs,
};
use cobev_model::distillation::teacher::{student_levels, BevDetector, Teacher, TeacherConfig};
use cobev_model::head::centerpoint_head::HeadOutput;
use cobev_model::head::decode::{decode, to_kitti};
use cobev_model::head::losses::detection_loss;
use cobev_model::head::targets::build_targets;
use cobev_model::param_count::shape_only;
use rayon::prelude::*;
use serde_json::json;

use crate::config::TrainConfig;
use crate::error::{PipelineError, Result};
use crate::evaluation::inference::{InferFrame, Predictor};
use crate::model::{build, loss_parts, DetectorPredictor, DetectorTrainee, SampleLoader};
use crate::setup::{
    configure_threads, eval_config, run_spec, with_points, Lidar, TrainRun, TrainingSetup,
};
use crate::split_evaluation::{
    evaluate_split, validate_detector, validate_with, EvalOutcome, EvalRun,
};
use crate::training::checkpoint::{self, CheckpointState, ADAPTER_PREFIX};
use crate::training::init::seeded_var_builder;
use crate::training::train::{train, BatchLoader, Losses, RunSummary, TrainModel};

/// The key of the teacher section inside a teacher checkpoint's model config.
pub const TEACHER_KEY: &str = "teacher";

// ---------------------------------------------------------------------------------------------
// Configs
// ---------------------------------------------------------------------------------------------

/// The model config a teacher run stores: the detector's, with the teacher section inside.
pub fn teacher_model_json(det: &DetectorConfig, t: &TeacherConfig) -> serde_json::Value {
    let mut v = serde_json::to_value(det).expect("configs serialise");
    if let Some(m) = v.as_object_mut() {
        m.insert(
            TEACHER_KEY.into(),
            serde_json::to_value(t).expect("configs serialise"),
        );
    }
    v
}

/// The detector and teacher configs of a teacher checkpoint's stored model config.
pub fn split_teacher_model_json(
    v: &serde_json::Value,
    source: &Path,
) -> Result<(DetectorConfig, TeacherConfig)> {
    let mut m = v.as_object().cloned().ok_or_else(|| {
        PipelineError::checkpoint(source, "the stored model config is not a JSON object")
    })?;
    let t = m.remove(TEACHER_KEY).ok_or_else(|| {
        PipelineError::checkpoint(
            source,
            "is not a teacher checkpoint: its model config has no `teacher` section (train one \
             with a config that has a `teacher` section)",
        )
    })?;
    let t: TeacherConfig = serde_json::from_value(t)
        .map_err(|e| PipelineError::checkpoint(source, format!("stored `teacher` section: {e}")))?;
    t.validate()
        .map_err(|e| PipelineError::checkpoint(source, e.within("teacher").to_string()))?;
    let d = DetectorConfig::from_json(&serde_json::Value::Object(m).to_string(), source)?;
    Ok((d, t))
}

/// The teacher's maps must line up with the student's cell for cell and channel for channel:
/// the same BEV grid, BEV map channels, BEV encoder output and head tasks.
pub fn check_alignment(student: &DetectorConfig, teacher: &DetectorConfig) -> Result<()> {
    let mut bad = Vec::new();
    if student.grid.x_bound != teacher.grid.x_bound || student.grid.y_bound != teacher.grid.y_bound
    {
        bad.push(format!(
            "BEV grid x/y {:?}/{:?} vs the teacher's {:?}/{:?}",
            student.grid.x_bound, student.grid.y_bound, teacher.grid.x_bound, teacher.grid.y_bound
        ));
    }
    if student.lifting.context_channels != teacher.lifting.context_channels {
        bad.push(format!(
            "lifting.context_channels {} vs {}",
            student.lifting.context_channels, teacher.lifting.context_channels
        ));
    }
    if student.bev_encoder.out_channels() != teacher.bev_encoder.out_channels() {
        bad.push(format!(
            "BEV encoder output channels {} vs {}",
            student.bev_encoder.out_channels(),
            teacher.bev_encoder.out_channels()
        ));
    }
    if student.head.tasks != teacher.head.tasks
        || student.head.velocity != teacher.head.velocity
        || student.head.out_size_factor != teacher.head.out_size_factor
    {
        bad.push("head tasks / velocity / out_size_factor differ".into());
    }
    if student.box_convention != teacher.box_convention {
        bad.push("box_convention differs".into());
    }
    if bad.is_empty() {
        Ok(())
    } else {
        Err(PipelineError::invalid(format!(
            "the teacher does not align with the student: {}",
            bad.join("; ")
        )))
    }
}

// ---------------------------------------------------------------------------------------------
// Data
// ---------------------------------------------------------------------------------------------

/// A training batch with the LiDAR cloud of every sample (ego frame, after the sample's bda).
pub struct LidarBatch {
    pub batch: Batch,
    pub clouds: Vec<Vec<Point>>,
}

impl LidarBatch {
    pub fn cloud_refs(&self) -> Vec<&[Point]> {
        self.clouds.iter().map(Vec::as_slice).collect()
    }
}

/// The detector's [`SampleLoader`] (same augmentation draws) plus the point clouds.
pub struct LidarLoader {
    inner: SampleLoader,
    ds: Arc<Dataset>,
    model: DetectorConfig,
}

impl LidarLoader {
    pub fn new(
        ds: Arc<Dataset>,
        aug: cobev_data::augmentation::augment::AugmentConfig,
        model: DetectorConfig,
    ) -> Self {
        LidarLoader {
            inner: SampleLoader::new(Arc::clone(&ds), aug, model.clone()),
            ds,
            model,
        }
    }
}

/// Takes a sample's points out and applies its bda (the transform its boxes and camera
/// geometry get).
pub fn augmented_cloud(s: &mut Sample, aug: &SampleAugmentation) -> Result<Vec<Point>> {
    let pts = s.points.take().ok_or_else(|| {
        PipelineError::invalid(format!(
            "sample {} has no LiDAR point cloud (distillation needs one per frame)",
            s.id
        ))
    })?;
    if aug.bda == cobev_data::augmentation::augment::BdaParams::IDENTITY {
        return Ok(pts);
    }
    let mut flat: Vec<f32> = pts.iter().flatten().copied().collect();
    aug.bda.apply_points_strided(&mut flat, 4);
    Ok(flat
        .chunks_exact(4)
        .map(|c| [c[0], c[1], c[2], c[3]])
        .collect())
}

impl BatchLoader for LidarLoader {
    type Batch = LidarBatch;

    fn num_samples(&self) -> usize {
        self.ds.len()
    }

    fn load(&self, indices: &[usize], epoch_seed: u64) -> Result<LidarBatch> {
        let items = indices
            .par_iter()
            .map(|&i| self.inner.sample(i, epoch_seed))
            .collect::<Result<Vec<_>>>()?;
        let mut samples = Vec::with_capacity(items.len());
        let mut augs = Vec::with_capacity(items.len());
        let mut clouds = Vec::with_capacity(items.len());
        for (mut s, a) in items {
            clouds.push(augmented_cloud(&mut s, &a)?);
            samples.push(s);
            augs.push(a);
        }
        let batch = Batch::from_samples(
            &samples,
            &augs,
            &self.ds.options().classes,
            &self.model,
            &crate::device::current(),
        )?;
        Ok(LidarBatch { batch, clouds })
    }
}

// ---------------------------------------------------------------------------------------------
// The teacher run
// ---------------------------------------------------------------------------------------------

impl BevDetector for DetectorTrainee {
    type Input = Batch;
    fn camera_bev(&self, input: &Batch, train: bool) -> candle_core::Result<Tensor> {
        self.detector().camera_bev(input, train)
    }
    fn encode_bev(&self, bev: &Tensor, train: bool) -> candle_core::Result<(Tensor, HeadOutput)> {
        self.detector().encode_bev(bev, train)
    }
    fn bev_channels(&self) -> usize {
        self.detector().bev_channels()
    }
}

/// The teacher as a [`TrainModel`]: the detection loss of its fused forward pass.
pub struct TeacherTrainee {
    pub teacher: Teacher<DetectorTrainee>,
}

impl TeacherTrainee {
    /// A teacher with seeded weights (detector, LiDAR branch and fuser on one `VarMap`).
    /// The detector is the one [`build`] makes (its memory checked); the LiDAR branch and the
    /// fuser join its `VarMap`, seeded by name like the detector.
    pub fn build(det: &DetectorConfig, t: &TeacherConfig, seed: u64) -> Result<(VarMap, Self)> {
        let (vm, d) = build(det, seed)?;
        let vb = seeded_var_builder(&vm, seed, DType::F32, &crate::device::current());
        let d = DetectorTrainee::new(d, seed);
        let teacher = Teacher::new(d, t, &det.grid, det.convention, vb)?;
        Ok((vm, TeacherTrainee { teacher }))
    }
}

impl TrainModel for TeacherTrainee {
    type Batch = LidarBatch;

    fn losses(&self, b: &LidarBatch) -> Result<Losses> {
        let levels = self.teacher.forward_t(&b.batch, &b.cloud_refs(), true)?;
        let det = self.teacher.detector.detector();
        let targets = build_targets(det.target_spec(), &b.batch.gt);
        let l = detection_loss(&levels.head, &targets, &det.config().loss)?;
        Ok(Losses {
            parts: loss_parts(&l)?,
            total: l.total,
        })
    }

    fn begin_step(&self, global_step: u64) {
        self.teacher.detector.begin_step(global_step)
    }

    /// The detector's rule covers the LiDAR branch and the fuser too (not in the image
    /// backbone, not BatchNorm statistics).
    fn trainable_vars(&self, varmap: &VarMap) -> Vec<(String, Var)> {
        self.teacher.detector.trainable_vars(varmap)
    }
}

/// Inference with a teacher (test-time ida, bda = I, the frames' own clouds): for validation
/// and the benchmark's teacher row.
pub struct TeacherPredictor<'a, D> {
    pub teacher: &'a Teacher<D>,
    /// The teacher's detector as a plain predictor: builds the batches and the KITTI rows.
    pub base: DetectorPredictor<'a>,
}

impl<D: BevDetector<Input = Batch> + Sync> Predictor for TeacherPredictor<'_, D> {
    fn batch_size(&self) -> usize {
        self.base.batch_size
    }

    fn predict(&self, frames: &[InferFrame]) -> Result<Vec<Vec<KittiObject>>> {
        let batch = self.base.batch(frames)?;
        let clouds: Vec<&[Point]> = frames
            .iter()
            .map(|f| {
                f.sample.points.as_deref().ok_or_else(|| {
                    PipelineError::invalid(format!(
                        "frame {} has no LiDAR point cloud for the teacher",
                        f.sample.id
                    ))
                })
            })
            .collect::<Result<_>>()?;
        let levels = self.teacher.forward_t(&batch, &clouds, false)?;
        let det = self.base.det;
        let dets = decode(&levels.head, det.decode_spec())?;
        let names = det.config().head.class_names();
        Ok(dets
            .iter()
            .zip(frames)
            .map(|(d, f)| to_kitti(d, &names, &f.original_calib, &self.base.export))
            .collect())
    }
}

/// `cobev train --config teacher.json`: trains the teacher of the config's `teacher` section.
pub fn train_teacher(cfg: &TrainConfig, run: &TrainRun) -> Result<RunSummary> {
    let tcfg = cfg.teacher.clone().ok_or_else(|| {
        PipelineError::invalid(format!(
            "{}: a teacher run needs a `teacher` section",
            cfg.path.display()
        ))
    })?;
    if run.init_from.is_some() {
        return Err(PipelineError::invalid(
            "--init-from is not supported for teacher runs",
        ));
    }
    let setup = TrainingSetup::open(cfg, run, Lidar::TrainAndVal)?;
    let (varmap, trainee) = TeacherTrainee::build(&cfg.model, &tcfg, setup.opts.seed)?;
    let loader = Arc::new(LidarLoader::new(
        Arc::clone(&setup.train_ds),
        cfg.augmentation,
        cfg.model.clone(),
    ));
    setup.init_weights(cfg, run, &varmap, &loader.inner)?;
    let TrainingSetup {
        val_ds,
        eval_cfg,
        opts,
        ..
    } = setup;
    let spec = run_spec(run, teacher_model_json(&cfg.model, &tcfg), cfg.raw.clone());
    let (val_limit, batch) = (cfg.data.val_limit, opts.batch_size);
    let validate = |m: &TeacherTrainee, epoch: usize, step: u64| {
        let Some(ds) = &val_ds else { return Ok(None) };
        // The teacher around the locked detector itself: its BevDetector calls must not lock
        // again.
        let det = m.teacher.detector.detector();
        let view = Teacher {
            detector: &*det,
            voxelizer: m.teacher.voxelizer.clone(),
            lidar_encoder: m.teacher.lidar_encoder.clone(),
            fuser: m.teacher.fuser.clone(),
        };
        let p = TeacherPredictor {
            teacher: &view,
            base: DetectorPredictor::new(&det, ds, eval_cfg.protocol, batch),
        };
        validate_with(
            ds,
            &p,
            &eval_cfg,
            val_limit,
            "teacher validation",
            epoch,
            step,
        )
    };
    train(&trainee, &varmap, loader, &opts, &spec, validate)
}

/// `cobev eval --config teacher.json --checkpoint CKPT`: the teacher on a split (with the
/// frames' LiDAR), written and evaluated like a detector's predictions.
pub fn eval_teacher_checkpoint(
    cfg: &TrainConfig,
    ckpt: &Path,
    run: &EvalRun,
) -> Result<EvalOutcome> {
    let tcfg = cfg.teacher.clone().ok_or_else(|| {
        PipelineError::invalid(format!("{}: no `teacher` section", cfg.path.display()))
    })?;
    configure_threads(cfg.threads);
    let frozen = load_teacher(ckpt)?;
    checkpoint::check_config_ignoring(
        &frozen.checkpoint,
        &frozen.state,
        &teacher_model_json(&cfg.model, &tcfg),
        &crate::config::NOT_IN_WEIGHTS,
    )?;
    let ds = with_points(&*crate::setup::open_split(cfg, &run.split)?)?;
    let eval_cfg = eval_config(cfg)?;
    let p = TeacherPredictor {
        teacher: &frozen.teacher,
        base: DetectorPredictor::new(
            &frozen.teacher.detector,
            &ds,
            eval_cfg.protocol,
            run.batch_size.unwrap_or(cfg.train.batch_size),
        ),
    };
    evaluate_split(&ds, &p, &eval_cfg, run)
}

// ---------------------------------------------------------------------------------------------
// The student run
// ---------------------------------------------------------------------------------------------

/// A checkpoint folder from `--teacher`: a checkpoint folder, a file in one, or a run folder
/// (its latest checkpoint).
pub fn resolve_teacher(path: &Path) -> Result<PathBuf> {
    if path.join(checkpoint::CHECKPOINT_DIR).is_dir() {
        return checkpoint::latest(path)?
            .ok_or_else(|| PipelineError::checkpoint(path, "the run folder holds no checkpoint"));
    }
    checkpoint::resolve(path)
}

/// A frozen teacher: rebuilt from a teacher checkpoint's stored config, its weights plain
/// tensors (not `Var`s: nothing can train them and no autograd graph is kept for them).
pub struct FrozenTeacher {
    pub teacher: Teacher<Detector>,
    pub detector_config: DetectorConfig,
    pub teacher_config: TeacherConfig,
    pub checkpoint: PathBuf,
    pub state: CheckpointState,
}

/// Loads `--teacher CKPT` (see [`FrozenTeacher`]); the file must hold exactly the teacher's
/// tensors, with their shapes.
pub fn load_teacher(path: &Path) -> Result<FrozenTeacher> {
    let dir = resolve_teacher(path)?;
    let state = checkpoint::read_state(&dir)?;
    if checkpoint::fingerprint(&state.model_config) != state.config_hash {
        return Err(PipelineError::checkpoint(
            &dir,
            "state.json was edited: its config copy does not match its fingerprint",
        ));
    }
    let (dcfg, tcfg) =
        split_teacher_model_json(&state.model_config, &dir.join(checkpoint::STATE_FILE))?;
    let build = |vb: VarBuilder| -> candle_core::Result<Teacher<Detector>> {
        let det = Detector::new(dcfg.clone(), vb.clone())?;
        Teacher::new(det, &tcfg, &dcfg.grid, dcfg.convention, vb)
    };
    let (_, shapes) = shape_only(build)?;
    let model_path = dir.join(checkpoint::MODEL_FILE);
    let tensors: HashMap<String, Tensor> = checkpoint::load_tensors(&model_path)?;
    let mut problems = Vec::new();
    for (n, s) in &shapes {
        match tensors.get(n) {
            None => problems.push(format!("`{n}` missing from the file")),
            Some(t) if t.dims() != s.as_slice() => {
                problems.push(format!("`{n}`: file {:?}, model {s:?}", t.dims()))
            }
            Some(_) => {}
        }
    }
    for k in tensors.keys().filter(|k| !shapes.contains_key(*k)) {
        problems.push(format!("`{k}` in the file but not in the teacher"));
    }
    if !problems.is_empty() {
        problems.sort();
        let n = problems.len();
        problems.truncate(20);
        return Err(PipelineError::checkpoint(
            &model_path,
            format!(
                "does not fit the teacher ({n} problem(s)): {}",
                problems.join("; ")
            ),
        ));
    }
    let tensors = tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
        .collect::<Result<HashMap<_, _>>>()?;
    let teacher = build(VarBuilder::from_tensors(
        tensors,
        DType::F32,
        &crate::device::current(),
    ))?;
    Ok(FrozenTeacher {
        teacher,
        detector_config: dcfg,
        teacher_config: tcfg,
        checkpoint: dir,
        state,
    })
}

/// The student as a [`TrainModel`]: Appendix B's total loss against a frozen teacher.
pub struct StudentTrainee {
    pub student: DetectorTrainee,
    pub adapter: Option<DistillAdapter>,
    pub teacher: Teacher<Detector>,
    pub cfg: DistillConfig,
}

impl StudentTrainee {
    /// A seeded student (the detector of `det`) with its adapter (identity-initialised) on one
    /// `VarMap`.
    pub fn build(
        det: &DetectorConfig,
        cfg: &DistillConfig,
        teacher: Teacher<Detector>,
        seed: u64,
    ) -> Result<(VarMap, Self)> {
        let (vm, d) = build(det, seed)?;
        let adapter = if cfg.adapter {
            let vb = seeded_var_builder(&vm, seed, DType::F32, &crate::device::current());
            let a = DistillAdapter::new(det.lifting.context_channels, vb.pp(ADAPTER_PREFIX))?;
            DistillAdapter::init_identity(&vm, ADAPTER_PREFIX)?;
            Some(a)
        } else {
            None
        };
        Ok((
            vm,
            StudentTrainee {
                student: DetectorTrainee::new(d, seed),
                adapter,
                teacher,
                cfg: cfg.clone(),
            },
        ))
    }
}

impl TrainModel for StudentTrainee {
    type Batch = LidarBatch;

    fn losses(&self, b: &LidarBatch) -> Result<Losses> {
        // Eval mode: running BatchNorm statistics, no dropout; plain tensors: no graph.
        let t = self.teacher.forward_t(&b.batch, &b.cloud_refs(), false)?;
        let det = self.student.detector();
        let s = student_levels(&*det, &b.batch, true)?;
        let spec = det.target_spec();
        let targets = build_targets(spec, &b.batch.gt);
        let loss_cfg = &det.config().loss;
        let dl = detection_loss(&s.head, &targets, loss_cfg)?;
        let l = distillation_loss(
            &s,
            &t,
            self.adapter.as_ref(),
            &dl,
            &DistillInputs {
                targets: &targets,
                spec,
                gts: &b.batch.gt,
                loss_cfg,
                cfg: &self.cfg,
            },
        )?;
        let mut parts = loss_parts(&dl)?;
        parts.insert("distill_low".into(), l.low.detach());
        parts.insert("distill_high".into(), l.high.detach());
        parts.insert("distill_response".into(), l.response.total.detach());
        Ok(Losses {
            total: l.total,
            parts,
        })
    }

    fn begin_step(&self, global_step: u64) {
        self.student.begin_step(global_step)
    }

    /// The student's trainable variables; the adapter shares its `VarMap` and its rule.
    fn trainable_vars(&self, varmap: &VarMap) -> Vec<(String, Var)> {
        self.student.trainable_vars(varmap)
    }
}

/// `cobev train --config student.json --teacher CKPT`.
pub fn train_student(cfg: &TrainConfig, run: &TrainRun, teacher: &Path) -> Result<RunSummary> {
    if cfg.teacher.is_some() {
        return Err(PipelineError::invalid(format!(
            "{}: --teacher trains a student, but this config has a `teacher` section (it \
             trains a teacher)",
            cfg.path.display()
        )));
    }
    let setup = TrainingSetup::open(cfg, run, Lidar::Train)?;
    let frozen = load_teacher(teacher)?;
    check_alignment(&cfg.model, &frozen.detector_config)?;
    tracing::info!("teacher: {}", frozen.checkpoint.display());
    let dcfg = cfg.distill.clone().unwrap_or_default();
    let (varmap, trainee) =
        StudentTrainee::build(&cfg.model, &dcfg, frozen.teacher, setup.opts.seed)?;
    let loader = Arc::new(LidarLoader::new(
        Arc::clone(&setup.train_ds),
        cfg.augmentation,
        cfg.model.clone(),
    ));
    // The detector's weights (from --init-from or backbone.pretrained); the adapter keeps its
    // identity start.
    setup.init_weights(cfg, run, &varmap, &loader.inner)?;
    let TrainingSetup {
        val_ds,
        eval_cfg,
        opts,
        ..
    } = setup;
    let mut train_config = cfg.raw.clone();
    if let Some(m) = train_config.as_object_mut() {
        m.insert(
            "distill_teacher".into(),
            json!({
                "checkpoint": frozen.checkpoint.display().to_string(),
                "config_hash": frozen.state.config_hash,
                "global_step": frozen.state.global_step,
            }),
        );
    }
    let spec = run_spec(run, cfg.model_json(), train_config);
    let (val_limit, batch) = (cfg.data.val_limit, opts.batch_size);
    let validate = |m: &StudentTrainee, epoch: usize, step: u64| {
        let Some(ds) = &val_ds else { return Ok(None) };
        validate_detector(
            &m.student.detector(),
            ds,
            &eval_cfg,
            batch,
            val_limit,
            epoch,
            step,
        )
    };
    train(&trainee, &varmap, loader, &opts, &spec, validate)
}
