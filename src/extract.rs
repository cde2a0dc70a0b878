//! The driver: tile by tile and scale by scale, the pyramid region, then the op graph walked
//! forwards ([`crate::graph`]: the feature net, and at factor 1 the attention net sharing F_1
//! and its softmax head), then fusion; the tile goes to the caller's sink.

use crate::attention::{softmax_tile, weight_at};
use crate::conv::{conv, relu_in_place, ConvKernel, ConvParams, Frame, MapMut, PreparedLayer};
use crate::error::{Error, ExtractError};
use crate::format::{Model, Variant};
use crate::fuse::{fuse_tile, ScaleFeatures};
use crate::graph::{Graph, Input, Net, Op, OpKind, MAX_SLOTS};
use crate::image::ImageView;
use crate::numerics::normalize_descriptor;
use crate::numerics::MAX_SCALES;
use crate::ops::{add_region, concat_region, upsample_region, MapRef};
use crate::plan::{ExtractConfig, Plan, Rect};
use crate::prepare::Prepared;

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

/// Zero point of an op's main input (the level's is 0, NUMERICS.md §1).
fn input_zero(graph: &Graph, op: &Op) -> i8 {
    match op.input {
        Input::Op(j) => graph.ops()[j].zero,
        Input::Level => 0,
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
    extract_with(model, None, image, config, scratch, sink)
}

/// [`extract`], with the layers' prepared forms and kernel when `prepared` is given.
pub(crate) fn extract_with<S: DescriptorSink>(
    model: &Model<'_>,
    prepared: Option<&Prepared<'_, '_>>,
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
    let kernel = match prepared {
        Some(p) => p.kernel(),
        None => config.kernel.unwrap_or_else(ConvKernel::detect),
    };

    for row in 0..plan.tiles_y() {
        for col in 0..plan.tiles_x() {
            let tile = plan.tile_rect(col, row);
            let mut frames = [Frame::of(&Rect::default(), c); MAX_SCALES];
            let mut feature_maps = [(0usize, 0usize); MAX_SCALES];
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
                    let (out_w, out_h) = (rx.maps[i], ry.maps[i]);
                    // This op's buffer is taken out of the slot array while the op runs, so its
                    // inputs can be borrowed from the others.
                    let dst = core::mem::take(slots.get_mut(op.slot).ok_or(Error::KernelShape)?);
                    let out_frame = frame_of(i);
                    let map = |j: usize| MapRef {
                        data: slots.get(graph.ops()[j].slot).map_or(&[][..], |s| &s[..]),
                        frame: frame_of(j),
                        width: rx.maps[j],
                        height: ry.maps[j],
                    };
                    let input = match op.input {
                        Input::Op(j) => map(j),
                        Input::Level => MapRef {
                            data: &pyr[..],
                            frame: p_frame,
                            width: lw,
                            height: lh,
                        },
                    };
                    let zero_of = |j: usize| graph.ops()[j].zero;
                    let mut output = MapMut {
                        data: &mut *dst,
                        frame: out_frame,
                        width: out_w,
                        height: out_h,
                    };
                    let done = match op.kind {
                        OpKind::Conv { layer, stride, .. } => {
                            let prepared = prepared.map_or(PreparedLayer::NONE, |p| p.layer(layer));
                            let layer = model.layer(layer).ok_or(Error::KernelShape)?;
                            let params = ConvParams {
                                layer: &layer,
                                stride,
                                prepared,
                            };
                            conv(kernel, &params, &input, &mut output, &region)
                        }
                        OpKind::Relu => {
                            let in_place =
                                matches!(op.input, Input::Op(j) if graph.ops()[j].slot == op.slot);
                            let copied = if in_place {
                                Ok(())
                            } else {
                                copy_region(
                                    input.data,
                                    &input.frame,
                                    output.data,
                                    &out_frame,
                                    &region,
                                )
                            };
                            copied.and_then(|()| {
                                relu_in_place(output.data, &out_frame, &region, op.zero)
                            })
                        }
                        OpKind::Upsample { .. } => {
                            upsample_region(&input, &mut output, &region, op.zero)
                        }
                        OpKind::Concat { second, requant } => {
                            let zeros = (input_zero(graph, op), zero_of(second), op.zero);
                            let b = map(second);
                            concat_region(&input, &b, requant, zeros, &mut output, &region)
                        }
                        OpKind::Add {
                            second,
                            requant,
                            relu,
                        } => {
                            let zeros = (input_zero(graph, op), zero_of(second), op.zero);
                            let b = map(second);
                            add_region(&input, &b, requant, zeros, relu, &mut output, &region)
                        }
                    };
                    slots[op.slot] = dst;
                    done?;
                    if i == graph.features() {
                        // Keep the fusion region Q_k of F_k before later ops reuse its buffer.
                        let q = Rect { x: rx.q, y: ry.q };
                        frames[k] = Frame::of(&q, c);
                        feature_maps[k] = (out_w, out_h);
                        let src = slots.get(op.slot).ok_or(Error::KernelShape)?;
                        copy_region(src, &out_frame, feats[k], &frames[k], &q)?;
                    }
                }
                if let Some(h) = graph.head().filter(|_| geo.runs(Net::Attention, k)) {
                    let table = table.as_ref().ok_or(Error::KernelShape)?;
                    let logits = MapRef {
                        data: slots.get(graph.ops()[h].slot).map_or(&[][..], |s| &s[..]),
                        frame: frame_of(h),
                        width: rx.maps[h],
                        height: ry.maps[h],
                    };
                    let z = graph.ops()[h].zero;
                    softmax_tile(&logits, z, &tile, width, height, table, att)?;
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
                    level_w: feature_maps[k].0,
                    level_h: feature_maps[k].1,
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
            if model.normalize() {
                for px in desc[..n].chunks_exact_mut(geo.descriptor_channels) {
                    normalize_descriptor(px);
                }
            }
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
