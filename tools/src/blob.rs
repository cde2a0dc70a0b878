//! The one writer of quantized model blobs (docs/FORMAT.md §2 version 1, §2.1 version 2).
//!
//! [`BlobContents`] holds everything a blob says — header fields, the op table (version 2),
//! one [`QuantLayer`] per conv with its int8 tensors, the fusion record and the softmax table —
//! and [`write_blob`] lays it out canonically: header, layer table, op table (version 2),
//! fusion record, softmax table (attention only), then per layer weights, biases, multipliers
//! and shifts (each section 4-aligned), then the CRC. For version 1 this is exactly
//! `autoscaler::format::BlobLayout`'s layout, so the shipped blobs keep their bytes.
//!
//! The writer checks what it needs to lay the blob out (counts, lengths, references that fit
//! their fields) and returns a [`BlobError`] naming the problem; everything else is the
//! parser's job (`autoscaler::Model::parse`).

use std::fmt;

pub use autoscaler::format::{OpCode, OpRecord, OP_RECORD_LEN};

use autoscaler::format::{
    seal, FusionRecord, Header, InputKind, LayerKind, LayerRecord, Variant, CRC_LEN,
    FUSION_RECORD_LEN, HEADER_LEN, LAYER_RECORD_LEN, NET_INPUT, SOFTMAX_TABLE_LEN, VERSION,
    VERSION_1,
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

/// Why a blob cannot be written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BlobError {
    /// Too many scales, ops or layers for the format.
    TooMany {
        /// What.
        what: &'static str,
        /// How many.
        count: usize,
        /// The format's limit.
        max: usize,
    },
    /// A layer's tensors do not have the lengths its record implies.
    TensorLength {
        /// Layer index.
        layer: usize,
        /// Which tensor.
        tensor: &'static str,
        /// Expected length.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// The softmax table's presence does not match the variant.
    Softmax,
    /// The blob would be larger than 4 GiB.
    TooLarge,
}

impl fmt::Display for BlobError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooMany { what, count, max } => {
                write!(f, "{count} {what}, the blob format holds at most {max}")
            }
            Self::TensorLength {
                layer,
                tensor,
                expected,
                found,
            } => write!(
                f,
                "layer {layer}: {found} {tensor} values, its record implies {expected}"
            ),
            Self::Softmax => write!(
                f,
                "a softmax table is present exactly when the variant is attention"
            ),
            Self::TooLarge => write!(f, "the blob would exceed 4 GiB"),
        }
    }
}

impl std::error::Error for BlobError {}

fn align4(v: usize) -> usize {
    (v + 3) & !3
}

