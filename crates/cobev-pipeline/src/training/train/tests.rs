//! The loop's mechanics on a small stand-in model: a 2-layer MLP with BatchNorm (so running
//! statistics must survive a resume) trained on a seeded regression task with a seeded
//! per-epoch input jitter (so the augmentation seeding matters).

use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::{DType, Device, Module};
use candle_nn::{BatchNorm, BatchNormConfig, Linear};
use cobev_data::augmentation::params::{aug_rng, RngStream};
use rand::{Rng, SeedableRng};

use super::*;
use crate::training::init::seeded_var_builder;

struct Mlp {
    l1: Linear,
    bn: BatchNorm,
    l2: Linear,
}

impl Mlp {
    fn new(varmap: &VarMap, seed: u64, hidden: usize) -> Self {
        let vb = seeded_var_builder(varmap, seed, DType::F32, &Device::Cpu);
        Mlp {
            l1: candle_nn::linear(4, hidden, vb.pp("l1")).unwrap(),
            bn: candle_nn::batch_norm(hidden, BatchNormConfig::default(), vb.pp("bn")).unwrap(),
            l2: candle_nn::linear(hidden, 1, vb.pp("l2")).unwrap(),
        }
    }

    fn predict(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.l1.forward(x)?.apply_t(&self.bn, train)?.relu()?;
        Ok(self.l2.forward(&h)?)
    }
}

impl TrainModel for Mlp {
    type Batch = (Tensor, Tensor);
    fn losses(&self, (x, y): &Self::Batch) -> Result<Losses> {
        let p = self.predict(x, true)?;
        let err = (p - y)?;
        let mse = err.sqr()?.mean_all()?;
        let mae = err.abs()?.mean_all()?;
        let mut parts = BTreeMap::new();
        parts.insert("mse".to_string(), mse.clone());
        parts.insert("mae".to_string(), mae.detach());
        Ok(Losses { total: mse, parts })
    }
}

fn target(x: &[f32; 4]) -> f32 {
    x[0].sin() + x[1] * x[2] - 0.5 * x[3]
}

fn sample(i: usize) -> [f32; 4] {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1000 + i as u64);
    [(); 4].map(|_| rng.gen_range(-1.5f32..1.5))
}

#[derive(Default)]
struct Data {
    n: usize,
    /// A sample whose target is NaN.
    nan_sample: Option<usize>,
    /// Fail on this (0-based) load call, as a crash would.
    fail_on_call: Option<usize>,
    calls: AtomicUsize,
}

impl BatchLoader for Data {
    type Batch = (Tensor, Tensor);
    fn num_samples(&self) -> usize {
        self.n
    }
    fn load(&self, indices: &[usize], epoch_seed: u64) -> Result<Self::Batch> {
        let call = self.calls.fetch_add(1, Ordering::SeqCst);
        if self.fail_on_call == Some(call) {
            return Err(PipelineError::invalid("simulated crash"));
        }
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for &i in indices {
            let x = sample(i);
            let mut rng = aug_rng(epoch_seed, i as u64, RngStream::Ida);
            xs.extend(x.iter().map(|v| v + 0.02 * rng.gen_range(-1.0f32..1.0)));
            ys.push(if self.nan_sample == Some(i) {
                f32::NAN
            } else {
                target(&x)
            });
        }
        let b = indices.len();
        Ok((
            Tensor::from_vec(xs, (b, 4), &Device::Cpu)?,
            Tensor::from_vec(ys, (b, 1), &Device::Cpu)?,
        ))
    }
}

fn opts() -> TrainOptions {
    TrainOptions {
        epochs: 3,
        batch_size: 8,
        seed: 5,
        lr: Some(0.02),
        schedule: MultiStepLr {
            milestones: vec![2],
            gamma: 0.5,
            warmup: None,
            ..Default::default()
        },
        grad_clip_norm: Some(1.0),
        checkpoint_every_epochs: 1,
        checkpoint_every_steps: Some(4),
        val_every_epochs: 1,
        ..Default::default()
    }
}

fn spec(dir: &Path, resume: bool, hidden: usize) -> RunSpec {
    RunSpec {
        out_dir: dir.to_path_buf(),
        resume,
        model_config: serde_json::json!({"mlp": {"hidden": hidden}}),
        train_config: serde_json::json!({"note": "test"}),
        progress: false,
        deadline: None,
        ignore_keys: Vec::new(),
        allow_config_change: false,
    }
}

