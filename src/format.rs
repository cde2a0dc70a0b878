//! The quantized model blob (`docs/FORMAT.md` §2): layout types shared by the reader
//! ([`Model::parse`], this crate) and the writer (`tools/convert-weights`), and the zero-copy,
//! fully validating parser.
//!
//! Every record type has `encode(&self, &mut [u8; N])` and `decode(&[u8; N])`; `decode` checks
//! everything that one record alone can violate, [`Model::parse`] checks the rest (bounds,
//! alignment, consistency between records). A writer that builds records, encodes them and
//! appends [`crc32`] produces exactly what the parser accepts.
//!
//! The parser reads multi-byte values with `from_le_bytes`, so the buffer needs no alignment
//! (`include_bytes!` in flash works as is) and no input, however malformed, makes it panic.

mod op_record;

pub use op_record::{OpCode, OpRecord, NET_INPUT, OP_RECORD_LEN};

use crate::error::{FormatError, Section};
use crate::graph::{Graph, Input, OpKind, MAX_OPS};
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

/// CRC-32 of zlib / IEEE 802.3 (reflected polynomial 0xEDB88320, init and final xor 0xFFFFFFFF).
pub fn crc32(bytes: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut c = 0xFFFF_FFFFu32;
    for &b in bytes {
        c = TABLE[((c ^ u32::from(b)) & 0xFF) as usize] ^ (c >> 8);
    }
    c ^ 0xFFFF_FFFF
}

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

/// The 64-byte header (FORMAT.md §2). Magic, version and the two record lengths are constants
/// written by [`Header::encode`] and checked by [`Header::decode`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Total length of the blob in bytes, CRC included.
    pub total_len: u32,
    /// Model variant.
    pub variant: Variant,
    /// Input kind.
    pub input: InputKind,
    /// Feature channels C, 1..=256.
    pub channels: u16,
    /// Number of scales K, 1..=4 (1 only for single).
    pub scale_count: u8,
    /// Feature blocks, 1..=8.
    pub feature_blocks: u8,
    /// Attention blocks: 0 unless the variant is attention, then 1..=8.
    pub attention_blocks: u8,
    /// Scale numerators; entries at index ≥ K are 0.
    pub scale_num: [u8; MAX_SCALES],
    /// Scale denominators; entries at index ≥ K are 0.
    pub scale_den: [u8; MAX_SCALES],
    /// Layer count L, equal to [`Header::expected_layer_count`].
    pub layer_count: u16,
    /// Offset of the layer table.
    pub layer_table_offset: u32,
    /// Offset of the fusion record.
    pub fusion_offset: u32,
    /// Offset of the softmax table, 0 when there is no attention.
    pub softmax_offset: u32,
    /// Format version: [`VERSION_1`] (layout from the block counts) or [`VERSION`] (op table).
    pub version: u16,
    /// Version 2: descriptors are L2-normalised (NUMERICS.md §12). Always false in version 1.
    pub normalize: bool,
    /// Version 2: number of op records (0 in version 1).
    pub op_count: u16,
    /// Version 2: offset of the op table (0 in version 1).
    pub op_table_offset: u32,
}

impl Header {
    /// `L = 1 + 2·feature_blocks + 2·attention_blocks + (1 if attention)`.
    pub fn expected_layer_count(&self) -> u16 {
        let head = u16::from(self.variant == Variant::Attention);
        1 + 2 * u16::from(self.feature_blocks) + 2 * u16::from(self.attention_blocks) + head
    }

    /// Scale `k`, if `k < K`.
    pub fn scale(&self, k: usize) -> Option<Scale> {
        if k >= usize::from(self.scale_count) {
            return None;
        }
        Some(Scale {
            num: *self.scale_num.get(k)?,
            den: *self.scale_den.get(k)?,
        })
    }

    /// Writes the header.
    pub fn encode(&self, out: &mut [u8; HEADER_LEN]) {
        *out = [0; HEADER_LEN];
        wr(out, 0, &MAGIC);
        wr(out, 8, &self.version.to_le_bytes());
        wr(out, 10, &(HEADER_LEN as u16).to_le_bytes());
        wr(out, 12, &self.total_len.to_le_bytes());
        out[16] = self.variant as u8;
        out[17] = self.input as u8;
        wr(out, 18, &self.channels.to_le_bytes());
        out[20] = self.scale_count;
        if self.version == VERSION_1 {
            out[21] = self.feature_blocks;
            out[22] = self.attention_blocks;
        } else {
            out[21] = u8::from(self.normalize);
            wr(out, 56, &self.op_count.to_le_bytes());
            wr(out, 58, &(OP_RECORD_LEN as u16).to_le_bytes());
            wr(out, 60, &self.op_table_offset.to_le_bytes());
        }
        out[24..24 + MAX_SCALES].copy_from_slice(&self.scale_num);
        out[32..32 + MAX_SCALES].copy_from_slice(&self.scale_den);
        wr(out, 40, &self.layer_count.to_le_bytes());
        wr(out, 42, &(LAYER_RECORD_LEN as u16).to_le_bytes());
        wr(out, 44, &self.layer_table_offset.to_le_bytes());
        wr(out, 48, &self.fusion_offset.to_le_bytes());
        wr(out, 52, &self.softmax_offset.to_le_bytes());
    }

