//! The code form of `docs/NUMERICS.md`: every integer rule the engine uses, and the few
//! float-to-integer conversions the converter (`tools/convert-weights`) needs so that both sides
//! share one implementation. Each function cites its section.
//!
//! All functions are total: no input makes them panic (degenerate inputs are documented).

/// Largest number of scales a model has (FORMAT.md §2 header byte 20).
pub const MAX_SCALES: usize = 4;

/// Q15 one: the attention weight of a single term (NUMERICS.md §6, §7).
pub const Q15_ONE: u32 = 1 << 15;

/// `E[0]` of the softmax table (NUMERICS.md §6).
pub const SOFTMAX_ONE: u32 = 1 << 16;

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

/// Size of an axis of length `len` at factor `num/den` (NUMERICS.md §2):
/// `max(1, (2·len·den + num) div (2·num))`.
///
/// Returns `None` if `num == 0` or the result does not fit in `usize`.
pub fn pyramid_size(len: usize, num: u32, den: u32) -> Option<usize> {
    if num == 0 {
        return None;
    }
    let v = (2 * len as u128 * u128::from(den) + u128::from(num)) / (2 * u128::from(num));
    usize::try_from(v.max(1)).ok()
}

/// One axis tap of the fixed-point bilinear rule (NUMERICS.md §3): output index `d` reads input
/// indices `i0` and `i1` with weights `1024 − lambda10` and `lambda10`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Tap {
    /// First source index, `src₁₀ >> 10`.
    pub i0: usize,
    /// Second source index, `min(i0 + 1, n_in − 1)`.
    pub i1: usize,
    /// Weight of `i1` in 1/1024, `src₁₀ & 1023`.
    pub lambda10: u32,
}

/// The fixed-point source coordinate of output index `d` when an axis of `n_in` samples is
/// resampled to `n_out` (NUMERICS.md §3):
/// `src₁₀ = max(0, floor((2d + 1)·n_in·1024 / (2·n_out)) − 512)`, exact in integers.
///
/// Returns `None` if `n_in == 0`, `n_out == 0` or `d ≥ n_out`.
pub fn resample_tap(d: usize, n_in: usize, n_out: usize) -> Option<Tap> {
    if n_in == 0 || n_out == 0 || d >= n_out {
        return None;
    }
    // u32 covers the sizes a microcontroller sees (one UDIV there; a u64 division is a
    // library call of ~100 instructions, and this runs per output pixel), u64 every size the
    // engine plans (≤ 2¹⁸ per axis), u128 keeps it exact beyond.
    let narrow = u32::try_from(d)
        .ok()
        .zip(u32::try_from(n_in).ok())
        .and_then(|(d, n_in)| {
            let den = u32::try_from(n_out).ok()?.checked_mul(2)?;
            let num = d
                .checked_mul(2)?
                .checked_add(1)?
                .checked_mul(n_in)?
                .checked_mul(1024)?;
            Some(num / den)
        });
    let Some(q) = narrow else {
        return Some(resample_tap_wide(d, n_in, n_out));
    };
    let src = q.saturating_sub(512) as usize;
    // src < 1024·n_in (NUMERICS.md §3), so i0 ≤ n_in − 1.
    let i0 = (src >> 10).min(n_in - 1);
    Some(Tap {
        i0,
        i1: (i0 + 1).min(n_in - 1),
        lambda10: (src & 1023) as u32,
    })
}

/// [`resample_tap`] for `d = start, start + 1, …` without a division per tap: `src₁₀`'s
/// numerator grows by `2·n_in·1024` per step, so quotient and remainder by `2·n_out` step by
/// fixed amounts (a carry when the remainder passes the divisor). The same taps exactly; sizes
/// past 32 bits fall back to [`resample_tap`] per step. Yields nothing past `n_out − 1`.
#[derive(Debug, Clone)]
pub struct TapWalk {
    d: usize,
    n_in: usize,
    n_out: usize,
    /// `(quotient, remainder, step quotient, step remainder, divisor)` of the 32-bit walk.
    narrow: Option<(u32, u32, u32, u32, u32)>,
}

impl TapWalk {
    /// The walk from output index `start`.
    pub fn new(start: usize, n_in: usize, n_out: usize) -> TapWalk {
        let narrow = (|| {
            let last = u32::try_from(n_out).ok()?.checked_sub(1)?;
            let (n_in32, den) = (
                u32::try_from(n_in).ok()?,
                u32::try_from(n_out).ok()?.checked_mul(2)?,
            );
            // The largest numerator the walk reaches must fit, as in resample_tap's u32 path.
            last.checked_mul(2)?
                .checked_add(1)?
                .checked_mul(n_in32)?
                .checked_mul(1024)?;
            let num = u32::try_from(start)
                .ok()?
                .min(last)
                .checked_mul(2)?
                .checked_add(1)?;
            let num = num.checked_mul(n_in32)?.checked_mul(1024)?;
            let step = n_in32.checked_mul(2048)?;
            Some((num / den, num % den, step / den, step % den, den))
        })();
        TapWalk {
            d: start,
            n_in,
            n_out,
            narrow: if n_in == 0 { None } else { narrow },
        }
    }
}

impl TapWalk {
    /// The next taps, each passed through `map`, into `out`, as many as it holds or the walk
    /// has left; returns how many. The same taps as [`Iterator::next`] one by one, with the
    /// walk's state in locals for the loop: stepped through `&mut self`, each tap stored and
    /// reloaded the state (fusion's taps: about 45 instructions a tap on the M7, 30 through
    /// this with its set-up). `map` is applied as each tap is stored, where a pass of its own
    /// over `out` would load and store every tap again (fusion's read rule, §3).
    pub fn fill(&mut self, out: &mut [Tap], map: impl Fn(Tap) -> Tap) -> usize {
        let n = match self.n_in {
            0 => 0,
            _ => out.len().min(self.n_out.saturating_sub(self.d)),
        };
        let Some((mut q, mut r, step_q, step_r, den)) = self.narrow else {
            for (i, t) in out[..n].iter_mut().enumerate() {
                *t = map(resample_tap(self.d + i, self.n_in, self.n_out).unwrap_or_default());
            }
            self.d += n;
            return n;
        };
        let last = self.n_in.saturating_sub(1);
        for t in &mut out[..n] {
            let src = q.saturating_sub(512) as usize;
            let i0 = (src >> 10).min(last);
            *t = map(Tap {
                i0,
                i1: (i0 + 1).min(last),
                lambda10: (src & 1023) as u32,
            });
            // Cannot overflow: the numerator stays below the last tap's, checked in `new`.
            q += step_q;
            r += step_r;
            if r >= den {
                r -= den;
                q += 1;
            }
        }
        self.narrow = Some((q, r, step_q, step_r, den));
        self.d += n;
        n
    }
}

