//! The camera renderer: a z-buffer rasteriser of cuboids over a ray-traced ground.
//!
//! * **Ground and sky** (per intersection, shared by its frames since the camera is fixed): each
//!   pixel's ray is intersected with z = 0 at 2×2 sub-pixel positions and textured with the road
//!   ([`crate::scene::ground_albedo`]); rays above the horizon get the sky. Aerial perspective
//!   fades distant ground into the horizon colour.
//! * **Objects** (per frame): every part is rasterised over the pixels of its projected extent
//!   ([`cobev_data::frames::image_extent`]); the pixel's centre ray is tested against the exact
//!   cuboid and kept if it is nearer than the depth buffer. Faces are Lambert-shaded with the
//!   intersection's sun; window bands are painted on vertical faces.
//! * **Shadows**: each part's shadow on the ground (the convex hull of its corners projected
//!   along the sun direction) darkens the ground pixels inside it to ambient light.
//!
//! Besides the image, the renderer returns an object-id buffer, the depth buffer, and per object
//! the number of pixels its parts cover ignoring other objects (`projected_pixels`) and the number
//! it wins in the depth test (`visible_pixels`): occlusion labels are computed from these.

use cobev_data::frames::{image_extent, transform_point, translation_part, CameraCalib, Vec3};
use image::{Rgb, RgbImage};
use nalgebra::Matrix3;
use rayon::prelude::*;

use crate::scene::{ground_albedo, hash01, mix, Scene};

/// Id-buffer value of pixels showing no object.
pub const NO_OBJECT: u32 = u32::MAX;

/// Global brightness applied to all lit colours.
const EXPOSURE: f32 = 1.15;

/// Camera ray directions in the ego frame, scaled so that camera-frame z = 1 (the ray
/// parameter is then the camera depth).
pub struct Rays {
    r: Matrix3<f64>,
    kinv: Matrix3<f64>,
    pub origin: Vec3,
}

impl Rays {
    pub fn new(calib: &CameraCalib) -> Self {
        // K of a pinhole camera is upper triangular with fx, fy > 0: always invertible.
        let kinv = calib.k.try_inverse().unwrap_or_else(Matrix3::identity);
        Rays {
            r: calib.cam2ego.fixed_view::<3, 3>(0, 0).into_owned(),
            kinv,
            origin: translation_part(&calib.cam2ego),
        }
    }

    /// Direction through image point (u, v) (pixel-corner coordinates).
    pub fn dir(&self, u: f64, v: f64) -> Vec3 {
        self.r * (self.kinv * Vec3::new(u, v, 1.0))
    }
}

/// The object-free view of an intersection's camera.
pub struct Background {
    pub width: u32,
    pub height: u32,
    /// Final colour per pixel (ground after aerial perspective, or sky).
    color: Vec<[f32; 3]>,
    /// Aerial-perspective blend factor per pixel (0 for sky pixels, which are final).
    haze: Vec<f32>,
    /// Ground point under the pixel centre, if the ray reaches the ground.
    ground: Vec<Option<Vec3>>,
}

/// Colour, haze factor and ground point of one background pixel.
type BgPixel = ([f32; 3], f32, Option<Vec3>);

const SUBSAMPLES: [(f64, f64); 4] = [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)];

/// Renders ground and sky for `calib`'s camera over the road of `scene` (its objects are
/// ignored). Rows are rendered in parallel.
pub fn render_background(scene: &Scene, calib: &CameraCalib) -> Background {
    let (w, h) = calib.image_size;
    let rays = Rays::new(calib);
    let light = &scene.lighting;
    let up = Vec3::z();
    let ground_light = light.irradiance(&up) * EXPOSURE;
    let rows: Vec<Vec<BgPixel>> = (0..h)
        .into_par_iter()
        .map(|y| {
            (0..w)
                .map(|x| {
                    let mut lit = [0.0f32; 3];
                    let mut haze = 0.0f32;
                    for (ox, oy) in SUBSAMPLES {
                        let d = rays.dir(x as f64 + ox, y as f64 + oy);
                        let (c, hz) = match crate::raycast::ground_hit(&rays.origin, &d) {
                            Some(t) => {
                                let p = rays.origin + d * t;
                                let (alb, _) =
                                    ground_albedo(&scene.road, p.x, p.y, scene.texture_seed);
                                let dist = t * d.norm();
                                let hz = 1.0 - (-dist / light.haze_distance).exp() as f32;
                                (alb.map(|a| a * ground_light), hz)
                            }
                            None => (light.sky(&d), 0.0),
                        };
                        // Sky samples are stored pre-mixed (haze 0); ground samples are mixed
                        // with the horizon here so that their average stays exact.
                        let c = if hz > 0.0 {
                            mix(c, light.sky_horizon, hz)
                        } else {
                            c
                        };
                        for k in 0..3 {
                            lit[k] += c[k] / 4.0;
                        }
                        haze += hz / 4.0;
                    }
                    let d = rays.dir(x as f64 + 0.5, y as f64 + 0.5);
                    let g =
                        crate::raycast::ground_hit(&rays.origin, &d).map(|t| rays.origin + d * t);
                    (lit, haze, g)
                })
                .collect()
        })
        .collect();
    let n = (w * h) as usize;
    let (mut lit, mut haze, mut ground) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    for row in rows {
        for (l, hz, g) in row {
            lit.push(l);
            haze.push(hz);
            ground.push(g);
        }
    }
    Background {
        width: w,
        height: h,
        color: lit,
        haze,
        ground,
    }
}

