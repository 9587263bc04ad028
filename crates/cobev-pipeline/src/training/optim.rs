//! AdamW with a state that can be saved and restored (candle's `AdamW` keeps its moments
//! private, so a resumed run could not continue the same trajectory).
//!
//! The update is PyTorch's `torch.optim.AdamW` (amsgrad off), per parameter p with gradient g
//! and its own step count t:
//!
//! ```text
//! p ← p·(1 − lr·wd)                       (decoupled weight decay)
//! m ← β1·m + (1 − β1)·g
//! v ← β2·v + (1 − β2)·g²
//! p ← p − (lr / (1 − β1ᵗ)) · m / (√v / √(1 − β2ᵗ) + ε)
//! ```
//!
//! which is candle's `AdamW` rearranged (`m̂/(√v̂ + ε)`, the same up to f32 rounding). As in
//! PyTorch, a parameter without a gradient in a step is left alone (no decay, its step count
//! does not advance) and its moments are created at its first gradient. BatchNorm running
//! statistics never receive a gradient and therefore never get moments.
//!
//! The reference trains with every parameter decayed (`AdamW(model.parameters(), wd=1e-7)`);
//! [`AdamWConfig::no_decay_norm_and_bias`] optionally exempts 1-D parameters (biases, norm γ/β).

use std::collections::{BTreeMap, HashMap};

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::error::{PipelineError, Result};

/// Hyper-parameters of [`AdamW`] (the learning rate itself comes from the schedule).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay λ (the reference's configs: 1e-7).
    pub weight_decay: f64,
    /// Exempt every parameter with fewer than 2 dimensions (biases, BatchNorm γ/β) from decay.
    pub no_decay_norm_and_bias: bool,
}

impl Default for AdamWConfig {
    /// PyTorch's betas and eps with the reference's weight decay 1e-7.
    fn default() -> Self {
        AdamWConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-7,
            no_decay_norm_and_bias: false,
        }
    }
}

impl AdamWConfig {
    /// Checks every field; errors name the field and the allowed range.
    pub fn validate(&self) -> std::result::Result<(), String> {
        for (name, v) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(v.is_finite() && (0.0..1.0).contains(&v)) {
                return Err(format!("`{name}` = {v}: expected a value in [0, 1)"));
            }
        }
        if !(self.eps.is_finite() && self.eps > 0.0 && self.eps <= 1.0) {
            return Err(format!("`eps` = {}: expected a value in (0, 1]", self.eps));
        }
        if !(self.weight_decay.is_finite() && (0.0..=1.0).contains(&self.weight_decay)) {
            return Err(format!(
                "`weight_decay` = {}: expected a value in [0, 1]",
                self.weight_decay
            ));
        }
        Ok(())
    }
}

struct Moments {
    step: u64,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
}

struct Param {
    name: String,
    var: Var,
    decay: bool,
    state: Option<Moments>,
}

/// The JSON half of the optimizer state (the moments go to a safetensors file, see
/// [`AdamW::state_tensors`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWState {
    pub config: AdamWConfig,
    /// The learning rate of the last step.
    pub lr: f64,
    /// Per-parameter step counts; parameters without moments yet are absent.
    pub steps: BTreeMap<String, u64>,
}

/// AdamW over named `Var`s, iterated in name order (so every reduction over the parameters
/// has a fixed order).
pub struct AdamW {
    params: Vec<Param>,
    config: AdamWConfig,
    lr: f64,
}

/// Names of the BatchNorm buffers, which are `Var`s in the `VarMap` but never trained.
pub fn is_buffer(name: &str) -> bool {
    name.ends_with("running_mean")
        || name.ends_with("running_var")
        || name.ends_with("num_batches_tracked")
}

