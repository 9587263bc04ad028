//! Inference over a dataset split: load (and optionally perturb) every frame on a background
//! thread, run a [`Predictor`], write KITTI prediction files, and collect the frames with their
//! ground truth for `cobev_eval::evaluate`.
//!
//! Frames and calibration: a predictor sees the frame's image and calibration (the perturbed
//! ones during a robustness sweep) and writes its boxes in the camera frame of the dataset's
//! *own* calibration ([`InferFrame::original_calib`]), as the reference's `result2kitti` reads
//! the calib files from disk. The ground truth stays where the dataset puts it: a perturbation
//! moves the camera, not the world.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use cobev_data::augmentation::perturb::{CameraPerturbation, PerturbConfig, WarpMethod};
use cobev_data::classes::ClassMap;
use cobev_data::dataset::{Dataset, Source};
use cobev_data::formats::dair::KittiConversion;
use cobev_data::formats::kitti::{self, KittiObject, Precision};
use cobev_data::formats::rope3d::fix_angles;
use cobev_data::frames::CameraCalib;
use cobev_data::sample::Sample;
use cobev_eval::FrameLabels;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use crate::error::{PipelineError, Result};
use crate::training::loader::{batches, Prefetcher};

/// One frame handed to a [`Predictor`].
#[derive(Debug, Clone)]
pub struct InferFrame {
    /// Position in the split.
    pub index: usize,
    /// What the camera delivered: image and calibration, perturbed during a robustness sweep.
    pub sample: Sample,
    /// The dataset's calibration of the frame: predictions are written in its camera frame.
    pub original_calib: CameraCalib,
    pub perturbation: CameraPerturbation,
}

/// Something that detects 3D boxes in frames (the detector, an exported bundle, or a test
/// oracle).
pub trait Predictor: Sync {
    /// Frames per call of [`Predictor::predict`].
    fn batch_size(&self) -> usize {
        1
    }
    /// KITTI rows with scores, in the camera frame of each frame's `original_calib`, one list
    /// per frame.
    fn predict(&self, frames: &[InferFrame]) -> Result<Vec<Vec<KittiObject>>>;
}

/// Applies a camera perturbation to a sample: the image is warped and the calibration and
/// ground plane replaced by the perturbed ones; the objects (ego frame) are unchanged.
pub fn perturb_sample(sample: &mut Sample, p: &CameraPerturbation, warp: WarpMethod) -> Result<()> {
    if p.is_identity() {
        return Ok(());
    }
    let (calib, image) = p.apply(&sample.calib, &sample.image, warp).map_err(|e| {
        PipelineError::invalid(format!("frame {}: camera perturbation: {e}", sample.id))
    })?;
    sample.ground = calib.ground();
    sample.calib = calib;
    sample.image = image;
    Ok(())
}

/// The ground truth of frame `id` as the benchmark's evaluator reads it: DAIR-V2X-I through the
/// BEVHeight/CoBEV KITTI converter (`label/camera`, classes merged into Car/Pedestrian/Cyclist);
/// Rope3D as `rope2kitti.py` writes it (Car, Bus = truck + bus, Cyclist, Pedestrian; truncation
/// 0; 2D-only rows dropped; the α > π fix); a KITTI export as its `label_2` file.
pub fn ground_truth(source: &Source, id: &str) -> Result<Vec<KittiObject>> {
    Ok(match source {
        Source::Dair(d) => d.kitti_labels(id, &KittiConversion::default())?,
        Source::Rope3d(d) => {
            let map = ClassMap::preset("rope3d-kitti").expect("built-in preset");
            d.labels(id)?
                .into_iter()
                .filter(|o| o.location.iter().sum::<f64>() >= 1e-8)
                .filter_map(|mut o| {
                    o.kind = map.get(&o.kind)?.to_string();
                    o.truncated = 0.0;
                    fix_angles(&mut o);
                    Some(o)
                })
                .collect()
        }
        Source::Kitti(d) => d.labels(id)?,
    })
}

