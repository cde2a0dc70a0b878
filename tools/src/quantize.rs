//! Int8 quantization of a BN-folded float model into the contents of a blob
//! (docs/NUMERICS.md §8, §11; docs/FORMAT.md §2, §2.1), written by [`crate::blob::write_blob`].
//!
//! The quantizer walks the model's op list ([`crate::model_file::Network`]): each conv's input,
//! residual and output parameters are those of the ops its edges name, concat and add get
//! per-input requantization multipliers, and a version-2 model gets its op table. A version-1
//! model is written as format version 1 (the shipped blobs keep their bytes), a version-2 model
//! as format version 2.
//!
//! Conventions (NUMERICS.md §8): every activation scale is rounded to f32 once, because the blob
//! stores scales as f32; every derived quantity (zero points, biases, multipliers) is then
//! computed in f64 from those f32 values, so a reader of the blob can recompute the multipliers
//! from the informational scales. No hash maps, no time stamps: the same model and calibration
//! give the same bytes.

use std::fmt;

use autoscaler::format::{FusionRecord, InputKind, LayerRecord, Variant};
use autoscaler::numerics::{quantize_multiplier, softmax_exp_table};
use autoscaler::{FormatError, Model};

use crate::blob::{
    layer_kind, write_blob, BlobContents, BlobError, BlobGraph, OpCode, OpRecord, QuantLayer, NO_OP,
};
use crate::calibrate::Calibration;
use crate::model_file::{Conv, FloatModel, FloatOpKind, Fusion, Src, SubNet};

/// Scale and zero point of an int8 tensor: real value `scale·(q − zero)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuantParams {
    /// Scale `s` (> 0).
    pub scale: f32,
    /// Zero point `z`.
    pub zero: i8,
}

impl QuantParams {
    /// The fixed input quantization of NUMERICS.md §1: `(1/128, 0)`.
    pub const INPUT: QuantParams = QuantParams {
        scale: 1.0 / 128.0,
        zero: 0,
    };

    /// Asymmetric parameters for the range `[lo, hi]`, widened to contain 0 (NUMERICS.md §8):
    /// `s = (hi − lo)/255` rounded to f32, `z = round(−128 − lo/s)` clamped to [−128, 127].
    /// A range of width 0 (an all-zero tensor) gets `s = 1`, `z = −128` when it is `[0, 0]`.
    pub fn asymmetric(lo: f64, hi: f64) -> Self {
        let lo = lo.min(0.0);
        let hi = hi.max(0.0);
        let scale = ((hi - lo) / 255.0) as f32;
        if !(scale.is_finite() && scale > 0.0) {
            return QuantParams {
                scale: 1.0,
                zero: -128,
            };
        }
        let z = (-128.0 - lo / f64::from(scale))
            .round()
            .clamp(-128.0, 127.0);
        QuantParams {
            scale,
            zero: z as i8,
        }
    }

    /// Symmetric parameters `(max|v|/127, 0)` (descriptors, NUMERICS.md §8); `absmax = 0` gives
    /// `s = 1`.
    pub fn symmetric(absmax: f64) -> Self {
        let scale = (absmax / 127.0) as f32;
        QuantParams {
            scale: if scale.is_finite() && scale > 0.0 {
                scale
            } else {
                1.0
            },
            zero: 0,
        }
    }

    /// `clamp(round(v/s) + z, lower, 127)` — the int8 value of `v` (round half away from zero);
    /// `lower` is `z` for a ReLU output and −128 otherwise (NUMERICS.md §8).
    pub fn quantize(&self, v: f32, lower: i8) -> i8 {
        let q = (f64::from(v) / f64::from(self.scale)).round() + f64::from(self.zero);
        q.clamp(f64::from(lower), 127.0) as i8
    }

    /// `s·(q − z)`.
    pub fn dequantize(&self, q: i8) -> f32 {
        ((f64::from(q) - f64::from(self.zero)) * f64::from(self.scale)) as f32
    }
}

