//! Tiling plan (NUMERICS.md §9): which region of every op's map each output tile depends on,
//! how much scratch a run needs, and what the halo recomputation costs in MACs.
//!
//! The output (original resolution) is cut into tiles, row-major. For a tile and a scale, the
//! regions are found by walking the op graph ([`crate::graph`]) backwards: the bilinear taps of
//! the up-sampling (§5) give the feature region `Q`, the attention head needs the tile itself,
//! and every op needs what its consumers read — a 3×3 conv's output region grown by one pixel
//! from its input, a residual's region as is; the pyramid taps (§3) are computed per pixel from
//! the original image. Every region is clipped to its own map, where the map's zero padding
//! takes over, so every value computed equals the whole-image value.
//!
//! The regions of a tile are a product of an x interval and a y interval, each depending only
//! on the tile's column (resp. row) range. The plan therefore walks the two axes separately:
//! the largest region is (largest width) × (largest height) and the MAC sum over all tiles is
//! (Σ widths) × (Σ heights) per op — exact, and cheap even for 1×1 tiles.

use crate::conv::ConvKernel;
use crate::error::Error;
use crate::format::{Model, Variant};
use crate::graph::{Graph, Input, Net, Op, OpKind, MAX_OPS, MAX_SLOTS};
use crate::image::MAX_DIMENSION;
use crate::numerics::{resample_tap, MAX_SCALES};

mod stream;

use stream::stream_summary;
pub(crate) use stream::{reads as stream_reads, StreamDone, StreamStep};

pub use crate::map::{Interval, Rect};

/// In what order the output is computed, and what is kept between steps.
///
/// What each costs (the shipped models; `Plan::macs` and `scratch_len`, and one thread's time
/// on the host, BENCHMARKS.md): full-width [`Schedule::Rows`] bands compute every value once
/// (×1.00 of the model's MACs) in scratch that grows with the image width only (MCU model at
/// 320×240: 578,800 bytes); [`Schedule::Tiles`] of bounded size keep scratch independent of
/// the image and recompute halos (32×32 tiles: ×7.9 of the MCU model's MACs and about 10×
/// its time, ×1.7 for x4); one tile over the whole image recomputes nothing in the most
/// scratch (11 MB for the MCU model at 320×240).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Schedule {
    /// Independent tiles, row-major (NUMERICS.md §9): each recomputes its halo in both
    /// directions, and ops whose lives do not overlap share activation buffers.
    Tiles,
    /// Column bands `tile_width` wide, each streamed top to bottom `tile_height` rows at a
    /// time: every op of every scale keeps a rolling window of its rows in a ring buffer
    /// ([`crate::conv::Frame::ring`]), so within a band no row is computed twice; only the
    /// horizontal halo between bands is recomputed. Tiles reach the sink band by band. The
    /// default ([`ExtractConfig::default`]: full-width bands, one row at a time).
    #[default]
    Rows,
}

/// Tiling and output options of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExtractConfig {
    /// Tile width in output pixels (clamped to the image width); the band width of
    /// [`Schedule::Rows`].
    pub tile_width: usize,
    /// Tile height in output pixels (clamped to the image height); the strip height of
    /// [`Schedule::Rows`].
    pub tile_height: usize,
    /// Tiles, or streamed rows.
    pub schedule: Schedule,
    /// Which part of the run to compute, `(index, count)`: the tile rows (for
    /// [`Schedule::Rows`], the bands) are cut into `count` near-equal consecutive runs and
    /// only run `index` is computed — for threads, each running one part with its own scratch.
    /// `(0, 1)` is the whole image. Every part of the same run has the same scratch size.
    pub part: (usize, usize),
    /// Deliver the per-pixel attention weights with each tile (attention models only).
    pub attention: bool,
    /// The conv kernel to use; `None` takes [`ConvKernel::detect`]'s choice, detected once per
    /// run. Every kernel gives the same bytes; forcing one is for tests and benchmarks.
    pub kernel: Option<ConvKernel>,
}

