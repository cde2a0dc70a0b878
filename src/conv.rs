//! Convolution kernels on HWC int8 maps (NUMERICS.md §8): 3×3 (zero padding 1, stride 1) and
//! 1×1, per-output-channel requantization, optional in-place residual, ReLU as a clamp.
//!
//! Activations live in [`Frame`]s: a rectangle of a layer's map (origin in map coordinates,
//! width, height, channels) stored row-major, channels innermost. Taps outside the *map* are
//! padding and contribute nothing (`x = z_in`); taps inside the map must lie in the input frame.
//!
//! The inner loop is a dot product over contiguous channel slices — for a 3×3 kernel a whole
//! kernel row (`3·C_in` bytes of input and of weights, both contiguous in HWC /
//! `[out][ky][kx][in]`) — of `w · (x − z_in)` with both factors in i16 range and an i32
//! accumulator: the shape LLVM turns into `pmaddwd` on x86 and SMLAD pairs on Cortex-M.
//!
//! Vector kernels, each in its own module with a token type that only its run-time detection
//! makes (their `unsafe` is listed with the crate's other uses in the crate docs;
//! [`ConvKernel::detect`] picks the fastest):
//! - x86-64 `avx512f`, `avx512bw`, `avx512vnni` (a recent Xeon): `ConvKernel::Vnni512`
//!   (`conv/vnni.rs`), `vpdpbusd` on u8-offset activations with an exact per-channel
//!   correction, register-blocked;
//! - x86-64 AVX-VNNI without AVX-512 (Alder Lake and later client CPUs):
//!   `ConvKernel::AvxVnni` (`conv/avx2.rs`), the same `vpdpbusd` arithmetic on 256-bit vectors;
//! - x86-64 AVX2 (most x86-64 CPUs since 2013–2015): `ConvKernel::Avx2` (`conv/avx2.rs`),
//!   `vpmaddwd` on i16, 3×3 layers by an exact integer Winograd F(2×2, 3×3);
//! - AArch64: `ConvKernel::Neon` (`smlal` on i16) and, with the dotprod extension,
//!   `ConvKernel::Sdot` (`conv/neon.rs`).
//!
//! All give the same integers (tests compare every kernel the CPU runs; BENCHMARKS.md has the
//! speeds).
//!
//! Each kernel is described once, by its token type's `Kernel` implementation (name, detection,
//! prepared size, preparation, run: `conv/kernel.rs`), and listed once, in the declaration of
//! [`ConvKernel`] there, from which detection, [`ConvKernel::available`], names, dispatch and
//! [`crate::prepare`] all come: a new kernel is a new module and one entry in that list.
//! [`ConvKernel::Block8`] (`conv/block8.rs`) runs whatever call a kernel does not take.

use crate::error::Error;
use crate::format::{Layer, LayerKind};
use crate::map::{Interval, MapRef, Rect};
use crate::numerics::OutputStage;

// The kernel trait and the one list of kernels.
mod kernel;

// `ConvKernel::Block8`: the portable im2col loop, and every kernel's fallback.
mod block8;

// Compiled into every x86-64 build; used where `Avx512Vnni::detect` finds the features at
// run time (cpuid, which `core` can execute).
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod vnni;

// Compiled into every x86-64 build; used where `Avx2::detect` finds AVX2 at run time.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2;

// Compiled into every AArch64 build: NEON (baseline) and `sdot` (where `Sdot::detect`
// finds the dotprod extension).
#[cfg(target_arch = "aarch64")]
#[allow(unsafe_code)]
mod neon;

// `ConvKernel::Pairs`: 2 output channels × 2 pixels over words of four i16 taps.
mod pairs;

// Depthwise 3×3: one channel along one output row at a time (the portable kernels'), or one
// pixel's channels in vector groups (the vector kernels', `depthwise::by_lanes`).
mod depthwise;

