//! NUMERICS.md §8, the output stage's integer rules: single-rounding requantization
//! ([`requantize`], and [`Rescale`] for one `(M, n)` applied to many sums), the clamp to int8,
//! and the converter's real-to-`(M, n)` conversion.

/// Single-rounding requantization `rq(x, M, n) = ((x as i64)·M + 2ⁿ⁻¹) >> n` (NUMERICS.md §8).
///
/// The shift is arithmetic, so ties round towards +∞ (CMSIS-NN `CMSIS_NN_USE_SINGLE_ROUNDING`).
/// The exact result can exceed `i32` only for multipliers far above 1; it is saturated to `i32`,
/// which leaves every later clamp to int8 unchanged. A `shift` of 0 is treated as "no rounding
/// term" and a shift above 63 as 63, so the function is total (valid blobs use 1..=62).
#[inline]
pub fn requantize(acc: i32, multiplier: i32, shift: u8) -> i32 {
    let n = u32::from(shift.min(63));
    if (1..=62).contains(&n) {
        // |acc·M| ≤ 2⁶², plus 2⁶¹: no i64 overflow for every valid shift (the hot path).
        let r = (i64::from(acc) * i64::from(multiplier) + (1i64 << (n - 1))) >> n;
        return r.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
    }
    let prod = i128::from(acc) * i128::from(multiplier);
    let round = if n == 0 { 0 } else { 1i128 << (n - 1) };
    let r = (prod + round) >> n;
    r.clamp(i128::from(i32::MIN), i128::from(i32::MAX)) as i32
}

/// [`requantize`] by one `(M, n)` applied to many sums, exactly, with its short path chosen
/// once: for `33 ≤ n ≤ 62` and `0 ≤ M < 2³¹` the rounded `(acc·M + 2^(n−1)) >> n` has magnitude
/// at most `|acc|·2^(31−n) + 1/2`, so it fits `i32` (no clamp), and since the rounding term
/// `2^(n−1) = 2^(n−33)·2³²` only adds to the high word, it equals
/// `((acc·M >> 32) + 2^(n−33)) >> (n − 32)`: SMULL (or SMMLA), an add and one ASR on Cortex-M
/// instead of a 64-bit shift and clamp, and one constant register fewer than a 64-bit rounding
/// term. Real layers' `n` is about 40 (§8: `M ∈ [2³⁰, 2³¹)` times a scale ratio well below 1).
#[derive(Debug, Clone, Copy)]
pub struct Rescale {
    multiplier: i32,
    shift: u8,
    short: Option<ShortRescale>,
}

/// [`Rescale`]'s short path, `(acc·M + 2^(n−1)) >> n` as `((acc·M >> 32) + 2^(n−33)) >>
/// (n − 32)`, held apart so a loop that has checked for it once runs it without the check.
#[derive(Debug, Clone, Copy)]
pub struct ShortRescale {
    multiplier: i32,
    /// `2^(n−33)`, the rounding term's part in the high word.
    round_high: i32,
    high_shift: u32,
}

impl ShortRescale {
    /// The rescale by 0: every sum to 0.
    pub const ZERO: ShortRescale = ShortRescale {
        multiplier: 0,
        round_high: 0,
        high_shift: 0,
    };

    /// [`requantize`]`(acc, M, n)` for the `(M, n)` it was made from.
    #[inline(always)]
    pub fn apply(&self, acc: i32) -> i32 {
        // |acc·M >> 32| ≤ 2³⁰ and round_high ≤ 2²⁹: the add cannot overflow.
        let high = ((i64::from(acc) * i64::from(self.multiplier)) >> 32) as i32;
        (high + self.round_high) >> self.high_shift
    }

    /// `(M, 2^(n−33) (+ a folded offset), n − 32)`, for a kernel that computes
    /// [`ShortRescale::apply`] itself: `((acc·M >> 32) + round) >> shift`.
    #[inline(always)]
    pub fn parts(&self) -> (i32, i32, u32) {
        (self.multiplier, self.round_high, self.high_shift)
    }