impl Default for ExtractConfig {
    /// The cheapest exact schedule for every model: full-width bands streamed one row at a
    /// time ([`ExtractConfig::streamed`]`(MAX_DIMENSION, 1)`), which compute every value once
    /// (×1.00 of the model's MACs, [`Plan::macs`]), no attention output. Scratch
    /// ([`scratch_len`]) grows with the image width (not its height): a caller who needs it
    /// bounded whatever the image asks for tiles ([`ExtractConfig::new`]), which recompute
    /// their halos (32×32 tiles, the default before: ×7.9 of the MCU model's MACs, ×1.7 of
    /// x4's; the tables in the crate docs and the README). One band, so
    /// [`ExtractConfig::with_part`] gives every row to part 0: threads need narrower bands or
    /// tiles.
    fn default() -> Self {
        ExtractConfig::streamed(MAX_DIMENSION, 1)
    }
}

impl ExtractConfig {
    /// Tiles of `tile_width × tile_height`, no attention output: scratch bounded by the tile
    /// size whatever the image, halos recomputed (see [`Schedule`]).
    pub fn new(tile_width: usize, tile_height: usize) -> Self {
        ExtractConfig {
            tile_width,
            tile_height,
            schedule: Schedule::Tiles,
            part: (0, 1),
            attention: false,
            kernel: None,
        }
    }
    /// The same configuration computing only part `index` of `count` (see
    /// [`ExtractConfig::part`]).
    pub fn with_part(self, index: usize, count: usize) -> Self {
        ExtractConfig {
            part: (index, count),
            ..self
        }
    }
    /// [`Schedule::Rows`]: bands `band_width` wide (clamped to the image), streamed
    /// `strip_height` rows at a time. Full-width bands recompute nothing.
    pub fn streamed(band_width: usize, strip_height: usize) -> Self {
        ExtractConfig {
            schedule: Schedule::Rows,
            ..Self::new(band_width, strip_height)
        }
    }
    /// One tile covering the whole image: no halo recomputation, the most scratch.
    pub fn untiled() -> Self {
        Self::new(MAX_DIMENSION, MAX_DIMENSION)
    }
    /// The same configuration with attention output on or off.
    pub fn with_attention(self, attention: bool) -> Self {
        ExtractConfig { attention, ..self }
    }
    /// The same configuration with the conv kernel forced (`None`: detected at run time).
    pub fn with_kernel(self, kernel: Option<ConvKernel>) -> Self {
        ExtractConfig { kernel, ..self }
    }
}

/// The intervals of one tile on one axis at one scale, found by walking the graph backwards.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct AxisRegions {
    /// Level length on this axis.
    pub level: usize,
    /// Length of every op's output map on this axis.
    pub maps: [usize; MAX_OPS],
    /// Feature interval the fusion reads (up-sampling taps, §5).
    pub q: Interval,
    /// Interval of every op's output map the tile needs (empty for ops that do not run at
    /// this scale).
    pub ops: [Interval; MAX_OPS],
    /// Pyramid image interval.
    pub pyramid: Interval,
}

impl AxisRegions {
    /// The interval op `i` writes to: its own need, or for an op that works in place, the
    /// interval of the tensor it overwrites (which contains its need).
    pub fn frame(&self, graph: &Graph, i: usize) -> Interval {
        let mut i = i;
        loop {
            let op = graph.ops()[i];
            i = match (op.kind, op.input) {
                (
                    OpKind::Conv {
                        residual: Some(r), ..
                    },
                    _,
                ) if op.slot == graph.ops()[r].slot => r,
                (OpKind::Relu, Input::Op(j)) if op.slot == graph.ops()[j].slot => j,
                _ => return self.ops[i],
            };
        }
    }

    /// Length of op `i`'s main input map on this axis.
    pub fn input_map(&self, op: &Op) -> usize {
        match op.input {
            Input::Level => self.level,
            Input::Op(j) => self.maps[j],
        }
    }
}

/// The smallest interval holding both (an empty one holds nothing).
fn hull(a: Interval, b: Interval) -> Interval {
    match (a.is_empty(), b.is_empty()) {
        (true, _) => b,
        (_, true) => a,
        _ => Interval {
            start: a.start.min(b.start),
            end: a.end.max(b.end),
        },
    }
}

