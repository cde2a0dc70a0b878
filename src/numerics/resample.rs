//! NUMERICS.md §1–§5: pixels to int8 inputs, pyramid sizes, the resampling taps shared by the
//! pyramid and up-sampling, and the bilinear sums.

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
// Out of line on Cortex-M; inlined elsewhere, into the vector kernels' `lanes` functions.
#[cfg_attr(autoscaler_mclass, inline(never))]
#[cfg_attr(not(autoscaler_mclass), inline(always))]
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
            crate::arch::counted_loop!(
                [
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
                ],
                advance [top = top.as_ptr(), bottom = bottom.as_ptr(), v = v.as_mut_ptr()],
                count words,
                read [w = w],
                scratch [t, b, te, be, x],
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

/// Channel `ch` (0 R, 1 G, 2 B) of an RGB565 word as a u8 (NUMERICS.md §1): the 5- or 6-bit
/// field with its top bits repeated below it, `r8 = r5·8 + r5/4`, `g8 = g6·4 + g6/16`, so that
/// 0 is 0 and a full field is 255.
#[inline(always)]
pub fn rgb565_channel(word: u16, ch: usize) -> u8 {
    match ch {
        0 => {
            let r5 = (word >> 11) as u8;
            (r5 << 3) | (r5 >> 2)
        }
        1 => {
            let g6 = ((word >> 5) & 0x3f) as u8;
            (g6 << 2) | (g6 >> 4)
        }
        _ => {
            let b5 = (word & 0x1f) as u8;
            (b5 << 3) | (b5 >> 2)
        }
    }
}

/// Luma of an RGB pixel: `Y = (77·R + 150·G + 29·B + 128) >> 8` (NUMERICS.md §1).
#[inline]
pub fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((77 * u32::from(r) + 150 * u32::from(g) + 29 * u32::from(b) + 128) >> 8) as u8
}
