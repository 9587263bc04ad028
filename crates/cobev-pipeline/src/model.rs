//! The CoBEV detector in the pipeline: seeded construction, checkpoint loading, the training
//! adapter ([`DetectorTrainee`]), the augmenting batch loader ([`SampleLoader`]) and the
//! inference adapter ([`DetectorPredictor`]).

use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{DType, Device, Var};
use candle_nn::VarMap;
use cobev_data::augmentation::augment::AugmentConfig;
use cobev_data::augmentation::params::{aug_rng, RngStream};
use cobev_data::dataset::Dataset;
use cobev_data::formats::kitti::KittiObject;
use cobev_data::sample::{ClassList, Sample};
use cobev_eval::Protocol;
use cobev_model::batch::{Batch, SampleAugmentation};
use cobev_model::config::DetectorConfig;
use cobev_model::detector::Detector;
use cobev_model::head::decode::{to_kitti, KittiExport};
use cobev_model::nn::Dropout;
use rayon::prelude::*;

use crate::config::NOT_IN_WEIGHTS;
use crate::error::{PipelineError, Result};
use crate::evaluation::inference::{perturb_sample, InferFrame, Predictor};
use crate::training::checkpoint::{self, CheckpointState};
use crate::training::init::seeded_var_builder;
use crate::training::loader::mix64;
use crate::training::train::{BatchLoader, Losses, TrainModel};

/// A detector with seeded weights (a pure function of `seed` and the parameter names).
pub fn build(cfg: &DetectorConfig, seed: u64) -> Result<(VarMap, Detector)> {
    let est = cobev_model::config::memory::MemoryEstimate::of(cfg);
    check_memory(
        est.inference(1),
        &format!("a forward pass of `{}`", cfg.name),
    )?;
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, seed, DType::F32, &crate::device::current());
    let det = Detector::new(cfg.clone(), vb)?;
    Ok((vm, det))
}

/// [`check_memory`] for a training step of `batch` samples of the detector built on `varmap`
/// (its activations by the config's estimate, plus four f32 per stored tensor element).
pub fn check_training_memory(cfg: &DetectorConfig, varmap: &VarMap, batch: usize) -> Result<()> {
    let elems: usize = crate::training::checkpoint::varmap_tensors(varmap)
        .values()
        .map(|t| t.elem_count())
        .sum();
    check_memory(
        cobev_model::config::memory::MemoryEstimate::of(cfg).training(batch, elems),
        &format!("a training step of batch {batch}"),
    )
}

/// Refuses work whose estimated memory (`cobev_model::config::memory`) exceeds what this machine has
/// available, before anything large is allocated: candle aborts on a failed allocation.
/// `COBEV_MEMORY_CHECK=off` turns the refusal into a warning: the estimate is an upper bound
/// (it over-states the cpu_r18 step by about 30 %), and a machine with swap, or someone
/// measuring what a config really needs, may want to go past it.
pub fn check_memory(need: u64, what: &str) -> Result<()> {
    if crate::device::on_gpu() {
        // The activations live in the GPU's memory, which candle reports as an error (not an
        // abort) when it runs out; the host's is not what limits the run.
        return Ok(());
    }
    let off = std::env::var("COBEV_MEMORY_CHECK").as_deref() == Ok("off");
    check_memory_against(need, available_memory(), what, off)
}

fn check_memory_against(need: u64, available: Option<u64>, what: &str, off: bool) -> Result<()> {
    use cobev_model::config::memory::gib;
    match available {
        Some(avail) if need > avail && off => {
            tracing::warn!(
                "{what} needs about {} (the config's activation estimate), more than the {} \
                 available; going on (COBEV_MEMORY_CHECK=off)",
                gib(need),
                gib(avail)
            );
            Ok(())
        }
        Some(avail) if need > avail => Err(crate::PipelineError::invalid(format!(
            "{what} needs about {} (the config's activation estimate), more than the {} this \
             machine has available: use a smaller batch, input, grid or width",
            gib(need),
            gib(avail)
        ))),
        _ => Ok(()),
    }
}

/// `MemAvailable` of /proc/meminfo (Linux); `None` where it cannot be read.
fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kb.checked_mul(1024)
}

/// The folder and state of checkpoint `path` (a checkpoint folder or a file in it), after
/// checking that it was made for `cfg` (the fields that do not shape the weights aside).
pub fn checkpoint_for(
    path: &Path,
    cfg: &DetectorConfig,
) -> Result<(std::path::PathBuf, CheckpointState)> {
    let dir = checkpoint::resolve(path)?;
    let state = checkpoint::read_state(&dir)?;
    let model_json = serde_json::to_value(cfg).expect("configs serialise");
    checkpoint::check_config_ignoring(&dir, &state, &model_json, &NOT_IN_WEIGHTS)?;
    Ok((dir, state))
}