/// Input indices that the bilinear resampling (§3) of an `n_in` axis to `n_out` reads for the
/// outputs `[t0, t1)`. Taps are monotone in the output index, so the end points bound the
/// interval; a zero weight never reads its second tap (λ = 0).
fn resample_reads(t0: usize, t1: usize, n_in: usize, n_out: usize) -> Interval {
    if t1 <= t0 {
        return Interval::default();
    }
    match (
        resample_tap(t0, n_in, n_out),
        resample_tap(t1 - 1, n_in, n_out),
    ) {
        (Some(a), Some(b)) => Interval {
            start: a.i0,
            end: if b.lambda10 == 0 { b.i0 } else { b.i1 } + 1,
        },
        _ => Interval::default(),
    }
}

/// Input indices a k-tap conv of stride `t` reads for the outputs `out` (NUMERICS.md §11:
/// output `o` reads `t·o − (k−1)/2 + j`), clipped to an input of length `n_in`.
fn conv_reads(out: Interval, kernel: usize, stride: usize, n_in: usize) -> Interval {
    if out.is_empty() {
        return Interval::default();
    }
    let pad = kernel / 2;
    Interval {
        start: (stride * out.start).saturating_sub(pad),
        end: (stride * (out.end - 1) + kernel - pad).min(n_in),
    }
}

/// Model geometry the plan needs, decoded once.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geometry {
    pub scales: usize,
    pub level_w: [usize; MAX_SCALES],
    pub level_h: [usize; MAX_SCALES],
    pub unit: Option<usize>,
    pub attention: bool,
    pub channels: usize,
    pub in_channels: usize,
    pub descriptor_channels: usize,
}

impl Geometry {
    pub fn new(model: &Model<'_>, width: usize, height: usize) -> Result<Self, Error> {
        let mut level_w = [0; MAX_SCALES];
        let mut level_h = [0; MAX_SCALES];
        for (k, s) in model.scales().iter().enumerate().take(MAX_SCALES) {
            level_w[k] = s.size(width).ok_or(Error::SizeOverflow)?;
            level_h[k] = s.size(height).ok_or(Error::SizeOverflow)?;
        }
        Ok(Geometry {
            scales: model.scales().len(),
            level_w,
            level_h,
            unit: model.unit_scale(),
            attention: model.variant() == Variant::Attention,
            channels: model.channels(),
            in_channels: model.input().channels(),
            descriptor_channels: model.descriptor_channels(),
        })
    }

    /// Whether the attention net runs at scale `k` (the factor-1 level of an attention model).
    pub fn runs(&self, net: Net, k: usize) -> bool {
        net == Net::Feature || (self.attention && self.unit == Some(k))
    }

    /// Intervals of the output tile `[t0, t1)` of an axis of length `n` at scale `k` whose
    /// level has length `level`: the fusion reads F's taps, the softmax the head's, and every
    /// op needs the hull of what its consumers read — a conv's output interval mapped through
    /// its taps and stride, an upsample's through its resampling taps, anything else's as is.
    pub fn axis(
        &self,
        graph: &Graph,
        k: usize,
        n: usize,
        level: usize,
        t0: usize,
        t1: usize,
    ) -> AxisRegions {
        let ops = graph.ops();
        let mut r = AxisRegions {
            level,
            maps: [0; MAX_OPS],
            q: Interval::default(),
            ops: [Interval::default(); MAX_OPS],
            pyramid: Interval::default(),
        };
        for (i, op) in ops.iter().enumerate() {
            let input = r.input_map(op);
            r.maps[i] = match op.kind {
                OpKind::Conv { stride, .. } => input.div_ceil(stride.max(1)),
                OpKind::Upsample { to } => r.maps[to],
                _ => input,
            };
        }
        let f = graph.features();
        r.q = resample_reads(t0, t1, r.maps[f], n);
        if let Some(h) = graph.head().filter(|_| self.runs(Net::Attention, k)) {
            r.ops[h] = resample_reads(t0, t1, r.maps[h], n);
        }
        for (i, op) in ops.iter().enumerate().rev() {
            if !self.runs(op.net, k) {
                continue;
            }
            if i == f {
                r.ops[i] = hull(r.ops[i], r.q);
            }
            let out = r.ops[i];
            if out.is_empty() {
                continue;
            }
            let input = r.input_map(op);
            let read = match op.kind {
                OpKind::Conv { kernel, stride, .. } => conv_reads(out, kernel, stride, input),
                OpKind::Upsample { .. } => resample_reads(out.start, out.end, input, r.maps[i]),
                _ => out,
            };
            match op.input {
                Input::Op(j) => r.ops[j] = hull(r.ops[j], read),
                Input::Level => r.pyramid = hull(r.pyramid, read),
            }
            if let Some(b) = op.second() {
                r.ops[b] = hull(r.ops[b], out);
            }
        }
        r
    }
}

