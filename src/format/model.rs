//! The zero-copy, fully validating parser: [`Model::parse`] and the layers it hands out.

use super::*;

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
    if !offset.is_multiple_of(4) {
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

/// The `count` records of `N` bytes of the table section at `offset`, as [`section`] checks it.
fn table_records<const N: usize>(
    bytes: &[u8],
    table: Section,
    offset: u32,
    count: usize,
) -> Result<&[[u8; N]], FormatError> {
    Ok(section(bytes, table, offset, count * N)?.as_chunks::<N>().0)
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
    /// Stack: 47 KiB of thread stack on x86-64, release (docs/RELIABILITY.md, "Bounded
    /// stack").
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

        let table = table_records::<LAYER_RECORD_LEN>(
            bytes,
            Section::LayerTable,
            header.layer_table_offset,
            usize::from(header.layer_count),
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
            Self::layers_v1(bytes, &header, table, &mut layers)?;
            let records = lower::v1_records(&header, &layers);
            lower::graph(&header, records.iter().copied(), &layers)?
        } else {
            Self::layers(bytes, &header, table, &mut layers)?;
            let records = Self::op_records(bytes, &header)?;
            lower::graph(&header, records.iter().copied(), &layers)?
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

    /// The layer records of format 2, each decoded and its tensors checked.
    fn layers(
        bytes: &[u8],
        header: &Header,
        table: &[[u8; LAYER_RECORD_LEN]],
        layers: &mut heapless::Vec<LayerRecord, MAX_LAYERS>,
    ) -> Result<(), FormatError> {
        for (li, raw) in table.iter().enumerate() {
            let rec = LayerRecord::decode(raw, li as u16)?;
            check_layer_tensors(bytes, li as u16, &rec)?;
            layers.push(rec).map_err(|_| FormatError::InvalidField {
                field: "layer count",
                value: header.layer_count.into(),
            })?;
        }
        Ok(())
    }

    /// The op table of format 2, each record decoded.
    fn op_records(
        bytes: &[u8],
        header: &Header,
    ) -> Result<heapless::Vec<OpRecord, MAX_OPS>, FormatError> {
        let ops = table_records::<OP_RECORD_LEN>(
            bytes,
            Section::OpTable,
            header.op_table_offset,
            usize::from(header.op_count),
        )?;
        let mut records: heapless::Vec<OpRecord, MAX_OPS> = heapless::Vec::new();
        for (i, raw) in ops.iter().enumerate() {
            let rec = OpRecord::decode(raw, i as u16)?;
            records.push(rec).map_err(|_| FormatError::InvalidField {
                field: "op count",
                value: header.op_count.into(),
            })?;
        }
        Ok(records)
    }

    /// The layer records of format 1, each decoded and checked against what its place in the
    /// layout requires ([`lower::v1_layer`]) before its tensors; the zero points along the
    /// edges are the op graph's to check ([`lower::graph`]).
    fn layers_v1(
        bytes: &[u8],
        header: &Header,
        table: &[[u8; LAYER_RECORD_LEN]],
        layers: &mut heapless::Vec<LayerRecord, MAX_LAYERS>,
    ) -> Result<(), FormatError> {
        for (i, raw) in table.iter().enumerate() {
            let li = i as u16;
            // Header::decode checked L against the block counts.
            let want = lower::v1_layer(header, i).ok_or(FormatError::InvalidLayer {
                layer: li,
                field: "layer count",
                expected: header.expected_layer_count().into(),
                found: header.layer_count.into(),
            })?;
            let rec = LayerRecord::decode(raw, li)?;
            let mismatch = |field, expected: i64, found: i64| FormatError::InvalidLayer {
                layer: li,
                field,
                expected,
                found,
            };
            let checks = [
                ("kind", want.kind as i64, rec.kind as i64),
                (
                    "input channels",
                    want.in_channels.into(),
                    rec.in_channels.into(),
                ),
                (
                    "output channels",
                    want.out_channels.into(),
                    rec.out_channels.into(),
                ),
                ("flags.relu", want.relu.into(), rec.relu.into()),
                ("flags.residual", want.residual.into(), rec.residual.into()),
            ];
            if let Some(&(field, expected, found)) = checks.iter().find(|c| c.1 != c.2) {
                return Err(mismatch(field, expected, found));
            }
            check_layer_tensors(bytes, li, &rec)?;
            layers
                .push(rec)
                .map_err(|_| mismatch("layer count", MAX_LAYERS as i64, i as i64))?;
        }
        Ok(())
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
    /// How the unit descriptors of a normalising model are rounded (NUMERICS.md §12).
    pub fn norm_rounding(&self) -> NormRounding {
        self.header.norm_rounding
    }
    /// The input normalisation the engine applies to the picture before the pyramid
    /// (NUMERICS.md §13; format version 2).
    pub fn input_norm(&self) -> InputNorm {
        self.header.input_norm
    }
    /// The real value of one step of the int8 descriptors the engine emits (zero point 0):
    /// 1/127 when the model normalises them (NUMERICS.md §12: `q·q'` ≈ 127²·cos), otherwise the
    /// fusion record's `s_D` ([`FusionRecord::descriptor_scale`], NUMERICS.md §7), which for a
    /// normalising model is the scale of the fused descriptors before the normalisation.
    pub fn descriptor_scale(&self) -> f32 {
        if self.normalize() {
            1.0 / 127.0
        } else {
            self.fusion.descriptor_scale
        }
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
            record: rec,
            weights: get(rec.weights_offset, rec.weights_len())?,
            bias: get(rec.bias_offset, 4 * out)?,
            multiplier: get(rec.multiplier_offset, 4 * out)?,
            shift: get(rec.shift_offset, out)?,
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
    /// Input channels one output channel's filter reads: all of them, or its own (depthwise).
    fn filter_inputs(&self) -> usize {
        if self.record.kind.reads_all_channels() {
            usize::from(self.record.in_channels)
        } else {
            1
        }
    }
    /// The filter of output channel `out`: `k·k·in` bytes `[ky][kx][in]`, or `k·k` for a
    /// depthwise layer (i8 bit patterns).
    pub fn filter(&self, out: usize) -> Option<&'a [u8]> {
        let k = self.record.kind.kernel();
        let n = k * k * self.filter_inputs();
        self.weights
            .get(out.checked_mul(n)?..out.checked_mul(n)?.checked_add(n)?)
    }
    /// Weight `w[out][ky][kx][in]` (`in` is 0 for a depthwise layer, whose filter reads
    /// channel `out` only).
    pub fn weight(&self, out: usize, ky: usize, kx: usize, input: usize) -> Option<i8> {
        let k = self.record.kind.kernel();
        let cin = self.filter_inputs();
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
