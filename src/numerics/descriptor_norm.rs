//! NUMERICS.md §12's normalisation of int8 descriptors to unit L2 norm at scale 1/127: the
//! rule ([`normalize_descriptor`]), its division as an exact multiply-shift ([`Reciprocal`]),
//! and the sum of squares it shares with the norm correction (`norm_rounding.rs`).

use super::correct_descriptor_norm;

/// Scales one int8 descriptor (zero point 0) to unit L2 norm at scale 1/127 in place
/// (NUMERICS.md §12): `S = Σ q²`, `r = isqrt(S·2¹⁶)`,
/// `y = sign(q)·((2·|q|·127·2⁸ + r) div (2r))` clamped to ±127; all zero stays all zero.
#[cfg_attr(not(autoscaler_mclass), inline(always))]
pub fn normalize_descriptor(d: &mut [i8]) {
    // In u32 below 2¹⁸ channels (Σ q² ≤ 2¹⁴ per channel), and then the root in u32 too
    // (`isqrt_shifted16`): 64-bit arithmetic is two to four instructions per step on Cortex-M.
    let (s, r) = if d.len() < 1 << 18 {
        let s = sum_of_squares(d);
        (u64::from(s), u64::from(super::isqrt_shifted16(s)))
    } else {
        let s: u64 = d.iter().map(|&q| u64::from(q.unsigned_abs()).pow(2)).sum();
        (s, super::isqrt_u64(s << 16))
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
        // (`r ≥ 2²⁴`, from 2¹⁸ values on, takes the u64 rule below.)
        Some((den, r)) if den > 0 && r < 1 << 24 => {
            #[cfg(autoscaler_smlad)]
            let done = divide_by_2(d, r, den);
            #[cfg(not(autoscaler_smlad))]
            let done = 0;
            // `2·|q|·127·2⁸ + r < 2²³ + 2²⁴` (`r < 2²⁴`, as for every `S < 2³²`), so the quotient is a
            // multiply and a shift ([`Reciprocal`]): one division per descriptor, not one per
            // value, and a loop LLVM vectorises.
            let rest = d.get_mut(done..).unwrap_or(&mut []);
            // (On Armv7E-M the asm leaves at most one value: no reciprocal, a u64 division
            // there, for an even channel count.)
            let reciprocal = match rest.is_empty() {
                true => return,
                false => Reciprocal::new(den as u32),
            };
            let r = r as u32;
            for q in rest.iter_mut() {
                let y = reciprocal.quotient(u32::from(q.unsigned_abs()) * (2 * 127 * 256) + r);
                // r ≥ 256·|q| (S ≥ q²), so y ≤ 32512·|q|/r + 1/2 < 128: the clamp to 127
                // never acts; it keeps the cast exact for any input.
                let y = y.min(127) as i8;
                *q = if *q < 0 { -y } else { y };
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

/// §12 on every `channels`-value descriptor of `descriptors`: [`normalize_descriptor`], then
/// with `exact` (`"norm-exact"`) [`correct_descriptor_norm`]. Inlined whole on the hosts, so that a vector
/// kernel's [`crate::conv::ConvKernel`] compiles it for its registers (the run's normalise stage).
#[cfg_attr(not(autoscaler_mclass), inline(always))]
pub(crate) fn normalize_descriptors(descriptors: &mut [i8], channels: usize, exact: bool) {
    for px in descriptors.chunks_exact_mut(channels.max(1)) {
        normalize_descriptor(px);
        if exact {
            correct_descriptor_norm(px);
        }
    }
}

/// `a div b` for every `a < 2²⁵` as `(a·m) >> k`, exactly: with `l = ⌈log₂ b⌉`, `k = 25 + l`
/// and `m = ⌊2ᵏ / b⌋ + 1`, `2ᵏ < m·b ≤ 2ᵏ + b ≤ 2ᵏ + 2ˡ`, which is the condition of Granlund
/// and Montgomery's theorem 4.2 ("Division by invariant integers using multiplication", 1994)
/// for `N = 25`: `⌊m·a / 2ᵏ⌋ = ⌊a / b⌋` for `0 ≤ a < 2ᴺ`. `m < 2²⁶`, so `a·m < 2⁵¹`.
#[derive(Clone, Copy)]
struct Reciprocal {
    /// Below 2²⁶: a u32, so the product is one 32 × 32 → 64-bit multiply per lane.
    m: u32,
    k: u32,
}

impl Reciprocal {
    /// The reciprocal of `b` (at least 2, below 2²⁵).
    #[inline(always)]
    fn new(b: u32) -> Reciprocal {
        let b = b.clamp(2, (1 << 25) - 1);
        let k = 25 + (32 - (b - 1).leading_zeros());
        Reciprocal {
            m: ((1u64 << k) / u64::from(b) + 1) as u32,
            k,
        }
    }

    /// `a div b`, for `a < 2²⁵`.
    #[inline(always)]
    fn quotient(&self, a: u32) -> u32 {
        ((u64::from(a) * u64::from(self.m)) >> self.k) as u32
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
            crate::arch::counted_loop!(
                [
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
                ],
                advance [p = d.as_mut_ptr()],
                count pairs,
                read [r = r, k = 2 * 127 * 256, den = den],
                scratch [q0, q1, t0, t1],
                options(nostack),
            );
        }
    })
}

/// `Σ q²` over `d` (below 2¹⁸ values, so it fits u32).
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
pub(super) fn sum_of_squares(d: &[i8]) -> u32 {
    d.iter()
        .map(|&q| (i32::from(q) * i32::from(q)) as u32)
        .sum()
}

/// [`sum_of_squares`] on Armv7E-M: each word's four values widened in two SXTB16s and squared
/// and summed in pairs by two SMLADs (7 instructions per 4 values, where the compiled loop took
/// 14). SMLAD adds in wrapping i32, whose bits are the u32 sum's (below 2³²).
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
pub(super) fn sum_of_squares(d: &[i8]) -> u32 {
    let mut sum = 0u32;
    let done = crate::arch::in_groups(d.len(), 4, |words| {
        // SAFETY: reads the first `4·words ≤ d.len()` bytes of `d` a word at a time (unaligned
        // LDR is allowed on M-profile cores); the pointer and count are the asm's own
        // registers; no stack; flags clobbered (SUBS).
        unsafe {
            crate::arch::counted_loop!(
                [
                    "ldr {x}, [{p}], #4",
                    "sxtb16 {a}, {x}",
                    "sxtb16 {b}, {x}, ror #8",
                    "smlad {s}, {a}, {a}, {s}",
                    "smlad {s}, {b}, {b}, {s}",
                ],
                advance [p = d.as_ptr()],
                count words,
                keep [s = sum],
                scratch [x, a, b],
                options(nostack, readonly),
            );
        }
    });
    d[done..].iter().fold(sum, |s, &q| {
        s.wrapping_add((i32::from(q) * i32::from(q)) as u32)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::numerics::isqrt_u64;
    use crate::test_rng::xorshift;

    #[test]
    fn reciprocal_quotients_are_exact() {
        let mut next = xorshift(0x2545_f491_4f6c_dd1d);
        let check = |b: u32, next: &mut dyn FnMut() -> u64| {
            let reciprocal = Reciprocal::new(b);
            let b64 = u64::from(b);
            let one = |a: u64| {
                if a < 1 << 25 {
                    let a = a as u32;
                    assert_eq!(reciprocal.quotient(a), a / b, "{a} / {b}");
                }
            };
            for k in (1..4).chain([(1 << 25) / b64]) {
                for a in [k * b64 - 1, k * b64, k * b64 + 1] {
                    one(a);
                }
            }
            for a in [0, (1 << 25) - 1] {
                one(a);
            }
            for _ in 0..40 {
                one(next() % (1 << 25));
            }
        };
        for b in (2u32..5000).chain([(1 << 24) - 1, 1 << 24, (1 << 24) + 1, (1 << 25) - 1]) {
            check(b, &mut next);
        }
        for _ in 0..5000 {
            let b = 2 + (next() % ((1 << 25) - 2)) as u32;
            check(b, &mut next);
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
    fn normalization_is_the_u64_rule_literally() {
        let mut next = xorshift(0x9e37_79b9_7f4a_7c15);
        for len in [1usize, 3, 32, 64, 256] {
            for case in 0..260 {
                let mut d = [0i8; 256];
                for q in d[..len].iter_mut() {
                    *q = next() as i8;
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
