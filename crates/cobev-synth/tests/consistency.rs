//! The synthetic set read back through cobev-data's DAIR-V2X-I reader agrees with what was
//! rendered: labels project onto their objects, occlusion/truncation states match the id
//! buffer, splits keep held-out intersections apart, and generation is deterministic.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use cobev_data::formats::dair::{read_splits, DairDataset};
use cobev_data::formats::image_io::read_rgb;
use cobev_data::frames::{image_extent, transform_point, EgoBox, Vec3};
use cobev_data::sample::LabelSource;
use cobev_synth::camera::CameraRig;
use cobev_synth::labels::{label_frame, occluded_state};
use cobev_synth::objects::{ObjectClass, SceneObject};
use cobev_synth::render::{render_background, render_frame, NO_OBJECT};
use cobev_synth::road::RoadLayout;
use cobev_synth::scene::{Lighting, Scene};
use cobev_synth::{generate, generate_frame, intersections, SynthConfig, SPLIT_FILE};
use rand::SeedableRng;

fn small(seed: u64) -> SynthConfig {
    SynthConfig {
        seed,
        intersections: 3,
        frames_per_intersection: 4,
        ..Default::default()
    }
}

fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

#[test]
fn same_seed_gives_identical_files_and_another_seed_differs() {
    let cfg = SynthConfig {
        intersections: 2,
        frames_per_intersection: 2,
        image_scale: 0.5,
        ..small(7)
    };
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    generate(&cfg, a.path()).unwrap();
    generate(&cfg, b.path()).unwrap();
    generate(
        &SynthConfig {
            seed: 8,
            ..cfg.clone()
        },
        c.path(),
    )
    .unwrap();
    let (fa, fb, fc) = (files(a.path()), files(b.path()), files(c.path()));
    assert!(fa.len() >= 4 * 5 + 3, "{:?}", fa.keys());
    assert_eq!(fa, fb, "same seed, different bytes");
    assert_eq!(fa.keys().collect::<Vec<_>>(), fc.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        let name = k.to_string_lossy();
        if name.starts_with("image/") || name.starts_with("label/") || name.starts_with("calib/") {
            assert_ne!(v, &fc[k], "{name} does not depend on the seed");
        }
    }
}

fn iou(a: [f64; 4], b: [f64; 4]) -> f64 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let area = |r: [f64; 4]| (r[2] - r[0]) * (r[3] - r[1]);
    inter / (area(a) + area(b) - inter)
}

fn l1(a: [u8; 3], b: [u8; 3]) -> i32 {
    (0..3).map(|k| (a[k] as i32 - b[k] as i32).abs()).sum()
}

