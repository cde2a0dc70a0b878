//! `autoscaler extract`: the .npy it writes (header, shape, dtype, values equal to the engine /
//! reference run directly), the attention picture, and the error cases.

mod cli_support;

use cli_support::*;

use autoscaler_tools::model_file::FloatModel;
use autoscaler_tools::reference::{Reference, ReferenceImage};

fn astronaut_rgb() -> (Vec<u8>, usize, usize) {
    let image = image::open(test_image("astronaut.png")).unwrap().to_rgb8();
    let (w, h) = (image.width() as usize, image.height() as usize);
    (image.into_raw(), w, h)
}

#[test]
fn int8_npy_equals_the_engine_for_every_tile_size() {
    let dir = tempfile::tempdir().unwrap();
    let blob = random_blob();
    let image = test_image("astronaut.png");
    let out = dir.path().join("a.npy");
    let stdout = assert_ok(&autoscaler(&[
        "extract",
        image.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--model",
        blob.to_str().unwrap(),
    ]));
    assert!(stdout.is_empty());
    let bytes = std::fs::read(&out).unwrap();
    let (descr, shape, offset) = npy_header(&bytes);
    assert_eq!(descr, "|i1");
    assert_eq!(shape, vec![48, 64, 8]);
    assert_eq!(bytes.len() - offset, 48 * 64 * 8);

    let blob_bytes = std::fs::read(blob).unwrap();
    let model = autoscaler::Model::parse(&blob_bytes).unwrap();
    let (rgb, w, h) = astronaut_rgb();
    let view = autoscaler::ImageView::packed(&rgb, w, h, autoscaler::PixelFormat::Rgb8).unwrap();
    let config = autoscaler::ExtractConfig::default();
    let mut scratch = vec![0i8; autoscaler::scratch_len(&model, w, h, &config).unwrap()];
    let mut expected = vec![0i8; w * h * 8];
    autoscaler::extract_into(&model, &view, &config, &mut scratch, &mut expected, None).unwrap();
    let got: Vec<i8> = bytes[offset..].iter().map(|&b| b as i8).collect();
    assert_eq!(got, expected);

    let tiled = dir.path().join("tiled.npy");
    assert_ok(&autoscaler(&[
        "extract",
        image.to_str().unwrap(),
        "-o",
        tiled.to_str().unwrap(),
        "--model",
        blob.to_str().unwrap(),
        "--tile",
        "7",
    ]));
    assert_eq!(std::fs::read(&tiled).unwrap(), bytes);
}

#[test]
fn attention_picture_has_the_image_size() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a.npy");
    let attention = dir.path().join("att.png");
    assert_ok(&autoscaler(&[
        "extract",
        test_image("chelsea.png").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--attention",
        attention.to_str().unwrap(),
        "--model",
        random_blob().to_str().unwrap(),
    ]));
    let picture = image::open(&attention).unwrap();
    assert_eq!((picture.width(), picture.height()), (48, 40));
    assert_eq!(picture.color(), image::ColorType::Rgb8);
    // Every pixel is a convex mix of the paper's four colours: its red channel lies between
    // the smallest and largest red of the palette (up to Q15 rounding).
    for p in picture.to_rgb8().pixels() {
        assert!((90..=254).contains(&p.0[0]), "{p:?}");
    }
}

#[test]
fn float_npy_equals_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, config) = random_float("random-x2-c8");
    let out = dir.path().join("f.npy");
    assert_ok(&autoscaler(&[
        "extract",
        test_image("astronaut.png").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--float",
        "--weights",
        weights.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
    ]));
    let bytes = std::fs::read(&out).unwrap();
    let (descr, shape, offset) = npy_header(&bytes);
    assert_eq!(descr, "<f4");
    assert_eq!(shape, vec![48, 64, 8]);
    let got: Vec<f32> = bytes[offset..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let model = FloatModel::load(&weights, &config).unwrap();
    let (rgb, w, h) = astronaut_rgb();
    let expected = Reference::new(&model)
        .run(ReferenceImage {
            width: w,
            height: h,
            channels: 3,
            pixels: &rgb,
        })
        .unwrap();
    assert_eq!(got, expected.descriptors.data);
}

