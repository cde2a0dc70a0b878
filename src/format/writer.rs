//! The one blob writer (FORMAT.md §2, §2.1), into a caller's buffer: `convert-weights` and the
//! tests both use it. [`BlobSpec`] borrows everything a blob says; [`BlobSpec::write`] lays it
//! out canonically — header, layer table, op table (version 2), fusion record, softmax table
//! (attention only), then per layer weights, biases, multipliers and shifts (each section
//! 4-aligned), then the CRC — with the records' own encoders. The parser accepts any valid
//! layout; this one is what every writer produces, so the same contents give the same bytes.
//!
//! The writer checks what it needs to lay the blob out (counts, tensor lengths, offsets that
//! fit their fields) and returns a [`WriteError`]; everything else is [`Model::parse`]'s job.

use super::*;

/// One conv layer: its record (the four offset fields are ignored and filled in) and tensors.
#[derive(Debug, Clone, Copy)]
pub struct LayerTensors<'a> {
    /// The layer record.
    pub record: LayerRecord,
    /// i8 weights `[out][ky][kx][in]` (depthwise `[out][ky][kx]`).
    pub weights: &'a [i8],
    /// i32 bias per output channel.
    pub bias: &'a [i32],
    /// i32 multiplier per output channel.
    pub multipliers: &'a [i32],
    /// u8 shift per output channel.
    pub shifts: &'a [u8],
}

/// How the blob states the network.
#[derive(Debug, Clone, Copy)]
pub enum NetworkSpec<'a> {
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
        /// Header flag bit 2 (with bit 0): the norm correction (NUMERICS.md §12).
        norm_rounding: NormRounding,
        /// The op records, feature ops then attention ops.
        ops: &'a [OpRecord],
    },
}

/// Everything a blob holds, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct BlobSpec<'a> {
    /// Variant (version 2: single or attention).
    pub variant: Variant,
    /// Input kind.
    pub input: InputKind,
    /// Feature channels C (version 2: the descriptor channels).
    pub channels: u16,
    /// Scale factors `(num, den)`, 1..=4 of them.
    pub scales: &'a [(u8, u8)],
    /// The network.
    pub network: NetworkSpec<'a>,
    /// The conv layers, in table order.
    pub layers: &'a [LayerTensors<'a>],
    /// The fusion record.
    pub fusion: FusionRecord,
    /// The softmax table (attention models).
    pub softmax: Option<&'a [u32; SOFTMAX_TABLE_LEN]>,
}

/// Why a blob cannot be written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum WriteError {
    /// Too many (or no) scales, ops or layers for the format.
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
    /// A norm rounding other than the nearest for a model that does not normalise.
    NormRoundingWithoutNormalize,
    /// The output buffer is shorter than the blob ([`BlobSpec::blob_len`] tells the size).
    BufferTooSmall {
        /// Bytes needed.
        needed: usize,
        /// Bytes given.
        provided: usize,
    },
}

impl core::fmt::Display for WriteError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::TooMany { what, count, max } => {
                write!(f, "{count} {what}, the blob format holds 1 to {max}")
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
            Self::Softmax => {
                f.write_str("a softmax table is present exactly when the variant is attention")
            }
            Self::TooLarge => f.write_str("the blob would exceed 4 GiB"),
            Self::NormRoundingWithoutNormalize => f.write_str(
                "a norm rounding is set but the descriptors are not normalised (NUMERICS.md §12)",
            ),
            Self::BufferTooSmall { needed, provided } => write!(
                f,
                "blob buffer holds {provided} bytes, the blob needs {needed}"
            ),
        }
    }
}

impl core::error::Error for WriteError {}

fn align4(v: usize) -> usize {
    (v + 3) & !3
}

/// Weight count a record implies: `out·k·k·in` (depthwise `out·k·k`).
fn weights_len(rec: &LayerRecord) -> usize {
    let k = rec.kind.kernel();
    let per = if rec.kind == LayerKind::Depthwise3x3 {
        1
    } else {
        usize::from(rec.in_channels)
    };
    usize::from(rec.out_channels) * k * k * per
}

