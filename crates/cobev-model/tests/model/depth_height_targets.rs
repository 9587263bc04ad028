//! The dense depth/height supervision's targets agree with the lifting geometry: a labelled
//! point of a synthetic frame, given to the batch as its only depth point, under a random ida
//! (resize, crop, flip, rotation) and bda (rotation, scale, flip), gets its target in exactly
//! one feature cell — the one whose frustum ray is nearest the point's augmented pixel — and
//! lifting that cell's ray at the target bins lands on the bda-moved point, within what the
//! discretisation allows (ray spacing and half a bin). Also: `cobev synth --depth` maps load
//! as depth points that project back onto their pixels, and `auto` falls back to LiDAR.

use candle_core::Device;
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::classes::ClassMap;
use cobev_data::dataset::Source;
use cobev_data::formats::dair::DairDataset;
use cobev_data::frames::transform_point;
use cobev_data::sample::{DepthSource, Sample, SampleOptions};
use cobev_model::batch::{Batch, SampleAugmentation};
use cobev_model::config::DetectorConfig;
use cobev_model::lifting::depth_height_supervision::NO_TARGET;
use cobev_model::lifting::frustum::Frustum;
use cobev_model::lifting::lifting_geometry::LiftingTransform;
use cobev_synth::config::SynthConfig;
use nalgebra::Vector2;

fn cpu_config() -> DetectorConfig {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/cpu_r18.json");
    DetectorConfig::from_json_file(p).unwrap()
}

fn synth(dir: &std::path::Path, lidar: bool, depth: bool) -> DairDataset {
    let cfg = SynthConfig {
        intersections: 2,
        frames_per_intersection: 1,
        image_scale: 0.5,
        heterologous_every: 0,
        val_every: 0,
        lidar,
        depth,
        ..SynthConfig::default()
    };
    cobev_synth::dataset::generate(&cfg, dir).unwrap();
    DairDataset::open(dir).unwrap()
}

fn opts(depth: DepthSource) -> SampleOptions {
    SampleOptions {
        depth_source: depth,
        ..SampleOptions::with_map(ClassMap::preset("dair-train").unwrap())
    }
}

#[test]
fn each_point_targets_its_nearest_ray_and_lifts_back_onto_itself() {
    let cfg = cpu_config();
    assert!(cfg.loss.depth_weight > 0.0 && cfg.loss.height_weight > 0.0);
    let frustum = Frustum::new(&cfg.frustum, cfg.convention).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let ds = synth(dir.path(), false, false);
    let o = opts(DepthSource::None);
    let src = Source::Dair(ds.clone());
    let [fh, fw] = cfg.frustum.final_dim;
    let (gh, gw) = (frustum.feat_h(), frustum.feat_w());
    let mut checked = (0, 0);
    for (k, id) in ds.ids().enumerate() {
        let base: Sample = src.load(id, &o).unwrap();
        let test =
            IdaParams::test_time(base.image.dimensions(), [fh as u32, fw as u32], [0.0, 0.0]);
        let ida = IdaParams {
            resize: test.resize * 1.07,
            resize_dims: [
                (base.image.width() as f64 * test.resize * 1.07) as u32,
                (base.image.height() as f64 * test.resize * 1.07) as u32,
            ],
            crop: {
                let [x0, y0, _, _] = test.crop;
                let (x0, y0) = (x0 + 5, y0 + 4);
                [x0, y0, x0 + fw as i32, y0 + fh as i32]
            },
            flip: k % 2 == 0,
            rotate_deg: -2.5,
        };
        let bda = BdaParams {
            rotate_deg: 8.0,
            scale: 0.97,
            flip_dx: false,
            flip_dy: k % 2 == 1,
        };
        let aug = SampleAugmentation { ida, bda };
        let e2c = base.calib.ego2cam();
        for obj in base.objects.iter().filter_map(|o| o.ego_box) {
            for p in [obj.center, obj.bottom_center()] {
                let mut s = base.clone();
                s.depth_points = Some(vec![[p.x as f32, p.y as f32, p.z as f32]]);
                let batch =
                    Batch::from_samples(&[s], &[aug], &o.classes, &cfg, &Device::Cpu).unwrap();
                let t = batch
                    .lift_targets
                    .as_ref()
                    .expect("targets with a depth point");
                let with: Vec<usize> = (0..gh * gw)
                    .filter(|&i| t.depth_bins[i] != NO_TARGET || t.height_bins[i] != NO_TARGET)
                    .collect();
                let pc = transform_point(&e2c, &p);
                let px = base.calib.project(&pc);
                let aug_px = px.map(|q| ida.apply_pixel(&Vector2::new(q.x, q.y)));
                let inside = aug_px.is_some_and(|a| {
                    a.x >= -0.5 && a.x < fw as f64 - 0.5 && a.y >= -0.5 && a.y < fh as f64 - 0.5
                });
                if !inside {
                    assert!(
                        with.is_empty(),
                        "{id}: a point outside the input got a target"
                    );
                    continue;
                }
                let a = aug_px.unwrap();
                assert_eq!(
                    with.len(),
                    1,
                    "{id}: one point, {} cells (camera {pc:?}, pixel {a:?}, height {})",
                    with.len(),
                    base.calib.ground().signed_distance(&pc)
                );
                let cell = with[0];
                let (row, col) = (cell / gw, cell % gw);
                // The nearest ray, found independently.
                let near = |grid: &[f64], x: f64| {
                    (0..grid.len())
                        .min_by(|&i, &j| (grid[i] - x).abs().total_cmp(&(grid[j] - x).abs()))
                        .unwrap()
                };
                assert_eq!(
                    (row, col),
                    (near(&frustum.v, a.y), near(&frustum.u, a.x)),
                    "{id}"
                );
                let tf = LiftingTransform::new(&batch.cameras[0], cfg.convention);
                let want = transform_point(&bda.matrix(), &p);
                let (u, v) = (frustum.u[col], frustum.v[row]);
                // The ray's offset: up to half the grid spacing in pixels, at the point's depth.
                let spacing = (frustum.u[1] - frustum.u[0]).max(frustum.v[1] - frustum.v[0]);
                let f = base.calib.fx().min(base.calib.fy()) * ida.resize;
                let ray_tol = 0.75 * spacing * pc.z / f * bda.scale;
                let db = t.depth_bins[cell];
                if db != NO_TARGET {
                    let d = frustum.depth[db as usize];
                    assert!((d - pc.z).abs() <= 0.5 * cfg.frustum.depth.step + 1e-9);
                    let got = tf.depth_point(u, v, d);
                    let tol = ray_tol + 0.5 * cfg.frustum.depth.step * 1.2;
                    assert!((got - want).norm() < tol, "{id}: depth {got:?} vs {want:?}");
                    checked.0 += 1;
                }
                let hb = t.height_bins[cell];
                let h = base.calib.ground().signed_distance(&pc);
                let hr = (cfg.frustum.height.min, cfg.frustum.height.max);
                let want_bin = cobev_model::lifting::depth_height_supervision::nearest_bin(
                    &frustum.height,
                    h,
                    hr,
                );
                assert_eq!(
                    hb,
                    want_bin.map_or(NO_TARGET, |b| b as i32),
                    "{id}: height {h}"
                );
                if hb != NO_TARGET {
                    let hv = frustum.height[hb as usize];
                    let got = tf.height_point(u, v, hv);
                    if got.x.is_finite() {
                        // The ray lifted at the bin lands at the bin's height, moved by the bda.
                        assert!((got.z - bda.scale * hv).abs() < 1e-6, "{id}: {got:?}");
                        checked.1 += 1;
                    }
                }
            }
        }
    }
    println!(
        "checked {} depth and {} height targets",
        checked.0, checked.1
    );
    assert!(checked.0 >= 20 && checked.1 >= 10, "{checked:?}");
}

