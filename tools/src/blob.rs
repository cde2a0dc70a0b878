//! Quantized model blobs as owned data, written by the engine's one writer (docs/FORMAT.md §2
//! version 1, §2.1 version 2).
//!
//! [`BlobContents`] owns everything a blob says — header fields, the op table (version 2),
//! one [`QuantLayer`] per conv with its int8 tensors, the fusion record and the softmax table —
//! and [`write_blob`] hands it to the engine's writer (`autoscaler::format::BlobSpec`), which
//! lays it out canonically and is also what the engine's own tests build blobs with: one
//! writer, so the shipped blobs keep their bytes.

pub use autoscaler::format::{OpCode, OpRecord, OP_RECORD_LEN};

use autoscaler::format::{
    BlobSpec, FusionRecord, InputKind, InputNorm, LayerKind, LayerRecord, LayerTensors,
    NetworkSpec, NormRounding, Variant, NET_INPUT, SOFTMAX_TABLE_LEN,
};

/// Layer record kind 2 (FORMAT.md §2.1): depthwise 3×3.
pub const DEPTHWISE_3X3: u8 = LayerKind::Depthwise3x3 as u8;
/// Largest op count of a version-2 blob (the engine's bound).
pub const MAX_OPS: usize = autoscaler::graph::MAX_OPS;
/// Largest conv (layer record) count of a blob (the engine's bound).
pub const MAX_CONV_LAYERS: usize = autoscaler::format::MAX_LAYERS;
/// The "no op" / "the net's input" reference of an op record.
pub const NO_OP: u16 = NET_INPUT;

/// One conv layer: its record (the offset fields are filled in by [`write_blob`]) and tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct QuantLayer {
    /// The layer record; `weights_offset` … `shift_offset` are ignored.
    pub record: LayerRecord,
    /// Whether the weights are depthwise, `[out][ky][kx]` (version 2 only).
    pub depthwise: bool,
    /// i8 weights `[out][ky][kx][in]` (depthwise `[out][ky][kx]`).
    pub weights: Vec<i8>,
    /// i32 bias per output channel.
    pub bias: Vec<i32>,
    /// i32 multiplier per output channel.
    pub multipliers: Vec<i32>,
    /// u8 shift per output channel.
    pub shifts: Vec<u8>,
}

impl QuantLayer {
    /// Expected weight count: `out·k·k·in` (depthwise `out·k·k`).
    pub fn weights_len(&self) -> usize {
        let r = &self.record;
        let k = r.kind.kernel();
        let per = if self.depthwise {
            1
        } else {
            usize::from(r.in_channels)
        };
        usize::from(r.out_channels) * k * k * per
    }
}

/// How the blob states the network.
#[derive(Debug, Clone, PartialEq)]
pub enum BlobGraph {
    /// Format version 1 (FORMAT.md §2): the block counts fix the layout.
    Blocks {
        /// Feature blocks.
        feature_blocks: u8,
        /// Attention blocks.
        attention_blocks: u8,
    },
    /// Format version 2 (FORMAT.md §2.1): the op table.
    Ops {
        /// Header flag bit 0: normalise descriptors (NUMERICS.md §12).
        normalize: bool,
        /// Header flag bit 1: the input normalisation (NUMERICS.md §13).
        input_norm: InputNorm,
        /// Header flag bit 2: the norm correction (NUMERICS.md §12).
        norm_rounding: NormRounding,
        /// The op records, feature ops then attention ops.
        ops: Vec<OpRecord>,
    },
}

/// Everything a blob holds.
#[derive(Debug, Clone, PartialEq)]
pub struct BlobContents {
    /// Variant (version 2: single or attention).
    pub variant: Variant,
    /// Input kind.
    pub input: InputKind,
    /// Feature channels C (version 2: the descriptor channels, F's).
    pub channels: u16,
    /// Scale factors `(num, den)`, 1..=4 of them.
    pub scales: Vec<(u8, u8)>,
    /// The network.
    pub graph: BlobGraph,
    /// The conv layers, in table order.
    pub layers: Vec<QuantLayer>,
    /// The fusion record.
    pub fusion: FusionRecord,
    /// The softmax table (attention models).
    pub softmax: Option<[u32; SOFTMAX_TABLE_LEN]>,
}

/// Why a blob cannot be written: the engine writer's error.
pub use autoscaler::format::WriteError as BlobError;

/// Lays out and seals the blob of `c` with the engine's writer (`autoscaler::format::BlobSpec`,
/// the one writer: see the module documentation).
///
/// # Errors
/// [`BlobError`] when a count exceeds the format, a tensor has the wrong length, the softmax
/// table does not match the variant or the blob would exceed 4 GiB.
pub fn write_blob(c: &BlobContents) -> Result<Vec<u8>, BlobError> {
    let layers: Vec<LayerTensors<'_>> = c
        .layers
        .iter()
        .map(|q| {
            let mut record = q.record;
            if q.depthwise {
                record.kind = LayerKind::Depthwise3x3;
            }
            LayerTensors {
                record,
                weights: &q.weights,
                bias: &q.bias,
                multipliers: &q.multipliers,
                shifts: &q.shifts,
            }
        })
        .collect();
    let network = match &c.graph {
        BlobGraph::Blocks {
            feature_blocks,
            attention_blocks,
        } => NetworkSpec::Blocks {
            feature_blocks: *feature_blocks,
            attention_blocks: *attention_blocks,
        },
        BlobGraph::Ops {
            normalize,
            input_norm,
            norm_rounding,
            ops,
        } => NetworkSpec::Ops {
            normalize: *normalize,
            input_norm: *input_norm,
            norm_rounding: *norm_rounding,
            ops,
        },
    };
    let spec = BlobSpec {
        variant: c.variant,
        input: c.input,
        channels: c.channels,
        scales: &c.scales,
        network,
        layers: &layers,
        fusion: c.fusion,
        softmax: c.softmax.as_ref(),
    };
    let mut blob = vec![0u8; spec.blob_len()?];
    spec.write(&mut blob)?;
    Ok(blob)
}