/// MACs of a run: with the tiling's halo recomputation, and without (one tile).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Macs {
    /// Multiply-accumulates the tiled run performs (3×3 taps counted as 9, also at borders).
    pub tiled: u64,
    /// Multiply-accumulates of the same run with a single tile.
    pub untiled: u64,
}

impl Macs {
    /// `tiled / untiled`: 1.0 means no recomputation.
    pub fn overhead(&self) -> f64 {
        if self.untiled == 0 {
            1.0
        } else {
            self.tiled as f64 / self.untiled as f64
        }
    }
}

/// Bytes of each scratch region; the run splits the caller's scratch in this order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScratchLayout {
    /// Pyramid image region (C_in channels).
    pub pyramid: usize,
    /// The activation buffers, one per graph slot ([`crate::graph::Op::slot`]); unused
    /// entries are 0. [`Schedule::Rows`] uses none (nor `pyramid`).
    pub activations: [usize; MAX_SLOTS],
    /// [`Schedule::Rows`]: the ring buffers of each scale — its level's (a window of the rows
    /// one row reads for each op that reads the level, remade from the image as it advances),
    /// then one per op (ops never share one: every op's rows outlive the strip).
    pub streams: [usize; MAX_SCALES],
    /// Kept feature regions `Q_k` for fusion, per scale. [`Schedule::Rows`] uses none: the
    /// fusion reads F_k in its ring, whose windows keep those rows.
    pub features: [usize; MAX_SCALES],
    /// Attention weights of a tile (2 bytes per Q15 value, K per pixel; attention models).
    pub attention: usize,
    /// Descriptor tile (descriptor channels per pixel).
    pub descriptors: usize,
}

impl ScratchLayout {
    /// Total bytes.
    pub fn total(&self) -> Option<usize> {
        let mut t = self.pyramid;
        for a in self.activations.iter().chain(&self.streams) {
            t = t.checked_add(*a)?;
        }
        for f in self.features {
            t = t.checked_add(f)?;
        }
        t.checked_add(self.attention)?.checked_add(self.descriptors)
    }
}

/// Per-axis summary of all tiles at one scale: largest intervals and sums of interval lengths
/// per op.
#[derive(Debug, Clone, Copy)]
struct AxisSummary {
    max_q: usize,
    max_pyramid: usize,
    /// Largest written interval (frame) of each op that owns its buffer.
    max_frame: [usize; MAX_OPS],
    /// Σ over tiles of each op's output interval length.
    sum_len: [u64; MAX_OPS],
    /// Streamed: rows of the level window of each op that reads the level (0 for the others
    /// and for tiles).
    level_windows: [usize; MAX_OPS],
}

impl AxisSummary {
    /// Before any tile: every interval and sum 0.
    const ZERO: AxisSummary = AxisSummary {
        max_q: 0,
        max_pyramid: 0,
        max_frame: [0; MAX_OPS],
        sum_len: [0; MAX_OPS],
        level_windows: [0; MAX_OPS],
    };
}

