//! The blocked forms of NUMERICS.md §8's output stage that the Cortex-M kernels share (the
//! dense [`super::ConvKernel::Pairs`] loop and the depthwise loop every kernel runs): a
//! block's i32 sums, channel by channel, to int8 outputs at a stride, with exact short paths
//! through the requantization where its operands allow ([`Channel::scale`],
//! [`Out::residual`]), a residual layer's term looked up per block-input byte
//! ([`ResidualTable`]), and on Armv7E-M the SMLAD-era asm loops of each.

use crate::error::{ensure, Error};
use crate::numerics::{clamp_i8, requantize, Rescale, ShortRescale};

use crate::format::Layer;

use super::Params;

/// Words of one prepared [`Stage`].
pub(super) const STAGE_WORDS: usize = 2;
/// One output channel's output stage with `z_out` folded into the rescale
/// ([`ShortRescale::plus`]): `v = scale(acc + bias)` is `z_out + rq(acc + bias, M, n)`.
#[derive(Clone, Copy)]
pub(super) struct Stage {
    bias: i32,
    scale: ShortRescale,
}

impl Stage {
    pub(super) const ZERO: Stage = Stage {
        bias: 0,
        scale: ShortRescale::ZERO,
    };

    /// As prepared memory holds it (`pairs::prepared_stages`): bias and multiplier, then the
    /// rounding term and shift, each pair low word first.
    pub(super) fn words(&self) -> [i64; STAGE_WORDS] {
        let (multiplier, round, shift) = self.scale.parts();
        let pair = |lo: i32, hi: u32| (u64::from(lo as u32) | (u64::from(hi) << 32)) as i64;
        [pair(self.bias, multiplier as u32), pair(round, shift)]
    }

    /// `(bias, M, rounding term, shift)`: the stage as four lanes of a channel-vector loop
    /// holds it ([`Stage::from_lanes`]).
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    pub(super) fn lanes(&self) -> [i32; 4] {
        let (multiplier, round, shift) = self.scale.parts();
        [self.bias, multiplier, round, shift as i32]
    }

    /// The stage [`Stage::lanes`] wrote.
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[inline(always)]
    pub(super) fn from_lanes([bias, multiplier, round, shift]: [i32; 4]) -> Stage {
        Stage {
            bias,
            scale: ShortRescale::from_parts(multiplier, round, shift as u32),
        }
    }

    /// `scale(acc + bias)`: the output before the residual term and the clamp.
    #[inline(always)]
    pub(super) fn apply(&self, acc: i32) -> i32 {
        self.scale.apply(acc.saturating_add(self.bias))
    }

    /// The stage [`Stage::words`] wrote.
    #[inline(always)]
    pub(super) fn from_words([a, b]: &[i64; STAGE_WORDS]) -> Stage {
        Stage {
            bias: *a as i32,
            scale: ShortRescale::from_parts((*a >> 32) as i32, *b as i32, (*b >> 32) as u32),
        }
    }
}

/// One output channel's requantization constants, read from the blob once per block.
pub(super) struct Channel {
    bias: i32,
    rescale: Rescale,
}