// The blocked output stage the Cortex-M loops share (Pairs, depthwise).
mod output;

// What the vector kernels share.
mod vector;

// The vector kernels' one microkernel, over each one's `Lanes`.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[allow(unsafe_code)]
mod mac;

// The vector kernels' view of prepared words as narrower integers (and of scratch bytes as
// words, for the forms an unprepared run packs).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[allow(unsafe_code)]
mod words;

/// The `i64` words wholly inside `bytes`, where an unprepared run packs each layer's form for
/// the vector kernels ([`crate::prepare::packing_len`] bytes of its scratch); none on the
/// targets without vector kernels, whose packing space is 0 bytes.
pub(crate) fn words_in(bytes: &mut [i8]) -> &mut [i64] {
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    return words::words_in(bytes);
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        let _ = bytes;
        &mut []
    }
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) use vector::PackShape;

pub use kernel::ConvKernel;
pub(crate) use kernel::LaneOp;

#[cfg(target_arch = "x86_64")]
pub use avx2::{Avx2, AvxVnni};
#[cfg(target_arch = "aarch64")]
pub use neon::{Neon, Sdot};
#[cfg(target_arch = "x86_64")]
pub use vnni::Avx512Vnni;

pub use crate::map::{Frame, MapMut};

/// The maps of one call of a kernel (shapes already checked by [`conv`]).
pub(crate) struct Maps<'a, 'b> {
    pub(crate) input: &'a [i8],
    pub(crate) in_frame: &'a Frame,
    pub(crate) output: &'b mut [i8],
    pub(crate) out_frame: &'a Frame,
    pub(crate) map_w: usize,
    pub(crate) map_h: usize,
    /// The conv's stride: output pixel `(x, y)` reads around input pixel `(s·x, s·y)`.
    pub(crate) stride: usize,
}

impl Maps<'_, '_> {
    /// The same maps, the output borrowed for a shorter while.
    pub(crate) fn reborrow(&mut self) -> Maps<'_, '_> {
        Maps {
            input: self.input,
            in_frame: self.in_frame,
            output: &mut *self.output,
            out_frame: self.out_frame,
            map_w: self.map_w,
            map_h: self.map_h,
            stride: self.stride,
        }
    }
}

/// What one conv op applies — CMSIS-NN's conv, quant and activation parameters together: the
/// layer (its record holds kernel size, channels, zero points, ReLU and residual flags; its
/// payload the weights, biases and per-channel requantization) and the op's stride.
#[derive(Debug, Clone, Copy)]
pub struct ConvParams<'l, 'a> {
    /// The conv layer.
    pub layer: &'l Layer<'a>,
    /// 1 or 2 (NUMERICS.md §11).
    pub stride: usize,
    /// The layer in the form [`crate::prepare`] made for the kernel; [`PreparedLayer::NONE`]
    /// makes kernels that need one derive it per call.
    pub prepared: PreparedLayer<'l>,
}

impl<'l, 'a> ConvParams<'l, 'a> {
    /// A stride-1 conv of `layer`, unprepared.
    pub fn of(layer: &'l Layer<'a>) -> Self {
        ConvParams {
            layer,
            stride: 1,
            prepared: PreparedLayer::NONE,
        }
    }
}

/// One layer's kernel-specific constants (packed weights, folded per-channel offsets) as
/// [`crate::prepare::Prepared`] holds them: opaque words only the kernel they were made for
/// reads.
#[derive(Clone, Copy, Default)]
pub struct PreparedLayer<'p>(pub(crate) &'p [i64]);

impl core::fmt::Debug for PreparedLayer<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "PreparedLayer({} words)", self.0.len())
    }
}

impl PreparedLayer<'_> {
    /// Nothing prepared: the kernel prepares the layer itself on every call.
    pub const NONE: PreparedLayer<'static> = PreparedLayer(&[]);
}