/// Per-output-channel symmetric int8 weights of one conv (NUMERICS.md §8).
#[derive(Debug, Clone, PartialEq)]
pub struct QuantizedWeights {
    /// `[out][ky][kx][in]`.
    pub weights: Vec<i8>,
    /// `s_w[c] = max|w'_c|/127` (1 for an all-zero channel), in f64.
    pub scales: Vec<f64>,
}

/// `s_w[c] = max|w'_c|/127`, `q = round(w'/s_w)` (half away from zero), clamped to ±127.
pub fn quantize_weights(conv: &Conv) -> QuantizedWeights {
    let mut weights = Vec::with_capacity(conv.weights.len());
    let mut scales = Vec::with_capacity(conv.out_channels);
    for o in 0..conv.out_channels {
        let w = conv.channel_weights(o);
        let absmax = w.iter().map(|v| f64::from(v.abs())).fold(0.0, f64::max);
        let s = if absmax > 0.0 { absmax / 127.0 } else { 1.0 };
        weights.extend(
            w.iter()
                .map(|&v| (f64::from(v) / s).round().clamp(-127.0, 127.0) as i8),
        );
        scales.push(s);
    }
    QuantizedWeights { weights, scales }
}

/// Weight statistics of one layer for the conversion report.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightStats {
    /// Smallest folded weight.
    pub min: f32,
    /// Largest folded weight.
    pub max: f32,
    /// SQNR (dB) of the int8 weights against the folded f32 weights.
    pub sqnr_db: f64,
}

/// Signal-to-quantization-noise ratio `10·log10(Σ v² / Σ (v − v̂)²)` in dB (∞ when the noise
/// is 0).
pub fn sqnr_db(signal: f64, noise: f64) -> f64 {
    if noise <= 0.0 {
        f64::INFINITY
    } else {
        10.0 * (signal / noise).log10()
    }
}

fn weight_stats(conv: &Conv, q: &QuantizedWeights) -> WeightStats {
    let (mut signal, mut noise) = (0f64, 0f64);
    let n = conv.weights.len() / conv.out_channels.max(1);
    for (i, (&w, &qw)) in conv.weights.iter().zip(&q.weights).enumerate() {
        let back = f64::from(qw) * q.scales[i / n];
        signal += f64::from(w) * f64::from(w);
        noise += (f64::from(w) - back).powi(2);
    }
    WeightStats {
        min: conv.weights.iter().copied().fold(f32::INFINITY, f32::min),
        max: conv
            .weights
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max),
        sqnr_db: sqnr_db(signal, noise),
    }
}

/// The result of quantizing a model: the blob and what the report needs.
#[derive(Debug, Clone)]
pub struct QuantizedModel {
    /// The sealed blob (FORMAT.md §2), parsed once by [`Model::parse`] before it is returned.
    pub blob: Vec<u8>,
    /// Weight statistics per layer, in blob order.
    pub weights: Vec<WeightStats>,
}

/// Why quantization failed.
#[derive(Debug, Clone, PartialEq)]
pub enum QuantizeError {
    /// The calibration does not belong to this model (calibrated ops differ).
    CalibrationMismatch {
        /// Calibrated ops of the model.
        model: usize,
        /// Layers in the calibration.
        calibration: usize,
    },
    /// The network has something the blob format cannot state.
    Unsupported {
        /// The op.
        op: String,
        /// What.
        reason: String,
    },
    /// The blob cannot be laid out.
    Blob(BlobError),
    /// The written blob failed to parse (a bug in the writer).
    Format(FormatError),
}

impl fmt::Display for QuantizeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::CalibrationMismatch { model, calibration } => write!(
                f,
                "calibration has {calibration} layers, the model has {model}"
            ),
            Self::Unsupported { op, reason } => {
                write!(f, "op {op}: the blob format cannot state {reason}")
            }
            Self::Blob(e) => write!(f, "quantized format: {e}"),
            Self::Format(e) => write!(f, "quantized format: {e}"),
        }
    }
}

impl std::error::Error for QuantizeError {}

