//! [`ConvKernel::Pairs`](crate::conv::ConvKernel::Pairs): the Cortex-M kernel (CMSIS-NN's
//! `arm_nn_mat_mult_kernel_s8_s16` shape in safe Rust). 2 output channels × 2 pixels per inner
//! loop over 64-bit words of four i16 values, so each loaded register feeds two
//! multiply-accumulates.
//!
//! Why words, not `&[i16]`: the halves of an `i32` word `a` are `(a << 16) >> 16` and
//! `a >> 16`, and one word pair feeds `acc + lo(a)·lo(b) + hi(a)·hi(b)`: one SMLAD on Armv7E-M
//! (inline asm with LDRD, [`dot2x2`]), SMLABB + SMLATT on other Arm cores (`mac2`). LLVM
//! would form SMLAD only in its
//! ARMParallelDSP pass, which pairs i16 loads, gives each loaded pair to at most one SMLAD (a
//! register shared by two output channels or two pixels falls back to SMLABB/SMLATT) and looks
//! at no more than 16 loads per basic block. The words also let the prepared form live in
//! [`Prepared`](crate::Prepared)'s `i64` memory without `unsafe`.
//!
//! Layouts (one word = 4 taps of the `[ky][kx][ci]` patch order, taps `4k, 4k + 2, 4k + 1,
//! 4k + 3` in bits `0..16, 16..32, 32..48, 48..64`, zero past the layer's taps; the order is
//! SXTB16's, which widens bytes 0 and 2, then 1 and 3, of a loaded word, and since weights and
//! columns share it every dot product is unchanged):
//! - weights, prepared once per model ([`prepare`]) or per block without it: channel pair `q`
//!   (channels `2q`, `2q + 1`; a missing last channel is zeros) is `2·W` words, word `2k + j`
//!   holding word `k` of channel `2q + j` (`W` = padded taps / 4);
//! - im2col columns, per block: pixel pair `r` likewise, word `2k + j` holding word `k` of
//!   pixel `2r + j`'s patch `x − z_in` (built from 4 input bytes at a time when `C_in` is a
//!   multiple of 4, through the portable `gather` otherwise).
//!
//! Same integers as the other kernels (NUMERICS.md §8): every product is an exact i16 × i16 and
//! the i32 sums cannot overflow for `k·k·C_in ≤ 1152` ([`MAX_TAPS`]). The output stage takes
//! exact short paths through the requantization where its operands allow ([`Channel::scale`],
//! [`Out::residual`]).

use super::kernel::{Call, Kernel};
use super::{gather, ConvDims, Frame, Maps, Params, PreparedLayer, PATCH};

use crate::format::{Layer, LayerKind};
use crate::numerics::{clamp_i8, requantize, Rescale, ShortRescale};
use crate::plan::Rect;

/// Taps per word.
const LANES: usize = 4;

/// Most taps (padded) a layer may have here: half the portable kernels' [`PATCH`], 3×3 up to
/// 128 input channels. Wider layers run [`ConvKernel::Block8`](super::ConvKernel::Block8).
const MAX_TAPS: usize = PATCH / 2;

/// Accumulators per block: 8 pixels of 64 channels, 4 pixels of 128, 2 of 256 (the blob's
/// most); 2 KiB of stack.
const ACCUMULATORS: usize = 512;

/// Im2col column words per block: two maximal patches, so every block holds at least one pixel
/// pair. 4.5 KiB of stack, plus 2.25 KiB for one pixel's i16 patch.
const COLUMNS: usize = 2 * MAX_TAPS / LANES;

/// A dense conv layer's geometry: kernel edge, `k·k·C_in`, and that rounded up to whole words
/// ([`LANES`]: the portable kernels pad to 8, which cost the MCU model's 12-channel F layer a
/// quarter of its multiply-accumulates on zero taps);
/// `None` for depthwise layers (their own loop) and patches beyond [`MAX_TAPS`].
fn geometry(layer: &Layer<'_>) -> Option<(usize, usize, usize)> {
    let rec = &layer.record;
    let k = match rec.kind {
        LayerKind::Conv3x3 => 3,
        LayerKind::Conv1x1 => 1,
        LayerKind::Depthwise3x3 => return None,
    };
    let taps = k * k * usize::from(rec.in_channels);
    let padded = taps.div_ceil(LANES) * LANES;
    (taps > 0 && padded <= MAX_TAPS).then_some((k, taps, padded))
}

/// Words [`prepare`] writes for `layer`: its filters, `⌈C_out / 2⌉ · 2 · padded / 4`; for a
/// residual layer a flag word and its [`ResidualTable`] ([`RESIDUAL_WORDS`]); then a flag word
/// and every channel's [`Stage`] ([`STAGE_WORDS`] each). `None` when the kernel prepares
/// nothing for it (depthwise).
fn prepared_words(layer: &Layer<'_>) -> Option<usize> {
    Some(filter_words(layer)? + residual_words_of(layer) + stage_words(layer))
}

/// The residual part of [`prepared_words`].
fn residual_words_of(layer: &Layer<'_>) -> usize {
    if layer.record.residual {
        1 + RESIDUAL_WORDS
    } else {
        0
    }
}

/// The stages' part of [`prepared_words`].
fn stage_words(layer: &Layer<'_>) -> usize {
    1 + STAGE_WORDS * usize::from(layer.record.out_channels)
}

/// Words of one prepared [`Stage`].
const STAGE_WORDS: usize = 2;

/// A layer's prepared stages (after its filters and residual table in `prepared`), if
/// [`Out::stages`] made them at prepare time: the flag word is 1.
fn prepared_stages<'p>(prepared: &'p [i64], layer: &Layer<'_>) -> Option<&'p [[i64; STAGE_WORDS]]> {
    let at = filter_words(layer)? + residual_words_of(layer);
    match prepared.get(at..)? {
        [1, words @ ..] => Some(words.as_chunks::<STAGE_WORDS>().0),
        _ => None,
    }
}

/// The filter words of [`prepared_words`].
fn filter_words(layer: &Layer<'_>) -> Option<usize> {
    let (_, _, padded) = geometry(layer)?;
    Some(usize::from(layer.record.out_channels).div_ceil(2) * 2 * (padded / LANES))
}

/// A residual layer's prepared [`ResidualTable`] (after its filters in `prepared`), if it has
/// one: the flag word is 1 where every term fits i16 ([`Out::residual_words`]).
fn prepared_residuals(prepared: &[i64], filters: usize) -> Option<ResidualTable<'_>> {
    match prepared.get(filters..)? {
        [1, words @ ..] => words.first_chunk::<RESIDUAL_WORDS>().map(ResidualTable),
        _ => None,
    }
}

/// Four consecutive taps as one word, in the module doc's lane order (`v[0], v[2]` in the low
/// half, `v[1], v[3]` in the high half).
#[inline(always)]
fn word(v: [i16; 4]) -> i64 {
    let half = |a: i16, b: i16| u32::from(a as u16) | (u32::from(b as u16) << 16);
    (u64::from(half(v[0], v[2])) | (u64::from(half(v[1], v[3])) << 32)) as i64
}

/// Channel pair `q`'s interleaved filter words into `dst` (`2·padded/4` words).
fn pack_pair(layer: &Layer<'_>, taps: usize, q: usize, dst: &mut [i64]) {
    let cout = usize::from(layer.record.out_channels);
    let weights = layer.weight_bytes();
    for j in 0..2 {
        let o = 2 * q + j;
        let filter = if o < cout {
            weights.get(o * taps..(o + 1) * taps).unwrap_or(&[])
        } else {
            &[]
        };
        let tap = |i: usize| filter.get(i).map_or(0, |&b| i16::from(b as i8));
        for (k, pair) in dst.chunks_exact_mut(2).enumerate() {
            let i = LANES * k;
            pair[j] = word([tap(i), tap(i + 1), tap(i + 2), tap(i + 3)]);
        }
    }
}

