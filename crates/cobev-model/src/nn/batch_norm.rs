//! `nn.BatchNorm1d/2d/3d` with PyTorch parameter names (`weight`, `bias`, `running_mean`,
//! `running_var`; a `num_batches_tracked` in a weights file is ignored) and PyTorch's train/eval
//! semantics:
//! - train: normalise with the batch mean and the **biased** batch variance over every dim but 1;
//!   then `running = (1 − momentum)·running + momentum·batch`, with the **unbiased** variance.
//! - eval: normalise with the running statistics (no gradient reaches them).
//! - frozen (mmdet `frozen_stages`, `norm_eval`): always eval, and no gradient reaches the affine
//!   parameters either.
//!
//! One implementation serves every rank ≥ 2 (`[N, C]`, `[N, C, H, W]`, `[N, C, D, H, W]`). The
//! output is computed as `x·scale + shift` with per-channel `scale = γ/√(σ² + ε)` and
//! `shift = β − μ·scale`, so only the statistics need a channel-major copy of `x`.

use super::CountParams;
use candle_core::{bail, ModuleT, Result, Tensor, Var};
use candle_nn::init::Init;
use candle_nn::VarBuilder;

/// eps / momentum / affine of a batch norm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchNormConfig {
    pub eps: f64,
    /// PyTorch's meaning: weight of the new batch statistic in the running average.
    pub momentum: f64,
    pub affine: bool,
}

impl Default for BatchNormConfig {
    /// PyTorch's defaults: eps 1e-5, momentum 0.1, affine.
    fn default() -> Self {
        BatchNormConfig {
            eps: 1e-5,
            momentum: 0.1,
            affine: true,
        }
    }
}

impl BatchNormConfig {
    /// mmdet3d / mmcv `dict(type='BN', eps=1e-3, momentum=0.01)` (SECONDFPN, BN3d encoders).
    pub const EPS1E3_MOM001: BatchNormConfig = BatchNormConfig {
        eps: 1e-3,
        momentum: 0.01,
        affine: true,
    };

    pub fn with_eps(mut self, eps: f64) -> Self {
        self.eps = eps;
        self
    }
    pub fn with_momentum(mut self, m: f64) -> Self {
        self.momentum = m;
        self
    }
}

/// Batch normalisation over dim 1 of any rank ≥ 2 input.
#[derive(Debug, Clone)]
pub struct BatchNorm {
    num_features: usize,
    weight: Option<Tensor>,
    bias: Option<Tensor>,
    running_mean: Var,
    running_var: Var,
    cfg: BatchNormConfig,
    frozen: bool,
}

impl BatchNorm {
    /// Registers `weight` (1), `bias` (0), `running_mean` (0) and `running_var` (1) under `vb`.
    /// With a `VarMap` the running statistics are `Var`s in the map (saved with the model);
    /// with a read-only backend they are private copies that train mode updates.
    pub fn new(num_features: usize, cfg: BatchNormConfig, vb: VarBuilder) -> Result<Self> {
        Self::new_with_gamma(num_features, cfg, 1.0, vb)
    }

    /// As [`BatchNorm::new`], with γ initialised to `gamma` (0 for mmdet's
    /// `zero_init_residual`: the last BN of each residual block starts at zero).
    pub fn new_with_gamma(
        num_features: usize,
        cfg: BatchNormConfig,
        gamma: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        if cfg.eps.is_nan() || cfg.eps < 0.0 || !(0.0..=1.0).contains(&cfg.momentum) {
            bail!(
                "BatchNorm {}: eps must be >= 0 and momentum in [0, 1], got {cfg:?}",
                vb.prefix()
            );
        }
        let (weight, bias) = if cfg.affine {
            (
                Some(vb.get_with_hints(num_features, "weight", Init::Const(gamma))?),
                Some(vb.get_with_hints(num_features, "bias", Init::Const(0.0))?),
            )
        } else {
            (None, None)
        };
        let rm = vb.get_with_hints(num_features, "running_mean", Init::Const(0.0))?;
        let rv = vb.get_with_hints(num_features, "running_var", Init::Const(1.0))?;
        Ok(BatchNorm {
            num_features,
            weight,
            bias,
            running_mean: Var::from_tensor(&rm)?,
            running_var: Var::from_tensor(&rv)?,
            cfg,
            frozen: false,
        })
    }

