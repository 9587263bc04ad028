//! Reproducible parameter initialisation. candle cannot seed its CPU generator
//! (`Device::Cpu.set_seed` is an error, candle.md §4), so a model built on a plain `VarMap` gets
//! different weights every run. [`seeded_var_builder`] builds on the same `VarMap` but draws
//! every new variable from its own ChaCha8 stream keyed by (seed, variable name), honouring the
//! module's `Init` hint exactly as candle does (constant, normal, uniform, Kaiming). The weights
//! are therefore a pure function of the seed and the parameter names, independent of the order
//! in which modules are built.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{Init, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// FNV-1a 64: a stable hash of a name (also used for config fingerprints).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// The generator of variable `name` under `seed`.
pub fn var_rng(seed: u64, name: &str) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(b"cobevini");
    let mut rng = ChaCha8Rng::from_seed(key);
    rng.set_stream(fnv1a64(name.as_bytes()));
    rng
}

/// The values `init` gives a tensor of `shape`, drawn from `rng` (f64, row-major).
pub fn init_values(init: &Init, shape: &Shape, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let n = shape.elem_count();
    let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> Vec<f64> {
        (0..n)
            .map(|_| mean + std * rng.sample::<f64, _>(StandardNormal))
            .collect()
    };
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| -> Vec<f64> {
        (0..n).map(|_| lo + (up - lo) * rng.gen::<f64>()).collect()
    };
    match *init {
        Init::Const(c) => vec![c; n],
        Init::Randn { mean, stdev } => normal(rng, mean, stdev),
        Init::Uniform { lo, up } => uniform(rng, lo, up),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            // candle's formula (init.rs): std = gain / √fan, uniform bound √3·std.
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Normal => normal(rng, 0.0, std),
                NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    uniform(rng, -b, b)
                }
            }
        }
    }
}

/// A `VarMap` whose missing variables are created from seeded generators.
pub struct SeededVarMap {
    map: VarMap,
    seed: u64,
}

impl SeededVarMap {
    pub fn new(map: VarMap, seed: u64) -> Self {
        SeededVarMap { map, seed }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = match self.map.data().lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let vals = init_values(&h, &s, &mut var_rng(self.seed, name));
        let t = Tensor::from_vec(vals, s, &Device::Cpu)?
            .to_dtype(dtype)?
            .to_device(dev)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("`get_unchecked` is not supported by a seeded VarMap (asked for {name})")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        match self.map.data().lock() {
            Ok(g) => g.contains_key(name),
            Err(p) => p.into_inner().contains_key(name),
        }
    }
}

/// A `VarBuilder` over `map` whose new variables are seeded (see the module docs).
pub fn seeded_var_builder(
    map: &VarMap,
    seed: u64,
    dtype: DType,
    dev: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededVarMap::new(map.clone(), seed)),
        dtype,
        dev.clone(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::init::{FanInOut, NonLinearity};

    fn build(seed: u64, order_ab: bool) -> VarMap {
        let map = VarMap::new();
        let vb = seeded_var_builder(&map, seed, DType::F32, &Device::Cpu);
        let mk = |n: &str| {
            vb.get_with_hints(
                (64, 32),
                n,
                Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )
            .unwrap()
        };
        if order_ab {
            mk("a");
            mk("b");
        } else {
            mk("b");
            mk("a");
        }
        map
    }

    fn get(map: &VarMap, n: &str) -> Vec<f32> {
        map.data().lock().unwrap()[n]
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn same_seed_same_weights_regardless_of_build_order() {
        let (m1, m2) = (build(7, true), build(7, false));
        assert_eq!(get(&m1, "a"), get(&m2, "a"));
        assert_eq!(get(&m1, "b"), get(&m2, "b"));
        assert_ne!(get(&m1, "a"), get(&m1, "b"));
        let m3 = build(8, true);
        assert_ne!(get(&m1, "a"), get(&m3, "a"));
    }

    #[test]
    fn draws_follow_the_hint() {
        let mut rng = var_rng(1, "x");
        let s = Shape::from((200, 100));
        let v = init_values(
            &Init::Randn {
                mean: 2.0,
                stdev: 0.5,
            },
            &s,
            &mut rng,
        );
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64;
        // 20 000 draws: the standard error of the mean is 0.0035.
        assert!((mean - 2.0).abs() < 0.02, "{mean}");
        assert!((var.sqrt() - 0.5).abs() < 0.02, "{}", var.sqrt());
        let u = init_values(&Init::Uniform { lo: -1.0, up: 3.0 }, &s, &mut rng);
        assert!(u.iter().all(|&x| (-1.0..3.0).contains(&x)));
        assert!(u.iter().any(|&x| x < -0.9) && u.iter().any(|&x| x > 2.9));
        let k = Init::Kaiming {
            dist: NormalOrUniform::Uniform,
            fan: FanInOut::FanIn,
            non_linearity: NonLinearity::ReLU,
        };
        // fan_in of (200, 100) = 100; bound = √3·√2/10.
        let bound = 3f64.sqrt() * 2f64.sqrt() / 10.0;
        let kv = init_values(&k, &s, &mut rng);
        assert!(kv.iter().all(|x| x.abs() <= bound));
        assert!(kv.iter().any(|x| x.abs() > 0.95 * bound));
        assert_eq!(init_values(&Init::Const(0.25), &s, &mut rng)[7], 0.25);
    }

    #[test]
    fn existing_vars_are_reused_and_shapes_checked() {
        let map = VarMap::new();
        let vb = seeded_var_builder(&map, 0, DType::F32, &Device::Cpu);
        let a = vb.get_with_hints(3, "w", Init::Const(1.0)).unwrap();
        let b = vb.get_with_hints(3, "w", Init::Const(5.0)).unwrap();
        assert_eq!(a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
        assert!(vb.get_with_hints(4, "w", Init::Const(1.0)).is_err());
    }
}
