//! End to end: convert each random model (calibrated on tests/data/calibration), run the int8
//! engine on the blob and compare its descriptors with the f32 reference on tests/data/images,
//! which calibration never sees.
//!
//! Measured (13:40, `cargo test -p autoscaler-tools --test convert_int8_fidelity -- --nocapture`,
//! MSE clipping): mean per-pixel descriptor cosine on the evaluation images
//! single 0.9995, concat2 0.9996, x2 0.9996, x2-gray 0.9994, x4 0.9999; mean attention error
//! |a_int8 − a_f32| x2 0.003, x2-gray 0.019, x4 0.006; smallest per-pixel cosine 0.972 (x2-gray). The asserted bounds leave margin for
//! numerics changes that are not regressions; random-init models are not trained ones.

use std::path::PathBuf;

use autoscaler_tools::calibrate::{load_images, Clipping};
use autoscaler_tools::convert::convert;
use autoscaler_tools::model_file::FloatModel;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn int8_engine_tracks_the_f32_reference_on_unseen_images() {
    for name in [
        "random-single-c8",
        "random-concat2-c8",
        "random-x2-c8",
        "random-x2-c8-gray",
        "random-x4-c8",
    ] {
        let dir = repo().join("tests/data/random");
        let model = FloatModel::load(
            &dir.join(format!("{name}.safetensors")),
            &dir.join(format!("{name}.json")),
        )
        .unwrap();
        let ch = model.config.input_channels;
        let calibration = load_images(&[repo().join("tests/data/calibration")], ch).unwrap();
        let eval = load_images(&[repo().join("tests/data/images")], ch).unwrap();
        let conv = convert(&model, &calibration, &eval, Clipping::Mse).unwrap();
        let f = conv.eval_fidelity.as_ref().unwrap();
        println!(
            "{name}: eval mean cosine {:.4} (calibration {:.4}), attention error {:?}",
            f.mean_cosine, conv.calibration_fidelity.mean_cosine, f.attention_mae
        );
        assert_eq!(f.images.len(), 3);
        assert!(f.mean_cosine >= 0.998, "{name}: {}", f.mean_cosine);
        for img in &f.images {
            assert!(
                img.min_cosine >= 0.9,
                "{name} {}: {}",
                img.path.display(),
                img.min_cosine
            );
        }
        assert!(conv.calibration_fidelity.mean_cosine >= 0.998);
        match (model.config.variant.has_attention(), f.attention_mae) {
            (true, Some(e)) => assert!(e <= 0.04, "{name}: attention error {e}"),
            (false, None) => {}
            other => panic!("{name}: attention mismatch {other:?}"),
        }
    }
}