impl From<FormatError> for QuantizeError {
    fn from(e: FormatError) -> Self {
        Self::Format(e)
    }
}

impl From<BlobError> for QuantizeError {
    fn from(e: BlobError) -> Self {
        Self::Blob(e)
    }
}

/// The blob's variant for `model`: version 2 has single (K = 1) and attention only.
fn blob_variant(model: &FloatModel) -> Variant {
    match model.config.variant.fusion() {
        Fusion::Single => Variant::Single,
        Fusion::Concat => Variant::Concat,
        Fusion::Attention => Variant::Attention,
    }
}

/// Requantization `(M, n)` of a tensor with parameters `x` into `out` (NUMERICS.md §11): the
/// identity `(2³⁰, 30)` when they are the same, else `s_x/s_out`.
pub fn requantization(x: QuantParams, out: QuantParams) -> (i32, u8) {
    if x == out {
        (1 << 30, 30)
    } else {
        quantize_multiplier(f64::from(x.scale) / f64::from(out.scale))
    }
}

/// Quantizes `model` with the activation parameters of `calibration` and writes the blob
/// (NUMERICS.md §8, §11, FORMAT.md §2, §2.1). A conv's input and residual parameters are those
/// of the ops its edges name (the feature net's input has §1's fixed parameters, the attention
/// net's input F_1 the feature op's, relu and upsample their input's).
///
/// The written blob is parsed once by [`Model::parse`]; a version-2 blob only once the engine
/// reads format version 2 (until then its parse reports the version and is skipped).
///
/// # Errors
/// [`QuantizeError::CalibrationMismatch`] if `calibration` was made for another model;
/// [`QuantizeError::Unsupported`] / [`QuantizeError::Blob`] if the network does not fit the
/// format; [`QuantizeError::Format`] if the written blob does not parse.
pub fn quantize_model(
    model: &FloatModel,
    calibration: &Calibration,
) -> Result<QuantizedModel, QuantizeError> {
    let net = &model.net;
    let calibrated: Vec<usize> = (0..net.ops.len())
        .filter(|&i| net.ops[i].is_calibrated())
        .collect();
    let matches = calibration.layers.len() == calibrated.len()
        && calibration.op_params.len() == net.ops.len()
        && calibration
            .layers
            .iter()
            .zip(&calibrated)
            .all(|(l, &i)| l.op == i);
    if !matches {
        return Err(QuantizeError::CalibrationMismatch {
            model: calibrated.len(),
            calibration: calibration.layers.len(),
        });
    }
    let params = &calibration.op_params;
    let src_params = |op_net: SubNet, s: Src| match s {
        Src::Op(j) => params[j],
        Src::Input if op_net == SubNet::Attention => params[net.features],
        Src::Input => QuantParams::INPUT,
    };

    let mut layers = Vec::with_capacity(net.convs.len());
    let mut weight_report = Vec::with_capacity(net.convs.len());
    for (i, conv) in net.conv_ops() {
        let op = &net.ops[i];
        let FloatOpKind::Conv { residual, relu, .. } = op.kind else {
            continue;
        };
        if conv.depthwise && conv.kernel != 3 {
            return Err(QuantizeError::Unsupported {
                op: op.name.clone(),
                reason: "a depthwise 1x1 conv (depthwise layers are 3x3)".into(),
            });
        }
        let input = src_params(op.net, op.inputs[0]);
        let output = params[i];
        let q = quantize_weights(conv);
        weight_report.push(weight_stats(conv, &q));
        let s_in = f64::from(input.scale);
        let s_out = f64::from(output.scale);
        let (residual_zero, residual_multiplier, residual_shift) = match residual {
            Some(r) => {
                let res = src_params(op.net, r);
                let (m, n) = quantize_multiplier(f64::from(res.scale) / s_out);
                (res.zero, m, n)
            }
            None => (0, 0, 0),
        };
        let record = LayerRecord {
            kind: layer_kind(conv.kernel),
            relu,
            residual: residual.is_some(),
            in_channels: conv.in_channels as u16,
            out_channels: conv.out_channels as u16,
            input_zero: input.zero,
            output_zero: output.zero,
            residual_zero,
            residual_shift,
            residual_multiplier,
            input_scale: input.scale,
            output_scale: output.scale,
            weights_offset: 0,
            bias_offset: 0,
            multiplier_offset: 0,
            shift_offset: 0,
        };
        let mut bias = Vec::with_capacity(conv.out_channels);
        let mut multipliers = Vec::with_capacity(conv.out_channels);
        let mut shifts = Vec::with_capacity(conv.out_channels);
        for (c, &s_w) in q.scales.iter().enumerate() {
            let acc_scale = s_in * s_w;
            bias.push(
                (f64::from(conv.bias[c]) / acc_scale)
                    .round()
                    .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32,
            );
            let (m, n) = quantize_multiplier(acc_scale / s_out);
            multipliers.push(m);
            shifts.push(n);
        }
        layers.push(QuantLayer {
            record,
            depthwise: conv.depthwise,
            weights: q.weights,
            bias,
            multipliers,
            shifts,
        });
    }

    // NUMERICS.md §7: D_q = rq(Σ a·u, M_D, n_D), real multiplier s_F / (2¹⁹·s_D).
    let features = params[net.features];
    let descriptor = calibration.descriptor.params;
    let (m_d, n_d) = quantize_multiplier(
        f64::from(features.scale) / (f64::from(1u32 << 19) * f64::from(descriptor.scale)),
    );
    let fusion = FusionRecord {
        multiplier: m_d,
        shift: n_d,
        feature_zero: features.zero,
        feature_scale: features.scale,
        descriptor_scale: descriptor.scale,
    };
    // NUMERICS.md §6: the table of the head's output (logit) scale s_L.
    let softmax = net.head.map(|h| softmax_exp_table(params[h].scale));

    let cfg = &model.config;
    let graph = if cfg.version == 2 {
        BlobGraph::Ops {
            normalize: cfg.normalize,
            input_norm: cfg.input_norm,
            norm_rounding: cfg.norm_rounding,
            ops: op_records(model, params, &src_params)?,
        }
    } else {
        BlobGraph::Blocks {
            feature_blocks: cfg.feature_blocks as u8,
            attention_blocks: cfg.attention_blocks as u8,
        }
    };
    let contents = BlobContents {
        variant: blob_variant(model),
        input: if cfg.input_channels == 1 {
            InputKind::Gray
        } else {
            InputKind::Rgb
        },
        channels: cfg.channels as u16,
        // Config validation guarantees 1 ≤ num, den ≤ 16.
        scales: cfg
            .scales
            .iter()
            .map(|s| (s.num as u8, s.den as u8))
            .collect(),
        graph,
        layers,
        fusion,
        softmax,
    };
    let blob = write_blob(&contents)?;
    check_written(&blob)?;
    Ok(QuantizedModel {
        blob,
        weights: weight_report,
    })
}

