//! What a run delivers and who watches it: finished tiles go to the caller's
//! [`DescriptorSink`]; a profiler's [`ExtractObserver`] is told where each [`Stage`] begins and
//! ends.

use crate::attention::weight_at;
use crate::error::Error;
#[cfg(doc)]
use crate::error::ExtractError;
#[cfg(doc)]
use crate::{
    extract::{extract, extract_observed},
    format::Model,
    plan::{ExtractConfig, Schedule},
};

/// One finished tile of the descriptor map.
///
/// Descriptors are int8 with zero point 0; the real value is `scale · q` with
/// [`crate::Model::descriptor_scale`] (1/127 for a normalising model).
#[derive(Debug, Clone, Copy)]
pub struct DescriptorTile<'a> {
    /// Column of the tile's first pixel in the image.
    pub x: usize,
    /// Row of the tile's first pixel in the image.
    pub y: usize,
    /// Tile width in pixels.
    pub width: usize,
    /// Tile height in pixels.
    pub height: usize,
    /// Descriptor channels per pixel (C, or K·C for concat).
    pub channels: usize,
    /// `width·height·channels` descriptors, row-major, channels innermost (HWC).
    pub descriptors: &'a [i8],
    /// Number of scales K (attention weights per pixel).
    pub scales: usize,
    /// Attention weights as little-endian u16 pairs inside the engine's int8 scratch; read them
    /// with [`DescriptorTile::attention`]. (A `&[u16]` cannot be borrowed from byte scratch
    /// without `unsafe`, which this crate does not use.)
    pub(super) attention: Option<&'a [i8]>,
}

impl<'a> DescriptorTile<'a> {
    /// The descriptor of tile pixel `(col, row)` (tile coordinates).
    pub fn descriptor(&self, col: usize, row: usize) -> Option<&'a [i8]> {
        if col >= self.width || row >= self.height {
            return None;
        }
        let at = (row * self.width + col) * self.channels;
        self.descriptors.get(at..at + self.channels)
    }

    /// Whether the tile carries attention weights ([`ExtractConfig::attention`]).
    pub fn has_attention(&self) -> bool {
        self.attention.is_some()
    }

    /// Q15 attention weight of scale `k` at tile pixel `(col, row)` (32768 = 1.0;
    /// NUMERICS.md §6), `None` without attention output or outside the tile.
    pub fn attention(&self, col: usize, row: usize, k: usize) -> Option<u16> {
        let buf = self.attention?;
        if col >= self.width || row >= self.height || k >= self.scales {
            return None;
        }
        Some(weight_at(buf, (row * self.width + col) * self.scales + k))
    }
}

/// Receives descriptor tiles as they are finished, in row-major tile order (band by band, each top to bottom, for [`Schedule::Rows`]). Returning an error
/// stops the run; [`extract()`] passes it back as [`ExtractError::Sink`].
pub trait DescriptorSink {
    /// The sink's own error.
    type Error;
    /// Takes one tile; the borrowed data is only valid during the call.
    fn write_tile(&mut self, tile: &DescriptorTile<'_>) -> Result<(), Self::Error>;
}

impl<E, F: FnMut(&DescriptorTile<'_>) -> Result<(), E>> DescriptorSink for F {
    type Error = E;
    fn write_tile(&mut self, tile: &DescriptorTile<'_>) -> Result<(), E> {
        self(tile)
    }
}

/// A step of a run, as an [`ExtractObserver`] is told of it. Scales are indices into
/// [`Model::scales`]; ops into [`crate::graph::Graph::ops`] of [`Model::graph`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Stage {
    /// Pyramid level `scale`'s pixels (NUMERICS.md §3) for a tile, or for one window row of a
    /// streamed strip.
    Pyramid {
        /// The scale.
        scale: usize,
    },
    /// Op `op` of the graph at `scale`, over one tile's or strip's region.
    Op {
        /// Index of the op in the graph.
        op: usize,
        /// The scale.
        scale: usize,
    },
    /// The attention softmax (NUMERICS.md §6) of one tile at `scale`, the unit scale.
    Softmax {
        /// The scale.
        scale: usize,
    },
    /// The fusion of the scales (§7) of one tile.
    Fuse,
    /// §12's descriptor normalisation of one tile (normalising models).
    Normalize,
}

/// Told where each [`Stage`] of an [`extract_observed`] run begins and ends, in order, without
/// nesting: for a host profiler, which reads its clock in `begin` and `end`. The engine keeps
/// no clock and calls nothing else; `&self` because it is shared through the run (use a
/// `Cell` for state).
pub trait ExtractObserver {
    /// `stage` is about to run.
    fn begin(&self, stage: Stage);
    /// `stage` has run (also when it failed: the run then stops with the error).
    fn end(&self, stage: Stage);
}

/// Sink that copies tiles into full-image buffers.
pub(super) struct FullBuffer<'o> {
    pub(super) width: usize,
    pub(super) descriptors: &'o mut [i8],
    pub(super) attention: Option<&'o mut [u16]>,
}

impl DescriptorSink for FullBuffer<'_> {
    type Error = Error;
    fn write_tile(&mut self, tile: &DescriptorTile<'_>) -> Result<(), Error> {
        let dc = tile.channels;
        let row = tile.width * dc;
        for r in 0..tile.height {
            let dst = ((tile.y + r) * self.width + tile.x) * dc;
            let src = r * row;
            let (Some(d), Some(s)) = (
                self.descriptors.get_mut(dst..dst + row),
                tile.descriptors.get(src..src + row),
            ) else {
                return Err(Error::KernelShape);
            };
            d.copy_from_slice(s);
            if let Some(att) = self.attention.as_deref_mut() {
                for col in 0..tile.width {
                    for k in 0..tile.scales {
                        let i = ((tile.y + r) * self.width + tile.x + col) * tile.scales + k;
                        let v = tile.attention(col, r, k).ok_or(Error::KernelShape)?;
                        *att.get_mut(i).ok_or(Error::KernelShape)? = v;
                    }
                }
            }
        }
        Ok(())
    }
}
