//! The driver: tile by tile and scale by scale, the pyramid region, then the op graph walked
//! forwards ([`crate::graph`]: the feature net, and at factor 1 the attention net sharing F_1
//! and its softmax head), then fusion; the tile goes to the caller's sink.

use crate::attention::{head_softmax, weight_at};
use crate::conv::{conv_region, relu_in_place, Frame};
use crate::error::{Error, ExtractError};
use crate::format::{Model, Variant};
use crate::fuse::{fuse_tile, ScaleFeatures};
use crate::graph::{Input, OpKind, MAX_SLOTS};
use crate::image::ImageView;
use crate::numerics::MAX_SCALES;
use crate::plan::{ExtractConfig, Plan, Rect};

/// One finished tile of the descriptor map.
///
/// Descriptors are int8 with zero point 0; the real value is `s_D · q`
/// ([`crate::FusionRecord::descriptor_scale`]).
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
    attention: Option<&'a [i8]>,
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

/// Receives descriptor tiles as they are finished, in row-major tile order. Returning an error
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

/// Splits `n` elements off the front of `buf`.
fn take<'s>(buf: &mut &'s mut [i8], n: usize) -> Result<&'s mut [i8], Error> {
    if n > buf.len() {
        return Err(Error::KernelShape);
    }
    let (head, tail) = core::mem::take(buf).split_at_mut(n);
    *buf = tail;
    Ok(head)
}

/// Slot `src` to read and slot `dst` to write, which must differ.
fn slot_pair<'b>(
    slots: &'b mut [&mut [i8]; MAX_SLOTS],
    src: usize,
    dst: usize,
) -> Result<(&'b [i8], &'b mut [i8]), Error> {
    if src == dst || src >= MAX_SLOTS || dst >= MAX_SLOTS {
        return Err(Error::KernelShape);
    }
    let (lo, hi) = slots.split_at_mut(src.max(dst));
    let (low, high) = (&mut *lo[src.min(dst)], &mut *hi[0]);
    Ok(if src < dst { (low, high) } else { (high, low) })
}

/// Zero point of op `i`'s output: its layer's, or for a ReLU its input's (NUMERICS.md §8).
fn output_zero(model: &Model<'_>, i: usize) -> Result<i8, Error> {
    let mut i = i;
    loop {
        let op = model.graph().ops().get(i).ok_or(Error::KernelShape)?;
        match (op.kind, op.input) {
            (OpKind::Relu, Input::Op(j)) => i = j,
            (OpKind::Relu, Input::Level) => return Ok(0),
            _ => {
                let l = op.layer().ok_or(Error::KernelShape)?;
                let rec = model.layer_records().get(l).ok_or(Error::KernelShape)?;
                return Ok(rec.output_zero);
            }
        }
    }
}

/// Copies `region` of a map from `src` (stored in `src_frame`) to `dst` (`dst_frame`).
fn copy_region(
    src: &[i8],
    src_frame: &Frame,
    dst: &mut [i8],
    dst_frame: &Frame,
    region: &Rect,
) -> Result<(), Error> {
    let row = region.x.len() * src_frame.channels;
    if region.area() == 0 {
        return Ok(());
    }
    if src_frame.channels != dst_frame.channels
        || !src_frame.rect().contains(region)
        || !dst_frame.rect().contains(region)
    {
        return Err(Error::KernelShape);
    }
    for y in region.y.start..region.y.end {
        let s = src_frame.index(region.x.start, y);
        let d = dst_frame.index(region.x.start, y);
        let (Some(to), Some(from)) = (dst.get_mut(d..d + row), src.get(s..s + row)) else {
            return Err(Error::KernelShape);
        };
        to.copy_from_slice(from);
    }
    Ok(())
}