#[test]
fn depth_maps_load_as_points_on_their_pixels_and_auto_falls_back_to_lidar() {
    let dir = tempfile::tempdir().unwrap();
    let ds = synth(dir.path(), true, true);
    let src = Source::Dair(ds.clone());
    let id = ds.ids().next().unwrap().to_string();
    let s = src.load(&id, &opts(DepthSource::DepthMap)).unwrap();
    let pts = s.depth_points.as_ref().unwrap();
    let map =
        cobev_data::formats::depth_map::read_depth_png(dir.path().join(format!("depth/{id}.png")))
            .unwrap();
    assert_eq!(pts.len(), map.valid());
    assert!(
        pts.len() > (map.width * map.height / 3) as usize,
        "mostly ground and objects"
    );
    let e2c = s.calib.ego2cam();
    for p in pts.iter().step_by(997) {
        let pc = transform_point(
            &e2c,
            &cobev_data::frames::Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64),
        );
        let q = s.calib.project(&pc).unwrap();
        let (x, y) = ((q.x - 0.5).round() as u32, (q.y - 0.5).round() as u32);
        assert!((q.x - 0.5 - x as f64).abs() < 1e-2 && (q.y - 0.5 - y as f64).abs() < 1e-2);
        assert!((map.at(x, y).unwrap() as f64 - pc.z).abs() < 1e-3 * pc.z.max(1.0));
    }
    // Auto prefers the depth map; without one it reads the LiDAR cloud.
    let auto = src.load(&id, &opts(DepthSource::Auto)).unwrap();
    assert_eq!(auto.depth_points.as_ref().unwrap().len(), pts.len());
    std::fs::remove_file(dir.path().join(format!("depth/{id}.png"))).unwrap();
    let lidar = src.load(&id, &opts(DepthSource::Auto)).unwrap();
    let cloud =
        cobev_data::formats::pcd::read_points(dir.path().join(format!("velodyne/{id}.pcd")))
            .unwrap();
    assert_eq!(lidar.depth_points.unwrap().len(), cloud.len());
    let e = src
        .load(&id, &opts(DepthSource::DepthMap))
        .unwrap_err()
        .to_string();
    assert!(e.contains(&format!("{id}.png")), "{e}");
}