/// Writes `layer`'s interleaved filter words into `dst` (exactly [`prepared_words`] long);
/// `false` if the kernel prepares nothing for it.
fn prepare(layer: &Layer<'_>, dst: &mut [i64]) -> bool {
    let (Some((_, taps, padded)), Some(n)) = (geometry(layer), prepared_words(layer)) else {
        return false;
    };
    if dst.len() != n {
        return false;
    }
    let (filters, rest) = dst.split_at_mut(filter_words(layer).unwrap_or(n));
    let (residual, stages) = rest.split_at_mut(residual_words_of(layer));
    let pair = 2 * (padded / LANES);
    for (q, d) in filters.chunks_exact_mut(pair).enumerate() {
        pack_pair(layer, taps, q, d);
    }
    let out = Out::of(layer);
    if let [flag, words @ ..] = residual {
        *flag = 0;
        if let Some(table) = out.residual_words() {
            *flag = 1;
            words.copy_from_slice(&table);
        }
    }
    if let [flag, words @ ..] = stages {
        // Every channel's, or none (flag 0: the run path then takes the per-channel one, as
        // `Out::stages` would fail the same way).
        *flag = 1;
        let mut channels = Params::of(layer).channels();
        for w in words.as_chunks_mut::<STAGE_WORDS>().0 {
            match channels.next().and_then(|c| out.stage(c)) {
                Some(stage) => *w = stage.words(),
                None => *flag = 0,
            }
        }
    }
    true
}

/// `lo(a)·lo(b) + hi(a)·hi(b)` added to `acc`, wrapping (which the i32 sums never need, see
/// the module doc): SMLAD's result, computed portably (SMLABB + SMLATT on Arm cores without
/// the DSP extension, a pair of `pmaddwd`-shaped multiplies elsewhere).
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn mac2(acc: i32, a: i32, b: i32) -> i32 {
    let lo = |v: i32| (v << 16) >> 16;
    acc.wrapping_add(lo(a) * lo(b))
        .wrapping_add((a >> 16) * (b >> 16))
}

/// The four products of one word of taps, added to `acc`.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn mac4(acc: i32, a: i64, b: i64) -> i32 {
    mac2(
        mac2(acc, a as i32, b as i32),
        (a >> 32) as i32,
        (b >> 32) as i32,
    )
}

/// `[Σ w₀·p₀, Σ w₀·p₁, Σ w₁·p₀, Σ w₁·p₁]` over a channel pair's and a pixel pair's interleaved
/// words: the inner loop, 4 loads per 16 multiply-accumulates.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn dot2x2(w: &[i64], p: &[i64]) -> [i32; 4] {
    let mut s = [0i32; 4];
    // A channel pair's (and a pixel pair's) `2·W` words two at a time: one word of taps each.
    for (w, p) in w.chunks_exact(2).zip(p.chunks_exact(2)) {
        s[0] = mac4(s[0], w[0], p[0]);
        s[1] = mac4(s[1], w[0], p[1]);
        s[2] = mac4(s[2], w[1], p[0]);
        s[3] = mac4(s[3], w[1], p[1]);
    }
    s
}

/// [`dot2x2`] on Armv7E-M: each step of 8 taps is 2 LDM, 4 LDRD and 16 SMLAD, two steps an
/// asm block: 46 instructions per 64 multiply-accumulates with the loop's count and branch (an
/// odd step, then an odd word of 4 taps, after the loop).
///
/// Why asm for the whole step: with SMLAD alone in asm, LLVM splits each 64-bit word load into
/// two LDRs (34 instructions); with LDRD in asm too, its scheduler hoisted the loads and spilled
/// accumulators around them. Why LDM: a pixel pair's words for 4 taps are 4 consecutive
/// registers' worth, one LDM with write-back (its registers named in ascending order, so
/// fixed: r0–r3), and the filter words come by post-indexed LDRD: no pointer adds (28
/// instructions with LDRD alone). Four column registers, two filter registers, the four sums
/// and two pointers are twelve, which [`channel_pair`]'s frame has. SMLAD's wrapping sum is
/// `mac2`'s portable body, which the host tests compare with the other kernels; the
/// firmware run compares this one's digest with the host's.
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
fn dot2x2(w: &[i64], p: &[i64]) -> [i32; 4] {
    // Four taps: the pixel pair's four words by LDM, then each channel's two filter words by
    // LDRD against them.
    macro_rules! taps4 {
        () => {
            concat!(
                "ldm {p}!, {{r0, r1, r2, r3}}\n",
                channel!("s0", "s1"),
                channel!("s2", "s3"),
            )
        };
    }
    macro_rules! channel {
        ($first:literal, $second:literal) => {
            concat!(
                "ldrd {a0}, {a1}, [{w}], #8\n",
                "smlad {",
                $first,
                "}, {a0}, r0, {",
                $first,
                "}\n",
                "smlad {",
                $first,
                "}, {a1}, r1, {",
                $first,
                "}\n",
                "smlad {",
                $second,
                "}, {a0}, r2, {",
                $second,
                "}\n",
                "smlad {",
                $second,
                "}, {a1}, r3, {",
                $second,
                "}\n",
            )
        };
    }
    let steps = (w.len() / 4).min(p.len() / 4);
    let (mut wp, mut pp) = (w.as_ptr(), p.as_ptr());
    let [mut s0, mut s1, mut s2, mut s3] = [0i32; 4];
    // One asm block of the given taps, the advanced pointers into `$w_end`, `$p_end`.
    macro_rules! steps {
        ($w_end:tt, $p_end:tt; $($step:expr),+) => {
            core::arch::asm!(
                $($step,)+
                w = inout(reg) wp => $w_end,
                p = inout(reg) pp => $p_end,
                s0 = inout(reg) s0,
                s1 = inout(reg) s1,
                s2 = inout(reg) s2,
                s3 = inout(reg) s3,
                a0 = out(reg) _,
                a1 = out(reg) _,
                out("r0") _,
                out("r1") _,
                out("r2") _,
                out("r3") _,
                options(readonly, nostack),
            )
        };
    }
    // Two steps a pass (the loop's count and branch once per 64 multiply-accumulates), then
    // the odd one.
    for _ in 0..steps / 2 {
        // SAFETY: reads the 8 words (64 bytes) at `wp` and at `pp`, which lie inside `w` and
        // `p` (whole chunks of 4 from their starts, two of the `steps`) and are 8-byte aligned
        // (LDRD and LDM need 4); advances both pointers by those 8 words; writes only its
        // register operands and the sticky Q flag, which nothing reads.
        unsafe {
            steps!(wp, pp; taps4!(), taps4!(), taps4!(), taps4!());
        }
    }
    if steps % 2 == 1 {
        // SAFETY: as above, for the next 4 words of each.
        unsafe {
            steps!(wp, pp; taps4!(), taps4!());
        }
    }
    if (w.len() / 2).min(p.len() / 2) % 2 == 1 {
        // SAFETY: as above, for the last 2 words of each (an odd word count: 4 taps).
        unsafe {
            steps!(_, _; taps4!());
        }
    }
    [s0, s1, s2, s3]
}

/// One channel pair against every pixel pair of a block's `columns`: the sums of channel
/// `2q` for the block's pixels, then those of `2q + 1`, into `sums` (`2·block` long).
///
/// Its own frame on Armv7E-M, where [`dot2x2`]'s asm wants twelve registers: inlined into the
/// loop nest it would spill the nest's state around every step instead of once per pixel pair.
#[cfg_attr(autoscaler_smlad, inline(never))]
#[cfg_attr(not(autoscaler_smlad), inline(always))]
fn channel_pair(w: &[i64], columns: &[i64], sums: &mut [i32]) {
    let block = sums.len() / 2;
    let (first, second) = sums.split_at_mut(block);
    let pairs = first.chunks_exact_mut(2).zip(second.chunks_exact_mut(2));
    for ((a, b), p) in pairs.zip(columns.chunks_exact(w.len().max(1))) {
        let s = dot2x2(w, p);
        a[0] = s[0];
        a[1] = s[1];
        b[0] = s[2];
        b[1] = s[3];
    }
}

/// What one conv call's blocks share.
struct Shared<'c, 'l, 'a> {
    layer: &'l Layer<'a>,
    dims: &'c ConvDims,
    input: &'c [i8],
    in_frame: &'c Frame,
    out_frame: &'c Frame,
}