/// The Rope3D ROI-mask key of a frame (the first value of its calib file as written); `None`
/// for DAIR-V2X-I, which has no ROI masks.
fn roi_key(source: &Source, id: &str) -> Result<Option<String>> {
    let path = match source {
        Source::Dair(_) => return Ok(None),
        Source::Rope3d(d) => d.calib_path(id)?,
        Source::Kitti(d) => d.calib_path(id),
    };
    Ok(cobev_eval::labels::read_calib_info(&path)?.roi_key)
}

/// Options of [`run_inference`].
#[derive(Debug, Clone)]
pub struct InferOptions {
    /// Perturb every frame with draws of this config, keyed by (`seed`, split position).
    pub perturbation: Option<PerturbConfig>,
    pub seed: u64,
    /// Write `<pred_dir>/<id>.txt` (KITTI rows, 4 decimals as `result2kitti`).
    pub pred_dir: Option<PathBuf>,
    /// Only the first `limit` frames of the split.
    pub limit: Option<usize>,
    pub prefetch: usize,
    pub progress: bool,
}

impl Default for InferOptions {
    fn default() -> Self {
        InferOptions {
            perturbation: None,
            seed: 0,
            pred_dir: None,
            limit: None,
            prefetch: 2,
            progress: true,
        }
    }
}

/// What [`run_inference`] produced.
#[derive(Debug, Clone)]
pub struct InferOutput {
    /// GT (evaluator form) and predictions of every frame, in split order.
    pub frames: Vec<FrameLabels>,
    pub perturbations: Vec<CameraPerturbation>,
    pub wall_s: f64,
}

impl InferOutput {
    pub fn frames_per_s(&self) -> f64 {
        self.frames.len() as f64 / self.wall_s.max(1e-9)
    }
}

fn load_frame(ds: &Dataset, i: usize, opts: &InferOptions) -> Result<(InferFrame, FrameLabels)> {
    let mut sample = ds.load(i)?;
    let original_calib = sample.calib.clone();
    let id = sample.id.clone();
    let gt = ground_truth(ds.source(), &id)?;
    let labels = FrameLabels {
        id: id.clone(),
        gt,
        pred: Vec::new(),
        ground: Some(sample.ground),
        cam2ego: Some(original_calib.cam2ego),
        roi_key: roi_key(ds.source(), &id)?,
    };
    let perturbation = match &opts.perturbation {
        Some(cfg) => cfg.sample_for(opts.seed, i as u64),
        None => CameraPerturbation::IDENTITY,
    };
    if let Some(cfg) = &opts.perturbation {
        perturb_sample(&mut sample, &perturbation, cfg.warp)?;
    }
    Ok((
        InferFrame {
            index: i,
            sample,
            original_calib,
            perturbation,
        },
        labels,
    ))
}

