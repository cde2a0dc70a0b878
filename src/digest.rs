//! An exact, order-independent 64-bit digest of a descriptor map.
//!
//! The digest lets two runs of the engine be compared bit for bit without keeping either output:
//! firmware hashes the descriptors while they stream out tile by tile, the host hashes a full
//! buffer, and both must agree (tests/firmware/run.sh does exactly that).
//!
//! Definition: for the pixel at column `x`, row `y` of a `W`-wide map, with descriptor bytes
//! `d[0..C]` (the `i8` values' two's-complement bytes),
//! `h(x, y) = FNV-1a-64((y·W + x) as u32, little-endian ‖ d[0] ‖ … ‖ d[C−1])`, and the digest is
//! the wrapping (mod 2⁶⁴) sum of `h` over all pixels. A sum does not depend on the order the
//! pixels arrive in, so every tile size and tile order gives the same value; the pixel index
//! inside each term makes a descriptor delivered at the wrong place change the digest.
//!
//! This is a fingerprint for detecting change, not a cryptographic hash.
//!
//! ```
//! # fn run(blob: &[u8], rgb: &[u8], scratch: &mut [i8]) -> Result<u64, autoscaler::Error> {
//! use autoscaler::digest::DigestSink;
//! use autoscaler::{extract, ExtractConfig, ExtractError, ImageView, Model, PixelFormat};
//! let model = Model::parse(blob)?;
//! let image = ImageView::packed(rgb, 64, 48, PixelFormat::Rgb8)?;
//! let mut sink = DigestSink::new(image.width());
//! extract(&model, &image, &ExtractConfig::new(16, 16), scratch, &mut sink).map_err(|e| match e {
//!     ExtractError::Engine(e) => e,
//!     ExtractError::Sink(never) => match never {},
//! })?;
//! Ok(sink.value())
//! # }
//! ```

use crate::extract::{DescriptorSink, DescriptorTile};

/// FNV-1a 64-bit offset basis.
const FNV_OFFSET_BASIS: u64 = 0xcbf2_9ce4_8422_2325;
/// FNV-1a 64-bit prime.
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

/// FNV-1a-64 of one pixel's index (as `u32` little-endian) followed by its descriptor bytes: one
/// term of the digest (see the module docs).
pub fn pixel_hash(index: u32, descriptor: &[i8]) -> u64 {
    let mut h = FNV_OFFSET_BASIS;
    for byte in index.to_le_bytes() {
        h = (h ^ u64::from(byte)).wrapping_mul(FNV_PRIME);
    }
    for &value in descriptor {
        h = (h ^ u64::from(value as u8)).wrapping_mul(FNV_PRIME);
    }
    h
}

/// Running digest: add pixels in any order, read the value at the end.
///
/// Also counts the pixels added, so a caller can tell an incomplete map from a wrong one.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Digest {
    sum: u64,
    pixels: u64,
}

impl Digest {
    /// An empty digest (value 0, no pixels).
    pub const fn new() -> Self {
        Digest { sum: 0, pixels: 0 }
    }

    /// Adds the pixel with row-major index `index` (`y·W + x`) and descriptor `descriptor`.
    pub fn add_pixel(&mut self, index: u32, descriptor: &[i8]) {
        self.sum = self.sum.wrapping_add(pixel_hash(index, descriptor));
        self.pixels += 1;
    }

    /// Adds a row-major `(rows, cols, channels)` block of descriptors whose top-left pixel is at
    /// column `x0`, row `y0` of a `map_width`-wide map; `block` holds `rows·cols·channels` values
    /// with `cols = block.len() / (rows·channels)`.
    ///
    /// # Panics
    /// If `channels` or `rows` is 0 while `block` is not empty, if `block.len()` is not a multiple
    /// of `rows·channels`, or if a pixel index does not fit in `u32`. These are caller bugs, not
    /// data errors.
    pub fn add_block(
        &mut self,
        map_width: usize,
        x0: usize,
        y0: usize,
        rows: usize,
        channels: usize,
        block: &[i8],
    ) {
        if block.is_empty() {
            return;
        }
        assert!(
            channels > 0 && rows > 0,
            "digest: empty block shape for non-empty data"
        );
        let row_len = block.len() / rows;
        assert!(
            row_len * rows == block.len() && row_len.is_multiple_of(channels),
            "digest: block length {} is not rows {} × channels {} × cols",
            block.len(),
            rows,
            channels
        );
        for (dy, row) in block.chunks_exact(row_len).enumerate() {
            for (dx, descriptor) in row.chunks_exact(channels).enumerate() {
                let index = (y0 + dy) * map_width + x0 + dx;
                let index = u32::try_from(index).expect("digest: pixel index exceeds u32");
                self.add_pixel(index, descriptor);
            }
        }
    }

    /// The digest of the pixels added so far.
    pub fn value(&self) -> u64 {
        self.sum
    }

