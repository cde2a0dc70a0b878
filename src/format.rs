//! The quantized model blob (`docs/FORMAT.md` §2, §2.1): layout types shared by the reader
//! ([`Model::parse`], this crate) and the writer (`tools/convert-weights`), and the zero-copy,
//! fully validating parser — one file per concern: `crc` (the trailer), `header`, `records`
//! (layer and fusion records), `op_record` (format 2's op table), `lower` (op records → the
//! [`crate::graph::Graph`] every later stage walks, and format 1's layout lowered to op
//! records), `writer` (the one blob writer, into a caller's buffer) and `model` (the parser).
//!
//! Every record type has `encode(&self, &mut [u8; N])` and `decode(&[u8; N])`; `decode` checks
//! everything that one record alone can violate, [`Model::parse`] checks the rest (bounds,
//! alignment, consistency between records). A writer that builds records, encodes them and
//! appends [`crc32`] produces exactly what the parser accepts.
//!
//! The parser reads multi-byte values with `from_le_bytes`, so the buffer needs no alignment
//! (`include_bytes!` in flash works as is) and no input, however malformed, makes it panic.

mod crc;
mod header;
mod lower;
mod model;
mod op_record;
mod records;
mod writer;

pub use crc::crc32;
pub use header::Header;
pub use model::{Layer, Model};
pub use op_record::{OpCode, OpRecord, NET_INPUT, OP_RECORD_LEN};
pub use records::{FusionRecord, LayerRecord};
pub use writer::{seal, BlobSpec, LayerTensors, NetworkSpec, WriteError};

use crate::error::{FormatError, Section};
use crate::graph::{Graph, MAX_OPS};
use crate::numerics::{multiplier_is_valid, MAX_SCALES, SOFTMAX_ONE};

/// First 8 bytes of every blob.
pub const MAGIC: [u8; 8] = *b"ASCALER\0";
/// The newest format version this crate reads and writes (FORMAT.md §2.1: the op table).
pub const VERSION: u16 = 2;
/// The first format version, whose header fixes the layout by block counts; still read.
pub const VERSION_1: u16 = 1;
/// Length of the header.
pub const HEADER_LEN: usize = 64;
/// Length of one layer record.
pub const LAYER_RECORD_LEN: usize = 48;
/// Length of the fusion record.
pub const FUSION_RECORD_LEN: usize = 16;
/// Number of u32 entries of the softmax table (1024 bytes).
pub const SOFTMAX_TABLE_LEN: usize = 256;
/// Length of the CRC-32 trailer.
pub const CRC_LEN: usize = 4;
/// Largest channel count C (and largest input/output channel count of any layer).
pub const MAX_CHANNELS: u16 = 256;
/// Largest number of residual blocks in the feature net and in the attention net.
pub const MAX_BLOCKS: u8 = 8;
/// Largest numerator or denominator of a scale factor.
pub const MAX_SCALE_TERM: u8 = 16;
/// Largest layer count `L = 1 + 2·8 + 2·8 + 1`.
pub const MAX_LAYERS: usize = 1 + 2 * MAX_BLOCKS as usize * 2 + 1;

/// Model variant (header byte 16; NUMERICS.md §7).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// Feature net alone at factor 1: `D = F_1`.
    Single = 0,
    /// Up-sampled features of every scale concatenated: `K·C` descriptor channels.
    Concat = 1,
    /// AutoScaler: softmax attention over the scales.
    Attention = 2,
}

impl Variant {
    /// Decodes header byte 16.
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Variant::Single),
            1 => Some(Variant::Concat),
            2 => Some(Variant::Attention),
            _ => None,
        }
    }
}

/// Input kind (header byte 17 = number of channels; NUMERICS.md §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputKind {
    /// One channel.
    Gray = 1,
    /// Three channels, R, G, B.
    Rgb = 3,
}

impl InputKind {
    /// Decodes header byte 17.
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            1 => Some(InputKind::Gray),
            3 => Some(InputKind::Rgb),
            _ => None,
        }
    }
    /// Number of input channels.
    pub fn channels(self) -> usize {
        self as usize
    }
}

/// Input normalisation before the pyramid (NUMERICS.md §13; format version 2, header byte 21
/// bit 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InputNorm {
    /// The picture as it is (every blob before §13).
    #[default]
    None,
    /// Each channel mapped by a table from the whole picture's mean and spread
    /// (`"input_norm": "image"`).
    Image,
}

