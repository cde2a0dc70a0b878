//! The driver: tile by tile and scale by scale, the pyramid region, then the op graph walked
//! forwards ([`crate::graph`]: the feature net, and at factor 1 the attention net sharing F_1
//! and its softmax head), then fusion; the tile goes to the caller's sink.
//!
//! Two schedules ([`crate::Schedule`]) share the op dispatch and the fusion: independent tiles in
//! shared slot buffers, or streamed strips of column bands where every op's new rows go into its
//! own ring buffer and the rows earlier strips computed are reused.

use crate::attention::softmax_tile;
use crate::conv::{relu_in_place, ConvKernel, PreparedLayer};
use crate::error::{Error, ExtractError};
use crate::format::NormRounding;
use crate::format::{Model, Variant};
use crate::fuse::{FuseInput, ScaleFeatures};
use crate::graph::{Graph, Input, Net, Op, OpKind, MAX_OPS, MAX_SLOTS};
use crate::image::ImageView;
use crate::map::{Frame, Interval, MapMut, MapRef, Rect};
use crate::numerics::MAX_SCALES;
use crate::ops::{add_region, concat_region_with, RequantTables};
use crate::plan::stream_reads;
use crate::plan::{AxisRegions, ExtractConfig, Plan, StreamDone, StreamStep};
use crate::prepare::Prepared;
use crate::pyramid::InputTables;

mod lanes;
mod sink;
mod work;
use lanes::{Fuse, Normalize, Upsample};
use sink::FullBuffer;
pub use sink::{DescriptorSink, DescriptorTile, ExtractObserver, Stage};
use work::{run_schedule, ConvWork, Working};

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
        crate::arch::copy_bytes(to, from);
    }
    Ok(())
}

/// Computes the descriptor map of `image` with `model`, tile by tile, and hands each tile to
/// `sink` (row-major tile order; band by band for [`crate::Schedule::Rows`]). Integer-only (NUMERICS.md); the output is bit-identical for
/// every tile size. `scratch` must hold at least [`crate::scratch_len`] bytes for the same
/// model, image size and configuration; the extra is unused. Nothing is allocated.
///
/// Stack: at most 49 KiB of thread stack on x86-64 with the AVX2 kernel, 41 KiB with the
/// others, 62 KiB with the Cortex-M kernel [`ConvKernel::Pairs`] chosen on a host (release
/// builds; docs/RELIABILITY.md, "Bounded stack"). It packs each layer's form for the vector
/// kernels into [`crate::packing_len`] bytes of `scratch`, not on the stack.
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
fn extract_with<S: DescriptorSink>(
    model: &Model<'_>,
    prepared: Option<&Prepared<'_, '_>>,
    image: &ImageView<'_>,
    config: &ExtractConfig,
    scratch: &mut [i8],
    sink: &mut S,
) -> Result<(), ExtractError<S::Error>> {
    check_input(model, image)?;
    // The plan used where it was made, not moved out of the result: one copy of it (6.5 KiB
    // on x86-64) in this frame, not two.
    let planned = Plan::new(model, image.width(), image.height(), config);
    let plan = match &planned {
        Ok(plan) => plan,
        Err(e) => return Err(ExtractError::Engine(*e)),
    };
    let kernel = match prepared {
        Some(p) => p.kernel(),
        None => config.kernel.unwrap_or_else(ConvKernel::detect),
    };
    run_planned(model, prepared, kernel, plan, image, scratch, sink, None)
}

/// [`Error::InputMismatch`] unless `image`'s pixel format is the model's input kind.
fn check_input(model: &Model<'_>, image: &ImageView<'_>) -> Result<(), Error> {
    if image.format().matches(model.input()) {
        Ok(())
    } else {
        Err(Error::InputMismatch {
            model_channels: model.input().channels(),
            image_channels: image.format().channels(),
        })
    }
}

