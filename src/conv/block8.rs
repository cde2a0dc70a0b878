//! [`super::ConvKernel::Block8`], the portable kernel: up to 8 horizontally adjacent output
//! pixels gathered into i16 im2col patches `x − z_in` (padding taps are 0, so borders need no
//! special case), each output channel's filter widened once per block and multiplied into all
//! patches in one loop of i16 × i16 → i32 reductions — the `pmaddwd` / SMLAD shape. Stack:
//! about 9 KiB (patches + widened filter). It runs everywhere, and runs every call the other
//! kernels do not take.

use crate::error::Error;
use crate::format::{Layer, LayerKind};
use crate::map::Rect;
use crate::numerics::OutputStage;

use super::kernel::{Call, Kernel, LaneOp};
use super::{output_stage, Frame, Im2col, Maps, Params, CHUNK, PATCH};

/// The token of [`super::ConvKernel::Block8`] (every CPU runs it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Block8;

impl Kernel for Block8 {
    const NAME: &'static str = "block8";
    fn detect() -> Option<Self> {
        Some(Block8)
    }
    fn run(self, call: Call<'_, '_>, region: &Rect) -> Result<bool, Error> {
        Ok(rows(call, region, true))
    }
}

/// `(k·k·C_in, that rounded up to whole [`CHUNK`]s)` of a dense layer, `None` where the patch
/// buffer cannot hold it (never for valid blobs: C_in ≤ 256) or it is empty.
pub(super) fn patch_len(layer: &Layer<'_>) -> Option<(usize, usize)> {
    let rec = &layer.record;
    let kernel = rec.kind.kernel();
    let taps = kernel * kernel * usize::from(rec.in_channels);
    let padded = taps.div_ceil(CHUNK) * CHUNK;
    (taps > 0 && padded <= PATCH).then_some((taps, padded))
}

/// The portable loop over `region` of `call`, with the 4-wide reduction for short blocks
/// where `short` (the other kernels' fallback keeps that of the kernel it stands in for:
/// [`super::ConvKernel::Pairs`] reduces 8 wide). `false` (nothing written) only for a layer
/// [`patch_len`] refuses, which [`super::conv`] returns as an error before any kernel runs.
#[cfg_attr(not(autoscaler_mclass), inline(always))]
pub(super) fn rows(call: Call<'_, '_>, region: &Rect, short: bool) -> bool {
    let layer = call.params.layer;
    let Some((taps, padded)) = patch_len(layer) else {
        return false;
    };
    let rec = &layer.record;
    let (kernel, half) = match rec.kind {
        LayerKind::Conv3x3 | LayerKind::Depthwise3x3 => (3, 1),
        LayerKind::Conv1x1 => (1, 0),
    };
    let ctx = Ctx {
        short,
        layer,
        params: Params::of(layer),
        stage: output_stage(layer),
        taps,
        padded,
    };
    ctx.rows(call.maps, call.dims.stride, (kernel, half), region);
    true
}

/// [`rows`] as a [`LaneOp`]: the portable loop, compiled for the registers of the kernel it
/// stands in for ([`super::ConvKernel::lanes`]: a strided conv on AVX2, a layer beyond a vector
/// kernel's budgets).
pub(super) struct Rows<'a, 'b, 'r>(
    pub(super) Call<'a, 'b>,
    pub(super) &'r Rect,
    pub(super) bool,
);

impl LaneOp for Rows<'_, '_, '_> {
    type Out = bool;
    #[inline(always)]
    fn run(self) -> bool {
        rows(self.0, self.1, self.2)
    }
}

/// What every block of one conv call shares.
struct Ctx<'l, 'a> {
    /// Blocks of up to 4 pixels take the 4-wide reduction (8-wide otherwise).
    short: bool,
    layer: &'l Layer<'a>,
    params: Params<'a>,
    stage: OutputStage,
    taps: usize,
    padded: usize,
}

