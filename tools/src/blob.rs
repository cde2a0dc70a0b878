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

use autoscaler::format::{
    seal, FusionRecord, InputKind, LayerKind, LayerRecord, Variant, CRC_LEN, FUSION_RECORD_LEN,
    HEADER_LEN, LAYER_RECORD_LEN, MAGIC, SOFTMAX_TABLE_LEN,
};

/// Byte ranges of the 64-byte header (FORMAT.md §2, §2.1).
pub mod header {
    use core::ops::Range;
    /// `b"ASCALER\0"`.
    pub const MAGIC: Range<usize> = 0..8;
    /// u16 format version.
    pub const VERSION: Range<usize> = 8..10;
    /// u16 header length (64).
    pub const HEADER_LEN: Range<usize> = 10..12;
    /// u32 total length.
    pub const TOTAL_LEN: Range<usize> = 12..16;
    /// u8 variant.
    pub const VARIANT: usize = 16;
    /// u8 input channels.
    pub const INPUT: usize = 17;
    /// u16 channels C.
    pub const CHANNELS: Range<usize> = 18..20;
    /// u8 scale count K.
    pub const SCALE_COUNT: usize = 20;
    /// Version 1: feature blocks; version 2: flags (bit 0 normalise).
    pub const BYTE_21: usize = 21;
    /// Version 1: attention blocks; version 2: reserved.
    pub const BYTE_22: usize = 22;
    /// `num[k]` at 24 + k.
    pub const SCALE_NUM: usize = 24;
    /// `den[k]` at 32 + k.
    pub const SCALE_DEN: usize = 32;
    /// u16 layer count.
    pub const LAYER_COUNT: Range<usize> = 40..42;
    /// u16 layer record length (48).
    pub const LAYER_RECORD_LEN: Range<usize> = 42..44;
    /// u32 layer table offset.
    pub const LAYER_TABLE: Range<usize> = 44..48;
    /// u32 fusion record offset.
    pub const FUSION: Range<usize> = 48..52;
    /// u32 softmax table offset.
    pub const SOFTMAX: Range<usize> = 52..56;
    /// Version 2: u16 op count.
    pub const OP_COUNT: Range<usize> = 56..58;
    /// Version 2: u16 op record length (24).
    pub const OP_RECORD_LEN: Range<usize> = 58..60;
    /// Version 2: u32 op table offset.
    pub const OP_TABLE: Range<usize> = 60..64;
}

/// Layer record kind 2 (FORMAT.md §2.1): depthwise 3×3.
pub const DEPTHWISE_3X3: u8 = 2;

/// Version-2 op record length (FORMAT.md §2.1).
pub const OP_RECORD_LEN: usize = 24;
/// Largest op count of a version-2 blob.
pub const MAX_OPS: usize = 64;
/// Largest conv (layer record) count of a version-2 blob.
pub const MAX_CONV_LAYERS: usize = 32;
/// The "no op" / "the net's input" reference of an op record.
pub const NO_OP: u16 = 0xFFFF;

/// Op kind codes of FORMAT.md §2.1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum OpCode {
    /// k×k conv of a layer record.
    Conv = 0,
    /// `max(q, z)`.
    Relu = 1,
    /// Bilinear resampling to another op's size.
    Upsample = 2,
    /// Channel concatenation of two inputs.
    Concat = 3,
    /// Sum of two inputs.
    Add = 4,
}

/// One 24-byte op record (FORMAT.md §2.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpRecord {
    /// Kind.
    pub kind: OpCode,
    /// 0 feature, 1 attention.
    pub attention: bool,
    /// Conv stride (1 or 2); 1 for the other kinds.
    pub stride: u8,
    /// Flag bit 0 (conv).
    pub depthwise: bool,
    /// Flag bit 1 (add).
    pub relu: bool,
    /// Input a: an earlier op, or [`NO_OP`] for the net's input.
    pub input_a: u16,
    /// Conv: the residual op or [`NO_OP`]; concat, add: the second input; else [`NO_OP`].
    pub input_b: u16,
    /// Conv: layer record index; upsample: the op whose size it takes; else [`NO_OP`].
    pub aux: u16,
    /// Output zero point.
    pub output_zero: i8,
    /// Concat, add: `(M_a, M_b)`.
    pub multipliers: [i32; 2],
    /// Concat, add: `(n_a, n_b)`.
    pub shifts: [u8; 2],
}