/// A detector with the weights of checkpoint `path` (see [`checkpoint_for`]).
pub fn from_checkpoint(
    path: &Path,
    cfg: &DetectorConfig,
) -> Result<(VarMap, Detector, CheckpointState)> {
    let (dir, state) = checkpoint_for(path, cfg)?;
    let (vm, det) = build(cfg, state.seed)?;
    // A distilled student's checkpoint also holds its training-only distill adapter.
    crate::training::checkpoint::load_detector_weights(&dir, &vm)?;
    Ok((vm, det, state))
}

/// The logged parts of a detection loss: `heatmap` and `bbox`, each summed over the tasks,
/// and `depth` / `height` when the lifting is supervised (detached).
pub fn loss_parts(
    l: &cobev_model::head::losses::DetectionLoss,
) -> Result<std::collections::BTreeMap<String, candle_core::Tensor>> {
    let mut heat = Vec::new();
    let mut bbox = Vec::new();
    for t in &l.tasks {
        heat.push(t.heatmap.clone());
        bbox.push(t.bbox.clone());
    }
    let sum = |v: Vec<candle_core::Tensor>| -> Result<candle_core::Tensor> {
        Ok(candle_core::Tensor::stack(&v, 0)?.sum_all()?.detach())
    };
    let mut parts = std::collections::BTreeMap::new();
    parts.insert("heatmap".to_string(), sum(heat)?);
    parts.insert("bbox".to_string(), sum(bbox)?);
    for (name, t) in [("depth", &l.depth), ("height", &l.height)] {
        if let Some(t) = t {
            parts.insert(name.to_string(), t.detach());
        }
    }
    Ok(parts)
}

/// The training side of the detector. Dropout masks are keyed by (seed, step), so a resumed run
/// draws the masks the uninterrupted run drew.
pub struct DetectorTrainee {
    det: Mutex<Detector>,
    seed: u64,
}

impl DetectorTrainee {
    pub fn new(det: Detector, seed: u64) -> Self {
        DetectorTrainee {
            det: Mutex::new(det),
            seed,
        }
    }

    pub fn detector(&self) -> MutexGuard<'_, Detector> {
        match self.det.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        }
    }

    pub fn into_inner(self) -> Detector {
        match self.det.into_inner() {
            Ok(d) => d,
            Err(p) => p.into_inner(),
        }
    }
}

impl TrainModel for DetectorTrainee {
    type Batch = Batch;

    fn losses(&self, batch: &Batch) -> Result<Losses> {
        let det = self.detector();
        let l = det.forward_train(batch)?;
        Ok(Losses {
            parts: loss_parts(&l)?,
            total: l.total,
        })
    }

    fn begin_step(&self, global_step: u64) {
        let mut det = self.detector();
        let net = &mut det.depth_height_net;
        for (k, branch) in [net.depth.as_mut(), net.height.as_mut()]
            .into_iter()
            .enumerate()
        {
            if let Some(b) = branch {
                let p = b.aspp.dropout.p();
                let seed = mix64(self.seed ^ mix64(global_step.wrapping_mul(2) + k as u64));
                if let Ok(d) = Dropout::new(p, seed) {
                    b.aspp.dropout = d;
                }
            }
        }
    }

    fn trainable_vars(&self, varmap: &VarMap) -> Vec<(String, Var)> {
        self.detector().trainable_vars(varmap)
    }
}

/// Loads training batches: decode, camera-perturbation augmentation, random ida and bda (all
/// drawn from `aug_rng(epoch_seed, sample, stream)`), then the model's [`Batch`].
pub struct SampleLoader {
    ds: Arc<Dataset>,
    aug: AugmentConfig,
    model: DetectorConfig,
}

impl SampleLoader {
    pub fn new(ds: Arc<Dataset>, aug: AugmentConfig, model: DetectorConfig) -> Self {
        SampleLoader { ds, aug, model }
    }

    /// One training sample with its augmentation drawn.
    pub fn sample(&self, i: usize, epoch_seed: u64) -> Result<(Sample, SampleAugmentation)> {
        let mut s = self.ds.load(i)?;
        let p = self.aug.perturbation.sample(&mut aug_rng(
            epoch_seed,
            i as u64,
            RngStream::Perturbation,
        ));
        perturb_sample(&mut s, &p, self.aug.perturbation.warp)?;
        let ida = self.aug.ida.sample(
            s.image.dimensions(),
            true,
            &mut aug_rng(epoch_seed, i as u64, RngStream::Ida),
        );
        let mut bda = self
            .aug
            .bda
            .sample(true, &mut aug_rng(epoch_seed, i as u64, RngStream::Bda));
        if self.aug.mirror && ida.flip {
            bda = bda.mirrored();
        }
        Ok((s, SampleAugmentation { ida, bda }))
    }
}