/// The run of `plan` (made for `model` and `image`'s size, and `image` of the model's input
/// kind: the callers check) with `kernel`.
#[allow(clippy::too_many_arguments)]
fn run_planned<S: DescriptorSink>(
    model: &Model<'_>,
    prepared: Option<&Prepared<'_, '_>>,
    kernel: ConvKernel,
    plan: &Plan,
    image: &ImageView<'_>,
    scratch: &mut [i8],
    sink: &mut S,
    observer: Option<&dyn ExtractObserver>,
) -> Result<(), ExtractError<S::Error>> {
    // An unprepared run packs each layer's form for the vector kernels into its scratch, past
    // the plan's (crate::packing_len: off the stack).
    let packing = match prepared {
        Some(_) => 0,
        None => crate::prepare::packing_len(model, kernel),
    };
    let needed = plan.scratch_len() + packing;
    if scratch.len() < needed {
        return Err(Error::ScratchTooSmall {
            needed,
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
    let mut streams: [&mut [i8]; MAX_SCALES] = Default::default();
    for (ring, &n) in streams.iter_mut().zip(lay.streams.iter()) {
        *ring = take(&mut rest, n)?;
    }
    let mut feats: [&mut [i8]; MAX_SCALES] = Default::default();
    for (k, f) in feats.iter_mut().enumerate() {
        *f = take(&mut rest, lay.features[k])?;
    }
    let att = take(&mut rest, lay.attention)?;
    let desc = take(&mut rest, lay.descriptors)?;
    let pack = crate::conv::words_in(take(&mut rest, packing)?);
    let run = Run {
        model,
        graph: model.graph(),
        prepared,
        kernel,
        plan,
        image,
        input: InputTables::for_model(model, image),
        observer,
    };
    let mut out = Outputs {
        feats,
        att,
        desc,
        frames: [Frame::of(&Rect::default(), plan.geometry.channels); MAX_SCALES],
        feature_maps: [(0, 0); MAX_SCALES],
        feature_rings: [None; MAX_SCALES],
    };
    // Where `Pairs` is the kernel that runs (no vector kernels: Cortex-M), its working arrays
    // in this frame and the schedule inlined, so that fat LTO folds both into the caller's
    // frame: in a frame or closure of their own they cost the M7 7 to 39 KB more stack.
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        let mut buffers = crate::conv::ConvBuffers::new();
        let mut work = Working {
            conv: ConvWork::Pairs(&mut buffers),
            tables: RequantTables::new(),
            pack,
        };
        run_schedule(
            &run,
            pyr,
            &mut slots,
            &mut streams,
            &mut out,
            &mut work,
            sink,
        )
    }
    // On the hosts the Cortex-M kernel's working arrays (31 KiB) only where it runs: in a
    // frame of their own, so that no other kernel's run holds them on its stack.
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    {
        let go = |conv: ConvWork<'_>| {
            let mut work = Working {
                conv,
                tables: RequantTables::new(),
                pack,
            };
            run_schedule(
                &run,
                pyr,
                &mut slots,
                &mut streams,
                &mut out,
                &mut work,
                sink,
            )
        };
        if kernel == ConvKernel::Pairs {
            work::with_conv_buffers(go)
        } else {
            work::with_spare(go)
        }
    }
}

/// What every step of a run shares.
struct Run<'r, 'm> {
    model: &'r Model<'m>,
    graph: &'r Graph,
    prepared: Option<&'r Prepared<'r, 'r>>,
    kernel: ConvKernel,
    plan: &'r Plan,
    image: &'r ImageView<'r>,
    /// NUMERICS.md §13's tables for `image`, measured once per call (models with §13).
    input: Option<InputTables>,
    /// Told where each stage begins and ends ([`extract_observed`]); `None` for every other
    /// entry point, where it costs one branch per stage.
    observer: Option<&'r dyn ExtractObserver>,
}

/// Per-tile results every scale adds to, and the buffers fusion writes.
struct Outputs<'s> {
    feats: [&'s mut [i8]; MAX_SCALES],
    att: &'s mut [i8],
    desc: &'s mut [i8],
    /// Where `feats[k]` holds F_k (the fusion region Q_k) — or, streamed, F_k's ring.
    frames: [Frame; MAX_SCALES],
    /// Streamed: the bytes of scale `k`'s rings that are F_k's ring, which the fusion reads in
    /// place (its windows keep the rows the fusion reads, so a copy of them held them twice:
    /// 12,800 bytes for the MCU model at 160×120); `None` when `feats[k]` holds F_k.
    feature_rings: [Option<(usize, usize)>; MAX_SCALES],
    /// F_k's map size.
    feature_maps: [(usize, usize); MAX_SCALES],
}

/// The tensors an op reads: `input` and, for concat, add and a residual conv, `second`;
/// `in_place`: the op's output already holds the tensor it consumes (the tiled schedule's
/// shared slots), which is then not copied there first.
struct Operands<'s, 'b> {
    input: &'s MapRef<'b>,
    second: Option<&'s MapRef<'b>>,
    in_place: bool,
}

impl Run<'_, '_> {
    /// `f`, between the observer's `begin` and `end` of `stage` when there is one.
    #[inline(always)]
    fn observed<T>(&self, stage: Stage, f: impl FnOnce() -> T) -> T {
        match self.observer {
            None => f(),
            Some(o) => {
                o.begin(stage);
                let r = f();
                o.end(stage);
                r
            }
        }
    }

    /// Op `op` over `region` into `output` from `operands`. Unless it runs in place, the
    /// tensor it consumes is copied into `output`'s `region` first.
    fn op(
        &self,
        op: &Op,
        operands: Operands<'_, '_>,
        output: &mut MapMut<'_>,
        region: &Rect,
        work: &mut Working<'_>,
    ) -> Result<(), Error> {
        let Operands {
            input,
            second,
            in_place,
        } = operands;
        let zero_of = |j: usize| self.graph.ops().get(j).map_or(0, |o| o.zero);
        let second_zero = op.second().map_or(0, zero_of);
        let copy_in = |from: &MapRef<'_>, output: &mut MapMut<'_>| {
            copy_region(from.data, &from.frame, output.data, &output.frame, region)
        };
        match op.kind {
            OpKind::Conv { layer, stride, .. } => {
                if let (false, Some(r)) = (in_place, second) {
                    copy_in(r, output)?;
                }
                let prepared = self
                    .prepared
                    .map_or(PreparedLayer::NONE, |p| p.layer(layer));
                let layer = self.model.layer(layer).ok_or(Error::KernelShape)?;
                work.conv(self.kernel, &layer, stride, prepared, input, output, region)
            }
            OpKind::Relu => {
                if !in_place {
                    copy_in(input, output)?;
                }
                relu_in_place(output.data, &output.frame, region, op.zero)
            }
            OpKind::Upsample { .. } => self.kernel.lanes(Upsample {
                input,
                output,
                region,
                columns: work.spare(),
            }),
            OpKind::Concat { requant, .. } => {
                let b = second.ok_or(Error::KernelShape)?;
                let zeros = (input_zero(self.graph, op), second_zero, op.zero);
                concat_region_with(input, b, requant, zeros, output, region, &mut work.tables)
            }
            OpKind::Add { requant, relu, .. } => {
                let b = second.ok_or(Error::KernelShape)?;
                let zeros = (input_zero(self.graph, op), second_zero, op.zero);
                add_region(input, b, requant, zeros, relu, output, region)
            }
        }
    }

    /// Scale `k` of a tile (the tiled schedule): the pyramid region, every op of the graph
    /// on its region in the shared slots, F_k's fusion region kept, the softmax.
    fn tile_scale(
        &self,
        k: usize,
        tile: &Rect,
        pyr: &mut [i8],
        slots: &mut [&mut [i8]; MAX_SLOTS],
        out: &mut Outputs<'_>,
        work: &mut Working<'_>,
    ) -> Result<(), Error> {
        let (graph, geo) = (self.graph, &self.plan.geometry);
        let (rx, ry) = self.plan.regions(graph, k, tile);
        let (lw, lh) = (rx.level, ry.level);
        let p_frame = Frame::of(
            &Rect {
                x: rx.pyramid,
                y: ry.pyramid,
            },
            geo.in_channels,
        );
        self.observed(Stage::Pyramid { scale: k }, || {
            crate::pyramid::pyramid_region(self.image, self.input.as_ref(), lw, lh, &p_frame, pyr)
        })?;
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
            let slot_of = |j: usize| graph.ops().get(j).map(|o| o.slot);
            let in_place = match (op.kind, op.input) {
                (OpKind::Relu, Input::Op(j)) => slot_of(j) == Some(op.slot),
                (OpKind::Conv { .. }, _) => op.second().map(slot_of) == Some(Some(op.slot)),
                _ => false,
            };
            // This op's buffer is taken out of the slot array while the op runs, so its
            // inputs can be borrowed from the others.
            let dst = core::mem::take(slots.get_mut(op.slot).ok_or(Error::KernelShape)?);
            let map = |j: usize| {
                let data = slot_of(j)
                    .and_then(|s| slots.get(s))
                    .map_or(&[][..], |s| &s[..]);
                op_map(data, frame_of(j), &rx, &ry, j)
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
            let second = op.second().filter(|_| !in_place);
            let second = second.map(map);
            let mut output = op_map_mut(&mut *dst, frame_of(i), &rx, &ry, i);
            let operands = Operands {
                input: &input,
                second: second.as_ref(),
                in_place,
            };
            let done = self.observed(Stage::Op { op: i, scale: k }, || {
                self.op(op, operands, &mut output, &region, work)
            });
            slots[op.slot] = dst;
            done?;
            if i == graph.features() {
                // Keep the fusion region Q_k of F_k before later ops reuse its buffer.
                let src = slots.get(op.slot).ok_or(Error::KernelShape)?;
                self.keep_features(k, src, &frame_of(i), &rx, &ry, out)?;
            }
        }
        if let Some(h) = graph.head().filter(|_| geo.runs(Net::Attention, k)) {
            let data = slots.get(graph.ops()[h].slot).map_or(&[][..], |s| &s[..]);
            let logits = op_map(data, frame_of(h), &rx, &ry, h);
            self.observed(Stage::Softmax { scale: k }, || {
                self.softmax(&logits, tile, out)
            })?;
        }
        Ok(())
    }

    /// Scale `k` of one strip of a streamed band ([`crate::Schedule::Rows`]): wave by wave
    /// ([`crate::plan::Geometry::stream_strip`]), the new rows of every op into their rings in
    /// `rings` (first the level's: one window per op that reads the level, refilled from the
    /// image as that op advances; then one ring per op); then F_k's fusion region kept, the
    /// softmax.
    fn strip_scale(
        &self,
        k: usize,
        tile: &Rect,
        done: &mut StreamDone,
        rings: &mut [i8],
        out: &mut Outputs<'_>,
        work: &mut Working<'_>,
    ) -> Result<(), Error> {
        let (graph, geo, sizes) = (self.graph, &self.plan.geometry, &self.plan.rings);
        let (rx, ry) = self.plan.regions(graph, k, tile);
        let (level, ops_rings) = rings
            .split_at_mut_checked(sizes.level_bytes[k])
            .ok_or(Error::KernelShape)?;
        let cin = geo.in_channels;
        let ring_of = |i: usize, step: &StreamStep| {
            let op = &graph.ops()[i];
            Frame::ring(
                rx.ops[i],
                step.resident[i].start,
                sizes.rows(k, i),
                op.channels,
            )
        };
        let mut offset = [0usize; MAX_OPS];
        let mut at = 0usize;
        for (i, o) in offset.iter_mut().enumerate() {
            *o = at;
            at = at
                .checked_add(sizes.bytes(k, i))
                .ok_or(Error::KernelShape)?;
        }
        // Each reader of the level keeps its own window of it (`level_windows` rows, one after
        // the other), refilled from the image as it advances (plan/stream.rs says why).
        let row_len = rx.pyramid.len() * cin;
        let mut level_at = [0usize; MAX_OPS];
        let mut at = 0usize;
        for (i, o) in level_at.iter_mut().enumerate() {
            *o = at;
            let bytes = sizes.level_window(k, i).checked_mul(row_len);
            at = bytes
                .and_then(|b| at.checked_add(b))
                .ok_or(Error::KernelShape)?;
        }
        let mut level_end = done.level_end;
        let wave = |step: &StreamStep| -> Result<(), Error> {
            for (i, op) in graph.ops().iter().enumerate() {
                let new = step.new[i];
                if !geo.runs(op.net, k) || new.is_empty() {
                    continue;
                }
                let region = Rect {
                    x: rx.ops[i],
                    y: new,
                };
                // Inputs come before the op in the graph's order, so they lie in `before`.
                let (before, rest) = ops_rings
                    .split_at_mut_checked(offset[i])
                    .ok_or(Error::KernelShape)?;
                let dst = rest
                    .get_mut(..sizes.bytes(k, i))
                    .ok_or(Error::KernelShape)?;
                let map = |j: usize| {
                    let data = before
                        .get(offset[j]..offset[j] + sizes.bytes(k, j))
                        .unwrap_or(&[]);
                    op_map(data, ring_of(j, step), &rx, &ry, j)
                };
                let input = match op.input {
                    Input::Op(j) => map(j),
                    Input::Level => {
                        let rows = sizes.level_window(k, i);
                        let window = level
                            .get_mut(level_at[i]..level_at[i] + rows * row_len)
                            .ok_or(Error::KernelShape)?;
                        // The rows this op's new rows read; the ones before `level_end` are
                        // still in the window (rows advance, and a window holds all one row
                        // reads).
                        let needed = stream_reads(&ry, op, i, new.start);
                        let needed = Interval {
                            start: needed.start,
                            end: stream_reads(&ry, op, i, new.end - 1).end,
                        };
                        let frame = Frame::ring(rx.pyramid, needed.start, rows, cin);
                        let first = needed.start.max(level_end.get(i));
                        let fill = || -> Result<(), Error> {
                            for y in first..needed.end {
                                let row = Rect {
                                    x: rx.pyramid,
                                    y: Interval {
                                        start: y,
                                        end: y + 1,
                                    },
                                };
                                let at = frame.index(rx.pyramid.start, y);
                                let dst =
                                    window.get_mut(at..at + row_len).ok_or(Error::KernelShape)?;
                                crate::pyramid::pyramid_region(
                                    self.image,
                                    self.input.as_ref(),
                                    rx.level,
                                    ry.level,
                                    &Frame::of(&row, cin),
                                    dst,
                                )?;
                            }
                            Ok(())
                        };
                        if first < needed.end {
                            self.observed(Stage::Pyramid { scale: k }, fill)?;
                        }
                        level_end.set(i, level_end.get(i).max(needed.end));
                        MapRef {
                            data: &*window,
                            frame,
                            width: rx.level,
                            height: ry.level,
                        }
                    }
                };
                let second = op.second().map(map);
                let mut output = op_map_mut(dst, ring_of(i, step), &rx, &ry, i);
                let operands = Operands {
                    input: &input,
                    second: second.as_ref(),
                    in_place: false,
                };
                self.observed(Stage::Op { op: i, scale: k }, || {
                    self.op(op, operands, &mut output, &region, work)
                })?;
            }
            Ok(())
        };
        let mut last = StreamStep::NONE;
        geo.stream_strip(graph, k, &ry, done, &mut last, wave)?;
        done.level_end = level_end;
        let ring_of = |i: usize| ring_of(i, &last);
        let view = |i: usize| {
            ops_rings
                .get(offset[i]..offset[i] + sizes.bytes(k, i))
                .unwrap_or(&[])
        };
        let f = graph.features();
        let at = sizes.level_bytes[k] + offset[f];
        out.feature_rings[k] = Some((at, at + sizes.bytes(k, f)));
        out.frames[k] = ring_of(f);
        out.feature_maps[k] = (rx.maps[f], ry.maps[f]);
        if let Some(h) = graph.head().filter(|_| geo.runs(Net::Attention, k)) {
            let logits = op_map(view(h), ring_of(h), &rx, &ry, h);
            self.observed(Stage::Softmax { scale: k }, || {
                self.softmax(&logits, tile, out)
            })?;
        }
        Ok(())
    }

    /// Copies F_k's fusion region Q_k (NUMERICS.md §5) from its buffer `src` (`frame`).
    fn keep_features(
        &self,
        k: usize,
        src: &[i8],
        frame: &Frame,
        rx: &AxisRegions,
        ry: &AxisRegions,
        out: &mut Outputs<'_>,
    ) -> Result<(), Error> {
        let f = self.graph.features();
        let q = Rect { x: rx.q, y: ry.q };
        out.frames[k] = Frame::of(&q, self.plan.geometry.channels);
        out.feature_maps[k] = (rx.maps[f], ry.maps[f]);
        copy_region(src, frame, out.feats[k], &out.frames[k], &q)
    }

    fn softmax(
        &self,
        logits: &MapRef<'_>,
        tile: &Rect,
        out: &mut Outputs<'_>,
    ) -> Result<(), Error> {
        let table = self.model.softmax_table();
        let table = table.as_ref().ok_or(Error::KernelShape)?;
        let (w, hgt) = (self.image.width(), self.image.height());
        softmax_tile(logits, tile, w, hgt, table, out.att)
    }

    /// Fusion of the scales (NUMERICS.md §7), §12's normalisation, and the tile to the sink.
    /// `rings`: the streamed schedule's rings of each scale, where `out.feature_rings` places
    /// F_k (empty for tiles).
    fn finish<S: DescriptorSink>(
        &self,
        tile: &Rect,
        out: &mut Outputs<'_>,
        rings: &[&mut [i8]],
        sink: &mut S,
    ) -> Result<(), ExtractError<S::Error>> {
        let geo = &self.plan.geometry;
        let mut scales = [ScaleFeatures {
            data: &[],
            frame: out.frames[0],
            level_w: 0,
            level_h: 0,
        }; MAX_SCALES];
        for k in 0..geo.scales {
            let data = match out.feature_rings[k] {
                Some((a, b)) => rings
                    .get(k)
                    .and_then(|r| r.get(a..b))
                    .ok_or(Error::KernelShape)?,
                None => &out.feats[k][..],
            };
            scales[k] = ScaleFeatures {
                data,
                frame: out.frames[k],
                level_w: out.feature_maps[k].0,
                level_h: out.feature_maps[k].1,
            };
        }
        let variant = self.model.variant();
        let (width, height) = (self.image.width(), self.image.height());
        let input = FuseInput {
            variant,
            scales: &scales[..geo.scales],
            channels: geo.channels,
            fusion: self.model.fusion(),
            attention: out.att,
            width,
            height,
        };
        let fuse = Fuse {
            input: &input,
            tile,
            out: &mut *out.desc,
        };
        self.observed(Stage::Fuse, || self.kernel.lanes(fuse))?;
        let n = tile.area() * geo.descriptor_channels;
        if self.model.normalize() {
            let exact = self.model.norm_rounding() == NormRounding::NormExact;
            let normalize = Normalize {
                descriptors: &mut out.desc[..n],
                channels: geo.descriptor_channels,
                exact,
            };
            self.observed(Stage::Normalize, || self.kernel.lanes(normalize));
        }
        let result = DescriptorTile {
            x: tile.x.start,
            y: tile.y.start,
            width: tile.x.len(),
            height: tile.y.len(),
            channels: geo.descriptor_channels,
            descriptors: &out.desc[..n],
            scales: geo.scales,
            attention: (self.plan.attention_output() && variant == Variant::Attention)
                .then(|| &out.att[..tile.area() * 2 * geo.scales]),
        };
        sink.write_tile(&result).map_err(ExtractError::Sink)
    }
}

/// Op `j`'s map at one scale of a tile or strip (its size from the axis regions), stored in
/// `data` as `frame`: how both schedules hand buffers to [`Run::op`].
fn op_map<'d>(
    data: &'d [i8],
    frame: Frame,
    rx: &AxisRegions,
    ry: &AxisRegions,
    j: usize,
) -> MapRef<'d> {
    MapRef {
        data,
        frame,
        width: rx.maps[j],
        height: ry.maps[j],
    }
}