/// Output of [`render_frame`].
#[derive(Debug, Clone)]
pub struct Rendered {
    pub image: RgbImage,
    /// Per pixel (row-major), the index of the object seen there, or [`NO_OBJECT`].
    pub ids: Vec<u32>,
    /// Per pixel, camera depth (m) of the object seen there; +∞ where none.
    pub depth: Vec<f32>,
    /// Per object: pixels whose centre ray hits the object, ignoring all other objects.
    pub projected_pixels: Vec<u32>,
    /// Per object: pixels where the object is the nearest thing.
    pub visible_pixels: Vec<u32>,
}

impl Rendered {
    pub fn width(&self) -> u32 {
        self.image.width()
    }

    pub fn id_at(&self, x: u32, y: u32) -> u32 {
        self.ids[(y * self.width() + x) as usize]
    }

    /// Pixel extent `[x1, y1, x2, y2]` (pixel-corner coordinates, so a single pixel (i, j) gives
    /// `[i, j, i+1, j+1]`) of the pixels showing `object`.
    pub fn pixel_bbox(&self, object: usize) -> Option<[f64; 4]> {
        let w = self.width() as usize;
        let mut b: Option<[usize; 4]> = None;
        for (i, &id) in self.ids.iter().enumerate() {
            if id as usize == object && id != NO_OBJECT {
                let (x, y) = (i % w, i / w);
                b = Some(match b {
                    None => [x, y, x, y],
                    Some(b) => [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)],
                });
            }
        }
        b.map(|b| {
            [
                b[0] as f64,
                b[1] as f64,
                (b[2] + 1) as f64,
                (b[3] + 1) as f64,
            ]
        })
    }

    /// Occluded fraction of an object's projection: 1 − visible / projected (0 when it projects
    /// to no pixel).
    pub fn occlusion(&self, object: usize) -> f64 {
        let p = self.projected_pixels[object];
        if p == 0 {
            0.0
        } else {
            1.0 - self.visible_pixels[object] as f64 / p as f64
        }
    }
}

/// Pixel range `[lo, hi)` covered by a clipped extent.
fn pixel_range(a: f64, b: f64, n: u32) -> (u32, u32) {
    let lo = a.floor().max(0.0) as u32;
    let hi = (b.ceil().max(0.0) as u32).min(n);
    (lo.min(n), hi)
}

