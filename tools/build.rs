//! Embeds the default model into the `autoscaler` binary.
//!
//! The quantized blob is the shipped `model-weights/autoscaler-mid-c64.asq` (the best model at
//! or under 26,000 MACs per pixel on the real-pair validation, MODEL_CARD.md; the firmware
//! example runs the MCU model instead, `tests/firmware/`). While it does not
//! exist yet (it is produced by training + `convert-weights`), the build falls back to the
//! only `model-weights/*.asq`, then to the random-init test blob
//! `tests/data/random/random-x4-c8.asq`, with a cargo warning; if none exists the binary has no
//! embedded model and asks for `--model`. The float model embedded for `--float` is the
//! `.safetensors` + `.json` beside the chosen blob (same stem), when both exist.
//! `AUTOSCALER_EMBED_MODEL=PATH.asq` overrides the choice.

use std::env;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

const SHIPPED_STEM: &str = "autoscaler-mid-c64";
const TEST_STEM: &str = "tests/data/random/random-x4-c8";

fn sibling(blob: &Path, extension: &str) -> Option<PathBuf> {
    let path = blob.with_extension(extension);
    path.is_file().then_some(path)
}

fn choose_blob(root: &Path) -> Option<(PathBuf, bool)> {
    if let Ok(path) = env::var("AUTOSCALER_EMBED_MODEL") {
        return Some((PathBuf::from(path), true));
    }
    let weights = root.join("model-weights");
    let shipped = weights.join(format!("{SHIPPED_STEM}.asq"));
    if shipped.is_file() {
        return Some((shipped, true));
    }
    let mut blobs: Vec<PathBuf> = fs::read_dir(&weights)
        .into_iter()
        .flatten()
        .flatten()
        .map(|entry| entry.path())
        .filter(|path| path.extension().is_some_and(|e| e == "asq"))
        .collect();
    blobs.sort();
    if let Some(first) = blobs.into_iter().next() {
        return Some((first, true));
    }
    let test = root.join(format!("{TEST_STEM}.asq"));
    test.is_file().then_some((test, false))
}

fn literal(path: &Path) -> String {
    format!("{:?}", path.display().to_string())
}

fn main() {
    let manifest = PathBuf::from(env::var("CARGO_MANIFEST_DIR").expect("set by cargo"));
    let root = manifest
        .parent()
        .expect("tools/ is inside the workspace")
        .to_path_buf();
    println!("cargo:rerun-if-env-changed=AUTOSCALER_EMBED_MODEL");
    println!(
        "cargo:rerun-if-changed={}",
        root.join("model-weights").display()
    );
    println!(
        "cargo:rerun-if-changed={}",
        root.join("tests/data/random").display()
    );
    println!("cargo:rerun-if-changed=build.rs");

    let mut code = String::new();
    match choose_blob(&root) {
        Some((blob, shipped)) => {
            let blob = blob.canonicalize().unwrap_or(blob);
            println!("cargo:rerun-if-changed={}", blob.display());
            if !shipped {
                println!(
                    "cargo:warning=embedding the random-init test model {} (the shipped model \
                     model-weights/{SHIPPED_STEM}.asq does not exist yet)",
                    blob.display()
                );
            }
            let name = blob
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let float = sibling(&blob, "safetensors").zip(sibling(&blob, "json"));
            writeln!(
                code,
                "/// The embedded quantized model: name, bytes, and whether it is the shipped \
                 (trained) one.\npub const EMBEDDED_BLOB: Option<(&str, &[u8], bool)> = \
                 Some(({name:?}, include_bytes!({}), {shipped}));",
                literal(&blob)
            )
            .expect("write to String");
            match float {
                Some((weights, config)) => writeln!(
                    code,
                    "/// The embedded float model: name, safetensors bytes, JSON config.\n\
                     pub const EMBEDDED_FLOAT: Option<(&str, &[u8], &str)> = \
                     Some(({name:?}, include_bytes!({}), include_str!({})));",
                    literal(&weights),
                    literal(&config)
                ),
                None => writeln!(
                    code,
                    "/// The embedded float model: none.\n\
                     pub const EMBEDDED_FLOAT: Option<(&str, &[u8], &str)> = None;"
                ),
            }
            .expect("write to String");
        }
        None => {
            println!(
                "cargo:warning=no quantized model to embed (model-weights/{SHIPPED_STEM}.asq \
                 missing): the autoscaler binary will need --model"
            );
            code.push_str(
                "/// The embedded quantized model: none.\n\
                 pub const EMBEDDED_BLOB: Option<(&str, &[u8], bool)> = None;\n\
                 /// The embedded float model: none.\n\
                 pub const EMBEDDED_FLOAT: Option<(&str, &[u8], &str)> = None;\n",
            );
        }
    }
    let out = PathBuf::from(env::var("OUT_DIR").expect("set by cargo")).join("embedded_model.rs");
    fs::write(out, code).expect("write embedded_model.rs");
}