/// Lays out and seals the blob of `c` (see the module documentation).
///
/// # Errors
/// [`BlobError`] when a count exceeds the format, a tensor has the wrong length, the softmax
/// table does not match the variant or the blob would exceed 4 GiB.
pub fn write_blob(c: &BlobContents) -> Result<Vec<u8>, BlobError> {
    if c.scales.is_empty() || c.scales.len() > 4 {
        return Err(BlobError::TooMany {
            what: "scales",
            count: c.scales.len(),
            max: 4,
        });
    }
    if c.softmax.is_some() != (c.variant == Variant::Attention) {
        return Err(BlobError::Softmax);
    }
    let op_count = match &c.graph {
        BlobGraph::Blocks { .. } => 0,
        BlobGraph::Ops { ops, .. } => {
            if ops.len() > MAX_OPS || ops.is_empty() {
                return Err(BlobError::TooMany {
                    what: "ops",
                    count: ops.len(),
                    max: MAX_OPS,
                });
            }
            if c.layers.len() > MAX_CONV_LAYERS {
                return Err(BlobError::TooMany {
                    what: "conv layers",
                    count: c.layers.len(),
                    max: MAX_CONV_LAYERS,
                });
            }
            ops.len()
        }
    };
    if c.layers.len() > usize::from(u16::MAX) {
        return Err(BlobError::TooMany {
            what: "conv layers",
            count: c.layers.len(),
            max: usize::from(u16::MAX),
        });
    }
    for (l, q) in c.layers.iter().enumerate() {
        let out = usize::from(q.record.out_channels);
        for (tensor, expected, found) in [
            ("weight", q.weights_len(), q.weights.len()),
            ("bias", out, q.bias.len()),
            ("multiplier", out, q.multipliers.len()),
            ("shift", out, q.shifts.len()),
        ] {
            if expected != found {
                return Err(BlobError::TensorLength {
                    layer: l,
                    tensor,
                    expected,
                    found,
                });
            }
        }
    }

    // Layout.
    let layer_table = HEADER_LEN;
    let op_table = layer_table + c.layers.len() * LAYER_RECORD_LEN;
    let fusion = op_table + op_count * OP_RECORD_LEN;
    let mut at = fusion + FUSION_RECORD_LEN;
    let softmax = if c.softmax.is_some() {
        let s = at;
        at += 4 * SOFTMAX_TABLE_LEN;
        s
    } else {
        0
    };
    let mut offsets = Vec::with_capacity(c.layers.len());
    for q in &c.layers {
        let out = usize::from(q.record.out_channels);
        let w = at;
        at = align4(at + q.weights.len());
        let b = at;
        at += 4 * out;
        let m = at;
        at += 4 * out;
        let s = at;
        at = align4(at + out);
        offsets.push((w, b, m, s));
    }
    at += CRC_LEN;
    let total = u32::try_from(at).map_err(|_| BlobError::TooLarge)?;
    let off32 = |v: usize| u32::try_from(v).map_err(|_| BlobError::TooLarge);

    let mut blob = vec![0u8; at];
    let (version, feature_blocks, attention_blocks, normalize, ops_len) = match &c.graph {
        BlobGraph::Blocks {
            feature_blocks,
            attention_blocks,
        } => (VERSION_1, *feature_blocks, *attention_blocks, false, 0usize),
        BlobGraph::Ops { normalize, ops } => (VERSION, 0, 0, *normalize, ops.len()),
    };
    let mut scale_num = [0u8; 4];
    let mut scale_den = [0u8; 4];
    for (k, &(n, d)) in c.scales.iter().enumerate().take(4) {
        scale_num[k] = n;
        scale_den[k] = d;
    }
    let header = Header {
        total_len: total,
        variant: c.variant,
        input: c.input,
        channels: c.channels,
        scale_count: c.scales.len() as u8,
        feature_blocks,
        attention_blocks,
        scale_num,
        scale_den,
        layer_count: c.layers.len() as u16,
        layer_table_offset: off32(layer_table)?,
        fusion_offset: off32(fusion)?,
        softmax_offset: off32(softmax)?,
        version,
        normalize,
        op_count: ops_len as u16,
        op_table_offset: if version == VERSION_1 {
            0
        } else {
            off32(op_table)?
        },
    };
    let mut hb = [0u8; HEADER_LEN];
    header.encode(&mut hb);
    blob[..HEADER_LEN].copy_from_slice(&hb);

    for (l, (q, &(w, b, m, s))) in c.layers.iter().zip(&offsets).enumerate() {
        let mut rec = q.record;
        if q.depthwise {
            rec.kind = LayerKind::Depthwise3x3;
        }
        rec.weights_offset = off32(w)?;
        rec.bias_offset = off32(b)?;
        rec.multiplier_offset = off32(m)?;
        rec.shift_offset = off32(s)?;
        let mut rb = [0u8; LAYER_RECORD_LEN];
        rec.encode(&mut rb);
        let r_at = layer_table + l * LAYER_RECORD_LEN;
        blob[r_at..r_at + LAYER_RECORD_LEN].copy_from_slice(&rb);
        for (dst, &v) in blob[w..w + q.weights.len()].iter_mut().zip(&q.weights) {
            *dst = v as u8;
        }
        for (ch, (&bias, &mult)) in q.bias.iter().zip(&q.multipliers).enumerate() {
            blob[b + 4 * ch..b + 4 * ch + 4].copy_from_slice(&bias.to_le_bytes());
            blob[m + 4 * ch..m + 4 * ch + 4].copy_from_slice(&mult.to_le_bytes());
        }
        blob[s..s + q.shifts.len()].copy_from_slice(&q.shifts);
    }
    if let BlobGraph::Ops { ops, .. } = &c.graph {
        for (i, op) in ops.iter().enumerate() {
            let mut ob = [0u8; OP_RECORD_LEN];
            op.encode(&mut ob);
            let o_at = op_table + i * OP_RECORD_LEN;
            blob[o_at..o_at + OP_RECORD_LEN].copy_from_slice(&ob);
        }
    }
    let mut fb = [0u8; FUSION_RECORD_LEN];
    c.fusion.encode(&mut fb);
    blob[fusion..fusion + FUSION_RECORD_LEN].copy_from_slice(&fb);
    if let Some(table) = &c.softmax {
        for (i, e) in table.iter().enumerate() {
            blob[softmax + 4 * i..softmax + 4 * i + 4].copy_from_slice(&e.to_le_bytes());
        }
    }
    seal(&mut blob);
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