impl Iterator for TapWalk {
    type Item = Tap;

    #[inline]
    fn next(&mut self) -> Option<Tap> {
        if self.d >= self.n_out {
            return None;
        }
        let tap = match &mut self.narrow {
            Some((q, r, step_q, step_r, den)) => {
                let src = q.saturating_sub(512) as usize;
                let i0 = (src >> 10).min(self.n_in - 1);
                let tap = Tap {
                    i0,
                    i1: (i0 + 1).min(self.n_in - 1),
                    lambda10: (src & 1023) as u32,
                };
                // Cannot overflow: the numerator stays below the last tap's, checked in `new`.
                *q += *step_q;
                *r += *step_r;
                if *r >= *den {
                    *r -= *den;
                    *q += 1;
                }
                tap
            }
            None => resample_tap(self.d, self.n_in, self.n_out)?,
        };
        self.d += 1;
        Some(tap)
    }
}

/// [`resample_tap`] past 32 bits (checked arguments): u64 for every size the engine plans
/// (≤ 2¹⁸ per axis), u128 beyond. Kept apart so the 32-bit path, which runs per output pixel
/// on a microcontroller, carries no 128-bit arithmetic (it cost ~200 instructions a tap there).
#[inline(never)]
fn resample_tap_wide(d: usize, n_in: usize, n_out: usize) -> Tap {
    let src = match (2 * d as u64 + 1)
        .checked_mul(n_in as u64)
        .and_then(|v| v.checked_mul(1024))
    {
        Some(num) => u128::from(num / (2 * n_out as u64)),
        None => ((2 * d as u128 + 1) * n_in as u128 * 1024) / (2 * n_out as u128),
    }
    .saturating_sub(512);
    // src < 1024·n_in (NUMERICS.md §3), so i0 ≤ n_in − 1 and the casts are lossless.
    let i0 = (src >> 10) as usize;
    let i0 = i0.min(n_in - 1);
    Tap {
        i0,
        i1: (i0 + 1).min(n_in - 1),
        lambda10: (src & 1023) as u32,
    }
}

/// 2-D bilinear sample in Q20 (NUMERICS.md §3): x first, then y,
/// `V = (1024−λy)·((1024−λx)·v00 + λx·v01) + λy·((1024−λx)·v10 + λx·v11)`.
///
/// `v00, v01` are row `i0` (columns `i0`, `i1`), `v10, v11` row `i1`. For |v| ≤ 255 and
/// λ ≤ 1023, |V| < 2²⁸, so the i32 arithmetic never overflows; larger inputs wrap (no panic).
#[inline]
pub fn bilinear_q20(v00: i32, v01: i32, v10: i32, v11: i32, lx: u32, ly: u32) -> i32 {
    let lx = lx.min(1024) as i32;
    let ly = ly.min(1024) as i32;
    let top = (1024 - lx)
        .wrapping_mul(v00)
        .wrapping_add(lx.wrapping_mul(v01));
    let bot = (1024 - lx)
        .wrapping_mul(v10)
        .wrapping_add(lx.wrapping_mul(v11));
    (1024 - ly)
        .wrapping_mul(top)
        .wrapping_add(ly.wrapping_mul(bot))
}

/// §3's four Q20 corner weights `[(1024−λx)(1024−λy), λx(1024−λy), (1024−λx)λy, λx·λy]`, in the
/// order `v00, v01, v10, v11`. They sum to 2²⁰, and `Σ w·v` is [`bilinear_q20`]'s `V` exactly
/// for |v| ≤ 2¹¹ (no term wraps): one multiply-accumulate per corner, and a zero point `z`
/// leaves the sum as `Σ w·q − z·2²⁰`, so kernels may sample the stored `q` and subtract it after.
#[inline]
pub fn bilinear_weights(lx: u32, ly: u32) -> [i32; 4] {
    let lx = lx.min(1024) as i32;
    let ly = ly.min(1024) as i32;
    [
        (1024 - lx) * (1024 - ly),
        lx * (1024 - ly),
        (1024 - lx) * ly,
        lx * ly,
    ]
}

/// The vertical half of [`bilinear_weights`]'s sample, for a row of source values at once:
/// `v[j] = (1024 − λy)·top[j] + λy·bottom[j]` (|v| ≤ 2¹⁷). The weights are products, so a
/// sample is exactly `(1024 − λx)·v[i0] + λx·v[i1]` of these: callers that resample many
/// pixels blend each source column once, then two columns per value instead of four corners.
#[inline(never)]
pub(crate) fn blend_rows(v: &mut [i32], top: &[i8], bottom: &[i8], ly: u32) {
    let ly = ly.min(1024) as i32;
    let n = v.len().min(top.len()).min(bottom.len());
    let (v, top, bottom) = (&mut v[..n], &top[..n], &bottom[..n]);
    #[cfg(autoscaler_smlad)]
    let done = blend_rows_by_4(v, top, bottom, ly);
    #[cfg(not(autoscaler_smlad))]
    let done = 0;
    let rest = v[done..].iter_mut().zip(&top[done..]).zip(&bottom[done..]);
    for ((v, &t), &b) in rest {
        crate::arch::keep_rolled();
        *v = (1024 - ly) * i32::from(t) + ly * i32::from(b);
    }
}

