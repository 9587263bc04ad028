//! How long a fuzz target runs (cobev-data's `fuzz_parsers.rs`, cobev-pipeline's
//! `fuzz_configs.rs` and `fuzz_torch_files.rs`), and the seeded generator the last two draw their
//! mutations from. `FUZZ_CASES=N` runs N cases per target;
//! `FUZZ_SECONDS=S` runs each target for S seconds of wall time instead (the long campaigns
//! recorded in docs/testing.md). Each target prints one line: its name, cases and seconds.

use std::time::{Duration, Instant};

pub struct Budget {
    name: &'static str,
    start: Instant,
    deadline: Option<Instant>,
    cases: u64,
    pub done: u64,
}

impl Budget {
    pub fn new(name: &'static str, default_cases: u64) -> Self {
        let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<u64>().ok());
        let start = Instant::now();
        Self {
            name,
            start,
            deadline: env("FUZZ_SECONDS").map(|s| start + Duration::from_secs(s)),
            cases: env("FUZZ_CASES").unwrap_or(default_cases),
            done: 0,
        }
    }

    /// Whether the time-bounded mode is on.
    pub fn timed(&self) -> bool {
        self.deadline.is_some()
    }

    /// The number of cases for a runner that needs it up front (proptest's).
    pub fn cases(&self) -> u64 {
        self.cases
    }

    /// True while the target should run another case; counts the case.
    pub fn more(&mut self) -> bool {
        let go = match self.deadline {
            Some(d) => Instant::now() < d,
            None => self.done < self.cases,
        };
        self.done += go as u64;
        go
    }

    /// Prints `fuzz <name>: <cases> cases in <s> s, 0 panics<extra>` (a panic never gets here).
    pub fn report(&self, extra: &str) {
        eprintln!(
            "fuzz {}: {} cases in {:.1} s, 0 panics{extra}",
            self.name,
            self.done,
            self.start.elapsed().as_secs_f64()
        );
    }
}

/// splitmix64: the mutation generator of the pipeline's fuzz targets.
pub struct Rng(pub u64);

#[allow(clippy::should_implement_trait)]
impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}