impl SampleLoader {
    /// Sets the camera vector's normalisation (`lifting.camera_norm = frozen`) to the mean and
    /// variance of the camera vectors of up to `n` training samples spread evenly over the
    /// split, each with its epoch-0 augmentation drawn (`epoch_seed`): what the network sees.
    pub fn set_camera_norm_stats(&self, vm: &VarMap, n: usize, epoch_seed: u64) -> Result<()> {
        use cobev_model::lifting::lifting_geometry::LiftingCamera;
        let len = self.ds.len();
        let n = n.clamp(1, len.max(1));
        let picks: Vec<usize> = (0..n).map(|k| k * len / n).collect();
        let vectors = picks
            .par_iter()
            .map(|&i| {
                let (s, a) = self.sample(i, epoch_seed)?;
                let cam = LiftingCamera::new(s.calib.clone(), a.ida.matrix(), a.bda.matrix())
                    .map_err(|e| {
                        let frame = self.ds.source().describe_frame(&s.id);
                        PipelineError::invalid(format!("{frame}: {e}"))
                    })?;
                Ok(cam.camera_vector())
            })
            .collect::<Result<Vec<_>>>()?;
        let m = vectors.len() as f64;
        let mut mean = [0f64; 27];
        for v in &vectors {
            for (a, x) in mean.iter_mut().zip(v) {
                *a += x / m;
            }
        }
        let mut var = [0f64; 27];
        for v in &vectors {
            for ((a, x), mu) in var.iter_mut().zip(v).zip(&mean) {
                *a += (x - mu).powi(2) / m;
            }
        }
        let data = vm.data().lock().unwrap_or_else(|p| p.into_inner());
        for (name, vals) in [("running_mean", mean), ("running_var", var)] {
            let key = format!("{}{name}", cobev_model::detector::CAMERA_NORM_PREFIX);
            let Some(v) = data.get(&key) else {
                return Err(PipelineError::invalid(format!(
                    "the detector has no `{key}`"
                )));
            };
            let vals: Vec<f32> = vals.iter().map(|&x| x as f32).collect();
            v.set(
                &candle_core::Tensor::from_vec(vals, 27, &Device::Cpu)?
                    .to_dtype(v.dtype())?
                    .to_device(v.device())?,
            )?;
        }
        tracing::info!(
            samples = vectors.len(),
            "camera-vector normalisation set from the training split"
        );
        Ok(())
    }
}

impl BatchLoader for SampleLoader {
    type Batch = Batch;

    fn num_samples(&self) -> usize {
        self.ds.len()
    }

    fn load(&self, indices: &[usize], epoch_seed: u64) -> Result<Batch> {
        let items = indices
            .par_iter()
            .map(|&i| self.sample(i, epoch_seed))
            .collect::<Result<Vec<_>>>()?;
        let (samples, augs): (Vec<Sample>, Vec<SampleAugmentation>) = items.into_iter().unzip();
        Batch::from_samples(
            &samples,
            &augs,
            &self.ds.options().classes,
            &self.model,
            &crate::device::current(),
        )
        .map_err(|e| {
            // The batch names the sample; the dataset knows the files its geometry came from.
            let msg = e.to_string();
            match samples
                .iter()
                .find(|s| msg.contains(&format!("sample {}:", s.id)))
            {
                Some(s) => PipelineError::invalid(format!(
                    "{}: {msg}",
                    self.ds.source().describe_frame(&s.id)
                )),
                None => e.into(),
            }
        })
    }
}

/// The `result2kitti` export of a benchmark (class map and score threshold). `rotation_y`:
/// the reference's `π/2 − yaw` belongs to its own box convention (`reference_dx_w`); with the
/// physical convention the yaw is the heading itself, and the label converter's
/// `−π/2 − yaw` gives it the angle the benchmark's labels hold (`π/2 − yaw` turned every
/// detection around: no AP was lost, as IoU ignores it and AOS reads alpha, but every
/// `rotation_y` pointed backwards).
pub fn kitti_export(protocol: Protocol, cfg: &DetectorConfig) -> KittiExport {
    let base = match protocol {
        Protocol::Rope3d => KittiExport::rope3d(),
        _ => KittiExport::dair(),
    };
    KittiExport {
        score_threshold: cfg.decode.kitti_score_threshold,
        ry: match cfg.box_convention {
            cobev_model::config::BoxConvention::Physical => {
                cobev_data::formats::dair::RyConvention::LabelConverter
            }
            cobev_model::config::BoxConvention::ReferenceDxW => base.ry,
        },
        ..base
    }
}

/// Inference with a detector: the test-time ida, `forward_infer`, then the KITTI rows in the
/// camera frame of each frame's original calibration.
pub struct DetectorPredictor<'a> {
    pub det: &'a Detector,
    pub classes: ClassList,
    pub export: KittiExport,
    pub batch_size: usize,
}

