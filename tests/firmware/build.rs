//! Build script: puts memory.x on the linker path, turns the test image into the raw pixels the
//! model takes (RGB, or luma for a gray model, NUMERICS.md §1) in OUT_DIR, and computes on the
//! host, with the engine itself, the exact scratch size of the run (OUT_DIR/config.rs).
//!
//! Inputs (environment, read at build time; relative paths are from the repository root):
//! - `AUTOSCALER_FW_MODEL`: the quantized model blob to embed; default: the shipped
//!   `model-weights/autoscaler-mcu-c32.asq`, else the random-init test blob
//!   `tests/data/random/random-x4-c8.asq`.
//! - `AUTOSCALER_FW_IMAGE`: the PNG to embed (8-bit RGB); default
//!   `tests/data/images/astronaut.png` (64×48).
//! - `AUTOSCALER_FW_TILE`: edge of the square output tiles; default 16.
//! - `AUTOSCALER_FW_STREAM`: `BANDxSTRIP` runs the streamed schedule
//!   (`ExtractConfig::streamed`) instead of tiles; default unset.
use std::env;
use std::fs;
use std::path::{Path, PathBuf};

use autoscaler::conv::ConvKernel;
use autoscaler::numerics::luma;
use autoscaler::{prepared_len, ExtractConfig, InputKind, Model, Plan};

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    let manifest = PathBuf::from(env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let repo = manifest
        .join("../..")
        .canonicalize()
        .expect("repository root");

    fs::copy(manifest.join("memory.x"), out.join("memory.x")).expect("copy memory.x");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");

    println!("cargo:rerun-if-env-changed=AUTOSCALER_FW_MODEL");
    let model_path = match env::var_os("AUTOSCALER_FW_MODEL") {
        Some(p) if !p.is_empty() => existing(&repo, "AUTOSCALER_FW_MODEL", Path::new(&p)),
        _ => default_model(&repo),
    };
    let blob = fs::read(&model_path)
        .unwrap_or_else(|e| fail(&format!("cannot read {}: {e}", model_path.display())));
    let model =
        Model::parse(&blob).unwrap_or_else(|e| fail(&format!("{}: {e}", model_path.display())));

    let image_path = input_path(
        &repo,
        "AUTOSCALER_FW_IMAGE",
        "tests/data/images/astronaut.png",
    );
    let (width, height, rgb) = decode_rgb8(&image_path);
    let (pixels, format) = match model.input() {
        InputKind::Rgb => (rgb, "Rgb8"),
        InputKind::Gray => (
            rgb.chunks_exact(3)
                .map(|p| luma(p[0], p[1], p[2]))
                .collect(),
            "Gray8",
        ),
    };
    fs::write(out.join("image.raw"), &pixels).expect("write image.raw");

    println!("cargo:rerun-if-env-changed=AUTOSCALER_FW_TILE");
    let tile: usize = match env::var("AUTOSCALER_FW_TILE") {
        Ok(t) if !t.is_empty() => t.parse().ok().filter(|&t| t > 0).unwrap_or_else(|| {
            fail(&format!(
                "AUTOSCALER_FW_TILE: not a positive integer: {t:?}"
            ))
        }),
        _ => 16,
    };
    println!("cargo:rerun-if-env-changed=AUTOSCALER_FW_STREAM");
    let stream: Option<(usize, usize)> = match env::var("AUTOSCALER_FW_STREAM") {
        Ok(v) if !v.is_empty() => Some(
            v.split_once('x')
                .and_then(|(b, s)| Some((b.parse().ok()?, s.parse().ok()?)))
                .filter(|&(b, s): &(usize, usize)| b > 0 && s > 0)
                .unwrap_or_else(|| {
                    fail(&format!(
                        "AUTOSCALER_FW_STREAM: not BANDxSTRIP with positive numbers: {v:?}"
                    ))
                }),
        ),
        _ => None,
    };
    let config = match stream {
        Some((band, strip)) => ExtractConfig::streamed(band, strip),
        None => ExtractConfig::new(tile, tile),
    };
    // The plan's scratch, what the firmware's prepared run takes and checks on the target
    // (`scratch_len` adds the host kernel's packing space for unprepared runs).
    let scratch = Plan::new(&model, width, height, &config)
        .map(|p| p.scratch_len())
        .unwrap_or_else(|e| fail(&format!("scratch_len: {e}")));
    // The kernel `ConvKernel::detect` picks on Cortex-M.
    let prepared = prepared_len(&model, ConvKernel::Pairs);

    println!(
        "cargo:rustc-env=AUTOSCALER_FW_MODEL_PATH={}",
        model_path.display()
    );
    let config = format!(
        "/// Width of the embedded test image ({image}).\n\
         pub const WIDTH: usize = {width};\n\
         /// Height of the embedded test image.\n\
         pub const HEIGHT: usize = {height};\n\
         /// Pixel format the model takes.\n\
         pub const FORMAT: autoscaler::PixelFormat = autoscaler::PixelFormat::{format};\n\
         /// Edge of the square output tiles.\n\
         pub const TILE: usize = {tile};\n\
         /// `Some((band, strip))`: the streamed schedule instead of tiles.\n\
         pub const STREAM: Option<(usize, usize)> = {stream:?};\n\
         /// `scratch_len` of this model, image size and tile, computed on the host.\n\
         pub const SCRATCH_LEN: usize = {scratch};\n\
         /// `prepared_len` of this model for `ConvKernel::Pairs`, in i64 words.\n\
         pub const PREPARED_LEN: usize = {prepared};\n\
         /// The embedded model's file name.\n\
         pub const MODEL_NAME: &str = {name:?};\n",
        image = image_path.display(),
        name = model_path
            .file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default(),
    );
    fs::write(out.join("config.rs"), config).expect("write config.rs");
}