fn summarize(
    geo: &Geometry,
    graph: &Graph,
    k: usize,
    n: usize,
    tile: usize,
    level: usize,
    own_buffers: bool,
) -> AxisSummary {
    let mut s = AxisSummary::ZERO;
    for (t0, t1) in pieces(n, tile) {
        let r = geo.axis(graph, k, n, level, t0, t1);
        s.max_q = s.max_q.max(r.q.len());
        s.max_pyramid = s.max_pyramid.max(r.pyramid.len());
        for i in 0..graph.ops().len() {
            s.sum_len[i] += r.ops[i].len() as u64;
            if own_buffers || !graph.in_place(i) {
                s.max_frame[i] = s.max_frame[i].max(r.ops[i].len());
            }
        }
    }
    s
}

/// The pieces `[t0, t1)` an axis of length `n` is cut into, `len` at a time (the last one
/// shorter): tiles for [`summarize`], strips for the streamed summary, in the order the run
/// visits them.
fn pieces(n: usize, len: usize) -> impl Iterator<Item = (usize, usize)> {
    let len = len.max(1);
    (0..n)
        .step_by(len)
        .map(move |t0| (t0, t0.saturating_add(len).min(n)))
}

/// MACs per output pixel of op `op`: one per weight of its layer (`k²·C_in·C_out`, `9·C` for
/// depthwise); resampling, concat and add are not counted (NUMERICS.md §11).
fn op_macs(model: &Model<'_>, op: &Op) -> u64 {
    op.layer()
        .and_then(|l| model.layer_records().get(l))
        .map_or(0, |r| r.weights_len() as u64)
}

fn scale_macs(model: &Model<'_>, x: &AxisSummary, y: &AxisSummary) -> u64 {
    let mut total: u64 = 0;
    for (i, op) in model.graph().ops().iter().enumerate() {
        let area = x.sum_len[i].saturating_mul(y.sum_len[i]);
        total = total.saturating_add(area.saturating_mul(op_macs(model, op)));
    }
    total
}

/// One ring buffer of a streamed run ([`Plan::level_ring`], [`Plan::op_ring`]): the rows it
/// holds at its map's width (the band's, with its halo) and its bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RingSize {
    /// Rows held.
    pub rows: usize,
    /// Bytes (rows × width × channels).
    pub bytes: usize,
}

/// Ring buffer sizes of a streamed run ([`Schedule::Rows`]), per scale: rows and bytes of the
/// level's ring (the windows of the level's readers, one after the other: `level_windows`
/// rows each) and of every op's.
///
/// Why u16 rows and u32 bytes per op: the plan lives in the frame of every entry point that
/// plans, and in usize these tables were 6 KiB of it on 64-bit hosts (issue 41's stack bound);
/// rows are below 2¹⁶ ([`crate::image::MAX_DIMENSION`] is 16384, a level at most twice the
/// image) and [`Plan::new`] refuses a ring above 4 GiB with [`Error::SizeOverflow`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Rings {
    pub level_rows: [usize; MAX_SCALES],
    pub level_bytes: [usize; MAX_SCALES],
    level_windows: [[u16; MAX_OPS]; MAX_SCALES],
    rows: [[u16; MAX_OPS]; MAX_SCALES],
    bytes: [[u32; MAX_OPS]; MAX_SCALES],
}

impl Rings {
    const NONE: Rings = Rings {
        level_rows: [0; MAX_SCALES],
        level_bytes: [0; MAX_SCALES],
        level_windows: [[0; MAX_OPS]; MAX_SCALES],
        rows: [[0; MAX_OPS]; MAX_SCALES],
        bytes: [[0; MAX_OPS]; MAX_SCALES],
    };

    /// Rows of op `i`'s window of scale `k`'s level (0 where it does not read the level).
    pub fn level_window(&self, k: usize, i: usize) -> usize {
        self.level_windows
            .get(k)
            .and_then(|w| w.get(i))
            .map_or(0, |&r| usize::from(r))
    }

    /// Rows of op `i`'s ring at scale `k`.
    pub fn rows(&self, k: usize, i: usize) -> usize {
        self.rows
            .get(k)
            .and_then(|r| r.get(i))
            .map_or(0, |&r| usize::from(r))
    }

    /// Bytes of op `i`'s ring at scale `k`.
    pub fn bytes(&self, k: usize, i: usize) -> usize {
        self.bytes
            .get(k)
            .and_then(|b| b.get(i))
            .map_or(0, |&b| b as usize)
    }
}

