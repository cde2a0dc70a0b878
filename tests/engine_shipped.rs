//! The shipped models: every `model-weights/NAME.asq` parses, and its int8 descriptors of the
//! committed test images hash to the digests pinned in `model-weights/NAME.digests` (written by
//! `tools/scripts/ship-model.sh`), untiled and tiled alike. A change in the numerics, the tiling
//! or the blob shows up here; the firmware run (tests/firmware/run.sh) reproduces the same
//! digests on Cortex-M.

mod engine_common;

use std::path::{Path, PathBuf};

use autoscaler::conv::ConvKernel;
use autoscaler::digest::digest_map;
use autoscaler::digest::DigestSink;
use autoscaler::numerics::luma;
use autoscaler::{
    extract_prepared, prepared_len, scratch_len, ExtractConfig, ImageView, InputKind, Model,
    PixelFormat, Plan, Prepared,
};
use engine_common::run_engine;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn shipped_blobs() -> Vec<PathBuf> {
    let mut blobs: Vec<PathBuf> = std::fs::read_dir(root().join("model-weights"))
        .expect("model-weights/ exists")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "asq"))
        .collect();
    blobs.sort();
    blobs
}

fn view_of(model: &Model, image: &Path) -> (Vec<u8>, usize, usize, PixelFormat) {
    let rgb = image::open(image).expect("test image").to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let pixels: Vec<u8> = match model.input() {
        InputKind::Rgb => rgb.into_raw(),
        InputKind::Gray => rgb.pixels().map(|p| luma(p[0], p[1], p[2])).collect(),
    };
    let format = match model.input() {
        InputKind::Rgb => PixelFormat::Rgb8,
        InputKind::Gray => PixelFormat::Gray8,
    };
    (pixels, w, h, format)
}

fn digest(model: &Model, image: &Path, tile: usize) -> u64 {
    let (pixels, w, h, format) = view_of(model, image);
    let view = ImageView::packed(&pixels, w, h, format).unwrap();
    let config = if tile == 0 {
        ExtractConfig::untiled()
    } else {
        ExtractConfig::new(tile, tile)
    };
    let (descriptors, _) = run_engine(model, &view, &config, false);
    digest_map(&descriptors, w, model.descriptor_channels())
}

#[test]
fn the_x4_model_is_shipped() {
    assert!(
        root().join("model-weights/autoscaler-x4-c32.asq").is_file(),
        "model-weights/autoscaler-x4-c32.asq is missing (tools/scripts/ship-model.sh makes it)"
    );
}

#[test]
fn shipped_blobs_reproduce_their_pinned_digests() {
    for blob_path in shipped_blobs() {
        let blob = std::fs::read(&blob_path).unwrap();
        let model = Model::parse(&blob)
            .unwrap_or_else(|e| panic!("{} does not parse: {e}", blob_path.display()));
        let pins_path = blob_path.with_extension("digests");
        let pins = std::fs::read_to_string(&pins_path)
            .unwrap_or_else(|e| panic!("{}: {e}", pins_path.display()));
        let mut checked = 0;
        for line in pins
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        {
            let fields: Vec<&str> = line.split_whitespace().collect();
            let [image, tile, expected] = fields[..] else {
                panic!("{}: malformed line {line:?}", pins_path.display());
            };
            let tile: usize = tile.parse().unwrap();
            let expected = u64::from_str_radix(expected, 16).unwrap();
            let actual = digest(&model, &root().join(image), tile);
            assert_eq!(
                actual,
                expected,
                "{} on {image} with tile {tile}: digest {actual:016x}, pinned {expected:016x}",
                blob_path.display()
            );
            checked += 1;
        }
        assert!(checked >= 2, "{}: no digests pinned", pins_path.display());
    }
}