/// [`op_map`], writable.
fn op_map_mut<'d>(
    data: &'d mut [i8],
    frame: Frame,
    rx: &AxisRegions,
    ry: &AxisRegions,
    j: usize,
) -> MapMut<'d> {
    MapMut {
        data,
        frame,
        width: rx.maps[j],
        height: ry.maps[j],
    }
}

/// Convenience over [`extract()`]: fills `descriptors` (`H·W·channels`, row-major HWC, the layout
/// of the `.npy` output) and, if given, `attention` (`H·W·K` Q15 weights; attention models only).
///
/// Stack: as [`extract()`]'s (49 KiB at most on x86-64, 62 KiB with [`ConvKernel::Pairs`]).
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

/// [`crate::extract()`] with the kernel and layer forms of `prepared` (the `kernel` field of
/// `config` is ignored): the same bytes, without re-preparing layers per tile.
///
/// Stack: at most 50 KiB on x86-64 (AVX2; 42 KiB with the other kernels, 63 KiB with
/// [`ConvKernel::Pairs`] on a host), the plan it makes (2.4 KiB) included
/// (docs/RELIABILITY.md, "Bounded stack").
///
/// # Errors
/// As [`crate::extract()`].
pub fn extract_prepared<S: DescriptorSink>(
    prepared: &Prepared<'_, '_>,
    image: &ImageView<'_>,
    config: &ExtractConfig,
    scratch: &mut [i8],
    sink: &mut S,
) -> Result<(), ExtractError<S::Error>> {
    extract_with(
        prepared.model(),
        Some(prepared),
        image,
        config,
        scratch,
        sink,
    )
}