/// The tiling of one run: tile grid, scratch layout and MAC counts.
#[derive(Debug, Clone)]
pub struct Plan {
    pub(crate) geometry: Geometry,
    width: usize,
    height: usize,
    tile_width: usize,
    tile_height: usize,
    attention_out: bool,
    schedule: Schedule,
    part: (usize, usize),
    pub(crate) rings: Rings,
    /// Ops of the model's graph.
    ops: usize,
    layout: ScratchLayout,
    scratch_len: usize,
    macs: Macs,
    /// The blob's length and stored CRC-32 ([`crate::Model::parse`] checked it): which model
    /// the plan is for.
    model: (usize, u32),
}

impl Plan {
    /// Plans a run of `model` on a `width × height` image.
    ///
    /// Stack: under 1 KiB above a thread's own on x86-64, release (docs/RELIABILITY.md,
    /// "Bounded stack"); [`crate::scratch_len`], which plans, the same.
    ///
    /// # Errors
    /// [`Error::InvalidImageSize`] (zero side or above [`MAX_DIMENSION`]),
    /// [`Error::InvalidTileSize`] (zero tile side), [`Error::NoAttention`] (attention output
    /// requested from a model without attention), [`Error::SizeOverflow`] (scratch size does
    /// not fit in `usize`, possible on 32-bit targets with huge tiles).
    pub fn new(
        model: &Model<'_>,
        width: usize,
        height: usize,
        config: &ExtractConfig,
    ) -> Result<Self, Error> {
        if width == 0 || height == 0 || width > MAX_DIMENSION || height > MAX_DIMENSION {
            return Err(Error::InvalidImageSize { width, height });
        }
        if config.tile_width == 0 || config.tile_height == 0 {
            return Err(Error::InvalidTileSize {
                tile_width: config.tile_width,
                tile_height: config.tile_height,
            });
        }
        let (index, count) = config.part;
        if count == 0 || index >= count {
            return Err(Error::InvalidPart { index, count });
        }
        let geometry = Geometry::new(model, width, height)?;
        if config.attention && !geometry.attention {
            return Err(Error::NoAttention);
        }
        let tile_width = config.tile_width.min(width);
        let tile_height = config.tile_height.min(height);
        let graph = model.graph();
        let ovf = Error::SizeOverflow;
        let mul = |a: usize, b: usize| a.checked_mul(b).ok_or(ovf);
        let (c, cin) = (geometry.channels, geometry.in_channels);
        let mut pyramid = 0;
        let mut activations = [0; MAX_SLOTS];
        let mut features = [0; MAX_SCALES];
        let mut macs = Macs {
            tiled: 0,
            untiled: 0,
        };
        let streamed = config.schedule == Schedule::Rows;
        let mut rings = Rings::NONE;
        for k in 0..geometry.scales {
            let (lw, lh) = (geometry.level_w[k], geometry.level_h[k]);
            let xs = summarize(&geometry, graph, k, width, tile_width, lw, streamed);
            let ys = if streamed {
                stream_summary(&geometry, graph, k, height, tile_height, lh)
            } else {
                summarize(&geometry, graph, k, height, tile_height, lh, false)
            };
            let level = mul(mul(xs.max_pyramid, ys.max_pyramid)?, cin)?;
            if streamed {
                rings.level_rows[k] = ys.max_pyramid;
                rings.level_bytes[k] = level;
                for (w, &rows) in rings.level_windows[k].iter_mut().zip(&ys.level_windows) {
                    *w = u16::try_from(rows).map_err(|_| ovf)?;
                }
            } else {
                pyramid = pyramid.max(level);
            }
            for (i, op) in graph.ops().iter().enumerate() {
                let frame = mul(mul(xs.max_frame[i], ys.max_frame[i])?, op.channels)?;
                if streamed {
                    rings.rows[k][i] = u16::try_from(ys.max_frame[i]).map_err(|_| ovf)?;
                    rings.bytes[k][i] = u32::try_from(frame).map_err(|_| ovf)?;
                } else if let Some(a) = activations.get_mut(op.slot) {
                    *a = (*a).max(frame);
                }
            }
            // Streamed, the fusion reads F_k in its ring (whose windows keep those rows).
            features[k] = if streamed {
                0
            } else {
                mul(mul(xs.max_q, ys.max_q)?, c)?
            };
            let ux = summarize(&geometry, graph, k, width, width, lw, false);
            let uy = summarize(&geometry, graph, k, height, height, lh, false);
            macs.tiled = macs.tiled.saturating_add(scale_macs(model, &xs, &ys));
            macs.untiled = macs.untiled.saturating_add(scale_macs(model, &ux, &uy));
        }
        let mut streams = [0usize; MAX_SCALES];
        for (k, total) in streams.iter_mut().enumerate() {
            let mut t = rings.level_bytes[k];
            for i in 0..MAX_OPS {
                t = t.checked_add(rings.bytes(k, i)).ok_or(ovf)?;
            }
            *total = t;
        }
        let tile_area = mul(tile_width, tile_height)?;
        let attention = if geometry.attention {
            mul(mul(tile_area, geometry.scales)?, 2)?
        } else {
            0
        };
        let descriptors = mul(tile_area, geometry.descriptor_channels)?;
        let layout = ScratchLayout {
            pyramid,
            activations,
            streams,
            features,
            attention,
            descriptors,
        };
        let scratch_len = layout.total().ok_or(ovf)?;
        Ok(Plan {
            geometry,
            width,
            height,
            tile_width,
            tile_height,
            attention_out: config.attention,
            schedule: config.schedule,
            part: config.part,
            rings,
            ops: graph.ops().len(),
            layout,
            scratch_len,
            macs,
            model: model_key(model),
        })
    }

