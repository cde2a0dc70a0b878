//! Prints the digest (`autoscaler::digest`) of the int8 descriptor map of one image: the host
//! side of the firmware's bit-exactness check (tests/firmware/run.sh).
//!
//! ```text
//! cargo run --release --example digest -- MODEL.asq IMAGE.png [--tile N] [--pixels OUT.raw]
//! ```
//!
//! The map is extracted into a full buffer (untiled unless `--tile N` is given) and hashed with
//! [`autoscaler::digest::digest_map`] — a different path from the firmware's streaming
//! [`autoscaler::digest::DigestSink`], so both the tiling and the sink are checked. A gray model
//! gets the image's luma (NUMERICS.md §1).
//!
//! Prints `digest: <16 hex digits>`, then the image size, channels, scratch bytes and MACs.
//! `--pixels OUT.raw` also writes the pixels the engine read (packed RGB, or luma for a gray
//! model), for a test in another language to run the same image (tools/scripts/capi-test.sh).
//! Any bad input: one line on stderr, exit code 1.

use std::process::ExitCode;

use autoscaler::digest::digest_map;
use autoscaler::numerics::luma;
use autoscaler::{
    extract_into, scratch_len, ExtractConfig, ImageView, InputKind, Model, PixelFormat, Plan,
};

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("digest: {message}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: digest MODEL.asq IMAGE.png [--tile N] [--pixels OUT.raw]";
    let (model_path, image_path) = match args.as_slice() {
        [m, i, ..] => (m, i),
        _ => return Err(usage.to_string()),
    };
    let (mut tile, mut pixels_out) = (None, None);
    let mut rest = args[2..].iter();
    while let Some(flag) = rest.next() {
        let value = rest.next().ok_or_else(|| usage.to_string())?;
        match flag.as_str() {
            "--tile" => {
                let n: usize = value
                    .parse()
                    .ok()
                    .filter(|&n| n > 0)
                    .ok_or_else(|| format!("--tile needs a positive integer, got {value:?}"))?;
                tile = Some(n);
            }
            "--pixels" => pixels_out = Some(value),
            _ => return Err(usage.to_string()),
        }
    }

    let blob = std::fs::read(model_path).map_err(|e| format!("cannot read {model_path}: {e}"))?;
    let model = Model::parse(&blob).map_err(|e| format!("{model_path}: {e}"))?;
    let rgb = image::open(image_path)
        .map_err(|e| format!("cannot read image {image_path}: {e}"))?
        .to_rgb8();
    let (width, height) = (rgb.width() as usize, rgb.height() as usize);
    let (pixels, format) = match model.input() {
        InputKind::Rgb => (rgb.into_raw(), PixelFormat::Rgb8),
        InputKind::Gray => (
            rgb.pixels().map(|p| luma(p[0], p[1], p[2])).collect(),
            PixelFormat::Gray8,
        ),
    };
    if let Some(path) = pixels_out {
        std::fs::write(path, &pixels).map_err(|e| format!("cannot write {path}: {e}"))?;
    }
    let image = ImageView::packed(&pixels, width, height, format)
        .map_err(|e| format!("{image_path}: {e}"))?;

    let config = match tile {
        Some(n) => ExtractConfig::new(n, n),
        None => ExtractConfig::untiled(),
    };
    let plan = Plan::new(&model, width, height, &config).map_err(|e| e.to_string())?;
    let channels = model.descriptor_channels();
    // `extract_into` is unprepared: the plan's scratch and the kernel's packing space.
    let mut scratch =
        vec![0i8; scratch_len(&model, width, height, &config).map_err(|e| e.to_string())?];
    let mut descriptors = vec![0i8; width * height * channels];
    extract_into(
        &model,
        &image,
        &config,
        &mut scratch,
        &mut descriptors,
        None,
    )
    .map_err(|e| format!("extraction failed: {e}"))?;

    println!("digest: {:016x}", digest_map(&descriptors, width, channels));
    println!("image: {width}x{height}");
    println!("channels: {channels}");
    println!("bytes_per_pixel: {}", format.bytes_per_pixel());
    println!("scratch_bytes: {}", plan.scratch_len());
    println!("macs: {}", plan.macs().tiled);
    Ok(())
}