/// [`blend_rows`] on Armv7E-M for the first `4·⌊n/4⌋` values of its `n` (returned): per
/// word of four top and four bottom bytes, SXTB16 widens each pair, PKHBT/PKHTB pair each
/// top value with its bottom one, and one SMUAD against `(1024 − λy, λy)` makes each sum: 5
/// instructions a value, where the compiled loop took 7. The same integers (every product
/// and sum exact: |v| ≤ 2¹⁷).
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn blend_rows_by_4(v: &mut [i32], top: &[i8], bottom: &[i8], ly: i32) -> usize {
    let w = ((1024 - ly) & 0xffff) | (ly << 16);
    crate::arch::in_groups(v.len().min(top.len()).min(bottom.len()), 4, |words| {
        // SAFETY: reads `4·words` bytes of `top` and of `bottom` and writes `4·words` values
        // of `v`, all within the slices (`words ≥ 1` is the shortest's quarter); unaligned
        // word loads from the byte rows are allowed on Armv7E-M; the pointers and the count
        // are the asm's own registers; no stack; flags clobbered (SUBS).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldr {t}, [{top}], #4",
                "ldr {b}, [{bottom}], #4",
                "sxtb16 {te}, {t}",
                "sxtb16 {t}, {t}, ror #8",
                "sxtb16 {be}, {b}",
                "sxtb16 {b}, {b}, ror #8",
                // Values 1, 2, 3, then 0 with the pointer's step.
                "pkhbt {x}, {t}, {b}, lsl #16",
                "smuad {x}, {x}, {w}",
                "str {x}, [{v}, #4]",
                "pkhtb {x}, {be}, {te}, asr #16",
                "smuad {x}, {x}, {w}",
                "str {x}, [{v}, #8]",
                "pkhtb {x}, {b}, {t}, asr #16",
                "smuad {x}, {x}, {w}",
                "str {x}, [{v}, #12]",
                "pkhbt {x}, {te}, {be}, lsl #16",
                "smuad {x}, {x}, {w}",
                "str {x}, [{v}], #16",
                "subs {n}, {n}, #1",
                "bne 2b",
                top = inout(reg) top.as_ptr() => _,
                bottom = inout(reg) bottom.as_ptr() => _,
                v = inout(reg) v.as_mut_ptr() => _,
                n = inout(reg) words => _,
                w = in(reg) w,
                t = out(reg) _,
                b = out(reg) _,
                te = out(reg) _,
                be = out(reg) _,
                x = out(reg) _,
                options(nostack),
            );
        }
    })
}

/// Image pyramid value from a Q20 sample of u8 pixels: `q = ((V + 2¹⁹) >> 20) − 128`
/// (NUMERICS.md §3), the int8 input of §1.
#[inline]
pub fn pyramid_pixel(v_q20: i32) -> i8 {
    let q = (v_q20.wrapping_add(1 << 19) >> 20) - 128;
    q.clamp(-128, 127) as i8
}

/// Int8 input value of a u8 pixel at factor 1: `q = p − 128` (NUMERICS.md §1).
#[inline]
pub fn input_pixel(p: u8) -> i8 {
    (i16::from(p) - 128) as i8
}

/// Upsampled feature in Q4 from a Q20 sample of `f = F − z_F`: `u = (V + 2¹⁵) >> 16`, arithmetic
/// shift, i.e. round half up (NUMERICS.md §5).
#[inline]
pub fn upsample_q4(v_q20: i32) -> i32 {
    v_q20.wrapping_add(1 << 15) >> 16
}

/// Luma of an RGB pixel: `Y = (77·R + 150·G + 29·B + 128) >> 8` (NUMERICS.md §1).
#[inline]
pub fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((77 * u32::from(r) + 150 * u32::from(g) + 29 * u32::from(b) + 128) >> 8) as u8
}

/// The softmax exponent table `E[i] = round(2¹⁶·exp(−i·s_L))`, i = 0..255, in f64 with `libm`
/// so the bytes are the same on every host (NUMERICS.md §6). Round half away from zero; values
/// are clamped to the u32 range (a NaN scale gives 0 past `E[0]`; a negative scale, which no
/// valid model has, gives an increasing table the parser rejects).
pub fn softmax_exp_table(logit_scale: f32) -> [u32; 256] {
    let s = f64::from(logit_scale);
    let mut table = [0u32; 256];
    for (i, e) in table.iter_mut().enumerate() {
        let v = libm::round(65536.0 * libm::exp(-(i as f64) * s));
        *e = if v.is_nan() {
            0
        } else {
            v.clamp(0.0, f64::from(u32::MAX)) as u32
        };
    }
    // exp(0) is exactly 1 even for NaN·0 = NaN; E[0] is defined as 2¹⁶.
    table[0] = SOFTMAX_ONE;
    table
}

/// Fixed-point softmax over `logits` (NUMERICS.md §6): `m = max l`, `e_k = E[m − l_k]`,
/// `S = Σ e_k`, `a_k = ((e_k << 15) + S/2) / S` in Q15, written to `out[k]`.
///
/// Only `min(logits.len(), out.len())` entries are used. `table` must be a valid table
/// (`E[0] = 65536`, non-increasing — the parser checks this); with any other table the result is
/// still defined (S = 0 gives all zeros). Empty input writes nothing.
pub fn softmax_q15(logits: &[i8], table: &[u32; 256], out: &mut [u16]) {
    let n = logits.len().min(out.len());
    let logits = &logits[..n];
    let Some(&m) = logits.iter().max() else {
        return;
    };
    // Up to MAX_SCALES entries, each `e ≤ 2¹⁶` (any valid table): every term fits u32 (`S ≤
    // 2¹⁸`, `(e << 15) + S/2 < 2³²`), so the same quotients come from u32 arithmetic with each
    // `e` looked up once: on the M7, 30 instructions a pixel fewer than the u64 path.
    if n <= MAX_SCALES {
        let mut e = [0u32; MAX_SCALES];
        let mut sum = 0u32;
        let mut fits = true;
        for (e, &l) in e.iter_mut().zip(logits) {
            *e = table[(i16::from(m) - i16::from(l)) as usize];
            fits &= *e <= SOFTMAX_ONE;
            sum = sum.wrapping_add(*e);
        }
        if fits {
            for (a, &e) in out.iter_mut().zip(&e[..n]) {
                let q = ((e << 15) + sum / 2).checked_div(sum).unwrap_or(0);
                *a = q.min(u32::from(u16::MAX)) as u16;
            }
            return;
        }
    }
    let mut sum: u64 = 0;
    for &l in logits {
        sum += u64::from(table[(i16::from(m) - i16::from(l)) as usize]);
    }
    for (a, &l) in out.iter_mut().zip(logits) {
        let e = u64::from(table[(i16::from(m) - i16::from(l)) as usize]);
        let num = (e << 15) + sum / 2;
        // A valid table keeps e ≤ 2¹⁶ and S < 2²⁰ (a few scales), so the quotient is a u32
        // division: one UDIV on Cortex-M instead of a ~100-instruction u64 library call.
        let q = match (u32::try_from(num), u32::try_from(sum)) {
            (Ok(num), Ok(sum)) => num.checked_div(sum).map(u64::from),
            _ => num.checked_div(sum),
        };
        *a = q.unwrap_or(0).min(u64::from(u16::MAX)) as u16;
    }
}