    /// Whether the plan was made for `model` (the same blob bytes, by length and checksum) and
    /// an image of `width × height`: what [`crate::extract_planned`] checks before it runs.
    pub fn is_for(&self, model: &Model<'_>, width: usize, height: usize) -> bool {
        self.model == model_key(model) && (self.width, self.height) == (width, height)
    }

    /// Exact scratch bytes a prepared run on this plan uses ([`crate::extract_prepared`],
    /// [`crate::extract_planned`]); an unprepared one also packs layers into its scratch
    /// ([`crate::scratch_len`]).
    pub fn scratch_len(&self) -> usize {
        self.scratch_len
    }
    /// The scratch split.
    pub fn scratch_layout(&self) -> &ScratchLayout {
        &self.layout
    }
    /// [`Schedule::Rows`]: the ring of scale `k`'s pyramid level, all its readers' windows
    /// together (`None` for tiles or a scale the model lacks). With [`Plan::op_ring`] of every op it makes up
    /// [`ScratchLayout::streams`]`[k]`: where a streamed run's scratch goes.
    pub fn level_ring(&self, k: usize) -> Option<RingSize> {
        (self.schedule == Schedule::Rows && k < self.geometry.scales).then(|| RingSize {
            rows: self.rings.level_rows[k],
            bytes: self.rings.level_bytes[k],
        })
    }
    /// [`Schedule::Rows`]: the ring of graph op `op` ([`crate::graph::Graph::ops`]) at scale
    /// `k` (`None` for tiles, or a scale or op the model lacks; 0 bytes for an op that does not
    /// run at that scale).
    pub fn op_ring(&self, k: usize, op: usize) -> Option<RingSize> {
        (self.schedule == Schedule::Rows && k < self.geometry.scales && op < self.ops).then(|| {
            RingSize {
                rows: self.rings.rows(k, op),
                bytes: self.rings.bytes(k, op),
            }
        })
    }
    /// MAC counts, tiled and untiled (the halo-recompute figure of NUMERICS.md §9).
    pub fn macs(&self) -> Macs {
        self.macs
    }
    /// Image width.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Image height.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Effective tile width (clamped to the image).
    pub fn tile_width(&self) -> usize {
        self.tile_width
    }
    /// Effective tile height (clamped to the image).
    pub fn tile_height(&self) -> usize {
        self.tile_height
    }
    /// Tiles per row.
    pub fn tiles_x(&self) -> usize {
        self.width.div_ceil(self.tile_width)
    }
    /// Tile rows.
    pub fn tiles_y(&self) -> usize {
        self.height.div_ceil(self.tile_height)
    }
    /// Whether tiles carry attention weights.
    pub fn attention_output(&self) -> bool {
        self.attention_out
    }
    /// Tiles or streamed rows.
    pub fn schedule(&self) -> Schedule {
        self.schedule
    }
    /// The tile rows ([`Schedule::Tiles`]) or bands ([`Schedule::Rows`]) this part of the run
    /// computes ([`ExtractConfig::part`]).
    pub fn part_range(&self) -> core::ops::Range<usize> {
        let n = match self.schedule {
            Schedule::Tiles => self.tiles_y(),
            Schedule::Rows => self.tiles_x(),
        };
        let (index, count) = self.part;
        // index < count ≤ usize::MAX, n ≤ 2¹⁴: no overflow.
        (n * index / count)..(n * (index + 1) / count)
    }

