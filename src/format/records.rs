//! The layer and fusion records (FORMAT.md §2) and the roles of a format-1 layer table.

use super::*;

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
