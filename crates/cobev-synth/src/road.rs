//! The ground of an intersection: a main road along ego x (the camera looks down it), a cross
//! road along ego y, lane markings, zebra crossings and stop lines, sidewalks with curbs, and
//! grass verges beyond. Right-hand traffic. Everything is a pure function of the ground point.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// What the ground is made of at a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Asphalt,
    WhitePaint,
    YellowPaint,
    Curb,
    Sidewalk,
    /// Sidewalk tile joint.
    Joint,
    Grass,
}

impl Surface {
    /// Base colour (linear-ish RGB in [0, 1]).
    pub fn color(self) -> [f32; 3] {
        match self {
            Surface::Asphalt => [0.30, 0.31, 0.32],
            Surface::WhitePaint => [0.86, 0.86, 0.84],
            Surface::YellowPaint => [0.85, 0.70, 0.22],
            Surface::Curb => [0.66, 0.65, 0.62],
            Surface::Sidewalk => [0.56, 0.54, 0.50],
            Surface::Joint => [0.42, 0.41, 0.38],
            Surface::Grass => [0.26, 0.36, 0.17],
        }
    }

    /// LiDAR reflectivity in [0, 1] (paint is retro-reflective).
    pub fn reflectivity(self) -> f32 {
        match self {
            Surface::Asphalt => 0.08,
            Surface::WhitePaint | Surface::YellowPaint => 0.75,
            Surface::Curb => 0.3,
            Surface::Sidewalk | Surface::Joint => 0.25,
            Surface::Grass => 0.15,
        }
    }
}

/// A lane (or a path) objects are placed along: a centre line `origin + s·dir` for `s` in
/// `range`, with traffic moving along `dir`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lane {
    pub origin: (f64, f64),
    pub dir: (f64, f64),
    pub range: (f64, f64),
    /// Usable half width for lateral jitter, metres.
    pub half_width: f64,
}

impl Lane {
    pub fn point(&self, s: f64, lateral: f64) -> (f64, f64) {
        // Left of the direction of travel is (−dir.y, dir.x).
        (
            self.origin.0 + s * self.dir.0 - lateral * self.dir.1,
            self.origin.1 + s * self.dir.1 + lateral * self.dir.0,
        )
    }

    pub fn heading(&self) -> f64 {
        self.dir.1.atan2(self.dir.0)
    }
}

/// Geometry of one intersection's roads (ego metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadLayout {
    /// Ego y of the main road's centre line.
    pub main_y: f64,
    /// Lanes per direction on the main road.
    pub main_lanes: usize,
    pub main_lane_w: f64,
    /// Ego x of the cross road's centre line.
    pub cross_x: f64,
    pub cross_lanes: usize,
    pub cross_lane_w: f64,
    pub sidewalk_w: f64,
    /// Offset of the lane-divider dash pattern, metres.
    pub dash_phase: f64,
}

/// Dashed lane dividers: 3 m paint, 6 m gap.
const DASH: f64 = 3.0;
const DASH_PERIOD: f64 = 9.0;
const LINE_HALF: f64 = 0.075;
const CURB_W: f64 = 0.25;
/// Zebra crossings: 4 m deep, starting 1 m outside the crossing road; stripes 0.5 m / 0.5 m.
const ZEBRA_GAP: f64 = 1.0;
const ZEBRA_DEPTH: f64 = 4.0;

impl RoadLayout {
    pub fn sample<R: Rng>(rng: &mut R) -> Self {
        RoadLayout {
            main_y: rng.gen_range(-6.0..6.0),
            main_lanes: rng.gen_range(2..=3),
            main_lane_w: rng.gen_range(3.2..3.75),
            cross_x: rng.gen_range(28.0..60.0),
            cross_lanes: rng.gen_range(1..=3),
            cross_lane_w: rng.gen_range(3.2..3.6),
            sidewalk_w: rng.gen_range(2.5..4.5),
            dash_phase: rng.gen_range(0.0..DASH_PERIOD),
        }
    }

    pub fn main_half(&self) -> f64 {
        self.main_lanes as f64 * self.main_lane_w
    }

    pub fn cross_half(&self) -> f64 {
        self.cross_lanes as f64 * self.cross_lane_w
    }