    /// The output rectangle of tile `(col, row)`.
    pub(crate) fn tile_rect(&self, col: usize, row: usize) -> Rect {
        let x0 = col * self.tile_width;
        let y0 = row * self.tile_height;
        Rect {
            x: Interval {
                start: x0,
                end: (x0 + self.tile_width).min(self.width),
            },
            y: Interval {
                start: y0,
                end: (y0 + self.tile_height).min(self.height),
            },
        }
    }

    /// Regions of scale `k` for output tile `tile`: (x intervals, y intervals).
    pub(crate) fn regions(
        &self,
        graph: &Graph,
        k: usize,
        tile: &Rect,
    ) -> (AxisRegions, AxisRegions) {
        let g = &self.geometry;
        (
            g.axis(graph, k, self.width, g.level_w[k], tile.x.start, tile.x.end),
            g.axis(
                graph,
                k,
                self.height,
                g.level_h[k],
                tile.y.start,
                tile.y.end,
            ),
        )
    }
}

/// A model's blob length and its stored CRC-32 (its last 4 bytes, little-endian).
fn model_key(model: &Model<'_>) -> (usize, u32) {
    let bytes = model.bytes();
    let crc = match bytes.len().checked_sub(4).and_then(|at| bytes.get(at..)) {
        Some(&[a, b, c, d]) => u32::from_le_bytes([a, b, c, d]),
        _ => 0,
    };
    (bytes.len(), crc)
}

/// Exact scratch bytes a run of `model` on a `width × height` image with `config` needs:
/// [`Plan::scratch_len`], what the prepared entry points ([`crate::extract_prepared`],
/// [`crate::extract_planned`]) need, plus, for [`crate::extract()`] and
/// [`crate::extract_into`] (unprepared), [`crate::packing_len`] for the kernel they run
/// (`config.kernel`, else [`ConvKernel::detect`]): the largest layer form a vector kernel
/// packs per call, in scratch rather than on the stack (0 for the portable kernels, so on
/// Cortex-M; on x86-64 for the shipped models 10–46 KiB with the VNNI kernels and 33–82 KiB
/// with AVX2, docs/RELIABILITY.md "Bounded stack"). The stack bound holds only
/// with it: an unprepared run given just [`Plan::scratch_len`] bytes returns
/// [`Error::ScratchTooSmall`]. With tiles ([`ExtractConfig::new`]) it does not grow
/// with the image, only with the tile size and the model (for tiles smaller than the image);
/// streamed ([`ExtractConfig::streamed`], and so [`ExtractConfig::default`]'s full-width
/// bands) it grows with the band width, so with the image width up to the band's, and never
/// with the height.
///
/// # Errors
/// As [`Plan::new`].
pub fn scratch_len(
    model: &Model<'_>,
    width: usize,
    height: usize,
    config: &ExtractConfig,
) -> Result<usize, Error> {
    let plan = Plan::new(model, width, height, config)?;
    let kernel = config.kernel.unwrap_or_else(ConvKernel::detect);
    Ok(plan.scratch_len() + crate::prepare::packing_len(model, kernel))
}