/// The trainable variables of a `VarMap` (everything but the BatchNorm buffers), sorted by
/// name.
pub fn trainable_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = match varmap.data().lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| !is_buffer(k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

const EXP_AVG: &str = ".exp_avg";
const EXP_AVG_SQ: &str = ".exp_avg_sq";

impl AdamW {
    /// An optimizer over `vars` (any order; they are sorted by name). Names must be unique.
    pub fn new(mut vars: Vec<(String, Var)>, config: AdamWConfig, lr: f64) -> Result<Self> {
        config
            .validate()
            .map_err(|e| PipelineError::invalid(format!("optimizer: {e}")))?;
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        if let Some(w) = vars.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(PipelineError::invalid(format!(
                "optimizer: parameter `{}` is listed twice",
                w[0].0
            )));
        }
        let params = vars
            .into_iter()
            .map(|(name, var)| Param {
                decay: !(config.no_decay_norm_and_bias && var.rank() < 2),
                name,
                var,
                state: None,
            })
            .collect();
        Ok(AdamW { params, config, lr })
    }

    /// An optimizer over the trainable variables of `varmap` ([`trainable_vars`]).
    pub fn from_varmap(varmap: &VarMap, config: AdamWConfig, lr: f64) -> Result<Self> {
        Self::new(trainable_vars(varmap), config, lr)
    }

    pub fn config(&self) -> &AdamWConfig {
        &self.config
    }

    pub fn lr(&self) -> f64 {
        self.lr
    }

    /// Takes effect at the next [`AdamW::step`].
    pub fn set_lr(&mut self, lr: f64) {
        self.lr = lr;
    }

    /// The parameters, in name order.
    pub fn vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.params.iter().map(|p| (p.name.as_str(), &p.var))
    }

    /// One update of every parameter that has a gradient in `grads`. Parameters are updated
    /// in parallel (they are independent); on the CPU in f32 in place ([`fused_update`]), with
    /// exactly the arithmetic of the tensor-op version, which every other device and dtype
    /// uses.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        use rayon::prelude::*;
        let config = self.config;
        let lr = self.lr;
        self.params.par_iter_mut().try_for_each(|p| -> Result<()> {
            let Some(g) = grads.get(p.var.as_tensor()) else {
                return Ok(());
            };
            let g = g.detach();
            let st = match p.state.take() {
                Some(s) => s,
                None => Moments {
                    step: 0,
                    exp_avg: g.zeros_like()?,
                    exp_avg_sq: g.zeros_like()?,
                },
            };
            let step = st.step + 1;
            let k = Coefficients::new(&config, lr, step, p.decay);
            let (exp_avg, exp_avg_sq) = if fused_update(&p.var, &g, &st, &k)? {
                (st.exp_avg, st.exp_avg_sq)
            } else {
                let (theta, m, v) = tensor_update(&p.var, &g, &st, &k)?;
                p.var.set(&theta)?;
                (m, v)
            };
            p.state = Some(Moments {
                step,
                exp_avg,
                exp_avg_sq,
            });
            Ok(())
        })
    }

    /// The moments as named tensors: `<param>.exp_avg` and `<param>.exp_avg_sq`. They share
    /// storage with the live moments, which the next [`AdamW::step`] updates in place: write
    /// them out (or copy them) before stepping again.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for p in &self.params {
            if let Some(s) = &p.state {
                out.insert(format!("{}{EXP_AVG}", p.name), s.exp_avg.clone());
                out.insert(format!("{}{EXP_AVG_SQ}", p.name), s.exp_avg_sq.clone());
            }
        }
        out
    }

    /// Step counts, config and lr.
    pub fn state(&self) -> AdamWState {
        AdamWState {
            config: self.config,
            lr: self.lr,
            steps: self
                .params
                .iter()
                .filter_map(|p| p.state.as_ref().map(|s| (p.name.clone(), s.step)))
                .collect(),
        }
    }

    /// Restores a state saved by [`AdamW::state`] and [`AdamW::state_tensors`]. Every name
    /// must be a parameter of this optimizer with matching shapes, and every parameter with a
    /// step count must have both moments; otherwise nothing is changed and the error lists
    /// what did not fit. `source` names the origin in errors.
    pub fn load_state(
        &mut self,
        state: &AdamWState,
        tensors: &HashMap<String, Tensor>,
        source: &std::path::Path,
    ) -> Result<()> {
        let index: HashMap<&str, usize> = self
            .params
            .iter()
            .enumerate()
            .map(|(i, p)| (p.name.as_str(), i))
            .collect();
        let mut problems = Vec::new();
        let mut plan = Vec::new();
        for (name, &step) in &state.steps {
            let Some(&i) = index.get(name.as_str()) else {
                problems.push(format!("`{name}` is not a parameter of the model"));
                continue;
            };
            let dims = self.params[i].var.dims();
            let mut get = |suffix: &str| -> Option<Tensor> {
                let key = format!("{name}{suffix}");
                match tensors.get(&key) {
                    None => {
                        problems.push(format!("`{key}` is missing"));
                        None
                    }
                    Some(t) if t.dims() != dims => {
                        problems.push(format!(
                            "`{key}` has shape {:?}, the parameter {:?}",
                            t.dims(),
                            dims
                        ));
                        None
                    }
                    // Owned copies: the optimizer updates its moments in place.
                    Some(t) => match t.copy() {
                        Ok(c) => Some(c),
                        Err(e) => {
                            problems.push(format!("`{key}`: {e}"));
                            None
                        }
                    },
                }
            };
            if let (Some(m), Some(v)) = (get(EXP_AVG), get(EXP_AVG_SQ)) {
                if step == 0 {
                    problems.push(format!("`{name}` has moments but step 0"));
                }
                plan.push((i, step, m, v));
            }
        }
        let expected = 2 * state.steps.len();
        if tensors.len() != expected {
            let mut extra: Vec<&String> = tensors
                .keys()
                .filter(|k| {
                    let base = k
                        .strip_suffix(EXP_AVG_SQ)
                        .or_else(|| k.strip_suffix(EXP_AVG));
                    base.is_none_or(|b| !state.steps.contains_key(b))
                })
                .collect();
            extra.sort();
            for k in extra {
                problems.push(format!("`{k}` has no step count"));
            }
        }
        if !problems.is_empty() {
            let shown: Vec<String> = problems.iter().take(20).cloned().collect();
            return Err(PipelineError::checkpoint(
                source,
                format!(
                    "optimizer state does not fit the model ({} problems): {}{}",
                    problems.len(),
                    shown.join("; "),
                    if problems.len() > 20 { "; …" } else { "" }
                ),
            ));
        }
        for p in &mut self.params {
            p.state = None;
        }
        for (i, step, m, v) in plan {
            let (dt, dev) = (
                self.params[i].var.dtype(),
                self.params[i].var.device().clone(),
            );
            self.params[i].state = Some(Moments {
                step,
                exp_avg: m.to_dtype(dt)?.to_device(&dev)?,
                exp_avg_sq: v.to_dtype(dt)?.to_device(&dev)?,
            });
        }
        self.config = state.config;
        self.lr = state.lr;
        Ok(())
    }
}