    /// Reads and validates the header: magic, version, record lengths, reserved bytes, every
    /// enumerated field in range, scales valid and distinct, variant/K/blocks/L consistent.
    ///
    /// # Errors
    /// The first violated rule, as a [`FormatError`] carrying the offending value.
    pub fn decode(b: &[u8; HEADER_LEN]) -> Result<Self, FormatError> {
        let mut magic = [0u8; 8];
        magic.copy_from_slice(&b[0..8]);
        if magic != MAGIC {
            return Err(FormatError::BadMagic { found: magic });
        }
        let version = rd_u16(b, 8);
        if version != VERSION && version != VERSION_1 {
            return Err(FormatError::UnsupportedVersion { found: version });
        }
        let v1 = version == VERSION_1;
        let header_len = rd_u16(b, 10);
        if usize::from(header_len) != HEADER_LEN {
            return Err(FormatError::BadRecordLength {
                section: Section::Header,
                found: header_len,
            });
        }
        let record_len = rd_u16(b, 42);
        if usize::from(record_len) != LAYER_RECORD_LEN {
            return Err(FormatError::BadRecordLength {
                section: Section::LayerTable,
                found: record_len,
            });
        }
        check_zero(b, 23..24, Section::Header)?;
        check_zero(b, 24 + MAX_SCALES..32, Section::Header)?;
        check_zero(b, 32 + MAX_SCALES..40, Section::Header)?;
        if v1 {
            check_zero(b, 56..64, Section::Header)?;
        } else {
            let op_len = rd_u16(b, 58);
            if usize::from(op_len) != OP_RECORD_LEN {
                return Err(FormatError::BadRecordLength {
                    section: Section::OpTable,
                    found: op_len,
                });
            }
        }

        let invalid = |field, value: u32| FormatError::InvalidField {
            field,
            value: i64::from(value),
        };
        let variant = Variant::from_u8(b[16]).ok_or(invalid("variant", b[16].into()))?;
        let input = InputKind::from_u8(b[17]).ok_or(invalid("input channels", b[17].into()))?;
        let channels = rd_u16(b, 18);
        if !(1..=MAX_CHANNELS).contains(&channels) {
            return Err(invalid("feature channels", channels.into()));
        }
        let scale_count = b[20];
        let k_ok = match variant {
            Variant::Single => scale_count == 1,
            Variant::Concat => v1 && (2..=MAX_SCALES as u8).contains(&scale_count),
            Variant::Attention => (2..=MAX_SCALES as u8).contains(&scale_count),
        };
        if !k_ok {
            return Err(invalid("number of scales", scale_count.into()));
        }
        // Version 1: block counts; version 2: flags, and the op table says the rest.
        let (feature_blocks, attention_blocks, normalize) = if v1 {
            let feature_blocks = b[21];
            if !(1..=MAX_BLOCKS).contains(&feature_blocks) {
                return Err(invalid("feature blocks", feature_blocks.into()));
            }
            let attention_blocks = b[22];
            let ab_ok = match variant {
                Variant::Attention => (1..=MAX_BLOCKS).contains(&attention_blocks),
                _ => attention_blocks == 0,
            };
            if !ab_ok {
                return Err(invalid("attention blocks", attention_blocks.into()));
            }
            (feature_blocks, attention_blocks, false)
        } else {
            if b[21] & !1 != 0 {
                return Err(invalid("flags", b[21].into()));
            }
            check_zero(b, 22..23, Section::Header)?;
            (0, 0, b[21] & 1 != 0)
        };
        let mut scale_num = [0u8; MAX_SCALES];
        let mut scale_den = [0u8; MAX_SCALES];
        let mut has_unit = false;
        for k in 0..MAX_SCALES {
            let (num, den) = (b[24 + k], b[32 + k]);
            let bad = FormatError::InvalidScale {
                index: k as u8,
                num,
                den,
            };
            if k >= usize::from(scale_count) {
                if num != 0 || den != 0 {
                    return Err(bad);
                }
                continue;
            }
            if !(1..=MAX_SCALE_TERM).contains(&num) || !(1..=MAX_SCALE_TERM).contains(&den) {
                return Err(bad);
            }
            for j in 0..k {
                if u16::from(num) * u16::from(scale_den[j])
                    == u16::from(scale_num[j]) * u16::from(den)
                {
                    return Err(bad);
                }
            }
            has_unit |= num == den;
            scale_num[k] = num;
            scale_den[k] = den;
        }
        // Single is F_1 itself; attention needs F_1 for the attention net (NUMERICS.md §6).
        if variant != Variant::Concat && !has_unit {
            return Err(FormatError::InvalidScale {
                index: 0,
                num: scale_num[0],
                den: scale_den[0],
            });
        }
        let header = Header {
            total_len: rd_u32(b, 12),
            variant,
            input,
            channels,
            scale_count,
            feature_blocks,
            attention_blocks,
            scale_num,
            scale_den,
            layer_count: rd_u16(b, 40),
            layer_table_offset: rd_u32(b, 44),
            fusion_offset: rd_u32(b, 48),
            softmax_offset: rd_u32(b, 52),
            version,
            normalize,
            op_count: if v1 { 0 } else { rd_u16(b, 56) },
            op_table_offset: if v1 { 0 } else { rd_u32(b, 60) },
        };
        if !v1 {
            if !(1..=MAX_OPS).contains(&usize::from(header.op_count)) {
                return Err(invalid("op count", header.op_count.into()));
            }
            if !(1..=MAX_LAYERS).contains(&usize::from(header.layer_count)) {
                return Err(invalid("layer count", header.layer_count.into()));
            }
        }
        let expected = header.expected_layer_count();
        if v1 && header.layer_count != expected {
            return Err(FormatError::InvalidLayer {
                layer: 0,
                field: "layer count",
                expected: expected.into(),
                found: header.layer_count.into(),
            });
        }
        if variant != Variant::Attention && header.softmax_offset != 0 {
            return Err(invalid("softmax table offset", header.softmax_offset));
        }
        Ok(header)
    }
}

