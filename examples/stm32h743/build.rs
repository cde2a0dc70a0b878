//! Build script: puts memory.x on the linker path and computes on the host, with the engine
//! itself, what the firmware's statics must hold for the embedded model at the camera's
//! 160×120 (OUT_DIR/config.rs): the plan's scratch, the prepared tables and the blob's length.
//! The engine reads the camera's RGB565 frame in place, so the model must take RGB.
//!
//! The model is the shipped `model-weights/autoscaler-mcu-c32.asq` (tests/firmware/MODELS.md);
//! `AUTOSCALER_STM32_MODEL` (a path, relative to the repository root if relative) embeds
//! another.
use std::env;
use std::fs;
use std::path::PathBuf;

use autoscaler::conv::ConvKernel;
use autoscaler::{prepared_len, ExtractConfig, InputKind, Model, Plan};

/// The camera frame the firmware configures (OV7725 QQVGA) and the streamed schedule of
/// tests/firmware/MODELS.md at this size: full-width bands, one-row strips.
const WIDTH: usize = 160;
const HEIGHT: usize = 120;
const BAND: usize = WIDTH;
const STRIP: usize = 1;

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    let manifest = PathBuf::from(env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let repo = manifest.join("../..");

    fs::copy(manifest.join("memory.x"), out.join("memory.x")).expect("copy memory.x");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");

    println!("cargo:rerun-if-env-changed=AUTOSCALER_STM32_MODEL");
    let model_path = match env::var_os("AUTOSCALER_STM32_MODEL") {
        Some(p) if !p.is_empty() => repo.join(p),
        _ => repo.join("model-weights/autoscaler-mcu-c32.asq"),
    };
    let model_path = model_path
        .canonicalize()
        .unwrap_or_else(|e| fail(&format!("{}: {e}", model_path.display())));
    println!("cargo:rerun-if-changed={}", model_path.display());
    let blob = fs::read(&model_path)
        .unwrap_or_else(|e| fail(&format!("cannot read {}: {e}", model_path.display())));
    let model =
        Model::parse(&blob).unwrap_or_else(|e| fail(&format!("{}: {e}", model_path.display())));

    let config = ExtractConfig::streamed(BAND, STRIP);
    let scratch = Plan::new(&model, WIDTH, HEIGHT, &config)
        .map(|p| p.scratch_len())
        .unwrap_or_else(|e| fail(&format!("plan at {WIDTH}x{HEIGHT}: {e}")));
    // The kernel `ConvKernel::detect` picks on Cortex-M.
    let prepared = prepared_len(&model, ConvKernel::Pairs);
    if model.input() != InputKind::Rgb {
        fail(&format!(
            "{}: a gray model; the firmware hands the camera's RGB565 frame to the engine as it is, which an RGB model reads",
            model_path.display()
        ));
    }

    println!(
        "cargo:rustc-env=AUTOSCALER_STM32_MODEL_PATH={}",
        model_path.display()
    );
    let config = format!(
        "/// Camera frame width (OV7725 QQVGA).\n\
         pub const WIDTH: usize = {WIDTH};\n\
         /// Camera frame height.\n\
         pub const HEIGHT: usize = {HEIGHT};\n\
         /// Streamed schedule: band width.\n\
         pub const BAND: usize = {BAND};\n\
         /// Streamed schedule: strip height.\n\
         pub const STRIP: usize = {STRIP};\n\
         /// The embedded model's length in bytes.\n\
         pub const MODEL_LEN: usize = {model_len};\n\
         /// `Plan::scratch_len` of this model, size and schedule, computed on the host.\n\
         pub const SCRATCH_LEN: usize = {scratch};\n\
         /// `prepared_len` of this model for `ConvKernel::Pairs`, in i64 words.\n\
         pub const PREPARED_LEN: usize = {prepared};\n",
        model_len = blob.len(),
    );
    fs::write(out.join("config.rs"), config).expect("write config.rs");
}

fn fail(msg: &str) -> ! {
    eprintln!("stm32h743 build: {msg}");
    std::process::exit(1);
}
