//! NUMERICS.md §13 across languages: the engine's tables (`autoscaler::pyramid::InputTables`,
//! which the int8 engine and the f32 reference both read pictures through) equal
//! `tools/train/input_norm.py`'s on the pictures of `tests/data/input_norm_tables.json`, which
//! `tools/train/tests/test_input_norm.py` checks against the Python side.

use std::path::PathBuf;

use autoscaler::pyramid::InputTables;
use autoscaler::{ImageView, PixelFormat};
use serde_json::Value;

fn golden() -> Value {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/data/input_norm_tables.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// `input_norm.golden_picture`: `p = ((a·x + b·y + 7·ch² + off) mod m) + base`.
fn picture(case: &Value) -> (Vec<u8>, usize, usize, usize) {
    let f = |k: &str| case[k].as_u64().unwrap() as usize;
    let (w, h, c) = (f("w"), f("h"), f("c"));
    let mut px = Vec::with_capacity(w * h * c);
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                px.push(
                    ((f("a") * x + f("b") * y + 7 * ch * ch + f("off")) % f("m") + f("base")) as u8,
                );
            }
        }
    }
    (px, w, h, c)
}

#[test]
fn engine_tables_equal_the_training_codes_tables() {
    let g = golden();
    let cases = g["cases"].as_array().unwrap();
    assert!(cases.len() >= 5);
    for case in cases {
        let (px, w, h, c) = picture(case);
        let format = if c == 1 {
            PixelFormat::Gray8
        } else {
            PixelFormat::Rgb8
        };
        // A row stride with padding the measurement must skip.
        let stride = w * c + 3;
        let mut padded = vec![255u8; stride * h];
        for y in 0..h {
            padded[y * stride..y * stride + w * c].copy_from_slice(&px[y * w * c..(y + 1) * w * c]);
        }
        let t = InputTables::measure(&ImageView::new(&padded, w, h, stride, format).unwrap());
        let want = case["tables"].as_array().unwrap();
        assert_eq!(want.len(), c, "{}", case["name"]);
        for (ch, table) in want.iter().enumerate() {
            let got: Vec<u64> = (0..=255u8).map(|p| u64::from(t.map(ch, p))).collect();
            let want: Vec<u64> = table
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap())
                .collect();
            assert_eq!(got, want, "{} channel {ch}", case["name"]);
        }
    }
}