/// Map sizes and stride of one conv call (NUMERICS.md §11): output pixel `o` of the
/// `out_w × out_h` map reads input pixels `stride·o − (k−1)/2 + t` of the `in_w × in_h` map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ConvDims {
    in_w: usize,
    in_h: usize,
    out_w: usize,
    out_h: usize,
    stride: usize,
}

impl ConvDims {
    /// The input rectangle the outputs `region` read, clipped to the input map.
    fn reads(&self, region: &Rect, kernel: usize) -> Rect {
        let pad = kernel / 2;
        let axis = |iv: Interval, n: usize| Interval {
            start: (self.stride * iv.start).saturating_sub(pad),
            end: (self.stride * iv.end.saturating_sub(1) + kernel - pad).min(n),
        };
        Rect {
            x: axis(region.x, self.in_w),
            y: axis(region.y, self.in_h),
        }
    }
}

/// Checks that a conv of `layer` from `input` (`in_frame`) to `output` (`out_frame`) over
/// `region` of the output map touches only stored elements.
fn check_shapes(
    layer: &Layer<'_>,
    dims: &ConvDims,
    input: &[i8],
    in_frame: &Frame,
    output: &[i8],
    out_frame: &Frame,
    region: &Rect,
) -> Result<(), Error> {
    let rec = &layer.record;
    let k = rec.kind.kernel();
    let ok = in_frame.channels == usize::from(rec.in_channels)
        && out_frame.channels == usize::from(rec.out_channels)
        && in_frame.len().is_some_and(|n| n <= input.len())
        && out_frame.len().is_some_and(|n| n <= output.len())
        && layer.weight_bytes().len() == rec.weights_len()
        && (dims.stride == 1 || dims.stride == 2)
        && dims.out_w == dims.in_w.div_ceil(dims.stride)
        && dims.out_h == dims.in_h.div_ceil(dims.stride)
        && region.x.end <= dims.out_w
        && region.y.end <= dims.out_h
        && (region.area() == 0
            || (out_frame.rect().contains(region)
                && in_frame.rect().contains(&dims.reads(region, k))));
    if ok {
        Ok(())
    } else {
        Err(Error::KernelShape)
    }
}

/// Patch buffer length in i16 (4.5 KiB of stack; the widened filter takes as much again): `P` pixels' im2col patches of `k·k·C_in`
/// values each (rounded up to a multiple of 8), `P = min(8, PATCH / that)`.
const PATCH: usize = 9 * 256;

/// Patches are padded to a multiple of this many values (whole SIMD vectors of i16).
const CHUNK: usize = 8;

/// Computes the conv of `params` at every pixel of `region` of the output map (NUMERICS.md §8,
/// §11): `y = z_out + rq(bias + Σ w·(x − z_in), M[c], n[c])`, plus `rq(r − z_res, M_res,
/// n_res)` for a residual layer, clamped to `[z_out, 127]` with ReLU or `[−128, 127]` without.
/// Output pixel `o` reads input pixels `stride·o − (k−1)/2 + t`; the output map must be
/// `⌈input / stride⌉` in each direction.
///
/// For a residual layer the block input `r` is read from `output` itself at the same pixel
/// before it is overwritten: the output frame must hold the block input on `region` (in-place
/// residual, NUMERICS.md §9; `y(p)` needs only `r(p)`).
///
/// `kernel` picks the inner loop; every kernel gives the same integers (tests compare them).
/// The portable ones gather up to 8 horizontally adjacent output pixels into i16 im2col patches
/// `x − z_in` (padding taps are 0, so borders need no special case), widen each output
/// channel's filter once per block and multiply it into all patches in one loop of i16 × i16 →
/// i32 reductions — the `pmaddwd` / SMLAD shape. Stack: about 9 KiB (patches + widened
/// filter). Depthwise layers ([`LayerKind::Depthwise3x3`]) have their own loop. A vector
/// kernel called without a prepared form packs one on the stack if it fits 34 KiB, else runs
/// the portable loop: at most 60 KiB of thread stack in all on x86-64, release
/// (docs/RELIABILITY.md, "Bounded stack"; a prepared call, at most 41 KiB).
///
/// # Errors
/// [`Error::KernelShape`] if the maps' channels differ from the layer's, a buffer is shorter
/// than its frame, the map sizes do not fit the stride, `region` is not inside the output map
/// and frame, the input frame lacks a tap inside the map, or `k·k·C_in` exceeds the patch
/// buffer (never for valid blobs: C_in ≤ 256). Nothing is written then. [`Error::Internal`]
/// if a bound a kernel's own sizing guarantees fails (a bug; part of `region` may be written).
pub fn conv(
    kernel: ConvKernel,
    params: &ConvParams<'_, '_>,
    input: &MapRef<'_>,
    output: &mut MapMut<'_>,
    region: &Rect,
) -> Result<(), Error> {
    conv_in(kernel, params, input, output, region, None)
}

