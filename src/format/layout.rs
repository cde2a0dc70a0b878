//! The canonical section layout writers use, and sealing a blob with its CRC.

use super::*;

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