/// The layer kind of a `k`×`k` conv.
pub fn layer_kind(kernel: usize) -> LayerKind {
    if kernel == 1 {
        LayerKind::Conv1x1
    } else {
        LayerKind::Conv3x3
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn depthwise_layer(c: u16) -> QuantLayer {
        QuantLayer {
            record: LayerRecord {
                kind: LayerKind::Conv3x3,
                relu: true,
                residual: false,
                in_channels: c,
                out_channels: c,
                input_zero: 0,
                output_zero: -128,
                residual_zero: 0,
                residual_shift: 0,
                residual_multiplier: 0,
                input_scale: 1.0 / 128.0,
                output_scale: 0.02,
                weights_offset: 0,
                bias_offset: 0,
                multiplier_offset: 0,
                shift_offset: 0,
            },
            depthwise: true,
            weights: (0..usize::from(c) * 9).map(|i| i as i8).collect(),
            bias: vec![7; usize::from(c)],
            multipliers: vec![1 << 30; usize::from(c)],
            shifts: vec![30; usize::from(c)],
        }
    }

    fn contents() -> BlobContents {
        BlobContents {
            variant: Variant::Single,
            input: InputKind::Gray,
            channels: 3,
            scales: vec![(1, 1)],
            graph: BlobGraph::Ops {
                normalize: false,
                input_norm: InputNorm::None,
                norm_rounding: NormRounding::Nearest,
                ops: vec![OpRecord {
                    code: OpCode::Conv,
                    attention: false,
                    stride: 2,
                    depthwise: true,
                    relu: false,
                    input_a: NO_OP,
                    input_b: NO_OP,
                    param: 0,
                    output_zero: -128,
                    multiplier: [0; 2],
                    shift: [0; 2],
                }],
            },
            layers: vec![depthwise_layer(3)],
            fusion: FusionRecord {
                multiplier: 1 << 30,
                shift: 40,
                feature_zero: -128,
                feature_scale: 0.02,
                descriptor_scale: 0.01,
            },
            softmax: None,
        }
    }

    #[test]
    fn version_2_layout_and_records() {
        let b = write_blob(&contents()).unwrap();
        let u16_at = |at: usize| u16::from_le_bytes([b[at], b[at + 1]]);
        let u32_at = |at: usize| u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]);
        assert_eq!(u16_at(8), 2);
        assert_eq!((b[21], b[22]), (0, 0));
        assert_eq!((u16_at(40), u16_at(56), u16_at(58)), (1, 1, 24));
        // header 64, one layer record, one op record, fusion, no softmax, tensors.
        assert_eq!(u32_at(44), 64);
        assert_eq!(u32_at(60), 64 + 48);
        assert_eq!(u32_at(48), 64 + 48 + 24);
        assert_eq!(u32_at(52), 0);
        let rec = &b[64..112];
        assert_eq!(rec[0], DEPTHWISE_3X3);
        let w = u32_at(64 + 24) as usize;
        assert_eq!(w, 64 + 48 + 24 + 16);
        assert_eq!(
            b[w..w + 27],
            (0..27).map(|i| i as u8).collect::<Vec<_>>()[..]
        );
        // 27 weight bytes padded to 28, then biases.
        assert_eq!(u32_at(64 + 28) as usize, w + 28);
        let op = &b[112..136];
        assert_eq!(&op[..4], &[0, 0, 2, 1]);
        assert_eq!(op[10] as i8, -128);
        assert_eq!(u32_at(12) as usize, b.len());
        let crc = autoscaler::format::crc32(&b[..b.len() - 4]);
        assert_eq!(u32_at(b.len() - 4), crc);
    }

    #[test]
    fn bad_contents_are_errors_not_panics() {
        let mut c = contents();
        c.layers[0].weights.pop();
        assert!(matches!(
            write_blob(&c),
            Err(BlobError::TensorLength {
                tensor: "weight",
                expected: 27,
                found: 26,
                ..
            })
        ));
        let mut c = contents();
        c.softmax = Some([0; SOFTMAX_TABLE_LEN]);
        assert_eq!(write_blob(&c), Err(BlobError::Softmax));
        let mut c = contents();
        if let BlobGraph::Ops { ops, .. } = &mut c.graph {
            let op = ops[0];
            ops.resize(MAX_OPS + 1, op);
        }
        let e = write_blob(&c).unwrap_err();
        assert!(e.to_string().contains("65 ops"), "{e}");
        let mut c = contents();
        c.scales.clear();
        assert!(write_blob(&c).is_err());
    }
}