/// Runs `predictor` over the split of `ds` (see the module docs).
pub fn run_inference<P: Predictor>(
    ds: &Arc<Dataset>,
    predictor: &P,
    opts: &InferOptions,
) -> Result<InferOutput> {
    if let Some(cfg) = &opts.perturbation {
        cfg.validate()
            .map_err(|e| PipelineError::invalid(format!("perturbation: {e}")))?;
    }
    let n = opts.limit.map_or(ds.len(), |l| l.min(ds.len()));
    if n == 0 {
        return Err(PipelineError::invalid(format!(
            "the split of {} has no frames",
            ds.source().root().display()
        )));
    }
    if let Some(dir) = &opts.pred_dir {
        std::fs::create_dir_all(dir).map_err(|e| cobev_data::DataError::io(dir, e))?;
    }
    let started = Instant::now();
    let order: Vec<usize> = (0..n).collect();
    let work = batches(&order, predictor.batch_size().max(1), false);
    let (ds2, o2) = (Arc::clone(ds), opts.clone());
    let loader = Prefetcher::new(work, opts.prefetch, move |ix: &[usize]| {
        ix.par_iter()
            .map(|&i| load_frame(&ds2, i, &o2))
            .collect::<Result<Vec<_>>>()
    });
    let bar = if opts.progress {
        ProgressBar::new(n as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("inference [{bar:30}] {pos}/{len} frames {msg} (eta {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let mut frames = Vec::with_capacity(n);
    let mut perturbations = Vec::with_capacity(n);
    for item in loader {
        let (inputs, mut labels): (Vec<InferFrame>, Vec<FrameLabels>) = item?.into_iter().unzip();
        let preds = predictor.predict(&inputs)?;
        if preds.len() != inputs.len() {
            return Err(PipelineError::invalid(format!(
                "the predictor returned {} results for {} frames",
                preds.len(),
                inputs.len()
            )));
        }
        for ((f, l), p) in inputs.iter().zip(&mut labels).zip(preds) {
            if let Some(bad) = p.iter().find(|o| o.score.is_none()) {
                return Err(PipelineError::invalid(format!(
                    "frame {}: prediction `{}` has no score",
                    f.sample.id, bad.kind
                )));
            }
            // Evaluate exactly what the files hold: rows rounded to 4 decimals.
            let text = kitti::format_labels(&p, Precision::Decimals(4));
            let path = opts.pred_dir.as_deref().map_or_else(
                || PathBuf::from(format!("{}.txt", f.sample.id)),
                |d| pred_path(d, &f.sample.id),
            );
            if opts.pred_dir.is_some() {
                cobev_data::error::write_atomic(&path, text.as_bytes())?;
            }
            l.pred = kitti::parse_labels(&text, &path)?;
            perturbations.push(f.perturbation);
        }
        frames.append(&mut labels);
        bar.set_position(frames.len() as u64);
        let fps = frames.len() as f64 / started.elapsed().as_secs_f64().max(1e-9);
        bar.set_message(format!("{fps:.2} frames/s"));
    }
    bar.finish_and_clear();
    if frames.len() != n {
        return Err(PipelineError::invalid(format!(
            "the loader stopped after {} of {n} frames",
            frames.len()
        )));
    }
    Ok(InferOutput {
        frames,
        perturbations,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// `<dir>/<id>.txt`.
pub fn pred_path(dir: &Path, id: &str) -> PathBuf {
    dir.join(format!("{id}.txt"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::protocol::{evaluate, headline_ap};
    use crate::testutil::{open, write_dair, Oracle};
    use cobev_eval::EvalConfig;

    #[test]
    fn oracle_inference_writes_predictions_and_scores_100() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(dir.path(), 16).unwrap();
        let ds = open(dir.path(), "val");
        let pred = dir.path().join("pred");
        let opts = InferOptions {
            pred_dir: Some(pred.clone()),
            progress: false,
            ..Default::default()
        };
        let out = run_inference(&ds, &Oracle::new(dir.path(), false), &opts).unwrap();
        assert_eq!(out.frames.len(), 8);
        assert_eq!(
            out.frames.iter().map(|f| f.id.as_str()).collect::<Vec<_>>()[..3],
            ["000001", "000003", "000005"]
        );
        for f in &out.frames {
            assert_eq!(f.gt.len(), 6);
            assert!(f.gt.iter().all(|o| o.kind == "Car"));
            // The file holds exactly the evaluated rows.
            let back = kitti::read_labels(pred_path(&pred, &f.id)).unwrap();
            assert_eq!(back, f.pred);
        }
        assert!(out.perturbations.iter().all(|p| p.is_identity()));
        let r = evaluate(&out.frames, &EvalConfig::dair_v2x_i()).unwrap();
        for d in ["easy", "moderate", "hard"] {
            assert_eq!(headline_ap(&r, "Car", d), Some(100.0), "{d}");
        }
    }

    #[test]
    fn perturbation_is_seeded_per_frame_and_warps_the_image() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(dir.path(), 4).unwrap();
        let ds = open(dir.path(), "train");
        let p = PerturbConfig::robustness(cobev_data::augmentation::perturb::PerturbFactors::ALL);
        let run = |seed| {
            let opts = InferOptions {
                perturbation: Some(p),
                seed,
                progress: false,
                ..Default::default()
            };
            run_inference(&ds, &Oracle::new(dir.path(), false), &opts)
                .unwrap()
                .perturbations
        };
        let (a, b, c) = (run(3), run(3), run(4));
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(a.iter().all(|q| !q.is_identity()));
        assert_eq!(a[1], p.sample_for(3, 1));
        // The sample a predictor sees is warped and recalibrated.
        let mut s = ds.load(0).unwrap();
        let before = s.clone();
        perturb_sample(&mut s, &a[0], p.warp).unwrap();
        assert_ne!(s.calib, before.calib);
        assert_ne!(s.image, before.image);
        assert_eq!(s.objects, before.objects);
        assert!((s.calib.fx() / before.calib.fx() - a[0].focal_scale).abs() < 1e-12);
    }

    #[test]
    fn real_rope3d_frame_ground_truth_and_rope_score() {
        use cobev_data::dataset::{DatasetSpec, Source};
        use cobev_data::formats::rope3d::Rope3dDataset;
        let root = cobev_testkit::fixtures::fixture_path("real/rope3d-demo");
        let d = Rope3dDataset::open(&root).unwrap();
        let token = d.tokens()[0].clone();
        // rope2kitti: car → Car; cyclist, motorcyclist, tricyclist → Cyclist; pedestrian;
        // trafficcone and unknown_unmovable dropped; the 2D-only motorcyclist dropped.
        let gt = ground_truth(&Source::Rope3d(d.clone()), &token).unwrap();
        let count = |k: &str| gt.iter().filter(|o| o.kind == k).count();
        assert_eq!(
            (count("Car"), count("Cyclist"), count("Pedestrian")),
            (15, 5, 2)
        );
        assert_eq!(gt.len(), 22);
        assert!(gt.iter().all(|o| o.truncated == 0.0 && !o.is_2d_only()));
        assert!(gt.iter().all(|o| o.alpha <= std::f64::consts::PI));
        // The pipeline on that frame with an exact oracle: the Rope3D protocol's similarity
        // terms are perfect and the Rope score is computed.
        let ds = std::sync::Arc::new(
            DatasetSpec::new(cobev_data::dataset::DatasetFormat::Rope3d, &root, "all")
                .open()
                .unwrap(),
        );
        let opts = InferOptions {
            progress: false,
            ..Default::default()
        };
        let out = run_inference(&ds, &Oracle::of(Source::Rope3d(d)), &opts).unwrap();
        assert!(out.frames[0].ground.is_some());
        let r = evaluate(&out.frames, &EvalConfig::rope3d()).unwrap();
        let car = r
            .similarity
            .iter()
            .find(|s| s.class == "car" && s.iou_threshold == 0.5)
            .unwrap();
        let t = car.all.as_ref().expect("matches");
        assert!(car.matched_count >= 10, "{}", car.matched_count);
        for (name, v) in [
            ("ACS", t.acs),
            ("AOS", t.aos),
            ("AAS", t.aas),
            ("AGD", t.agd),
        ] {
            assert!((v - 1.0).abs() < 1e-3, "{name} = {v}");
        }
        assert!(!r.rope_scores.is_empty());
    }

    #[test]
    fn a_missing_image_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(dir.path(), 4).unwrap();
        std::fs::remove_file(dir.path().join("image/000003.jpg")).unwrap();
        let ds = open(dir.path(), "val");
        let opts = InferOptions {
            progress: false,
            ..Default::default()
        };
        let e = run_inference(&ds, &Oracle::new(dir.path(), false), &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("000003.jpg"), "{e}");
    }
}
