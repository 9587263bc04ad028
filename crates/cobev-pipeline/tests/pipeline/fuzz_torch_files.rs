//! Fuzzing `cobev import`'s reader and mapping: the PyTorch files of `tests/fixtures/import`
//! with bytes flipped and cut, and with their pickle mutated (bytes, op-codes, the integers
//! that are shapes, strides and offsets) and zipped again with valid CRCs, so the unpickler,
//! the tensor gathering and the config derivation see the damage. Every case must return `Ok`
//! or `Err`, never panic. The pickle shapes candle's unpickler cannot survive (an overlong
//! LONG1, nesting deep enough to overflow the stack, memo copies that multiply the tree) are
//! also checked one by one. `FUZZ_CASES` / `FUZZ_SECONDS` as in `cobev_testkit::fuzz`.

use std::io::{Read, Write};
use std::path::Path;

use cobev_pipeline::commands::import::reader::TorchFile;
use cobev_pipeline::commands::import::{import, ImportOptions};
use cobev_testkit::fixtures::fixture_path;

use cobev_testkit::fuzz::{Budget, Rng};

/// The entries of a zip archive, in order.
fn unzip(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes)).unwrap();
    (0..z.len())
        .map(|i| {
            let mut f = z.by_index(i).unwrap();
            let mut data = Vec::new();
            f.read_to_end(&mut data).unwrap();
            (f.name().unwrap().to_string(), data)
        })
        .collect()
}

/// A zip archive (stored, as torch.save writes) of `entries`.
fn rezip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        w.start_file(name.as_str(), opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// Positions of the 1-, 2- and 4-byte integer arguments (BININT1 / BININT2 / BININT) of a
/// pickle: the tensors' offsets, sizes, strides, storage sizes, and the hyper-parameters.
fn int_args(pkl: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for i in 0..pkl.len().saturating_sub(1) {
        let n = match pkl[i] {
            b'K' => 1,
            b'M' => 2,
            b'J' => 4,
            _ => continue,
        };
        if i + 1 + n <= pkl.len() {
            out.push((i + 1, n));
        }
    }
    out
}

const NASTY: &[u32] = &[
    0,
    1,
    2,
    3,
    7,
    255,
    65535,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
];

/// One to three mutations of the pickle `pkl`.
fn mutate_pickle(pkl: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut p = pkl.to_vec();
    for _ in 0..1 + rng.below(3) {
        if p.is_empty() {
            break;
        }
        match rng.below(8) {
            0 => {
                let i = rng.below(p.len());
                p[i] ^= 1 << rng.below(8);
            }
            1 => {
                // Another op-code at a random place.
                let ops = b"KMJGXN\x88\x89)}]q(rhjtd\x85\x86\x87QRb\x81aseu.\x8a\x80c";
                let i = rng.below(p.len());
                p[i] = ops[rng.below(ops.len())];
            }
            2 => {
                let cut = rng.below(p.len());
                p.truncate(cut);
            }
            _ => {
                let args = int_args(&p);
                if args.is_empty() {
                    continue;
                }
                let (at, n) = args[rng.below(args.len())];
                let v = NASTY[rng.below(NASTY.len())].to_le_bytes();
                p[at..at + n].copy_from_slice(&v[..n]);
            }
        }
    }
    p
}

/// A mutated copy of a torch file: whole-file damage, or its pickle / a storage changed and
/// the archive zipped again.
fn mutate_file(bytes: &[u8], rng: &mut Rng) -> Vec<u8> {
    match rng.below(6) {
        0 => {
            let mut b = bytes.to_vec();
            for _ in 0..1 + rng.below(4) {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
            b
        }
        1 => bytes[..rng.below(bytes.len())].to_vec(),
        2 => {
            // A storage cut short or emptied.
            let mut e = unzip(bytes);
            let data: Vec<usize> = (0..e.len())
                .filter(|&i| e[i].0.contains("/data/"))
                .collect();
            if let Some(&k) = data.get(rng.below(data.len())) {
                let keep = rng.below(e[k].1.len() + 1);
                e[k].1.truncate(keep);
            }
            rezip(&e)
        }
        _ => {
            let mut e = unzip(bytes);
            let k = e.iter().position(|(n, _)| n.ends_with("data.pkl")).unwrap();
            e[k].1 = mutate_pickle(&e[k].1, rng);
            rezip(&e)
        }
    }
}

#[test]
fn the_reader_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let seeds: Vec<Vec<u8>> = [
        "tensor_layouts.pth",
        "unsupported_dtype.pth",
        "resnet18.pth",
    ]
    .iter()
    .map(|n| std::fs::read(fixture_path(format!("import/{n}"))).unwrap())
    .collect();
    let path = dir.path().join("case.pth");
    let mut rng = Rng(7);
    let (mut ok, mut err) = (0, 0);
    let mut budget = Budget::new("torch_file", 200);
    while budget.more() {
        let seed = &seeds[rng.below(seeds.len())];
        std::fs::write(&path, mutate_file(seed, &mut rng)).unwrap();
        match TorchFile::open(&path) {
            Ok(_) => ok += 1,
            Err(e) => {
                assert!(e.to_string().contains("case.pth"), "{e}");
                err += 1
            }
        }
    }
    budget.report(&format!(" ({ok} read, {err} refused)"));
    assert!(err > 0 && ok > 0, "{ok} read, {err} refused");
}

#[test]
fn import_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let seed = std::fs::read(fixture_path("import/cobev_cfs.ckpt")).unwrap();
    let path = dir.path().join("case.ckpt");
    let mut rng = Rng(8);
    let (mut ok, mut err) = (0, 0);
    let mut budget = Budget::new("import", 30);
    while budget.more() {
        let mut e = unzip(&seed);
        let k = e.iter().position(|(n, _)| n.ends_with("data.pkl")).unwrap();
        // Only the integers: the pickle stays a pickle, the shapes and numbers go wrong.
        let args = int_args(&e[k].1);
        for _ in 0..1 + rng.below(3) {
            let (at, n) = args[rng.below(args.len())];
            let v = NASTY[rng.below(NASTY.len())].to_le_bytes();
            e[k].1[at..at + n].copy_from_slice(&v[..n]);
        }
        std::fs::write(&path, rezip(&e)).unwrap();
        match import(&path, &ImportOptions::default(), &dir.path().join("out")) {
            Ok(_) => ok += 1,
            Err(e) => {
                assert!(e.to_string().contains("case.ckpt"), "{e}");
                err += 1
            }
        }
    }
    budget.report(&format!(" ({ok} imported, {err} refused)"));
    assert!(err > 0);
}