impl OpRecord {
    /// Writes the record (reserved bytes 0).
    pub fn encode(&self, out: &mut [u8; OP_RECORD_LEN]) {
        *out = [0; OP_RECORD_LEN];
        out[0] = self.kind as u8;
        out[1] = u8::from(self.attention);
        out[2] = self.stride;
        out[3] = u8::from(self.depthwise) | (u8::from(self.relu) << 1);
        out[4..6].copy_from_slice(&self.input_a.to_le_bytes());
        out[6..8].copy_from_slice(&self.input_b.to_le_bytes());
        out[8..10].copy_from_slice(&self.aux.to_le_bytes());
        out[10] = self.output_zero as u8;
        out[12..16].copy_from_slice(&self.multipliers[0].to_le_bytes());
        out[16..20].copy_from_slice(&self.multipliers[1].to_le_bytes());
        out[20] = self.shifts[0];
        out[21] = self.shifts[1];
    }
}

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
    let (version, byte21, byte22, ops_len) = match &c.graph {
        BlobGraph::Blocks {
            feature_blocks,
            attention_blocks,
        } => (1u16, *feature_blocks, *attention_blocks, 0usize),
        BlobGraph::Ops { normalize, ops } => (2, u8::from(*normalize), 0, ops.len()),
    };
    let h = &mut blob[..HEADER_LEN];
    h[header::MAGIC].copy_from_slice(&MAGIC);
    h[header::VERSION].copy_from_slice(&version.to_le_bytes());
    h[header::HEADER_LEN].copy_from_slice(&(HEADER_LEN as u16).to_le_bytes());
    h[header::TOTAL_LEN].copy_from_slice(&total.to_le_bytes());
    h[header::VARIANT] = c.variant as u8;
    h[header::INPUT] = c.input as u8;
    h[header::CHANNELS].copy_from_slice(&c.channels.to_le_bytes());
    h[header::SCALE_COUNT] = c.scales.len() as u8;
    // Version 1: feature and attention blocks; version 2: flags and a reserved 0.
    h[header::BYTE_21] = byte21;
    h[header::BYTE_22] = byte22;
    for (k, &(n, d)) in c.scales.iter().enumerate() {
        h[header::SCALE_NUM + k] = n;
        h[header::SCALE_DEN + k] = d;
    }
    h[header::LAYER_COUNT].copy_from_slice(&(c.layers.len() as u16).to_le_bytes());
    h[header::LAYER_RECORD_LEN].copy_from_slice(&(LAYER_RECORD_LEN as u16).to_le_bytes());
    h[header::LAYER_TABLE].copy_from_slice(&off32(layer_table)?.to_le_bytes());
    h[header::FUSION].copy_from_slice(&off32(fusion)?.to_le_bytes());
    h[header::SOFTMAX].copy_from_slice(&off32(softmax)?.to_le_bytes());
    if version == 2 {
        h[header::OP_COUNT].copy_from_slice(&(ops_len as u16).to_le_bytes());
        h[header::OP_RECORD_LEN].copy_from_slice(&(OP_RECORD_LEN as u16).to_le_bytes());
        h[header::OP_TABLE].copy_from_slice(&off32(op_table)?.to_le_bytes());
    }

    for (l, (q, &(w, b, m, s))) in c.layers.iter().zip(&offsets).enumerate() {
        let mut rec = q.record;
        rec.weights_offset = off32(w)?;
        rec.bias_offset = off32(b)?;
        rec.multiplier_offset = off32(m)?;
        rec.shift_offset = off32(s)?;
        let mut rb = [0u8; LAYER_RECORD_LEN];
        rec.encode(&mut rb);
        if q.depthwise {
            // FORMAT.md §2.1: layer kind 2, depthwise 3×3.
            rb[0] = DEPTHWISE_3X3;
        }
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
                    kind: OpCode::Conv,
                    attention: false,
                    stride: 2,
                    depthwise: true,
                    relu: false,
                    input_a: NO_OP,
                    input_b: NO_OP,
                    aux: 0,
                    output_zero: -128,
                    multipliers: [0; 2],
                    shifts: [0; 2],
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
