//! The official DAIR-V2X-I single-infrastructure split files parse with the documented sizes,
//! and the writer reproduces them byte for byte.

use cobev_data::formats::dair::{read_splits, write_splits};
use cobev_testkit::fixtures::fixture_path;

fn check_ids(ids: &[String]) {
    for id in ids {
        assert!(
            id.len() == 6 && id.bytes().all(|b| b.is_ascii_digit()),
            "id `{id}` is not a 6-digit string"
        );
    }
}

#[test]
fn official_split_sizes_and_ids() {
    let p = fixture_path("real/dair-v2x-i/single-infrastructure-split-data.json");
    let s = read_splits(&p).unwrap();
    assert_eq!(s.names().collect::<Vec<_>>(), ["train", "val", "test"]);
    let sizes: Vec<usize> = s.splits.iter().map(|(_, v)| v.len()).collect();
    assert_eq!(sizes, [5042, 2016, 3026]);
    let mut all: Vec<&String> = Vec::new();
    for (_, ids) in &s.splits {
        check_ids(ids);
        all.extend(ids);
    }
    // The three splits are disjoint and together cover 10084 frames (datasets.md §1).
    all.sort();
    all.dedup();
    assert_eq!(all.len(), 10084);
    // Each split skips ids, but together they are exactly 000000..=010083.
    assert_eq!(all.first().unwrap().as_str(), "000000");
    assert_eq!(all.last().unwrap().as_str(), "010083");
    assert!(!s.get("train").unwrap().iter().any(|i| i == "000018"));
}

#[test]
fn example_split_parses() {
    let p = fixture_path("real/dair-v2x-i/example-single-infrastructure-split-data.json");
    let s = read_splits(&p).unwrap();
    let sizes: Vec<(&str, usize)> = s
        .splits
        .iter()
        .map(|(n, v)| (n.as_str(), v.len()))
        .collect();
    assert_eq!(sizes, [("train", 55), ("val", 16), ("test", 29)]);
    for (_, ids) in &s.splits {
        check_ids(ids);
    }
    assert_eq!(s.get("val").unwrap()[0], "000018");
}

#[test]
fn writer_reproduces_the_official_bytes() {
    let dir = tempfile::tempdir().unwrap();
    for name in [
        "single-infrastructure-split-data.json",
        "example-single-infrastructure-split-data.json",
    ] {
        let src = fixture_path(format!("real/dair-v2x-i/{name}"));
        let s = read_splits(&src).unwrap();
        let out = dir.path().join(name);
        write_splits(&out, &s).unwrap();
        // The example file ends with a newline, the official one does not; the writer never
        // writes one (Python `json.dump`).
        let want = std::fs::read_to_string(&src).unwrap();
        let got = std::fs::read_to_string(&out).unwrap();
        assert!(got == want.trim_end_matches('\n'), "{name} differs");
    }
}
