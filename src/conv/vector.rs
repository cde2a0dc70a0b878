//! What the vector kernels (`vnni.rs`, `avx2.rs`, `neon.rs`) share: a layer's counts as they
//! pack it, its prepared form (or one made for the call), and the driver loop over register
//! blocks with its input strip (the microkernel those blocks run is `conv/mac.rs`).
//!
//! The helpers are generic and `#[inline(always)]`: each kernel's `#[target_feature]` function
//! inlines them (and the closures it passes, which inherit its features), so the loops are
//! compiled with the kernel's instruction set as when every kernel wrote them out.

#![cfg_attr(
    not(any(target_arch = "x86_64", target_arch = "aarch64")),
    allow(dead_code)
)]

use crate::error::Error;
use crate::format::{Layer, LayerKind};
use crate::map::Rect;

use super::kernel::{Call, Kernel};
#[cfg(target_arch = "x86_64")]
use super::Params;
use super::{Maps, PreparedLayer};

/// A conv layer's counts as a vector kernel packs it. `C_in` is padded to the group of input
/// channels its multiply takes at once (a pair for `vpmaddwd`, 4 for `vpdpbusd` and `sdot`):
/// that is the only difference between the kernels' shapes; their budgets are their own.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PackShape {
    /// Kernel size, 3 or 1.
    pub(crate) k: usize,
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    /// `C_in` rounded up to whole groups of the kernel's `cin_multiple`.
    pub(crate) cin_padded: usize,
}

impl PackShape {
    /// The shape of a 3×3 or 1×1 layer with channels in and out; `None` for depthwise layers
    /// (no vector kernel runs them) and empty ones.
    pub(crate) fn of(layer: &Layer<'_>, cin_multiple: usize) -> Option<PackShape> {
        let rec = &layer.record;
        let k = match rec.kind {
            LayerKind::Conv3x3 => 3usize,
            LayerKind::Conv1x1 => 1,
            LayerKind::Depthwise3x3 => return None,
        };
        let cin = usize::from(rec.in_channels);
        let cout = usize::from(rec.out_channels);
        (cin > 0 && cout > 0).then_some(PackShape {
            k,
            cin,
            cout,
            cin_padded: cin.div_ceil(cin_multiple) * cin_multiple,
        })
    }
    /// `C_out` rounded up to whole blocks of `lanes` channels.
    pub(crate) fn cout_to(&self, lanes: usize) -> usize {
        self.cout.div_ceil(lanes) * lanes
    }
    /// Elements of the input strip of a register block of `block` pixels in one output row:
    /// `k` rows × `block + k − 1` pixels × the padded `C_in`.
    pub(crate) fn strip_len(&self, block: usize) -> usize {
        self.k * (block + self.k - 1) * self.cin_padded
    }
}

/// NUMERICS.md §8's bounds behind the x86 kernels' fast requantization (i32 lanes, no
/// intermediate clamps), which is exact where no step of the output stage can saturate.
#[cfg(target_arch = "x86_64")]
pub(crate) struct Saturation {
    /// `|z_out|`.
    z_out: i128,
    /// `|rq(r − z_res)|` for `|r − z_res| ≤ 255`, plus 1 for the floor of negative values (0
    /// without a residual, or with a shift outside `1..=62`, which the callers refuse).
    residual: i128,
}

#[cfg(target_arch = "x86_64")]
impl Saturation {
    pub(crate) fn of(layer: &Layer<'_>) -> Saturation {
        let rec = &layer.record;
        let (m, n) = (rec.residual_multiplier, rec.residual_shift);
        let residual = if rec.residual && (1..=62).contains(&n) {
            ((255 * i128::from(m).abs() + (1i128 << (n - 1))) >> n) + 1
        } else {
            0
        };
        Saturation {
            z_out: i128::from(rec.output_zero).abs(),
            residual,
        }
    }