impl<'a> DetectorPredictor<'a> {
    pub fn new(det: &'a Detector, ds: &Dataset, protocol: Protocol, batch_size: usize) -> Self {
        Self::with_classes(det, ds.options().classes.clone(), protocol, batch_size)
    }

    /// With the class list the frames' objects index (irrelevant for frames without objects).
    pub fn with_classes(
        det: &'a Detector,
        classes: ClassList,
        protocol: Protocol,
        batch_size: usize,
    ) -> Self {
        DetectorPredictor {
            export: kitti_export(protocol, det.config()),
            det,
            classes,
            batch_size: batch_size.max(1),
        }
    }

    /// The batch of frames as the network sees them at test time.
    pub fn batch(&self, frames: &[InferFrame]) -> Result<Batch> {
        let cfg = self.det.config();
        let samples: Vec<Sample> = frames.iter().map(|f| f.sample.clone()).collect();
        let augs: Vec<SampleAugmentation> = samples
            .iter()
            .map(|s| SampleAugmentation::test_time(s.image.dimensions(), cfg))
            .collect();
        Ok(Batch::from_samples(
            &samples,
            &augs,
            &self.classes,
            cfg,
            &crate::device::current(),
        )?)
    }
}

impl Predictor for DetectorPredictor<'_> {
    fn batch_size(&self) -> usize {
        self.batch_size
    }

    fn predict(&self, frames: &[InferFrame]) -> Result<Vec<Vec<KittiObject>>> {
        let batch = self.batch(frames)?;
        let dets = self.det.forward_infer(&batch)?;
        if dets.len() != frames.len() {
            return Err(PipelineError::invalid(format!(
                "the detector returned {} results for {} frames",
                dets.len(),
                frames.len()
            )));
        }
        let names = self.det.config().head.class_names();
        Ok(dets
            .iter()
            .zip(frames)
            .map(|(d, f)| to_kitti(d, &names, &f.original_calib, &self.export))
            .collect())
    }
}

#[cfg(test)]
mod memory_tests {
    use super::*;

    #[test]
    fn physical_boxes_are_exported_with_the_ground_truths_heading() {
        // A detection equal to a DAIR-V2X-I object must get the rotation_y (and alpha) the
        // benchmark's ground-truth converter writes for that object.
        use cobev_data::formats::dair::{objects_to_kitti, DairObject, KittiConversion};
        use cobev_data::frames::{wrap_angle, CameraCalib, EgoBox, Vec3};
        use cobev_model::head::decode::{to_kitti, Detection};
        let calib = CameraCalib::roadside(
            nalgebra::Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 180.0, 0.0, 0.0, 1.0),
            (640, 360),
            Vec3::new(0.2, -0.3, 7.0),
            0.05,
            0.2,
            0.0,
        );
        let cfg = DetectorConfig::default();
        let names = cfg.head.class_names();
        let car = names.iter().position(|c| c == "car").unwrap();
        for yaw in [-2.5, -0.7, 0.4, 1.6, 3.0] {
            let b = EgoBox {
                center: Vec3::new(30.0, -2.0, 0.8),
                l: 4.5,
                w: 1.9,
                h: 1.6,
                yaw,
            };
            let gt = objects_to_kitti(
                &[DairObject::from_ego_box(
                    "car",
                    &b,
                    [0.0, 0.0, 10.0, 10.0],
                    0.0,
                )],
                &calib.ego2cam(),
                &KittiConversion::default(),
            );
            let det = Detection {
                ego_box: b,
                score: 0.9,
                label: car,
                task: 0,
                velocity: None,
            };
            let export = kitti_export(Protocol::DairV2xI, &cfg);
            let pred = to_kitti(&[det], &names, &calib, &export);
            let (p, g) = (&pred[0], &gt[0]);
            assert!(
                wrap_angle(p.rotation_y - g.rotation_y).abs() < 1e-4,
                "{yaw}: {p:?} {g:?}"
            );
            assert!(
                wrap_angle(p.alpha - g.alpha).abs() < 1e-4,
                "{yaw}: {p:?} {g:?}"
            );
        }
    }

    #[test]
    fn work_that_does_not_fit_is_refused_with_both_figures() {
        let e = check_memory_against(3 << 30, Some(1 << 30), "a training step of batch 4", false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("batch 4") && e.contains("3.00 GiB") && e.contains("1.00 GiB"),
            "{e}"
        );
        check_memory_against(1 << 30, Some(3 << 30), "x", false).unwrap();
        check_memory_against(u64::MAX, None, "x", false).unwrap();
        // COBEV_MEMORY_CHECK=off: a warning, not a refusal.
        check_memory_against(3 << 30, Some(1 << 30), "x", true).unwrap();
        assert!(available_memory().is_none_or(|m| m > 0));
    }
}