/// Every kernel this CPU runs, with the model prepared once for it (`autoscaler::prepare`):
/// the pinned bytes on 16×16 tiles, where an unprepared VNNI kernel would pack each layer for
/// every tile and scale.
#[test]
fn prepared_models_reproduce_the_pinned_digests_with_every_kernel() {
    let image = "tests/data/images/astronaut.png";
    for blob_path in shipped_blobs() {
        let blob = std::fs::read(&blob_path).unwrap();
        let model = Model::parse(&blob).unwrap();
        let pins = std::fs::read_to_string(blob_path.with_extension("digests")).unwrap();
        let expected = pins
            .lines()
            .find_map(|l| l.strip_prefix(&format!("{image} 16 ")))
            .map(|d| u64::from_str_radix(d.trim(), 16).unwrap())
            .expect("a 16x16 pin for astronaut.png");
        let (pixels, w, h, format) = view_of(&model, &root().join(image));
        let view = ImageView::packed(&pixels, w, h, format).unwrap();
        let config = ExtractConfig::new(16, 16);
        let mut scratch = vec![0i8; scratch_len(&model, w, h, &config).unwrap()];
        for kernel in ConvKernel::available() {
            let mut memory = vec![0i64; prepared_len(&model, kernel)];
            let prepared = Prepared::new(&model, kernel, &mut memory).unwrap();
            let mut sink = DigestSink::new(w);
            extract_prepared(&prepared, &view, &config, &mut scratch, &mut sink).unwrap();
            assert_eq!(
                sink.value(),
                expected,
                "{} prepared for {kernel:?}",
                blob_path.display()
            );
        }
    }
}

/// The streamed schedule (full-width bands, 1-row strips) of every shipped model gives the
/// pinned bytes, and the MCU model's scratch is what its waves size (the rings hold what their
/// consumers still read; `src/plan/stream.rs`): exact figures, so that a scheduling change that
/// sizes rings for a strip's whole lookahead again shows up here and in tests/firmware/MODELS.md.
#[test]
fn streamed_runs_reproduce_the_pins_and_the_mcu_scratch() {
    for blob_path in shipped_blobs() {
        let blob = std::fs::read(&blob_path).unwrap();
        let model = Model::parse(&blob).unwrap();
        let pins = std::fs::read_to_string(blob_path.with_extension("digests")).unwrap();
        let image = "tests/data/images/coffee.png";
        let expected = pins
            .lines()
            .find_map(|l| l.strip_prefix(&format!("{image} 0 ")))
            .map(|d| u64::from_str_radix(d.trim(), 16).unwrap())
            .expect("an untiled pin for coffee.png");
        let (pixels, w, h, format) = view_of(&model, &root().join(image));
        let view = ImageView::packed(&pixels, w, h, format).unwrap();
        for config in [
            ExtractConfig::streamed(w, 1),
            ExtractConfig::streamed(24, 3),
        ] {
            let (descriptors, _) = run_engine(&model, &view, &config, false);
            assert_eq!(
                digest_map(&descriptors, w, model.descriptor_channels()),
                expected,
                "{} streamed {config:?}",
                blob_path.display()
            );
        }
    }
    let blob = std::fs::read(root().join("model-weights/autoscaler-mcu-c32.asq")).unwrap();
    let model = Model::parse(&blob).unwrap();
    for ((w, h), bytes) in [
        ((64, 48), 109_360),
        ((160, 120), 287_480),
        ((640, 480), 1_157_600),
    ] {
        // The plan's scratch, what the firmware's prepared runs take (`scratch_len` adds this
        // CPU's vector-kernel packing space for unprepared runs).
        assert_eq!(
            Plan::new(&model, w, h, &ExtractConfig::streamed(w, 1)).map(|p| p.scratch_len()),
            Ok(bytes),
            "mcu-c32 streamed at {w}x{h}"
        );
        // The ring report adds up to the rings' part of the scratch, scale by scale.
        let plan = Plan::new(&model, w, h, &ExtractConfig::streamed(w, 1)).unwrap();
        let ops = model.graph().ops().len();
        for k in 0..model.scales().len() {
            let rings: usize = plan.level_ring(k).unwrap().bytes
                + (0..ops)
                    .map(|i| plan.op_ring(k, i).unwrap().bytes)
                    .sum::<usize>();
            assert_eq!(
                rings,
                plan.scratch_layout().streams[k],
                "scale {k} at {w}x{h}"
            );
        }
        assert_eq!(plan.op_ring(0, ops), None);
        assert_eq!(plan.level_ring(model.scales().len()), None);
    }
    // At 160×120 the feature net's output F at scale 0 waits 10 rows for the attention net's
    // lookahead, the skip e0b0pw (op 3) 19 rows for the decoder: the report names them.
    let plan = Plan::new(&model, 160, 120, &ExtractConfig::streamed(160, 1)).unwrap();
    assert_eq!(plan.op_ring(0, 22).map(|r| r.rows), Some(10));
    assert_eq!(plan.op_ring(0, 3).map(|r| r.rows), Some(19));
    // `full` (op 0) reads only the level, so it runs on demand (`Graph::on_demand`): one row,
    // where computed as soon as the level held its rows it waited 8 for the decoder.
    assert_eq!(model.graph().on_demand(0), Some(22));
    assert_eq!(plan.op_ring(0, 0).map(|r| r.rows), Some(1));
    let tiled = Plan::new(&model, 160, 120, &ExtractConfig::new(16, 16)).unwrap();
    assert_eq!(tiled.level_ring(0), None);
    assert_eq!(tiled.op_ring(0, 0), None);
}