    /// The rescale whose [`ShortRescale::parts`] these are (prepared memory's copy of one).
    #[inline(always)]
    pub(crate) fn from_parts(multiplier: i32, round_high: i32, high_shift: u32) -> ShortRescale {
        ShortRescale {
            multiplier,
            round_high,
            high_shift,
        }
    }

    /// The same rescale with `z` added to its result, `z + apply(acc)` exactly, where the sum's
    /// parts stay in range: `(h + r) >> s + z = (h + r + z·2^s) >> s` for integers, so `z`
    /// joins the rounding term and an output stage saves its add (`|h| ≤ 2³⁰`, so the folded
    /// term must stay below 2³⁰ in magnitude for the add to be exact in `i32`). `None` where it
    /// does not (`z·2^s` too large: `n − 32` above about 22).
    #[inline(always)]
    pub fn plus(self, z: i32) -> Option<ShortRescale> {
        let term = i64::from(self.round_high) + (i64::from(z) << self.high_shift);
        let round_high = i32::try_from(term)
            .ok()
            .filter(|t| t.unsigned_abs() < 1 << 30)?;
        Some(ShortRescale { round_high, ..self })
    }
}

/// [`ShortRescale::apply`] and the clamp to int8 of two sums, in `{a}` and `{b}`, as Armv7E-M
/// `asm!` template lines: SMMLA (the high word of the product plus the rounding term), ASR and
/// SSAT #8, with the rescale's [`ShortRescale::parts`] in `{m}`, `{round}` and `{shift}`.
///
/// Why here: the conv output stage and the fusion's requantization both run it, and its
/// integers are the ones `apply` defines.
#[cfg(autoscaler_smlad)]
macro_rules! short_rescale_pair {
    () => {
        concat!(
            "smmla {a}, {m}, {a}, {round}\n",
            "smmla {b}, {m}, {b}, {round}\n",
            "asr {a}, {a}, {shift}\n",
            "asr {b}, {b}, {shift}\n",
            "ssat {a}, #8, {a}\n",
            "ssat {b}, #8, {b}",
        )
    };
}
#[cfg(autoscaler_smlad)]
pub(crate) use short_rescale_pair;

impl Rescale {
    /// The rescale by `(multiplier, shift)`.
    #[inline(always)]
    pub fn new(multiplier: i32, shift: u8) -> Rescale {
        Rescale {
            multiplier,
            shift,
            short: ((33..=62).contains(&shift) && multiplier >= 0).then(|| ShortRescale {
                multiplier,
                round_high: 1 << (shift - 33),
                high_shift: u32::from(shift - 32),
            }),
        }
    }

    /// Its short path, where `(M, n)` allows it.
    #[inline(always)]
    pub fn short(&self) -> Option<ShortRescale> {
        self.short
    }

    /// [`requantize`]`(acc, M, n)`.
    #[inline(always)]
    pub fn apply(&self, acc: i32) -> i32 {
        match self.short {
            Some(short) => short.apply(acc),
            None => requantize(acc, self.multiplier, self.shift),
        }
    }
}

/// Whether `(multiplier, shift)` is a pair a valid blob may hold (NUMERICS.md §8, FORMAT.md §2):
/// `shift ∈ [1, 62]` and `multiplier ∈ [2³⁰, 2³¹)`; or `multiplier = 0`; or, for a real factor
/// too small for `n = 62`, `shift = 62` with `multiplier ∈ [0, 2³⁰)`.
#[inline]
pub fn multiplier_is_valid(multiplier: i32, shift: u8) -> bool {
    if !(1..=62).contains(&shift) || multiplier < 0 {
        return false;
    }
    multiplier >= (1 << 30) || multiplier == 0 || shift == 62
}

