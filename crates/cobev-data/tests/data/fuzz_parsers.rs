//! Fuzzing every parser of the crate with proptest (issue 12, part 4; cargo-fuzz needs a
//! nightly toolchain): arbitrary bytes, and valid seed files mutated byte- and token-wise (bit
//! flips, insertions, deletions, tokens replaced by extreme numbers, NaN, huge counts). Each
//! parser must return `Ok` or an `Err` — never panic, abort, hang or allocate what the input
//! announces. `FUZZ_CASES` (default 300 per target) or `FUZZ_SECONDS` sets how long each target
//! runs (`cobev_testkit::fuzz`); docs/testing.md records the runs.

use std::path::Path;

use cobev_data::formats::{dair, kitti, pcd, rope3d};
use proptest::prelude::*;

use cobev_testkit::fuzz::Budget;

/// Runs `test` on values of `strategy` within the target's budget. By case count it is a
/// proptest run (a panic is shrunk to a minimal input); by time (`FUZZ_SECONDS`) values are
/// drawn until the deadline, and a panicking input is written to `target/fuzz-crashes/` and
/// printed before the test fails.
fn fuzz<S: Strategy>(name: &'static str, strategy: S, test: impl Fn(S::Value))
where
    S::Value: Clone + std::fmt::Debug,
{
    use proptest::strategy::ValueTree;
    use proptest::test_runner::{Config, TestRunner};
    let mut budget = Budget::new(name, 300);
    if !budget.timed() {
        let config = Config {
            cases: budget.cases() as u32,
            failure_persistence: None,
            ..Config::default()
        };
        TestRunner::new(config)
            .run(&strategy, |v| {
                test(v);
                Ok(())
            })
            .unwrap();
        budget.done = budget.cases();
    } else {
        let mut runner = TestRunner::default();
        while budget.more() {
            let v = strategy.new_tree(&mut runner).unwrap().current();
            let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| test(v.clone())));
            if run.is_err() {
                let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-crashes");
                std::fs::create_dir_all(&dir).unwrap();
                let p = dir.join(format!("{name}-{}.txt", budget.done));
                std::fs::write(&p, format!("{v:?}")).unwrap();
                panic!(
                    "fuzz {name}: case {} panicked; input in {}",
                    budget.done,
                    p.display()
                );
            }
        }
    }
    budget.report("");
}

const LABELS: &str =
    "car 0 0 4.6186 970.65 592.09 1233.72 874.64 1.0505 1.8402 4.3969 1.0406 1.8877 23.8995 4.6621
DontCare -1 -1 -10 878.82 85.29 932.12 119.71 -1 -1 -1 -1000 -1000 -1000 -10
Pedestrian 0 1 -1.2 100 200 150 300 1.7 0.6 0.8 -3 1.5 12 0.2 0.87
";
const CALIB: &str = "P0: 2181.246 0 958.213 0 0 2176.518 542.871 0 0 0 1 0
P2: 2181.246 0 958.213 0 0 2176.518 542.871 0 0 0 1 0
R0_rect: 1 0 0 0 1 0 0 0 1
Tr_velo_to_cam: 0 -1 0 0 0 0 -1 6 1 0 0 0
";
const DENORM: &str = "0.0095 -0.9821 -0.1878 6.1043\n";
const EXTRINSICS: &str = "transform:
  translation:
    x: 1.5
    y: -2.0
    z: 6.0
  rotation:
    w: 0.5
    x: -0.5
    y: 0.5
    z: -0.5
";
const INTRINSIC: &str =
    r#"{"cam_D": [0, 0, 0, 0, 0], "cam_K": [2181.246, 0, 958.213, 0, 2176.518, 542.871, 0, 0, 1]}"#;
const EXTRINSIC: &str =
    r#"{"rotation": [[0, -1, 0], [0, 0, -1], [1, 0, 0]], "translation": [[0], [6], [0]]}"#;
const OBJECTS: &str = r#"[{"type": "Car", "truncated_state": 0, "occluded_state": 1, "alpha": 0.5,
 "2d_box": {"xmin": 1, "ymin": 2, "xmax": 30, "ymax": 40},
 "3d_dimensions": {"h": 1.5, "w": 1.8, "l": 4.2},
 "3d_location": {"x": 20, "y": 1, "z": -5}, "rotation": 0.3}]"#;
const DATA_INFO: &str = r#"[{"image_path": "image/000000.jpg", "pointcloud_path": "velodyne/000000.pcd",
 "label_camera_std_path": "label/camera/000000.json",
 "calib_camera_intrinsic_path": "calib/camera_intrinsic/000000.json"}]"#;