/// Fusion accumulator term `a · u` (Q15 × Q4 → Q19) summed over scales in i32
/// (NUMERICS.md §7); |acc| < 2²⁷ for valid inputs, wrapping otherwise (no panic).
#[inline]
pub fn fuse_term(acc: i32, attention_q15: u16, up_q4: i32) -> i32 {
    acc.wrapping_add(i32::from(attention_q15).wrapping_mul(up_q4))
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

/// `floor(sqrt(v))`, exact, by the bit-by-bit method (no floats: the same on every target).
pub fn isqrt_u64(v: u64) -> u64 {
    let mut rem = v;
    let mut root = 0u64;
    let mut bit = 1u64 << 62;
    while bit > rem {
        bit >>= 2;
    }
    while bit != 0 {
        if rem >= root + bit {
            rem -= root + bit;
            root = (root >> 1) + bit;
        } else {
            root >>= 1;
        }
        bit >>= 2;
    }
    root
}

/// Scales one int8 descriptor (zero point 0) to unit L2 norm at scale 1/127 in place
/// (NUMERICS.md §12): `S = Σ q²`, `r = isqrt(S·2¹⁶)`,
/// `y = sign(q)·((2·|q|·127·2⁸ + r) div (2r))` clamped to ±127; all zero stays all zero.
pub fn normalize_descriptor(d: &mut [i8]) {
    // In u32 below 2¹⁸ channels (Σ q² ≤ 2¹⁴ per channel), and then the root in u32 too
    // (`isqrt_shifted16`): 64-bit arithmetic is two to four instructions per step on Cortex-M.
    let (s, r) = if d.len() < 1 << 18 {
        let s = sum_of_squares(d);
        (u64::from(s), u64::from(isqrt_shifted16(s)))
    } else {
        let s: u64 = d.iter().map(|&q| u64::from(q.unsigned_abs()).pow(2)).sum();
        (s, isqrt_u64(s << 16))
    };
    if s == 0 {
        return;
    }
    // For up to 2¹⁶ channels 2r < 2²⁶ and the numerator < 2²⁶, so the per-channel quotient is
    // a u32 division (one UDIV on Cortex-M, not a u64 library call per value).
    let sign = |q: i8, y: u64| {
        let y = y.min(127) as i8;
        if q < 0 {
            -y
        } else {
            y
        }
    };
    match i32::try_from(2 * r).ok().zip(i32::try_from(r).ok()) {
        // `r ≥ 1` here (S ≥ 1), so the divisor is positive: no zero or overflow case.
        Some((den, r)) if den > 0 => {
            #[cfg(autoscaler_smlad)]
            let done = divide_by_2(d, r, den);
            #[cfg(not(autoscaler_smlad))]
            let done = 0;
            for q in d[done..].iter_mut() {
                // The same quotient signed: `q·65024 ± r` (the sign of q; `r ^ s − s` is
                // `−r` for negative q) divided truncating toward zero is
                // `sign(q)·((2·|q|·127·2⁸ + r) div 2r)`, |numerator| < 2²⁴ + 2²⁴. No abs and
                // sign-restore steps around the division.
                let v = i32::from(*q);
                let s = v >> 31;
                let y = (v * (2 * 127 * 256) + ((r ^ s) - s)) / den;
                // r ≥ 256·|q| (S ≥ q²), so |y| ≤ 32512·|q|/r + 1/2 < 128: the saturation is
                // the ±127 clamp (one SSAT), never −128.
                debug_assert!((-127..=127).contains(&y));
                *q = y.clamp(-128, 127) as i8;
            }
        }
        Some(_) | None => {
            for q in d.iter_mut() {
                let m = u64::from(q.unsigned_abs());
                *q = sign(*q, (2 * m * 127 * 256 + r) / (2 * r));
            }
        }
    }
}

/// [`normalize_descriptor`]'s quotients on Armv7E-M for the first `2·⌊n/2⌋` of its `n`
/// values (returned), two a pass: the signed numerator `q·65024 + ((r ^ s) − s)` by EOR, MLA
/// and ADD with the sign bit (`−s` is `q >> 31` unsigned), SDIV, and the byte stored without
/// SSAT, since `|y| ≤ 127` (the bound in the portable loop): 7 instructions a value, where the
/// compiled loop took 9.25. The same integers.
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn divide_by_2(d: &mut [i8], r: i32, den: i32) -> usize {
    crate::arch::in_groups(d.len(), 2, |pairs| {
        // SAFETY: reads and writes the first `2·pairs ≤ d.len()` bytes of `d` (`pairs ≥ 1`);
        // `den > 0` (the caller's match), so SDIV neither divides by zero nor overflows; the
        // pointer and the count are the asm's own registers; no stack; flags clobbered (SUBS).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldrsb {q0}, [{p}]",
                "ldrsb {q1}, [{p}, #1]",
                "eor {t0}, {r}, {q0}, asr #31",
                "eor {t1}, {r}, {q1}, asr #31",
                "mla {t0}, {q0}, {k}, {t0}",
                "mla {t1}, {q1}, {k}, {t1}",
                "add {t0}, {t0}, {q0}, lsr #31",
                "add {t1}, {t1}, {q1}, lsr #31",
                "sdiv {t0}, {t0}, {den}",
                "sdiv {t1}, {t1}, {den}",
                "strb {t1}, [{p}, #1]",
                "strb {t0}, [{p}], #2",
                "subs {n}, {n}, #1",
                "bne 2b",
                p = inout(reg) d.as_mut_ptr() => _,
                n = inout(reg) pairs => _,
                r = in(reg) r,
                k = in(reg) 2 * 127 * 256,
                den = in(reg) den,
                q0 = out(reg) _,
                q1 = out(reg) _,
                t0 = out(reg) _,
                t1 = out(reg) _,
                options(nostack),
            );
        }
    })
}