impl Ctx<'_, '_> {
    /// The portable im2col loop: blocks of up to 8 pixels' i16 patches against each widened
    /// filter.
    ///
    /// Its own frame: its two patch buffers are 9 KiB of stack, which, inlined into the
    /// engine's op dispatch, every op paid for, on Cortex-M too, where no shipped layer comes
    /// here. On the hosts it is inlined into [`Rows`]'s run, the frame of a vector kernel's
    /// `lanes` function (the other kernels' calls it stands in for: compiled for their
    /// registers).
    #[cfg_attr(
        not(any(target_arch = "x86_64", target_arch = "aarch64")),
        inline(never)
    )]
    #[cfg_attr(any(target_arch = "x86_64", target_arch = "aarch64"), inline(always))]
    fn rows(
        &self,
        maps: Maps<'_, '_>,
        stride: usize,
        (kernel, half): (usize, usize),
        region: &Rect,
    ) {
        let padded = self.padded;
        let rec = &self.layer.record;
        let im2col = Im2col {
            input: maps.input,
            frame: maps.in_frame,
            map_w: maps.map_w,
            map_h: maps.map_h,
            cin: usize::from(rec.in_channels),
            z: i16::from(rec.input_zero),
            kernel,
            half,
        };
        let block = (PATCH / padded).min(8);
        let mut patch = [0i16; PATCH];
        let mut wide = [0i16; PATCH];
        for y in region.y.start..region.y.end {
            let mut x = region.x.start;
            while x < region.x.end {
                let n = block.min(region.x.end - x);
                for j in 0..n {
                    let p = &mut patch[j * padded..(j + 1) * padded];
                    im2col.gather(p, stride * (x + j), stride * y);
                }
                let pixels = Pixels {
                    patches: &patch[..n * padded],
                    n,
                    x,
                    y,
                };
                self.run(&mut wide, &pixels, maps.output, maps.out_frame);
                x += n;
            }
        }
    }

    /// All output channels of the block `pixels` (`n ≤ 8` pixels) from its patches.
    #[inline]
    fn run(
        &self,
        wide: &mut [i16; PATCH],
        pixels: &Pixels<'_>,
        output: &mut [i8],
        out_frame: &Frame,
    ) {
        let Pixels {
            patches: patch,
            n,
            x,
            y,
        } = *pixels;
        let rec = &self.layer.record;
        let (taps, padded) = (self.taps, self.padded);
        let cout = usize::from(rec.out_channels);
        let weights = self.layer.weight_bytes();
        for (o, w) in weights.chunks_exact(taps).take(cout).enumerate() {
            // Widen this filter once for the whole block.
            for (d, &s) in wide[..taps].iter_mut().zip(w) {
                *d = i16::from(s as i8);
            }
            let wide = &wide[..padded];
            let mut acc = [0i32; 8];
            if self.short && n <= 4 {
                acc[..4].copy_from_slice(&dot_block::<4>(wide, padded, patch, n));
            } else {
                acc = dot_block::<8>(wide, padded, patch, n);
            }
            for (j, &a) in acc.iter().enumerate().take(n) {
                let at = out_frame.index(x + j, y) + o;
                output[at] = self.stage.apply(a, self.params.channel(o), output[at]);
            }
        }
    }
}

/// A block of `n ≤ 8` horizontally adjacent output pixels `(x..x+n, y)` and their im2col
/// patches (`padded` values each, one after the other).
#[derive(Clone, Copy)]
struct Pixels<'p> {
    patches: &'p [i16],
    n: usize,
    x: usize,
    y: usize,
}

/// `Σ w·p_j` for `B` (4 or 8) patches of `padded` values each (one after the other) and i16
/// weights `w` (zero past the layer's taps). Missing patches (blocks of fewer than `B` pixels)
/// repeat patch 0; their sums are ignored.
///
/// One loop, `B` sign-extending i16 × i16 → i32 reductions sharing each weight load: the form
/// LLVM's loop vectorizer turns into `pmaddwd` (x86) and that SMLAD pairs implement (Cortex-M).
#[inline(always)]
fn dot_block<const B: usize>(w: &[i16], padded: usize, patch: &[i16], n: usize) -> [i32; B] {
    let len = w.len().min(padded);
    let p: [&[i16]; B] = core::array::from_fn(|j| {
        let at = if j < n { j * padded } else { 0 };
        &patch[at..at + len]
    });
    let w = &w[..len];
    let mut s = [0i32; B];
    for i in 0..len {
        let wi = i32::from(w[i]);
        for j in 0..B {
            s[j] += wi * i32::from(p[j][i]);
        }
    }
    s
}