/// Where a block's channel-pair filter words come from.
enum Filters<'w> {
    /// All pairs, as [`prepare`] wrote them.
    Prepared(&'w [i64]),
    /// Packed into this buffer (one pair) when needed.
    Packed(&'w mut [i64]),
}

/// A conv call's working arrays: one pixel's i16 patch, a block's im2col columns and its
/// accumulators (8.75 KiB).
///
/// Why they outlive a call: zeroing them, which safe Rust does for every stack array, was a
/// `memset` of 8,960 bytes per call, about 1 % of the MCU model's instructions on the M7 with
/// one call per op and strip (`tests/firmware/profile.sh`). Nothing is read before this call
/// wrote it, except the patch's round-up tail, which [`rows`] zeroes.
pub(crate) struct Buffers {
    patch: [i16; MAX_TAPS],
    columns: [i64; COLUMNS],
    sums: [i32; ACCUMULATORS],
    stages: [Stage; MAX_CHANNELS],
}

impl Buffers {
    pub(crate) fn sums_mut(&mut self) -> &mut [i32] {
        &mut self.sums
    }

    pub(crate) const fn new() -> Buffers {
        Buffers {
            patch: [0; MAX_TAPS],
            columns: [0; COLUMNS],
            sums: [0; ACCUMULATORS],
            stages: [Stage::ZERO; MAX_CHANNELS],
        }
    }
}

/// Output channels a layer may have (FORMAT.md: at most 256).
const MAX_CHANNELS: usize = 256;

/// One output channel's output stage with `z_out` folded into the rescale
/// ([`ShortRescale::plus`]): `v = scale(acc + bias)` is `z_out + rq(acc + bias, M, n)`.
#[derive(Clone, Copy)]
pub(super) struct Stage {
    bias: i32,
    scale: ShortRescale,
}

impl Stage {
    const ZERO: Stage = Stage {
        bias: 0,
        scale: ShortRescale::ZERO,
    };

    /// As prepared memory holds it ([`prepared_stages`]): bias and multiplier, then the
    /// rounding term and shift, each pair low word first.
    fn words(&self) -> [i64; STAGE_WORDS] {
        let (multiplier, round, shift) = self.scale.parts();
        let pair = |lo: i32, hi: u32| (u64::from(lo as u32) | (u64::from(hi) << 32)) as i64;
        [pair(self.bias, multiplier as u32), pair(round, shift)]
    }

    /// The stage [`Stage::words`] wrote.
    #[inline(always)]
    fn from_words([a, b]: &[i64; STAGE_WORDS]) -> Stage {
        Stage {
            bias: *a as i32,
            scale: ShortRescale::from_parts((*a >> 32) as i32, *b as i32, (*b >> 32) as u32),
        }
    }
}

/// The token of [`super::ConvKernel::Pairs`]: every CPU runs it, and
/// [`super::ConvKernel::detect`] picks it on 32-bit Arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Pairs;

impl Kernel for Pairs {
    const NAME: &'static str = "pairs";
    const PREFERRED: bool = cfg!(target_arch = "arm");
    fn detect() -> Option<Self> {
        Some(Pairs)
    }
    fn prepared_words(layer: &Layer<'_>) -> Option<usize> {
        prepared_words(layer)
    }
    fn prepare(layer: &Layer<'_>, dst: &mut [i64]) -> bool {
        prepare(layer, dst)
    }
    fn run(self, call: Call<'_, '_>, region: &Rect) -> bool {
        let Maps {
            input,
            in_frame,
            output,
            out_frame,
            ..
        } = call.maps;
        let shared = Shared {
            layer: call.params.layer,
            dims: call.dims,
            input,
            in_frame,
            out_frame,
        };
        conv(&shared, call.params.prepared, output, region, call.buffers)
    }
}

/// The dense conv of `call` over `region` (checked by the caller), with `prepared` when it is
/// this kernel's form of the layer and channel pairs packed per block otherwise; `false` (and
/// nothing written) for a layer this kernel does not run. Without `buffers`, its own.
fn conv(
    call: &Shared<'_, '_, '_>,
    prepared: PreparedLayer<'_>,
    output: &mut [i8],
    region: &Rect,
    buffers: Option<&mut Buffers>,
) -> bool {
    let Some(n) = prepared_words(call.layer) else {
        return false;
    };
    match buffers {
        Some(buffers) if prepared.0.len() == n => {
            prepared_rows(call, prepared, output, region, buffers)
        }
        _ => with_buffers(call, prepared, n, output, region),
    }
}

/// [`conv`]'s run path (prepared filters, the run's buffers) in a frame of its own: inlined
/// into the engine's op dispatch, the im2col loop's register allocation changed with unrelated
/// edits to other ops.
#[inline(never)]
fn prepared_rows(
    call: &Shared<'_, '_, '_>,
    prepared: PreparedLayer<'_>,
    output: &mut [i8],
    region: &Rect,
    buffers: &mut Buffers,
) -> bool {
    rows(call, output, region, Filters::Prepared(prepared.0), buffers)
}

/// [`conv`] on buffers of its own frame, and without a prepared form each channel pair packed
/// into a stack buffer per block (4.5 KiB more stack, in this frame only).
#[inline(never)]
fn with_buffers(
    call: &Shared<'_, '_, '_>,
    prepared: PreparedLayer<'_>,
    words: usize,
    output: &mut [i8],
    region: &Rect,
) -> bool {
    let mut buffers = Buffers::new();
    if prepared.0.len() == words {
        return rows(
            call,
            output,
            region,
            Filters::Prepared(prepared.0),
            &mut buffers,
        );
    }
    let mut packed = [0i64; COLUMNS];
    rows(
        call,
        output,
        region,
        Filters::Packed(&mut packed),
        &mut buffers,
    )
}

/// Every block of up to 16 pixels of `region`, row by row: gather the im2col columns, every
/// channel pair against every pixel pair into the block's accumulators, then the output stage
/// one channel at a time.
///
/// Why the output stage runs channel-outer over a block: its constants (bias, multiplier,
/// shift, zero points, the residual's) then stay in registers for all the block's pixels, and
/// the multiply-accumulate loop keeps only its four sums live. Storing each 2×2 result straight
/// away re-read two channels' constants per pixel pair and spilled them around the inner loop.
#[inline(always)]
fn rows(
    call: &Shared<'_, '_, '_>,
    output: &mut [i8],
    region: &Rect,
    mut filters: Filters<'_>,
    buffers: &mut Buffers,
) -> bool {
    let Some((kernel, taps, padded)) = geometry(call.layer) else {
        return false;
    };
    let rec = &call.layer.record;
    let (cin, cout) = (usize::from(rec.in_channels), usize::from(rec.out_channels));
    let words = padded / LANES;
    let pair = 2 * words;
    // A block's accumulators are `[channel][pixel]` (channels rounded up to even so a channel
    // pair's four sums always have their slots): one channel's sums are consecutive for the
    // output stage. Up to 16 pixels: each block pays the channels' constants and one output
    // stage call per channel, and 16 spent 3.3 % fewer instructions than 8 on the M7 for the
    // MCU model (32: 0.4 % more than 16; `tests/firmware/profile.py`).
    let block = (COLUMNS / words)
        .min(16)
        .min(ACCUMULATORS / cout.next_multiple_of(2))
        & !1;
    if block == 0 {
        return false;
    }
    let params = Params::of(call.layer);
    let out = Out::of(call.layer);
    // Prepared: read where `prepare` put it, where making it is 256 requantizations per call
    // (and 512 bytes of this frame, which the prepared path then does not have).
    let made;
    let residuals = match &filters {
        Filters::Prepared(all) => {
            let all: &[i64] = all;
            filter_words(call.layer).and_then(|n| prepared_residuals(all, n))
        }
        Filters::Packed(_) => {
            made = out.residual_words();
            made.as_ref().map(ResidualTable)
        }
    };
    let z_in = i16::from(rec.input_zero);
    let stride = call.dims.stride;
    let Buffers {
        patch,
        columns,
        sums,
        stages,
    } = buffers;
    // Every channel's constants once per call, where all fold (`Out::stages`; prepared, they
    // are copied: making them was about 1 % of the MCU model's instructions on the M7); per
    // block and channel otherwise.
    let prepared = match &filters {
        Filters::Prepared(all) => Some(&**all),
        Filters::Packed(_) => None,
    };
    let stages = call_stages(
        call.layer,
        &out,
        &params,
        prepared,
        stages.get_mut(..cout).unwrap_or(&mut []),
    );
    // `gather` writes the taps, not the round-up tail, which must be a zero tap.
    patch.get_mut(taps..padded).unwrap_or(&mut []).fill(0);
    // `rgb_column`'s patch bytes; its round-up tail stays `z_in` (a zero tap) for the call.
    let mut rgb = [rec.input_zero; RGB_PATCH];
    let z_pair = u32::from(z_in as u16) * 0x1_0001;
    let in_x = (call.in_frame.x0, call.dims.in_w);
    // [`pointwise_columns`] writes a 1×1 conv's channel words only: its round-up tail words
    // are zero taps, set once here for the whole call.
    if kernel == 1 && words > cin / LANES {
        for p in columns
            .get_mut(..(block / 2) * pair)
            .unwrap_or(&mut [])
            .chunks_exact_mut(pair)
        {
            p.get_mut(2 * (cin / LANES)..).unwrap_or(&mut []).fill(0);
        }
    }
    for y in region.y.start..region.y.end {
        // Output pixels of a row are consecutive in its frame (a ring frame too): one index
        // per row, not one division and multiply per output; so are the input rows' pixels.
        let row_at = call.out_frame.index(region.x.start, y);
        let mut in_rows = [None; 3];
        for (ky, row) in in_rows.iter_mut().enumerate().take(kernel) {
            let iy = (stride * y + ky).wrapping_sub(kernel / 2);
            *row = (iy < call.dims.in_h).then(|| call.in_frame.index(call.in_frame.x0, iy));
        }
        let in_rows = &in_rows[..kernel];
        let mut x = region.x.start;
        while x < region.x.end {
            let n = block.min(region.x.end - x);
            let pointwise = match in_rows {
                [Some(row)] if cin % LANES == 0 => {
                    let first =
                        row.wrapping_add((stride * x).wrapping_sub(in_x.0).wrapping_mul(cin));
                    pointwise_columns(
                        columns,
                        pair,
                        call.input,
                        first,
                        stride * cin,
                        cin,
                        n,
                        z_pair,
                    )
                }
                _ => false,
            };
            for j in (0..n).filter(|_| !pointwise) {
                let cols = &mut columns[(j / 2) * pair..(j / 2 + 1) * pair];
                let (ix, iy) = (stride * (x + j), stride * y);
                if cin % LANES == 0 {
                    column(cols, j & 1, call.input, in_rows, ix, in_x, cin, z_pair);
                    continue;
                }
                if kernel == 3 && cin == 3 && padded == RGB_PATCH {
                    rgb_column(cols, j & 1, call.input, in_rows, ix, in_x, &mut rgb, z_pair);
                    continue;
                }
                let p = &mut patch[..padded];
                gather(
                    p,
                    call.input,
                    call.in_frame,
                    ix,
                    iy,
                    kernel,
                    kernel / 2,
                    call.dims.in_w,
                    call.dims.in_h,
                    cin,
                    z_in,
                );
                for (d, v) in cols.chunks_exact_mut(2).zip(p.chunks_exact(LANES)) {
                    d[j % 2] = word([v[0], v[1], v[2], v[3]]);
                }
            }
            let (cols, pairs) = (&columns[..n.div_ceil(2) * pair], cout.div_ceil(2));
            match &mut filters {
                // Every pair's words and sums tested once a block, not once a pair.
                Filters::Prepared(all) => {
                    if all.len() < pairs * pair || sums.len() < pairs * 2 * block {
                        return false;
                    }
                    let each = all.chunks_exact(pair).zip(sums.chunks_exact_mut(2 * block));
                    for (w, sums) in each.take(pairs) {
                        channel_pair(w, cols, sums);
                    }
                }
                Filters::Packed(buffer) => {
                    for q in 0..pairs {
                        let Some(w) = buffer.get_mut(..pair) else {
                            return false;
                        };
                        pack_pair(call.layer, taps, q, w);
                        let at = 2 * q * block;
                        if let Some(sums) = sums.get_mut(at..at + 2 * block) {
                            channel_pair(w, cols, sums);
                        }
                    }
                }
            }
            let at = row_at + (x - region.x.start) * cout;
            let Some(dst) = output.get_mut(at..at + n * cout) else {
                return false;
            };
            if let Some(stages) = stages {
                out.store_block(stages, residuals.as_ref(), sums, block, n, dst);
                x += n;
                continue;
            }
            for o in 0..cout {
                let ch = Channel::of(&params, o);
                let sums = sums.get(o * block..o * block + n).unwrap_or(&[]);
                let dst = dst.get_mut(o..).unwrap_or(&mut []);
                out.store_strided(&ch, residuals.as_ref(), Strided::new(sums, dst, cout));
            }
            x += n;
        }
    }
    true
}

/// [`rows`]' stages for one call: copied from `prepared` where [`prepare`] made them, made
/// by [`Out::stages`] otherwise.
///
/// Its own frame: inlined, the choice changed the register allocation of [`rows`]' im2col
/// loop, which cost x4 0.6 % more instructions on the M7.
#[inline(never)]
fn call_stages<'s>(
    layer: &Layer<'_>,
    out: &Out,
    params: &Params<'_>,
    prepared: Option<&[i64]>,
    stages: &'s mut [Stage],
) -> Option<&'s [Stage]> {
    match prepared {
        Some(all) => prepared_stages(all, layer).map(|words| {
            for (stage, w) in stages.iter_mut().zip(words) {
                *stage = Stage::from_words(w);
            }
            &*stages
        }),
        None => out.stages(params, stages),
    }
}