    /// Whether no step of channel `o`'s output stage can saturate, `sum_abs` its `Σ|w|` and its
    /// shift in `1..=62`: `|acc| ≤ 255·Σ|w|` (`|x − z_in| ≤ 255`), with the bias it must fit
    /// i32, and so must `z_out + rq(acc + bias) + rq_res(r − z_res)`.
    pub(crate) fn unsaturated(&self, params: &Params<'_>, o: usize, sum_abs: i64) -> bool {
        let n = params.shift(o);
        let s_max = 255 * sum_abs + i64::from(params.bias(o)).abs();
        let rq_max = ((i128::from(s_max) * i128::from(params.multiplier(o)).abs()
            + (1i128 << (n - 1)))
            >> n)
            + 1;
        s_max <= i64::from(i32::MAX) && self.z_out + rq_max + self.residual <= i128::from(i32::MAX)
    }
}

/// Most words of a layer form a vector kernel packs on the stack, for a [`super::conv`] call
/// without a prepared form (34 KiB: every kernel's form of a 3×3 layer of up to 32 channels
/// in and out). Larger forms of such a call run the
/// portable kernel; [`crate::extract()`] packs every form within a kernel's per-call budget
/// (`$max` of `vector_kernel!`) into its scratch instead, so that no entry point of the
/// engine needs more than 64 KiB of stack on the host (docs/RELIABILITY.md, "Bounded stack").
pub(crate) const STACK_FORM_WORDS: usize = 4352;

/// The stack form budget of a kernel whose per-call budget is `max` words.
pub(crate) const fn stack_form_words(max: usize) -> usize {
    if max < STACK_FORM_WORDS {
        max
    } else {
        STACK_FORM_WORDS
    }
}

/// [`super::kernel::Kernel::run`] of a vector kernel `K` whose stack form is at most `N` words:
/// `run(layer, form, maps)` for a call of a layer `K` prepares (stride 1, or any stride where
/// [`Kernel::STRIDED`]), on the call's prepared form where it is `K`'s, else on one
/// [`Kernel::prepare`] writes on the stack for this call; `false` (nothing written) for a
/// strided call `K` does not take and a layer outside `K`'s budgets.
#[inline(always)]
pub(crate) fn run_prepared<K: Kernel, const N: usize>(
    call: Call<'_, '_>,
    run: impl FnOnce(&Layer<'_>, &[i64], Maps<'_, '_>) -> Result<bool, Error>,
) -> Result<bool, Error> {
    let layer = call.params.layer;
    let stride_ok = call.params.stride == 1 || K::STRIDED;
    let Some(words) = K::prepared_words(layer).filter(|_| stride_ok) else {
        return Ok(false);
    };
    let maps = call.maps;
    with_form::<N>(layer, call.params.prepared, words, K::prepare, |form| {
        run(layer, form, maps)
    })
}

/// The [`Kernel`] of the vector kernel whose token is `$token`, named `$name`: prepared by
/// `$words` and `$prepare` (on the stack, in at most `$max` words, where the call has no
/// prepared form; `$prepare` gets exactly `$words` words, zeroed), run by [`run_prepared`] and
/// the kernel's `#[target_feature]` function `$conv(token, layer, form, maps, region)` on
/// stride-1 calls, and on strided ones where `$strided` ([`Kernel::STRIDED`]); `false`
/// (nothing written) for the calls it does not take and a layer outside the kernel's budgets.
/// [`Kernel::lanes`] compiles its ops with the target features `$lanes`, depthwise layers
/// among them (`depthwise::by_lanes`).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! vector_kernel {
    (
        $token:ident, $name:literal, $max:expr, $words:expr, $prepare:expr, $conv:ident,
        strided: $strided:expr, lanes: $lanes:literal
    ) => {
        impl super::kernel::Kernel for $token {
            const NAME: &'static str = $name;
            const STRIDED: bool = $strided;
            const PIXEL_MAJOR_DEPTHWISE: bool = true;
            fn detect() -> Option<Self> {
                $token::detect()
            }
            fn prepared_words(layer: &Layer<'_>) -> Option<usize> {
                $words(layer)
            }
            fn per_call_words(layer: &Layer<'_>, stride: usize) -> Option<usize> {
                $words(layer).filter(|&n| n <= $max && (stride == 1 || $strided))
            }
            fn prepare(layer: &Layer<'_>, dst: &mut [i64]) -> bool {
                if $words(layer) != Some(dst.len()) {
                    return false;
                }
                dst.fill(0);
                $prepare(layer, dst)
            }
            fn run(self, call: super::kernel::Call<'_, '_>, region: &Rect) -> Result<bool, Error> {
                super::vector::run_prepared::<Self, { super::vector::stack_form_words($max) }>(
                    call,
                    |layer, form, maps| {
                        // SAFETY: the token exists only where its `detect` found every feature
                        // that `$conv` enables.
                        unsafe { $conv(self, layer, form, maps, region) }
                    },
                )
            }
            fn lanes<Op: super::kernel::LaneOp>(self, op: Op) -> Op::Out {
                #[target_feature(enable = $lanes)]
                fn run<Op: super::kernel::LaneOp>(op: Op) -> Op::Out {
                    op.run()
                }
                // SAFETY: the token exists only where its `detect` found every feature that
                // `$lanes` names.
                #[allow(unused_unsafe)]
                unsafe {
                    run(op)
                }
            }
        }
    };
}
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) use vector_kernel;