#[test]
fn labels_read_back_coincide_with_the_rendered_objects() {
    let cfg = small(3);
    let dir = tempfile::tempdir().unwrap();
    let summary = generate(&cfg, dir.path()).unwrap();
    let ds = DairDataset::open(dir.path()).unwrap();
    assert_eq!(ds.len(), 12);
    let inters = intersections(&cfg);
    let (mut ious, mut centre_checked, mut labels_seen) = (Vec::new(), 0, 0);
    for (n, id) in ds
        .ids()
        .map(str::to_string)
        .collect::<Vec<_>>()
        .iter()
        .enumerate()
    {
        let (i, j) = (
            n / cfg.frames_per_intersection,
            n % cfg.frames_per_intersection,
        );
        let calib = ds.calib(id).unwrap();
        let image = read_rgb(ds.image_path(id).unwrap()).unwrap();
        assert_eq!(image.dimensions(), calib.image_size);
        let objs = ds.objects(id, LabelSource::Camera).unwrap();
        assert_eq!(objs, ds.objects(id, LabelSource::VirtualLidar).unwrap());
        // KITTI conversion of the labels works too (that is how they are evaluated).
        assert_eq!(
            ds.kitti_labels(id, &Default::default()).unwrap().len(),
            objs.len()
        );
        let frame = generate_frame(&cfg, i, j).unwrap();
        assert_eq!(&frame.id, id);
        let inter = &inters[i];
        let empty = Scene::new(
            inter.road.clone(),
            inter.lighting.clone(),
            vec![],
            inter.texture_seed,
        );
        let bg = render_background(&empty, &calib);
        let ground_only = render_frame(&bg, &empty, &calib, 0).image;
        let e2c = calib.ego2cam();
        for o in &objs {
            labels_seen += 1;
            let k = o.extra["synth_object_id"].as_u64().unwrap() as usize;
            let truth = &frame.scene.objects[k];
            // The stored box is the rendered object's enclosing box, to the last bit.
            assert_eq!(o.ego_box(), truth.ebox, "{id} object {k}");
            assert_eq!(o.kind, truth.class.dair_name());
            // 2D box = the label box's projected extent clipped to the image.
            let corners = o.ego_box().corners().map(|c| transform_point(&e2c, &c));
            let ext = image_extent(&calib.k, &corners, calib.image_size).unwrap();
            assert!((0..4).all(|q| (ext.clipped[q] - o.bbox[q]).abs() < 1e-9));
            if o.occluded_state != 0 || o.truncated_state != 0 {
                continue;
            }
            let pix = frame.rendered.pixel_bbox(k).unwrap();
            if pix[3] - pix[1] >= 12.0 {
                let v = iou(ext.clipped, pix);
                assert!(
                    v > 0.6,
                    "{id} object {k} ({}): IoU {v:.3}, label {:?} pixels {pix:?}",
                    o.kind,
                    ext.clipped
                );
                ious.push(v);
            }
            // The projected box centre shows the object, not the ground.
            let c = calib.project_ego(&o.location).unwrap();
            let (cx, cy) = (c.x as u32, c.y as u32);
            assert_eq!(
                frame.rendered.id_at(cx, cy),
                k as u32,
                "{id} object {k}: centre pixel"
            );
            let rendered = frame.rendered.image.get_pixel(cx, cy).0;
            let ground = ground_only.get_pixel(cx, cy).0;
            let jpeg = image.get_pixel(cx, cy).0;
            if l1(rendered, ground) > 60 {
                assert!(
                    l1(jpeg, rendered) < l1(jpeg, ground),
                    "{id} object {k}: {jpeg:?} {rendered:?} {ground:?}"
                );
                centre_checked += 1;
            }
        }
    }
    ious.sort_by(|a, b| a.total_cmp(b));
    let mean = ious.iter().sum::<f64>() / ious.len() as f64;
    eprintln!(
        "{} labels ({} per class {:?}); IoU label extent vs rendered pixels over {} clear objects: mean {mean:.3}, min {:.3}, median {:.3}; {centre_checked} centre colours checked",
        labels_seen,
        summary.labelled_objects,
        summary.per_class,
        ious.len(),
        ious[0],
        ious[ious.len() / 2]
    );
    assert_eq!(labels_seen, summary.labelled_objects);
    assert!(ious.len() >= 30, "{}", ious.len());
    assert!(mean > 0.85, "mean IoU {mean}");
    assert!(centre_checked >= 20, "{centre_checked}");
}

#[test]
fn occlusion_and_truncation_states_agree_with_the_id_buffer() {
    let cfg = small(5);
    let mut seen_states = BTreeSet::new();
    for i in 0..cfg.intersections {
        for j in 0..2 {
            let f = generate_frame(&cfg, i, j).unwrap();
            let (w, h) = f.calib.image_size;
            for l in &f.labels {
                let k = l.object;
                let from_buffer = f.rendered.ids.iter().filter(|&&v| v == k as u32).count() as u32;
                assert_eq!(from_buffer, l.visible_pixels);
                assert!(l.projected_pixels >= l.visible_pixels && l.visible_pixels >= 1);
                assert_eq!(
                    l.dair.occluded_state,
                    occluded_state(1.0 - l.visible_pixels as f64 / l.projected_pixels as f64)
                );
                // Untruncated ⇔ every corner projects inside the image.
                let inside = l.dair.ebox_corners_inside(&f.calib, w, h);
                assert_eq!(l.dair.truncated_state == 0, inside, "{} object {k}", f.id);
                seen_states.insert((l.dair.occluded_state, l.dair.truncated_state));
            }
            // Objects not labelled are invisible.
            let labelled: BTreeSet<usize> = f.labels.iter().map(|l| l.object).collect();
            for k in 0..f.scene.objects.len() {
                if !labelled.contains(&k) {
                    assert_eq!(f.rendered.visible_pixels[k], 0, "{} object {k}", f.id);
                }
            }
            assert!(f
                .rendered
                .ids
                .iter()
                .all(|&v| v == NO_OBJECT || (v as usize) < f.scene.objects.len()));
        }
    }
    let occl: BTreeSet<i32> = seen_states.iter().map(|s| s.0).collect();
    let trunc: BTreeSet<i32> = seen_states.iter().map(|s| s.1).collect();
    assert_eq!(occl.len(), 3, "{seen_states:?}");
    assert!(trunc.len() >= 2, "{seen_states:?}");
}