/// The scalars of one AdamW update, as the tensor ops take them.
struct Coefficients {
    /// 1 − lr·wd (1 when the parameter is not decayed).
    decay: f64,
    b1: f64,
    b2: f64,
    /// 1 / sqrt(1 − β₂^t).
    inv_bc2_sqrt: f64,
    eps: f64,
    /// lr / (1 − β₁^t).
    step_size: f64,
}

impl Coefficients {
    fn new(c: &AdamWConfig, lr: f64, step: u64, decay: bool) -> Self {
        let (b1, b2) = (c.beta1, c.beta2);
        Coefficients {
            decay: if decay && c.weight_decay != 0.0 {
                1.0 - lr * c.weight_decay
            } else {
                1.0
            },
            b1,
            b2,
            inv_bc2_sqrt: 1.0 / (1.0 - b2.powi(step as i32)).sqrt(),
            eps: c.eps,
            step_size: lr / (1.0 - b1.powi(step as i32)),
        }
    }
}

/// (θ, m, v) after one update, with candle's tensor ops.
fn tensor_update(
    var: &Var,
    g: &Tensor,
    st: &Moments,
    k: &Coefficients,
) -> Result<(Tensor, Tensor, Tensor)> {
    let theta = var.as_tensor().detach();
    let theta = if k.decay != 1.0 {
        theta.affine(k.decay, 0.0)?
    } else {
        theta
    };
    let exp_avg = (st.exp_avg.affine(k.b1, 0.0)? + g.affine(1.0 - k.b1, 0.0)?)?;
    let exp_avg_sq = (st.exp_avg_sq.affine(k.b2, 0.0)? + g.sqr()?.affine(1.0 - k.b2, 0.0)?)?;
    let denom = exp_avg_sq.sqrt()?.affine(k.inv_bc2_sqrt, k.eps)?;
    let update = exp_avg.div(&denom)?.affine(k.step_size, 0.0)?;
    Ok(((theta - update)?, exp_avg, exp_avg_sq))
}

