//! Colours: one per object class (every class name of DAIR-V2X-I, Rope3D, their KITTI exports
//! and the detector's nuScenes-style training classes), and a palette for plot series.

use image::Rgb;

/// Colour of a class, looked up case-insensitively with `_`/`-`/spaces ignored, so `Car`, `car`,
/// `traffic_cone` and `TrafficCone` agree. Related classes share a hue family (vehicles warm,
/// vulnerable road users cool); an unknown name gets a grey.
pub fn class_color(name: &str) -> Rgb<u8> {
    let key: String = name
        .chars()
        .filter(|c| c.is_alphanumeric())
        .flat_map(char::to_lowercase)
        .collect();
    Rgb(match key.as_str() {
        "car" => [255, 80, 60],
        "van" => [255, 140, 40],
        "truck" | "trunk" => [255, 200, 30],
        "bus" | "bigvehicle" => [230, 60, 200],
        "constructionvehicle" | "trailer" => [200, 150, 90],
        "pedestrian" | "person" => [40, 220, 255],
        "cyclist" | "bicycle" => [60, 255, 110],
        "motorcyclist" | "motorcycle" => [150, 255, 60],
        "tricyclist" => [0, 200, 160],
        "barrowlist" | "barrow" => [120, 160, 255],
        "trafficcone" | "barrier" => [255, 110, 170],
        _ => [190, 190, 190],
    })
}

/// Ground truth drawn in BEV plots and overlays when no per-class colour is wanted.
pub const GT: Rgb<u8> = Rgb([40, 200, 80]);
/// Predictions drawn in BEV plots and overlays when no per-class colour is wanted.
pub const PRED: Rgb<u8> = Rgb([235, 60, 50]);
/// Ground truth outside a detector's grid.
pub const OUT_OF_RANGE: Rgb<u8> = Rgb([150, 150, 150]);

/// Distinct colours for plot series (colour-blind-friendly "Tableau 10" order).
pub const PALETTE: [Rgb<u8>; 10] = [
    Rgb([31, 119, 180]),
    Rgb([255, 127, 14]),
    Rgb([44, 160, 44]),
    Rgb([214, 39, 40]),
    Rgb([148, 103, 189]),
    Rgb([140, 86, 75]),
    Rgb([227, 119, 194]),
    Rgb([127, 127, 127]),
    Rgb([188, 189, 34]),
    Rgb([23, 190, 207]),
];

/// The `i`-th series colour (cycling).
pub fn series_color(i: usize) -> Rgb<u8> {
    PALETTE[i % PALETTE.len()]
}

/// `c` scaled towards black (`f` < 1) or white (`f` > 1).
pub fn shade(c: Rgb<u8>, f: f64) -> Rgb<u8> {
    let g = |v: u8| -> u8 {
        let v = v as f64;
        let r = if f <= 1.0 {
            v * f.max(0.0)
        } else {
            v + (255.0 - v) * (f - 1.0).min(1.0)
        };
        r.round().clamp(0.0, 255.0) as u8
    };
    Rgb([g(c.0[0]), g(c.0[1]), g(c.0[2])])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spellings_agree_and_classes_differ() {
        assert_eq!(class_color("Car"), class_color("car"));
        assert_eq!(class_color("traffic_cone"), class_color("TrafficCone"));
        assert_ne!(class_color("Car"), class_color("Pedestrian"));
        assert_eq!(class_color("???"), Rgb([190, 190, 190]));
        assert_eq!(shade(Rgb([100, 100, 100]), 0.5), Rgb([50, 50, 50]));
        assert_eq!(shade(Rgb([100, 100, 100]), 2.0), Rgb([255, 255, 255]));
    }
}