/// Convex hull (counter-clockwise) of 2D points, Andrew's monotone chain.
fn convex_hull(mut p: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    p.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut hull: Vec<(f64, f64)> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &(f64, f64)>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0
            {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

fn inside_convex(hull: &[(f64, f64)], x: f64, y: f64) -> bool {
    hull.len() >= 3
        && (0..hull.len()).all(|i| {
            let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
            (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0) >= 0.0
        })
}

/// Renders the objects of `scene` over `bg` (which must come from the same camera).
pub fn render_frame(
    bg: &Background,
    scene: &Scene,
    calib: &CameraCalib,
    noise_seed: u64,
) -> Rendered {
    let (w, h) = (bg.width, bg.height);
    let n = (w * h) as usize;
    let rays = Rays::new(calib);
    let e2c = calib.ego2cam();
    let light = &scene.lighting;
    let mut ids = vec![NO_OBJECT; n];
    let mut depth = vec![f32::INFINITY; n];
    let mut stamp = vec![NO_OBJECT; n];
    let mut color: Vec<[f32; 3]> = vec![[0.0; 3]; n];
    let mut projected = vec![0u32; scene.objects.len()];

    // Precomputed pixel-centre rays.
    let dirs: Vec<Vec3> = (0..n)
        .map(|i| rays.dir((i as u32 % w) as f64 + 0.5, (i as u32 / w) as f64 + 0.5))
        .collect();

    for &(oi, pi, ref obb) in &scene.parts {
        let part = &scene.objects[oi].parts[pi];
        let corners = part.ebox.corners().map(|c| transform_point(&e2c, &c));
        let Some(ext) = image_extent(&calib.k, &corners, (w, h)) else {
            continue;
        };
        let b = ext.clipped;
        let (x0, x1) = pixel_range(b[0], b[2], w);
        let (y0, y1) = pixel_range(b[1], b[3], h);
        for y in y0..y1 {
            for x in x0..x1 {
                let i = (y * w + x) as usize;
                let d = &dirs[i];
                let Some(hit) = obb.hit(&rays.origin, d, 1e-9) else {
                    continue;
                };
                if stamp[i] != oi as u32 {
                    stamp[i] = oi as u32;
                    projected[oi] += 1;
                }
                let t = hit.t as f32;
                if t >= depth[i] {
                    continue;
                }
                depth[i] = t;
                ids[i] = oi as u32;
                let nrm = obb.normal(&hit);
                let p = rays.origin + d * hit.t;
                let mut base = part.color;
                let mut gloss = 0.0;
                if let Some(band) = part.band {
                    let f = obb.height_fraction(&p);
                    if hit.axis < 2 && f >= band.lo && f <= band.hi {
                        base = band.color;
                        gloss = 0.12;
                    }
                }
                let e = light.irradiance(&nrm) * EXPOSURE;
                let sky = light.sky(&Vec3::z());
                let lit = [0, 1, 2].map(|k| base[k] * e + gloss * sky[k]);
                color[i] = light.haze(lit, hit.t * d.norm());
            }
        }
    }
    let mut visible = vec![0u32; scene.objects.len()];
    for &id in &ids {
        if id != NO_OBJECT {
            visible[id as usize] += 1;
        }
    }

    // Shadows on the ground pixels that show no object.
    let sun = light.sun();
    let mut shadow = vec![false; n];
    if sun.z > 0.05 {
        for obj in &scene.objects {
            for part in &obj.parts {
                let pts: Vec<(f64, f64)> = part
                    .ebox
                    .corners()
                    .iter()
                    .map(|c| {
                        let g = c - sun * (c.z / sun.z);
                        (g.x, g.y)
                    })
                    .collect();
                let hull = convex_hull(pts);
                let img: Option<Vec<_>> = hull
                    .iter()
                    .map(|&(x, y)| calib.project_ego(&Vec3::new(x, y, 0.0)))
                    .collect();
                let Some(img) = img else { continue };
                let (mut bx0, mut by0, mut bx1, mut by1) = (
                    f64::INFINITY,
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                    f64::NEG_INFINITY,
                );
                for p in &img {
                    bx0 = bx0.min(p.x);
                    by0 = by0.min(p.y);
                    bx1 = bx1.max(p.x);
                    by1 = by1.max(p.y);
                }
                let (x0, x1) = pixel_range(bx0, bx1, w);
                let (y0, y1) = pixel_range(by0, by1, h);
                for y in y0..y1 {
                    for x in x0..x1 {
                        let i = (y * w + x) as usize;
                        if shadow[i] || ids[i] != NO_OBJECT {
                            continue;
                        }
                        if let Some(g) = bg.ground[i] {
                            if inside_convex(&hull, g.x, g.y) {
                                shadow[i] = true;
                            }
                        }
                    }
                }
            }
        }
    }
    let full = light.irradiance(&Vec3::z());
    // In shadow an upward face receives only the ambient term of `Lighting::irradiance`.
    let shade = light.ambient / full;

    let mut image = RgbImage::new(w, h);
    for (i, px) in image.pixels_mut().enumerate() {
        let c = if ids[i] != NO_OBJECT {
            color[i]
        } else if shadow[i] {
            // Undo the haze, darken, redo the haze.
            let hz = bg.haze[i];
            let un = |k: usize| {
                if hz < 1.0 {
                    (bg.color[i][k] - light.sky_horizon[k] * hz) / (1.0 - hz)
                } else {
                    bg.color[i][k]
                }
            };
            [0, 1, 2].map(|k| un(k) * shade * (1.0 - hz) + light.sky_horizon[k] * hz)
        } else {
            bg.color[i]
        };
        let (x, y) = ((i as u32 % w) as i64, (i as u32 / w) as i64);
        let noise = (hash01(x, y, noise_seed) - 0.5) * 4.0;
        *px = Rgb(c.map(|v| (v * 255.0 + noise).round().clamp(0.0, 255.0) as u8));
    }
    Rendered {
        image,
        ids,
        depth,
        projected_pixels: projected,
        visible_pixels: visible,
    }
}

/// Camera depth (m, along the optical axis) of what every pixel's centre ray sees: the object's
/// from the z-buffer, else the ground's; +∞ for sky. The `depth/{id}.png` map of
/// `cobev synth --depth`.
pub fn scene_depth(bg: &Background, r: &Rendered, calib: &CameraCalib) -> Vec<f32> {
    let e2c = calib.ego2cam();
    r.depth
        .iter()
        .zip(&r.ids)
        .zip(&bg.ground)
        .map(|((&d, &id), g)| {
            if id != NO_OBJECT {
                d
            } else if let Some(g) = g {
                transform_point(&e2c, g).z as f32
            } else {
                f32::INFINITY
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_and_inside() {
        let h = convex_hull(vec![
            (0.0, 0.0),
            (2.0, 0.0),
            (1.0, 1.0),
            (2.0, 2.0),
            (0.0, 2.0),
            (1.0, 0.0),
        ]);
        assert_eq!(h.len(), 4);
        assert!(inside_convex(&h, 1.0, 1.5));
        assert!(!inside_convex(&h, 2.5, 1.0));
    }
}