/// `Σ q²` over `d` (below 2¹⁸ values, so it fits u32).
#[cfg(not(autoscaler_smlad))]
fn sum_of_squares(d: &[i8]) -> u32 {
    d.iter()
        .map(|&q| (i32::from(q) * i32::from(q)) as u32)
        .sum()
}

/// [`sum_of_squares`] on Armv7E-M: each word's four values widened in two SXTB16s and squared
/// and summed in pairs by two SMLADs (7 instructions per 4 values, where the compiled loop took
/// 14). SMLAD adds in wrapping i32, whose bits are the u32 sum's (below 2³²).
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn sum_of_squares(d: &[i8]) -> u32 {
    let mut sum = 0u32;
    let done = crate::arch::in_groups(d.len(), 4, |words| {
        // SAFETY: reads the first `4·words ≤ d.len()` bytes of `d` a word at a time (unaligned
        // LDR is allowed on M-profile cores); the pointer and count are the asm's own
        // registers; no stack; flags clobbered (SUBS).
        unsafe {
            core::arch::asm!(
                "2:",
                "ldr {x}, [{p}], #4",
                "sxtb16 {a}, {x}",
                "sxtb16 {b}, {x}, ror #8",
                "smlad {s}, {a}, {a}, {s}",
                "smlad {s}, {b}, {b}, {s}",
                "subs {n}, {n}, #1",
                "bne 2b",
                p = inout(reg) d.as_ptr() => _,
                n = inout(reg) words => _,
                s = inout(reg) sum,
                x = out(reg) _,
                a = out(reg) _,
                b = out(reg) _,
                options(nostack, readonly),
            );
        }
    });
    d[done..].iter().fold(sum, |s, &q| {
        s.wrapping_add((i32::from(q) * i32::from(q)) as u32)
    })
}

/// [`isqrt_u64`]`(s·2¹⁶)` for a u32 `s`, in u32 arithmetic: the digit-by-digit method on the
/// 8 zero bit pairs past `s`, from the state it has after `s`'s own pairs — root `a =
/// ⌊√s⌋` and remainder `s − a²` — with `a` found by Newton's iteration (a handful of UDIVs
/// where `s`'s 16 pairs took about 170 instructions on Cortex-M). The partial root stays
/// below 2²⁴ and the remainder below 2²⁵.
pub fn isqrt_shifted16(s: u32) -> u32 {
    let mut root = isqrt_u32(s);
    let mut rem = s - root * root;
    if s < 1 << 26 {
        // The root is `256·a + d` with `d` the largest in 0..=255 such that `(256·a + d)² ≤
        // s·2¹⁶`, i.e. `512·a·d + d² ≤ rem·2¹⁶`; dropping `d²` bounds it by `rem·128 / a`, and
        // counting down from there takes a step or two once `a` is past a few dozen (one
        // division where the 8 digit steps took about 56 instructions). Below 2²⁶ every term
        // fits u32: `a < 2¹³`, `rem ≤ 2a`.
        if root == 0 {
            return 0;
        }
        let mut d = (rem * 128 / root).min(255);
        while 512 * root * d + d * d > rem << 16 {
            d -= 1;
        }
        return 256 * root + d;
    }
    for _ in 0..8 {
        rem <<= 2;
        let trial = (root << 2) | 1;
        root <<= 1;
        if rem >= trial {
            rem -= trial;
            root |= 1;
        }
    }
    root
}

