//! The tools' text inputs on fuzzed bytes (the first byte picks one): points files, matches
//! CSV and JSON, homography files. A reader either accepts or names what is wrong; matches
//! it accepts are written and read back the same.
#![no_main]

use std::path::Path;

use autoscaler_tools::matching::geometry::parse_homography;
use autoscaler_tools::matching::{
    parse_matches_csv, parse_matches_json, parse_points, write_matches_csv,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&which, bytes)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(bytes) else {
        return;
    };
    match which % 4 {
        0 => {
            let width = 1 + usize::from(which / 4) * 37;
            if let Ok(points) = parse_points(text, width, width / 2 + 1) {
                assert!(points.iter().all(|&(x, y)| x < width && y <= width / 2));
            }
        }
        1 => {
            if let Ok(matches) = parse_matches_csv(text) {
                let mut out = Vec::new();
                write_matches_csv(&mut out, &matches).expect("writing to memory");
                let again = parse_matches_csv(std::str::from_utf8(&out).expect("UTF-8 CSV"))
                    .expect("a written CSV parses");
                assert!(
                    format!("{matches:?}") == format!("{again:?}"),
                    "CSV round trip"
                );
            }
        }
        2 => {
            if let Ok(document) = parse_matches_json(text, Path::new("fuzz.json")) {
                let json = serde_json::to_string(&document).expect("a document serializes");
                let again = parse_matches_json(&json, Path::new("fuzz.json"))
                    .expect("a written document parses");
                assert!(
                    format!("{document:?}") == format!("{again:?}"),
                    "JSON round trip"
                );
            }
        }
        _ => {
            let _ = parse_homography(text, Path::new("fuzz.txt"));
        }
    }
});