/// Eval-mode loss on fixed held-out samples: depends on the BatchNorm running statistics.
fn val(m: &Mlp, _epoch: usize, _step: u64) -> Result<Option<serde_json::Value>> {
    let idx: Vec<usize> = (500..516).collect();
    let data = Data {
        n: 0,
        ..Default::default()
    };
    let (x, y) = data.load(&idx, 0)?;
    let p = m.predict(&x, false)?;
    let mse = scalar(&(p - y)?.sqr()?.mean_all()?)?;
    Ok(Some(serde_json::json!({ "val_mse": mse })))
}

struct Run {
    summary: Result<RunSummary>,
    varmap: VarMap,
}

fn run(dir: &Path, data: Data, o: &TrainOptions, resume: bool) -> Run {
    let varmap = VarMap::new();
    let m = Mlp::new(&varmap, o.seed, 16);
    let summary = train(&m, &varmap, Arc::new(data), o, &spec(dir, resume, 16), val);
    Run { summary, varmap }
}

fn data(n: usize) -> Data {
    Data {
        n,
        ..Default::default()
    }
}

fn weights(vm: &VarMap) -> BTreeMap<String, Vec<f32>> {
    checkpoint::varmap_tensors(vm)
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

fn val_records(dir: &Path) -> Vec<(u64, serde_json::Value)> {
    read_log(&metrics_path(dir))
        .unwrap()
        .into_iter()
        .filter_map(|r| match r {
            Record::Val(v) => Some((v.step, v.metrics)),
            _ => None,
        })
        .collect()
}

#[test]
fn the_mlp_learns() {
    let dir = tempfile::tempdir().unwrap();
    let o = TrainOptions {
        epochs: 12,
        checkpoint_every_steps: None,
        checkpoint_every_epochs: 0,
        ..opts()
    };
    let r = run(dir.path(), data(64), &o, false);
    let s = r.summary.unwrap();
    assert_eq!(s.global_step, 12 * 8);
    let first: f64 = s.losses[..8].iter().sum::<f64>() / 8.0;
    let last: f64 = s.losses[s.losses.len() - 8..].iter().sum::<f64>() / 8.0;
    assert!(last < 0.3 * first, "first epoch {first}, last epoch {last}");
    // Only the final checkpoint (checkpoint_every_epochs = 0).
    let cks = checkpoint::list(dir.path()).unwrap();
    assert_eq!(cks.len(), 1);
    assert_eq!(cks[0].0, 96);
    assert!(s.loss_curve.is_file());
    // The learning rate followed the schedule: 0.02 before epoch 2, 0.01 from it.
    let log = read_log(&s.metrics_log).unwrap();
    let lrs: Vec<(usize, f64)> = log
        .iter()
        .filter_map(|r| match r {
            Record::Train(t) => Some((t.epoch, t.lr)),
            _ => None,
        })
        .collect();
    assert!(lrs
        .iter()
        .all(|&(e, lr)| lr == if e < 2 { 0.02 } else { 0.01 }));
    // Every epoch validated.
    assert_eq!(val_records(dir.path()).len(), 12);
}

#[test]
fn same_seed_same_trace_other_seed_other_trace() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let ra = run(a.path(), data(40), &opts(), false);
    let rb = run(b.path(), data(40), &opts(), false);
    let other = TrainOptions { seed: 6, ..opts() };
    let rc = run(c.path(), data(40), &other, false);
    let (la, lb, lc) = (
        ra.summary.unwrap().losses,
        rb.summary.unwrap().losses,
        rc.summary.unwrap().losses,
    );
    assert_eq!(la.len(), 15);
    assert_eq!(la, lb);
    assert_ne!(la, lc);
    assert_eq!(weights(&ra.varmap), weights(&rb.varmap));
    assert_eq!(loss_trace(a.path()).unwrap(), loss_trace(b.path()).unwrap());
}