/// `⌊√s⌋`, exact: Newton's iteration from a power of two at or above the root, which decreases
/// to the floor and stops there.
fn isqrt_u32(s: u32) -> u32 {
    if s < 2 {
        return s;
    }
    // 2^⌈bits/2⌉ ≥ √s.
    let mut x = 1u32 << (32 - s.leading_zeros()).div_ceil(2);
    loop {
        let next = (x + s / x) >> 1;
        if next >= x {
            return x;
        }
        x = next;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn isqrt_shifted16_is_isqrt_u64() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        // Every value to 70,000, a sweep of the descriptor range (below 2²¹), the edge of the
        // counting-down path (2²⁶) and of u32.
        let edges = (0..70_000u32)
            .chain((70_000..1 << 21).step_by(7))
            .chain((1 << 26) - 3..(1 << 26) + 3)
            .chain([u32::MAX, u32::MAX - 1, 1 << 31, (1 << 31) - 1]);
        let random = (0..200_000).map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> (state % 32)) as u32
        });
        for s in edges.chain(random) {
            assert_eq!(
                u64::from(isqrt_shifted16(s)),
                isqrt_u64(u64::from(s) << 16),
                "{s}"
            );
        }
    }

    #[test]
    fn tap_walk_is_resample_tap() {
        for n_in in (1usize..40).chain([63, 64, 160, 320, 641, 4000]) {
            for n_out in (1usize..40).chain([48, 120, 160, 240, 480, 640, 1023, 4096]) {
                for start in [0, 1, n_out / 2, n_out.saturating_sub(1), n_out, n_out + 3] {
                    let mut walk = TapWalk::new(start, n_in, n_out);
                    for d in start..n_out {
                        assert_eq!(
                            walk.next(),
                            resample_tap(d, n_in, n_out),
                            "{n_in} -> {n_out} at {d}"
                        );
                    }
                    assert_eq!(walk.next(), None);
                }
            }
        }
        // Past 32 bits the walk is resample_tap per step.
        let (n_in, n_out) = (1 << 22, 3);
        let mut walk = TapWalk::new(0, n_in, n_out);
        for d in 0..n_out {
            assert_eq!(walk.next(), resample_tap(d, n_in, n_out));
        }
        assert_eq!(TapWalk::new(0, 0, 5).next(), None);
    }

    #[test]
    fn tap_walk_fill_is_next() {
        let cases = (1usize..24).flat_map(|n_in| (1usize..50).map(move |n_out| (n_in, n_out)));
        for (n_in, n_out) in cases.chain([(80, 160), (40, 160), (1 << 22, 3), (0, 5)]) {
            for start in [0, 1, n_out / 3, n_out.saturating_sub(1), n_out + 2] {
                for chunk in [1, 3, 16] {
                    let (mut one, mut filled) = (
                        TapWalk::new(start, n_in, n_out),
                        TapWalk::new(start, n_in, n_out),
                    );
                    loop {
                        let mut out = [Tap::default(); 16];
                        // A map that changes every tap: each one is passed through it once.
                        let n = filled.fill(&mut out[..chunk], |t| Tap { i1: !t.i1, ..t });
                        for t in &out[..n] {
                            let next = one.next().map(|t| Tap { i1: !t.i1, ..t });
                            assert_eq!(Some(*t), next, "{n_in} -> {n_out} from {start}");
                        }
                        if n < chunk {
                            assert_eq!(one.next(), None);
                            break;
                        }
                    }
                }
            }
        }
    }

    /// Small deterministic PRNG for property tests (xorshift64*).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
    }

    #[test]
    fn requantize_rounds_half_up_once() {
        // M·2⁻ⁿ = 0.5 exactly: 2³⁰ / 2³¹.
        let m = 1 << 30;
        assert_eq!(requantize(3, m, 31), 2); // 1.5 → 2
        assert_eq!(requantize(-3, m, 31), -1); // −1.5 → −1 (half up)
        assert_eq!(requantize(5, m, 31), 3);
        assert_eq!(requantize(-5, m, 31), -2);
        assert_eq!(requantize(4, m, 31), 2);
        assert_eq!(requantize(0, m, 31), 0);
    }

    #[test]
    fn requantize_matches_i64_formula_on_random_inputs() {
        let mut rng = Rng(0x1234_5678);
        for _ in 0..20_000 {
            let x = rng.next() as i32;
            let m = (1i32 << 30) + (rng.below(1 << 30) as i32);
            let n = 1 + rng.below(62) as u8;
            let exact = (i128::from(x) * i128::from(m) + (1i128 << (n - 1))) >> n;
            let want = exact.clamp(i128::from(i32::MIN), i128::from(i32::MAX)) as i32;
            assert_eq!(requantize(x, m, n), want);
            if n >= 32 {
                // The NUMERICS.md i64 form cannot overflow here; check it literally.
                let lit = ((x as i64) * (m as i64) + (1i64 << (n - 1))) >> n;
                assert_eq!(i64::from(requantize(x, m, n)), lit);
            }
        }
    }

    #[test]
    fn requantize_is_total() {
        for &s in &[0u8, 1, 62, 63, 64, 255] {
            for &x in &[i32::MIN, -1, 0, 1, i32::MAX] {
                for &m in &[i32::MIN, -1, 0, 1, i32::MAX] {
                    let _ = requantize(x, m, s);
                }
            }
        }
        assert_eq!(requantize(i32::MAX, i32::MAX, 1), i32::MAX);
        assert_eq!(requantize(i32::MIN, i32::MAX, 1), i32::MIN);
    }

    #[test]
    fn quantize_multiplier_normalises_into_range() {
        let mut rng = Rng(99);
        for _ in 0..10_000 {
            // r in roughly [2⁻³⁰, 2²⁹)
            let e = rng.below(59) as i32 - 30;
            let r = (1.0 + (rng.below(1 << 20) as f64) / f64::from(1 << 20))
                * libm::pow(2.0, f64::from(e));
            let (m, n) = quantize_multiplier(r);
            assert!(multiplier_is_valid(m, n), "r={r} m={m} n={n}");
            assert!(m >= 1 << 30, "r={r} m={m} n={n}");
            let back = f64::from(m) * libm::pow(2.0, -f64::from(n));
            assert!(((back - r) / r).abs() < 1e-9, "r={r} back={back}");
        }
        assert_eq!(quantize_multiplier(0.5), (1 << 30, 31));
        assert_eq!(quantize_multiplier(1.0), (1 << 30, 30));
        assert_eq!(quantize_multiplier(0.0), (0, 62));
        assert_eq!(quantize_multiplier(-1.0), (0, 62));
        assert_eq!(quantize_multiplier(f64::NAN), (0, 62));
        assert_eq!(quantize_multiplier(1e30), (i32::MAX, 1));
        let (m, n) = quantize_multiplier(1e-12);
        assert_eq!(n, 62);
        assert!(m > 0 && m < 1 << 30);
        assert!(multiplier_is_valid(m, n));
    }

    #[test]
    fn multiplier_validity() {
        assert!(multiplier_is_valid(1 << 30, 1));
        assert!(multiplier_is_valid(i32::MAX, 62));
        assert!(multiplier_is_valid(0, 5));
        assert!(multiplier_is_valid(12345, 62));
        assert!(!multiplier_is_valid(12345, 61));
        assert!(!multiplier_is_valid(1 << 30, 0));
        assert!(!multiplier_is_valid(1 << 30, 63));
        assert!(!multiplier_is_valid(-1, 62));
    }

    #[test]
    fn pyramid_sizes_match_spec_examples() {
        // x4 factors on 48×40: 1/2 → 96×80, 3/2 → 32×27 (26.67 rounds up), 2 → 24×20.
        assert_eq!(pyramid_size(48, 1, 2), Some(96));
        assert_eq!(pyramid_size(40, 3, 2), Some(27));
        assert_eq!(pyramid_size(48, 3, 2), Some(32));
        assert_eq!(pyramid_size(40, 2, 1), Some(20));
        // Halves round up: 5/2 = 2.5 → 3; floor(x + 1/2).
        assert_eq!(pyramid_size(5, 2, 1), Some(3));
        assert_eq!(pyramid_size(1, 2, 1), Some(1));
        assert_eq!(pyramid_size(1, 16, 1), Some(1));
        assert_eq!(pyramid_size(0, 1, 1), Some(1));
        assert_eq!(pyramid_size(7, 1, 1), Some(7));
        assert_eq!(pyramid_size(7, 0, 1), None);
    }

    #[test]
    fn pyramid_size_equals_float_rounding() {
        for len in 1..300usize {
            for num in 1..=16u32 {
                for den in 1..=16u32 {
                    let f = libm::floor(len as f64 * f64::from(den) / f64::from(num) + 0.5);
                    let want = (f as usize).max(1);
                    assert_eq!(pyramid_size(len, num, den), Some(want), "{len} {num}/{den}");
                }
            }
        }
    }

    #[test]
    fn resample_tap_identity_and_halving() {
        for n in 1..50 {
            for d in 0..n {
                assert_eq!(
                    resample_tap(d, n, n),
                    Some(Tap {
                        i0: d,
                        i1: (d + 1).min(n - 1),
                        lambda10: 0
                    })
                );
            }
        }
        // 4 → 2: src = (d + 0.5)·2 − 0.5 = 0.5, 2.5
        assert_eq!(
            resample_tap(0, 4, 2),
            Some(Tap {
                i0: 0,
                i1: 1,
                lambda10: 512
            })
        );
        assert_eq!(
            resample_tap(1, 4, 2),
            Some(Tap {
                i0: 2,
                i1: 3,
                lambda10: 512
            })
        );
        // 2 → 4 (up-sampling): src = max(0, (d+0.5)/2 − 0.5) = 0, 0.25, 0.75, 1.25 → i1 clamps.
        let taps: [_; 4] = core::array::from_fn(|d| resample_tap(d, 2, 4).unwrap());
        assert_eq!((taps[0].i0, taps[0].lambda10), (0, 0));
        assert_eq!((taps[1].i0, taps[1].lambda10), (0, 256));
        assert_eq!((taps[2].i0, taps[2].lambda10), (0, 768));
        assert_eq!((taps[3].i0, taps[3].i1, taps[3].lambda10), (1, 1, 256));
        assert_eq!(resample_tap(0, 0, 3), None);
        assert_eq!(resample_tap(3, 3, 3), None);
    }

    #[test]
    fn resample_tap_is_the_exact_rule_on_every_width() {
        // The u32, u64 and u128 paths agree with the rule computed in u128 throughout.
        for &(n_in, n_out) in &[
            (3usize, 7usize),
            (640, 160),
            (1 << 11, 3),
            (1 << 20, (1 << 20) - 1),
            (1 << 33, 5),
        ] {
            for d in [0, 1, n_out / 2, n_out - 1] {
                let src = ((2 * d as u128 + 1) * n_in as u128 * 1024 / (2 * n_out as u128))
                    .saturating_sub(512);
                let tap = resample_tap(d, n_in, n_out).unwrap();
                let i0 = ((src >> 10) as usize).min(n_in - 1);
                assert_eq!(
                    (tap.i0, tap.lambda10),
                    (i0, (src & 1023) as u32),
                    "{d} {n_in} {n_out}"
                );
            }
        }
    }

    #[test]
    fn resample_tap_within_1024th_of_float_rule() {
        let mut rng = Rng(7);
        for _ in 0..20_000 {
            let n_in = 1 + rng.below(500) as usize;
            let n_out = 1 + rng.below(500) as usize;
            let d = rng.below(n_out as u64) as usize;
            let t = resample_tap(d, n_in, n_out).unwrap();
            assert!(t.i0 < n_in && t.i1 < n_in && t.lambda10 < 1024);
            let src = ((d as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).max(0.0);
            let fixed = t.i0 as f64 + f64::from(t.lambda10) / 1024.0;
            assert!(fixed <= src + 1e-9 && src - fixed < 1.0 / 1024.0 + 1e-9);
        }
    }

    #[test]
    fn bilinear_and_roundings() {
        assert_eq!(bilinear_q20(255, 255, 255, 255, 0, 0), 255 << 20);
        assert_eq!(bilinear_q20(0, 100, 0, 100, 512, 0), 50 << 20);
        assert_eq!(bilinear_q20(10, 10, 30, 30, 0, 512), 20 << 20);
        assert_eq!(pyramid_pixel(255 << 20), 127);
        assert_eq!(pyramid_pixel(0), -128);
        assert_eq!(pyramid_pixel((128 << 20) - (1 << 19)), 0); // 127.5 rounds up to 128
        assert_eq!(pyramid_pixel((128 << 20) - (1 << 19) - 1), -1);
        for p in 0..=255u8 {
            assert_eq!(
                pyramid_pixel(bilinear_q20(p.into(), 0, 0, 0, 0, 0)),
                input_pixel(p)
            );
        }
        assert_eq!(upsample_q4(3 << 20), 48);
        assert_eq!(upsample_q4(-(3 << 20)), -48);
        assert_eq!(upsample_q4(1 << 15), 1); // 0.5 → 1
        assert_eq!(upsample_q4(-(1 << 15)), 0); // −0.5 → 0 (half up)
        assert_eq!(
            upsample_q4(bilinear_q20(-255, -255, -255, -255, 7, 9)),
            -4080
        );
    }

    #[test]
    fn luma_examples() {
        assert_eq!(luma(0, 0, 0), 0);
        assert_eq!(luma(255, 255, 255), 255);
        assert_eq!(luma(255, 0, 0), 77);
        assert_eq!(luma(0, 255, 0), 149);
        assert_eq!(luma(0, 0, 255), 29);
    }

    #[test]
    fn softmax_table_properties() {
        let t = softmax_exp_table(0.05);
        assert_eq!(t[0], 65536);
        assert!(t.windows(2).all(|w| w[1] <= w[0]));
        assert_eq!(
            t[1],
            libm::round(65536.0 * libm::exp(-f64::from(0.05f32))) as u32
        );
        let z = softmax_exp_table(0.0);
        assert!(z.iter().all(|&e| e == 65536));
        let big = softmax_exp_table(1000.0);
        assert_eq!(big[0], 65536);
        assert!(big[1..].iter().all(|&e| e == 0));
        let nan = softmax_exp_table(f32::NAN);
        assert_eq!(nan[0], 65536);
        assert_eq!(nan[1], 0);
    }

    #[test]
    fn softmax_q15_examples_and_properties() {
        let t = softmax_exp_table(0.1);
        let mut a = [0u16; 4];
        softmax_q15(&[5, 5, 5, 5], &t, &mut a);
        assert_eq!(a, [8192; 4]);
        softmax_q15(&[127, -128], &t, &mut a[..2]);
        assert_eq!(a[0], 32768);
        assert_eq!(
            a[1],
            ((u64::from(t[255]) << 15) + (65536 + u64::from(t[255])) / 2)
                .div_euclid(65536 + u64::from(t[255])) as u16
        );
        let mut rng = Rng(3);
        for _ in 0..5000 {
            let k = 1 + rng.below(4) as usize;
            let l: [i8; 4] = core::array::from_fn(|_| rng.next() as i8);
            let s = (rng.below(1000) as f32) / 2000.0;
            let t = softmax_exp_table(s);
            softmax_q15(&l[..k], &t, &mut a[..k]);
            let total: u32 = a[..k].iter().map(|&x| u32::from(x)).sum();
            assert!((32768 - k as i64..=32768 + k as i64).contains(&i64::from(total)));
            // Float rule within table rounding.
            let m = *l[..k].iter().max().unwrap();
            let den: f64 = l[..k]
                .iter()
                .map(|&x| libm::exp((f64::from(x) - f64::from(m)) * f64::from(s)))
                .sum();
            for j in 0..k {
                let want =
                    libm::exp((f64::from(l[j]) - f64::from(m)) * f64::from(s)) / den * 32768.0;
                assert!((f64::from(a[j]) - want).abs() < 2.0, "{} vs {want}", a[j]);
            }
        }
        softmax_q15(&[], &t, &mut a);
    }

    /// NUMERICS.md §6 in u64, as written: what the u32 path must equal.
    fn softmax_by_definition(l: &[i8], t: &[u32; 256]) -> [u16; 4] {
        let m = *l.iter().max().unwrap();
        let e = |x: i8| u64::from(t[(i16::from(m) - i16::from(x)) as usize]);
        let sum: u64 = l.iter().map(|&x| e(x)).sum();
        let mut a = [0u16; 4];
        for (a, &x) in a.iter_mut().zip(l) {
            let q = ((e(x) << 15) + sum / 2).checked_div(sum).unwrap_or(0);
            *a = q.min(u64::from(u16::MAX)) as u16;
        }
        a
    }

    #[test]
    fn softmax_q15_is_its_definition_for_any_table() {
        let mut rng = Rng(11);
        for case in 0..4000 {
            let t: [u32; 256] = match case % 3 {
                0 => softmax_exp_table(rng.below(1000) as f32 / 500.0),
                // Not valid: entries past 2¹⁶ (the u64 path), zeros (S = 0), anything.
                1 => core::array::from_fn(|_| rng.next() as u32),
                _ => core::array::from_fn(|i| if i % 2 == 0 { 0 } else { 1 << 16 }),
            };
            let k = 1 + rng.below(4) as usize;
            let l: [i8; 4] = core::array::from_fn(|_| rng.next() as i8);
            let mut a = [0u16; 4];
            softmax_q15(&l[..k], &t, &mut a[..k]);
            assert_eq!(a, softmax_by_definition(&l[..k], &t), "{l:?} {case}");
        }
    }

    #[test]
    fn fusion_bounds() {
        // Largest valid term sum: 4 scales × 32768 × 4080 < 2²⁹.
        let mut acc = 0;
        for _ in 0..4 {
            acc = fuse_term(acc, 32768, -4080);
        }
        assert_eq!(acc, -4 * 32768 * 4080);
        assert_eq!(clamp_i8(200, -128), 127);
        assert_eq!(clamp_i8(-200, -128), -128);
        assert_eq!(clamp_i8(-200, -5), -5);
    }

    #[test]
    fn isqrt_is_the_exact_floor() {
        for v in [
            0u64,
            1,
            2,
            3,
            4,
            15,
            16,
            17,
            1 << 40,
            (1 << 40) - 1,
            u64::MAX >> 2,
        ] {
            let r = isqrt_u64(v);
            assert!(r * r <= v && (r + 1) * (r + 1) > v, "{v}");
        }
    }

    #[test]
    fn normalized_descriptors_have_norm_127() {
        let mut d = [3i8, -4, 0, 0];
        normalize_descriptor(&mut d);
        assert_eq!(d, [76, -102, 0, 0]); // 127·(0.6, −0.8) = (76.2, −101.6)
        let mut z = [0i8; 4];
        normalize_descriptor(&mut z);
        assert_eq!(z, [0; 4]);
        let mut one = [-128i8, 0];
        normalize_descriptor(&mut one);
        assert_eq!(one, [-127, 0]);
    }

    #[test]
    fn corner_weights_are_the_two_pass_sample() {
        let mut rng = Rng(0x243f_6a88_85a3_08d3);
        for _ in 0..20_000 {
            let (lx, ly) = (rng.below(1025) as u32, rng.below(1025) as u32);
            let v: [i32; 4] = core::array::from_fn(|_| rng.below(511) as i32 - 255);
            let w = bilinear_weights(lx, ly);
            assert_eq!(w.iter().sum::<i32>(), 1 << 20);
            let sum: i32 = w.iter().zip(&v).map(|(w, v)| w * v).sum();
            assert_eq!(sum, bilinear_q20(v[0], v[1], v[2], v[3], lx, ly));
        }
    }

    #[test]
    fn normalization_is_the_u64_rule_literally() {
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        for len in [1usize, 3, 32, 64, 256] {
            for case in 0..260 {
                let mut d = [0i8; 256];
                for q in d[..len].iter_mut() {
                    *q = rng.next() as i8;
                }
                // The quotient's extremes: one non-zero channel (r = 256·|q| exactly), all −128.
                if case >= 200 {
                    d[..len].fill(if case < 230 { 0 } else { -128 });
                    d[case % len] = (case as u8).wrapping_mul(37) as i8;
                }
                let s: u64 = d[..len]
                    .iter()
                    .map(|&q| (i64::from(q) * i64::from(q)) as u64)
                    .sum();
                let mut want = d;
                if s != 0 {
                    let r = isqrt_u64(s << 16);
                    for q in want[..len].iter_mut() {
                        let m = u64::from(q.unsigned_abs());
                        let y = ((2 * m * 127 * 256 + r) / (2 * r)).min(127) as i8;
                        *q = if *q < 0 { -y } else { y };
                    }
                }
                normalize_descriptor(&mut d[..len]);
                assert_eq!(d[..len], want[..len]);
            }
        }
    }
}