/// Runs `run` on the layer's form for a kernel: `prepared` where it is one (`words` long), else
/// one that `prepare` writes into a stack buffer of `N` words for this call. `false` where
/// `prepare` refuses the layer or `run` does.
#[inline(always)]
fn with_form<const N: usize>(
    layer: &Layer<'_>,
    prepared: PreparedLayer<'_>,
    words: usize,
    prepare: impl FnOnce(&Layer<'_>, &mut [i64]) -> bool,
    run: impl FnOnce(&[i64]) -> Result<bool, Error>,
) -> Result<bool, Error> {
    if prepared.0.len() == words {
        run(prepared.0)
    } else if words <= N {
        with_stack_form::<N>(layer, words, prepare, run)
    } else {
        Ok(false)
    }
}

/// [`with_form`] for an unprepared call, out of line so that the prepared path neither zeroes
/// the buffer nor holds its frame.
#[inline(never)]
fn with_stack_form<const N: usize>(
    layer: &Layer<'_>,
    words: usize,
    prepare: impl FnOnce(&Layer<'_>, &mut [i64]) -> bool,
    run: impl FnOnce(&[i64]) -> Result<bool, Error>,
) -> Result<bool, Error> {
    let mut stack = [0i64; N];
    let Some(form) = stack.get_mut(..words) else {
        return Ok(false);
    };
    if !prepare(layer, form) {
        return Ok(false);
    }
    run(form)
}

/// How a kernel lays out the input of a register block: the strip of input rows and pixels its
/// inner loop reads with constant strides.
pub(crate) struct Strip<T> {
    /// Kernel size.
    pub(crate) k: usize,
    /// Output rows per block (each adds one input row to the strip).
    pub(crate) rows: usize,
    /// Output pixels per block along a row (each adds one input pixel).
    pub(crate) width: usize,
    /// Channels per input pixel, `C_in`.
    pub(crate) cin: usize,
    /// Elements per strip pixel: `C_in`, or `C_in` rounded up to the kernel's channel group.
    pub(crate) stride: usize,
    /// What padding taps, and the pixels past a short block, hold (the elements past `C_in`
    /// of a pixel hold 0, which meets zero weights).
    pub(crate) pad: T,
    /// `Some` for a strip of patches ([`Strip::patches`]).
    pub(crate) patch: Option<Patch>,
}

/// A strip of whole patches: strip pixel `p` holds the `k × k` input pixels output pixel `p`
/// reads at the conv's stride, tap by tap, `pixel` elements each.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Patch {
    /// The conv's kernel size.
    pub(crate) k: usize,
    /// The conv's stride.
    pub(crate) step: usize,
    /// Elements per input pixel in a patch (`C_in` padded to the channel group).
    pub(crate) pixel: usize,
}

impl<T> Strip<T> {
    /// The strip of a block of one output row of `width` pixels of a layer of shape `g`,
    /// `stride` elements a pixel, padding `pad`.
    pub(crate) fn row(g: &PackShape, width: usize, stride: usize, pad: T) -> Self {
        Strip {
            k: g.k,
            rows: 1,
            width,
            cin: g.cin,
            stride,
            pad,
            patch: None,
        }
    }
    /// The strip of a block of `width` pixels for a conv of stride `step`, as a 1×1 conv reads
    /// it: each strip pixel holds its output pixel's whole `k × k` patch (`k²·stride` elements,
    /// taps in the order of the weights `[ky][kx]`, each tap's input pixel laid out as in this
    /// strip).
    ///
    /// Why: `mac::accumulate` reads tap `(ky, kx)` of pixel `p` at strip pixel
    /// `ky·strip_w + p + kx`, which holds only at stride 1. A pixel's `k²` taps of `G` groups
    /// are its `k²·G` groups read in order, so the packed weights of the `k × k` layer (tap by
    /// tap, group by group, in both `mac::Order`s) are the weights of this 1×1 view
    /// as they are: the same form, the same sums.
    // The AArch64 kernels do not take strided calls yet (their paths are tested under qemu).
    #[cfg_attr(target_arch = "aarch64", allow(dead_code))]
    pub(crate) fn patches(&self, step: usize, width: usize) -> Self
    where
        T: Copy,
    {
        Strip {
            k: 1,
            rows: 1,
            width,
            cin: self.cin,
            stride: self.k * self.k * self.stride,
            pad: self.pad,
            patch: Some(Patch {
                k: self.k,
                step,
                pixel: self.stride,
            }),
        }
    }
    /// Pixels per strip row: the block's and the kernel's halo.
    pub(crate) fn strip_w(&self) -> usize {
        self.width + self.k - 1
    }
    /// Elements a block's strip fills.
    pub(crate) fn len(&self) -> usize {
        (self.k + self.rows - 1) * self.strip_w() * self.stride
    }
}

/// One register block of output pixels: `n` pixels from `(x, y)` along each of `rows` rows.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Block {
    pub(crate) x: usize,
    pub(crate) y: usize,
    pub(crate) n: usize,
    pub(crate) rows: usize,
}

