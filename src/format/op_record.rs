//! The 24-byte op record of format version 2 (FORMAT.md §2.1), as named byte ranges.

use super::{check_zero, rd_i32, rd_u16, wr};
use crate::error::{FormatError, Section};

/// Length of one op record.
pub const OP_RECORD_LEN: usize = 24;
/// An input field naming the net's own input (the pyramid level, or F_1 for the attention
/// net) rather than an op.
pub const NET_INPUT: u16 = 0xFFFF;

/// Byte ranges of an op record.
mod field {
    use core::ops::Range;
    pub const KIND: usize = 0;
    pub const NET: usize = 1;
    pub const STRIDE: usize = 2;
    pub const FLAGS: usize = 3;
    pub const INPUT_A: usize = 4;
    pub const INPUT_B: usize = 6;
    pub const PARAM: usize = 8;
    pub const OUTPUT_ZERO: usize = 10;
    pub const RESERVED_1: Range<usize> = 11..12;
    pub const MULT_A: usize = 12;
    pub const MULT_B: usize = 16;
    pub const SHIFT_A: usize = 20;
    pub const SHIFT_B: usize = 21;
    pub const RESERVED_2: Range<usize> = 22..24;
}

/// What an op record computes (byte 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpCode {
    /// A convolution of the layer record `param`.
    Conv = 0,
    /// `max(x, z)`.
    Relu = 1,
    /// Bilinear resampling to the map size of op `param`.
    Upsample = 2,
    /// Channels of input a, then of input b.
    Concat = 3,
    /// Input a plus input b.
    Add = 4,
}

impl OpCode {
    fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            0 => OpCode::Conv,
            1 => OpCode::Relu,
            2 => OpCode::Upsample,
            3 => OpCode::Concat,
            4 => OpCode::Add,
            _ => return None,
        })
    }
}

/// One op record, decoded; meaning in FORMAT.md §2.1 and NUMERICS.md §11.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpRecord {
    /// What the op computes.
    pub code: OpCode,
    /// 0 feature net, 1 attention net.
    pub attention: bool,
    /// Conv stride, 1 or 2 (1 for the other kinds).
    pub stride: u8,
    /// Flag bit 0: depthwise conv.
    pub depthwise: bool,
    /// Flag bit 1: ReLU after an add.
    pub relu: bool,
    /// Main input: an earlier op, or [`NET_INPUT`].
    pub input_a: u16,
    /// Conv: residual op; concat, add: second input; else [`NET_INPUT`].
    pub input_b: u16,
    /// Conv: layer record; upsample: the op whose map size it resamples to; else 0xFFFF.
    pub param: u16,
    /// Output zero point.
    pub output_zero: i8,
    /// Concat, add: requantization multipliers of inputs a and b.
    pub multiplier: [i32; 2],
    /// Concat, add: requantization shifts of inputs a and b.
    pub shift: [u8; 2],
}

impl OpRecord {
    /// Writes the record.
    pub fn encode(&self, out: &mut [u8; OP_RECORD_LEN]) {
        *out = [0; OP_RECORD_LEN];
        out[field::KIND] = self.code as u8;
        out[field::NET] = u8::from(self.attention);
        out[field::STRIDE] = self.stride;
        out[field::FLAGS] = u8::from(self.depthwise) | (u8::from(self.relu) << 1);
        wr(out, field::INPUT_A, &self.input_a.to_le_bytes());
        wr(out, field::INPUT_B, &self.input_b.to_le_bytes());
        wr(out, field::PARAM, &self.param.to_le_bytes());
        out[field::OUTPUT_ZERO] = self.output_zero as u8;
        wr(out, field::MULT_A, &self.multiplier[0].to_le_bytes());
        wr(out, field::MULT_B, &self.multiplier[1].to_le_bytes());
        out[field::SHIFT_A] = self.shift[0];
        out[field::SHIFT_B] = self.shift[1];
    }

    /// Reads one record and checks what it alone can violate: kind, net, stride, flags and
    /// reserved bytes. `op` is only used in error values.
    ///
    /// # Errors
    /// The first violated rule.
    pub fn decode(b: &[u8; OP_RECORD_LEN], op: u16) -> Result<Self, FormatError> {
        let bad = |field, expected: i64, found: u8| FormatError::InvalidOp {
            op,
            field,
            expected,
            found: found.into(),
        };
        let code = OpCode::from_u8(b[field::KIND]).ok_or(bad("kind", 4, b[field::KIND]))?;
        let net = b[field::NET];
        if net > 1 {
            return Err(bad("net", 1, net));
        }
        let stride = b[field::STRIDE];
        let stride_ok = match code {
            OpCode::Conv => stride == 1 || stride == 2,
            _ => stride == 1,
        };
        if !stride_ok {
            return Err(bad("stride", 1, stride));
        }
        let flags = b[field::FLAGS];
        let allowed: u8 = match code {
            OpCode::Conv => 0b01,
            OpCode::Add => 0b10,
            _ => 0,
        };
        if flags & !allowed != 0 {
            return Err(bad("flags", allowed.into(), flags));
        }
        check_zero(b, field::RESERVED_1, Section::OpTable)?;
        check_zero(b, field::RESERVED_2, Section::OpTable)?;
        Ok(OpRecord {
            code,
            attention: net == 1,
            stride,
            depthwise: flags & 1 != 0,
            relu: flags & 2 != 0,
            input_a: rd_u16(b, field::INPUT_A),
            input_b: rd_u16(b, field::INPUT_B),
            param: rd_u16(b, field::PARAM),
            output_zero: b[field::OUTPUT_ZERO] as i8,
            multiplier: [rd_i32(b, field::MULT_A), rd_i32(b, field::MULT_B)],
            shift: [b[field::SHIFT_A], b[field::SHIFT_B]],
        })
    }
}
