//! The shipped model, int8 engine against the f32 reference, on images that calibration never
//! saw (the bundled Middlebury pair): per-pixel descriptor cosine (`fidelity::pixel_cosine`), and
//! dense top-1 agreement — for every pixel of a grid in the left view, does the best inner
//! product over the ±R window of the right view land on the same pixel with int8 descriptors as
//! with float ones?
//!
//! Measured on the shipped x4-c32 (iteration 6700) with
//! `cargo test --release -p autoscaler-tools --test shipped_int8_vs_float -- --nocapture`:
//! mean cosine 0.9997 (left) / 0.9996 (right); dense top-1 agreement over 4 800 points
//! (R = 16) 94.3 % exact, 98.9 % within 1 px (iteration 2000 agreed on 90.9 % / 97.9 %, the
//! iteration-1000 model of the first session, with flatter scores, on 70.4 % / 84.3 %: a
//! one-LSB change moves a flat arg-max). The bounds below are the cosine target and a
//! margin under the measured agreement.

use std::path::{Path, PathBuf};

use autoscaler::{extract_into, ExtractConfig, ImageView, Model, PixelFormat};
use autoscaler_tools::fidelity::pixel_cosine;
use autoscaler_tools::matching::{
    grid_points, match_points, DescriptorElement, DescriptorMap, MatchOptions,
};
use autoscaler_tools::model_file::FloatModel;
use autoscaler_tools::reference::{Reference, ReferenceImage};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn rgb(path: &Path) -> (Vec<u8>, usize, usize) {
    let img = image::open(path).expect("bundled image").to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    (img.into_raw(), w, h)
}

fn int8(model: &Model, pixels: &[u8], w: usize, h: usize) -> Vec<i8> {
    let view = ImageView::packed(pixels, w, h, PixelFormat::Rgb8).unwrap();
    let config = ExtractConfig::new(32, 32);
    let mut scratch = vec![0i8; autoscaler::scratch_len(model, w, h, &config).unwrap()];
    let mut out = vec![0i8; w * h * model.descriptor_channels()];
    extract_into(model, &view, &config, &mut scratch, &mut out, None).unwrap();
    out
}

fn float(reference: &Reference<'_>, pixels: &[u8], w: usize, h: usize) -> Vec<f32> {
    let view = ReferenceImage {
        width: w,
        height: h,
        channels: 3,
        pixels,
    };
    reference.run(view).unwrap().descriptors.data
}

fn mean_cosine(q: &[i8], r: &[f32], channels: usize) -> f64 {
    let pixels = q.len() / channels;
    q.chunks_exact(channels)
        .zip(r.chunks_exact(channels))
        .map(|(q, r)| pixel_cosine(q, r))
        .sum::<f64>()
        / pixels as f64
}

/// Best match in the window for every point, as `(x', y')`.
fn best_matches<T: DescriptorElement>(
    (w, h, c): (usize, usize, usize),
    left: Vec<T>,
    right: Vec<T>,
    points: &[(usize, usize)],
    options: &MatchOptions,
) -> Vec<(f32, f32)> {
    let left = DescriptorMap::new(w, h, c, left).unwrap();
    let right = DescriptorMap::new(w, h, c, right).unwrap();
    match_points(&left, &right, points, options, &|_| {})
        .unwrap()
        .matches
        .iter()
        .map(|m| (m.x2, m.y2))
        .collect()
}

#[test]
fn shipped_int8_descriptors_track_the_float_model() {
    let stem = repo().join("model-weights/autoscaler-x4-c32");
    let blob = std::fs::read(stem.with_extension("asq")).expect("shipped blob");
    let model = Model::parse(&blob).unwrap();
    let float_model = FloatModel::load(
        &stem.with_extension("safetensors"),
        &stem.with_extension("json"),
    )
    .unwrap();
    let reference = Reference::new(&float_model);
    let c = model.descriptor_channels();

    let (left, w, h) = rgb(&repo().join("examples/data/motorcycle-left.png"));
    let (right, w2, h2) = rgb(&repo().join("examples/data/motorcycle-right.png"));
    assert_eq!((w, h), (w2, h2));
    let (li, ri) = (int8(&model, &left, w, h), int8(&model, &right, w, h));
    let (lf, rf) = (
        float(&reference, &left, w, h),
        float(&reference, &right, w, h),
    );

    let (cos_l, cos_r) = (mean_cosine(&li, &lf, c), mean_cosine(&ri, &rf, c));

    let options = MatchOptions {
        radius: 16,
        fb_threshold: None,
        subpixel: false,
        ..MatchOptions::default()
    };
    let points = grid_points(w, h, 2).unwrap();
    let m_int8 = best_matches((w, h, c), li, ri, &points, &options);
    let m_float = best_matches((w, h, c), lf, rf, &points, &options);
    assert_eq!(m_int8.len(), points.len());
    assert_eq!(m_float.len(), points.len());
    let same = m_int8.iter().zip(&m_float).filter(|(a, b)| a == b).count();
    let near = m_int8
        .iter()
        .zip(&m_float)
        .filter(|(a, b)| (a.0 - b.0).abs() <= 1.0 && (a.1 - b.1).abs() <= 1.0)
        .count();
    let agreement = same as f64 / points.len() as f64;
    let agreement_1px = near as f64 / points.len() as f64;
    println!(
        "mean cosine left {cos_l:.4} right {cos_r:.4}; dense top-1 agreement {:.1} % exact, \
         {:.1} % within 1 px, of {} points",
        100.0 * agreement,
        100.0 * agreement_1px,
        points.len()
    );
    assert!(cos_l >= 0.98 && cos_r >= 0.98, "cosine {cos_l} / {cos_r}");
    assert!(agreement >= 0.85, "dense top-1 agreement {agreement}");
    assert!(
        agreement_1px >= 0.95,
        "dense top-1 agreement within 1 px {agreement_1px}"
    );
}
