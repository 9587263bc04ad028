//! The full CoBEV network (paper Fig. 2 and Appendix A; architecture.md §0):
//!
//! normalised image → ResNet → SECONDFPN → DepthHeightNet (camera-aware hybrid lifting) →
//! softmax over depth / height bins → partial-pillar pooling of each branch with the sample's
//! cached geometry → fusion (CFS or an ablation fuser, with volume reduction) → BEV encoder →
//! CenterPoint head.
//!
//! Parameter names follow the reference model (`models/cobev_ablations.py`):
//! `backbone.img_backbone.*`, `backbone.img_neck.*`, `backbone.depth_height_net.*`,
//! `backbone.depth_height_feature_fuse.*`, `head.trunk.*`, `head.neck.*`,
//! `head.shared_conv.*`, `head.task_heads.*`.
//!
//! Lifting modes: `hybrid` builds both branches and the fuser; `depth_only` (BEVDepth-like) and
//! `height_only` (BEVHeight-like) build only their branch, pool it into full pillars (the
//! grid's z range as one cell, as those detectors do) and go straight to the BEV encoder — no
//! fuser, no volume reduction. With `lifting.single_branch_bev = volume_reduction` they pool the
//! grid's partial pillars and run the hybrid's volume reduction instead (no fuser), so a lifting
//! ablation goes through the same BEV layers.