/// Four input bytes (4 channels of one tap) as the word of `x − z_in` [`word`] makes (each
/// lane's `x − z` is in `[−255, 255]`, so a halfword holds it exactly). Armv7E-M widens whole
/// runs of words in [`widen_into`]'s asm instead.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn word_of_bytes(b: &[i8], z_pair: u32) -> i64 {
    let v = match *b {
        [a, b, c, d] => u32::from_le_bytes([a as u8, b as u8, c as u8, d as u8]),
        _ => return 0,
    };
    let (even, odd) = widen_pairs(v, z_pair);
    (u64::from(even) | (u64::from(odd) << 32)) as i64
}

/// Bytes 0 and 2 of `v`, then bytes 1 and 3, sign-extended to halfwords, each less the
/// halfwords of `z_pair` (`z` in both): what SXTB16 (plain and `ror #8`) and SSUB16 compute.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn widen_pairs(v: u32, z_pair: u32) -> (u32, u32) {
    let z = i32::from(z_pair as u16 as i16);
    let lane = |shift: u32| (i32::from((v >> shift) as u8 as i8) - z) as u32 & 0xffff;
    (lane(0) | (lane(16) << 16), lane(8) | (lane(24) << 16))
}

/// Padded taps of a 3×3 patch of 3 channels (an RGB first layer): 27 rounded up to a word.
const RGB_PATCH: usize = 28;

/// [`column()`] for a 3×3 conv of 3 input channels (the first layers of an RGB model): the patch's
/// 27 bytes, 9 per tap row (contiguous in the input row), are assembled in `bytes` (taps outside
/// the map read `z_in`, as does the tail past 27), then widened four at a time like [`column()`]'s
/// words: the same words as [`gather`] and [`word`] give.
///
/// Why: through the i16 [`gather`] the patch cost about 400 instructions a pixel on Cortex-M
/// (an element loop per row and `memset` calls for the borders), 3 % of the MCU model.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn rgb_column(
    cols: &mut [i64],
    j: usize,
    input: &[i8],
    rows: &[Option<usize>],
    x: usize,
    (x0, in_w): (usize, usize),
    bytes: &mut [i8; RGB_PATCH],
    z_pair: u32,
) {
    let z = z_pair as u16 as i8;
    #[cfg(autoscaler_smlad)]
    if let (&[Some(r0), Some(r1), Some(r2)], Some(left)) =
        (rows, x.checked_sub(1).filter(|&l| l + 3 <= in_w))
    {
        let at = (left - x0) * 3;
        let row = |r: usize| input.get(r + at..r + at + 9);
        if let (Some(a), Some(b), Some(c)) = (row(r0), row(r1), row(r2)) {
            if cols.len() >= 2 * RGB_PATCH / LANES {
                rgb_inside(cols, j, [a, b, c], z_pair);
                return;
            }
        }
    }
    for (ky, &row) in rows.iter().enumerate().take(3) {
        let dst = &mut bytes[9 * ky..9 * ky + 9];
        let whole = x.checked_sub(1).filter(|&l| l + 3 <= in_w);
        match (row, whole) {
            (Some(row), Some(left)) => {
                let at = row + (left - x0) * 3;
                match input.get(at..at + 9) {
                    Some(src) => dst.copy_from_slice(src),
                    None => dst.fill(z),
                }
            }
            (Some(row), None) => {
                for (kx, tap) in dst.chunks_exact_mut(3).enumerate() {
                    let ix = (x + kx).wrapping_sub(1);
                    // Left of the map `ix` wraps past `in_w`: no tap.
                    let src = ix.checked_sub(x0).filter(|_| ix < in_w).and_then(|d| {
                        let at = row + d * 3;
                        input.get(at..at + 3)
                    });
                    match src {
                        Some(src) => tap.copy_from_slice(src),
                        None => tap.fill(z),
                    }
                }
            }
            (None, _) => dst.fill(z),
        }
    }
    widen_into(cols, j, bytes, z_pair);
}