    /// The surface at ground point (x, y).
    pub fn surface(&self, x: f64, y: f64) -> Surface {
        let (hm, hc) = (self.main_half(), self.cross_half());
        let dy = y - self.main_y; // across the main road, + = left
        let dx = x - self.cross_x; // across the cross road, + = forward
        let on_main = dy.abs() <= hm;
        let on_cross = dx.abs() <= hc;
        if on_main || on_cross {
            if on_main && on_cross {
                return Surface::Asphalt; // the junction box itself is unmarked
            }
            return if on_main {
                Self::markings(
                    dy,
                    x,
                    dx.abs() - hc,
                    self.main_lanes,
                    self.main_lane_w,
                    self.dash_phase,
                    dx < 0.0,
                )
            } else {
                // The cross road seen with its own axes: across = −dx (left of +y travel),
                // along = y; "before the junction" for +y traffic is dy < 0.
                Self::markings(
                    -dx,
                    y,
                    dy.abs() - hm,
                    self.cross_lanes,
                    self.cross_lane_w,
                    self.dash_phase,
                    dy < 0.0,
                )
            };
        }
        // Off the roads: curb, then sidewalk, then grass.
        let off_main = dy.abs() - hm;
        let off_cross = dx.abs() - hc;
        // Both are > 0 here; the nearer road's curb and sidewalk wrap around the corners.
        let off = off_main.min(off_cross);
        if off <= CURB_W {
            Surface::Curb
        } else if off <= self.sidewalk_w {
            // 1 m square tiles with 4 cm joints.
            let (fx, fy) = (x.rem_euclid(1.0), y.rem_euclid(1.0));
            if fx < 0.04 || fy < 0.04 {
                Surface::Joint
            } else {
                Surface::Sidewalk
            }
        } else {
            Surface::Grass
        }
    }

    /// Markings of a road segment in its own coordinates: `across` from its centre line (+ =
    /// left of the + direction), `along` its axis, `from_junction` = distance outside the other
    /// road (> 0), `before` = on the − side of the junction (where + traffic approaches it).
    fn markings(
        across: f64,
        along: f64,
        from_junction: f64,
        lanes: usize,
        lane_w: f64,
        phase: f64,
        before: bool,
    ) -> Surface {
        let half = lanes as f64 * lane_w;
        // Zebra crossing across the whole road.
        if (ZEBRA_GAP..ZEBRA_GAP + ZEBRA_DEPTH).contains(&from_junction) {
            return if (across + half).rem_euclid(1.0) < 0.5 {
                Surface::WhitePaint
            } else {
                Surface::Asphalt
            };
        }
        // Stop line 0.5 m behind the crossing, on the approaching half only (right-hand
        // traffic: + traffic approaches on the right, across < 0, on the − side).
        let stop = ZEBRA_GAP + ZEBRA_DEPTH + 0.5;
        if (stop..stop + 0.4).contains(&from_junction) && ((across < 0.0) == before) {
            return Surface::WhitePaint;
        }
        let a = across.abs();
        // Double yellow centre line.
        if (0.08..0.23).contains(&a) {
            return Surface::YellowPaint;
        }
        // Solid white edge lines 0.3 m inside the curb.
        if (half - 0.45..half - 0.30).contains(&a) {
            return Surface::WhitePaint;
        }
        // Dashed dividers between lanes of the same direction.
        for k in 1..lanes {
            if (a - k as f64 * lane_w).abs() < LINE_HALF
                && (along + phase).rem_euclid(DASH_PERIOD) < DASH
            {
                return Surface::WhitePaint;
            }
        }
        Surface::Asphalt
    }

    /// Vehicle lanes: main road first (+x lanes on the right, −x on the left), then the cross
    /// road (+y lanes at x > cross_x, −y at x < cross_x). `reach` bounds how far they extend.
    pub fn vehicle_lanes(&self, max_x: f64, cross_reach: f64) -> Vec<Lane> {
        let mut out = Vec::new();
        for k in 0..self.main_lanes {
            let off = (k as f64 + 0.5) * self.main_lane_w;
            let hw = self.main_lane_w / 2.0 - 1.1;
            out.push(Lane {
                origin: (0.0, self.main_y - off),
                dir: (1.0, 0.0),
                range: (-20.0, max_x + 10.0),
                half_width: hw,
            });
            out.push(Lane {
                origin: (0.0, self.main_y + off),
                dir: (-1.0, 0.0),
                range: (-(max_x + 10.0), 20.0),
                half_width: hw,
            });
        }
        for k in 0..self.cross_lanes {
            let off = (k as f64 + 0.5) * self.cross_lane_w;
            let hw = self.cross_lane_w / 2.0 - 1.1;
            out.push(Lane {
                origin: (self.cross_x + off, 0.0),
                dir: (0.0, 1.0),
                range: (-cross_reach, cross_reach),
                half_width: hw,
            });
            out.push(Lane {
                origin: (self.cross_x - off, 0.0),
                dir: (0.0, -1.0),
                range: (-cross_reach, cross_reach),
                half_width: hw,
            });
        }
        out
    }