/// Working arrays that [`conv_with`] reuses from call to call (about 31 KiB, 18 KiB of it the
/// widened filters of a layer; for [`ConvKernel::Pairs`] only): a caller that runs many convs keeps one, where [`conv`] makes
/// and zeroes its own each call.
pub struct ConvBuffers(pairs::Buffers);

impl ConvBuffers {
    /// Zeroed buffers.
    pub const fn new() -> ConvBuffers {
        ConvBuffers(pairs::Buffers::new())
    }

    /// The accumulators (512 words), free between conv calls: working memory another op may
    /// use meanwhile (the run's up-sampling, [`crate::ops::upsample_region_with`]).
    pub fn spare_words(&mut self) -> &mut [i32] {
        self.0.sums_mut()
    }
}

impl Default for ConvBuffers {
    fn default() -> Self {
        ConvBuffers::new()
    }
}

/// [`conv`] on `buffers`: the same integers, without zeroing the working arrays per call.
///
/// # Errors
/// As [`conv`].
pub fn conv_with(
    kernel: ConvKernel,
    params: &ConvParams<'_, '_>,
    input: &MapRef<'_>,
    output: &mut MapMut<'_>,
    region: &Rect,
    buffers: &mut ConvBuffers,
) -> Result<(), Error> {
    conv_in(kernel, params, input, output, region, Some(&mut buffers.0))
}

fn conv_in(
    kernel: ConvKernel,
    params: &ConvParams<'_, '_>,
    input: &MapRef<'_>,
    output: &mut MapMut<'_>,
    region: &Rect,
    buffers: Option<&mut pairs::Buffers>,
) -> Result<(), Error> {
    let dims = ConvDims {
        in_w: input.width,
        in_h: input.height,
        out_w: output.width,
        out_h: output.height,
        stride: params.stride,
    };
    let layer = params.layer;
    let (in_frame, out_frame) = (&input.frame, &output.frame);
    let (input, output) = (input.data, &mut *output.data);
    check_shapes(layer, &dims, input, in_frame, output, out_frame, region)?;
    let depthwise = layer.record.kind == LayerKind::Depthwise3x3;
    if !depthwise && block8::patch_len(layer).is_none() {
        return Err(Error::KernelShape);
    }
    let mut maps = Maps {
        input,
        in_frame,
        output,
        out_frame,
        map_w: dims.in_w,
        map_h: dims.in_h,
        stride: dims.stride,
    };
    if depthwise {
        let call = kernel::Call {
            params,
            dims: &dims,
            maps: maps.reborrow(),
            buffers: None,
        };
        if kernel.depthwise(call, region)? {
            return Ok(());
        }
        let Maps { input, output, .. } = maps;
        return depthwise::depthwise(layer, &dims, input, in_frame, output, out_frame, region);
    }
    let call = kernel::Call {
        params,
        dims: &dims,
        maps: maps.reborrow(),
        buffers,
    };
    if kernel.run(call, region)? {
        return Ok(());
    }
    // The portable loop for what the kernel does not take, reducing as the kernel would.
    let short = kernel != ConvKernel::Pairs;
    let call = kernel::Call {
        params,
        dims: &dims,
        maps,
        buffers: None,
    };
    if kernel.lanes(block8::Rows(call, region, short)) {
        Ok(())
    } else {
        Err(Error::KernelShape)
    }
}