/// Whether `t` is contiguous f32 on the CPU (what the in-place update handles).
fn cpu_f32(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && t.is_contiguous()
}

/// The f32 slice of a contiguous CPU storage.
fn slice<'a>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (candle_core::CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("adamw: expected contiguous f32 storage"),
    }
}

fn slice_mut<'a>(
    s: &'a mut candle_core::CpuStorage,
    l: &candle_core::Layout,
) -> candle_core::Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (candle_core::CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => candle_core::bail!("adamw: expected contiguous f32 storage"),
    }
}

/// `m ← m·a + g·b` (or `v ← v·a + g²·b`), in place.
struct MomentUpdate {
    a: f32,
    b: f32,
    square: bool,
}

impl candle_core::InplaceOp2 for MomentUpdate {
    fn name(&self) -> &'static str {
        "adamw-moment"
    }
    fn cpu_fwd(
        &self,
        dst: &mut candle_core::CpuStorage,
        dst_l: &candle_core::Layout,
        g: &candle_core::CpuStorage,
        gl: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        let (m, g) = (slice_mut(dst, dst_l)?, slice(g, gl)?);
        if m.len() != g.len() {
            candle_core::bail!(
                "adamw: moment of {} values, gradient of {}",
                m.len(),
                g.len()
            );
        }
        for (m, &g) in m.iter_mut().zip(g) {
            let g = if self.square { g * g } else { g };
            *m = (*m * self.a + 0.0) + (g * self.b + 0.0);
        }
        Ok(())
    }
}

/// `θ ← θ·decay − (m / (√v·ibc2 + eps))·step`, in place.
struct ParamUpdate {
    decay: Option<f32>,
    ibc2: f32,
    eps: f32,
    step: f32,
}

impl candle_core::InplaceOp3 for ParamUpdate {
    fn name(&self) -> &'static str {
        "adamw-param"
    }
    fn cpu_fwd(
        &self,
        dst: &mut candle_core::CpuStorage,
        dst_l: &candle_core::Layout,
        m: &candle_core::CpuStorage,
        ml: &candle_core::Layout,
        v: &candle_core::CpuStorage,
        vl: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        let (theta, m, v) = (slice_mut(dst, dst_l)?, slice(m, ml)?, slice(v, vl)?);
        if m.len() != theta.len() || v.len() != theta.len() {
            candle_core::bail!("adamw: parameter and moments differ in size");
        }
        for ((t, &m), &v) in theta.iter_mut().zip(m).zip(v) {
            let th = match self.decay {
                Some(d) => *t * d + 0.0,
                None => *t,
            };
            *t = th - ((m / (v.sqrt() * self.ibc2 + self.eps)) * self.step + 0.0);
        }
        Ok(())
    }
}