const SPLITS: &str = r#"{"train": ["000000", "000002"], "val": ["000001"], "test": []}"#;

fn pcd_seed(data: &str) -> Vec<u8> {
    let mut b = format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n\
         COUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA {data}\n"
    )
    .into_bytes();
    let pts: [[f32; 4]; 3] = [
        [1.0, 2.0, 3.0, 0.5],
        [4.0, 5.0, 6.0, 1.0],
        [7.0, 8.0, 9.0, 0.0],
    ];
    match data {
        "ascii" => {
            for p in pts {
                b.extend_from_slice(format!("{} {} {} {}\n", p[0], p[1], p[2], p[3]).as_bytes());
            }
        }
        "binary" => {
            for p in pts {
                for v in p {
                    b.extend_from_slice(&v.to_le_bytes());
                }
            }
        }
        _ => {
            // binary_compressed: column-major, literal-only LZF.
            let mut raw = Vec::new();
            for c in 0..4 {
                for p in pts {
                    raw.extend_from_slice(&p[c].to_le_bytes());
                }
            }
            let mut comp = Vec::new();
            for chunk in raw.chunks(32) {
                comp.push((chunk.len() - 1) as u8);
                comp.extend_from_slice(chunk);
            }
            b.extend_from_slice(&(comp.len() as u32).to_le_bytes());
            b.extend_from_slice(&(raw.len() as u32).to_le_bytes());
            b.extend_from_slice(&comp);
        }
    }
    b
}

/// Tokens that have broken parsers before: extreme and special numbers, huge counts.
const NASTY: &[&str] = &[
    "1e-300",
    "1e300",
    "-1e300",
    "4e18",
    "4000000000000000000",
    "18446744073709551616",
    "4294967296",
    "-1",
    "0",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "\"NaN\"",
    "null",
    "[]",
    "{}",
    "",
    "999999999999",
    "1e",
    "--1",
    "0x10",
    "\u{0}",
    "é",
    "[[[[",
    "\"",
    ":",
];

#[derive(Debug, Clone)]
enum Edit {
    Flip(usize, u8),
    Insert(usize, u8),
    Delete(usize, usize),
    Token(usize, usize),
    Truncate(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Edit::Flip(i, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Edit::Insert(i, b)),
        (any::<usize>(), 1usize..16).prop_map(|(i, n)| Edit::Delete(i, n)),
        (any::<usize>(), 0..NASTY.len()).prop_map(|(i, k)| Edit::Token(i, k)),
        Just(Edit::Truncate(0)).prop_flat_map(|_| any::<usize>().prop_map(Edit::Truncate)),
    ]
}

/// Applies the edits to a copy of `seed`. `Token` replaces the whitespace-delimited token
/// around the position with a nasty one.
fn mutate(seed: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for e in edits {
        let n = b.len().max(1);
        match *e {
            Edit::Flip(i, x) => {
                if !b.is_empty() {
                    let i = i % b.len();
                    b[i] ^= x | 1;
                }
            }
            Edit::Insert(i, x) => b.insert(i % (b.len() + 1), x),
            Edit::Delete(i, k) => {
                let i = i % n;
                let j = (i + k).min(b.len());
                if i < j {
                    b.drain(i..j);
                }
            }
            Edit::Token(i, k) => {
                let i = i % n;
                let is_sep = |c: u8| c.is_ascii_whitespace() || b",:[]{}".contains(&c);
                let start = b[..i.min(b.len())]
                    .iter()
                    .rposition(|&c| is_sep(c))
                    .map_or(0, |p| p + 1);
                let end = b[start..]
                    .iter()
                    .position(|&c| is_sep(c))
                    .map_or(b.len(), |p| start + p);
                b.splice(start..end.max(start), NASTY[k].bytes());
            }
            Edit::Truncate(i) => b.truncate(i % n),
        }
    }
    b
}

/// A mutated seed (most cases) or arbitrary bytes.
fn input(seed: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        4 => proptest::collection::vec(edit(), 1..8).prop_map(move |e| mutate(&seed, &e)),
        1 => proptest::collection::vec(any::<u8>(), 0..512),
    ]
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Writes the bytes to a temporary file and hands its path to `read` (for the path-based JSON
/// readers).
fn via_file<T>(b: &[u8], name: &str, read: impl Fn(std::path::PathBuf) -> cobev_data::Result<T>) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(name);
    std::fs::write(&p, b).unwrap();
    let _ = read(p);
}