/// An RGB565 picture read in place (`PixelFormat::Rgb565Le` / `Rgb565Be`, as a camera's DMA
/// leaves it) gives the descriptors of its NUMERICS §1 expansion to RGB8, byte for byte: every
/// RGB model, untiled, tiled and streamed, packed and with a padded stride (the MCU model reads
/// the picture's statistics for §13 as well).
#[test]
fn rgb565_views_read_as_their_rgb8_expansion() {
    let image = image::open(root().join("tests/data/images/coffee.png"))
        .expect("test image")
        .to_rgb8();
    let (w, h) = (image.width() as usize, image.height() as usize);
    let words: Vec<u16> = image
        .pixels()
        .map(|p| (u16::from(p[0] >> 3) << 11) | (u16::from(p[1] >> 2) << 5) | u16::from(p[2] >> 3))
        .collect();
    let expanded: Vec<u8> = words
        .iter()
        .flat_map(|&v| (0..3).map(move |ch| autoscaler::numerics::rgb565_channel(v, ch)))
        .collect();
    let pad = 6;
    let encode = |big_endian: bool, stride: usize| -> Vec<u8> {
        let mut out = vec![0xa5u8; stride * h];
        for (y, row) in words.chunks_exact(w).enumerate() {
            for (x, &v) in row.iter().enumerate() {
                let b = if big_endian {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                };
                out[y * stride + 2 * x..y * stride + 2 * x + 2].copy_from_slice(&b);
            }
        }
        out
    };
    for blob_path in shipped_blobs() {
        let blob = std::fs::read(&blob_path).unwrap();
        let model = Model::parse(&blob).unwrap();
        if model.input() != InputKind::Rgb {
            continue;
        }
        let reference = ImageView::packed(&expanded, w, h, PixelFormat::Rgb8).unwrap();
        for config in [
            ExtractConfig::untiled(),
            ExtractConfig::new(16, 16),
            ExtractConfig::streamed(w, 1),
        ] {
            let (expected, _) = run_engine(&model, &reference, &config, false);
            for (format, big_endian) in [
                (PixelFormat::Rgb565Le, false),
                (PixelFormat::Rgb565Be, true),
            ] {
                for stride in [2 * w, 2 * w + pad] {
                    let bytes = encode(big_endian, stride);
                    let view = ImageView::new(&bytes, w, h, stride, format).unwrap();
                    let (got, _) = run_engine(&model, &view, &config, false);
                    assert!(
                        got == expected,
                        "{} {format:?} stride {stride} {config:?}",
                        blob_path.display()
                    );
                }
            }
        }
    }
}