/// [`extract_prepared`] on a plan made once ([`Plan::new`] for the model, the image size and
/// the configuration): the same bytes, without planning per call. Planning walks every strip
/// of the schedule to size the rings: for the MCU model streamed at 160×120 it is about 2 % of
/// an extraction on the Cortex-M7 (`plan_instructions` of `tests/firmware/run.sh`), spent once
/// instead of per frame.
///
/// Stack: at most 47 KiB on x86-64 (AVX2; 39 KiB with the other kernels, 60 KiB with
/// [`ConvKernel::Pairs`] on a host); on Cortex-M the whole firmware around it, 54 724 bytes
/// on the M7 (`tests/firmware/RESULTS.md`; docs/RELIABILITY.md, "Bounded stack").
///
/// # Errors
/// [`Error::PlanMismatch`] if `plan` was made for another model or image size
/// ([`Plan::is_for`]); otherwise as [`crate::extract()`] (its planning errors were `plan`'s to
/// return).
pub fn extract_planned<S: DescriptorSink>(
    prepared: &Prepared<'_, '_>,
    plan: &Plan,
    image: &ImageView<'_>,
    scratch: &mut [i8],
    sink: &mut S,
) -> Result<(), ExtractError<S::Error>> {
    run_on_plan(prepared, plan, image, scratch, sink, None)
}