    /// Always eval mode, and no gradient to γ, β.
    pub fn freeze(&mut self) {
        self.frozen = true;
    }
    pub fn is_frozen(&self) -> bool {
        self.frozen
    }
    pub fn num_features(&self) -> usize {
        self.num_features
    }
    pub fn config(&self) -> &BatchNormConfig {
        &self.cfg
    }
    pub fn running_mean(&self) -> &Tensor {
        self.running_mean.as_tensor()
    }
    pub fn running_var(&self) -> &Tensor {
        self.running_var.as_tensor()
    }
    pub fn weight(&self) -> Option<&Tensor> {
        self.weight.as_ref()
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    fn affine(&self) -> (Option<Tensor>, Option<Tensor>) {
        let d = |t: &Option<Tensor>| {
            t.as_ref()
                .map(|t| if self.frozen { t.detach() } else { t.clone() })
        };
        (d(&self.weight), d(&self.bias))
    }

    /// `x·scale + shift` with `scale`, `shift` of shape [C] broadcast along dim 1 (one pass
    /// forward and backward: `cobev_ops::channel_affine`).
    fn apply(x: &Tensor, scale: &Tensor, shift: &Tensor, relu: bool) -> Result<Tensor> {
        if relu {
            cobev_ops::channel_affine::channel_affine_relu(x, scale, shift)
        } else {
            cobev_ops::channel_affine::channel_affine(x, scale, shift)
        }
    }

    /// `relu(bn(x))` in one op each way (the Conv–BN–ReLU of every ResNet stage and head).
    pub fn forward_relu_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_impl(x, train, true)
    }

    fn forward_impl(&self, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
        if x.rank() < 2 || x.dim(1)? != self.num_features {
            bail!(
                "BatchNorm: input {:?} must be [N, {}, ...]",
                x.dims(),
                self.num_features
            );
        }
        let dtype = x.dtype();
        let (w, b) = self.affine();
        let (mean, var) = if train && !self.frozen {
            let c = self.num_features;
            let m = x.elem_count() / c;
            if m < 2 {
                bail!(
                    "BatchNorm: expected more than 1 value per channel when training, got input {:?}",
                    x.dims()
                );
            }
            // One op for both statistics, with a one-pass backward (cobev_ops::channel_moments).
            let mv = cobev_ops::channel_moments::channel_moments(x)?;
            let (mean, var) = (mv.get(0)?, mv.get(1)?);
            let mo = MOMENTUM_OVERRIDE
                .with(|m| m.get())
                .unwrap_or(self.cfg.momentum);
            let rm = self.running_mean.as_tensor();
            let rv = self.running_var.as_tensor();
            let new_rm = ((rm * (1.0 - mo))? + (mean.detach().to_dtype(rm.dtype())? * mo)?)?;
            let unbiased = (var.detach().to_dtype(rv.dtype())? * (m as f64 / (m as f64 - 1.0)))?;
            let new_rv = ((rv * (1.0 - mo))? + (unbiased * mo)?)?;
            self.running_mean.set(&new_rm)?;
            self.running_var.set(&new_rv)?;
            (mean, var)
        } else {
            (
                self.running_mean.as_tensor().detach().to_dtype(dtype)?,
                self.running_var.as_tensor().detach().to_dtype(dtype)?,
            )
        };
        let inv_std = (var + self.cfg.eps)?.sqrt()?.recip()?;
        let scale = match &w {
            Some(w) => (w.to_dtype(dtype)? * &inv_std)?,
            None => inv_std,
        };
        let shift = match &b {
            Some(b) => (b.to_dtype(dtype)? - (&mean * &scale)?)?,
            None => (&mean * &scale)?.neg()?,
        };
        Self::apply(x, &scale, &shift, relu)
    }
}

thread_local! {
    static MOMENTUM_OVERRIDE: std::cell::Cell<Option<f64>> = const { std::cell::Cell::new(None) };
}

/// Runs `f` with the running-statistics momentum of every BatchNorm forwarded on this thread
/// replaced by `momentum`. With momentum 1/k on the k-th of N batches, the running statistics
/// end as the plain average of the N batches' statistics ("precise BN",
/// [`crate::detector::Detector::recalibrate_batch_norm`]).
pub fn with_momentum<R>(momentum: f64, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<f64>);
    impl Drop for Restore {
        fn drop(&mut self) {
            MOMENTUM_OVERRIDE.with(|m| m.set(self.0));
        }
    }
    let _restore = Restore(MOMENTUM_OVERRIDE.with(|m| m.replace(Some(momentum))));
    f()
}

impl ModuleT for BatchNorm {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_impl(x, train, false)
    }
}

impl CountParams for BatchNorm {
    /// γ and β; the running statistics are buffers (architecture.md §6 counts them out).
    fn num_params(&self) -> usize {
        if self.cfg.affine {
            2 * self.num_features
        } else {
            0
        }
    }
}
