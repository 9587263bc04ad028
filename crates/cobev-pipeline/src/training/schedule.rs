//! The learning rate: the reference's scaling rule and its per-epoch MultiStepLR, with an
//! optional linear warm-up over the first steps (off by default; the reference has none), and
//! two decays over the run's *progress* for budgeted runs: step decays at fractions of the run
//! (`milestone_fractions`) and a cosine (`cosine`).
//!
//! Progress p ∈ [0, 1] is the larger of the step fraction (steps taken over the run's step
//! budget: `max_steps`, or the epochs' steps) and, under a wall-clock budget (`--minutes`), the
//! time fraction of it: so a run stopped by its time budget ends on the decayed rate wherever
//! it stops. Under a time budget the rate of each step depends on the machine's speed, so two
//! such runs no longer share a loss trace; without one the schedule is a function of the step.
//!
//! Reference (`bev_height_lss_r50_*.py`, `configure_optimizers`):
//! `lr = basic_lr_per_img · batch_size_per_device · gpus` with `basic_lr_per_img = 2e-4 / 64`,
//! and `MultiStepLR(optimizer, milestones, gamma=0.1)` stepped once per epoch by Lightning, so
//! during (0-based) epoch e the rate is `lr · γ^{#milestones ≤ e}`.

use serde::{Deserialize, Serialize};

/// The reference's learning rate per image of the global batch: 2e-4 / 64.
pub const REFERENCE_LR_PER_IMAGE: f64 = 2e-4 / 64.0;

/// `lr_per_image · global_batch`: the reference's scaling rule (2e-4 for a global batch of 64).
pub fn scaled_lr(lr_per_image: f64, global_batch: usize) -> f64 {
    lr_per_image * global_batch as f64
}

/// Linear warm-up from `start_factor · lr` to `lr` over the first `steps` optimizer steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Warmup {
    pub steps: u64,
    pub start_factor: f64,
}

/// A per-epoch multi-step schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MultiStepLr {
    /// 0-based epochs at whose start the rate is multiplied by `gamma` (PyTorch's
    /// `MultiStepLR` milestones; the reference: [19, 23] for R50, [50, 120] for R101).
    pub milestones: Vec<usize>,
    /// Optimizer steps (0-based, over the whole run) at which the rate is also multiplied by
    /// `gamma`: for budgeted runs shorter than a few epochs.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub milestone_steps: Vec<u64>,
    /// Fractions of the run's progress (see the module docs) at which the rate is also
    /// multiplied by `gamma`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub milestone_fractions: Vec<f64>,
    pub gamma: f64,
    pub warmup: Option<Warmup>,
    /// Cosine decay over the run's progress, on top of the rest.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cosine: Option<Cosine>,
}

/// `lr · (f + (1 − f)·(1 + cos πp)/2)`: from the full rate at p = 0 to `final_factor` of it at
/// the end of the run (p = 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cosine {
    pub final_factor: f64,
}

impl Default for MultiStepLr {
    /// The reference's R50 configs: milestones [19, 23], γ = 0.1.
    fn default() -> Self {
        MultiStepLr {
            milestones: vec![19, 23],
            milestone_steps: Vec::new(),
            milestone_fractions: Vec::new(),
            gamma: 0.1,
            warmup: None,
            cosine: None,
        }
    }
}

impl MultiStepLr {
    pub fn validate(&self) -> Result<(), String> {
        if self.milestones.windows(2).any(|w| w[0] >= w[1]) {
            return Err(format!(
                "`milestones` = {:?}: expected strictly increasing epochs",
                self.milestones
            ));
        }
        if self.milestone_steps.windows(2).any(|w| w[0] >= w[1]) {
            return Err(format!(
                "`milestone_steps` = {:?}: expected strictly increasing steps",
                self.milestone_steps
            ));
        }
        if self.milestone_fractions.windows(2).any(|w| w[0] >= w[1])
            || self
                .milestone_fractions
                .iter()
                .any(|f| !(f.is_finite() && *f > 0.0 && *f < 1.0))
        {
            return Err(format!(
                "`milestone_fractions` = {:?}: expected strictly increasing fractions in (0, 1)",
                self.milestone_fractions
            ));
        }
        if let Some(c) = &self.cosine {
            if !(c.final_factor.is_finite() && (0.0..=1.0).contains(&c.final_factor)) {
                return Err(format!(
                    "`cosine.final_factor` = {}: expected a value in [0, 1]",
                    c.final_factor
                ));
            }
        }
        if !(self.gamma.is_finite() && self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(format!(
                "`gamma` = {}: expected a value in (0, 1]",
                self.gamma
            ));
        }
        if let Some(w) = &self.warmup {
            if !(w.start_factor.is_finite() && w.start_factor > 0.0 && w.start_factor <= 1.0) {
                return Err(format!(
                    "`warmup.start_factor` = {}: expected a value in (0, 1]",
                    w.start_factor
                ));
            }
        }
        Ok(())
    }