/// The driver of a register-blocked kernel: over `region` in blocks of up to `layout.rows` ×
/// `layout.width` output pixels (left to right, then down; the last ones smaller), fills
/// `strip` with the block's input (`to` of each activation, see [`Strip`]) and calls
/// `run(strip, block, output)`. The strip passed is the whole buffer (its first
/// `layout.len()` elements filled; vector loads may run past them). Returns `false`, writing
/// nothing, if the buffer is shorter than a block's strip; `run`'s first error.
#[inline(always)]
pub(crate) fn run_blocks<T: Copy + Default>(
    maps: Maps<'_, '_>,
    region: &Rect,
    strip: &mut [T],
    layout: &Strip<T>,
    to: impl Fn(i8) -> T,
    mut run: impl FnMut(&[T], Block, &mut [i8]) -> Result<(), Error>,
) -> Result<bool, Error> {
    if strip.len() < layout.len() {
        return Ok(false);
    }
    let Maps {
        input,
        in_frame,
        output,
        map_w,
        map_h,
        ..
    } = maps;
    let input = InputSide {
        input,
        in_frame,
        map_w,
        map_h,
    };
    let mut y = region.y.start;
    while y < region.y.end {
        let rows = layout.rows.min(region.y.end - y);
        let mut x = region.x.start;
        while x < region.x.end {
            let n = layout.width.min(region.x.end - x);
            let block = Block { x, y, n, rows };
            match layout.patch {
                Some(patch) => fill_patches(strip, &input, layout, &patch, block, &to),
                None => fill_strip(strip, &input, layout, block, &to),
            }
            run(strip, block, output)?;
            x += n;
        }
        y += rows;
    }
    Ok(true)
}