#[test]
fn kitti_labels_never_panic() {
    fuzz("kitti_labels", input(LABELS.as_bytes().to_vec()), |b| {
        let _ = kitti::parse_labels(&text(&b), Path::new("l.txt"));
    });
}

#[test]
fn kitti_calib_never_panics() {
    fuzz("kitti_calib", input(CALIB.as_bytes().to_vec()), |b| {
        let _ = kitti::parse_calib(&text(&b), Path::new("c.txt"));
    });
}

#[test]
fn rope3d_denorm_and_extrinsics_never_panic() {
    let inputs = (
        input(DENORM.as_bytes().to_vec()),
        input(EXTRINSICS.as_bytes().to_vec()),
    );
    fuzz("rope3d_denorm_extrinsics", inputs, |(d, e)| {
        let _ = rope3d::parse_denorm(&text(&d), Path::new("d.txt"));
        let _ = rope3d::parse_extrinsics(&text(&e), Path::new("e.yaml"));
    });
}

#[test]
fn pcd_ascii_never_panics() {
    fuzz("pcd_ascii", input(pcd_seed("ascii")), |b| {
        let _ = pcd::parse_pcd(&b, "a.pcd");
    });
}

#[test]
fn pcd_binary_never_panics() {
    fuzz("pcd_binary", input(pcd_seed("binary")), |b| {
        let _ = pcd::parse_pcd(&b, "b.pcd");
    });
}

#[test]
fn pcd_binary_compressed_never_panics() {
    fuzz(
        "pcd_binary_compressed",
        input(pcd_seed("binary_compressed")),
        |b| {
            let _ = pcd::parse_pcd(&b, "c.pcd");
        },
    );
}

#[test]
fn dair_json_files_never_panic() {
    let inputs = (
        input(INTRINSIC.as_bytes().to_vec()),
        input(EXTRINSIC.as_bytes().to_vec()),
        input(OBJECTS.as_bytes().to_vec()),
        input(DATA_INFO.as_bytes().to_vec()),
        input(SPLITS.as_bytes().to_vec()),
    );
    fuzz("dair_json", inputs, |(k, x, o, i, s)| {
        via_file(&k, "k.json", dair::read_intrinsic);
        via_file(&x, "x.json", dair::read_extrinsic);
        via_file(&o, "o.json", dair::read_objects);
        via_file(&i, "data_info.json", dair::read_data_info);
        via_file(&s, "s.json", dair::read_splits);
    });
}

#[test]
fn id_lists_never_panic() {
    fuzz(
        "id_lists",
        input(b"000000\n000001\n\n000002\n".to_vec()),
        |b| {
            via_file(&b, "val.txt", rope3d::read_tokens);
        },
    );
}

/// The seeds themselves are valid (so the mutations start from inputs that parse).
#[test]
fn seeds_parse() {
    kitti::parse_labels(LABELS, Path::new("l.txt")).unwrap();
    kitti::parse_calib(CALIB, Path::new("c.txt")).unwrap();
    rope3d::parse_denorm(DENORM, Path::new("d.txt")).unwrap();
    rope3d::parse_extrinsics(EXTRINSICS, Path::new("e.yaml")).unwrap();
    for d in ["ascii", "binary", "binary_compressed"] {
        assert_eq!(
            pcd::parse_pcd(&pcd_seed(d), "s.pcd").unwrap().len(),
            3,
            "{d}"
        );
    }
    let dir = tempfile::tempdir().unwrap();
    for (name, t) in [
        ("k.json", INTRINSIC),
        ("x.json", EXTRINSIC),
        ("o.json", OBJECTS),
        ("i.json", DATA_INFO),
        ("s.json", SPLITS),
    ] {
        std::fs::write(dir.path().join(name), t).unwrap();
    }
    dair::read_intrinsic(dir.path().join("k.json")).unwrap();
    dair::read_extrinsic(dir.path().join("x.json")).unwrap();
    dair::read_objects(dir.path().join("o.json")).unwrap();
    dair::read_data_info(dir.path().join("i.json")).unwrap();
    dair::read_splits(dir.path().join("s.json")).unwrap();
}

/// Deeply nested documents (a classic stack overflow in recursive parsers) are errors.
#[test]
fn deep_nesting_is_an_error_not_a_stack_overflow() {
    let deep = "[".repeat(100_000);
    assert!(rope3d::parse_extrinsics(&deep, Path::new("e.yaml")).is_err());
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("o.json");
    std::fs::write(&p, &deep).unwrap();
    assert!(dair::read_objects(&p).is_err());
}