/// [`rgb_column`] for a patch inside the map on Armv7E-M: its 7 words straight from the 9
/// bytes of each tap row (word-sized loads, unaligned where they fall; the words that span two
/// rows joined by ORR and PKHBT; the tail tap `z_in`), each widened into slot `j` as
/// [`widen_into`] does: 49 instructions a pixel, where assembling the 28 bytes first took
/// about 130.
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
fn rgb_inside(cols: &mut [i64], j: usize, [a, b, c]: [&[i8]; 3], z_pair: u32) {
    if cols.len() < 2 * RGB_PATCH / LANES || a.len() < 9 || b.len() < 9 || c.len() < 9 {
        return;
    }
    macro_rules! widen {
        () => {
            concat!(
                "sxtb16 {e}, {x}\n",
                "sxtb16 {o}, {x}, ror #8\n",
                "ssub16 {e}, {e}, {z}\n",
                "ssub16 {o}, {o}, {z}\n",
                "strd {e}, {o}, [{dst}], #16\n",
            )
        };
    }
    // SAFETY: reads bytes 0..9 of `a`, `b` and `c` (each at least 9 long: tested above; LDR
    // and LDRH may be unaligned on M-profile cores) and writes the 8-byte slot `j & 1` of the
    // first 7 word pairs of `cols` (at least 14 words: tested above); registers only
    // otherwise; no stack; flags clobbered (SSUB16's GE bits).
    unsafe {
        core::arch::asm!(
            "ldr {x}, [{a}]",
            widen!(),
            "ldr {x}, [{a}, #4]",
            widen!(),
            "ldrb {x}, [{a}, #8]",
            "ldr {t}, [{b}]",
            "orr {x}, {x}, {t}, lsl #8",
            widen!(),
            "ldr {x}, [{b}, #3]",
            widen!(),
            "ldrh {x}, [{b}, #7]",
            "ldrh {t}, [{c}]",
            "pkhbt {x}, {x}, {t}, lsl #16",
            widen!(),
            "ldr {x}, [{c}, #2]",
            widen!(),
            "ldrh {x}, [{c}, #6]",
            "ldrb {t}, [{c}, #8]",
            "orr {x}, {x}, {t}, lsl #16",
            "orr {x}, {x}, {z}, lsl #24",
            widen!(),
            a = in(reg) a.as_ptr(),
            b = in(reg) b.as_ptr(),
            c = in(reg) c.as_ptr(),
            dst = inout(reg) cols.as_mut_ptr().add(j & 1) => _,
            z = in(reg) z_pair,
            x = out(reg) _,
            t = out(reg) _,
            e = out(reg) _,
            o = out(reg) _,
            options(nostack),
        );
    }
}

/// Slot `j` (0 or 1) of each pixel-pair word pair of `cols` from the next 4 of `bytes`
/// ([`word_of_bytes`]), for as many as both hold.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn widen_into(cols: &mut [i64], j: usize, bytes: &[i8], z_pair: u32) {
    for (d, b) in cols.chunks_exact_mut(2).zip(bytes.chunks_exact(LANES)) {
        d[j & 1] = word_of_bytes(b, z_pair);
    }
}

/// [`widen_into`] on Armv7E-M: one loop of 8 instructions a word (a load, two SXTB16, two
/// SSUB16, one STRD into the slot), where the compiled one took 10 and its iterator set-up more
/// again per call: the im2col columns were about 10 % of the MCU model's instructions.
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
fn widen_into(cols: &mut [i64], j: usize, bytes: &[i8], z_pair: u32) {
    let words = (cols.len() / 2).min(bytes.len() / LANES);
    if words == 0 {
        return;
    }
    // SAFETY: reads `4·words ≤ bytes.len()` bytes of `bytes` a word at a time (unaligned LDR is
    // allowed on M-profile cores) and writes the 8-byte slot `j & 1` of `words ≤ cols.len() / 2`
    // pairs of `cols` (STRD of an 8-aligned i64, 16 bytes a pair); the pointers and count are
    // the asm's own registers; no stack; flags clobbered (SUBS; SSUB16's GE bits).
    unsafe {
        core::arch::asm!(
            "2:",
            "ldr {x}, [{src}], #4",
            "sxtb16 {e}, {x}",
            "sxtb16 {o}, {x}, ror #8",
            "ssub16 {e}, {e}, {z}",
            "ssub16 {o}, {o}, {z}",
            "strd {e}, {o}, [{dst}], #16",
            "subs {n}, {n}, #1",
            "bne 2b",
            src = inout(reg) bytes.as_ptr() => _,
            dst = inout(reg) cols.as_mut_ptr().add(j & 1) => _,
            n = inout(reg) words => _,
            z = in(reg) z_pair,
            x = out(reg) _,
            e = out(reg) _,
            o = out(reg) _,
            options(nostack),
        );
    }
}

/// The columns of a block of `n` pixels of a 1×1 conv, `C_in` a multiple of 4, whose inputs
/// start at `first` in `input`, one every `step` bytes: each pixel's `C_in / 4` channel words
/// ([`widen_into`]); the tail words past them are the caller's (zero for the call). `false`,
/// with nothing written, unless every input lies inside `input`.
///
/// Why apart from [`column()`]: a 1×1 conv's patch is one run of bytes that always lies inside the
/// map, and most of the MCU model's dense layers are 1×1; the tap loop's tests and index
/// arithmetic cost more than the widening itself for their 12 to 64 channels.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn pointwise_columns(
    columns: &mut [i64],
    pair: usize,
    input: &[i8],
    first: usize,
    step: usize,
    cin: usize,
    n: usize,
    z_pair: u32,
) -> bool {
    let end = (n - 1)
        .checked_mul(step)
        .and_then(|last| first.checked_add(last)?.checked_add(cin));
    let Some(src) = end.and_then(|end| input.get(first..end)) else {
        return false;
    };
    let words = 2 * (cin / LANES);
    if n.div_ceil(2) * pair > columns.len() || words > pair {
        return false;
    }
    for (j, at) in (0..n).zip((0..).step_by(step)) {
        let p = (j / 2) * pair;
        widen_into(&mut columns[p..p + words], j, &src[at..at + cin], z_pair);
    }
    true
}

/// Slot `j` (0 or 1) of a pixel pair's interleaved column words straight from the input bytes,
/// for `C_in` a multiple of 4 (each word then holds 4 channels of one tap): the same words as
/// [`gather`] and [`word`] give for the patch centred on input column `x` of the rows whose
/// element offsets (of the frame's first column) are `rows` (`None`: outside the map).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn column(
    cols: &mut [i64],
    j: usize,
    input: &[i8],
    rows: &[Option<usize>],
    x: usize,
    (x0, in_w): (usize, usize),
    cin: usize,
    z_pair: u32,
) {
    let k = rows.len();
    let (half, per_tap) = (k / 2, cin / LANES);
    let mut at = 0;
    for &row in rows {
        // A patch row inside the map is `k·C_in` consecutive input bytes: one widening run.
        if let Some(row) = row {
            let whole = x.checked_sub(half).filter(|&left| left + k <= in_w);
            if let Some(left) = whole {
                let i = row + (left - x0) * cin;
                let dst = cols.get_mut(2 * at..2 * (at + k * per_tap));
                if let (Some(dst), Some(src)) = (dst, input.get(i..i + k * cin)) {
                    widen_into(dst, j, src, z_pair);
                    at += k * per_tap;
                    continue;
                }
            }
        }
        for kx in 0..k {
            let ix = (x + kx).wrapping_sub(half);
            let dst = cols.get_mut(2 * at..2 * (at + per_tap)).unwrap_or(&mut []);
            let src = match row {
                Some(row) if ix < in_w => {
                    let i = row + (ix - x0) * cin;
                    input.get(i..i + cin)
                }
                _ => None,
            };
            match src {
                Some(src) => widen_into(dst, j, src, z_pair),
                None => {
                    for d in dst.chunks_exact_mut(2) {
                        d[j & 1] = 0;
                    }
                }
            }
            at += per_tap;
        }
    }
    for d in cols
        .get_mut(2 * at..)
        .unwrap_or(&mut [])
        .chunks_exact_mut(2)
    {
        d[j & 1] = 0;
    }
}

/// One output channel's requantization constants, read from the blob once per block.
pub(super) struct Channel {
    bias: i32,
    rescale: Rescale,
}

impl Channel {
    #[inline(always)]
    fn of(params: &Params<'_>, o: usize) -> Channel {
        Channel::new(params.bias(o), params.multiplier(o), params.shift(o))
    }

    #[inline(always)]
    pub(super) fn new(bias: i32, multiplier: i32, shift: u8) -> Channel {
        Channel {
            bias,
            rescale: Rescale::new(multiplier, shift),
        }
    }