/// Corner test used above, kept beside the test that needs it.
trait CornersInside {
    fn ebox_corners_inside(&self, calib: &cobev_data::frames::CameraCalib, w: u32, h: u32) -> bool;
}

impl CornersInside for cobev_data::formats::dair::DairObject {
    fn ebox_corners_inside(&self, calib: &cobev_data::frames::CameraCalib, w: u32, h: u32) -> bool {
        self.ego_box().corners().iter().all(|c| {
            calib
                .project_ego(c)
                .is_some_and(|p| p.x >= 0.0 && p.y >= 0.0 && p.x <= w as f64 && p.y <= h as f64)
        })
    }
}

#[test]
fn an_object_behind_another_is_occluded() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut rig = CameraRig::sample(&mut rng, 0, 1, 1.0);
    rig.height = 6.0;
    rig.pitch_deg = 12.0;
    rig.yaw_deg = 0.0;
    rig.roll_deg = 0.0;
    rig.position_xy = (0.0, 0.0);
    let calib = rig.calib();
    let road = RoadLayout::sample(&mut rng);
    let car = |x: f64, y: f64, class: ObjectClass, l: f64, h: f64| EgoBox {
        center: Vec3::new(x, y, h / 2.0),
        l,
        w: if class == ObjectClass::Bus { 2.5 } else { 1.8 },
        h,
        yaw: 0.0,
    };
    // A bus 16 m ahead, a car 28 m ahead half behind it, and a lone car off to the side.
    let hidden = car(28.0, 1.6, ObjectClass::Car, 4.5, 1.5);
    let bus = car(16.0, 0.0, ObjectClass::Bus, 11.0, 3.2);
    let lone = car(30.0, -5.0, ObjectClass::Car, 4.5, 1.5);
    let objects = vec![
        SceneObject::new(&mut rng, ObjectClass::Car, hidden),
        SceneObject::new(&mut rng, ObjectClass::Bus, bus),
        SceneObject::new(&mut rng, ObjectClass::Car, lone),
    ];
    let scene = Scene::new(road, Lighting::sample(&mut rng), objects, 3);
    let bg = render_background(&scene, &calib);
    let r = render_frame(&bg, &scene, &calib, 0);
    let labels = label_frame(&scene, &calib, &r, 1);
    let state = |k: usize| {
        labels
            .iter()
            .find(|l| l.object == k)
            .map(|l| (l.dair.occluded_state, l.occlusion))
    };
    let (hidden_state, hidden_frac) = state(0).expect("the hidden car still shows a little");
    assert!(hidden_state > 0, "occlusion {hidden_frac}");
    assert!(hidden_frac > 0.2, "{hidden_frac}");
    assert_eq!(state(1).unwrap().0, 0, "the bus in front is not occluded");
    assert_eq!(state(2).unwrap().0, 0, "the lone car is not occluded");
    // Moving the bus out of the way un-occludes the car.
    let mut scene2 = scene.clone();
    scene2.objects[1]
        .parts
        .iter_mut()
        .for_each(|p| p.ebox.center.y += 30.0);
    let scene2 = Scene::new(scene2.road, scene2.lighting, scene2.objects, 3);
    let r2 = render_frame(&bg, &scene2, &calib, 0);
    assert_eq!(r2.occlusion(0), 0.0);
    assert_eq!(r2.visible_pixels[0], r2.projected_pixels[0]);
    assert!(r2.visible_pixels[0] > r.visible_pixels[0]);
}

