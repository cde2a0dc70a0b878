//! The `convert-weights` pipeline as a library: float model + calibration images → quantized
//! blob + report (per-layer weight range, activation range, SQNR; descriptor cosine of the int8
//! engine against the f32 reference).

use std::fmt::Write as _;

use serde_json::{json, Value};

use crate::calibrate::{calibrate, CalibrateError, Calibration, Clipping, ModelInput};
use crate::fidelity::{int8_vs_reference, Fidelity, FidelityError};
use crate::model_file::{FloatModel, FloatOpKind};
use crate::quantize::{quantize_model, QuantizeError, QuantizedModel};
use crate::reference::Reference;

/// A finished conversion.
#[derive(Debug, Clone)]
pub struct Conversion {
    /// The blob and weight statistics.
    pub quantized: QuantizedModel,
    /// The activation calibration.
    pub calibration: Calibration,
    /// Names of the calibrated ops (one per [`Calibration::layers`] entry).
    pub layer_names: Vec<String>,
    /// For each calibrated op, its conv layer (index into [`QuantizedModel::weights`]), if it
    /// is a conv.
    pub layer_weights: Vec<Option<usize>>,
    /// Int8 engine vs f32 reference on the calibration images.
    pub calibration_fidelity: Fidelity,
    /// Int8 engine vs f32 reference on the evaluation images (None when none were given).
    pub eval_fidelity: Option<Fidelity>,
}

/// Why a conversion failed.
#[derive(Debug, Clone, PartialEq)]
pub enum ConvertError {
    /// Calibration failed.
    Calibrate(CalibrateError),
    /// Quantization or blob writing failed.
    Quantize(QuantizeError),
    /// The int8 engine or the reference failed on an image.
    Fidelity(FidelityError),
}

impl std::fmt::Display for ConvertError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Calibrate(e) => write!(f, "calibration: {e}"),
            Self::Quantize(e) => e.fmt(f),
            Self::Fidelity(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for ConvertError {}

/// `model` as `convert-weights` quantizes it unless told `--as-trained`: the same float
/// function with each decoder conv split around its up-sampling (NUMERICS.md §11,
/// [`crate::model_file::Network::with_low_resolution_decoders`]), and a line per split.
pub fn int8_graph(model: &FloatModel) -> (FloatModel, Vec<String>) {
    let (net, rewrites) = model.net.with_low_resolution_decoders();
    let model = FloatModel {
        config: model.config.clone(),
        net,
    };
    (model, rewrites)
}

/// Calibrates `model` on `images`, writes the blob, and compares the int8 engine running it with
/// the f32 reference on the calibration images and on `eval_images` (if any; these should be
/// images calibration did not see).
///
/// # Errors
/// [`ConvertError::Calibrate`] for an empty set or an image the model cannot take;
/// [`ConvertError::Quantize`] if the model does not fit the format;
/// [`ConvertError::Fidelity`] if the engine refuses an image.
pub fn convert(
    model: &FloatModel,
    images: &[ModelInput],
    eval_images: &[ModelInput],
    clipping: Clipping,
) -> Result<Conversion, ConvertError> {
    let reference = Reference::new(model);
    let calibration = calibrate(&reference, images, clipping).map_err(ConvertError::Calibrate)?;
    let quantized = quantize_model(model, &calibration).map_err(ConvertError::Quantize)?;
    let net = &model.net;
    let layer_names = calibration
        .layers
        .iter()
        .map(|l| net.ops[l.op].name.clone())
        .collect();
    let layer_weights = calibration
        .layers
        .iter()
        .map(|l| match net.ops[l.op].kind {
            FloatOpKind::Conv { layer, .. } => Some(layer),
            _ => None,
        })
        .collect();
    let fid = |imgs: &[ModelInput]| {
        int8_vs_reference(&quantized.blob, &reference, imgs).map_err(ConvertError::Fidelity)
    };
    let calibration_fidelity = fid(images)?;
    let eval_fidelity = if eval_images.is_empty() {
        None
    } else {
        Some(fid(eval_images)?)
    };
    Ok(Conversion {
        quantized,
        calibration,
        layer_names,
        layer_weights,
        calibration_fidelity,
        eval_fidelity,
    })
}

fn fidelity_json(f: &Fidelity) -> Value {
    json!({
        "mean_cosine": f.mean_cosine,
        "attention_mean_abs_error": f.attention_mae,
        "images": f.images.iter().map(|i| json!({
            "path": i.path.display().to_string(),
            "mean_cosine": i.mean_cosine,
            "min_cosine": i.min_cosine,
            "attention_mean_abs_error": i.attention_mae,
        })).collect::<Vec<_>>(),
    })
}

fn fidelity_line(what: &str, f: &Fidelity) -> String {
    let att = f
        .attention_mae
        .map(|a| format!(", attention mean |a_int8 - a_f32| {a:.4}"))
        .unwrap_or_default();
    format!(
        "int8 engine vs f32 reference on {} {what} images: mean descriptor cosine {:.4}{att}\n",
        f.images.len(),
        f.mean_cosine
    )
}

fn db(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.1}")
    } else {
        "inf".into()
    }
}