impl Channel {
    #[inline(always)]
    pub(super) fn of(params: &Params<'_>, o: usize) -> Channel {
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

impl<'b> Blocks<'b> {
    /// The block of `n ≤ block` pixels whose channel `o` has its sums at `sums[o·block..]` and
    /// its outputs at `dst[j·C + o]`.
    ///
    /// # Errors
    /// [`Error::Internal`] unless every channel's sums and outputs are inside `sums` and `dst`
    /// (the kernel's block sizing guarantees it).
    #[track_caller]
    fn new(
        stages: &'b [Stage],
        sums: &'b [i32],
        block: usize,
        n: usize,
        dst: &'b mut [i8],
    ) -> Result<Self, Error> {
        let c = stages.len();
        let last_sum = c
            .saturating_sub(1)
            .checked_mul(block)
            .and_then(|at| at.checked_add(n));
        ensure(n <= block && last_sum.is_some_and(|end| end <= sums.len()))?;
        ensure(n.checked_mul(c).is_some_and(|len| len <= dst.len()))?;
        Ok(Blocks {
            stages,
            sums,
            block,
            n,
            dst,
        })
    }

    /// `run(stage o, sums of channel o, dst[o..], C)` for each channel `o`: output `j` of
    /// channel `o` goes to `dst[j·C + o]`, and each channel's constants stay in registers for
    /// its pixels. Each case below is its own function (as [`Strided::each`]'s).
    #[inline(always)]
    fn channels(self, run: impl Fn(&Stage, &[i32], &mut [i8], usize)) {
        let step = self.stages.len();
        for (o, stage) in self.stages.iter().enumerate() {
            let sums = self.sums.get(o * self.block..o * self.block + self.n);
            // Both inside: [`Blocks::new`] tested the last channel's.
            match (sums, self.dst.get_mut(o..)) {
                (Some(sums), Some(dst)) => run(stage, sums, dst, step),
                _ => debug_assert!(false, "a block's bounds failed after Blocks::new"),
            }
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

/// `dst[k·step] = sat8(scale(sums[k] + bias) + term(dst[k·step]))`, the term from `residual`
/// (none: 0), for every sum whose output `dst` holds: [`saturated_run`]'s portable loop.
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

// Off Armv7E-M there is no asm loop to check the slices for: the portable loop is the run.
#[cfg(not(autoscaler_smlad))]
use saturated_checked as saturated_run;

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

/// The frame of [`saturated_asm`] and [`residual_asm`]: with `n` odd, one output (its sum
/// loaded, saturated-added to the bias and rescaled, then `odd`, then stored at `dst`), and
/// then two a pass (`pair` on the sums loaded into `a` and `b`, storing both); `n` is halved
/// by LSRS, whose carry and zero flags pick the paths. `scratch` and `read` are the block's
/// operands besides the stage's.
#[cfg(autoscaler_smlad)]
macro_rules! output_pairs {
    (
        ($stage:expr, $sums:expr, $dst:expr, $n:expr, $step:expr),
        odd: [$($odd:literal),* $(,)?],
        pair: [$($pair:expr),* $(,)?],
        scratch [$($scratch:ident),*],
        read [$($name:ident = $value:expr),*],
    ) => {{
        let (multiplier, round, shift) = $stage.scale.parts();
        crate::arch::thumb_asm!(
            [
                "lsrs {n}, {n}, #1",
                "bcc 3f",
                "ldr {a}, [{sums}], #4",
                "qadd {a}, {a}, {bias}",
                "smmla {a}, {m}, {a}, {round}",
                "asr {a}, {a}, {shift}",
                $($odd,)*
                "strb {a}, [{dst}]",
                "add {dst}, {dst}, {step}",
                "3:",
                "beq 4f",
                "2:",
                "ldrd {a}, {b}, [{sums}], #8",
                $($pair,)*
                "add {dst}, {dst}, {step}, lsl #1",
                "subs {n}, {n}, #1",
                "bne 2b",
                "4:",
            ],
            advance [sums = $sums, dst = $dst],
            count $n,
            scratch [a, b, $($scratch),*],
            read [
                bias = $stage.bias,
                m = multiplier,
                round = round,
                shift = shift,
                step = $step,
                $($name = $value),*
            ],
            options(nostack),
        )
    }};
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
    unsafe {
        output_pairs!(
            (stage, sums, dst, n, step),
            odd: ["ssat {a}, #8, {a}"],
            pair: [
                "qadd {a}, {a}, {bias}",
                "qadd {b}, {b}, {bias}",
                crate::numerics::short_rescale_pair!(),
                "strb {a}, [{dst}]",
                "strb {b}, [{dst}, {step}]",
            ],
            scratch [],
            read [],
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
    // SAFETY: reads the `n ≥ 1` words at `sums` (one first when `n` is odd, then two a pass),
    // reads and writes `n` bytes from `dst` with stride `step` (the caller's contract), and
    // reads `table`'s 256 halfwords at an unsigned byte index (LDRB: 0..=255); pointers and
    // the count are the asm's own registers; no stack; flags clobbered (LSRS, SUBS; nothing
    // between LSRS and BEQ sets them, as in `saturated_asm`).
    unsafe {
        output_pairs!(
            (stage, sums, dst, n, step),
            odd: [
                "ldrb {t}, [{dst}]",
                "ldrsh {t}, [{table}, {t}, lsl #1]",
                "qadd {a}, {a}, {t}",
                "ssat {a}, #8, {a}",
            ],
            pair: [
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
            ],
            scratch [t],
            read [table = table.halfwords()],
        );
    }
}

/// A residual layer's term `requantize(r − z_res, M_res, n_res)` for each of the 256 values of
/// the block input `r`, as i16, four to a word (term `b` in bits `16·(b mod 4)` of word
/// `b / 4`: in memory, halfword `b` of the table on a little-endian core), borrowed: from the
/// prepared memory of a prepared layer (the Pairs kernel's `prepare`), else from words made once per conv call
/// ([`Out::residual_words`], 512 bytes of stack).
///
/// Why: the term depends on the input byte alone, and computed per output it kept a 64-bit
/// multiply, rounding and shift with their six constants in the output loop, which spilled them
/// on Cortex-M (33 instructions an output; 20 with the table).
#[derive(Clone, Copy)]
pub(super) struct ResidualTable<'t>(pub(super) &'t [i64; RESIDUAL_WORDS]);

/// Words of a [`ResidualTable`].
pub(super) const RESIDUAL_WORDS: usize = 64;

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

/// A residual layer's term where [`Out::residual`] takes its short path, in the form a
/// channel-vector loop runs it lane by lane.
#[derive(Clone, Copy)]
pub(super) struct ShortResidual {
    zero: i32,
    m: i32,
    n: u8,
    round: i64,
}

impl ShortResidual {
    /// `requantize(r − z_res, M_res, n_res)`, exactly ([`Out::residual`]).
    #[inline(always)]
    pub(super) fn term(&self, r: i8) -> i32 {
        ((i64::from(i32::from(r) - self.zero) * i64::from(self.m) + self.round) >> self.n) as i32
    }
}

/// [`Out::lanes`]: the output stage's layer-wide part for a channel-vector loop.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[derive(Clone, Copy)]
pub(super) struct OutLanes {
    /// The clamp's lower end (`z_out` after ReLU, −128 without).
    pub(super) lo: i8,
    /// The residual term, for a residual layer.
    pub(super) residual: Option<ShortResidual>,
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
        match round {
            Some(round) => ShortResidual { zero, m, n, round }.term(r),
            None => requantize(i32::from(r) - zero, m, n),
        }
    }

    /// What a channel-vector loop needs of the output stage — the clamp's lower end and the
    /// residual term's short form — or `None` where the residual term cannot take the short
    /// path ([`Out::residual`]), which such a loop does not run.
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    pub(super) fn lanes(&self) -> Option<OutLanes> {
        let residual = match self.residual {
            None => None,
            Some((zero, m, n, round)) => Some(ShortResidual {
                zero,
                m,
                n,
                round: round?,
            }),
        };
        Some(OutLanes {
            lo: self.lo,
            residual,
        })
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
    pub(super) fn stage(&self, (bias, multiplier, shift): (i32, i32, u8)) -> Option<Stage> {
        let scale = Rescale::new(multiplier, shift).short()?.plus(self.z_out)?;
        Some(Stage { bias, scale })
    }

    /// The output stage of a whole block: sum `j` of channel `o`, `sums[o·block + j]`, to
    /// `dst[j·C + o]` for the block's `n` pixels, with `stages` (one per channel, from
    /// [`Out::stages`]). The case (residual or not, clamp) is chosen once per block, each a
    /// loop nest of its own.
    ///
    /// # Errors
    /// [`Error::Internal`] if a channel's sums or outputs lie outside `sums` or `dst`
    /// ([`Blocks::new`]).
    #[track_caller]
    pub(super) fn store_block(
        &self,
        stages: &[Stage],
        residuals: Option<&ResidualTable>,
        sums: &[i32],
        block: usize,
        n: usize,
        dst: &mut [i8],
    ) -> Result<(), Error> {
        let lo = self.lo;
        let blocks = Blocks::new(stages, sums, block, n, dst)?;
        // After ReLU the calibrated range starts at 0, so `z_out = lo = −128` (NUMERICS.md §8)
        // and the clamp is the saturation alone: a literal bound drops the `max`.
        match (self.residual, residuals) {
            (None, _) if lo == -128 => blocks.saturated(),
            (None, _) => blocks.each(move |s, acc, _| clamp_i8(s.apply(acc), lo)),
            (Some(_), Some(table)) if lo == -128 => blocks.residual_saturated(table),
            (Some(_), Some(table)) => blocks.each(move |s, acc, r| {
                let v = s.apply(acc);
                clamp_i8(v.saturating_add(table.term(r)), lo)
            }),
            (Some(residual), None) => blocks.each(move |s, acc, r| {
                let v = s.apply(acc);
                clamp_i8(v.saturating_add(Out::residual(r, residual)), lo)
            }),
        }
        Ok(())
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
        let mut next = crate::test_rng::xorshift(0x2545_f491_4f6c_dd1du64);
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