#[test]
fn gray_model_sees_the_luma_of_a_colour_picture() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, config) = random_float("random-x2-c8-gray");
    let out = dir.path().join("g.npy");
    assert_ok(&autoscaler(&[
        "extract",
        test_image("coffee.png").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--float",
        "--weights",
        weights.to_str().unwrap(),
    ]));
    let bytes = std::fs::read(&out).unwrap();
    let (_, shape, offset) = npy_header(&bytes);
    assert_eq!(shape, vec![29, 37, 8]);
    let image = image::open(test_image("coffee.png")).unwrap().to_rgb8();
    let luma: Vec<u8> = image
        .pixels()
        .map(|p| autoscaler::numerics::luma(p.0[0], p.0[1], p.0[2]))
        .collect();
    let model = FloatModel::load(&weights, &config).unwrap();
    let expected = Reference::new(&model)
        .run(ReferenceImage {
            width: 37,
            height: 29,
            channels: 1,
            pixels: &luma,
        })
        .unwrap();
    let got: Vec<f32> = bytes[offset..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(got, expected.descriptors.data);
}

#[test]
fn default_model_is_the_embedded_one() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a.npy");
    let run = autoscaler(&[
        "extract",
        test_image("coffee.png").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    match autoscaler_tools::cli::embedded::EMBEDDED_BLOB {
        Some(_) => {
            assert_ok(&run);
            let bytes = std::fs::read(&out).unwrap();
            let (descr, shape, offset) = npy_header(&bytes);
            assert_eq!(descr, "|i1");
            assert_eq!(&shape[..2], &[29, 37]);
            // The embedded default (autoscaler-mid-c64) normalises its descriptors
            // (NUMERICS.md §12), so the printed step is the output's 1/127 and every
            // pixel has unit length up to the rounding of its components.
            let stderr = String::from_utf8_lossy(&run.stderr);
            assert!(
                stderr.contains(&format!("(real value = {:e} · q)", 1.0f32 / 127.0)),
                "{stderr}"
            );
            for px in bytes[offset..].chunks_exact(shape[2]) {
                let norm2: i32 = px.iter().map(|&b| i32::from(b as i8).pow(2)).sum();
                assert!(
                    (127 * 127 - 700..=127 * 127 + 700).contains(&norm2),
                    "{norm2}"
                );
            }
        }
        None => {
            assert_fails_with(&run, "embeds no quantized model");
            assert!(!out.exists());
        }
    }
}

#[test]
fn error_cases_leave_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a.npy");
    let out_s = out.to_str().unwrap();
    let blob = random_blob().to_str().unwrap().to_string();
    let image = test_image("coffee.png");
    let image_s = image.to_str().unwrap();

    let missing = dir.path().join("missing.png");
    assert_fails_with(
        &autoscaler(&[
            "extract",
            missing.to_str().unwrap(),
            "-o",
            out_s,
            "--model",
            &blob,
        ]),
        "missing.png",
    );
    let text = dir.path().join("notes.png");
    std::fs::write(&text, "not a picture").unwrap();
    assert_fails_with(
        &autoscaler(&[
            "extract",
            text.to_str().unwrap(),
            "-o",
            out_s,
            "--model",
            &blob,
        ]),
        "notes.png",
    );
    let deep = dir.path().join("deep.png");
    image::DynamicImage::ImageRgb16(image::ImageBuffer::new(4, 4))
        .save(&deep)
        .unwrap();
    assert_fails_with(
        &autoscaler(&[
            "extract",
            deep.to_str().unwrap(),
            "-o",
            out_s,
            "--model",
            &blob,
        ]),
        "8-bit",
    );
    let wrong_ext = dir.path().join("a.txt");
    assert_fails_with(
        &autoscaler(&[
            "extract",
            image_s,
            "-o",
            wrong_ext.to_str().unwrap(),
            "--model",
            &blob,
        ]),
        ".npy",
    );
    let no_dir = dir.path().join("no/such/dir/a.npy");
    assert_fails_with(
        &autoscaler(&[
            "extract",
            image_s,
            "-o",
            no_dir.to_str().unwrap(),
            "--model",
            &blob,
        ]),
        "does not exist",
    );
    let bad_blob = dir.path().join("bad.asq");
    std::fs::write(&bad_blob, b"ASCALER\0 truncated").unwrap();
    assert_fails_with(
        &autoscaler(&[
            "extract",
            image_s,
            "-o",
            out_s,
            "--model",
            bad_blob.to_str().unwrap(),
        ]),
        "bad",
    );
    let (weights, config) = random_float("random-single-c8");
    assert_fails_with(
        &autoscaler(&[
            "extract",
            image_s,
            "-o",
            out_s,
            "--attention",
            dir.path().join("att.png").to_str().unwrap(),
            "--float",
            "--weights",
            weights.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
        ]),
        "attention",
    );
    assert_fails_with(
        &autoscaler(&[
            "extract", image_s, "-o", out_s, "--model", &blob, "--tile", "0",
        ]),
        "--tile",
    );
    // Usage errors are clap's (status 2).
    assert_eq!(autoscaler(&["extract", image_s]).status.code(), Some(2));
    let leftovers: Vec<String> = files_in(dir.path())
        .into_iter()
        .filter(|f| !["notes.png", "deep.png", "bad.asq"].contains(&f.as_str()))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

/// `AUTOSCALER_KERNEL` forces each conv kernel this CPU runs (VNNI where cpuid has it), and
/// every one writes the same bytes; an unknown name is refused before anything is written.
#[test]
fn every_forced_kernel_writes_the_same_npy() {
    let dir = tempfile::tempdir().unwrap();
    let blob = repo().join("model-weights/autoscaler-x4-c32.asq");
    let image = test_image("astronaut.png");
    let mut outputs = Vec::new();
    for kernel in autoscaler::conv::ConvKernel::available() {
        let out = dir.path().join(format!("{}.npy", kernel.name()));
        let run = std::process::Command::new(env!("CARGO_BIN_EXE_autoscaler"))
            .args([
                "extract",
                image.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
            ])
            .args(["--model", blob.to_str().unwrap(), "--tile", "16"])
            .env("AUTOSCALER_KERNEL", kernel.name())
            .output()
            .unwrap();
        assert_ok(&run);
        outputs.push((kernel.name(), std::fs::read(&out).unwrap()));
    }
    for (name, bytes) in &outputs[1..] {
        assert!(
            bytes == &outputs[0].1,
            "{name} differs from {}",
            outputs[0].0
        );
    }
    let out = dir.path().join("bad.npy");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_autoscaler"))
        .args([
            "extract",
            image.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ])
        .env("AUTOSCALER_KERNEL", "neon")
        .output()
        .unwrap();
    assert_fails_with(&run, "AUTOSCALER_KERNEL=neon");
    assert!(!out.exists());
}

/// `--threads` splits the tile rows between threads; every count writes the same bytes, and 0
/// is refused.
#[test]
fn every_thread_count_writes_the_same_npy() {
    let dir = tempfile::tempdir().unwrap();
    let blob = repo().join("model-weights/autoscaler-x4-c32.asq");
    let image = test_image("astronaut.png");
    let mut outputs = Vec::new();
    for threads in ["1", "2", "3"] {
        let out = dir.path().join(format!("t{threads}.npy"));
        assert_ok(&autoscaler(&[
            "extract",
            image.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--model",
            blob.to_str().unwrap(),
            "--tile",
            "16",
            "--threads",
            threads,
        ]));
        outputs.push(std::fs::read(&out).unwrap());
    }
    assert!(outputs.iter().all(|o| o == &outputs[0]));
    let out = dir.path().join("zero.npy");
    let run = autoscaler(&[
        "extract",
        image.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--threads",
        "0",
    ]);
    assert_fails_with(&run, "--threads must be at least 1");
    assert!(!out.exists());
}

/// A truncated JPEG's decoder error ended in a newline, so stderr had two lines (found by
/// `tools/examples/soak.rs`): every failure is exactly one line, whatever the decoder says.
#[test]
fn truncated_jpeg_fails_with_exactly_one_line() {
    use image::ImageEncoder;
    let dir = tempfile::tempdir().unwrap();
    let (rgb, w, h) = astronaut_rgb();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
        .write_image(&rgb, w as u32, h as u32, image::ExtendedColorType::Rgb8)
        .unwrap();
    let input = dir.path().join("a.jpg");
    let out = dir.path().join("a.npy");
    let mut cuts: Vec<usize> = (1..12).map(|k| k * jpeg.len() / 12).collect();
    cuts.extend([2, 20, 100, 200, 400]);
    let mut failures = 0;
    for cut in cuts {
        std::fs::write(&input, &jpeg[..cut]).unwrap();
        let run = autoscaler(&[
            "extract",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--model",
            random_blob().to_str().unwrap(),
        ]);
        let stderr = String::from_utf8_lossy(&run.stderr);
        if run.status.success() {
            // The decoder fills a picture cut inside its last scans: a valid run.
            std::fs::remove_file(&out).unwrap();
            continue;
        }
        failures += 1;
        assert_eq!(run.status.code(), Some(1), "cut {cut}: {stderr}");
        assert!(stderr.starts_with("autoscaler: "), "cut {cut}: {stderr:?}");
        assert_eq!(stderr.matches('\n').count(), 1, "cut {cut}: {stderr:?}");
        assert!(stderr.ends_with('\n'), "cut {cut}: {stderr:?}");
        assert!(!out.exists(), "cut {cut}");
    }
    assert!(failures >= 5, "{failures} cuts failed");
}