use candle_core::{bail, ModuleT, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use crate::batch::Batch;
use crate::bev::bev_encoder::BevEncoder;
use crate::bev::fusion::Fusion;
use crate::bev::partial_pillar_pooling::LiftingPlanner;
use crate::bev::volume_reduction::VolumeReduce;
use crate::config::{CameraNorm, DetectorConfig, GridConfig, LiftingMode};
use crate::head::centerpoint_head::{CenterPointHead, HeadOutput};
use crate::head::decode::{decode, DecodeSpec, Detection};
use crate::head::losses::{detection_loss, DetectionLoss};
use crate::head::targets::{build_targets, TargetSpec};
use crate::image::backbone::{ResNet, ResNetConfig};
use crate::image::neck::{SecondFpn, SecondFpnConfig};
use crate::lifting::camera_aware_hybrid_lifting::{DepthHeightNet, DepthHeightNetConfig};
use crate::lifting::depth_height_supervision::bin_bce_loss;
use crate::nn::{BatchNormConfig, CountParams};
use crate::param_count::{is_buffer, shape_only, varmap_shapes, ParamTable};

/// Parameter prefix of the camera vector's BatchNorm1d (`lifting.camera_norm`).
pub const CAMERA_NORM_PREFIX: &str = "backbone.depth_height_net.bn.";

/// Camera sets whose voxel index is kept (a fixed roadside camera needs one entry).
pub const PLAN_CACHE: usize = 64;

/// The image backbone's mmdet `ResNet` settings.
pub fn image_backbone_config(cfg: &DetectorConfig) -> ResNetConfig {
    ResNetConfig {
        frozen_stages: cfg.backbone.effective_frozen_stages(),
        norm_eval: cfg.backbone.norm_eval,
        stem_channels: cfg.backbone.width,
        base_channels: cfg.backbone.width,
        ..ResNetConfig::image_backbone(cfg.backbone.depth)
    }
}

/// The image neck's SECONDFPN settings (C2..C5 → one stride-`downsample` map).
pub fn image_neck_config(cfg: &DetectorConfig) -> SecondFpnConfig {
    SecondFpnConfig {
        in_channels: cfg.backbone.stage_channels().to_vec(),
        out_channels: cfg.image_neck.out_channels.clone(),
        upsample_strides: cfg.image_neck.upsample_strides.clone(),
        use_conv_for_no_stride: false,
        bn: BatchNormConfig::EPS1E3_MOM001,
    }
}

/// DepthHeightNet's settings.
pub fn lifting_net_config(cfg: &DetectorConfig) -> DepthHeightNetConfig {
    DepthHeightNetConfig {
        in_channels: cfg.image_neck.total_channels(),
        mid_channels: cfg.lifting.mid_channels,
        context_channels: cfg.lifting.context_channels,
        depth_channels: cfg.frustum.depth.count(),
        height_channels: cfg.frustum.height.count,
        mode: cfg.lifting.mode,
        aspp_dropout: cfg.lifting.aspp_dropout,
        dropout_seed: 0,
    }
}

/// The pooling grid: the configured one in hybrid mode, its z range as a single cell (full
/// pillars) in the single-branch modes.
pub fn pooling_grid(cfg: &DetectorConfig) -> GridConfig {
    let mut g = cfg.grid.clone();
    if !cfg.reduces_volume() {
        let [z0, z1, _] = g.z_bound;
        g.z_bound = [z0, z1, z1 - z0];
    }
    g
}

/// The camera branch's output ([`Detector::lift`]).
#[derive(Debug, Clone)]
pub struct Lifted {
    /// The fused BEV map [B, C, Y, X].
    pub bev: Tensor,
    /// Softmax over the depth bins [B, N_D, fH, fW] (depth modes).
    pub depth_prob: Option<Tensor>,
    /// Softmax over the height bins [B, N_H, fH, fW] (height modes).
    pub height_prob: Option<Tensor>,
}

/// The CoBEV detector.
pub struct Detector {
    cfg: DetectorConfig,
    pub img_backbone: ResNet,
    pub img_neck: SecondFpn,
    pub depth_height_net: DepthHeightNet,
    /// `None` in the single-branch modes.
    pub fuser: Option<Fusion>,
    /// A single branch's volume reduction (`lifting.single_branch_bev = volume_reduction`).
    pub single_volume_pp: Option<VolumeReduce>,
    pub bev_encoder: BevEncoder,
    pub head: CenterPointHead,
    pub planner: LiftingPlanner,
    target_spec: TargetSpec,
    decode_spec: DecodeSpec,
}

impl Detector {
    /// Builds the network under `vb` (validating `cfg` first).
    pub fn new(cfg: DetectorConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(format!("detector config: {e}")))?;
        let bb = vb.pp("backbone");
        let img_backbone = ResNet::new(image_backbone_config(&cfg), bb.pp("img_backbone"))?;
        let img_neck = SecondFpn::new(image_neck_config(&cfg), bb.pp("img_neck"))?;
        let mut depth_height_net =
            DepthHeightNet::new(lifting_net_config(&cfg), bb.pp("depth_height_net"))?;
        if cfg.lifting.camera_norm == CameraNorm::Frozen {
            depth_height_net.bn.freeze();
        }
        let c = cfg.lifting.context_channels;
        let fuser = match cfg.lifting.mode {
            LiftingMode::Hybrid => Some(Fusion::new(
                &cfg.fusion,
                c,
                bb.pp("depth_height_feature_fuse"),
            )?),
            _ => None,
        };
        let single_volume_pp = if fuser.is_none() && cfg.reduces_volume() {
            Some(VolumeReduce::new(
                c,
                c,
                bb.pp("depth_height_feature_fuse").pp("volume_pp"),
            )?)
        } else {
            None
        };
        let hvb = vb.pp("head");
        let bev_encoder = BevEncoder::new(&cfg.bev_encoder, c, hvb.clone())?;
        let head = CenterPointHead::new(bev_encoder.out_channels(), &cfg.head, hvb)?;
        let planner = LiftingPlanner::new(
            &cfg.frustum,
            &pooling_grid(&cfg),
            cfg.convention,
            PLAN_CACHE,
        )
        .map_err(|e| candle_core::Error::Msg(format!("detector geometry: {e}")))?;
        Ok(Detector {
            target_spec: TargetSpec::from_config(&cfg),
            decode_spec: DecodeSpec::from_config(&cfg),
            cfg,
            img_backbone,
            img_neck,
            depth_height_net,
            fuser,
            single_volume_pp,
            bev_encoder,
            head,
            planner,
        })
    }

    pub fn config(&self) -> &DetectorConfig {
        &self.cfg
    }

    pub fn target_spec(&self) -> &TargetSpec {
        &self.target_spec
    }

    pub fn decode_spec(&self) -> &DecodeSpec {
        &self.decode_spec
    }

    /// The fused BEV map [B, C, Y, X] of a batch.
    pub fn bev_features(&self, batch: &Batch, train: bool) -> Result<Tensor> {
        Ok(self.lift(batch, train)?.bev)
    }

    /// The camera branch of a batch: the fused BEV map and the bin distributions it pooled.
    pub fn lift(&self, batch: &Batch, train: bool) -> Result<Lifted> {
        let (b, _, h, w) = batch.images.dims4()?;
        let [fh, fw] = self.cfg.frustum.final_dim;
        if (h, w) != (fh, fw) || batch.cameras.len() != b {
            bail!(
                "detector: images {:?} with {} cameras; the config expects [B, 3, {fh}, {fw}]",
                batch.images.dims(),
                batch.cameras.len()
            );
        }
        let feats = self.img_backbone.forward_t(&batch.images, train)?;
        let x = self.img_neck.forward_t(&feats, train)?;
        let camera = batch.camera_vectors.to_dtype(x.dtype())?;
        let lift = self.depth_height_net.forward_t(&x, &camera, train)?;
        // One camera per sample: [B, C, fH, fW] → [B, V = 1, C, fH, fW].
        let ctx = lift.context.unsqueeze(1)?;
        let plans = batch
            .cameras
            .iter()
            .map(|c| self.planner.plans(std::slice::from_ref(c)))
            .collect::<Result<Vec<_>>>()?;
        let pool = |prob: Option<Tensor>, depth: bool| -> Result<Option<Tensor>> {
            let Some(p) = prob else { return Ok(None) };
            let ps: Vec<_> = plans
                .iter()
                .map(|s| {
                    if depth {
                        s.depth.clone()
                    } else {
                        s.height.clone()
                    }
                })
                .collect();
            Ok(Some(self.planner.pool(&p.unsqueeze(1)?, &ctx, &ps)?))
        };
        let depth_prob = lift.depth_prob()?;
        let height_prob = lift.height_prob()?;
        let d = pool(depth_prob.clone(), true)?;
        let hv = pool(height_prob.clone(), false)?;
        let bev = match (&self.fuser, d, hv) {
            (Some(f), Some(d), Some(hv)) => f.forward_t(&d, &hv, train)?,
            (None, Some(v), None) | (None, None, Some(v)) => match &self.single_volume_pp {
                Some(reduce) => reduce.forward_t(&v, train)?,
                // [B, C, X, Y, 1] → [B, C, Y, X].
                None => v.squeeze(4)?.transpose(2, 3)?.contiguous()?,
            },
            _ => bail!("detector: lifting outputs do not match the lifting mode"),
        };
        Ok(Lifted {
            bev,
            depth_prob,
            height_prob,
        })
    }

    /// Head outputs of a batch.
    pub fn forward(&self, batch: &Batch, train: bool) -> Result<HeadOutput> {
        let bev = self.bev_features(batch, train)?;
        let x = self.bev_encoder.forward_t(&bev, train)?;
        self.head.forward_t(&x, train)
    }

    /// Training step's forward: the loss pieces against the batch's ground truth (BatchNorm in
    /// train mode).
    pub fn forward_train(&self, batch: &Batch) -> Result<DetectionLoss> {
        let lifted = self.lift(batch, true)?;
        let x = self.bev_encoder.forward_t(&lifted.bev, true)?;
        let out = self.head.forward_t(&x, true)?;
        let targets = build_targets(&self.target_spec, &batch.gt);
        let mut loss = detection_loss(&out, &targets, &self.cfg.loss)?;
        if let Some(t) = &batch.lift_targets {
            let lc = &self.cfg.loss;
            for (w, prob, bins, slot) in [
                (
                    lc.depth_weight,
                    &lifted.depth_prob,
                    &t.depth_bins,
                    &mut loss.depth,
                ),
                (
                    lc.height_weight,
                    &lifted.height_prob,
                    &t.height_bins,
                    &mut loss.height,
                ),
            ] {
                if let (true, Some(p)) = (w > 0.0, prob) {
                    let l = bin_bce_loss(p, bins, w)?;
                    loss.total = (&loss.total + &l)?;
                    *slot = Some(l);
                }
            }
        }
        Ok(loss)
    }

    /// Re-estimates every trainable BatchNorm's running statistics as the average of their
    /// batch statistics over `batches` (forward passes in train mode, nothing else changes):
    /// inference then normalises with what the final weights produce, not with a momentum
    /// average that lags behind them. Returns the number of batches used.
    pub fn recalibrate_batch_norm<I>(&self, batches: I) -> Result<usize>
    where
        I: IntoIterator<Item = Result<Batch>>,
    {
        let mut k = 0;
        for b in batches {
            let b = b?;
            k += 1;
            crate::nn::batch_norm::with_momentum(1.0 / k as f64, || self.forward(&b, true))?;
        }
        Ok(k)
    }

    /// Inference: decoded, NMS-filtered boxes per sample (BatchNorm in eval mode).
    pub fn forward_infer(&self, batch: &Batch) -> Result<Vec<Vec<Detection>>> {
        let out = self.forward(batch, false)?;
        decode(&out, &self.decode_spec)
    }

    /// Whether a parameter of this network trains: not a BatchNorm statistic and not in a frozen
    /// stage of the image backbone (`frozen_stages`: the stem, then layer1..k; only with
    /// pretrained weights, `ImageBackboneConfig::effective_frozen_stages`).
    pub fn is_trainable(&self, name: &str) -> bool {
        if is_buffer(name) {
            return false;
        }
        if self.cfg.lifting.camera_norm == CameraNorm::Frozen
            && name.starts_with(CAMERA_NORM_PREFIX)
        {
            return false;
        }
        let fs = self.cfg.backbone.effective_frozen_stages();
        let ib = "backbone.img_backbone.";
        let Some(rest) = name.strip_prefix(ib) else {
            return true;
        };
        if fs >= 0 && (rest.starts_with("conv1.") || rest.starts_with("bn1.")) {
            return false;
        }
        !(1..=fs).any(|k| rest.starts_with(&format!("layer{k}.")))
    }

    /// The trainable variables of a `VarMap` this detector was built on, sorted by name.
    pub fn trainable_vars(&self, vm: &VarMap) -> Vec<(String, Var)> {
        let mut v: Vec<(String, Var)> = vm
            .data()
            .lock()
            .expect("varmap poisoned")
            .iter()
            .filter(|(n, _)| self.is_trainable(n))
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Parameters per module (the CountParams of each part, buffers excluded).
    pub fn param_breakdown(&self) -> Vec<(&'static str, usize)> {
        vec![
            ("backbone.img_backbone", self.img_backbone.num_params()),
            ("backbone.img_neck", self.img_neck.num_params()),
            (
                "backbone.depth_height_net",
                self.depth_height_net.num_params(),
            ),
            (
                "backbone.depth_height_feature_fuse",
                self.fuser.as_ref().map_or(0, |f| f.num_params())
                    + self.single_volume_pp.as_ref().map_or(0, |r| r.num_params()),
            ),
            ("head.trunk", self.bev_encoder.trunk.num_params()),
            ("head.neck", self.bev_encoder.neck.num_params()),
            ("head.(shared_conv, task_heads)", self.head.num_params()),
        ]
    }
}

impl CountParams for Detector {
    fn num_params(&self) -> usize {
        self.param_breakdown().iter().map(|(_, n)| n).sum()
    }
}

/// The parameter table of a config, computed without allocating its weights.
pub fn parameter_table(cfg: &DetectorConfig) -> Result<ParamTable> {
    let (_, shapes) = shape_only(|vb| Detector::new(cfg.clone(), vb))?;
    Ok(ParamTable::from_shapes(&shapes))
}

/// The parameter table of a detector built on `vm`.
pub fn varmap_table(vm: &VarMap) -> ParamTable {
    ParamTable::from_shapes(&varmap_shapes(vm))
}

/// One line of a parameter report.
#[derive(Debug, Clone, PartialEq)]
pub struct ModuleRow {
    /// Parameter-name prefix (PyTorch module path).
    pub path: String,
    /// What it is, in the paper's terms (empty for sub-modules).
    pub what: String,
    pub params: usize,
    /// Sub-modules one level down.
    pub children: Vec<(String, usize)>,
}

/// The per-module parameter report of a config (`cobev model-info`), without allocating the
/// weights: top-level modules in forward order with their direct children.
pub fn module_report(cfg: &DetectorConfig) -> Result<(Vec<ModuleRow>, usize)> {
    let t = parameter_table(cfg)?;
    let fusion = format!("{:?}", cfg.fusion.method);
    let parts: [(&str, String); 7] = [
        (
            "backbone.img_backbone",
            format!("image backbone: ResNet-{}", cfg.backbone.depth),
        ),
        ("backbone.img_neck", "image neck: SECONDFPN".into()),
        (
            "backbone.depth_height_net",
            format!(
                "camera-aware hybrid lifting: DepthHeightNet ({:?}, N_D {}, N_H {})",
                cfg.lifting.mode,
                cfg.frustum.depth.count(),
                cfg.frustum.height.count
            ),
        ),
        (
            "backbone.depth_height_feature_fuse",
            if cfg.lifting.mode == LiftingMode::Hybrid {
                format!("fusion: {fusion} + volume reduction")
            } else {
                "volume reduction (no fuser: one branch)".into()
            },
        ),
        (
            "head.trunk",
            format!(
                "BEV encoder trunk: ResNet-{}×{}",
                cfg.bev_encoder.depth, cfg.bev_encoder.base_channels
            ),
        ),
        ("head.neck", "BEV encoder neck: SECONDFPN".into()),
        ("head.shared_conv", "CenterPoint head: shared conv".into()),
    ];
    let mut rows: Vec<ModuleRow> = parts
        .into_iter()
        .map(|(p, what)| ModuleRow {
            path: p.to_string(),
            what,
            params: t.under(p),
            children: t.children(p, p.split('.').count() + 1),
        })
        .collect();
    rows.push(ModuleRow {
        path: "head.task_heads".into(),
        what: format!("CenterPoint head: {} task heads", cfg.head.tasks.len()),
        params: t.under("head.task_heads"),
        children: t.children("head.task_heads", 3),
    });
    let listed: usize = rows.iter().map(|r| r.params).sum();
    if listed != t.total() {
        bail!(
            "parameter report: modules sum to {listed}, the network has {}",
            t.total()
        );
    }
    Ok((rows, t.total()))
}