/// One 48-byte layer record (FORMAT.md §2, meaning in NUMERICS.md §8).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerRecord {
    /// Kernel kind.
    pub kind: LayerKind,
    /// Flag bit 0: clamp to `[z_out, 127]` (ReLU).
    pub relu: bool,
    /// Flag bit 1: add the requantized block input (second conv of a residual block).
    pub residual: bool,
    /// Input channels.
    pub in_channels: u16,
    /// Output channels.
    pub out_channels: u16,
    /// Input zero point `z_in`.
    pub input_zero: i8,
    /// Output zero point `z_out`.
    pub output_zero: i8,
    /// Residual zero point `z_res` (0 if no residual).
    pub residual_zero: i8,
    /// Residual shift `n_res` (0 if no residual).
    pub residual_shift: u8,
    /// Residual multiplier `M_res` (0 if no residual).
    pub residual_multiplier: i32,
    /// Input scale (informational).
    pub input_scale: f32,
    /// Output scale (informational; the head's is `s_L`).
    pub output_scale: f32,
    /// Offset of i8 weights `[out][ky][kx][in]`.
    pub weights_offset: u32,
    /// Offset of i32 biases `[out]`.
    pub bias_offset: u32,
    /// Offset of i32 multipliers `[out]`.
    pub multiplier_offset: u32,
    /// Offset of u8 shifts `[out]`.
    pub shift_offset: u32,
}

impl LayerRecord {
    /// Length in bytes of the weight tensor, `out·k·k·in` (`out·9` for depthwise).
    pub fn weights_len(&self) -> usize {
        let k = self.kind.kernel();
        let per_out = if self.kind.reads_all_channels() {
            usize::from(self.in_channels)
        } else {
            1
        };
        usize::from(self.out_channels) * k * k * per_out
    }

    /// Writes the record.
    pub fn encode(&self, out: &mut [u8; LAYER_RECORD_LEN]) {
        *out = [0; LAYER_RECORD_LEN];
        out[0] = self.kind as u8;
        out[1] = u8::from(self.relu) | (u8::from(self.residual) << 1);
        wr(out, 2, &self.in_channels.to_le_bytes());
        wr(out, 4, &self.out_channels.to_le_bytes());
        out[6] = self.input_zero as u8;
        out[7] = self.output_zero as u8;
        out[8] = self.residual_zero as u8;
        out[9] = self.residual_shift;
        wr(out, 12, &self.residual_multiplier.to_le_bytes());
        wr(out, 16, &self.input_scale.to_le_bytes());
        wr(out, 20, &self.output_scale.to_le_bytes());
        wr(out, 24, &self.weights_offset.to_le_bytes());
        wr(out, 28, &self.bias_offset.to_le_bytes());
        wr(out, 32, &self.multiplier_offset.to_le_bytes());
        wr(out, 36, &self.shift_offset.to_le_bytes());
    }

    /// Reads one record and checks what it alone can violate: kind, flags, reserved bytes,
    /// residual fields (all 0 without the residual flag, a valid pair with it). `layer` is only
    /// used in error values.
    ///
    /// # Errors
    /// The first violated rule.
    pub fn decode(b: &[u8; LAYER_RECORD_LEN], layer: u16) -> Result<Self, FormatError> {
        let bad = |field, found: i64| FormatError::InvalidLayer {
            layer,
            field,
            expected: 0,
            found,
        };
        let kind = LayerKind::from_u8(b[0]).ok_or(bad("kind", b[0].into()))?;
        let flags = b[1];
        if flags & !0b11 != 0 {
            return Err(bad("flags", flags.into()));
        }
        check_zero(b, 10..12, Section::LayerTable)?;
        check_zero(b, 40..48, Section::LayerTable)?;
        let rec = LayerRecord {
            kind,
            relu: flags & 1 != 0,
            residual: flags & 2 != 0,
            in_channels: rd_u16(b, 2),
            out_channels: rd_u16(b, 4),
            input_zero: b[6] as i8,
            output_zero: b[7] as i8,
            residual_zero: b[8] as i8,
            residual_shift: b[9],
            residual_multiplier: rd_i32(b, 12),
            input_scale: rd_f32(b, 16),
            output_scale: rd_f32(b, 20),
            weights_offset: rd_u32(b, 24),
            bias_offset: rd_u32(b, 28),
            multiplier_offset: rd_u32(b, 32),
            shift_offset: rd_u32(b, 36),
        };
        if rec.residual {
            if !multiplier_is_valid(rec.residual_multiplier, rec.residual_shift) {
                return Err(FormatError::InvalidMultiplier {
                    layer: Some(layer),
                    channel: 0,
                    multiplier: rec.residual_multiplier,
                    shift: rec.residual_shift,
                });
            }
        } else {
            if rec.residual_zero != 0 {
                return Err(bad("residual zero point", rec.residual_zero.into()));
            }
            if rec.residual_shift != 0 {
                return Err(bad("residual shift", rec.residual_shift.into()));
            }
            if rec.residual_multiplier != 0 {
                return Err(bad("residual multiplier", rec.residual_multiplier.into()));
            }
        }
        Ok(rec)
    }
}

/// The 16-byte fusion record (FORMAT.md §2, NUMERICS.md §7).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionRecord {
    /// Multiplier `M_D`, real value `s_F / (2¹⁹·s_D)`.
    pub multiplier: i32,
    /// Shift `n_D`.
    pub shift: u8,
    /// Feature zero point `z_F`.
    pub feature_zero: i8,
    /// Feature scale `s_F`.
    pub feature_scale: f32,
    /// Descriptor scale `s_D` (real descriptor = `s_D·q`).
    pub descriptor_scale: f32,
}

impl FusionRecord {
    /// Writes the record (descriptor zero point and reserved byte 0).
    pub fn encode(&self, out: &mut [u8; FUSION_RECORD_LEN]) {
        *out = [0; FUSION_RECORD_LEN];
        wr(out, 0, &self.multiplier.to_le_bytes());
        out[4] = self.shift;
        out[5] = self.feature_zero as u8;
        wr(out, 8, &self.feature_scale.to_le_bytes());
        wr(out, 12, &self.descriptor_scale.to_le_bytes());
    }