/// Converts a real multiplier `r` into `(M, n)` with `r ≈ M·2⁻ⁿ` (NUMERICS.md §8).
///
/// Picks the smallest `n ∈ [1, 62]` with `round(r·2ⁿ) ≥ 2³⁰` (round half away from zero); then
/// `round(r·2ⁿ) < 2³¹`. Deterministic: only exact power-of-two scalings and one `libm::round`.
/// Degenerate inputs: `r ≤ 0` or NaN gives `(0, 62)`; `r` too small for `n = 62` gives
/// `(round(r·2⁶²), 62)`; `r ≥ 2³⁰` (not representable with `n ≥ 1`) saturates to `(2³¹−1, 1)`.
pub fn quantize_multiplier(real: f64) -> (i32, u8) {
    // NaN fails `real > 0.0`.
    if real.is_nan() || real <= 0.0 {
        return (0, 62);
    }
    let lo = f64::from(1u32 << 30);
    let hi = f64::from(i32::MAX);
    let mut scaled = real; // real · 2ⁿ, exact (power-of-two scaling) unless it overflows to ∞
    for n in 1u8..=62 {
        scaled *= 2.0;
        let m = libm::round(scaled);
        if m >= lo {
            return if m > hi { (i32::MAX, n) } else { (m as i32, n) };
        }
    }
    (libm::round(scaled) as i32, 62)
}

/// Clamps a requantized value into an int8 range `[lo, 127]` (NUMERICS.md §8: `lo = z_out` after
/// ReLU, −128 without).
#[inline]
pub fn clamp_i8(v: i32, lo: i8) -> i8 {
    // The same as `v.clamp(lo, 127)`: saturating to int8 first is one SSAT on Armv7E-M, and
    // the lower end then needs no second constant register; taking it in i32, on SSAT's
    // sign-extended result, needs no SXTB before the store.
    v.clamp(-128, 127).max(i32::from(lo)) as i8
}

/// NUMERICS.md §8's output stage, what all outputs of one conv layer share: the output zero
/// point, the clamp's lower end (`z_out` after ReLU, −128 without) and, for a residual layer,
/// the rescale of the block input `r` (§9), so that a channel's output from its accumulator
/// is `y = clamp(z_out + rq(acc + bias, M, n) + rq(r − z_res, M_res, n_res), lo, 127)`, each
/// add saturating.
///
/// The one scalar form of the stage: every kernel's output goes through
/// [`OutputStage::apply`] where it does not run a vector or blocked form of it
/// (`conv/output.rs`, the x86-64 kernels' lanes), and those are tested against it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputStage {
    z_out: i32,
    lo: i8,
    /// `(z_res, M_res, n_res)` of a residual layer.
    residual: Option<(i32, i32, u8)>,
}

impl OutputStage {
    /// The stage of a layer with output zero point `z_out`, ReLU or not, and for a residual
    /// layer the block input's `(z_res, M_res, n_res)`.
    #[inline(always)]
    pub fn new(z_out: i8, relu: bool, residual: Option<(i8, i32, u8)>) -> OutputStage {
        OutputStage {
            z_out: i32::from(z_out),
            lo: if relu { z_out } else { -128 },
            residual: residual.map(|(zero, m, n)| (i32::from(zero), m, n)),
        }
    }

    /// The output zero point.
    #[inline(always)]
    pub fn z_out(&self) -> i8 {
        self.z_out as i8
    }

    /// The clamp's lower end: `z_out` after ReLU, −128 without.
    #[inline(always)]
    pub fn lo(&self) -> i8 {
        self.lo
    }

    /// One output from its accumulator `acc` and its channel's `(bias, M, n)`; `r` is the
    /// block input at the same pixel and channel (read only for a residual layer).
    #[inline(always)]
    pub fn apply(&self, acc: i32, (bias, multiplier, shift): (i32, i32, u8), r: i8) -> i8 {
        let mut v =
            self.z_out
                .saturating_add(requantize(acc.saturating_add(bias), multiplier, shift));
        if let Some((zero, m, n)) = self.residual {
            v = v.saturating_add(requantize(i32::from(r) - zero, m, n));
        }
        clamp_i8(v, self.lo)
    }
}