    /// The rate for the optimizer step `step` (0-based, counted over the whole run) taken
    /// during epoch `epoch` (0-based) at run progress `progress` (module docs).
    pub fn lr(&self, base_lr: f64, epoch: usize, step: u64, progress: f64) -> f64 {
        let p = progress.clamp(0.0, 1.0);
        let decays = self.milestones.iter().filter(|&&m| m <= epoch).count()
            + self.milestone_steps.iter().filter(|&&m| m <= step).count()
            + self.milestone_fractions.iter().filter(|&&f| f <= p).count();
        let mut lr = base_lr * self.gamma.powi(decays as i32);
        if let Some(c) = self.cosine {
            let f = c.final_factor;
            lr *= f + (1.0 - f) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos());
        }
        match self.warmup {
            Some(w) if step < w.steps => {
                let f = w.start_factor + (1.0 - w.start_factor) * step as f64 / w.steps as f64;
                lr * f
            }
            _ => lr,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_milestones_decay_at_their_step_whatever_the_epoch() {
        let s = MultiStepLr {
            milestones: vec![],
            milestone_steps: vec![100, 150],
            gamma: 0.5,
            warmup: None,
            ..Default::default()
        };
        assert_eq!(s.lr(1.0, 0, 99, 0.0), 1.0);
        assert_eq!(s.lr(1.0, 0, 100, 0.0), 0.5);
        assert_eq!(s.lr(1.0, 3, 149, 0.0), 0.5);
        assert_eq!(s.lr(1.0, 3, 150, 0.0), 0.25);
        let bad = MultiStepLr {
            milestone_steps: vec![5, 5],
            ..s
        };
        assert!(bad.validate().unwrap_err().contains("milestone_steps"));
    }

    #[test]
    fn reference_scaling_gives_2e4_for_64_images() {
        assert!((scaled_lr(REFERENCE_LR_PER_IMAGE, 64) - 2e-4).abs() < 1e-18);
        assert!((scaled_lr(REFERENCE_LR_PER_IMAGE, 8) - 2.5e-5).abs() < 1e-18);
    }

    #[test]
    fn multistep_matches_pytorch_milestone_semantics() {
        let s = MultiStepLr::default();
        // PyTorch: after e scheduler steps lr = base·γ^bisect_right(milestones, e).
        assert_eq!(s.lr(1.0, 0, 0, 0.0), 1.0);
        assert_eq!(s.lr(1.0, 18, 0, 0.0), 1.0);
        assert!((s.lr(1.0, 19, 0, 0.0) - 0.1).abs() < 1e-15);
        assert!((s.lr(1.0, 22, 0, 0.0) - 0.1).abs() < 1e-15);
        assert!((s.lr(1.0, 23, 0, 0.0) - 0.01).abs() < 1e-15);
        assert!((s.lr(1.0, 99, 0, 0.5) - 0.01).abs() < 1e-15);
    }

    #[test]
    fn warmup_ramps_linearly_then_hands_over() {
        let s = MultiStepLr {
            milestones: vec![],
            gamma: 0.1,
            warmup: Some(Warmup {
                steps: 10,
                start_factor: 0.1,
            }),
            ..Default::default()
        };
        assert!((s.lr(2.0, 0, 0, 0.0) - 0.2).abs() < 1e-15);
        assert!((s.lr(2.0, 0, 5, 0.0) - 1.1).abs() < 1e-15);
        assert_eq!(s.lr(2.0, 3, 10, 0.0), 2.0);
    }

    #[test]
    fn progress_decays_end_on_the_decayed_rate() {
        let s = MultiStepLr {
            milestones: vec![],
            milestone_fractions: vec![0.7, 0.9],
            gamma: 0.2,
            ..Default::default()
        };
        assert_eq!(s.lr(1.0, 0, 5, 0.69), 1.0);
        assert!((s.lr(1.0, 0, 5, 0.7) - 0.2).abs() < 1e-15);
        assert!((s.lr(1.0, 0, 5, 1.0) - 0.04).abs() < 1e-15);
        let c = MultiStepLr {
            milestones: vec![],
            cosine: Some(Cosine { final_factor: 0.01 }),
            warmup: Some(Warmup {
                steps: 10,
                start_factor: 0.1,
            }),
            ..Default::default()
        };
        assert!((c.lr(1.0, 0, 0, 0.0) - 0.1).abs() < 1e-15);
        assert!((c.lr(1.0, 0, 20, 0.5) - 0.505).abs() < 1e-12);
        assert!((c.lr(1.0, 0, 20, 1.0) - 0.01).abs() < 1e-12);
        // Past the end (a resumed run with more steps): the final rate.
        assert!((c.lr(1.0, 0, 20, 3.0) - 0.01).abs() < 1e-12);
        let bad = MultiStepLr {
            milestone_fractions: vec![0.5, 1.0],
            ..c.clone()
        };
        assert!(bad.validate().unwrap_err().contains("milestone_fractions"));
        let bad = MultiStepLr {
            cosine: Some(Cosine { final_factor: 1.5 }),
            ..c
        };
        assert!(bad.validate().unwrap_err().contains("cosine.final_factor"));
    }

    #[test]
    fn validation_names_the_field() {
        let mut s = MultiStepLr {
            milestones: vec![5, 5],
            ..Default::default()
        };
        assert!(s.validate().unwrap_err().contains("milestones"));
        s.milestones = vec![];
        s.gamma = 0.0;
        assert!(s.validate().unwrap_err().contains("gamma"));
    }
}