/// A torch.save archive whose pickle is `pkl`.
fn with_pickle(dir: &Path, pkl: Vec<u8>) -> std::path::PathBuf {
    let p = dir.join("bomb.pth");
    std::fs::write(
        &p,
        rezip(&[
            ("bomb/data.pkl".to_string(), pkl),
            ("bomb/byteorder".to_string(), b"little".to_vec()),
        ]),
    )
    .unwrap();
    p
}

#[test]
fn pickles_candle_cannot_survive_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let run = |body: &[u8]| {
        let mut pkl = b"\x80\x02".to_vec();
        pkl.extend_from_slice(body);
        pkl.push(b'.');
        TorchFile::open(&with_pickle(dir.path(), pkl))
            .unwrap_err()
            .to_string()
    };
    // LONG1 of 9 bytes: candle's decoder shifts past 64 bits.
    let e = run(b"\x8a\x09\x01\x02\x03\x04\x05\x06\x07\x08\x09");
    assert!(
        e.contains("bomb.pth") && e.contains("integer of 9 bytes"),
        "{e}"
    );
    // 100 000 nested 1-tuples: dropping the tree would overflow the stack.
    let mut deep = b"N".to_vec();
    deep.extend(std::iter::repeat_n(0x85u8, 100_000));
    let e = run(&deep);
    assert!(e.contains("nested deeper than"), "{e}");
    // x = (x, x) sixty times through the memo: 2^60 objects once cloned.
    let mut bomb = b"N".to_vec();
    for _ in 0..60 {
        bomb.extend_from_slice(b"q\x00h\x00\x86");
    }
    let e = run(&bomb);
    assert!(e.contains("memo copies"), "{e}");
    // Plain malformed pickles: named, with the byte.
    let e = run(b"\x85");
    assert!(e.contains("stack underflow at byte 2"), "{e}");
    let e = run(b"\xff");
    assert!(e.contains("unknown op-code 255"), "{e}");
    // A short `_rebuild_tensor_v2` record (candle would index past it).
    let mut short = b"}X\x01\x00\x00\x00a".to_vec();
    short.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n");
    short.extend_from_slice(b"K\x00\x85R"); // args: a 1-tuple
    short.push(b's');
    let e = run(&short);
    assert!(
        e.contains("`a`") && e.contains("malformed tensor record"),
        "{e}"
    );
}