    /// Reads the record: valid `(M_D, n_D)`, descriptor zero point 0, reserved byte 0.
    ///
    /// # Errors
    /// The first violated rule.
    pub fn decode(b: &[u8; FUSION_RECORD_LEN]) -> Result<Self, FormatError> {
        let rec = FusionRecord {
            multiplier: rd_i32(b, 0),
            shift: b[4],
            feature_zero: b[5] as i8,
            feature_scale: rd_f32(b, 8),
            descriptor_scale: rd_f32(b, 12),
        };
        if !multiplier_is_valid(rec.multiplier, rec.shift) {
            return Err(FormatError::InvalidMultiplier {
                layer: None,
                channel: 0,
                multiplier: rec.multiplier,
                shift: rec.shift,
            });
        }
        if b[6] != 0 {
            return Err(FormatError::InvalidField {
                field: "descriptor zero point",
                value: i64::from(b[6] as i8),
            });
        }
        check_zero(b, 7..8, Section::Fusion)?;
        Ok(rec)
    }
}

/// Where a layer sits in the network (table order of FORMAT.md §2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayerRole {
    /// The 3×3 input convolution (NUMERICS.md §4).
    Stem,
    /// First conv of feature block `.0`.
    FeatureConv1(u8),
    /// Second conv (with residual) of feature block `.0`.
    FeatureConv2(u8),
    /// First conv of attention block `.0`.
    AttentionConv1(u8),
    /// Second conv (with residual) of attention block `.0`.
    AttentionConv2(u8),
    /// The 1×1 head C → K (NUMERICS.md §6).
    Head,
}

/// The shape and flags a layer record must have, given its role and the header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerShape {
    /// Kernel kind.
    pub kind: LayerKind,
    /// Input channels.
    pub in_channels: u16,
    /// Output channels.
    pub out_channels: u16,
    /// ReLU flag.
    pub relu: bool,
    /// Residual flag.
    pub residual: bool,
}

impl LayerRole {
    /// The role of table entry `index` of a model with `header`'s configuration.
    pub fn of(header: &Header, index: usize) -> Option<Self> {
        let fb = usize::from(header.feature_blocks);
        let ab = usize::from(header.attention_blocks);
        if index == 0 {
            return Some(LayerRole::Stem);
        }
        let i = index - 1;
        if i < 2 * fb {
            let b = (i / 2) as u8;
            return Some(if i % 2 == 0 {
                LayerRole::FeatureConv1(b)
            } else {
                LayerRole::FeatureConv2(b)
            });
        }
        let j = i - 2 * fb;
        if j < 2 * ab {
            let b = (j / 2) as u8;
            return Some(if j % 2 == 0 {
                LayerRole::AttentionConv1(b)
            } else {
                LayerRole::AttentionConv2(b)
            });
        }
        if j == 2 * ab && header.variant == Variant::Attention {
            return Some(LayerRole::Head);
        }
        None
    }

    /// Kind, channels and flags this role requires (NUMERICS.md §4, §6): the last block of
    /// each net has no final ReLU; the head is a 1×1 conv C → K without ReLU.
    pub fn shape(self, header: &Header) -> LayerShape {
        let c = header.channels;
        let conv = |relu, residual| LayerShape {
            kind: LayerKind::Conv3x3,
            in_channels: c,
            out_channels: c,
            relu,
            residual,
        };
        match self {
            LayerRole::Stem => LayerShape {
                in_channels: header.input.channels() as u16,
                ..conv(true, false)
            },
            LayerRole::FeatureConv1(_) | LayerRole::AttentionConv1(_) => conv(true, false),
            LayerRole::FeatureConv2(b) => conv(b + 1 != header.feature_blocks, true),
            LayerRole::AttentionConv2(b) => conv(b + 1 != header.attention_blocks, true),
            LayerRole::Head => LayerShape {
                kind: LayerKind::Conv1x1,
                in_channels: c,
                out_channels: u16::from(header.scale_count),
                relu: false,
                residual: false,
            },
        }
    }
}

/// Byte offsets of one layer's tensors in a blob.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerOffsets {
    /// i8 weights `[out][ky][kx][in]`.
    pub weights: u32,
    /// i32 biases.
    pub bias: u32,
    /// i32 multipliers.
    pub multiplier: u32,
    /// u8 shifts.
    pub shift: u32,
}

/// The canonical section layout of a blob for a model configuration, for writers: header, layer
/// table, fusion record, softmax table (attention only), then per layer weights, biases,
/// multipliers, shifts, each 4-aligned, then the CRC. `convert-weights` and the tests use it so
/// every writer lays blobs out the same way (the parser accepts any valid layout).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BlobLayout {
    /// The header with `total_len`, `layer_count` and the section offsets filled in.
    pub header: Header,
    /// Tensor offsets of every layer, in table order.
    pub layers: heapless::Vec<LayerOffsets, MAX_LAYERS>,
}

fn align4(v: u64) -> u64 {
    (v + 3) & !3
}

impl BlobLayout {
    /// Lays out a blob for the configuration in `config` (its `total_len`, `layer_count` and
    /// offset fields are ignored and recomputed).
    ///
    /// # Errors
    /// Whatever [`Header::decode`] rejects in the configuration, or
    /// [`FormatError::InvalidField`] (`total length`) if the blob would exceed 4 GiB.
    pub fn new(config: &Header) -> Result<Self, FormatError> {
        let mut header = *config;
        header.layer_count = header.expected_layer_count();
        header.layer_table_offset = HEADER_LEN as u32;
        let mut at = HEADER_LEN as u64 + u64::from(header.layer_count) * LAYER_RECORD_LEN as u64;
        header.fusion_offset = at as u32;
        at += FUSION_RECORD_LEN as u64;
        header.softmax_offset = 0;
        if header.variant == Variant::Attention {
            header.softmax_offset = at as u32;
            at += 4 * SOFTMAX_TABLE_LEN as u64;
        }
        // Validate the configuration (counts, scales) through the one decoder.
        let mut probe = [0u8; HEADER_LEN];
        header.encode(&mut probe);
        Header::decode(&probe)?;
        let mut layers = heapless::Vec::new();
        for i in 0..usize::from(header.layer_count) {
            let role = LayerRole::of(&header, i).ok_or(FormatError::InvalidField {
                field: "layer count",
                value: i64::from(header.layer_count),
            })?;
            let s = role.shape(&header);
            let k = s.kind.kernel() as u64;
            let out = u64::from(s.out_channels);
            let weights = at;
            at = align4(at + out * k * k * u64::from(s.in_channels));
            let bias = at;
            at += 4 * out;
            let multiplier = at;
            at += 4 * out;
            let shift = at;
            at = align4(at + out);
            let too_big = FormatError::InvalidField {
                field: "total length",
                value: at as i64,
            };
            let c = |v: u64| u32::try_from(v).map_err(|_| too_big);
            let offs = LayerOffsets {
                weights: c(weights)?,
                bias: c(bias)?,
                multiplier: c(multiplier)?,
                shift: c(shift)?,
            };
            layers.push(offs).map_err(|_| too_big)?;
        }
        at += CRC_LEN as u64;
        header.total_len = u32::try_from(at).map_err(|_| FormatError::InvalidField {
            field: "total length",
            value: at as i64,
        })?;
        Ok(BlobLayout { header, layers })
    }

