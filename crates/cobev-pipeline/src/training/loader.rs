//! Data order and parallel loading.
//!
//! * [`epoch_order`]: the sample order of one epoch, a seeded shuffle that depends only on
//!   (seed, epoch), so a resumed run visits the same samples in the same order.
//! * [`epoch_seed`]: the seed of one epoch's augmentation draws, for
//!   `cobev_data::augmentation::params::aug_rng(epoch_seed, sample_index, stream)`.
//! * [`Prefetcher`]: runs a batch-loading function on a background thread, a few batches ahead
//!   of the training loop; the function itself decodes and augments the samples of a batch in
//!   parallel (rayon), e.g. through `cobev_data::dataset::Dataset::load_batch`.

use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::JoinHandle;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{PipelineError, Result};

/// SplitMix64 finaliser: decorrelates nearby seeds.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The augmentation seed of `epoch` under the run seed `seed` (different every epoch).
pub fn epoch_seed(seed: u64, epoch: usize) -> u64 {
    mix64(seed ^ mix64(0x0e90_c000 ^ epoch as u64))
}

/// The order in which epoch `epoch` visits the `n` samples: a Fisher–Yates shuffle keyed by
/// (seed, epoch), or `0..n` when `shuffle` is off.
pub fn epoch_order(n: usize, seed: u64, epoch: usize, shuffle: bool) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    if shuffle {
        let mut rng = ChaCha8Rng::seed_from_u64(mix64(seed ^ mix64(0x5e0_0000 ^ epoch as u64)));
        order.shuffle(&mut rng);
    }
    order
}

/// Cuts an order into batches of `batch_size`; the last, shorter batch is dropped when
/// `drop_last` (the reference's loader) and kept otherwise.
pub fn batches(order: &[usize], batch_size: usize, drop_last: bool) -> Vec<Vec<usize>> {
    let bs = batch_size.max(1);
    order
        .chunks(bs)
        .filter(|c| !drop_last || c.len() == bs)
        .map(<[usize]>::to_vec)
        .collect()
}

/// Background batch loading: at most `depth` loaded batches wait in the channel. Dropping the
/// prefetcher stops the thread after the batch in flight.
pub struct Prefetcher<T: Send + 'static> {
    rx: Option<Receiver<Result<T>>>,
    handle: Option<JoinHandle<()>>,
}

impl<T: Send + 'static> Prefetcher<T> {
    /// Loads `batches` in order with `load`, on a background thread.
    pub fn new<F>(batches: Vec<Vec<usize>>, depth: usize, load: F) -> Self
    where
        F: Fn(&[usize]) -> Result<T> + Send + 'static,
    {
        let (tx, rx) = sync_channel(depth.max(1));
        let handle = std::thread::Builder::new()
            .name("cobev-loader".into())
            .spawn(move || {
                for b in batches {
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| load(&b)))
                        .unwrap_or_else(|_| {
                            Err(PipelineError::invalid(format!(
                                "the data loader panicked on samples {b:?}"
                            )))
                        });
                    let stop = r.is_err();
                    if tx.send(r).is_err() || stop {
                        break;
                    }
                }
            })
            .expect("spawning the loader thread");
        Prefetcher {
            rx: Some(rx),
            handle: Some(handle),
        }
    }
}

impl<T: Send + 'static> Iterator for Prefetcher<T> {
    type Item = Result<T>;
    fn next(&mut self) -> Option<Self::Item> {
        self.rx.as_ref()?.recv().ok()
    }
}

impl<T: Send + 'static> Drop for Prefetcher<T> {
    fn drop(&mut self) {
        self.rx.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_is_a_seeded_permutation() {
        let a = epoch_order(100, 1, 0, true);
        assert_eq!(a, epoch_order(100, 1, 0, true));
        assert_ne!(a, epoch_order(100, 1, 1, true));
        assert_ne!(a, epoch_order(100, 2, 0, true));
        let mut s = a.clone();
        s.sort();
        assert_eq!(s, (0..100).collect::<Vec<_>>());
        assert_eq!(epoch_order(5, 1, 3, false), vec![0, 1, 2, 3, 4]);
        assert_ne!(epoch_seed(0, 0), epoch_seed(0, 1));
    }

    #[test]
    fn batching_drops_or_keeps_the_tail() {
        let o: Vec<usize> = (0..7).collect();
        assert_eq!(batches(&o, 3, true), vec![vec![0, 1, 2], vec![3, 4, 5]]);
        assert_eq!(batches(&o, 3, false).last().unwrap(), &vec![6]);
    }

    #[test]
    fn prefetcher_keeps_order_and_stops_at_the_first_error() {
        let b = vec![vec![0], vec![1], vec![2], vec![3]];
        let got: Vec<Result<usize>> = Prefetcher::new(b, 2, |ix: &[usize]| {
            if ix[0] == 2 {
                Err(PipelineError::invalid("bad sample 2"))
            } else {
                Ok(ix[0] * 10)
            }
        })
        .collect();
        assert_eq!(got.len(), 3);
        assert_eq!(got[0].as_ref().unwrap(), &0);
        assert_eq!(got[1].as_ref().unwrap(), &10);
        assert!(got[2]
            .as_ref()
            .unwrap_err()
            .to_string()
            .contains("bad sample 2"));
    }

    #[test]
    fn a_panicking_loader_is_an_error_not_a_crash() {
        let got: Vec<Result<u8>> = Prefetcher::new(vec![vec![5]], 1, |_: &[usize]| -> Result<u8> {
            panic!("boom")
        })
        .collect();
        assert!(got[0]
            .as_ref()
            .unwrap_err()
            .to_string()
            .contains("panicked"));
    }

    #[test]
    fn dropping_early_stops_the_thread() {
        let b: Vec<Vec<usize>> = (0..1000).map(|i| vec![i]).collect();
        let mut p = Prefetcher::new(b, 1, |ix: &[usize]| Ok(ix[0]));
        assert_eq!(p.next().unwrap().unwrap(), 0);
        drop(p); // must not hang
    }
}
