//! The 64-byte header (FORMAT.md §2, §2.1).

use super::*;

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
    /// Version 2: the input normalisation (NUMERICS.md §13). Always none in version 1.
    pub input_norm: InputNorm,
    /// Version 2, normalising: the rounding of the unit descriptors (NUMERICS.md §12).
    pub norm_rounding: NormRounding,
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
            out[21] = u8::from(self.normalize)
                | u8::from(self.input_norm == InputNorm::Image) << 1
                | u8::from(self.norm_rounding == NormRounding::NormExact) << 2;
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
        let (feature_blocks, attention_blocks, normalize, input_norm, norm_rounding) = if v1 {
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
            let none = (InputNorm::None, NormRounding::Nearest);
            (feature_blocks, attention_blocks, false, none.0, none.1)
        } else {
            // Bit 2 (the norm correction) is a way of normalising: only with bit 0.
            if b[21] & !0b111 != 0 || b[21] & 0b101 == 0b100 {
                return Err(invalid("flags", b[21].into()));
            }
            check_zero(b, 22..23, Section::Header)?;
            let input_norm = if b[21] & 0b10 != 0 {
                InputNorm::Image
            } else {
                InputNorm::None
            };
            let norm_rounding = if b[21] & 0b100 != 0 {
                NormRounding::NormExact
            } else {
                NormRounding::Nearest
            };
            (0, 0, b[21] & 1 != 0, input_norm, norm_rounding)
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
            input_norm,
            norm_rounding,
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
