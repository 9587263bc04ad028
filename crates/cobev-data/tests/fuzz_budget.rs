//! How long a fuzz target runs, shared by `fuzz_parsers.rs` and cobev-pipeline's
//! `fuzz_configs.rs` (included there by path). `FUZZ_CASES=N` runs N cases per target;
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
    #[allow(dead_code)] // only fuzz_parsers.rs asks
    pub fn timed(&self) -> bool {
        self.deadline.is_some()
    }

    /// The number of cases for a runner that needs it up front (proptest's).
    #[allow(dead_code)]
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