/// What [`Im2col::gather`] reads a conv call's patches from: the input map as stored
/// (`frame`, `map_w × map_h` pixels of `cin` channels, input zero point `z`) and the kernel's
/// edge and half-width. One per call; only the patch centre changes per pixel.
pub(crate) struct Im2col<'a> {
    pub(crate) input: &'a [i8],
    pub(crate) frame: &'a Frame,
    pub(crate) map_w: usize,
    pub(crate) map_h: usize,
    pub(crate) cin: usize,
    pub(crate) z: i16,
    pub(crate) kernel: usize,
    pub(crate) half: usize,
}

impl Im2col<'_> {
    /// Writes the im2col patch centred on input pixel `(x, y)` (`stride ×` the output pixel):
    /// `x − z_in` for taps in the `map_w × map_h` input map, 0 for padding, in `[ky][kx][ci]`
    /// order (the weights' order). The round-up tail past the `k·k·C_in` taps is not written:
    /// both callers' patch buffers are zeroed once per conv call and only this writes them.
    ///
    /// The border ranges are empty away from the map's edges; LLVM still calls `memset` for
    /// them on Cortex-M (it drops the emptiness tests), which is why the 3×3 RGB layers of the
    /// Cortex-M kernel take their own path (`pairs::rgb_column`).
    #[inline]
    fn gather(&self, p: &mut [i16], x: usize, y: usize) {
        let Im2col {
            input,
            frame,
            map_w,
            map_h,
            cin,
            z,
            kernel,
            half,
        } = *self;
        let row = kernel * cin;
        for ky in 0..kernel {
            let dst = &mut p[ky * row..(ky + 1) * row];
            let iy = (y + ky).wrapping_sub(half);
            if iy >= map_h {
                dst.fill(0);
                continue;
            }
            let kx0 = half.saturating_sub(x);
            let kx1 = (kernel - 1).min(map_w - 1 + half - x);
            if kx0 > 0 {
                dst[..kx0 * cin].fill(0);
            }
            if kx1 + 1 < kernel {
                dst[(kx1 + 1) * cin..].fill(0);
            }
            let at = frame.index(x + kx0 - half, iy);
            let src = &input[at..at + (kx1 + 1 - kx0) * cin];
            for (d, &v) in dst[kx0 * cin..(kx1 + 1) * cin].iter_mut().zip(src) {
                *d = i16::from(v) - z;
            }
        }
    }
}

/// The output stage of `layer` (NUMERICS.md §8): its output zero point, ReLU and residual.
pub(crate) fn output_stage(layer: &Layer<'_>) -> OutputStage {
    let rec = &layer.record;
    let residual = (
        rec.residual_zero,
        rec.residual_multiplier,
        rec.residual_shift,
    );
    OutputStage::new(rec.output_zero, rec.relu, rec.residual.then_some(residual))
}

/// Per-output-channel parameters read straight from the blob (little-endian, unaligned).
pub(crate) struct Params<'a> {
    bias: &'a [u8],
    multiplier: &'a [u8],
    shift: &'a [u8],
}

