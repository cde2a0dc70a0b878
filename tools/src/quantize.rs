//! Int8 quantization of a BN-folded float model and the quantized blob writer
//! (docs/NUMERICS.md §8, docs/FORMAT.md §2).
//!
//! Conventions (NUMERICS.md §8): every activation scale is rounded to f32 once, because the blob
//! stores scales as f32; every derived quantity (zero points, biases, multipliers) is then
//! computed in f64 from those f32 values, so a reader of the blob can recompute the multipliers
//! from the informational scales. No hash maps, no time stamps: the same model and calibration
//! give the same bytes.

use std::fmt;

use autoscaler::format::{
    seal, BlobLayout, FusionRecord, Header, InputKind, LayerKind, LayerRecord,
    Variant as BlobVariant, FUSION_RECORD_LEN, HEADER_LEN, LAYER_RECORD_LEN,
};
use autoscaler::numerics::{quantize_multiplier, softmax_exp_table};
use autoscaler::{FormatError, Model};

use crate::calibrate::Calibration;
use crate::model_file::{Conv, FloatModel, Variant};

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
    /// The calibration does not belong to this model (layer count differs).
    CalibrationMismatch {
        /// Layers of the model.
        model: usize,
        /// Layers in the calibration.
        calibration: usize,
    },
    /// The model cannot be described by the blob format, or the written blob failed to parse
    /// (a bug in the writer).
    Format(FormatError),
}

impl fmt::Display for QuantizeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::CalibrationMismatch { model, calibration } => write!(
                f,
                "calibration has {calibration} layers, the model has {model}"
            ),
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

/// The blob header (without offsets) describing `model`'s configuration.
pub fn blob_header(model: &FloatModel) -> Header {
    let cfg = &model.config;
    let mut scale_num = [0u8; 4];
    let mut scale_den = [0u8; 4];
    for (k, s) in cfg.scales.iter().enumerate().take(4) {
        // Config validation guarantees 1 ≤ num, den ≤ 16.
        scale_num[k] = s.num as u8;
        scale_den[k] = s.den as u8;
    }
    Header {
        total_len: 0,
        variant: match cfg.variant {
            Variant::Single => BlobVariant::Single,
            Variant::Concat2 => BlobVariant::Concat,
            Variant::X2 | Variant::X4 => BlobVariant::Attention,
        },
        input: if cfg.input_channels == 1 {
            InputKind::Gray
        } else {
            InputKind::Rgb
        },
        channels: cfg.channels as u16,
        scale_count: cfg.scales.len() as u8,
        feature_blocks: cfg.feature_blocks as u8,
        attention_blocks: cfg.attention_blocks as u8,
        scale_num,
        scale_den,
        layer_count: 0,
        layer_table_offset: 0,
        fusion_offset: 0,
        softmax_offset: 0,
        version: autoscaler::format::VERSION_1,
        normalize: false,
        op_count: 0,
        op_table_offset: 0,
    }
}