    /// Total blob length in bytes (CRC included).
    pub fn total_len(&self) -> usize {
        self.header.total_len as usize
    }
}

/// Writes the CRC-32 of `blob[..len−4]` into its last 4 bytes (does nothing to a blob shorter
/// than 4 bytes).
pub fn seal(blob: &mut [u8]) {
    let Some(body) = blob.len().checked_sub(CRC_LEN) else {
        return;
    };
    let crc = crc32(&blob[..body]);
    blob[body..].copy_from_slice(&crc.to_le_bytes());
}

/// A parsed, validated model borrowing the blob (zero-copy).
///
/// Holds the decoded header, layer table (a bounded `heapless::Vec`, no heap) and fusion record;
/// weights and per-channel parameters stay in the blob and are read through [`Layer`].
#[derive(Debug, Clone)]
pub struct Model<'a> {
    bytes: &'a [u8],
    header: Header,
    scales: heapless::Vec<Scale, MAX_SCALES>,
    layers: heapless::Vec<LayerRecord, MAX_LAYERS>,
    fusion: FusionRecord,
    graph: Graph,
}

fn section(bytes: &[u8], section: Section, offset: u32, len: usize) -> Result<&[u8], FormatError> {
    let oob = FormatError::SectionOutOfBounds {
        section,
        offset,
        len: len as u64,
    };
    if offset % 4 != 0 {
        return Err(FormatError::Misaligned { section, offset });
    }
    let start = offset as usize;
    let end = start.checked_add(len).ok_or(oob)?;
    // Sections lie after the header and before the CRC trailer.
    if start < HEADER_LEN || end > bytes.len().saturating_sub(CRC_LEN) {
        return Err(oob);
    }
    bytes.get(start..end).ok_or(oob)
}

/// Checks that layer `li`'s tensors lie inside the blob and its per-channel requantization
/// pairs are valid (NUMERICS.md §8).
fn check_layer_tensors(bytes: &[u8], li: u16, rec: &LayerRecord) -> Result<(), FormatError> {
    let out = usize::from(rec.out_channels);
    section(
        bytes,
        Section::Weights(li),
        rec.weights_offset,
        rec.weights_len(),
    )?;
    section(bytes, Section::Bias(li), rec.bias_offset, 4 * out)?;
    let mult = section(
        bytes,
        Section::Multiplier(li),
        rec.multiplier_offset,
        4 * out,
    )?;
    let shift = section(bytes, Section::Shift(li), rec.shift_offset, out)?;
    for (c, (m, &n)) in mult.chunks_exact(4).zip(shift).enumerate() {
        let m = rd_i32(m, 0);
        if !multiplier_is_valid(m, n) {
            return Err(FormatError::InvalidMultiplier {
                layer: Some(li),
                channel: c as u16,
                multiplier: m,
                shift: n,
            });
        }
    }
    Ok(())
}

/// A record of `len` bytes at `index` of a table section.
fn record<const N: usize>(table: &[u8], index: usize) -> Option<&[u8; N]> {
    table.get(index * N..(index + 1) * N)?.try_into().ok()
}

impl<'a> Model<'a> {
    /// Parses and validates a blob (FORMAT.md §2, "Validation done by the parser"): magic,
    /// version, record lengths, total length equal to `bytes.len()`, CRC-32, every enumerated
    /// field in range, every section inside the blob and 4-aligned, the layer table consistent
    /// with the header (kind, channels, flags, zero points chained from layer to layer),
    /// multipliers and shifts in range, the softmax table non-increasing from 65536.
    ///
    /// Zero-copy: the returned model borrows `bytes`; the buffer needs no alignment.
    ///
    /// # Errors
    /// The first violated rule as a [`FormatError`]; no input makes this function panic.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, FormatError> {
        let min = HEADER_LEN + CRC_LEN;
        let head: &[u8; HEADER_LEN] = bytes
            .get(..HEADER_LEN)
            .and_then(|s| s.try_into().ok())
            .ok_or(FormatError::TooShort {
                len: bytes.len(),
                min,
            })?;
        // Identify the file before anything else, so a wrong file gets a clear error.
        if head[..8] != MAGIC {
            let mut found = [0u8; 8];
            found.copy_from_slice(&head[..8]);
            return Err(FormatError::BadMagic { found });
        }
        let version = rd_u16(head, 8);
        if version != VERSION && version != VERSION_1 {
            return Err(FormatError::UnsupportedVersion { found: version });
        }
        let total = rd_u32(head, 12);
        if total as usize != bytes.len() || (total as u64) != bytes.len() as u64 {
            return Err(FormatError::LengthMismatch {
                header: total,
                buffer: bytes.len(),
            });
        }
        if bytes.len() < min {
            return Err(FormatError::TooShort {
                len: bytes.len(),
                min,
            });
        }
        let body = bytes.len() - CRC_LEN;
        let stored = rd_u32(bytes, body);
        let computed = crc32(bytes.get(..body).unwrap_or(&[]));
        if stored != computed {
            return Err(FormatError::ChecksumMismatch { stored, computed });
        }
        let header = Header::decode(head)?;