/// How a normalising model rounds its unit descriptors (NUMERICS.md §12; format version 2,
/// header byte 21 bit 2, which needs bit 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NormRounding {
    /// Each component to the nearest (every blob before the norm correction).
    #[default]
    Nearest,
    /// Then up to two single steps towards `Σ y² = 127²`
    /// ([`crate::numerics::correct_descriptor_norm`]).
    NormExact,
}

/// Layer kind (layer record byte 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayerKind {
    /// 3×3 convolution, stride 1, zero padding 1.
    Conv3x3 = 0,
    /// 1×1 convolution (the attention head, pointwise convs).
    Conv1x1 = 1,
    /// Depthwise 3×3 convolution, zero padding 1 (format version 2): weights `[out][ky][kx]`.
    Depthwise3x3 = 2,
}

impl LayerKind {
    /// Decodes layer record byte 0.
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(LayerKind::Conv3x3),
            1 => Some(LayerKind::Conv1x1),
            2 => Some(LayerKind::Depthwise3x3),
            _ => None,
        }
    }
    /// Kernel side (3 or 1).
    pub fn kernel(self) -> usize {
        match self {
            LayerKind::Conv3x3 | LayerKind::Depthwise3x3 => 3,
            LayerKind::Conv1x1 => 1,
        }
    }
    /// Input channels each output channel reads: all of them, or one for depthwise.
    pub fn reads_all_channels(self) -> bool {
        self != LayerKind::Depthwise3x3
    }
}

/// A scale factor `s = num/den` (NUMERICS.md §2); the image at factor s is `1/s` times as large.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Scale {
    /// Numerator, 1..=16.
    pub num: u8,
    /// Denominator, 1..=16.
    pub den: u8,
}

impl Scale {
    /// Whether this is factor 1 (the image used as is).
    pub fn is_unit(self) -> bool {
        self.num == self.den
    }
    /// Size of an axis of length `len` at this factor (NUMERICS.md §2).
    pub fn size(self, len: usize) -> Option<usize> {
        crate::numerics::pyramid_size(len, self.num.into(), self.den.into())
    }
}

fn rd_u16(b: &[u8], o: usize) -> u16 {
    let mut a = [0u8; 2];
    if let Some(s) = b.get(o..o + 2) {
        a.copy_from_slice(s);
    }
    u16::from_le_bytes(a)
}

fn rd_u32(b: &[u8], o: usize) -> u32 {
    let mut a = [0u8; 4];
    if let Some(s) = b.get(o..o + 4) {
        a.copy_from_slice(s);
    }
    u32::from_le_bytes(a)
}

fn rd_i32(b: &[u8], o: usize) -> i32 {
    rd_u32(b, o) as i32
}

fn rd_f32(b: &[u8], o: usize) -> f32 {
    f32::from_bits(rd_u32(b, o))
}

fn wr(out: &mut [u8], o: usize, v: &[u8]) {
    if let Some(d) = out.get_mut(o..o + v.len()) {
        d.copy_from_slice(v);
    }
}

