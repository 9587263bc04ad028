//! `nn.Dropout(p)` with a seeded mask.
//!
//! candle's `Dropout` draws its mask from the device RNG, which cannot be seeded on the CPU
//! (candle 0.11), so training would not be reproducible. This one draws from its own
//! ChaCha stream: the k-th training forward of a module built with seed s always uses the same
//! mask. Train mode keeps each element with probability 1 − p and scales it by 1/(1 − p); eval
//! mode is the identity.

use candle_core::{bail, ModuleT, Result, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Mutex;

#[derive(Debug)]
pub struct Dropout {
    p: f64,
    rng: Mutex<ChaCha8Rng>,
}

impl Dropout {
    pub fn new(p: f64, seed: u64) -> Result<Self> {
        if !(0.0..=1.0).contains(&p) {
            bail!("Dropout: p must be in [0, 1], got {p}");
        }
        Ok(Dropout {
            p,
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
        })
    }

    pub fn p(&self) -> f64 {
        self.p
    }

    /// The next training mask for `x`'s shape and dtype: 0 or 1/(1 − p) per element.
    pub fn next_mask(&self, x: &Tensor) -> Result<Tensor> {
        let n = x.elem_count();
        let keep = 1.0 - self.p;
        let scale = if keep > 0.0 { 1.0 / keep } else { 0.0 };
        let mut rng = match self.rng.lock() {
            Ok(g) => g,
            Err(poisoned) => poisoned.into_inner(),
        };
        let v: Vec<f32> = (0..n)
            .map(|_| {
                if rng.gen::<f64>() < keep {
                    scale as f32
                } else {
                    0.0
                }
            })
            .collect();
        Tensor::from_vec(v, x.shape(), x.device())?.to_dtype(x.dtype())
    }

    /// `x · mask` (the training forward with a given mask; used by gradient checks).
    pub fn forward_with_mask(x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        x.mul(mask)
    }
}

impl ModuleT for Dropout {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train || self.p == 0.0 {
            return Ok(x.clone());
        }
        if self.p == 1.0 {
            return x.zeros_like();
        }
        let mask = self.next_mask(x)?;
        Self::forward_with_mask(x, &mask)
    }
}