        let mut scales = heapless::Vec::new();
        for k in 0..usize::from(header.scale_count) {
            if let Some(s) = header.scale(k) {
                // Capacity MAX_SCALES ≥ K, checked by Header::decode.
                let _ = scales.push(s);
            }
        }

        let count = usize::from(header.layer_count);
        let table = section(
            bytes,
            Section::LayerTable,
            header.layer_table_offset,
            count * LAYER_RECORD_LEN,
        )?;
        let mut layers: heapless::Vec<LayerRecord, MAX_LAYERS> = heapless::Vec::new();
        let fusion_bytes = section(
            bytes,
            Section::Fusion,
            header.fusion_offset,
            FUSION_RECORD_LEN,
        )?;
        let fusion = FusionRecord::decode(fusion_bytes.try_into().map_err(|_| {
            FormatError::SectionOutOfBounds {
                section: Section::Fusion,
                offset: header.fusion_offset,
                len: FUSION_RECORD_LEN as u64,
            }
        })?)?;

        let graph = if header.version == VERSION_1 {
            Self::graph_v1(bytes, &header, table, &mut layers)?
        } else {
            Self::graph_v2(bytes, &header, table, &mut layers)?
        };
        let feature_zero = graph.ops()[graph.features()].zero;
        if fusion.feature_zero != feature_zero {
            return Err(FormatError::InvalidField {
                field: "feature zero point",
                value: fusion.feature_zero.into(),
            });
        }

        if header.variant == Variant::Attention {
            let t = section(
                bytes,
                Section::SoftmaxTable,
                header.softmax_offset,
                4 * SOFTMAX_TABLE_LEN,
            )?;
            let mut prev = SOFTMAX_ONE;
            for (i, e) in t.chunks_exact(4).enumerate() {
                let e = rd_u32(e, 0);
                if (i == 0 && e != SOFTMAX_ONE) || e > prev {
                    return Err(FormatError::InvalidSoftmaxTable {
                        index: i as u16,
                        value: e,
                    });
                }
                prev = e;
            }
        }