impl<'a> Params<'a> {
    pub(crate) fn of(layer: &Layer<'a>) -> Self {
        let (bias, multiplier, shift) = layer.param_bytes();
        Params {
            bias,
            multiplier,
            shift,
        }
    }
    #[inline(always)]
    fn word(b: &[u8], o: usize) -> i32 {
        match b.get(4 * o..4 * o + 4) {
            Some(&[a, b, c, d]) => i32::from_le_bytes([a, b, c, d]),
            _ => 0,
        }
    }
    #[inline(always)]
    pub(crate) fn bias(&self, o: usize) -> i32 {
        Self::word(self.bias, o)
    }
    #[inline(always)]
    pub(crate) fn multiplier(&self, o: usize) -> i32 {
        Self::word(self.multiplier, o)
    }
    #[inline(always)]
    pub(crate) fn shift(&self, o: usize) -> u8 {
        self.shift.get(o).copied().unwrap_or(0)
    }
    /// Channel `o`'s `(bias, multiplier, shift)`, as [`OutputStage::apply`] takes them.
    #[inline(always)]
    pub(crate) fn channel(&self, o: usize) -> (i32, i32, u8) {
        (self.bias(o), self.multiplier(o), self.shift(o))
    }
    /// Every channel's `(bias, multiplier, shift)` in order, for as many as all three hold.
    #[inline(always)]
    pub(crate) fn channels(&self) -> impl Iterator<Item = (i32, i32, u8)> + 'a {
        let word = |b: &[u8]| match *b {
            [a, b, c, d] => i32::from_le_bytes([a, b, c, d]),
            _ => 0,
        };
        let bias = self.bias.chunks_exact(4).map(word);
        let multiplier = self.multiplier.chunks_exact(4).map(word);
        bias.zip(multiplier)
            .zip(self.shift.iter().copied())
            .map(|((b, m), n)| (b, m, n))
    }
}

/// ReLU on stored int8 values in place: `x = max(x, z)` over `region` of `frame`
/// (NUMERICS.md §6, the attention net's input `ReLU(F_1)`).
///
/// # Errors
/// [`Error::KernelShape`] if `region` is outside `frame` or `data` is shorter than it.
pub fn relu_in_place(data: &mut [i8], frame: &Frame, region: &Rect, z: i8) -> Result<(), Error> {
    if !(region.area() == 0
        || (frame.rect().contains(region) && frame.len().is_some_and(|n| n <= data.len())))
    {
        return Err(Error::KernelShape);
    }
    let c = frame.channels;
    for y in region.y.start..region.y.end {
        let a = frame.index(region.x.start, y);
        let b = a + region.x.len() * c;
        relu_row(&mut data[a..b], z);
    }
    Ok(())
}

/// `x = max(x, z)` for every value of `row`.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn relu_row(row: &mut [i8], z: i8) {
    for v in row {
        *v = (*v).max(z);
    }
}

/// [`relu_row`] on Armv7E-M four values at a time: SSUB8 sets a GE flag per byte lane where
/// `x ≥ z`, SEL keeps those lanes and takes `z` in the others, a signed byte max (1.5
/// instructions a value, where the compiled loop took 7.8). Words are loaded and stored
/// unaligned (LDR/STR allow it on M-profile cores; the trap is off by default).
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
fn relu_row(row: &mut [i8], z: i8) {
    let words = row.len() / 4;
    let zz = u32::from(z as u8) * 0x0101_0101;
    if words > 0 {
        // SAFETY: reads and writes the first `4·words ≤ row.len()` bytes of `row`, a word at a
        // time; the pointer and count are the asm's own registers; no stack; flags and the
        // GE bits clobbered (SUBS, SSUB8).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldr {x}, [{p}]",
                "ssub8 {t}, {x}, {zz}",
                "sel {x}, {x}, {zz}",
                "str {x}, [{p}], #4",
                "subs {n}, {n}, #1",
                "bne 2b",
                p = inout(reg) row.as_mut_ptr() => _,
                n = inout(reg) words => _,
                x = out(reg) _,
                t = out(reg) _,
                zz = in(reg) zz,
                options(nostack),
            );
        }
    }
    for v in row.iter_mut().skip(4 * words) {
        *v = (*v).max(z);
    }
}