/// The channel blocks of a layer with `cout` output channels: `run(c0, wide)` from channel
/// `c0` for two vectors of `lanes` channels (`wide`) while more than one vector's worth remain,
/// then for the last one alone; `run`'s first error.
#[inline(always)]
pub(crate) fn for_each_channel_block(
    cout: usize,
    lanes: usize,
    mut run: impl FnMut(usize, bool) -> Result<(), Error>,
) -> Result<(), Error> {
    let mut c0 = 0;
    while c0 < cout {
        let wide = cout - c0 > lanes;
        run(c0, wide)?;
        c0 += if wide { 2 * lanes } else { lanes };
    }
    Ok(())
}

/// `x + 128` as u8, the strip element of the `vpdpbusd` kernels (AVX-512 VNNI, AVX-VNNI).
///
/// Why a function and not a closure at the call: a closure made inside a kernel's
/// `#[target_feature]` function has the kernel's features, so LLVM may not inline it into
/// [`fill_patches`], which is out of line and has none: it was a call per byte, 13 % of the MCU
/// model's time on the host.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn offset_u8(v: i8) -> u8 {
    (v as u8) ^ 0x80
}

/// The part of [`Maps`] a strip reads.
struct InputSide<'a> {
    input: &'a [i8],
    in_frame: &'a super::Frame,
    map_w: usize,
    map_h: usize,
}

/// Fills `strip` with the input around `block`: input rows from `y − k/2` (one per kernel row
/// and per output row past the first), pixels from `x − k/2`. Rows and columns outside the map,
/// the columns past the block's `n` pixels and the rows past its `rows` hold `pad`. Explicit
/// lengths and the guarded fills keep the copies inline (no memset/memcpy calls for a few
/// bytes).
#[inline(always)]
fn fill_strip<T: Copy + Default>(
    strip: &mut [T],
    from: &InputSide<'_>,
    layout: &Strip<T>,
    block: Block,
    to: &impl Fn(i8) -> T,
) {
    let Block { x, y, n, rows } = block;
    let (k, cin, stride, pad) = (layout.k, layout.cin, layout.stride, layout.pad);
    let half = k / 2;
    let strip_w = layout.strip_w();
    let used = n + k - 1;
    let q0 = half.saturating_sub(x);
    let q1 = used.min(from.map_w + half - x);
    for r in 0..k + layout.rows - 1 {
        let iy = (y + r).wrapping_sub(half);
        let row = &mut strip[r * strip_w * stride..(r + 1) * strip_w * stride];
        if iy >= from.map_h || r >= k + rows - 1 {
            row.fill(pad);
            continue;
        }
        if q0 > 0 {
            row[..q0 * stride].fill(pad);
        }
        if q1 < strip_w {
            row[q1 * stride..].fill(pad);
        }
        let at = from.in_frame.index(x + q0 - half, iy);
        let dst = &mut row[q0 * stride..q1 * stride];
        if cin == stride {
            // Adjacent pixels are adjacent in the frame: one contiguous run.
            let src = &from.input[at..at + (q1 - q0) * cin];
            for (d, &s) in dst.iter_mut().zip(src) {
                *d = to(s);
            }
        } else {
            for (q, d) in dst.chunks_exact_mut(stride).enumerate() {
                let src = &from.input[at + q * cin..at + (q + 1) * cin];
                for (d, &s) in d.iter_mut().zip(src) {
                    *d = to(s);
                }
                d[cin..].fill(T::default());
            }
        }
    }
}