/// Computes the descriptor map of `image` with `model`, tile by tile, and hands each tile to
/// `sink` (row-major tile order). Integer-only (NUMERICS.md); the output is bit-identical for
/// every tile size. `scratch` must hold at least [`crate::scratch_len`] bytes for the same
/// model, image size and configuration; the extra is unused. Nothing is allocated.
///
/// # Errors
/// [`ExtractError::Engine`] with [`Error::InputMismatch`] (gray model, RGB image or the reverse),
/// [`Error::ScratchTooSmall`], or any error of [`Plan::new`] — checked before any tile is
/// computed; [`ExtractError::Sink`] when the sink fails (tiles before it were delivered).
///
/// # Panics
/// Never: sizes and buffers are validated up front and every kernel checks its bounds.
pub fn extract<S: DescriptorSink>(
    model: &Model<'_>,
    image: &ImageView<'_>,
    config: &ExtractConfig,
    scratch: &mut [i8],
    sink: &mut S,
) -> Result<(), ExtractError<S::Error>> {
    if !image.format().matches(model.input()) {
        return Err(Error::InputMismatch {
            model_channels: model.input().channels(),
            image_channels: image.format().bytes_per_pixel(),
        }
        .into());
    }
    let plan = Plan::new(model, image.width(), image.height(), config)?;
    if scratch.len() < plan.scratch_len() {
        return Err(Error::ScratchTooSmall {
            needed: plan.scratch_len(),
            provided: scratch.len(),
        }
        .into());
    }
    let lay = *plan.scratch_layout();
    let mut rest = &mut scratch[..];
    let pyr = take(&mut rest, lay.pyramid)?;
    let mut slots: [&mut [i8]; MAX_SLOTS] = Default::default();
    for (slot, &n) in slots.iter_mut().zip(lay.activations.iter()) {
        *slot = take(&mut rest, n)?;
    }
    let mut feats: [&mut [i8]; MAX_SCALES] = Default::default();
    for (k, f) in feats.iter_mut().enumerate() {
        *f = take(&mut rest, lay.features[k])?;
    }
    let att = take(&mut rest, lay.attention)?;
    let desc = take(&mut rest, lay.descriptors)?;

    let geo = plan.geometry;
    let graph = model.graph();
    let c = geo.channels;
    let table = model.softmax_table();
    let (width, height) = (image.width(), image.height());

    for row in 0..plan.tiles_y() {
        for col in 0..plan.tiles_x() {
            let tile = plan.tile_rect(col, row);
            let mut frames = [Frame::of(&Rect::default(), c); MAX_SCALES];
            for k in 0..geo.scales {
                let (rx, ry) = plan.regions(graph, k, &tile);
                let (lw, lh) = (rx.level, ry.level);
                let p_frame = Frame::of(
                    &Rect {
                        x: rx.pyramid,
                        y: ry.pyramid,
                    },
                    geo.in_channels,
                );
                crate::pyramid::pyramid_region(image, lw, lh, &p_frame, pyr)?;
                let frame_of = |i: usize| {
                    let r = Rect {
                        x: rx.frame(graph, i),
                        y: ry.frame(graph, i),
                    };
                    Frame::of(&r, graph.ops()[i].channels)
                };
                for (i, op) in graph.ops().iter().enumerate() {
                    if !geo.runs(op.net, k) {
                        continue;
                    }
                    let region = Rect {
                        x: rx.ops[i],
                        y: ry.ops[i],
                    };
                    let input_slot = match op.input {
                        Input::Op(j) => Some((j, graph.ops()[j].slot)),
                        Input::Level => None,
                    };
                    match (op.kind, input_slot) {
                        (OpKind::Conv { layer, .. }, None) => {
                            let layer = model.layer(layer).ok_or(Error::KernelShape)?;
                            let dst = slots.get_mut(op.slot).ok_or(Error::KernelShape)?;
                            conv_region(&layer, pyr, &p_frame, dst, &frame_of(i), &region, lw, lh)?;
                        }
                        (OpKind::Conv { layer, .. }, Some((j, src))) => {
                            let layer = model.layer(layer).ok_or(Error::KernelShape)?;
                            let (src, dst) = slot_pair(&mut slots, src, op.slot)?;
                            let (in_frame, out_frame) = (frame_of(j), frame_of(i));
                            conv_region(&layer, src, &in_frame, dst, &out_frame, &region, lw, lh)?;
                        }
                        (OpKind::Relu, input) => {
                            if let Some((j, src)) = input.filter(|&(_, s)| s != op.slot) {
                                let (src, dst) = slot_pair(&mut slots, src, op.slot)?;
                                copy_region(src, &frame_of(j), dst, &frame_of(i), &region)?;
                            }
                            let dst = slots.get_mut(op.slot).ok_or(Error::KernelShape)?;
                            relu_in_place(dst, &frame_of(i), &region, output_zero(model, i)?)?;
                        }
                        (OpKind::Head { layer }, Some((j, src))) => {
                            let head = model.layer(layer).ok_or(Error::KernelShape)?;
                            let table = table.as_ref().ok_or(Error::KernelShape)?;
                            let src = slots.get(src).ok_or(Error::KernelShape)?;
                            head_softmax(&head, src, &frame_of(j), &tile, table, att)?;
                        }
                        (OpKind::Head { .. }, None) => return Err(Error::KernelShape.into()),
                    }
                    if i == graph.features() {
                        // Keep the fusion region Q_k of F_k before later ops reuse its buffer.
                        let q = Rect { x: rx.q, y: ry.q };
                        frames[k] = Frame::of(&q, c);
                        let src = slots.get(op.slot).ok_or(Error::KernelShape)?;
                        copy_region(src, &frame_of(i), feats[k], &frames[k], &q)?;
                    }
                }
            }
            let mut scales = [ScaleFeatures {
                data: &[],
                frame: frames[0],
                level_w: 0,
                level_h: 0,
            }; MAX_SCALES];
            for k in 0..geo.scales {
                scales[k] = ScaleFeatures {
                    data: &feats[k][..],
                    frame: frames[k],
                    level_w: geo.level_w[k],
                    level_h: geo.level_h[k],
                };
            }
            let variant = model.variant();
            fuse_tile(
                variant,
                &scales[..geo.scales],
                c,
                model.fusion(),
                att,
                width,
                height,
                &tile,
                desc,
            )?;
            let n = tile.area() * geo.descriptor_channels;
            let out = DescriptorTile {
                x: tile.x.start,
                y: tile.y.start,
                width: tile.x.len(),
                height: tile.y.len(),
                channels: geo.descriptor_channels,
                descriptors: &desc[..n],
                scales: geo.scales,
                attention: (plan.attention_output() && variant == Variant::Attention)
                    .then(|| &att[..tile.area() * 2 * geo.scales]),
            };
            sink.write_tile(&out).map_err(ExtractError::Sink)?;
        }
    }
    Ok(())
}

