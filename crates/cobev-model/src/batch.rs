//! Model input: a batch of samples with their augmentation applied (geometry.md §2, §5).
//!
//! For each sample the ida resamples the image to the network input size (`frustum.final_dim`)
//! and enters the lifting geometry; the bda transforms the lifted points (through the
//! geometry) and the ground-truth boxes. Camera perturbation (`cobev_data::augmentation::perturb`) is applied
//! by the data pipeline before, to the sample's image and calibration, so a perturbed sample
//! arrives here already consistent.

use candle_core::{bail, Device, Result, Tensor};
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::sample::{ClassList, Sample};

use crate::config::DetectorConfig;
use crate::head::targets::GtObject;
use crate::image::image_norm::normalize_rgb;
use crate::lifting::depth_height_supervision::LiftTargets;
use crate::lifting::frustum::Frustum;
use crate::lifting::lifting_geometry::LiftingCamera;

/// The augmentation of one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleAugmentation {
    pub ida: IdaParams,
    pub bda: BdaParams,
}

impl SampleAugmentation {
    /// The reference's test-time augmentation for an image of `image_wh`: the centred resize
    /// crop to `final_dim` (ida = diag(0.8, 0.8, 1, 1) for 1920×1080 → 864×1536), bda = I.
    pub fn test_time(image_wh: (u32, u32), cfg: &DetectorConfig) -> Self {
        let [h, w] = cfg.frustum.final_dim;
        SampleAugmentation {
            ida: IdaParams::test_time(image_wh, [h as u32, w as u32], [0.0, 0.0]),
            bda: BdaParams::IDENTITY,
        }
    }
}

/// Everything the detector reads from a batch (one camera per sample).
#[derive(Debug, Clone)]
pub struct Batch {
    pub ids: Vec<String>,
    /// Normalised images [B, 3, H, W] (f32, channel order and statistics of `cfg.image`).
    pub images: Tensor,
    /// Calibration (at the original resolution), ida and bda of each sample.
    pub cameras: Vec<LiftingCamera>,
    /// The 27-d camera vectors [B, 27] (geometry.md §8), f32.
    pub camera_vectors: Tensor,
    /// Ground truth in the bda-augmented ego frame, labels indexing `cfg.head.class_names()`.
    pub gt: Vec<Vec<GtObject>>,
    /// Per-cell depth/height bin targets, when some sample carries depth points and the
    /// config's loss weighs them (`depth_height_supervision`).
    pub lift_targets: Option<LiftTargets>,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Builds a batch. `classes` is the list the samples' `class_id`s index (the dataset's);
    /// objects whose class is not one of the head's, or that have no 3D box, are left out.
    pub fn from_samples(
        samples: &[Sample],
        augs: &[SampleAugmentation],
        classes: &ClassList,
        cfg: &DetectorConfig,
        device: &Device,
    ) -> Result<Batch> {
        if samples.is_empty() || samples.len() != augs.len() {
            bail!(
                "batch: {} samples with {} augmentations (need the same non-zero number)",
                samples.len(),
                augs.len()
            );
        }
        let [fh, fw] = cfg.frustum.final_dim;
        let head_classes = cfg.head.class_names();
        let mut images = Vec::with_capacity(samples.len() * 3 * fh * fw);
        let mut cameras = Vec::with_capacity(samples.len());
        let mut vectors = Vec::with_capacity(samples.len() * 27);
        let mut gt = Vec::with_capacity(samples.len());
        for (s, a) in samples.iter().zip(augs) {
            let img = a
                .ida
                .apply_image(&s.image)
                .map_err(|e| candle_core::Error::Msg(format!("sample {}: {e}", s.id)))?;
            if img.dimensions() != (fw as u32, fh as u32) {
                bail!(
                    "sample {}: the ida crop gives a {}×{} image, the network takes {fw}×{fh}",
                    s.id,
                    img.width(),
                    img.height()
                );
            }
            images.extend(normalize_rgb(img.as_raw(), fw, fh, &cfg.image)?);
            let cam = LiftingCamera::new(s.calib.clone(), a.ida.matrix(), a.bda.matrix())
                .map_err(|e| candle_core::Error::Msg(format!("sample {}: {e}", s.id)))?;
            vectors.extend(cam.camera_vector().iter().map(|&v| v as f32));
            cameras.push(cam);
            let objs = s
                .objects
                .iter()
                .filter_map(|o| {
                    let b = o.ego_box?;
                    let name = classes.name(o.class_id?)?;
                    let label = head_classes.iter().position(|c| c == name)?;
                    // The identity leaves boxes bit-exact (apply_box re-wraps the yaw).
                    let ego_box = if a.bda == BdaParams::IDENTITY {
                        b
                    } else {
                        a.bda.apply_box(&b)
                    };
                    Some(GtObject {
                        ego_box,
                        label,
                        velocity: [0.0, 0.0],
                    })
                })
                .collect();
            gt.push(objs);
        }
        let b = samples.len();
        let supervised = cfg.loss.depth_weight > 0.0 || cfg.loss.height_weight > 0.0;
        let lift_targets = if supervised && samples.iter().any(|s| s.depth_points.is_some()) {
            let frustum = Frustum::new(&cfg.frustum, cfg.convention)
                .map_err(|e| candle_core::Error::Msg(format!("detector config: {e}")))?;
            let points: Vec<Option<&[[f32; 3]]>> =
                samples.iter().map(|s| s.depth_points.as_deref()).collect();
            Some(LiftTargets::build(
                &points,
                &cameras,
                &frustum,
                &cfg.frustum,
            )?)
        } else {
            None
        };
        Ok(Batch {
            ids: samples.iter().map(|s| s.id.clone()).collect(),
            images: Tensor::from_vec(images, (b, 3, fh, fw), device)?,
            cameras,
            camera_vectors: Tensor::from_vec(vectors, (b, 27), device)?,
            gt,
            lift_targets,
        })
    }
}