    /// Cyclist paths: 0.9 m inside the right edge of each outermost lane.
    pub fn bike_lanes(&self, max_x: f64, cross_reach: f64) -> Vec<Lane> {
        let (hm, hc) = (self.main_half(), self.cross_half());
        vec![
            Lane {
                origin: (0.0, self.main_y - hm + 0.9),
                dir: (1.0, 0.0),
                range: (-20.0, max_x + 10.0),
                half_width: 0.2,
            },
            Lane {
                origin: (0.0, self.main_y + hm - 0.9),
                dir: (-1.0, 0.0),
                range: (-(max_x + 10.0), 20.0),
                half_width: 0.2,
            },
            Lane {
                origin: (self.cross_x + hc - 0.9, 0.0),
                dir: (0.0, 1.0),
                range: (-cross_reach, cross_reach),
                half_width: 0.2,
            },
            Lane {
                origin: (self.cross_x - hc + 0.9, 0.0),
                dir: (0.0, -1.0),
                range: (-cross_reach, cross_reach),
                half_width: 0.2,
            },
        ]
    }

    /// Pedestrian paths: the middle of each sidewalk (walking either way), and the zebra
    /// crossings of the main road (walking across it).
    pub fn walkways(&self, max_x: f64, cross_reach: f64) -> Vec<Lane> {
        let (hm, hc) = (self.main_half(), self.cross_half());
        let mid = CURB_W + (self.sidewalk_w - CURB_W) / 2.0;
        let side_hw = ((self.sidewalk_w - CURB_W) / 2.0 - 0.4).max(0.05);
        let mut out = Vec::new();
        for s in [-1.0, 1.0] {
            for dir in [-1.0, 1.0] {
                out.push(Lane {
                    origin: (0.0, self.main_y + s * (hm + mid)),
                    dir: (dir, 0.0),
                    range: if dir > 0.0 {
                        (-10.0, max_x)
                    } else {
                        (-max_x, 10.0)
                    },
                    half_width: side_hw,
                });
                out.push(Lane {
                    origin: (self.cross_x + s * (hc + mid), 0.0),
                    dir: (0.0, dir),
                    range: (-cross_reach, cross_reach),
                    half_width: side_hw,
                });
            }
            // Zebra crossings of the main road, before and after the junction.
            let zx = self.cross_x + s * (hc + ZEBRA_GAP + ZEBRA_DEPTH / 2.0);
            for dir in [-1.0, 1.0] {
                out.push(Lane {
                    origin: (zx, self.main_y),
                    dir: (0.0, dir),
                    range: (-hm, hm),
                    half_width: ZEBRA_DEPTH / 2.0 - 0.5,
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> RoadLayout {
        RoadLayout {
            main_y: 0.0,
            main_lanes: 2,
            main_lane_w: 3.5,
            cross_x: 40.0,
            cross_lanes: 2,
            cross_lane_w: 3.5,
            sidewalk_w: 3.0,
            dash_phase: 0.0,
        }
    }

    #[test]
    fn surfaces_where_expected() {
        let r = layout();
        assert_eq!(r.surface(10.0, 0.15), Surface::YellowPaint);
        assert_eq!(r.surface(10.0, -1.5), Surface::Asphalt);
        assert_eq!(r.surface(1.0, -3.5), Surface::WhitePaint); // dash at along = 1
        assert_eq!(r.surface(5.0, -3.5), Surface::Asphalt); // gap
        assert_eq!(r.surface(10.0, -7.1), Surface::Curb);
        assert!(matches!(
            r.surface(10.5, -8.5),
            Surface::Sidewalk | Surface::Joint
        ));
        assert_eq!(r.surface(10.0, -20.0), Surface::Grass);
        assert_eq!(r.surface(40.0, 0.0), Surface::Asphalt); // junction box
                                                            // Zebra before the junction: x ∈ [40 − 7 − 5, 40 − 7 − 1].
        assert_eq!(r.surface(30.0, -6.9), Surface::WhitePaint);
        assert_eq!(r.surface(30.0, -6.4), Surface::Asphalt);
    }

    #[test]
    fn lanes_lie_on_asphalt_with_right_hand_traffic() {
        let r = layout();
        for l in r.vehicle_lanes(150.0, 60.0) {
            for s in [l.range.0 + 1.0, (l.range.0 + l.range.1) / 2.0] {
                let (x, y) = l.point(s, 0.0);
                let on_road =
                    (y - r.main_y).abs() < r.main_half() || (x - r.cross_x).abs() < r.cross_half();
                assert!(on_road, "{l:?} at {s}");
            }
            // Traffic keeps right: the road centre is on the left of the direction of travel.
            let (x, y) = l.point(0.0, 0.0);
            let left = (-l.dir.1, l.dir.0);
            let to_centre = if l.dir.1 == 0.0 {
                (0.0, r.main_y - y)
            } else {
                (r.cross_x - x, 0.0)
            };
            assert!(left.0 * to_centre.0 + left.1 * to_centre.1 > 0.0, "{l:?}");
        }
        for l in r.walkways(150.0, 60.0) {
            let (x, y) = l.point((l.range.0 + l.range.1) / 2.0, 0.0);
            let s = r.surface(x, y);
            assert!(s != Surface::Grass, "{l:?} {s:?}");
        }
    }
}