#[test]
fn resume_after_a_crash_continues_the_uninterrupted_trace() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let full = run(a.path(), data(40), &opts(), false);
    let full_summary = full.summary.unwrap();

    // 5 batches per epoch; the 10th load fails, so 9 steps are done. Checkpoints were written
    // at steps 4, 5 (end of epoch 1) and 8 (epoch 2, batch 3): the resume starts mid-epoch.
    let crashing = Data {
        n: 40,
        fail_on_call: Some(9),
        ..Default::default()
    };
    let crashed = run(b.path(), crashing, &opts(), false);
    let e = crashed.summary.unwrap_err().to_string();
    assert!(e.contains("simulated crash"), "{e}");
    let cks: Vec<u64> = checkpoint::list(b.path())
        .unwrap()
        .into_iter()
        .map(|c| c.0)
        .collect();
    assert_eq!(cks, vec![4, 5, 8]);
    assert_eq!(loss_trace(b.path()).unwrap().len(), 9);

    let resumed = run(b.path(), data(40), &opts(), true);
    let rs = resumed.summary.unwrap();
    assert_eq!(rs.global_step, 15);
    assert_eq!(rs.losses.len(), 7);
    assert_eq!(rs.losses[..], full_summary.losses[8..]);
    assert_eq!(loss_trace(a.path()).unwrap(), loss_trace(b.path()).unwrap());
    // Parameters, BatchNorm statistics (seen by the eval-mode validation) and the optimizer
    // state all continued exactly.
    assert_eq!(weights(&full.varmap), weights(&resumed.varmap));
    assert_eq!(val_records(a.path()), val_records(b.path()));
    let (sa, sb) = (
        checkpoint::read_state(&full_summary.last_checkpoint.unwrap()).unwrap(),
        checkpoint::read_state(&rs.last_checkpoint.unwrap()).unwrap(),
    );
    assert_eq!(sa.optimizer, sb.optimizer);
}

#[test]
fn non_finite_loss_stops_naming_step_and_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let o = TrainOptions {
        shuffle: false,
        batch_size: 4,
        checkpoint_every_steps: Some(2),
        ..opts()
    };
    // Sample 9 is in the third batch: step 3 fails, the last checkpoint is step 2.
    let d = Data {
        n: 16,
        nan_sample: Some(9),
        ..Default::default()
    };
    let r = run(dir.path(), d, &o, false);
    let e = r.summary.unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(e, PipelineError::NonFinite { step: 3, .. }),
        "{msg}"
    );
    assert!(msg.contains("at step 3"), "{msg}");
    assert!(msg.contains("step-00000002"), "{msg}");
    assert!(msg.contains("mse") && msg.contains("NaN"), "{msg}");
    // Nothing was written for the bad step.
    let cks: Vec<u64> = checkpoint::list(dir.path())
        .unwrap()
        .into_iter()
        .map(|c| c.0)
        .collect();
    assert_eq!(cks, vec![2]);
}

#[test]
fn max_steps_stops_with_a_checkpoint_and_resume_extends() {
    let dir = tempfile::tempdir().unwrap();
    let o = TrainOptions {
        max_steps: Some(7),
        checkpoint_every_steps: None,
        checkpoint_every_epochs: 0,
        ..opts()
    };
    let s = run(dir.path(), data(40), &o, false).summary.unwrap();
    assert_eq!(s.global_step, 7);
    let st = checkpoint::read_state(s.last_checkpoint.as_ref().unwrap()).unwrap();
    assert_eq!((st.epoch, st.batch_in_epoch, st.global_step), (1, 2, 7));
    let more = TrainOptions {
        max_steps: Some(12),
        ..o.clone()
    };
    let s = run(dir.path(), data(40), &more, true).summary.unwrap();
    assert_eq!((s.global_step, s.losses.len()), (12, 5));
}

#[test]
fn refuses_to_overwrite_resume_without_checkpoint_or_with_other_config() {
    let dir = tempfile::tempdir().unwrap();
    let e = run(dir.path(), data(40), &opts(), true)
        .summary
        .unwrap_err()
        .to_string();
    assert!(e.contains("no checkpoint"), "{e}");
    run(dir.path(), data(40), &opts(), false).summary.unwrap();
    let e = run(dir.path(), data(40), &opts(), false)
        .summary
        .unwrap_err()
        .to_string();
    assert!(e.contains("--resume"), "{e}");
    // A model with another config cannot resume this run; nothing new is written.
    let before = checkpoint::list(dir.path()).unwrap();
    let vm = VarMap::new();
    let m = Mlp::new(&vm, 5, 8);
    let e = train(
        &m,
        &vm,
        Arc::new(data(40)),
        &opts(),
        &spec(dir.path(), true, 8),
        val,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("another model config") && e.contains("mlp.hidden"),
        "{e}"
    );
    assert_eq!(checkpoint::list(dir.path()).unwrap(), before);
}