#[test]
fn split_keeps_heterologous_intersections_apart() {
    let cfg = SynthConfig {
        intersections: 6,
        frames_per_intersection: 2,
        image_scale: 0.25,
        val_every: 2,
        ..small(11)
    };
    let dir = tempfile::tempdir().unwrap();
    generate(&cfg, dir.path()).unwrap();
    let ds = DairDataset::open(dir.path()).unwrap();
    let splits = read_splits(dir.path().join(SPLIT_FILE)).unwrap();
    let names: Vec<&str> = splits.names().collect();
    assert_eq!(names, vec!["train", "val", "heterologous"]);
    let inter_of = |id: &String| id.parse::<usize>().unwrap() / cfg.frames_per_intersection;
    let mut all = BTreeSet::new();
    let mut by_split: BTreeMap<&str, BTreeSet<usize>> = BTreeMap::new();
    for name in &names {
        for id in ds.split(dir.path().join(SPLIT_FILE), name).unwrap() {
            by_split.entry(name).or_default().insert(inter_of(&id));
            assert!(all.insert(id.clone()), "{id} in two splits");
        }
    }
    assert_eq!(all.len(), ds.len(), "every frame is in exactly one split");
    let homologous: BTreeSet<usize> = by_split["train"].union(&by_split["val"]).copied().collect();
    assert!(homologous.is_disjoint(&by_split["heterologous"]));
    assert_eq!(by_split["heterologous"], BTreeSet::from([2, 5]));
    // Held-out cameras are different cameras: no train camera has their height, pitch or focal.
    let inters = intersections(&cfg);
    for &h in &by_split["heterologous"] {
        for &t in &by_split["train"] {
            let (a, b) = (&inters[h].camera, &inters[t].camera);
            assert!((a.height - b.height).abs() > 1e-6 && (a.pitch_deg - b.pitch_deg).abs() > 1e-6);
            assert!((a.fx() - b.fx()).abs() > 1e-6);
        }
    }
}

#[test]
fn lidar_clouds_read_back_and_lie_on_the_scene() {
    let cfg = SynthConfig {
        intersections: 1,
        frames_per_intersection: 1,
        image_scale: 0.25,
        lidar: true,
        ..small(2)
    };
    let dir = tempfile::tempdir().unwrap();
    let summary = generate(&cfg, dir.path()).unwrap();
    let ds = DairDataset::open(dir.path()).unwrap();
    let pts = cobev_data::formats::pcd::read_points(ds.pointcloud_path("000000").unwrap()).unwrap();
    assert_eq!(pts.len(), summary.lidar_points);
    let frame = generate_frame(&cfg, 0, 0).unwrap();
    assert_eq!(
        frame.points.as_deref(),
        Some(pts.as_slice()),
        "bit-exact round trip"
    );
    let mut on_objects = 0;
    for p in &pts {
        let q = Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        // Within 5 cm (noise is 1 cm) of the ground or of the surface of some object part.
        let near_part = frame
            .scene
            .objects
            .iter()
            .flat_map(|o| &o.parts)
            .any(|part| {
                let b = &part.ebox;
                let local = cobev_data::frames::rot_z(-b.yaw) * (q - b.center);
                local.x.abs() <= b.l / 2.0 + 0.05
                    && local.y.abs() <= b.w / 2.0 + 0.05
                    && local.z.abs() <= b.h / 2.0 + 0.05
            });
        if near_part {
            on_objects += 1;
        } else {
            assert!(
                q.z.abs() < 0.05,
                "point {q} is neither on the ground nor on an object"
            );
        }
    }
    assert!(on_objects > 500, "{on_objects} of {}", pts.len());
}
