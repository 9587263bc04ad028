//! Fuzzing the config parsers (issue 12, part 4): the repository's detector config and training
//! config with numeric tokens replaced by extreme values, keys dropped and bytes flipped.
//! `DetectorConfig::from_json` and `TrainConfig::from_json` must return `Ok` or `Err` — never
//! panic. A seeded generator (no extra dependency); `FUZZ_CASES` (default 400) or `FUZZ_SECONDS`
//! sets how long each target runs (`cobev_testkit::fuzz`).

use std::path::{Path, PathBuf};

use cobev_model::config::DetectorConfig;
use cobev_pipeline::config::TrainConfig;

use cobev_testkit::fuzz::{Budget, Rng};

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
    let mut budget = Budget::new("detector_config", 400);
    while budget.more() {
        let text = mutate(&seed, &mut rng);
        match DetectorConfig::from_json(&text, &p) {
            Ok(_) => ok += 1,
            Err(_) => err += 1,
        }
    }
    budget.report(&format!(" ({ok} accepted, {err} rejected)"));
    assert!(err > 0);
}

#[test]
fn train_config_parser_never_panics() {
    let p = repo().join("configs/train/tiny_synth.json");
    let seed = std::fs::read_to_string(&p).unwrap();
    let mut rng = Rng(34);
    let (mut ok, mut err) = (0, 0);
    let mut budget = Budget::new("train_config", 400);
    while budget.more() {
        let text = mutate(&seed, &mut rng);
        match TrainConfig::from_json(&text, &p) {
            Ok(_) => ok += 1,
            Err(_) => err += 1,
        }
    }
    budget.report(&format!(" ({ok} accepted, {err} rejected)"));
    assert!(err > 0);
}

/// Mutations of a binary file: byte flips, truncation, and the safetensors length prefix (the
/// first 8 bytes, little-endian u64) set to extreme or off-by-some values.
fn mutate_bytes(seed: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut b = seed.to_vec();
    let header_len = u64::from_le_bytes(seed[..8].try_into().unwrap()) as usize;
    for _ in 0..1 + rng.below(3) {
        if b.len() < 9 {
            break; // truncated below the length prefix: nothing more to mutate
        }
        match rng.below(6) {
            0 => {
                let n = [
                    0u64,
                    1,
                    7,
                    u64::MAX,
                    u64::MAX / 2,
                    1 << 40,
                    header_len as u64 + 1,
                ];
                let v = n[rng.below(n.len())];
                b[..8].copy_from_slice(&v.to_le_bytes());
            }
            1 => {
                let k = rng.below(b.len());
                b.truncate(k.max(1));
            }
            2 => {
                // A number of the JSON header (shapes, offsets) replaced by an extreme one.
                let end = (8 + header_len).min(b.len());
                let text = String::from_utf8_lossy(&b[8.min(end)..end]).into_owned();
                let nums = numbers(&text);
                if nums.is_empty() {
                    continue;
                }
                let (x, y) = nums[rng.below(nums.len())];
                let mut t = text.clone();
                t.replace_range(x..y, NASTY[rng.below(NASTY.len())]);
                let mut out = b[..8].to_vec();
                out[..8].copy_from_slice(&(t.len() as u64).to_le_bytes());
                out.extend_from_slice(t.as_bytes());
                out.extend_from_slice(&b[end..]);
                b = out;
            }
            _ => {
                // Flip a byte, mostly inside the header.
                if b.len() < 2 {
                    continue;
                }
                let span = (8 + header_len).min(b.len());
                let i = rng.below(span);
                b[i] ^= 1 << rng.below(8);
            }
        }
    }
    b
}