fn check_zero(
    b: &[u8],
    range: core::ops::Range<usize>,
    section: Section,
) -> Result<(), FormatError> {
    for o in range {
        if b.get(o).copied().unwrap_or(0) != 0 {
            return Err(FormatError::ReservedNotZero { offset: o, section });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_known_vectors() {
        assert_eq!(crc32(b""), 0);
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(
            crc32(b"The quick brown fox jumps over the lazy dog"),
            0x414F_A339
        );
    }

    fn header() -> Header {
        Header {
            total_len: 1000,
            variant: Variant::Attention,
            input: InputKind::Rgb,
            channels: 32,
            scale_count: 4,
            feature_blocks: 5,
            attention_blocks: 4,
            scale_num: [1, 1, 3, 2],
            scale_den: [2, 1, 2, 1],
            layer_count: 20,
            layer_table_offset: 64,
            fusion_offset: 1024,
            softmax_offset: 2048,
            version: VERSION_1,
            normalize: false,
            input_norm: InputNorm::None,
            norm_rounding: NormRounding::Nearest,
            op_count: 0,
            op_table_offset: 0,
        }
    }

    #[test]
    fn header_roundtrip_and_rejections() {
        let h = header();
        let mut b = [0u8; HEADER_LEN];
        h.encode(&mut b);
        assert_eq!(Header::decode(&b), Ok(h));
        let mut bad = b;
        bad[16] = 3;
        assert!(matches!(
            Header::decode(&bad),
            Err(FormatError::InvalidField {
                field: "variant",
                value: 3
            })
        ));
        let mut bad = b;
        bad[25] = 2; // duplicates 1/2·… no: 2/1 vs 1/2; make scale 1 equal scale 0
        bad[33] = 4; // 2/4 == 1/2
        assert!(matches!(
            Header::decode(&bad),
            Err(FormatError::InvalidScale { index: 1, .. })
        ));
        let mut bad = b;
        bad[56] = 1;
        assert!(matches!(
            Header::decode(&bad),
            Err(FormatError::ReservedNotZero { offset: 56, .. })
        ));
        let mut bad = b;
        bad[40] = 19;
        assert!(matches!(
            Header::decode(&bad),
            Err(FormatError::InvalidLayer {
                field: "layer count",
                ..
            })
        ));
        // Attention without factor 1.
        let mut h2 = h;
        h2.scale_num = [1, 2, 3, 2];
        h2.encode(&mut b);
        assert!(matches!(
            Header::decode(&b),
            Err(FormatError::InvalidScale { .. })
        ));
    }

    #[test]
    fn layer_and_fusion_roundtrip() {
        let r = LayerRecord {
            kind: LayerKind::Conv3x3,
            relu: true,
            residual: true,
            in_channels: 32,
            out_channels: 32,
            input_zero: -128,
            output_zero: -3,
            residual_zero: 7,
            residual_shift: 30,
            residual_multiplier: 1 << 30,
            input_scale: 0.5,
            output_scale: 0.25,
            weights_offset: 100,
            bias_offset: 200,
            multiplier_offset: 300,
            shift_offset: 400,
        };
        let mut b = [0u8; LAYER_RECORD_LEN];
        r.encode(&mut b);
        assert_eq!(LayerRecord::decode(&b, 3), Ok(r));
        let mut bad = b;
        bad[1] = 4;
        assert!(LayerRecord::decode(&bad, 3).is_err());
        let f = FusionRecord {
            multiplier: (1 << 30) + 5,
            shift: 40,
            feature_zero: -9,
            feature_scale: 0.1,
            descriptor_scale: 0.01,
        };
        let mut b = [0u8; FUSION_RECORD_LEN];
        f.encode(&mut b);
        assert_eq!(FusionRecord::decode(&b), Ok(f));
        b[6] = 1;
        assert!(FusionRecord::decode(&b).is_err());
    }

    /// What a format-1 table's layers must be: the stem from the input's channels, the second
    /// conv of each net's last block without ReLU, a 1×1 head C → K, nothing past it.
    #[test]
    fn format_1_layer_shapes() {
        let h = header();
        let layer = |i| lower::v1_layer(&h, i).unwrap();
        assert_eq!(layer(0).in_channels, 3);
        assert!(layer(0).relu && !layer(0).residual);
        assert!(
            layer(9).relu && !layer(9).residual,
            "feature block 4, conv 1"
        );
        assert!(
            !layer(10).relu && layer(10).residual,
            "feature block 4, conv 2"
        );
        assert!(
            layer(8).relu && layer(8).residual,
            "feature block 3, conv 2"
        );
        assert!(
            layer(11).relu && !layer(11).residual,
            "attention block 0, conv 1"
        );
        assert!(
            !layer(18).relu && layer(18).residual,
            "attention block 3, conv 2"
        );
        assert_eq!(layer(19).kind, LayerKind::Conv1x1);
        assert_eq!((layer(19).out_channels, layer(19).relu), (4, false));
        assert_eq!(lower::v1_layer(&h, 20), None);
    }

    #[test]
    fn short_and_wrong_buffers() {
        assert!(matches!(
            Model::parse(&[]),
            Err(FormatError::TooShort { .. })
        ));
        assert!(matches!(
            Model::parse(&[0u8; 100]),
            Err(FormatError::BadMagic { .. })
        ));
    }

    /// Builds a tiny valid attention blob with the writer and parses it.
    #[test]
    fn written_blob_roundtrip_parses() {
        extern crate std;
        use std::{vec, vec::Vec};
        let mut cfg = header();
        cfg.channels = 4;
        cfg.feature_blocks = 2;
        cfg.attention_blocks = 1;
        cfg.layer_count = cfg.expected_layer_count();
        let mut prev = 0i8;
        let mut block_in = 0i8;
        let mut records = Vec::new();
        for i in 0..usize::from(cfg.layer_count) {
            let s = lower::v1_layer(&cfg, i).unwrap();
            // Each block's first conv (odd indices before the head) reads the block input.
            if i % 2 == 1 && s.kind == LayerKind::Conv3x3 {
                block_in = prev;
            }
            let z_out = if s.relu { -128 } else { -(i as i8) };
            records.push(LayerRecord {
                kind: s.kind,
                relu: s.relu,
                residual: s.residual,
                in_channels: s.in_channels,
                out_channels: s.out_channels,
                input_zero: prev,
                output_zero: z_out,
                residual_zero: if s.residual { block_in } else { 0 },
                residual_shift: if s.residual { 30 } else { 0 },
                residual_multiplier: if s.residual { 1 << 30 } else { 0 },
                input_scale: 1.0,
                output_scale: 1.0,
                weights_offset: 0,
                bias_offset: 0,
                multiplier_offset: 0,
                shift_offset: 0,
            });
            prev = z_out;
        }
        type Tensors = (Vec<i8>, Vec<i32>, Vec<i32>, Vec<u8>);
        let tensors: Vec<Tensors> = records
            .iter()
            .map(|r| {
                let out = usize::from(r.out_channels);
                let k = r.kind.kernel();
                let w = vec![0i8; out * k * k * usize::from(r.in_channels)];
                (w, vec![0; out], vec![1 << 30; out], vec![40; out])
            })
            .collect();
        let layers: Vec<LayerTensors> = records
            .iter()
            .zip(&tensors)
            .map(|(r, (w, b, m, sh))| LayerTensors {
                record: *r,
                weights: w,
                bias: b,
                multipliers: m,
                shifts: sh,
            })
            .collect();
        let z_f = -4; // output zero of layer 4 (feature block 1 conv2, no ReLU)
        let f = FusionRecord {
            multiplier: 1 << 30,
            shift: 40,
            feature_zero: z_f,
            feature_scale: 1.0,
            descriptor_scale: 1.0,
        };
        let t = crate::numerics::softmax_exp_table(0.1);
        let spec = BlobSpec {
            variant: cfg.variant,
            input: cfg.input,
            channels: cfg.channels,
            scales: &[(1, 2), (1, 1), (3, 2), (2, 1)],
            network: NetworkSpec::Blocks {
                feature_blocks: 2,
                attention_blocks: 1,
            },
            layers: &layers,
            fusion: f,
            softmax: Some(&t),
        };
        let mut blob = vec![0u8; spec.blob_len().unwrap()];
        assert_eq!(
            spec.write(&mut blob[..10]),
            Err(WriteError::BufferTooSmall {
                needed: blob.len(),
                provided: 10
            })
        );
        assert_eq!(spec.write(&mut blob), Ok(blob.len()));
        let m = Model::parse(&blob).expect("valid blob");
        assert_eq!(m.layer_count(), 8);
        assert_eq!(m.descriptor_channels(), 4);
        assert_eq!(m.unit_scale(), Some(1));
        assert_eq!(m.softmax_table(), Some(t));
        let head = m.graph().head().map(|h| m.graph().ops()[h].layer());
        assert_eq!(head, Some(Some(7)));
        assert_eq!(m.layer(1).unwrap().multiplier(3), Some(1 << 30));
        // Any single flipped bit is caught (by the CRC at least), never a panic.
        for bit in 0..blob.len() * 8 {
            let mut b = blob.clone();
            b[bit / 8] ^= 1 << (bit % 8);
            assert!(Model::parse(&b).is_err());
        }
        // Truncations.
        for n in 0..blob.len() {
            assert!(Model::parse(&blob[..n]).is_err());
        }
        // Breaking the zero-point chain is an inconsistency even with a good CRC.
        let mut b = blob.clone();
        let at = HEADER_LEN + 2 * LAYER_RECORD_LEN + 6;
        b[at] = 5;
        seal(&mut b);
        assert!(matches!(
            Model::parse(&b),
            Err(FormatError::InvalidLayer {
                layer: 2,
                field: "input zero point",
                ..
            })
        ));
    }
}
