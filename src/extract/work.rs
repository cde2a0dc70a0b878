//! The loop over a run's tiles or strips, the working memory its ops reuse, and the conv
//! dispatch on it: the Cortex-M kernel's
//! working arrays where it runs, and the scratch an unprepared run packs each layer's form into
//! (issue 41 item 4: no host entry point's stack holds what it does not use).

use super::{DescriptorSink, Outputs, Run};
use crate::conv::{conv, conv_with, ConvBuffers, ConvKernel, ConvParams, PreparedLayer};
use crate::error::{Error, ExtractError};
use crate::format::Layer;
use crate::graph::MAX_SLOTS;
use crate::map::{MapMut, MapRef, Rect};
use crate::numerics::MAX_SCALES;
use crate::ops::RequantTables;
use crate::plan::{Schedule, StreamDone};

/// `f` on up-sampling's working memory alone, in this frame (out of line: the
/// [`ConvKernel::Pairs`] runs, whose stack is the largest, lend theirs).
#[inline(never)]
#[cfg_attr(
    not(any(target_arch = "x86_64", target_arch = "aarch64")),
    allow(dead_code)
)]
pub(super) fn with_spare<R>(f: impl FnOnce(ConvWork<'_>) -> R) -> R {
    f(ConvWork::Spare(&mut [0; SPARE_WORDS]))
}

/// `f` on zeroed [`ConvBuffers`] of this frame (out of line: only [`ConvKernel::Pairs`] runs
/// hold them; the targets without vector kernels hold them in `run_planned`'s).
#[inline(never)]
#[cfg_attr(
    not(any(target_arch = "x86_64", target_arch = "aarch64")),
    allow(dead_code)
)]
pub(super) fn with_conv_buffers<R>(f: impl FnOnce(ConvWork<'_>) -> R) -> R {
    let mut buffers = ConvBuffers::new();
    f(ConvWork::Pairs(&mut buffers))
}

/// The conv kernels' working memory of a run.
pub(super) enum ConvWork<'b> {
    /// [`ConvKernel::Pairs`]'s working arrays (up-sampling borrows their accumulators).
    Pairs(&'b mut ConvBuffers),
    /// The other kernels keep none: up-sampling's working memory only.
    Spare(&'b mut [i32; SPARE_WORDS]),
}

/// Words of [`ConvWork::Spare`]: as many as [`ConvBuffers::spare_words`] lends.
const SPARE_WORDS: usize = 512;

/// Working memory every op of a run reuses: zeroed once, not per call (a `memset` per op and
/// strip was 2–3 % of the MCU model's instructions on the M7).
pub(super) struct Working<'s> {
    /// The Cortex-M kernel's working arrays, or up-sampling's alone for the other kernels.
    pub conv: ConvWork<'s>,
    pub tables: RequantTables,
    /// Where an unprepared run packs a layer's form for the vector kernels, once per conv call
    /// (the scratch's last [`crate::prepare::packing_len`] bytes; empty for a prepared run).
    pub pack: &'s mut [i64],
}

impl Working<'_> {
    /// `layer`'s conv at `stride` with `kernel`, on `prepared` (the run's prepared form, or
    /// [`PreparedLayer::NONE`]).
    #[allow(clippy::too_many_arguments)]
    pub fn conv(
        &mut self,
        kernel: ConvKernel,
        layer: &Layer<'_>,
        stride: usize,
        prepared: PreparedLayer<'_>,
        input: &MapRef<'_>,
        output: &mut MapMut<'_>,
        region: &Rect,
    ) -> Result<(), Error> {
        let unprepared = prepared.0.is_empty();
        let mut packed = prepared;
        if unprepared {
            // The form the kernel would pack on the stack, packed into scratch instead: the
            // same words, so the same bytes.
            let n = kernel.per_call_words(layer, stride);
            if let Some(form) = self.pack.get_mut(..n).filter(|_| n > 0) {
                if kernel.prepare(layer, form) {
                    packed = PreparedLayer(form);
                }
            }
        }
        let params = ConvParams {
            layer,
            stride,
            prepared: packed,
        };
        match &mut self.conv {
            ConvWork::Pairs(buffers) => conv_with(kernel, &params, input, output, region, buffers),
            ConvWork::Spare(_) => conv(kernel, &params, input, output, region),
        }
    }

    /// Up-sampling's working memory.
    pub fn spare(&mut self) -> &mut [i32] {
        match &mut self.conv {
            ConvWork::Pairs(buffers) => buffers.spare_words(),
            ConvWork::Spare(words) => &mut words[..],
        }
    }
}

/// The tiles or strips of `run`'s plan, each scale's ops and then the fusion, each finished
/// tile handed to `sink`. Out of line on the hosts, inlined where `Pairs` runs (see
/// [`super::run_planned`]).
#[cfg_attr(any(target_arch = "x86_64", target_arch = "aarch64"), inline(never))]
#[cfg_attr(
    not(any(target_arch = "x86_64", target_arch = "aarch64")),
    inline(always)
)]
pub(super) fn run_schedule<S: DescriptorSink>(
    run: &Run<'_, '_>,
    pyr: &mut [i8],
    slots: &mut [&mut [i8]; MAX_SLOTS],
    streams: &mut [&mut [i8]; MAX_SCALES],
    out: &mut Outputs<'_>,
    work: &mut Working<'_>,
    sink: &mut S,
) -> Result<(), ExtractError<S::Error>> {
    let plan = run.plan;
    match plan.schedule() {
        Schedule::Tiles => {
            for row in plan.part_range() {
                for col in 0..plan.tiles_x() {
                    let tile = plan.tile_rect(col, row);
                    for k in 0..plan.geometry.scales {
                        run.tile_scale(k, &tile, pyr, slots, out, work)?;
                    }
                    run.finish(&tile, out, &[], sink)?;
                }
            }
        }
        Schedule::Rows => {
            for col in plan.part_range() {
                let mut done = [StreamDone::START; MAX_SCALES];
                for row in 0..plan.tiles_y() {
                    let tile = plan.tile_rect(col, row);
                    for (k, ring) in streams.iter_mut().enumerate().take(plan.geometry.scales) {
                        run.strip_scale(k, &tile, &mut done[k], ring, out, work)?;
                    }
                    run.finish(&tile, out, streams, sink)?;
                }
            }
        }
    }
    Ok(())
}