/// Quantizes `model` with the activation parameters of `calibration` and writes the blob
/// (NUMERICS.md §8, FORMAT.md §2). Layer `l`'s input is layer `l−1`'s output (the stem's is the
/// fixed input of §1; attention block 0 reads ReLU(F_1), which keeps `(s_F, z_F)`), and the
/// residual of a block's second conv is layer `l−2`'s output.
///
/// # Errors
/// [`QuantizeError::CalibrationMismatch`] if `calibration` was made for another model;
/// [`QuantizeError::Format`] if the configuration does not fit the format.
pub fn quantize_model(
    model: &FloatModel,
    calibration: &Calibration,
) -> Result<QuantizedModel, QuantizeError> {
    let layers = model.layers();
    if calibration.layers.len() != layers.len() {
        return Err(QuantizeError::CalibrationMismatch {
            model: layers.len(),
            calibration: calibration.layers.len(),
        });
    }
    let out_params: Vec<QuantParams> = calibration.layers.iter().map(|l| l.params).collect();
    let layout = BlobLayout::new(&blob_header(model))?;
    let mut blob = vec![0u8; layout.total_len()];
    let mut header_bytes = [0u8; HEADER_LEN];
    layout.header.encode(&mut header_bytes);
    blob[..HEADER_LEN].copy_from_slice(&header_bytes);

    let mut weight_report = Vec::with_capacity(layers.len());
    for (l, (conv, role)) in layers.iter().enumerate() {
        let input = if l == 0 {
            QuantParams::INPUT
        } else {
            out_params[l - 1]
        };
        let output = out_params[l];
        let q = quantize_weights(conv);
        weight_report.push(weight_stats(conv, &q));
        let s_in = f64::from(input.scale);
        let s_out = f64::from(output.scale);
        let offs = layout.layers[l];

        let (residual_zero, residual_multiplier, residual_shift) = if role.residual {
            let res = out_params[l - 2];
            let (m, n) = quantize_multiplier(f64::from(res.scale) / s_out);
            (res.zero, m, n)
        } else {
            (0, 0, 0)
        };
        let record = LayerRecord {
            kind: if conv.kernel == 3 {
                LayerKind::Conv3x3
            } else {
                LayerKind::Conv1x1
            },
            relu: role.relu,
            residual: role.residual,
            in_channels: conv.in_channels as u16,
            out_channels: conv.out_channels as u16,
            input_zero: input.zero,
            output_zero: output.zero,
            residual_zero,
            residual_shift,
            residual_multiplier,
            input_scale: input.scale,
            output_scale: output.scale,
            weights_offset: offs.weights,
            bias_offset: offs.bias,
            multiplier_offset: offs.multiplier,
            shift_offset: offs.shift,
        };
        let mut rec = [0u8; LAYER_RECORD_LEN];
        record.encode(&mut rec);
        let at = layout.header.layer_table_offset as usize + l * LAYER_RECORD_LEN;
        blob[at..at + LAYER_RECORD_LEN].copy_from_slice(&rec);

        let w_at = offs.weights as usize;
        for (dst, &w) in blob[w_at..w_at + q.weights.len()]
            .iter_mut()
            .zip(&q.weights)
        {
            *dst = w as u8;
        }
        for (c, &s_w) in q.scales.iter().enumerate() {
            let acc_scale = s_in * s_w;
            let bias = (f64::from(conv.bias[c]) / acc_scale)
                .round()
                .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
            let (m, n) = quantize_multiplier(acc_scale / s_out);
            let b_at = offs.bias as usize + 4 * c;
            blob[b_at..b_at + 4].copy_from_slice(&bias.to_le_bytes());
            let m_at = offs.multiplier as usize + 4 * c;
            blob[m_at..m_at + 4].copy_from_slice(&m.to_le_bytes());
            blob[offs.shift as usize + c] = n;
        }
    }

    // NUMERICS.md §7: D_q = rq(Σ a·u, M_D, n_D), real multiplier s_F / (2¹⁹·s_D).
    let features = out_params[model.last_feature_layer()];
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
    let mut fusion_bytes = [0u8; FUSION_RECORD_LEN];
    fusion.encode(&mut fusion_bytes);
    let f_at = layout.header.fusion_offset as usize;
    blob[f_at..f_at + FUSION_RECORD_LEN].copy_from_slice(&fusion_bytes);

    if model.head.is_some() {
        // NUMERICS.md §6: the table of the head's output (logit) scale s_L.
        let s_l = out_params[layers.len() - 1].scale;
        let t_at = layout.header.softmax_offset as usize;
        for (i, e) in softmax_exp_table(s_l).iter().enumerate() {
            blob[t_at + 4 * i..t_at + 4 * i + 4].copy_from_slice(&e.to_le_bytes());
        }
    }
    seal(&mut blob);
    Model::parse(&blob)?;
    Ok(QuantizedModel {
        blob,
        weights: weight_report,
    })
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

    #[test]
    fn weights_are_per_channel_symmetric() {
        let conv = Conv {
            kernel: 1,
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