/// Safetensors files (checkpoint weights, bundle weights, camera tables) are read through
/// `checkpoint::load_tensors`: a corrupt header must be an error naming the file.
#[test]
fn safetensors_reader_never_panics() {
    use candle_core::{Device, Tensor};
    let dir = tempfile::tempdir().unwrap();
    let seed_path = dir.path().join("seed.safetensors");
    let mut t = std::collections::HashMap::new();
    t.insert(
        "backbone.conv1.weight".to_string(),
        Tensor::arange(0f32, 24.0, &Device::Cpu)
            .unwrap()
            .reshape((2, 3, 2, 2))
            .unwrap(),
    );
    t.insert(
        "head.bias".to_string(),
        Tensor::new(&[1u32, 2, 3], &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&t, &seed_path).unwrap();
    let seed = std::fs::read(&seed_path).unwrap();
    cobev_pipeline::training::checkpoint::load_tensors(&seed_path).unwrap();
    let p = dir.path().join("model.safetensors");
    let mut rng = Rng(56);
    let (mut ok, mut err) = (0, 0);
    let mut budget = Budget::new("safetensors", 400);
    while budget.more() {
        std::fs::write(&p, mutate_bytes(&seed, &mut rng)).unwrap();
        match cobev_pipeline::training::checkpoint::load_tensors(&p) {
            Ok(_) => ok += 1,
            Err(e) => {
                assert!(e.to_string().contains("model.safetensors"), "{e}");
                err += 1
            }
        }
    }
    budget.report(&format!(" ({ok} accepted, {err} rejected)"));
    assert!(err > 0);
}

/// A checkpoint's `state.json` (the shipped demo checkpoint's as the seed).
#[test]
fn checkpoint_state_parser_never_panics() {
    let seed = std::fs::read_to_string(repo().join("assets/demo-checkpoint/state.json")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    std::fs::create_dir_all(&ck).unwrap();
    std::fs::write(ck.join("model.safetensors"), b"").unwrap();
    let model = serde_json::from_str::<serde_json::Value>(&seed).unwrap()["model_config"].clone();
    let mut rng = Rng(78);
    let (mut ok, mut err) = (0, 0);
    let mut budget = Budget::new("checkpoint_state", 400);
    while budget.more() {
        std::fs::write(ck.join("state.json"), mutate(&seed, &mut rng)).unwrap();
        match cobev_pipeline::training::checkpoint::read_state(&ck)
            .and_then(|st| cobev_pipeline::training::checkpoint::check_config(&ck, &st, &model))
        {
            Ok(_) => ok += 1,
            Err(_) => err += 1,
        }
    }
    budget.report(&format!(" ({ok} accepted, {err} rejected)"));
    assert!(err > 0);
}

/// A bundle's `bundle.json` beside a valid `model.json` (the tiny config): parsed, its
/// `config_hash` checked, never a panic.
#[test]
fn bundle_info_parser_never_panics() {
    use cobev_pipeline::deploy::export::{BundleInfo, BUNDLE_FORMAT, BUNDLE_INFO, BUNDLE_MODEL};
    let cfg = DetectorConfig::from_json_file(repo().join("configs/tiny.json")).unwrap();
    let info = BundleInfo {
        format: BUNDLE_FORMAT.into(),
        dtype: "f32".into(),
        source_checkpoint: "runs/x/checkpoints/step-00000001".into(),
        config_hash: cobev_pipeline::training::checkpoint::fingerprint(
            &serde_json::to_value(&cfg).unwrap(),
        ),
        folded: Vec::new(),
        unfolded_batchnorms: vec!["backbone.img_backbone.bn1".into()],
        camera: None,
        protocol: "dair-v2x-i".into(),
    };
    let seed = serde_json::to_string_pretty(&info).unwrap();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join(BUNDLE_MODEL), cfg.to_json()).unwrap();
    let mut rng = Rng(90);
    let mut err = 0;
    // Each case builds a model: 40 cases unless FUZZ_CASES / FUZZ_SECONDS ask for more.
    let mut budget = Budget::new("bundle_info", 40);
    while budget.more() {
        std::fs::write(dir.path().join(BUNDLE_INFO), mutate(&seed, &mut rng)).unwrap();
        // No weights file: past bundle.json, loading stops at the weights, as an error.
        if cobev_pipeline::deploy::export::load_bundle(dir.path()).is_err() {
            err += 1;
        }
    }
    budget.report(&format!(" ({err} rejected)"));
    assert!(err > 0);
}