/// The default model, chosen as tools/build.rs and run.sh choose it: the shipped
/// `model-weights/autoscaler-mcu-c32.asq`, else the random-init test blob
/// `tests/data/random/random-x4-c8.asq` (with a warning).
fn default_model(repo: &Path) -> PathBuf {
    let shipped = repo.join("model-weights/autoscaler-mcu-c32.asq");
    let test = repo.join("tests/data/random/random-x4-c8.asq");
    println!("cargo:rerun-if-changed={}", shipped.display());
    println!("cargo:rerun-if-changed={}", test.display());
    if shipped.is_file() {
        shipped
    } else if test.is_file() {
        println!(
            "cargo:warning=no shipped {} yet: embedding the random-init test blob",
            shipped.display()
        );
        test
    } else {
        fail(&format!(
            "no model: neither {} nor {} exists; set AUTOSCALER_FW_MODEL",
            shipped.display(),
            test.display()
        ))
    }
}

/// The path named by environment variable `var`, or `default` when it is unset or empty.
fn input_path(repo: &Path, var: &str, default: &str) -> PathBuf {
    println!("cargo:rerun-if-env-changed={var}");
    match env::var_os(var) {
        Some(p) if !p.is_empty() => existing(repo, var, Path::new(&p)),
        _ => existing(repo, var, Path::new(default)),
    }
}

/// `path` (relative to the repository root if relative), made absolute; fails if it is missing.
fn existing(repo: &Path, var: &str, path: &Path) -> PathBuf {
    let path = repo.join(path);
    let path = path
        .canonicalize()
        .unwrap_or_else(|e| fail(&format!("{var}: cannot open {}: {e}", path.display())));
    println!("cargo:rerun-if-changed={}", path.display());
    path
}

/// Decodes an 8-bit RGB PNG into row-major RGB bytes.
fn decode_rgb8(path: &Path) -> (usize, usize, Vec<u8>) {
    let file = fs::File::open(path)
        .unwrap_or_else(|e| fail(&format!("cannot open {}: {e}", path.display())));
    let decoder = png::Decoder::new(std::io::BufReader::new(file));
    let mut reader = decoder
        .read_info()
        .unwrap_or_else(|e| fail(&format!("{}: not a PNG: {e}", path.display())));
    let size = reader
        .output_buffer_size()
        .unwrap_or_else(|| fail(&format!("{}: image too large", path.display())));
    let mut buf = vec![0; size];
    let info = reader
        .next_frame(&mut buf)
        .unwrap_or_else(|e| fail(&format!("{}: cannot decode: {e}", path.display())));
    if info.color_type != png::ColorType::Rgb || info.bit_depth != png::BitDepth::Eight {
        fail(&format!(
            "{}: need 8-bit RGB, found {:?} {:?}",
            path.display(),
            info.color_type,
            info.bit_depth
        ));
    }
    let (w, h) = (info.width as usize, info.height as usize);
    buf.truncate(w * h * 3);
    (w, h, buf)
}

fn fail(msg: &str) -> ! {
    eprintln!("firmware build: {msg}");
    std::process::exit(1);
}