/// [`extract_planned`], telling `observer` where each [`Stage`] begins and ends: the same
/// bytes, for a profiler that times ops from outside the engine (the tools crate's
/// `op_profile` example). The other entry points run without an observer.
///
/// Stack: as [`extract_planned`]'s (47 KiB at most on x86-64, without the observer's own).
///
/// # Errors
/// As [`extract_planned`].
pub fn extract_observed<S: DescriptorSink>(
    prepared: &Prepared<'_, '_>,
    plan: &Plan,
    image: &ImageView<'_>,
    scratch: &mut [i8],
    sink: &mut S,
    observer: &dyn ExtractObserver,
) -> Result<(), ExtractError<S::Error>> {
    run_on_plan(prepared, plan, image, scratch, sink, Some(observer))
}

/// The plan-made-once entry points' shared body: the plan must be this model's and size's.
fn run_on_plan<S: DescriptorSink>(
    prepared: &Prepared<'_, '_>,
    plan: &Plan,
    image: &ImageView<'_>,
    scratch: &mut [i8],
    sink: &mut S,
    observer: Option<&dyn ExtractObserver>,
) -> Result<(), ExtractError<S::Error>> {
    let model = prepared.model();
    if !plan.is_for(model, image.width(), image.height()) {
        return Err(Error::PlanMismatch.into());
    }
    check_input(model, image)?;
    run_planned(
        model,
        Some(prepared),
        prepared.kernel(),
        plan,
        image,
        scratch,
        sink,
        observer,
    )
}
