//! What the f32 reference is given: image loading (png/jpeg, RGB → luma of NUMERICS.md §1 for
//! gray models) matches the pixels export.py fed PyTorch, and bad inputs are refused.

use std::path::PathBuf;

use autoscaler_tools::calibrate::{collect_image_paths, load_model_input, CalibrateError};
use autoscaler_tools::model_file::FloatModel;
use autoscaler_tools::reference::{Reference, ReferenceError, ReferenceImage};
use safetensors::SafeTensors;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn golden_image(model: &str, stem: &str) -> Vec<u8> {
    let bytes = std::fs::read(repo().join(format!("tests/data/random/{model}.golden.safetensors")))
        .unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    st.tensor(&format!("{stem}.image")).unwrap().data().to_vec()
}

#[test]
fn loaded_pixels_are_the_golden_model_inputs() {
    for stem in ["astronaut", "chelsea", "coffee"] {
        let png = repo().join(format!("tests/data/images/{stem}.png"));
        let rgb = load_model_input(&png, 3).unwrap();
        assert_eq!(rgb.pixels, golden_image("random-x4-c8", stem), "{stem} RGB");
        let gray = load_model_input(&png, 1).unwrap();
        assert_eq!(gray.channels, 1);
        assert_eq!(
            gray.pixels,
            golden_image("random-x2-c8-gray", stem),
            "{stem} luma"
        );
    }
}

#[test]
fn jpeg_and_gray_files_load() {
    let dir = tempfile::tempdir().unwrap();
    let img = image::RgbImage::from_fn(9, 5, |x, y| {
        image::Rgb([(x * 20) as u8, (y * 40) as u8, 77])
    });
    let jpg = dir.path().join("a.JPG");
    img.save_with_format(&jpg, image::ImageFormat::Jpeg)
        .unwrap();
    let loaded = load_model_input(&jpg, 3).unwrap();
    assert_eq!(
        (loaded.width, loaded.height, loaded.pixels.len()),
        (9, 5, 9 * 5 * 3)
    );
    // A gray PNG is used as is by gray models and replicated for RGB models.
    let g = image::GrayImage::from_fn(4, 3, |x, y| image::Luma([(x + 10 * y) as u8]));
    let gp = dir.path().join("g.png");
    g.save(&gp).unwrap();
    assert_eq!(
        load_model_input(&gp, 1).unwrap().pixels,
        g.clone().into_raw()
    );
    let as_rgb = load_model_input(&gp, 3).unwrap().pixels;
    assert_eq!(&as_rgb[..6], &[0, 0, 0, 1, 1, 1]);
    // Directory listing: image extensions only, sorted.
    std::fs::write(dir.path().join("notes.txt"), "x").unwrap();
    let found = collect_image_paths(&[dir.path().to_path_buf()]).unwrap();
    assert_eq!(
        found,
        vec![dir.path().join("a.JPG"), dir.path().join("g.png")]
    );
}

#[test]
fn bad_images_are_refused_with_their_name() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.png");
    std::fs::write(&bad, b"definitely not an image").unwrap();
    match load_model_input(&bad, 3) {
        Err(e @ CalibrateError::Image { .. }) => assert!(e.to_string().contains("bad.png"), "{e}"),
        other => panic!("{other:?}"),
    }
    assert_eq!(collect_image_paths(&[]), Err(CalibrateError::Empty));
}

#[test]
fn reference_refuses_mismatched_images() {
    let dir = repo().join("tests/data/random");
    let model = FloatModel::load(
        &dir.join("random-x2-c8.safetensors"),
        &dir.join("random-x2-c8.json"),
    )
    .unwrap();
    let r = Reference::new(&model);
    let px = [0u8; 12];
    let view = |w, h, c, n| ReferenceImage {
        width: w,
        height: h,
        channels: c,
        pixels: &px[..n],
    };
    assert_eq!(r.run(view(0, 4, 3, 0)), Err(ReferenceError::EmptyImage));
    assert_eq!(
        r.run(view(2, 2, 1, 4)),
        Err(ReferenceError::Channels { image: 1, model: 3 })
    );
    assert_eq!(
        r.run(view(2, 2, 3, 11)),
        Err(ReferenceError::PixelCount {
            expected: 12,
            actual: 11
        })
    );
    let ok = r.run(view(2, 2, 3, 12)).unwrap();
    assert_eq!(ok.descriptors.data.len(), 2 * 2 * 8);
    let a = ok.attention.unwrap();
    for p in a.data.chunks_exact(2) {
        assert!((p[0] + p[1] - 1.0).abs() < 1e-6);
    }
}

/// The observer sees every feature op at every pyramid level (at that level's size,
/// NUMERICS.md §2) and every attention op (ReLU(F_1), the blocks, the head) once, at factor 1.
#[test]
fn observer_sees_every_layer_at_every_level() {
    use autoscaler_tools::reference::{LayerObserver, Tensor};
    struct Log(Vec<(usize, usize, usize, usize, usize)>, usize);
    impl LayerObserver for Log {
        fn op_output(&mut self, layer: usize, level: usize, t: &Tensor) {
            self.0.push((layer, level, t.height, t.width, t.channels));
        }
        fn descriptors(&mut self, _: &Tensor) {
            self.1 += 1;
        }
    }
    let dir = repo().join("tests/data/random");
    let model = FloatModel::load(
        &dir.join("random-x4-c8.safetensors"),
        &dir.join("random-x4-c8.json"),
    )
    .unwrap();
    let px = vec![100u8; 7 * 5 * 3];
    let mut log = Log(Vec::new(), 0);
    Reference::new(&model)
        .run_observed(
            ReferenceImage {
                width: 7,
                height: 5,
                channels: 3,
                pixels: &px,
            },
            &mut log,
        )
        .unwrap();
    assert_eq!(log.1, 1);
    // Levels 1/2, 1, 3/2, 2 of a 7×5 image: 14×10, 7×5, 5×3, 4×3 (round half up).
    let sizes = [(10, 14), (5, 7), (3, 5), (3, 4)];
    let mut want = Vec::new();
    for (level, &(h, w)) in sizes.iter().enumerate() {
        for layer in 0..11 {
            want.push((layer, level, h, w, 8));
        }
    }
    for op in 11..20 {
        want.push((op, 1, 5, 7, 8));
    }
    want.push((20, 1, 5, 7, 4));
    assert_eq!(log.0, want);
}