/// Section offsets of the canonical layout.
struct Sections {
    layer_table: usize,
    op_table: usize,
    fusion: usize,
    softmax: usize,
    tensors: usize,
    total: usize,
}

impl BlobSpec<'_> {
    fn op_count(&self) -> usize {
        match self.network {
            NetworkSpec::Blocks { .. } => 0,
            NetworkSpec::Ops { ops, .. } => ops.len(),
        }
    }

    fn check(&self) -> Result<(), WriteError> {
        if self.scales.is_empty() || self.scales.len() > MAX_SCALES {
            return Err(WriteError::TooMany {
                what: "scales",
                count: self.scales.len(),
                max: MAX_SCALES,
            });
        }
        if self.softmax.is_some() != (self.variant == Variant::Attention) {
            return Err(WriteError::Softmax);
        }
        if let NetworkSpec::Ops {
            normalize: false,
            norm_rounding: NormRounding::NormExact,
            ..
        } = self.network
        {
            return Err(WriteError::NormRoundingWithoutNormalize);
        }
        if let NetworkSpec::Ops { ops, .. } = self.network {
            if ops.is_empty() || ops.len() > MAX_OPS {
                return Err(WriteError::TooMany {
                    what: "ops",
                    count: ops.len(),
                    max: MAX_OPS,
                });
            }
        }
        if self.layers.is_empty() || self.layers.len() > MAX_LAYERS {
            return Err(WriteError::TooMany {
                what: "conv layers",
                count: self.layers.len(),
                max: MAX_LAYERS,
            });
        }
        for (l, q) in self.layers.iter().enumerate() {
            let out = usize::from(q.record.out_channels);
            for (tensor, expected, found) in [
                ("weight", weights_len(&q.record), q.weights.len()),
                ("bias", out, q.bias.len()),
                ("multiplier", out, q.multipliers.len()),
                ("shift", out, q.shifts.len()),
            ] {
                if expected != found {
                    return Err(WriteError::TensorLength {
                        layer: l,
                        tensor,
                        expected,
                        found,
                    });
                }
            }
        }
        Ok(())
    }

    fn sections(&self) -> Result<Sections, WriteError> {
        self.check()?;
        let layer_table = HEADER_LEN;
        let op_table = layer_table + self.layers.len() * LAYER_RECORD_LEN;
        let fusion = op_table + self.op_count() * OP_RECORD_LEN;
        let mut at = fusion + FUSION_RECORD_LEN;
        let softmax = if self.softmax.is_some() {
            at += 4 * SOFTMAX_TABLE_LEN;
            at - 4 * SOFTMAX_TABLE_LEN
        } else {
            0
        };
        let tensors = at;
        for q in self.layers {
            let out = usize::from(q.record.out_channels);
            at = align4(at + q.weights.len());
            at = align4(at + 8 * out + out);
        }
        let total = at + CRC_LEN;
        u32::try_from(total).map_err(|_| WriteError::TooLarge)?;
        Ok(Sections {
            layer_table,
            op_table,
            fusion,
            softmax,
            tensors,
            total,
        })
    }

    /// The blob's length in bytes.
    ///
    /// # Errors
    /// As [`BlobSpec::write`], except [`WriteError::BufferTooSmall`].
    pub fn blob_len(&self) -> Result<usize, WriteError> {
        Ok(self.sections()?.total)
    }

    /// Writes and seals the blob into the first [`BlobSpec::blob_len`] bytes of `out` and returns
    /// that length; bytes past it are not touched.
    ///
    /// # Errors
    /// [`WriteError`] when a count exceeds the format, a tensor has the wrong length, the
    /// softmax table does not match the variant, the blob would exceed 4 GiB or `out` is too
    /// short. Nothing is written then.
    pub fn write(&self, out: &mut [u8]) -> Result<usize, WriteError> {
        let s = self.sections()?;
        let provided = out.len();
        let blob = out.get_mut(..s.total).ok_or(WriteError::BufferTooSmall {
            needed: s.total,
            provided,
        })?;
        blob.fill(0);
        // Every offset is below `total`, which fits u32 (checked by `sections`).
        let o32 = |v: usize| v as u32;
        // Version 1 has block counts and no flags; version 2 the flags and no block counts.
        let ((version, feature_blocks, attention_blocks), (normalize, input_norm, norm_rounding)) =
            match self.network {
                NetworkSpec::Blocks {
                    feature_blocks,
                    attention_blocks,
                } => (
                    (VERSION_1, feature_blocks, attention_blocks),
                    (false, InputNorm::None, NormRounding::Nearest),
                ),
                NetworkSpec::Ops {
                    normalize,
                    input_norm,
                    norm_rounding,
                    ..
                } => ((VERSION, 0, 0), (normalize, input_norm, norm_rounding)),
            };
        let mut scale_num = [0u8; MAX_SCALES];
        let mut scale_den = [0u8; MAX_SCALES];
        for (k, &(n, d)) in self.scales.iter().enumerate() {
            scale_num[k] = n;
            scale_den[k] = d;
        }
        let header = Header {
            total_len: o32(s.total),
            variant: self.variant,
            input: self.input,
            channels: self.channels,
            scale_count: self.scales.len() as u8,
            feature_blocks,
            attention_blocks,
            scale_num,
            scale_den,
            layer_count: self.layers.len() as u16,
            layer_table_offset: o32(s.layer_table),
            fusion_offset: o32(s.fusion),
            softmax_offset: o32(s.softmax),
            version,
            normalize,
            input_norm,
            norm_rounding,
            op_count: self.op_count() as u16,
            op_table_offset: if version == VERSION_1 {
                0
            } else {
                o32(s.op_table)
            },
        };
        let (head, _) = blob.split_at_mut(HEADER_LEN);
        if let Ok(head) = <&mut [u8; HEADER_LEN]>::try_from(head) {
            header.encode(head);
        }
        let mut at = s.tensors;
        for (l, q) in self.layers.iter().enumerate() {
            let out_ch = usize::from(q.record.out_channels);
            let mut rec = q.record;
            rec.weights_offset = o32(at);
            let w = at;
            at = align4(at + q.weights.len());
            rec.bias_offset = o32(at);
            rec.multiplier_offset = o32(at + 4 * out_ch);
            rec.shift_offset = o32(at + 8 * out_ch);
            let b = at;
            at = align4(at + 9 * out_ch);
            let r_at = s.layer_table + l * LAYER_RECORD_LEN;
            if let Ok(r) =
                <&mut [u8; LAYER_RECORD_LEN]>::try_from(&mut blob[r_at..r_at + LAYER_RECORD_LEN])
            {
                rec.encode(r);
            }
            for (dst, &v) in blob[w..].iter_mut().zip(q.weights) {
                *dst = v as u8;
            }
            let (bias, rest) = blob[b..].split_at_mut(4 * out_ch);
            let (mult, rest) = rest.split_at_mut(4 * out_ch);
            for (dst, v) in bias.chunks_exact_mut(4).zip(q.bias) {
                dst.copy_from_slice(&v.to_le_bytes());
            }
            for (dst, v) in mult.chunks_exact_mut(4).zip(q.multipliers) {
                dst.copy_from_slice(&v.to_le_bytes());
            }
            rest[..out_ch].copy_from_slice(q.shifts);
        }
        if let NetworkSpec::Ops { ops, .. } = self.network {
            let table = &mut blob[s.op_table..s.op_table + ops.len() * OP_RECORD_LEN];
            for (dst, op) in table.chunks_exact_mut(OP_RECORD_LEN).zip(ops) {
                if let Ok(dst) = <&mut [u8; OP_RECORD_LEN]>::try_from(dst) {
                    op.encode(dst);
                }
            }
        }
        if let Ok(f) = <&mut [u8; FUSION_RECORD_LEN]>::try_from(
            &mut blob[s.fusion..s.fusion + FUSION_RECORD_LEN],
        ) {
            self.fusion.encode(f);
        }
        if let Some(table) = self.softmax {
            let dst = &mut blob[s.softmax..s.softmax + 4 * SOFTMAX_TABLE_LEN];
            for (d, e) in dst.chunks_exact_mut(4).zip(table) {
                d.copy_from_slice(&e.to_le_bytes());
            }
        }
        seal(blob);
        Ok(s.total)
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