    /// [`requantize`]`(acc, M, n)`, exactly ([`Rescale`]'s short path where it applies).
    #[inline(always)]
    pub(super) fn scale(&self, acc: i32) -> i32 {
        self.rescale.apply(acc)
    }
}

/// One channel's outputs in a block: sum `k` (consecutive) goes to `dst[k·dst_step]`.
pub(super) struct Strided<'s, 'd> {
    sums: &'s [i32],
    dst: &'d mut [i8],
    dst_step: usize,
}

impl<'s, 'd> Strided<'s, 'd> {
    pub(super) fn new(sums: &'s [i32], dst: &'d mut [i8], dst_step: usize) -> Self {
        Strided {
            sums,
            dst,
            dst_step,
        }
    }

    /// `dst[k] = f(sum k, dst[k])` for every sum that has an output. Each output stage case is
    /// its own function: sharing one frame, the cases' register allocation spilled the plain
    /// case's constants too.
    #[inline(never)]
    fn each(self, f: impl Fn(i32, i8) -> i8) {
        strided_each(self.sums, self.dst, self.dst_step, f);
    }
}

/// `dst[k·step] = f(sums[k], dst[k·step])` for every sum whose output `dst` holds.
#[inline(always)]
fn strided_each(sums: &[i32], dst: &mut [i8], step: usize, f: impl Fn(i32, i8) -> i8) {
    let mut at = 0;
    for &acc in sums {
        crate::arch::keep_rolled();
        let Some(d) = dst.get_mut(at) else {
            break;
        };
        *d = f(acc, *d);
        at += step;
    }
}

/// A block's sums and outputs for [`Out::store_block`]: `C = stages.len()` channels.
struct Blocks<'b> {
    stages: &'b [Stage],
    sums: &'b [i32],
    block: usize,
    n: usize,
    dst: &'b mut [i8],
}

impl Blocks<'_> {
    /// `run(stage o, sums of channel o, dst[o..], C)` for each channel `o`: output `j` of
    /// channel `o` goes to `dst[j·C + o]`, and each channel's constants stay in registers for
    /// its pixels. Each case below is its own function (as [`Strided::each`]'s).
    #[inline(always)]
    fn channels(self, run: impl Fn(&Stage, &[i32], &mut [i8], usize)) {
        let step = self.stages.len();
        for (o, stage) in self.stages.iter().enumerate() {
            let sums = self
                .sums
                .get(o * self.block..o * self.block + self.n)
                .unwrap_or(&[]);
            let Some(dst) = self.dst.get_mut(o..) else {
                return;
            };
            run(stage, sums, dst, step);
        }
    }

    /// `dst[j·C + o] = f(stage o, sum j of channel o, dst[j·C + o])`.
    #[inline(never)]
    fn each(self, f: impl Fn(&Stage, i32, i8) -> i8) {
        self.channels(|stage, sums, dst, step| {
            strided_each(sums, dst, step, |acc, d| f(stage, acc, d));
        });
    }

    /// The plain case after ReLU, `dst = sat8(scale(acc + bias))`, the output stage of most
    /// outputs ([`saturated_run`]).
    #[inline(never)]
    #[cfg_attr(not(autoscaler_smlad), allow(unused_mut))]
    fn saturated(mut self) {
        #[cfg(autoscaler_smlad)]
        if self.asm_runs(None) {
            return;
        }
        self.channels(|stage, sums, dst, step| saturated_run(stage, None, sums, dst, step));
    }

    /// [`Blocks::saturated`] for a residual layer: `dst = sat8(scale(acc + bias) + term(dst))`
    /// with the block input's term from `table`.
    #[inline(never)]
    #[cfg_attr(not(autoscaler_smlad), allow(unused_mut))]
    fn residual_saturated(mut self, table: &ResidualTable) {
        #[cfg(autoscaler_smlad)]
        if self.asm_runs(Some(table)) {
            return;
        }
        self.channels(|stage, sums, dst, step| {
            saturated_run(stage, Some(table), sums, dst, step);
        });
    }

    /// Every channel's run by the asm loops ([`saturated_asm`], [`residual_asm`]) with one
    /// bounds check for the block, where [`saturated_run`] checks each channel's slices and
    /// run (about 12 instructions a channel and block); `false` (nothing written) if the
    /// block's runs do not all fit.
    #[cfg(autoscaler_smlad)]
    #[inline(always)]
    #[allow(unsafe_code)]
    fn asm_runs(&mut self, residual: Option<&ResidualTable>) -> bool {
        let (c, block, n) = (self.stages.len(), self.block, self.n);
        // Channel `o` reads `sums[o·block..o·block + n]` and writes `dst[o + j·C]`, `j < n`:
        // the last channel's are the furthest.
        let sums_fit = (c.wrapping_sub(1))
            .checked_mul(block)
            .and_then(|at| at.checked_add(n))
            .is_some_and(|end| end <= self.sums.len());
        let dst_fit = run_fits(n, c, self.dst.len().saturating_sub(c.wrapping_sub(1)));
        if c == 0 || n > block || !sums_fit || !dst_fit {
            return false;
        }
        let (sums, dst) = (self.sums.as_ptr(), self.dst.as_mut_ptr());
        for (o, stage) in self.stages.iter().enumerate() {
            // SAFETY: `n ≥ 1` (`run_fits`); channel `o`'s `n` sums from `o·block` and its `n`
            // outputs from `o` at stride `C` lie inside `sums` and `dst` (checked above).
            unsafe {
                let (sums, dst) = (sums.add(o * block), dst.add(o));
                match residual {
                    None => saturated_asm(stage, sums, dst, n, c),
                    Some(table) => residual_asm(stage, table, sums, dst, n, c),
                }
            }
        }
        true
    }
}

/// [`saturated_run`]'s portable loop.
#[inline(always)]
fn saturated_checked(
    stage: &Stage,
    residual: Option<&ResidualTable>,
    sums: &[i32],
    dst: &mut [i8],
    step: usize,
) {
    let mut at = 0;
    for &acc in sums {
        let Some(d) = dst.get_mut(at) else {
            break;
        };
        let v = stage.scale.apply(acc.saturating_add(stage.bias));
        let v = match residual {
            Some(table) => v.saturating_add(table.term(*d)),
            None => v,
        };
        *d = clamp_i8(v, -128);
        at += step;
    }
}

/// `dst[k·step] = sat8(scale(sums[k] + bias) + term(dst[k·step]))`, the term from `residual`
/// (none: 0), for every sum whose output `dst` holds.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn saturated_run(
    stage: &Stage,
    residual: Option<&ResidualTable>,
    sums: &[i32],
    dst: &mut [i8],
    step: usize,
) {
    saturated_checked(stage, residual, sums, dst, step);
}

/// Whether `n ≥ 1` outputs at stride `step` all fit in `len` bytes: output `k` goes to
/// `dst[k·step]`, so they need `(n − 1)·step + 1` (a block's always have them).
#[cfg(autoscaler_smlad)]
#[inline(always)]
fn run_fits(n: usize, step: usize, len: usize) -> bool {
    n != 0 && (n - 1).checked_mul(step).is_some_and(|last| last < len)
}

/// [`saturated_run`] on Armv7E-M: one asm loop over pairs of outputs, 7 instructions an
/// output (LDRD, then for each QADD, SMMLA, ASR, SSAT and the store; one stride add, the
/// count), where the compiled one took 11 with a bounds test per store and one output a pass
/// took 9. The same integers: QADD is `saturating_add`, SMMLA the high word of the product
/// plus the rounding term ([`ShortRescale::apply`]), SSAT #8 the clamp to int8. A residual
/// has a loop of its own ([`residual_run`]).
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
fn saturated_run(
    stage: &Stage,
    residual: Option<&ResidualTable>,
    sums: &[i32],
    dst: &mut [i8],
    step: usize,
) {
    let n = sums.len();
    if let Some(table) = residual {
        return residual_run(stage, table, sums, dst, step);
    }
    if !run_fits(n, step, dst.len()) {
        return saturated_checked(stage, None, sums, dst, step);
    }
    // SAFETY: `n ≥ 1` sums, and `n` outputs at stride `step` inside `dst` (`run_fits`).
    unsafe { saturated_asm(stage, sums.as_ptr(), dst.as_mut_ptr(), n, step) }
}