/// One patch row's taps from `src` (`CIN` values a tap) into `taps` (`PIXEL` elements a tap,
/// the last `PIXEL − CIN` of them 0), with the tap sizes known to the compiler.
#[inline(always)]
fn row_taps<T: Copy + Default, const CIN: usize, const PIXEL: usize>(
    taps: &mut [T],
    src: &[i8],
    to: &impl Fn(i8) -> T,
) {
    for (tap, src) in taps.chunks_exact_mut(PIXEL).zip(src.chunks_exact(CIN)) {
        if let (Some(tap), Some(src)) = (tap.first_chunk_mut::<PIXEL>(), src.first_chunk::<CIN>()) {
            for i in 0..PIXEL {
                tap[i] = if i < CIN { to(src[i]) } else { T::default() };
            }
        }
    }
}

/// Fills `strip` with the patches of `block` ([`Strip::patches`]): for each of its `n` pixels
/// at `(x + p, y)`, tap `(ky, kx)` reads input pixel `(step·(x + p) + kx − k/2,
/// step·y + ky − k/2)`; taps outside the map and the pixels past `n` hold `pad`, the
/// elements past `C_in` of a tap 0.
///
/// Out of line: inlined, it made [`run_blocks`] too large for LLVM to inline the kernel's
/// `run` closure into it, which then ran without the kernel's target features (its
/// multiply-accumulate intrinsics became calls: stride-1 convs 2–7× slower). One call a block
/// of pixels costs little beside the block's k² copies.
#[inline(never)]
fn fill_patches<T: Copy + Default>(
    strip: &mut [T],
    from: &InputSide<'_>,
    layout: &Strip<T>,
    patch: &Patch,
    block: Block,
    to: &impl Fn(i8) -> T,
) {
    let Block { x, y, n, .. } = block;
    let Patch { k, step, pixel } = *patch;
    let (cin, per, pad, half) = (layout.cin, layout.stride, layout.pad, k / 2);
    for (p, px) in strip[..layout.width * per]
        .chunks_exact_mut(per)
        .enumerate()
    {
        if p >= n {
            px.fill(pad);
            continue;
        }
        // The patch's first input column; its `k` columns are adjacent pixels of a row.
        let left = (step * (x + p)).wrapping_sub(half);
        let inside_columns = left < from.map_w && from.map_w - left >= k;
        for (ky, taps) in px.chunks_exact_mut(k * pixel).enumerate() {
            let iy = (step * y + ky).wrapping_sub(half);
            if iy < from.map_h && inside_columns {
                // The row's taps are `k·C_in` contiguous bytes of the input: one index and
                // one slice for them, and where the patch has no padding one copy, which LLVM
                // vectorises (a tap at a time, with a `memset` call for each tap's padding,
                // these copies were 13 % of the MCU model's time on the host).
                let at = from.in_frame.index(left, iy);
                let src = &from.input[at..at + k * cin];
                match (cin, pixel) {
                    _ if cin == pixel => {
                        for (d, &s) in taps.iter_mut().zip(src) {
                            *d = to(s);
                        }
                    }
                    // The RGB first layers: three values and one zero a tap, unrolled.
                    (3, 4) => row_taps::<T, 3, 4>(taps, src, to),
                    _ => {
                        for (tap, src) in taps.chunks_exact_mut(pixel).zip(src.chunks_exact(cin)) {
                            let (dst, rest) = tap.split_at_mut(cin);
                            for (d, &s) in dst.iter_mut().zip(src) {
                                *d = to(s);
                            }
                            for d in rest {
                                *d = T::default();
                            }
                        }
                    }
                }
                continue;
            }
            for (kx, tap) in taps.chunks_exact_mut(pixel).enumerate() {
                let ix = left.wrapping_add(kx);
                if iy >= from.map_h || ix >= from.map_w {
                    tap.fill(pad);
                    continue;
                }
                let at = from.in_frame.index(ix, iy);
                let (dst, rest) = tap.split_at_mut(cin);
                for (d, &s) in dst.iter_mut().zip(&from.input[at..at + cin]) {
                    *d = to(s);
                }
                for d in rest {
                    *d = T::default();
                }
            }
        }
    }
}
