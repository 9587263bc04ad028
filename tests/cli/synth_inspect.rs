//! `cobev synth`, `cobev inspect` and their PNGs, through the real binary.

use std::path::Path;
use std::process::Command;

fn cobev(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_cobev"))
        .args(args)
        .output()
        .expect("run cobev");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "cobev {args:?} failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

fn decodes(p: &Path) -> (u32, u32) {
    image::open(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .to_rgb8()
        .dimensions()
}

#[test]
fn synth_then_inspect_a_frame() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let d = data.to_str().unwrap();
    let text = cobev(&[
        "synth",
        "--out",
        d,
        "--intersections",
        "3",
        "--frames-per-intersection",
        "2",
        "--image-scale",
        "0.5",
        "--seed",
        "4",
    ]);
    assert!(text.contains("6 frames"), "{text}");
    for f in [
        "data_info.json",
        "single-infrastructure-split-data.json",
        "image/000005.jpg",
    ] {
        assert!(data.join(f).is_file(), "{f} missing");
    }
    let png = dir.path().join("x/frame.png");
    let text = cobev(&["inspect", d, "000003", "--out", png.to_str().unwrap()]);
    assert!(text.contains("camera height"), "{text}");
    assert!(text.contains("objects"), "{text}");
    let (w, h) = decodes(&png);
    assert!(h >= 480 && w > h, "{w}x{h}");
    // Without an id, the first frame; a bad id is an error naming it.
    cobev(&[
        "inspect",
        d,
        "--out",
        dir.path().join("first.png").to_str().unwrap(),
    ]);
    let bad = Command::new(env!("CARGO_BIN_EXE_cobev"))
        .args(["inspect", d, "999999"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("999999"));
}

#[test]
fn inspect_the_real_rope3d_demo_frame() {
    let root = cobev_testkit::fixtures::fixture_path("real/rope3d-demo");
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("rope3d.png");
    let text = cobev(&[
        "inspect",
        root.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    // datasets.md §2.1: 7.004 m high, 12.26° down, HFOV 38.3°, 44 3D boxes + 4 2D-only rows.
    for want in [
        "7.004 m",
        "12.26°",
        "H 38.32°",
        "44 with 3D boxes, 4 2D-only",
        "car                15",
    ] {
        assert!(text.contains(want), "`{want}` not in\n{text}");
    }
    assert_eq!(decodes(&png).1, 1080);
}

#[test]
fn inspect_a_kitti_export_of_the_synthetic_set() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let d = data.to_str().unwrap();
    cobev(&[
        "synth",
        "--out",
        d,
        "--intersections",
        "1",
        "--frames-per-intersection",
        "1",
    ]);
    let ds = cobev_data::formats::dair::DairDataset::open(&data).unwrap();
    let kitti = dir.path().join("kitti");
    let conv = cobev_data::formats::dair::KittiConversion {
        ry: cobev_data::formats::dair::RyConvention::Geometric,
        ..Default::default()
    };
    cobev_data::formats::kitti_layout::export_dair_frame(&ds, "000000", &kitti, &conv, false)
        .unwrap();
    let native = cobev(&[
        "inspect",
        d,
        "000000",
        "--out",
        dir.path().join("a.png").to_str().unwrap(),
    ]);
    let export = cobev(&[
        "inspect",
        kitti.to_str().unwrap(),
        "000000",
        "--format",
        "kitti",
        "--out",
        dir.path().join("b.png").to_str().unwrap(),
    ]);
    // Same camera either way (the export's classes are merged, so only the calibration lines
    // are compared).
    let calib_lines = |t: &str| -> Vec<String> {
        t.lines()
            .filter(|l| {
                [
                    "image",
                    "focal",
                    "principal",
                    "field",
                    "camera height",
                    "pitch",
                ]
                .iter()
                .any(|k| l.trim_start().starts_with(k))
            })
            .map(String::from)
            .collect()
    };
    assert_eq!(
        calib_lines(&native),
        calib_lines(&export),
        "{native}\n{export}"
    );
    assert_eq!(
        decodes(&dir.path().join("b.png")),
        decodes(&dir.path().join("a.png"))
    );
}