/// [`saturated_run`]'s asm loop on `n` sums from `sums` to `n` outputs from `dst`, stride
/// `step`.
///
/// # Safety
/// `n ≥ 1`; `sums` is valid for `n` reads of `i32` and `dst.add(k·step)` for a read and a
/// write for each `k < n`.
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
unsafe fn saturated_asm(stage: &Stage, sums: *const i32, dst: *mut i8, n: usize, step: usize) {
    let (multiplier, round, shift) = stage.scale.parts();
    unsafe {
        core::arch::asm!(
            "lsrs {n}, {n}, #1",
            "bcc 3f",
            "ldr {a}, [{sums}], #4",
            "qadd {a}, {a}, {bias}",
            "smmla {a}, {m}, {a}, {round}",
            "asr {a}, {a}, {shift}",
            "ssat {a}, #8, {a}",
            "strb {a}, [{dst}]",
            "add {dst}, {dst}, {step}",
            "3:",
            "beq 4f",
            "2:",
            "ldrd {a}, {b}, [{sums}], #8",
            "qadd {a}, {a}, {bias}",
            "qadd {b}, {b}, {bias}",
            "smmla {a}, {m}, {a}, {round}",
            "smmla {b}, {m}, {b}, {round}",
            "asr {a}, {a}, {shift}",
            "asr {b}, {b}, {shift}",
            "ssat {a}, #8, {a}",
            "ssat {b}, #8, {b}",
            "strb {a}, [{dst}]",
            "strb {b}, [{dst}, {step}]",
            "add {dst}, {dst}, {step}, lsl #1",
            "subs {n}, {n}, #1",
            "bne 2b",
            "4:",
            sums = inout(reg) sums => _,
            dst = inout(reg) dst => _,
            n = inout(reg) n => _,
            a = out(reg) _,
            b = out(reg) _,
            bias = in(reg) stage.bias,
            m = in(reg) multiplier,
            round = in(reg) round,
            shift = in(reg) shift,
            step = in(reg) step,
            options(nostack),
        );
    }
}

/// [`saturated_run`]'s loop with the block input's byte read before the store and its term
/// looked up (LDRB, LDRSH, QADD), two outputs a pass: 10 instructions an output, where the
/// compiled one took 16 and one output a pass 12.
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
fn residual_run(stage: &Stage, table: &ResidualTable, sums: &[i32], dst: &mut [i8], step: usize) {
    let n = sums.len();
    if !run_fits(n, step, dst.len()) {
        return saturated_checked(stage, Some(table), sums, dst, step);
    }
    // SAFETY: `n ≥ 1` sums, and `n` outputs at stride `step` inside `dst` (`run_fits`).
    unsafe { residual_asm(stage, table, sums.as_ptr(), dst.as_mut_ptr(), n, step) }
}

/// [`residual_run`]'s asm loop, on the terms of [`saturated_asm`].
///
/// # Safety
/// As [`saturated_asm`]'s.
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
unsafe fn residual_asm(
    stage: &Stage,
    table: &ResidualTable,
    sums: *const i32,
    dst: *mut i8,
    n: usize,
    step: usize,
) {
    let (multiplier, round, shift) = stage.scale.parts();
    // SAFETY: reads the `n ≥ 1` words at `sums` (one first when `n` is odd, then two a pass),
    // reads and writes `n` bytes from `dst` with stride `step` (the caller's contract), and
    // reads `table`'s 256 halfwords at an unsigned byte index (LDRB: 0..=255); pointers and
    // the count are the asm's own registers; no stack; flags clobbered (LSRS, SUBS; nothing
    // between LSRS and BEQ sets them, as in `saturated_asm`).
    unsafe {
        core::arch::asm!(
            "lsrs {n}, {n}, #1",
            "bcc 3f",
            "ldr {a}, [{sums}], #4",
            "qadd {a}, {a}, {bias}",
            "smmla {a}, {m}, {a}, {round}",
            "asr {a}, {a}, {shift}",
            "ldrb {t}, [{dst}]",
            "ldrsh {t}, [{table}, {t}, lsl #1]",
            "qadd {a}, {a}, {t}",
            "ssat {a}, #8, {a}",
            "strb {a}, [{dst}]",
            "add {dst}, {dst}, {step}",
            "3:",
            "beq 4f",
            "2:",
            "ldrd {a}, {b}, [{sums}], #8",
            "qadd {a}, {a}, {bias}",
            "smmla {a}, {m}, {a}, {round}",
            "asr {a}, {a}, {shift}",
            "ldrb {t}, [{dst}]",
            "ldrsh {t}, [{table}, {t}, lsl #1]",
            "qadd {a}, {a}, {t}",
            "ssat {a}, #8, {a}",
            "strb {a}, [{dst}]",
            "qadd {b}, {b}, {bias}",
            "smmla {b}, {m}, {b}, {round}",
            "asr {b}, {b}, {shift}",
            "ldrb {t}, [{dst}, {step}]",
            "ldrsh {t}, [{table}, {t}, lsl #1]",
            "qadd {b}, {b}, {t}",
            "ssat {b}, #8, {b}",
            "strb {b}, [{dst}, {step}]",
            "add {dst}, {dst}, {step}, lsl #1",
            "subs {n}, {n}, #1",
            "bne 2b",
            "4:",
            sums = inout(reg) sums => _,
            dst = inout(reg) dst => _,
            n = inout(reg) n => _,
            a = out(reg) _,
            b = out(reg) _,
            t = out(reg) _,
            bias = in(reg) stage.bias,
            m = in(reg) multiplier,
            round = in(reg) round,
            shift = in(reg) shift,
            step = in(reg) step,
            table = in(reg) table.halfwords(),
            options(nostack),
        );
    }
}

/// A residual layer's term `requantize(r − z_res, M_res, n_res)` for each of the 256 values of
/// the block input `r`, as i16, four to a word (term `b` in bits `16·(b mod 4)` of word
/// `b / 4`: in memory, halfword `b` of the table on a little-endian core), borrowed: from the
/// prepared memory of a prepared layer ([`prepare`]), else from words made once per conv call
/// ([`Out::residual_words`], 512 bytes of stack).
///
/// Why: the term depends on the input byte alone, and computed per output it kept a 64-bit
/// multiply, rounding and shift with their six constants in the output loop, which spilled them
/// on Cortex-M (33 instructions an output; 20 with the table).
#[derive(Clone, Copy)]
pub(super) struct ResidualTable<'t>(pub(super) &'t [i64; RESIDUAL_WORDS]);

/// Words of a [`ResidualTable`].
const RESIDUAL_WORDS: usize = 64;

impl ResidualTable<'_> {
    #[inline(always)]
    fn term(&self, r: i8) -> i32 {
        let b = usize::from(r as u8);
        i32::from((self.0[b / 4] >> (16 * (b % 4))) as i16)
    }

    /// Halfword `b` is term `b` where the core is little-endian (every Cortex-M this crate
    /// targets): what the asm output stage reads.
    #[cfg(autoscaler_smlad)]
    #[inline(always)]
    fn halfwords(&self) -> *const i16 {
        self.0.as_ptr().cast::<i16>()
    }
}

/// What every output of a layer shares in NUMERICS.md §8's output stage: `z_out`, the clamp's
/// lower end, and the residual term's constants.
pub(super) struct Out {
    z_out: i32,
    lo: i8,
    /// `(z_res, M_res, n_res, 2^(n_res − 1))` of a residual layer; the rounding term only when
    /// [`Out::residual`] may take the short path (`9 ≤ n_res ≤ 62`, `M_res ≥ 0`).
    residual: Option<(i32, i32, u8, Option<i64>)>,
}

impl Out {
    pub(super) fn of(layer: &Layer<'_>) -> Out {
        let rec = &layer.record;
        let (m, n) = (rec.residual_multiplier, rec.residual_shift);
        Out {
            z_out: i32::from(rec.output_zero),
            lo: if rec.relu { rec.output_zero } else { -128 },
            residual: rec
                .residual
                .then(|| (i32::from(rec.residual_zero), m, n, Out::round(m, n))),
        }
    }

    /// The rounding term `2^(n − 1)` where [`Out::residual`] takes the short path.
    fn round(m: i32, n: u8) -> Option<i64> {
        ((9..=62).contains(&n) && m >= 0).then(|| 1i64 << (n - 1))
    }

    /// [`requantize`]`(r − z_res, M_res, n_res)`, exactly: `|r − z_res| ≤ 255` and
    /// `0 ≤ M_res < 2³¹` keep `|(r − z_res)·M_res| < 2³⁹`, so for `n_res ≥ 9` the shifted sum
    /// fits `i32` and needs no clamp.
    #[inline(always)]
    fn residual(r: i8, (zero, m, n, round): (i32, i32, u8, Option<i64>)) -> i32 {
        let r = i32::from(r) - zero;
        match round {
            Some(round) => ((i64::from(r) * i64::from(m) + round) >> n) as i32,
            None => requantize(r, m, n),
        }
    }