/// Sink that copies tiles into full-image buffers.
struct FullBuffer<'o> {
    width: usize,
    descriptors: &'o mut [i8],
    attention: Option<&'o mut [u16]>,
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

/// Convenience over [`extract()`]: fills `descriptors` (`H·W·channels`, row-major HWC, the layout
/// of the `.npy` output) and, if given, `attention` (`H·W·K` Q15 weights; attention models only).
///
/// # Errors
/// [`Error::OutputSizeMismatch`] if a buffer's length is not exactly the image's; otherwise as
/// [`extract()`].
pub fn extract_into(
    model: &Model<'_>,
    image: &ImageView<'_>,
    config: &ExtractConfig,
    scratch: &mut [i8],
    descriptors: &mut [i8],
    attention: Option<&mut [u16]>,
) -> Result<(), Error> {
    let pixels = image.width() * image.height();
    let needed = pixels * model.descriptor_channels();
    if descriptors.len() != needed {
        return Err(Error::OutputSizeMismatch {
            needed,
            provided: descriptors.len(),
        });
    }
    if let Some(a) = &attention {
        let needed = pixels * model.scales().len();
        if a.len() != needed {
            return Err(Error::OutputSizeMismatch {
                needed,
                provided: a.len(),
            });
        }
    }
    let config = config.with_attention(attention.is_some());
    let mut sink = FullBuffer {
        width: image.width(),
        descriptors,
        attention,
    };
    extract(model, image, &config, scratch, &mut sink).map_err(|e| match e {
        ExtractError::Engine(e) | ExtractError::Sink(e) => e,
    })
}