/// The update of [`tensor_update`] in place, for contiguous f32 CPU tensors (false, nothing
/// done, otherwise): three passes over the parameter and no allocation. Each step rounds as
/// candle's f32 ops do (`affine(m, a)` is `x·(m as f32) + (a as f32)`), so both paths give
/// the same bits. The moments are the optimizer's own tensors; the parameter is the `Var`'s
/// storage, which `Var::set` would overwrite in place too.
fn fused_update(var: &Var, g: &Tensor, st: &Moments, k: &Coefficients) -> Result<bool> {
    let theta = var.as_tensor();
    if ![theta, g, &st.exp_avg, &st.exp_avg_sq]
        .into_iter()
        .all(cpu_f32)
    {
        return Ok(false);
    }
    let f = |x: f64| x as f32;
    let moment = |a: f64, square: bool| MomentUpdate {
        a: f(a),
        b: f(1.0 - a),
        square,
    };
    st.exp_avg.inplace_op2(g, &moment(k.b1, false))?;
    st.exp_avg_sq.inplace_op2(g, &moment(k.b2, true))?;
    theta.inplace_op3(
        &st.exp_avg,
        &st.exp_avg_sq,
        &ParamUpdate {
            decay: (k.decay != 1.0).then(|| f(k.decay)),
            ibc2: f(k.inv_bc2_sqrt),
            eps: f(k.eps),
            step: f(k.step_size),
        },
    )?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::Optimizer;

    fn var(vals: &[f32], shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::from_slice(vals, shape, &Device::Cpu).unwrap()).unwrap()
    }

    fn values(v: &Var) -> Vec<f32> {
        v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()
    }

    /// A loss whose gradient changes with the parameters: sum(w² · c) + sum(b · d).
    fn loss(w: &Var, b: &Var) -> Tensor {
        let c = Tensor::new(&[[0.5f32, -1.5], [2.0, 0.25]], &Device::Cpu).unwrap();
        let d = Tensor::new(&[1.0f32, -3.0], &Device::Cpu).unwrap();
        let lw = (w.as_tensor().sqr().unwrap() * c)
            .unwrap()
            .sum_all()
            .unwrap();
        let lb = (b.as_tensor() * d).unwrap().sum_all().unwrap();
        (lw + lb).unwrap()
    }

    #[test]
    fn matches_candle_adamw_over_many_steps() {
        let init_w = [0.3f32, -0.7, 1.1, 0.05];
        let init_b = [0.2f32, -0.4];
        let (w1, b1) = (var(&init_w, &[2, 2]), var(&init_b, &[2]));
        let (w2, b2) = (var(&init_w, &[2, 2]), var(&init_b, &[2]));
        let params = candle_nn::ParamsAdamW {
            lr: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.1,
        };
        let mut theirs = candle_nn::AdamW::new(vec![w1.clone(), b1.clone()], params).unwrap();
        let cfg = AdamWConfig {
            weight_decay: 0.1,
            ..Default::default()
        };
        let mut ours = AdamW::new(
            vec![("w".into(), w2.clone()), ("b".into(), b2.clone())],
            cfg,
            0.01,
        )
        .unwrap();
        for _ in 0..50 {
            theirs.backward_step(&loss(&w1, &b1)).unwrap();
            ours.step(&loss(&w2, &b2).backward().unwrap()).unwrap();
        }
        for (a, b) in [(&w1, &w2), (&b1, &b2)] {
            for (x, y) in values(a).iter().zip(values(b)) {
                assert!((x - y).abs() <= 2e-6 * (1.0 + x.abs()), "{x} vs {y}");
            }
        }
        // The parameters really moved (the comparison above is not between two no-ops).
        assert!((values(&w2)[0] - init_w[0]).abs() > 0.1);
    }

    /// The PyTorch formula evaluated by hand in f64 for one scalar parameter.
    #[test]
    fn matches_the_pytorch_formula_in_f64() {
        let p = Var::from_tensor(&Tensor::new(&[1.5f64], &Device::Cpu).unwrap()).unwrap();
        let cfg = AdamWConfig {
            beta1: 0.8,
            beta2: 0.9,
            eps: 1e-3,
            weight_decay: 0.05,
            no_decay_norm_and_bias: false,
        };
        let mut opt = AdamW::new(vec![("p".into(), p.clone())], cfg, 0.1).unwrap();
        let (mut x, mut m, mut v) = (1.5f64, 0.0f64, 0.0f64);
        for t in 1..=10 {
            // loss = x³ → g = 3x².
            let l = p.as_tensor().powf(3.0).unwrap().sum_all().unwrap();
            opt.step(&l.backward().unwrap()).unwrap();
            let g = 3.0 * x * x;
            x *= 1.0 - 0.1 * 0.05;
            m = 0.8 * m + 0.2 * g;
            v = 0.9 * v + 0.1 * g * g;
            let denom = v.sqrt() / (1.0 - 0.9f64.powi(t)).sqrt() + 1e-3;
            x -= 0.1 / (1.0 - 0.8f64.powi(t)) * m / denom;
            let got: Vec<f64> = p.as_tensor().to_vec1().unwrap();
            assert!((got[0] - x).abs() < 1e-12, "step {t}: {} vs {x}", got[0]);
        }
    }

    #[test]
    fn params_without_gradient_are_untouched_and_keep_their_step() {
        let a = var(&[1.0, 2.0], &[2]);
        let b = var(&[3.0, 4.0], &[2]);
        let mut opt = AdamW::new(
            vec![("a".into(), a.clone()), ("b".into(), b.clone())],
            AdamWConfig {
                weight_decay: 0.5,
                ..Default::default()
            },
            0.1,
        )
        .unwrap();
        let l = a.as_tensor().sum_all().unwrap();
        opt.step(&l.backward().unwrap()).unwrap();
        assert_eq!(values(&b), vec![3.0, 4.0]);
        let st = opt.state();
        assert_eq!(st.steps.get("a"), Some(&1));
        assert!(!st.steps.contains_key("b"));
        assert_eq!(opt.state_tensors().len(), 2);
    }

    #[test]
    fn no_decay_exempts_one_dimensional_params() {
        // With a zero gradient the only change is the decay.
        let w = var(&[1.0, 1.0, 1.0, 1.0], &[2, 2]);
        let b = var(&[1.0, 1.0], &[2]);
        let mut opt = AdamW::new(
            vec![("w".into(), w.clone()), ("b".into(), b.clone())],
            AdamWConfig {
                weight_decay: 0.5,
                no_decay_norm_and_bias: true,
                ..Default::default()
            },
            0.1,
        )
        .unwrap();
        // `x · 0` is cut from the graph (candle.md §1), so the zero gradient is put in by hand.
        let mut g = (w.as_tensor().sum_all().unwrap() + b.as_tensor().sum_all().unwrap())
            .unwrap()
            .backward()
            .unwrap();
        g.insert(w.as_tensor(), w.as_tensor().zeros_like().unwrap());
        g.insert(b.as_tensor(), b.as_tensor().zeros_like().unwrap());
        opt.step(&g).unwrap();
        assert!(values(&w).iter().all(|&x| (x - 0.95).abs() < 1e-7));
        assert_eq!(values(&b), vec![1.0, 1.0]);
    }

    #[test]
    fn state_round_trip_continues_the_same_trajectory() {
        let init = [0.3f32, -0.7, 1.1, 0.05];
        let (w1, b1) = (var(&init, &[2, 2]), var(&[0.2, -0.4], &[2]));
        let mk = |w: &Var, b: &Var| {
            AdamW::new(
                vec![("w".into(), w.clone()), ("b".into(), b.clone())],
                AdamWConfig::default(),
                0.05,
            )
            .unwrap()
        };
        let mut a = mk(&w1, &b1);
        for _ in 0..5 {
            a.step(&loss(&w1, &b1).backward().unwrap()).unwrap();
        }
        // A fresh optimizer on copies of the parameters, restored from a's state.
        let w2 = var(&values(&w1), &[2, 2]);
        let b2 = var(&values(&b1), &[2]);
        let mut b = mk(&w2, &b2);
        b.load_state(&a.state(), &a.state_tensors(), "mem".as_ref())
            .unwrap();
        for _ in 0..5 {
            a.step(&loss(&w1, &b1).backward().unwrap()).unwrap();
            b.step(&loss(&w2, &b2).backward().unwrap()).unwrap();
        }
        assert_eq!(values(&w1), values(&w2));
        assert_eq!(values(&b1), values(&b2));
    }

    #[test]
    fn load_state_rejects_foreign_state_and_changes_nothing() {
        let w = var(&[1.0, 2.0], &[2]);
        let mut opt =
            AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default(), 0.1).unwrap();
        let mut steps = BTreeMap::new();
        steps.insert("w".to_string(), 3);
        steps.insert("other".to_string(), 1);
        let st = AdamWState {
            config: AdamWConfig::default(),
            lr: 0.5,
            steps,
        };
        let mut t = HashMap::new();
        let z3 = Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap();
        t.insert("w.exp_avg".to_string(), z3.clone());
        t.insert("w.exp_avg_sq".to_string(), z3);
        let e = opt
            .load_state(&st, &t, "ck/optimizer.safetensors".as_ref())
            .unwrap_err()
            .to_string();
        assert!(e.contains("ck/optimizer.safetensors"), "{e}");
        assert!(e.contains("`other` is not a parameter"), "{e}");
        assert!(e.contains("shape [3]"), "{e}");
        assert_eq!(opt.lr(), 0.1);
        assert!(opt.state().steps.is_empty());
    }

    #[test]
    fn config_errors_name_the_field() {
        let bad = AdamWConfig {
            beta2: 1.0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("beta2"));
        let bad = AdamWConfig {
            weight_decay: f64::NAN,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("weight_decay"));
    }

    /// The one-pass f32 update gives the same bits as the tensor ops, decayed or not, over
    /// several steps (the moments carried along).
    #[test]
    fn fused_f32_update_equals_the_tensor_ops_bit_for_bit() {
        use candle_core::{DType, Device};
        let dev = Device::Cpu;
        let config = AdamWConfig {
            weight_decay: 0.01,
            ..AdamWConfig::default()
        };
        for decay in [true, false] {
            let var = Var::from_tensor(&Tensor::randn(0f32, 1.0, (7, 13), &dev).unwrap()).unwrap();
            let mut st = Moments {
                step: 0,
                exp_avg: Tensor::zeros((7, 13), DType::F32, &dev).unwrap(),
                exp_avg_sq: Tensor::zeros((7, 13), DType::F32, &dev).unwrap(),
            };
            for step in 1..=5u64 {
                let g = Tensor::randn(0f32, 1.0, (7, 13), &dev).unwrap();
                let k = Coefficients::new(&config, 2e-3, step, decay);
                let (tt, tm, tv) = tensor_update(&var, &g, &st, &k).unwrap();
                assert!(fused_update(&var, &g, &st, &k).unwrap());
                let (ft, fm, fv) = (
                    var.as_tensor().clone(),
                    st.exp_avg.clone(),
                    st.exp_avg_sq.clone(),
                );
                for (a, b) in [(&ft, &tt), (&fm, &tm), (&fv, &tv)] {
                    let (a, b) = (a.flatten_all().unwrap(), b.flatten_all().unwrap());
                    let bits = |t: Tensor| -> Vec<u32> {
                        t.to_vec1::<f32>()
                            .unwrap()
                            .iter()
                            .map(|x| x.to_bits())
                            .collect()
                    };
                    assert_eq!(bits(a), bits(b), "decay {decay}, step {step}");
                }
                st.step = step;
            }
        }
    }
}