    /// [`Out::store_to`] for every sum of `block`, in its own frame with each case's test done
    /// once: inlined into the kernel's loop nest, the output stage's constants were spilled to
    /// the stack and reloaded for every output.
    #[inline(never)]
    pub(super) fn store_strided(
        &self,
        ch: &Channel,
        residuals: Option<&ResidualTable>,
        block: Strided<'_, '_>,
    ) {
        let (z, lo, bias) = (self.z_out, self.lo, ch.bias);
        // `z_out` folded into the rescale's rounding term where it fits: the same integers,
        // since the unfolded sum cannot saturate then (`ShortRescale::plus`).
        let folded = ch.rescale.short().and_then(|scale| scale.plus(z));
        // After ReLU the calibrated range starts at 0, so `z_out = lo = −128` (NUMERICS.md §8)
        // and the clamp is the saturation alone: a literal bound drops the `max`.
        match (folded, self.residual, residuals) {
            (Some(scale), Some(_), Some(table)) if lo == -128 => {
                let stage = Stage { bias, scale };
                saturated_run(&stage, Some(table), block.sums, block.dst, block.dst_step);
            }
            (Some(scale), None, _) if lo == -128 => {
                saturated_run(
                    &Stage { bias, scale },
                    None,
                    block.sums,
                    block.dst,
                    block.dst_step,
                );
            }
            (Some(scale), Some(_), Some(table)) => block.each(move |acc, r| {
                let v = scale.apply(acc.saturating_add(bias));
                clamp_i8(v.saturating_add(table.term(r)), lo)
            }),
            (Some(scale), None, _) => {
                block.each(move |acc, _| clamp_i8(scale.apply(acc.saturating_add(bias)), lo))
            }
            _ => self.store_unfolded(ch, residuals, block),
        }
    }

    /// [`Out::store_strided`] where `z_out` cannot join the rounding term.
    #[inline(never)]
    fn store_unfolded(
        &self,
        ch: &Channel,
        residuals: Option<&ResidualTable>,
        block: Strided<'_, '_>,
    ) {
        let (z, lo, bias) = (self.z_out, self.lo, ch.bias);
        match (ch.rescale.short(), self.residual, residuals) {
            (Some(scale), Some(_), Some(table)) => block.each(move |acc, r| {
                let v = z.saturating_add(scale.apply(acc.saturating_add(bias)));
                clamp_i8(v.saturating_add(table.term(r)), lo)
            }),
            (Some(scale), None, _) => block.each(move |acc, _| {
                clamp_i8(z.saturating_add(scale.apply(acc.saturating_add(bias))), lo)
            }),
            (Some(scale), Some((zero, m, n, Some(round))), None) => block.each(move |acc, r| {
                let r = i64::from(i32::from(r) - zero) * i64::from(m) + round;
                let v = z.saturating_add(scale.apply(acc.saturating_add(bias)));
                clamp_i8(v.saturating_add((r >> n) as i32), lo)
            }),
            _ => block.each(move |acc, r| {
                let mut d = r;
                self.store_to(ch, acc, &mut d);
                d
            }),
        }
    }

    /// Every channel's [`Stage`] into `stages` (one per output channel), if each channel's
    /// rescale takes the short path and `z_out` folds into it, as for real layers (§8).
    pub(super) fn stages<'s>(
        &self,
        params: &Params<'_>,
        stages: &'s mut [Stage],
    ) -> Option<&'s [Stage]> {
        // By iterators over the parameter bytes, not `Channel::of` per index: its bounds test
        // per word was half of this set-up, which runs once per conv call (per strip row).
        let mut channels = params.channels();
        for stage in stages.iter_mut() {
            *stage = self.stage(channels.next()?)?;
        }
        Some(stages)
    }

    /// One channel's [`Stage`] from its `(bias, multiplier, shift)`, if its rescale takes the
    /// short path and `z_out` folds into it.
    #[inline(always)]
    fn stage(&self, (bias, multiplier, shift): (i32, i32, u8)) -> Option<Stage> {
        let scale = Rescale::new(multiplier, shift).short()?.plus(self.z_out)?;
        Some(Stage { bias, scale })
    }

    /// The output stage of a whole block: sum `j` of channel `o`, `sums[o·block + j]`, to
    /// `dst[j·C + o]` for the block's `n` pixels, with `stages` (one per channel, from
    /// [`Out::stages`]). The case (residual or not, clamp) is chosen once per block, each a
    /// loop nest of its own.
    pub(super) fn store_block(
        &self,
        stages: &[Stage],
        residuals: Option<&ResidualTable>,
        sums: &[i32],
        block: usize,
        n: usize,
        dst: &mut [i8],
    ) {
        let lo = self.lo;
        let blocks = Blocks {
            stages,
            sums,
            block,
            n,
            dst,
        };
        // After ReLU the calibrated range starts at 0, so `z_out = lo = −128` (NUMERICS.md §8)
        // and the clamp is the saturation alone: a literal bound drops the `max`.
        match (self.residual, residuals) {
            (None, _) if lo == -128 => blocks.saturated(),
            (None, _) => blocks
                .each(move |s, acc, _| clamp_i8(s.scale.apply(acc.saturating_add(s.bias)), lo)),
            (Some(_), Some(table)) if lo == -128 => blocks.residual_saturated(table),
            (Some(_), Some(table)) => blocks.each(move |s, acc, r| {
                let v = s.scale.apply(acc.saturating_add(s.bias));
                clamp_i8(v.saturating_add(table.term(r)), lo)
            }),
            (Some(residual), None) => blocks.each(move |s, acc, r| {
                let v = s.scale.apply(acc.saturating_add(s.bias));
                clamp_i8(v.saturating_add(Out::residual(r, residual)), lo)
            }),
        }
    }

    /// A residual layer's term for every block input byte, when each fits i16: the words of a
    /// [`ResidualTable`].
    pub(super) fn residual_words(&self) -> Option<[i64; RESIDUAL_WORDS]> {
        let residual = self.residual?;
        let mut words = [0i64; RESIDUAL_WORDS];
        for (k, word) in words.iter_mut().enumerate() {
            for j in 0..4 {
                let r = (4 * k + j) as u8 as i8;
                let term = i16::try_from(Out::residual(r, residual)).ok()?;
                *word |= i64::from(term as u16) << (16 * j);
            }
        }
        Some(words)
    }

    /// NUMERICS.md §8's requantization, residual and clamp of one output's sum `acc`, written
    /// to `d` (which holds the block input `r` of a residual layer, §9).
    #[inline(always)]
    pub(super) fn store_to(&self, ch: &Channel, acc: i32, d: &mut i8) {
        let mut v = self
            .z_out
            .saturating_add(ch.scale(acc.saturating_add(ch.bias)));
        if let Some(residual) = self.residual {
            v = v.saturating_add(Out::residual(*d, residual));
        }
        *d = clamp_i8(v, self.lo);
    }
}

#[cfg(test)]
mod tests {
    use super::{requantize, Channel, Out};

    #[test]
    fn short_requantization_path_is_exact() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let edges = [i32::MIN, i32::MIN + 1, -1, 0, 1, i32::MAX - 1, i32::MAX];
        for shift in 0..=64u8 {
            for m in [0, 1, 1 << 30, i32::MAX, -1, i32::MIN, (1 << 30) + 12345] {
                let ch = Channel::new(0, m, shift);
                for i in 0..2000 {
                    let acc = edges.get(i).copied().unwrap_or(next() as i32 >> (i % 31));
                    assert_eq!(
                        ch.scale(acc),
                        requantize(acc, m, shift),
                        "{acc} {m} {shift}"
                    );
                    // The output stage's fold of `z_out` into the rounding term.
                    for z in [-128, -1, 0, 1, 127] {
                        if let Some(folded) = ch.rescale.short().and_then(|s| s.plus(z)) {
                            assert_eq!(
                                folded.apply(acc),
                                z + requantize(acc, m, shift),
                                "{acc} {m} {shift} {z}"
                            );
                        }
                    }
                }
                for r in i8::MIN..=i8::MAX {
                    for zero in [-128, -1, 0, 5, 127] {
                        assert_eq!(
                            Out::residual(r, (zero, m, shift, Out::round(m, shift))),
                            requantize(i32::from(r) - zero, m, shift),
                            "{r} {zero} {m} {shift}"
                        );
                    }
                }
            }
        }
    }
}
