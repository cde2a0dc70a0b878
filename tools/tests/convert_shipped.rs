//! Every shipped float model `model-weights/NAME.safetensors` has its quantized blob
//! `model-weights/NAME.asq`, and reconverting it the way `tools/scripts/convert-shipped.sh`
//! does (the default graph rewrites, calibration: tests/data/calibration, MSE clipping) gives
//! the same bytes.

use std::path::PathBuf;

use autoscaler_tools::calibrate::{load_images, Clipping};
use autoscaler_tools::convert::{convert, int8_graph};
use autoscaler_tools::model_file::FloatModel;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn shipped_blobs_reconvert_byte_identically() {
    let dir = repo().join("model-weights");
    let mut weights: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    weights.sort();
    for w in &weights {
        let (config, blob) = (w.with_extension("json"), w.with_extension("asq"));
        let (model, _) = int8_graph(&FloatModel::load(w, &config).unwrap());
        let calibration = load_images(
            &[repo().join("tests/data/calibration")],
            model.config.input_channels,
        )
        .unwrap();
        let conv = convert(&model, &calibration, &[], Clipping::Mse).unwrap();
        let shipped = std::fs::read(&blob).unwrap_or_else(|e| {
            panic!(
                "{}: {e} (run tools/scripts/convert-shipped.sh)",
                blob.display()
            )
        });
        assert!(
            conv.quantized.blob == shipped,
            "{} differs from a reconversion of {} (run tools/scripts/convert-shipped.sh)",
            blob.display(),
            w.display()
        );
        println!("{}: reconverted byte-identically", blob.display());
    }
    println!("{} shipped float models checked", weights.len());
}