        Ok(Model {
            bytes,
            header,
            scales,
            layers,
            fusion,
            graph,
        })
    }

    /// Format version 2: the layer records, then the op table checked against them.
    fn graph_v2(
        bytes: &[u8],
        header: &Header,
        table: &[u8],
        layers: &mut heapless::Vec<LayerRecord, MAX_LAYERS>,
    ) -> Result<Graph, FormatError> {
        for li in 0..usize::from(header.layer_count) {
            let raw =
                record::<LAYER_RECORD_LEN>(table, li).ok_or(FormatError::SectionOutOfBounds {
                    section: Section::LayerTable,
                    offset: header.layer_table_offset,
                    len: table.len() as u64,
                })?;
            let rec = LayerRecord::decode(raw, li as u16)?;
            check_layer_tensors(bytes, li as u16, &rec)?;
            layers.push(rec).map_err(|_| FormatError::InvalidField {
                field: "layer count",
                value: header.layer_count.into(),
            })?;
        }
        let count = usize::from(header.op_count);
        let ops = section(
            bytes,
            Section::OpTable,
            header.op_table_offset,
            count * OP_RECORD_LEN,
        )?;
        let mut records: heapless::Vec<OpRecord, MAX_OPS> = heapless::Vec::new();
        for i in 0..count {
            let raw = record::<OP_RECORD_LEN>(ops, i).ok_or(FormatError::SectionOutOfBounds {
                section: Section::OpTable,
                offset: header.op_table_offset,
                len: ops.len() as u64,
            })?;
            let rec = OpRecord::decode(raw, i as u16)?;
            records.push(rec).map_err(|_| FormatError::InvalidField {
                field: "op count",
                value: header.op_count.into(),
            })?;
        }
        Graph::from_records(header, records.iter().copied(), layers)
    }

    /// Format version 1: the graph the header's block counts fix, each layer record checked
    /// against its op.
    fn graph_v1(
        bytes: &[u8],
        header: &Header,
        table: &[u8],
        layers: &mut heapless::Vec<LayerRecord, MAX_LAYERS>,
    ) -> Result<Graph, FormatError> {
        // The graph fixes what each record must be; zero points are chained along its edges
        // (NUMERICS.md §8: a layer's input parameters are its input tensor's, a residual's the
        // block input's; ReLU keeps its input's).
        let mut graph = Graph::from_header(header).ok_or(FormatError::InvalidField {
            field: "layer count",
            value: header.layer_count.into(),
        })?;
        let mut zeros = [0i8; MAX_OPS];
        let zero_of = |input: Input, zeros: &[i8; MAX_OPS]| match input {
            Input::Level => 0, // the input is (1/128, 0), NUMERICS.md §1
            Input::Op(j) => zeros[j],
        };
        let mut records = table.chunks_exact(LAYER_RECORD_LEN);
        for (i, op) in graph.ops().iter().enumerate() {
            let (layer, kind, relu, residual) = match op.kind {
                OpKind::Conv {
                    layer,
                    kernel,
                    relu,
                    residual,
                    ..
                } => {
                    let kind = if kernel == 1 {
                        LayerKind::Conv1x1
                    } else {
                        LayerKind::Conv3x3
                    };
                    (layer, kind, relu, residual)
                }
                _ => {
                    zeros[i] = zero_of(op.input, &zeros);
                    continue;
                }
            };
            let li = layer as u16;
            let count_error = FormatError::InvalidLayer {
                layer: li,
                field: "layer count",
                expected: header.expected_layer_count().into(),
                found: header.layer_count.into(),
            };
            let raw: &[u8; LAYER_RECORD_LEN] = records
                .next()
                .and_then(|chunk| chunk.try_into().ok())
                .ok_or(count_error)?;
            let rec = LayerRecord::decode(raw, li)?;
            let mismatch = |field, expected: i64, found: i64| FormatError::InvalidLayer {
                layer: li,
                field,
                expected,
                found,
            };
            if rec.kind != kind {
                return Err(mismatch("kind", kind as i64, rec.kind as i64));
            }
            let in_channels = graph.input_channels(op, header.input.channels());
            if usize::from(rec.in_channels) != in_channels {
                return Err(mismatch(
                    "input channels",
                    in_channels as i64,
                    rec.in_channels.into(),
                ));
            }
            if usize::from(rec.out_channels) != op.channels {
                return Err(mismatch(
                    "output channels",
                    op.channels as i64,
                    rec.out_channels.into(),
                ));
            }
            if rec.relu != relu {
                return Err(mismatch("flags.relu", relu.into(), rec.relu.into()));
            }
            if rec.residual != residual.is_some() {
                return Err(mismatch(
                    "flags.residual",
                    residual.is_some().into(),
                    rec.residual.into(),
                ));
            }
            let input_zero = zero_of(op.input, &zeros);
            if rec.input_zero != input_zero {
                return Err(mismatch(
                    "input zero point",
                    input_zero.into(),
                    rec.input_zero.into(),
                ));
            }
            if let Some(r) = residual {
                if rec.residual_zero != zeros[r] {
                    return Err(mismatch(
                        "residual zero point",
                        zeros[r].into(),
                        rec.residual_zero.into(),
                    ));
                }
            }
            zeros[i] = rec.output_zero;

            check_layer_tensors(bytes, li, &rec)?;
            layers.push(rec).map_err(|_| FormatError::InvalidLayer {
                layer: li,
                field: "layer count",
                expected: MAX_LAYERS as i64,
                found: header.layer_count.into(),
            })?;
        }
        for i in 0..graph.ops().len() {
            graph.set_zero(i, zeros[i]);
        }
        Ok(graph)
    }

    /// The op graph every consumer walks ([`crate::graph`]).
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// The blob this model borrows.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }
    /// The decoded header.
    pub fn header(&self) -> &Header {
        &self.header
    }
    /// Model variant.
    pub fn variant(&self) -> Variant {
        self.header.variant
    }
    /// Input kind (gray or RGB).
    pub fn input(&self) -> InputKind {
        self.header.input
    }
    /// Feature channels C.
    pub fn channels(&self) -> usize {
        usize::from(self.header.channels)
    }
    /// Descriptor channels: C, or K·C for concat (NUMERICS.md §7).
    pub fn descriptor_channels(&self) -> usize {
        match self.header.variant {
            Variant::Concat => self.channels() * self.scales.len(),
            _ => self.channels(),
        }
    }
    /// Whether descriptors are L2-normalised to scale 1/127 (NUMERICS.md §12; format version 2).
    pub fn normalize(&self) -> bool {
        self.header.normalize
    }
    /// The scale factors, in the model's order (the order of logits and of concat channels).
    pub fn scales(&self) -> &[Scale] {
        &self.scales
    }
    /// Scales as `(num, den)` pairs.
    pub fn scale_fractions(&self) -> impl Iterator<Item = (u8, u8)> + '_ {
        self.scales.iter().map(|s| (s.num, s.den))
    }
    /// Index of factor 1 in [`Model::scales`] (present for single and attention models).
    pub fn unit_scale(&self) -> Option<usize> {
        self.scales.iter().position(|s| s.is_unit())
    }
    /// Number of residual blocks of the feature net.
    pub fn feature_blocks(&self) -> usize {
        usize::from(self.header.feature_blocks)
    }
    /// Number of residual blocks of the attention net (0 without attention).
    pub fn attention_blocks(&self) -> usize {
        usize::from(self.header.attention_blocks)
    }
    /// Number of layers L.
    pub fn layer_count(&self) -> usize {
        self.layers.len()
    }
    /// The fusion record.
    pub fn fusion(&self) -> &FusionRecord {
        &self.fusion
    }
    /// The decoded layer records in table order.
    pub fn layer_records(&self) -> &[LayerRecord] {
        &self.layers
    }

    /// Layer `index` in table order, with its tensors.
    pub fn layer(&self, index: usize) -> Option<Layer<'a>> {
        let rec = *self.layers.get(index)?;
        let out = usize::from(rec.out_channels);
        let get = |off: u32, len: usize| {
            let s = off as usize;
            self.bytes.get(s..s.checked_add(len)?)
        };
        Some(Layer {
            role: if self.header.version == VERSION_1 {
                Some(LayerRole::of(&self.header, index)?)
            } else {
                None
            },
            record: rec,
            weights: get(rec.weights_offset, rec.weights_len())?,
            bias: get(rec.bias_offset, 4 * out)?,
            multiplier: get(rec.multiplier_offset, 4 * out)?,
            shift: get(rec.shift_offset, out)?,
        })
    }

    /// The layer with `role`, if the model has it.
    pub fn layer_by_role(&self, role: LayerRole) -> Option<Layer<'a>> {
        (0..self.layers.len()).find_map(|i| {
            let l = self.layer(i)?;
            (l.role == Some(role)).then_some(l)
        })
    }

    /// The softmax table `E` (NUMERICS.md §6), for attention models.
    pub fn softmax_table(&self) -> Option<[u32; SOFTMAX_TABLE_LEN]> {
        if self.header.variant != Variant::Attention {
            return None;
        }
        let s = self.header.softmax_offset as usize;
        let t = self.bytes.get(s..s.checked_add(4 * SOFTMAX_TABLE_LEN)?)?;
        let mut out = [0u32; SOFTMAX_TABLE_LEN];
        for (o, e) in out.iter_mut().zip(t.chunks_exact(4)) {
            *o = rd_u32(e, 0);
        }
        Some(out)
    }
}

/// One layer of a parsed model: its record and zero-copy views of its tensors.
#[derive(Debug, Clone, Copy)]
pub struct Layer<'a> {
    /// Where the layer sits in a format-1 network (`None` in format 2, whose op graph says it).
    pub role: Option<LayerRole>,
    /// The decoded record.
    pub record: LayerRecord,
    weights: &'a [u8],
    bias: &'a [u8],
    multiplier: &'a [u8],
    shift: &'a [u8],
}