#[test]
fn bad_options_name_the_field_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    for (o, field) in [
        (
            TrainOptions {
                batch_size: 0,
                ..opts()
            },
            "batch_size",
        ),
        (
            TrainOptions {
                lr: Some(f64::NAN),
                ..opts()
            },
            "lr",
        ),
        (
            TrainOptions {
                optimizer: AdamWConfig {
                    beta1: 1.5,
                    ..Default::default()
                },
                ..opts()
            },
            "optimizer.beta1",
        ),
        (
            TrainOptions {
                schedule: MultiStepLr {
                    milestones: vec![3, 1],
                    ..Default::default()
                },
                ..opts()
            },
            "schedule.milestones",
        ),
    ] {
        let e = run(&out, data(40), &o, false)
            .summary
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("`{field}`")), "{field}: {e}");
        assert!(!out.exists());
    }
    let e = run(&out, data(5), &opts(), false)
        .summary
        .unwrap_err()
        .to_string();
    assert!(e.contains("fewer than one batch"), "{e}");
    assert!(!out.exists());
}

#[test]
fn a_deadline_stops_with_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let varmap = VarMap::new();
    let m = Mlp::new(&varmap, 5, 16);
    let spec = RunSpec {
        deadline: Some(Instant::now()),
        ..spec(dir.path(), false, 16)
    };
    let s = train(&m, &varmap, Arc::new(data(40)), &opts(), &spec, val).unwrap();
    assert_eq!(s.global_step, 1);
    assert_eq!(checkpoint::list(dir.path()).unwrap().len(), 1);
}

#[test]
fn resume_refuses_config_changes_that_alter_the_trace_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let go = |max_steps: u64, train_config: serde_json::Value, allow: bool| {
        let o = TrainOptions {
            max_steps: Some(max_steps),
            ..opts()
        };
        let vm = VarMap::new();
        let m = Mlp::new(&vm, 5, 16);
        let resume = checkpoint::latest(dir.path()).unwrap().is_some();
        let spec = RunSpec {
            train_config,
            allow_config_change: allow,
            ..spec(dir.path(), resume, 16)
        };
        train(&m, &vm, Arc::new(data(40)), &o, &spec, val).map(|s| s.global_step)
    };
    let cfg = |lr: f64, max_steps: u64| serde_json::json!({"train": {"lr": lr, "max_steps": max_steps, "checkpoint_every_steps": 4}});
    assert_eq!(go(4, cfg(0.02, 4), false).unwrap(), 4);
    // A longer run of the same config is a resume like any other.
    assert_eq!(go(8, cfg(0.02, 8), false).unwrap(), 8);
    // Another learning rate is refused, naming the field; nothing is written.
    let before = checkpoint::list(dir.path()).unwrap();
    let e = go(12, cfg(0.05, 12), false).unwrap_err().to_string();
    assert!(
        e.contains("train.lr") && e.contains("--allow-config-change"),
        "{e}"
    );
    assert_eq!(checkpoint::list(dir.path()).unwrap(), before);
    assert_eq!(go(12, cfg(0.05, 12), true).unwrap(), 12);
}

#[test]
fn precision_defaults_to_f32_and_names_its_choices() {
    let o: TrainOptions = serde_json::from_str("{}").unwrap();
    assert_eq!(o.precision, Precision::F32);
    // An f32 config serialises as before the field existed (checkpoints compare configs).
    assert!(!serde_json::to_string(&o).unwrap().contains("precision"));
    let o: TrainOptions = serde_json::from_str(r#"{"precision": "bf16"}"#).unwrap();
    assert_eq!(o.precision.half(), Some(DType::BF16));
    assert!(serde_json::to_string(&o)
        .unwrap()
        .contains(r#""precision":"bf16""#));
    let e = serde_json::from_str::<TrainOptions>(r#"{"precision": "fp8"}"#)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("f32") && e.contains("bf16") && e.contains("f16"),
        "{e}"
    );
}
