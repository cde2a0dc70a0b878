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
//! at no more than 16 loads per basic block.
//!
//! Layouts (one word = 4 taps of the `[ky][kx][ci]` patch order, taps `4k, 4k + 2, 4k + 1,
//! 4k + 3` in bits `0..16, 16..32, 32..48, 48..64`, zero past the layer's taps; the order is
//! SXTB16's, which widens bytes 0 and 2, then 1 and 3, of a loaded word, and since weights and
//! columns share it every dot product is unchanged):
//! - weights, widened from the blob's int8 filters once a call, or once a block for a layer
//!   wider than the buffer ([`pack_pair`], [`FILTER_WORDS`]; nothing of them is prepared, so
//!   they stay in flash on a microcontroller): channel pair `q` (channels `2q`,
//!   `2q + 1`; a missing last channel is zeros, or on Armv7E-M the first's taps, whose sums are
//!   never stored) is `2·W` words, word `2k + j` holding word `k` of channel `2q + j` (`W` =
//!   padded taps / 4);
//! - im2col columns, per block: pixel pair `r` likewise, word `2k + j` holding word `k` of
//!   pixel `2r + j`'s patch `x − z_in` (built from 4 input bytes at a time when `C_in` is a
//!   multiple of 4, through the portable `gather` otherwise).
//!
//! Same integers as the other kernels (NUMERICS.md §8): every product is an exact i16 × i16 and
//! the i32 sums cannot overflow for `k·k·C_in ≤ 1152` ([`MAX_TAPS`]). The output stage takes
//! exact short paths through the requantization where its operands allow ([`Channel::scale`],
//! [`Out::residual`]).

mod columns;

use columns::{column, pointwise_columns, rgb_column, Pointwise, Source, RGB_PATCH};

use super::kernel::{Call, Kernel};
use super::output::{Channel, Out, ResidualTable, Stage, Strided, RESIDUAL_WORDS, STAGE_WORDS};
use super::{ConvDims, Frame, Im2col, Maps, Params, PreparedLayer, PATCH};

use crate::error::{ensure, internal, Error};
use crate::format::{Layer, LayerKind};
use crate::map::Rect;

/// Taps per word.
const LANES: usize = 4;

/// Most taps (padded) a layer may have here: half the portable kernels' [`PATCH`], 3×3 up to
/// 128 input channels. Wider layers run [`ConvKernel::Block8`](super::ConvKernel::Block8).
const MAX_TAPS: usize = PATCH / 2;

/// Accumulators per block: 8 pixels of 64 channels, 4 pixels of 128, 2 of 256 (the blob's
/// most); 2 KiB of stack.
const ACCUMULATORS: usize = 512;

/// The fewest im2col column words a block has ([`WORK_WORDS`]): two maximal patches, so every
/// block holds at least one pixel pair. 4.5 KiB of stack, plus 2.25 KiB for one pixel's i16
/// patch.
///
/// Four (16 pixels of a 3×3 layer of 32 channels, not 8) cost 4.5 KiB more stack for 0.2 %
/// fewer instructions on the MCU model and 1.3 % on single (M7, issue 38).
const COLUMNS: usize = 2 * MAX_TAPS / LANES;

/// Widened filter words ([`pack_pair`]) a conv call keeps: every channel pair of a layer of up
/// to 9,216 weights (a 3×3 layer of 32 channels, or 64 → 64 1×1), widened once a call, or
/// one pair of a wider layer (two maximal patches), widened once a block. 18 KiB.
const FILTER_WORDS: usize = 8 * MAX_TAPS / LANES;

/// The words a call splits between its widened filters and its block's columns: at least
/// [`COLUMNS`] of columns; where the filters take one pair, the rest are columns too (a 3×3
/// layer of 64 channels then has blocks of 8 pixels, not 4: each widened pair serves twice the
/// pixel pairs). 22.5 KiB.
const WORK_WORDS: usize = COLUMNS + FILTER_WORDS;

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