impl<'a> Layer<'a> {
    /// All weights as raw bytes (i8 bit patterns), `[out][ky][kx][in]`.
    pub fn weight_bytes(&self) -> &'a [u8] {
        self.weights
    }
    /// The raw bias, multiplier and shift sections (little-endian i32, i32, u8 per channel).
    pub fn param_bytes(&self) -> (&'a [u8], &'a [u8], &'a [u8]) {
        (self.bias, self.multiplier, self.shift)
    }
    /// The filter of output channel `out`, `k·k·in` bytes `[ky][kx][in]` (i8 bit patterns).
    pub fn filter(&self, out: usize) -> Option<&'a [u8]> {
        let k = self.record.kind.kernel();
        let n = k * k * usize::from(self.record.in_channels);
        self.weights
            .get(out.checked_mul(n)?..out.checked_mul(n)?.checked_add(n)?)
    }
    /// Weight `w[out][ky][kx][in]`.
    pub fn weight(&self, out: usize, ky: usize, kx: usize, input: usize) -> Option<i8> {
        let k = self.record.kind.kernel();
        let cin = usize::from(self.record.in_channels);
        if ky >= k || kx >= k || input >= cin {
            return None;
        }
        let idx = ((out.checked_mul(k)? + ky) * k + kx) * cin + input;
        self.weights.get(idx).map(|&b| b as i8)
    }
    /// Bias of output channel `out`.
    pub fn bias(&self, out: usize) -> Option<i32> {
        self.bias
            .get(out.checked_mul(4)?..out * 4 + 4)
            .map(|b| rd_i32(b, 0))
    }
    /// Requantization multiplier `M[out]`.
    pub fn multiplier(&self, out: usize) -> Option<i32> {
        self.multiplier
            .get(out.checked_mul(4)?..out * 4 + 4)
            .map(|b| rd_i32(b, 0))
    }
    /// Requantization shift `n[out]`.
    pub fn shift(&self, out: usize) -> Option<u8> {
        self.shift.get(out).copied()
    }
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

    #[test]
    fn roles_and_shapes() {
        let h = header();
        assert_eq!(LayerRole::of(&h, 0), Some(LayerRole::Stem));
        assert_eq!(LayerRole::of(&h, 10), Some(LayerRole::FeatureConv2(4)));
        assert_eq!(LayerRole::of(&h, 11), Some(LayerRole::AttentionConv1(0)));
        assert_eq!(LayerRole::of(&h, 19), Some(LayerRole::Head));
        assert_eq!(LayerRole::of(&h, 20), None);
        assert!(!LayerRole::FeatureConv2(4).shape(&h).relu);
        assert!(LayerRole::FeatureConv2(3).shape(&h).relu);
        assert_eq!(LayerRole::Head.shape(&h).out_channels, 4);
        assert_eq!(LayerRole::Stem.shape(&h).in_channels, 3);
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

    /// Builds a tiny valid attention blob with the canonical layout and parses it.
    #[test]
    fn layout_roundtrip_parses() {
        extern crate std;
        use std::vec;
        let mut cfg = header();
        cfg.channels = 4;
        cfg.feature_blocks = 2;
        cfg.attention_blocks = 1;
        let lay = BlobLayout::new(&cfg).unwrap();
        let h = lay.header;
        let mut blob = vec![0u8; lay.total_len()];
        let mut hb = [0u8; HEADER_LEN];
        h.encode(&mut hb);
        blob[..HEADER_LEN].copy_from_slice(&hb);
        let mut prev = 0i8;
        let mut block_in = 0i8;
        for (i, off) in lay.layers.iter().enumerate() {
            let role = LayerRole::of(&h, i).unwrap();
            let s = role.shape(&h);
            if matches!(
                role,
                LayerRole::FeatureConv1(_) | LayerRole::AttentionConv1(_)
            ) {
                block_in = prev;
            }
            let z_out = if s.relu { -128 } else { -(i as i8) };
            let rec = LayerRecord {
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
                weights_offset: off.weights,
                bias_offset: off.bias,
                multiplier_offset: off.multiplier,
                shift_offset: off.shift,
            };
            prev = z_out;
            let mut rb = [0u8; LAYER_RECORD_LEN];
            rec.encode(&mut rb);
            let at = h.layer_table_offset as usize + i * LAYER_RECORD_LEN;
            blob[at..at + LAYER_RECORD_LEN].copy_from_slice(&rb);
            for c in 0..usize::from(s.out_channels) {
                let m = off.multiplier as usize + 4 * c;
                blob[m..m + 4].copy_from_slice(&(1i32 << 30).to_le_bytes());
                blob[off.shift as usize + c] = 40;
            }
        }
        let z_f = -4; // output zero of layer 4 (feature block 1 conv2, no ReLU)
        let f = FusionRecord {
            multiplier: 1 << 30,
            shift: 40,
            feature_zero: z_f,
            feature_scale: 1.0,
            descriptor_scale: 1.0,
        };
        let mut fb = [0u8; FUSION_RECORD_LEN];
        f.encode(&mut fb);
        let fo = h.fusion_offset as usize;
        blob[fo..fo + FUSION_RECORD_LEN].copy_from_slice(&fb);
        let t = crate::numerics::softmax_exp_table(0.1);
        for (i, e) in t.iter().enumerate() {
            let o = h.softmax_offset as usize + 4 * i;
            blob[o..o + 4].copy_from_slice(&e.to_le_bytes());
        }
        seal(&mut blob);
        let m = Model::parse(&blob).expect("valid blob");
        assert_eq!(m.layer_count(), 8);
        assert_eq!(m.descriptor_channels(), 4);
        assert_eq!(m.unit_scale(), Some(1));
        assert_eq!(m.softmax_table(), Some(t));
        assert_eq!(m.layer(7).unwrap().role, Some(LayerRole::Head));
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
        let at = h.layer_table_offset as usize + 2 * LAYER_RECORD_LEN + 6;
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