    /// How many pixels have been added.
    pub fn pixels(&self) -> u64 {
        self.pixels
    }
}

/// The digest of a full row-major `(H, W, C)` descriptor map of width `width` and `channels`
/// channels per pixel.
///
/// # Panics
/// As [`Digest::add_block`]: if `descriptors.len()` is not a multiple of `width·channels`, or
/// `width`/`channels` is 0 with non-empty data.
pub fn digest_map(descriptors: &[i8], width: usize, channels: usize) -> u64 {
    if descriptors.is_empty() {
        return 0;
    }
    assert!(
        width > 0 && channels > 0,
        "digest: zero width or channels for non-empty map"
    );
    let rows = descriptors.len() / (width * channels);
    let mut digest = Digest::new();
    digest.add_block(width, 0, 0, rows, channels, descriptors);
    digest.value()
}

/// A [`DescriptorSink`] that folds every tile into a [`Digest`] as it streams out, so firmware
/// can check a run without an output buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DigestSink {
    image_width: usize,
    digest: Digest,
}

impl DigestSink {
    /// A sink for the descriptor map of an image `image_width` pixels wide.
    pub const fn new(image_width: usize) -> Self {
        DigestSink {
            image_width,
            digest: Digest::new(),
        }
    }

    /// The digest of the tiles received so far (the map's digest once the run has finished).
    pub fn value(&self) -> u64 {
        self.digest.value()
    }

    /// The running digest, with its pixel count.
    pub fn digest(&self) -> &Digest {
        &self.digest
    }
}

impl DescriptorSink for DigestSink {
    type Error = core::convert::Infallible;

    /// Adds the tile's pixels. Pixel indices fit in `u32` because the engine bounds both image
    /// sides by [`crate::MAX_DIMENSION`] (2¹⁴).
    fn write_tile(&mut self, tile: &DescriptorTile<'_>) -> Result<(), Self::Error> {
        for row in 0..tile.height {
            for col in 0..tile.width {
                if let Some(descriptor) = tile.descriptor(col, row) {
                    let index = (tile.y + row) * self.image_width + tile.x + col;
                    self.digest.add_pixel(index as u32, descriptor);
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plain FNV-1a-64 over a byte string, written independently of `pixel_hash`.
    fn fnv1a64(bytes: &[u8]) -> u64 {
        bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
        })
    }

    #[test]
    fn reference_fnv_matches_the_specification_vectors() {
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn pixel_hash_is_fnv_of_index_le_then_twos_complement_bytes() {
        assert_eq!(pixel_hash(0, &[]), fnv1a64(&[0, 0, 0, 0]));
        assert_eq!(
            pixel_hash(0x0102_0304, &[-1, -128, 127, 0]),
            fnv1a64(&[4, 3, 2, 1, 0xff, 0x80, 0x7f, 0])
        );
    }

    fn sample_map(width: usize, height: usize, channels: usize) -> [i8; 5 * 3 * 4] {
        let mut map = [0i8; 5 * 3 * 4];
        assert_eq!(map.len(), width * height * channels);
        for (i, v) in map.iter_mut().enumerate() {
            *v = ((i * 37 + 11) % 256) as u8 as i8;
        }
        map
    }

    #[test]
    fn tiles_in_any_order_give_the_full_map_digest() {
        let (w, h, c) = (5, 3, 4);
        let map = sample_map(w, h, c);
        let full = digest_map(&map, w, c);
        // Tiles of 2×2 (clipped at the border), delivered bottom-right first.
        let mut digest = Digest::new();
        let mut tile = [0i8; 2 * 2 * 4];
        for ty in (0..h).step_by(2).rev() {
            for tx in (0..w).step_by(2).rev() {
                let (tw, th) = ((w - tx).min(2), (h - ty).min(2));
                let mut n = 0;
                for y in ty..ty + th {
                    let start = (y * w + tx) * c;
                    tile[n..n + tw * c].copy_from_slice(&map[start..start + tw * c]);
                    n += tw * c;
                }
                digest.add_block(w, tx, ty, th, c, &tile[..n]);
            }
        }
        assert_eq!(digest.value(), full);
        assert_eq!(digest.pixels(), (w * h) as u64);
    }

    #[test]
    fn a_moved_or_changed_descriptor_changes_the_digest() {
        let (w, c) = (5, 4);
        let map = sample_map(w, 3, c);
        let full = digest_map(&map, w, c);
        let mut changed = map;
        changed[17] = changed[17].wrapping_add(1);
        assert_ne!(digest_map(&changed, w, c), full);
        let mut swapped = map;
        for k in 0..c {
            swapped.swap(k, c + k);
        }
        assert_ne!(digest_map(&swapped, w, c), full);
    }

    #[test]
    fn empty_map_digest_is_zero() {
        assert_eq!(digest_map(&[], 0, 0), 0);
        assert_eq!(Digest::new().value(), 0);
    }
}
