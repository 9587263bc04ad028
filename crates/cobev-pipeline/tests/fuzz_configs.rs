//! Fuzzing the config parsers (issue 12, part 4): the repository's detector config and training
//! config with numeric tokens replaced by extreme values, keys dropped and bytes flipped.
//! `DetectorConfig::from_json` and `TrainConfig::from_json` must return `Ok` or `Err` — never
//! panic. A seeded generator (no extra dependency); `FUZZ_CASES` (default 400) sets the number
//! of cases per config.

use std::path::{Path, PathBuf};

use cobev_model::config::DetectorConfig;
use cobev_pipeline::config::TrainConfig;

fn cases() -> u64 {
    std::env::var("FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(400)
}

/// splitmix64.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const NASTY: &[&str] = &[
    "1e-300",
    "1e300",
    "-1e300",
    "0",
    "-1",
    "4096",
    "65536",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "1e18",
    "-0",
    "0.5",
    "null",
    "true",
    "\"x\"",
    "[]",
    "{}",
    "[1e300, -1e300]",
    "[0, 0, 0]",
    "NaN",
];

/// Byte offsets of the numbers in a JSON text.
fn numbers(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let starts =
            b[i].is_ascii_digit() || (b[i] == b'-' && b.get(i + 1).is_some_and(u8::is_ascii_digit));
        if starts && (i == 0 || !b[i - 1].is_ascii_alphanumeric() && b[i - 1] != b'_') {
            let j = (i + 1..b.len())
                .find(|&j| !(b[j].is_ascii_digit() || b".eE+-".contains(&b[j])))
                .unwrap_or(b.len());
            out.push((i, j));
            i = j;
        } else {
            i += 1;
        }
    }
    out
}

fn mutate(seed: &str, rng: &mut Rng) -> String {
    let mut t = seed.to_string();
    for _ in 0..1 + rng.below(3) {
        match rng.below(10) {
            0 => {
                // Flip a byte (may break UTF-8 or the syntax: an error either way).
                let mut b = t.into_bytes();
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(7);
                t = String::from_utf8_lossy(&b).into_owned();
            }
            1 => {
                // Drop a line (a key, or a bracket).
                let lines: Vec<&str> = t.lines().collect();
                let k = rng.below(lines.len());
                t = lines
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| *i != k)
                    .map(|(_, l)| *l)
                    .collect::<Vec<_>>()
                    .join("\n");
            }
            _ => {
                let nums = numbers(&t);
                if nums.is_empty() {
                    continue;
                }
                let (a, b) = nums[rng.below(nums.len())];
                t.replace_range(a..b, NASTY[rng.below(NASTY.len())]);
            }
        }
    }
    t
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn detector_config_parser_never_panics() {
    let p = repo().join("configs/tiny.json");
    let seed = std::fs::read_to_string(&p).unwrap();
    DetectorConfig::from_json(&seed, &p).unwrap();
    let mut rng = Rng(12);
    let (mut ok, mut err) = (0, 0);
    for _ in 0..cases() {
        let text = mutate(&seed, &mut rng);
        match DetectorConfig::from_json(&text, &p) {
            Ok(_) => ok += 1,
            Err(_) => err += 1,
        }
    }
    eprintln!("detector config: {ok} accepted, {err} rejected");
    assert!(err > 0);
}

#[test]
fn train_config_parser_never_panics() {
    let p = repo().join("configs/train/tiny_synth.json");
    let seed = std::fs::read_to_string(&p).unwrap();
    let mut rng = Rng(34);
    let (mut ok, mut err) = (0, 0);
    for _ in 0..cases() {
        let text = mutate(&seed, &mut rng);
        match TrainConfig::from_json(&text, &p) {
            Ok(_) => ok += 1,
            Err(_) => err += 1,
        }
    }
    eprintln!("train config: {ok} accepted, {err} rejected");
    assert!(err > 0);
}