fn db_json(v: f64) -> Value {
    if v.is_finite() {
        json!((v * 100.0).round() / 100.0)
    } else {
        Value::Null
    }
}

impl Conversion {
    /// Weight statistics of calibrated op `i`, if it is a conv.
    fn weights_of(&self, i: usize) -> Option<&crate::quantize::WeightStats> {
        self.layer_weights[i].and_then(|l| self.quantized.weights.get(l))
    }

    /// The per-layer table printed by `convert-weights`.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{:<20} {:>18} {:>6} {:>20} {:>20} {:>10} {:>4} {:>7} {:>7}",
            "layer",
            "weight range",
            "w dB",
            "activation range",
            "clipped to",
            "scale",
            "zero",
            "SQNR dB",
            "minmax"
        );
        for (i, l) in self.calibration.layers.iter().enumerate() {
            let w = self.weights_of(i);
            let (w_range, w_db) = match w {
                Some(w) => (format!("[{:.3}, {:.3}]", w.min, w.max), db(w.sqnr_db)),
                None => ("-".to_string(), "-".to_string()),
            };
            let _ = writeln!(
                s,
                "{:<20} {:>18} {:>6} {:>20} {:>20} {:>10.4e} {:>4} {:>7} {:>7}",
                self.layer_names[i],
                w_range,
                w_db,
                format!("[{:.3}, {:.3}]", l.observed_min, l.observed_max),
                format!("[{:.3}, {:.3}]", l.range.0, l.range.1),
                l.params.scale,
                l.params.zero,
                db(l.sqnr_db),
                db(l.minmax_sqnr_db),
            );
        }
        let d = &self.calibration.descriptor;
        let _ = writeln!(
            s,
            "{:<20} {:>18} {:>6} {:>20} {:>20} {:>10.4e} {:>4} {:>7} {:>7}",
            "descriptors",
            "-",
            "-",
            format!("|D| <= {:.3}", d.observed_absmax),
            format!("|D| <= {:.3}", d.absmax),
            d.params.scale,
            0,
            db(d.sqnr_db),
            db(d.minmax_sqnr_db),
        );
        s.push_str(&fidelity_line("calibration", &self.calibration_fidelity));
        if let Some(e) = &self.eval_fidelity {
            s.push_str(&fidelity_line("evaluation", e));
        }
        s
    }

    /// The report as JSON (keys sorted, so the same conversion gives the same text).
    pub fn report_json(&self) -> Value {
        let layers: Vec<Value> = self
            .calibration
            .layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let w = self.weights_of(i);
                json!({
                    "name": self.layer_names[i],
                    "weight_min": w.map(|w| w.min),
                    "weight_max": w.map(|w| w.max),
                    "weight_sqnr_db": w.map_or(Value::Null, |w| db_json(w.sqnr_db)),
                    "activation_min": l.observed_min,
                    "activation_max": l.observed_max,
                    "range": [l.range.0, l.range.1],
                    "scale": l.params.scale,
                    "zero_point": l.params.zero,
                    "sqnr_db": db_json(l.sqnr_db),
                    "minmax_sqnr_db": db_json(l.minmax_sqnr_db),
                    "elements": l.elements,
                })
            })
            .collect();
        let d = &self.calibration.descriptor;
        json!({
            "clipping": match self.calibration.clipping {
                Clipping::MinMax => "minmax",
                Clipping::Mse => "mse",
            },
            "calibration_images": self.calibration.images,
            "blob_bytes": self.quantized.blob.len(),
            "layers": layers,
            "descriptors": {
                "absmax": d.observed_absmax,
                "clipped_absmax": d.absmax,
                "scale": d.params.scale,
                "sqnr_db": db_json(d.sqnr_db),
                "minmax_sqnr_db": db_json(d.minmax_sqnr_db),
            },
            "calibration_fidelity": fidelity_json(&self.calibration_fidelity),
            "eval_fidelity": self.eval_fidelity.as_ref().map(fidelity_json),
        })
    }
}