/// The engine's parse of a blob just written: every version the writer emits must load, so
/// any [`FormatError`] (an unsupported version included) is a writer bug reported as one.
fn check_written(blob: &[u8]) -> Result<(), QuantizeError> {
    Model::parse(blob).map(drop).map_err(QuantizeError::Format)
}

/// The op table of a version-2 model (FORMAT.md §2.1).
fn op_records(
    model: &FloatModel,
    params: &[QuantParams],
    src_params: &dyn Fn(SubNet, Src) -> QuantParams,
) -> Result<Vec<OpRecord>, QuantizeError> {
    let net = &model.net;
    let unsupported = |op: &str, reason: &str| QuantizeError::Unsupported {
        op: op.to_string(),
        reason: reason.to_string(),
    };
    let idx = |s: Src| match s {
        Src::Input => NO_OP,
        Src::Op(j) => j as u16,
    };
    let mut out = Vec::with_capacity(net.ops.len());
    for (i, op) in net.ops.iter().enumerate() {
        let mut rec = OpRecord {
            code: OpCode::Conv,
            attention: op.net == SubNet::Attention,
            stride: 1,
            depthwise: false,
            relu: false,
            input_a: idx(op.inputs[0]),
            input_b: NO_OP,
            param: NO_OP,
            output_zero: params[i].zero,
            multiplier: [0; 2],
            shift: [0; 2],
        };
        match op.kind {
            FloatOpKind::Conv {
                layer, residual, ..
            } => {
                let conv = &net.convs[layer];
                rec.stride = conv.stride as u8;
                rec.depthwise = conv.depthwise;
                rec.param = layer as u16;
                rec.input_b = match residual {
                    None => NO_OP,
                    Some(Src::Op(j)) => j as u16,
                    Some(Src::Input) => {
                        return Err(unsupported(
                            &op.name,
                            "a residual that is the net's input (name an op instead)",
                        ))
                    }
                };
            }
            FloatOpKind::Relu => rec.code = OpCode::Relu,
            FloatOpKind::Upsample { to } => {
                rec.code = OpCode::Upsample;
                rec.param = idx(to);
            }
            FloatOpKind::Concat | FloatOpKind::Add { .. } => {
                if op.inputs.len() != 2 {
                    return Err(unsupported(
                        &op.name,
                        &format!("a concat of {} inputs (2 per op)", op.inputs.len()),
                    ));
                }
                rec.code = if matches!(op.kind, FloatOpKind::Concat) {
                    OpCode::Concat
                } else {
                    OpCode::Add
                };
                rec.relu = matches!(op.kind, FloatOpKind::Add { relu: true });
                rec.input_b = idx(op.inputs[1]);
                for (k, &s) in op.inputs.iter().enumerate() {
                    let (m, n) = requantization(src_params(op.net, s), params[i]);
                    rec.multiplier[k] = m;
                    rec.shift[k] = n;
                }
            }
        }
        out.push(rec);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn asymmetric_params_contain_zero() {
        let p = QuantParams::asymmetric(0.0, 2.55);
        assert!((p.scale - 0.01).abs() < 1e-7);
        assert_eq!(p.zero, -128);
        assert_eq!(p.quantize(0.0, p.zero), -128);
        assert_eq!(p.quantize(2.55, p.zero), 127);
        let p = QuantParams::asymmetric(-1.28, 1.27);
        assert_eq!(p.zero, 0);
        assert_eq!(p.quantize(-1.28, -128), -128);
        let p = QuantParams::asymmetric(0.5, 1.0); // widened to [0, 1]
        assert_eq!(p.zero, -128);
        assert_eq!(QuantParams::asymmetric(0.0, 0.0).scale, 1.0);
    }

    /// The check of a written blob passes a format-2 blob and names any version the engine
    /// does not read (no version is waved through).
    #[test]
    fn written_blob_of_another_version_is_an_error() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../model-weights/autoscaler-mcu-c32.asq"
        );
        let mut blob = std::fs::read(path).unwrap();
        assert_eq!(check_written(&blob), Ok(()));
        for version in [0u16, 3] {
            blob[8..10].copy_from_slice(&version.to_le_bytes());
            autoscaler::seal(&mut blob);
            assert_eq!(
                check_written(&blob),
                Err(QuantizeError::Format(FormatError::UnsupportedVersion {
                    found: version
                }))
            );
        }
    }

    #[test]
    fn weights_are_per_channel_symmetric() {
        let conv = Conv {
            kernel: 1,
            stride: 1,
            depthwise: false,
            in_channels: 2,
            out_channels: 3,
            weights: vec![0.5, -1.0, 0.0, 0.0, 2.0, 0.25],
            bias: vec![0.0; 3],
        };
        let q = quantize_weights(&conv);
        assert_eq!(q.weights, vec![64, -127, 0, 0, 127, 16]);
        assert_eq!(q.scales[1], 1.0);
        assert!((q.scales[2] - 2.0 / 127.0).abs() < 1e-15);
    }
}
