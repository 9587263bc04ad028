//! The reference's photometric normalisation (geometry.md §2 item 3): RGB in, B/G/R out, each
//! channel position normalised with mean[i], std[i].

use candle_core::Device;
use cobev_model::config::{ChannelOrder, ImageConfig};
use cobev_model::image::image_norm::{image_tensor, normalize_rgb};

#[test]
fn rgb_becomes_normalised_bgr() {
    let cfg = ImageConfig::default();
    // 2×1 image: pixel 0 = (R 10, G 20, B 30), pixel 1 = (255, 0, 128).
    let rgb = [10u8, 20, 30, 255, 0, 128];
    let out = normalize_rgb(&rgb, 2, 1, &cfg).unwrap();
    let want = [
        (30.0 - 123.675) / 58.395, // channel 0 = blue, with mean/std[0]
        (128.0 - 123.675) / 58.395,
        (20.0 - 116.28) / 57.12,
        (0.0 - 116.28) / 57.12,
        (10.0 - 103.53) / 57.375, // channel 2 = red, with mean/std[2]
        (255.0 - 103.53) / 57.375,
    ];
    for (g, w) in out.iter().zip(want) {
        assert!((*g as f64 - w).abs() < 1e-6, "{g} vs {w}");
    }
    let rgb_cfg = ImageConfig {
        channel_order: ChannelOrder::Rgb,
        ..ImageConfig::default()
    };
    let o2 = normalize_rgb(&rgb, 2, 1, &rgb_cfg).unwrap();
    assert!((o2[0] as f64 - (10.0 - 123.675) / 58.395).abs() < 1e-6);
    let t = image_tensor(&rgb, 2, 1, &cfg, &Device::Cpu).unwrap();
    assert_eq!(t.dims(), &[3, 1, 2]);
    assert!(normalize_rgb(&rgb, 3, 1, &cfg).is_err());
    let bad = ImageConfig {
        std: [0.0, 1.0, 1.0],
        ..ImageConfig::default()
    };
    assert!(normalize_rgb(&rgb, 2, 1, &bad).is_err());
}