/// Words [`prepare`] writes for `layer`: for a residual layer a flag word and its
/// [`ResidualTable`] ([`RESIDUAL_WORDS`]); then a flag word and every channel's [`Stage`]
/// ([`STAGE_WORDS`] each). `None` when the kernel runs no dense loop for it (depthwise).
///
/// No filters: the loop reads them from the blob, where they stay (in flash on a
/// microcontroller), and widens one channel pair per block ([`pack_pair`]).
fn prepared_words(layer: &Layer<'_>) -> Option<usize> {
    geometry(layer)?;
    Some(residual_words_of(layer) + stage_words(layer))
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

/// A layer's prepared stages (after its residual table in `prepared`), if [`Out::stages`] made
/// them at prepare time: the flag word is 1.
fn prepared_stages<'p>(prepared: &'p [i64], layer: &Layer<'_>) -> Option<&'p [[i64; STAGE_WORDS]]> {
    match prepared.get(residual_words_of(layer)..)? {
        [1, words @ ..] => Some(words.as_chunks::<STAGE_WORDS>().0),
        _ => None,
    }
}

/// A residual layer's prepared [`ResidualTable`] (the first words of `prepared`), if it has
/// one: the flag word is 1 where every term fits i16 ([`Out::residual_words`]).
fn prepared_residuals<'p>(prepared: &'p [i64], layer: &Layer<'_>) -> Option<ResidualTable<'p>> {
    if !layer.record.residual {
        return None;
    }
    match prepared {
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

/// Channel pair `q`'s interleaved filter words into `dst` (`2·padded/4` words), widened from
/// the blob's int8 filters.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn pack_pair(layer: &Layer<'_>, taps: usize, q: usize, dst: &mut [i64]) {
    pack_pair_words(layer, taps, q, dst);
}

/// [`pack_pair`]'s words, one tap at a time (zero past the filter and for a missing channel).
fn pack_pair_words(layer: &Layer<'_>, taps: usize, q: usize, dst: &mut [i64]) {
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

/// [`pack_pair`] on Armv7E-M: each word of 4 taps of both channels by two LDR (unaligned
/// where the filter falls), four SXTB16 (plain and `ror #8`: the module doc's lane order) and
/// one STM, two words a pass; the round-up tail word (`taps % 4` taps) as the portable
/// [`pack_pair_words`] makes it. A missing last channel (odd `C_out`) repeats the first's
/// taps: its sums are never stored. 8.5 instructions per word pair, where the compiled
/// element loop took about 60.
///
/// Why per call (or per block) and not prepared once: the filters then stay in the blob (in
/// flash on a microcontroller), where the prepared form was twice their bytes in RAM (125,744
/// B for the MCU model). Widened once a call, a layer's pairs serve a whole strip or tile
/// (2.5 % more instructions for the MCU model on the M7, 1.9 % for single, issue 38); widened
/// per block, one pair serves the block's pixel pairs only (up to 8: 9.7 % of [`dot2x2`]'s 11
/// instructions per word and pixel pair; single then ran 0.96 instructions per MAC, not 0.90).
#[cfg(autoscaler_smlad)]
#[inline(never)]
#[allow(unsafe_code)]
fn pack_pair(layer: &Layer<'_>, taps: usize, q: usize, dst: &mut [i64]) {
    let cout = usize::from(layer.record.out_channels);
    let weights = layer.weight_bytes();
    let (first, second) = (2 * q, (2 * q + 1).min(cout.saturating_sub(1)));
    let filter = |o: usize| weights.get(o * taps..(o + 1) * taps);
    let whole = taps / LANES;
    let padded = taps.div_ceil(LANES);
    let (Some(a), Some(b)) = (filter(first), filter(second)) else {
        return pack_pair_words(layer, taps, q, dst);
    };
    if dst.len() < 2 * padded {
        return pack_pair_words(layer, taps, q, dst);
    }
    macro_rules! word_pair {
        () => {
            concat!(
                "ldr r0, [{a}], #4\n",
                "ldr r2, [{b}], #4\n",
                "sxtb16 r1, r0, ror #8\n",
                "sxtb16 r0, r0\n",
                "sxtb16 r3, r2, ror #8\n",
                "sxtb16 r2, r2\n",
                "stm {d}!, {{r0, r1, r2, r3}}\n",
            )
        };
    }
    let (mut ap, mut bp, mut dp) = (a.as_ptr(), b.as_ptr(), dst.as_mut_ptr());
    if whole >= 2 {
        // SAFETY: reads `4·2·(whole / 2) ≤ taps` bytes from each of `a` and `b` (unaligned LDR
        // is allowed on M-profile cores) and writes `2·2·(whole / 2) ≤ dst.len()` words of
        // `dst` (STM to an 8-aligned i64 slice), advancing the pointers past them; r0–r3 and
        // the count are clobbered; no stack; flags clobbered (SUBS).
        unsafe {
            crate::arch::counted_loop!(
                [word_pair!(), word_pair!()],
                keep [a = ap, b = bp, d = dp],
                count whole / 2,
                clobber ["r0", "r1", "r2", "r3"],
                options(nostack),
            );
        }
    }
    if whole % 2 == 1 {
        // SAFETY: as above, for one more word of each (`4·whole ≤ taps` bytes in all).
        unsafe {
            crate::arch::thumb_asm!(
                [word_pair!()],
                advance [a = ap, b = bp, d = dp],
                clobber ["r0", "r1", "r2", "r3"],
                options(nostack),
            );
        }
    }
    if whole < padded {
        let tap = |f: &[u8], i: usize| f.get(i).map_or(0, |&v| i16::from(v as i8));
        let i = LANES * whole;
        let of = |f: &[u8]| word([tap(f, i), tap(f, i + 1), tap(f, i + 2), tap(f, i + 3)]);
        if let Some(pair) = dst.get_mut(2 * whole..2 * whole + 2) {
            pair[0] = of(a);
            pair[1] = of(b);
        }
    }
}

/// Writes `layer`'s prepared words into `dst` (exactly [`prepared_words`] long): its residual
/// table and output stages; `false` if the kernel prepares nothing for it.
fn prepare(layer: &Layer<'_>, dst: &mut [i64]) -> bool {
    let Some(n) = prepared_words(layer) else {
        return false;
    };
    if dst.len() != n {
        return false;
    }
    let (residual, stages) = dst.split_at_mut(residual_words_of(layer));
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
            crate::arch::thumb_asm!(
                [$($step,)+],
                update [w = wp => $w_end, p = pp => $p_end],
                keep [s0 = s0, s1 = s1, s2 = s2, s3 = s3],
                scratch [a0, a1],
                clobber ["r0", "r1", "r2", "r3"],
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

/// A conv call's working arrays: one pixel's i16 patch, the widened filters (a layer's or one
/// channel pair's) and a block's im2col columns ([`WORK_WORDS`]) and the block's accumulators
/// (27 KiB), and the output stages (4 KiB).
///
/// Why they outlive a call: zeroing them, which safe Rust does for every stack array, was a
/// `memset` of 8,960 bytes per call, about 1 % of the MCU model's instructions on the M7 with
/// one call per op and strip (`tests/firmware/profile.sh`). Nothing is read before this call
/// wrote it, except the patch's round-up tail, which [`rows`] zeroes.
pub(crate) struct Buffers {
    patch: [i16; MAX_TAPS],
    work: [i64; WORK_WORDS],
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
            work: [0; WORK_WORDS],
            sums: [0; ACCUMULATORS],
            stages: [Stage::ZERO; MAX_CHANNELS],
        }
    }
}

/// Output channels a layer may have (FORMAT.md: at most 256).
const MAX_CHANNELS: usize = 256;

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
    fn run(self, call: Call<'_, '_>, region: &Rect) -> Result<bool, Error> {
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
) -> Result<bool, Error> {
    let Some(n) = prepared_words(call.layer) else {
        return Ok(false);
    };
    // The prepared words (residual table, stages) where they are this kernel's form of the
    // layer; made per call otherwise.
    let prepared = (prepared.0.len() == n).then_some(prepared.0);
    match buffers {
        Some(buffers) => buffered_rows(call, prepared, output, region, buffers),
        None => with_buffers(call, prepared, output, region),
    }
}

/// [`conv`]'s run path (the run's buffers) in a frame of its own: inlined into the engine's op
/// dispatch, the im2col loop's register allocation changed with unrelated edits to other ops.
#[inline(never)]
fn buffered_rows(
    call: &Shared<'_, '_, '_>,
    prepared: Option<&[i64]>,
    output: &mut [i8],
    region: &Rect,
    buffers: &mut Buffers,
) -> Result<bool, Error> {
    rows(call, output, region, prepared, buffers)
}

/// [`conv`] on buffers of its own frame (31 KiB more stack, in this frame only).
#[inline(never)]
fn with_buffers(
    call: &Shared<'_, '_, '_>,
    prepared: Option<&[i64]>,
    output: &mut [i8],
    region: &Rect,
) -> Result<bool, Error> {
    let mut buffers = Buffers::new();
    rows(call, output, region, prepared, &mut buffers)
}

/// Every block of up to 16 pixels of `region`, row by row: gather the im2col columns, widen
/// each channel pair's filters from the blob ([`pack_pair`]) and run it against every pixel
/// pair into the block's accumulators, then the output stage one channel at a time. `false` (nothing written) for a layer it does not take;
/// [`Error::Internal`] if a bound its buffers' sizing guarantees fails past the first block.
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
    prepared: Option<&[i64]>,
    buffers: &mut Buffers,
) -> Result<bool, Error> {
    let Some((kernel, taps, padded)) = geometry(call.layer) else {
        return Ok(false);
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
    // A layer whose widened pairs all fit [`FILTER_WORDS`] is widened once a call, not once a
    // block (most of the MCU model's 1×1 layers: a call is a strip of a row or a tile); the
    // work words past the filters hold the columns.
    let pairs = cout.div_ceil(2);
    let whole_layer = pairs * pair <= FILTER_WORDS;
    let filter_words = if whole_layer { pairs * pair } else { pair };
    let block = (WORK_WORDS.saturating_sub(filter_words) / words)
        .min(16)
        .min(ACCUMULATORS / cout.next_multiple_of(2))
        & !1;
    if block == 0 {
        return Ok(false);
    }
    let params = Params::of(call.layer);
    let out = Out::of(call.layer);
    // Prepared: read where `prepare` put it, where making it is 256 requantizations per call
    // (and 512 bytes of this frame, which the prepared path then does not have).
    let made;
    let residuals = match prepared {
        Some(all) => prepared_residuals(all, call.layer),
        None => {
            made = out.residual_words();
            made.as_ref().map(ResidualTable)
        }
    };
    let z_in = i16::from(rec.input_zero);
    let stride = call.dims.stride;
    let Buffers {
        patch,
        work,
        sums,
        stages,
    } = buffers;
    let (filters, columns) = work.split_at_mut(filter_words.min(WORK_WORDS));
    // Every channel's constants once per call, where all fold (`Out::stages`; prepared, they
    // are copied: making them was about 1 % of the MCU model's instructions on the M7); per
    // block and channel otherwise.
    let stages = call_stages(
        call.layer,
        &out,
        &params,
        prepared,
        stages.get_mut(..cout).unwrap_or(&mut []),
    );
    if whole_layer {
        for (q, w) in filters.chunks_exact_mut(pair).take(pairs).enumerate() {
            pack_pair(call.layer, taps, q, w);
        }
    }
    // `gather` writes the taps, not the round-up tail, which must be a zero tap.
    patch.get_mut(taps..padded).unwrap_or(&mut []).fill(0);
    // `rgb_column`'s patch bytes; its round-up tail stays `z_in` (a zero tap) for the call.
    let mut rgb = [rec.input_zero; RGB_PATCH];
    let z_pair = u32::from(z_in as u16) * 0x1_0001;
    let im2col = Im2col {
        input: call.input,
        frame: call.in_frame,
        map_w: call.dims.in_w,
        map_h: call.dims.in_h,
        cin,
        z: z_in,
        kernel,
        half: kernel / 2,
    };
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
        let src = Source {
            input: call.input,
            rows: in_rows,
            x0: call.in_frame.x0,
            in_w: call.dims.in_w,
            z_pair,
        };
        let mut x = region.x.start;
        while x < region.x.end {
            let n = block.min(region.x.end - x);
            let pointwise = match in_rows {
                [Some(row)] if cin % LANES == 0 => {
                    let first =
                        row.wrapping_add((stride * x).wrapping_sub(src.x0).wrapping_mul(cin));
                    let run = Pointwise {
                        first,
                        step: stride * cin,
                        cin,
                        n,
                    };
                    pointwise_columns(columns, pair, call.input, run, z_pair)
                }
                _ => false,
            };
            for j in (0..n).filter(|_| !pointwise) {
                let cols = &mut columns[(j / 2) * pair..(j / 2 + 1) * pair];
                let (ix, iy) = (stride * (x + j), stride * y);
                if cin % LANES == 0 {
                    column(cols, j & 1, &src, ix, cin)?;
                    continue;
                }
                if kernel == 3 && cin == 3 && padded == RGB_PATCH {
                    rgb_column(cols, j & 1, &src, ix, &mut rgb)?;
                    continue;
                }
                let p = &mut patch[..padded];
                im2col.gather(p, ix, iy);
                for (d, v) in cols.chunks_exact_mut(2).zip(p.chunks_exact(LANES)) {
                    d[j % 2] = word([v[0], v[1], v[2], v[3]]);
                }
            }
            let cols = &columns[..n.div_ceil(2) * pair];
            // The filter words and every pair's sums tested once a block, not once a pair.
            ensure(filters.len() >= pair && sums.len() >= pairs * 2 * block)?;
            let each = sums.chunks_exact_mut(2 * block).take(pairs).enumerate();
            if whole_layer {
                for ((_, sums), w) in each.zip(filters.chunks_exact(pair)) {
                    channel_pair(w, cols, sums);
                }
            } else {
                let w = &mut filters[..pair];
                for (q, sums) in each {
                    pack_pair(call.layer, taps, q, w);
                    channel_pair(w, cols, sums);
                }
            }
            let at = row_at + (x - region.x.start) * cout;
            let Some(dst) = output.get_mut(at..at + n * cout) else {
                return Err(internal());
            };
            if let Some(stages) = stages {
                out.store_block(stages, residuals.as_ref(), sums, block, n, dst)?;
                x += n;
                continue;
            }
            for o in 0..cout {
                let ch = Channel::of(&params, o);
                let sums = sums.get(o * block..o * block + n).ok_or_else(internal)?;
                let dst = dst.get_mut(o..).ok_or_else(internal)?;
                out.store_strided(&ch, residuals.as_ref(), Strided::new(sums, dst, cout));
            }
            x += n;
        }
    }
    Ok(true)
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
