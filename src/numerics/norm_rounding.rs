//! NUMERICS.md §12's norm correction (`"normalize_rounding": "norm-exact"`): after the
//! per-component rounding, up to two single steps bring `Σ y²` to the nearest reachable value
//! of 127², so raw int8 inner products rank candidates as their cosines do.

/// The target `Σ y²` of a normalised descriptor at scale 1/127.
const TARGET: i32 = 127 * 127;
/// The number of correction steps: the second takes most of what the first leaves (mcu-c32,
/// 48 real pairs: the spread of `Σ y²` from ±88 to ±32 to ±12).
pub const NORM_STEPS: usize = 2;

/// [`super::normalize_descriptor`]'s output `d` with its norm corrected in place: up to
/// [`NORM_STEPS`] times, `E = Σ y² − 127²`; for `E > 0` every nonzero `y_c` may step one
/// towards zero (`Σ` changes by `1 − 2|y_c|`), for `E < 0` every `y_c` with `0 < |y_c| < 127`
/// one away from it (by `2|y_c| + 1`); the step with the smallest `|E + δ|`, the lowest `c`
/// among equals, is taken when `|E + δ| < |E|`. Zeros stay zero and no sign changes, so an
/// all-zero descriptor stays all zero.
#[cfg_attr(not(autoscaler_mclass), inline(always))]
pub fn correct_descriptor_norm(d: &mut [i8]) {
    if d.len() > 1 << 16 {
        // Σ y² would leave i32; no model has that many channels (MAX_CHANNELS is 256).
        return;
    }
    // Below 2¹⁶ values Σ y² < 2³⁰: the u32 sum is an i32.
    let mut e = super::descriptor_norm::sum_of_squares(d) as i32 - TARGET;
    for _ in 0..NORM_STEPS {
        if e == 0 {
            return;
        }
        // With m = |y_c|, a step towards zero (e > 0) gives `e + 1 − 2m`, one away (e < 0)
        // `e + 2m + 1`: both are `±(2m − t)` for the `t` below, so the search compares one
        // `|2m − t|` per component. `limit` excludes the components that may not step
        // (|y| = 127 away from zero); zeros never step.
        let (t, limit) = if e > 0 {
            (e + 1, 129u32)
        } else {
            (-e - 1, 127)
        };
        #[cfg(autoscaler_smlad)]
        let found = least_step_by_4(d, t, limit - 1, e.unsigned_abs());
        #[cfg(not(autoscaler_smlad))]
        let found = least_step::<{ cfg!(autoscaler_mclass) }>(d, t, limit - 1, e.unsigned_abs());
        let Some((_, best)) = found else {
            return;
        };
        let Some(y) = d.get_mut(best) else {
            return;
        };
        let toward_zero = e > 0;
        let m = i32::from(y.unsigned_abs());
        *y = match (toward_zero, *y > 0) {
            (true, true) | (false, false) => *y - 1,
            (true, false) | (false, true) => *y + 1,
        };
        e += if toward_zero { 1 - 2 * m } else { 2 * m + 1 };
    }
}

/// The lowest `c` of least `|2m − t|` below `bound` over the components with `1 ≤ m = |y_c| ≤
/// eligible`, and that error; `None` where no eligible component's error is below `bound`. `d`
/// has at most 2¹⁶ values.
///
/// Two walks, the same step (`both_walks_take_the_same_step`):
/// - `EARLY` (M-profile cores without the DSP extension, and Armv7E-M's cases beyond
///   `least_step_by_4`: no vectors, a branch is cheap): a component at a time, stopping
///   at the first of the least error there can be, `t`'s parity (`|2m − t| ≡ t mod 2`), which
///   on a typical descriptor comes a third of the way in.
/// - otherwise one minimum over keys `(|2m − t| − base)·2¹⁶ + c`, which order by error, then by
///   index; `base = max(t − 256, 0)` (`2m ≤ 256`, so every error is at least `base` and exceeds
///   it by at most 256) keeps them in u32 for every `t`, so the minimum is a vector reduction.
///   The branch per component went either way (whether it beat the best so far), and its
///   mispredictions were most of the search's time on the host; on the M7 the fold cost the
///   MCU model 8.7 M instructions at 160×120 (+4 %).
#[inline(always)]
fn least_step<const EARLY: bool>(
    d: &[i8],
    t: i32,
    eligible: u32,
    bound: u32,
) -> Option<(u32, usize)> {
    if EARLY {
        let floor = (t & 1) as u32;
        let mut best: Option<(u32, usize)> = None;
        let mut best_err = bound;
        for (c, &y) in d.iter().enumerate() {
            let m = i32::from(y.unsigned_abs());
            let err = (2 * m - t).unsigned_abs();
            // 1 ≤ m ≤ eligible as one unsigned compare (m = 0 wraps to u32::MAX).
            if err < best_err && ((m - 1) as u32) < eligible {
                best_err = err;
                best = Some((err, c));
                if err == floor {
                    break;
                }
            }
        }
        return best;
    }
    let base = (t - 256).max(0);
    // A fold, not `Iterator::min`: its `Option` kept LLVM from vectorising the loop well (3×
    // slower with AVX-512).
    let mut least = u32::MAX;
    for (c, &y) in d.iter().enumerate() {
        let m = i32::from(y.unsigned_abs());
        let err = ((2 * m - t).abs() - base) as u32;
        let key = if ((m - 1) as u32) < eligible {
            (err << 16) | c as u32
        } else {
            u32::MAX
        };
        least = least.min(key);
    }
    let err = (least >> 16) + base as u32;
    (least != u32::MAX && err < bound).then_some((err, (least & 0xffff) as usize))
}

/// [`least_step`] on Armv7E-M, four components a pass in byte and halfword lanes, for
/// descriptors of `4·k ≤ 128` values and `t ≤ 127` (the first step's `|E|` is below 88 on the
/// shipped models; others take the early walk): one minimum over keys `|2m − t|·128 + c`, as
/// the vector fold's, with no branch per component. Per word: `|y|` by SSUB8 and SEL, `2m` by
/// UADD8 (`2·128` wraps to 0, an error of `t`, which no bound below `t` accepts, as `|256 − t|`
/// is not), the ineligible components' `2m` set to 255 (`|255 − t| ≥ 128`, not below any bound
/// of a `t ≤ 127`, and above every eligible error below it); then per halfword pair the error
/// `|2m − t|` by two SSUB16 and SEL, the key by one ADD with the error shifted (below 2¹⁶ a
/// lane: no carry between lanes), and the running minimum by USUB16 and SEL. 6.5 instructions a
/// component where the early walk took about 12 (it seldom finds the parity floor early).
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn least_step_by_4(d: &[i8], t: i32, eligible: u32, bound: u32) -> Option<(u32, usize)> {
    let words = d.len() / 4;
    if d.len() % 4 != 0 || d.len() > 128 || words == 0 || !(0..=127).contains(&t) {
        return least_step::<true>(d, t, eligible, bound);
    }
    // Ineligible: `2m − 2 ≥ 2·eligible − 1` in a byte, `m = 0` wrapping to 254 (for the
    // steps towards zero, `eligible = 128`, no byte reaches 255: zeros count as eligible there,
    // harmlessly, their error `t` being above the bound `t − 1`).
    let limit = (2 * eligible).saturating_sub(1).min(255) * 0x0101_0101;
    let lanes_t = t as u32 * 0x0001_0001;
    let mut best = u32::MAX;
    // SAFETY: reads the `4·words = d.len()` bytes of `d` a word at a time (unaligned LDR is
    // allowed on M-profile cores), `words ≥ 1`; the pointer, the count and the running
    // minimum are the asm's own registers; no stack; flags and GE bits clobbered.
    unsafe {
        crate::arch::counted_loop!(
            [
                "ldr {x}, [{p}], #4",
                "ssub8 {a}, {zero}, {x}",
                "sel {x}, {a}, {x}",
                "uadd8 {x}, {x}, {x}",
                "usub8 {a}, {x}, {two}",
                "usub8 {a}, {a}, {limit}",
                "mvn {b}, {zero}",
                "sel {x}, {b}, {x}",
                "uxtb16 {a}, {x}",
                "uxtb16 {x}, {x}, ror #8",
                "ssub16 {b}, {a}, {tt}",
                "ssub16 {a}, {tt}, {a}",
                "sel {b}, {a}, {b}",
                "add {b}, {idx}, {b}, lsl #7",
                "usub16 {a}, {best}, {b}",
                "sel {best}, {b}, {best}",
                "ssub16 {b}, {x}, {tt}",
                "ssub16 {a}, {tt}, {x}",
                "sel {b}, {a}, {b}",
                "add {b}, {idx}, {b}, lsl #7",
                "add {b}, {b}, #0x00010001",
                "usub16 {a}, {best}, {b}",
                "sel {best}, {b}, {best}",
                "add {idx}, {idx}, #0x00040004",
            ],
            advance [p = d.as_ptr(), idx = 0x0002_0000u32],
            count words,
            keep [best = best],
            read [zero = 0u32, two = 0x0202_0202u32, limit = limit, tt = lanes_t],
            scratch [x, a, b],
            options(nostack, readonly),
        );
    }
    let key = (best & 0xffff).min(best >> 16);
    let err = key >> 7;
    (err < bound).then_some((err, (key & 127) as usize))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::numerics::normalize_descriptor;

    fn norm2(d: &[i8]) -> i32 {
        d.iter().map(|&y| i32::from(y) * i32::from(y)).sum()
    }

    #[test]
    fn steps_take_the_component_that_lands_nearest_127_squared() {
        // 126² + 15² + 3² + 5² = 127² + 6. Steps towards zero change Σ by −251, −29, −5, −9:
        // 3 → 2 leaves 1; then no step (−251, −29, −3, −9) gets below |1|.
        let mut v: [i8; 4] = [126, 15, 3, 5];
        assert_eq!(norm2(&v) - TARGET, 6);
        correct_descriptor_norm(&mut v);
        assert_eq!(v, [126, 15, 2, 5]);
        assert_eq!(norm2(&v) - TARGET, 1);
        // Too long by 4: 1 → 0 (−1) leaves 3, and neither −251 nor −31 improves on that.
        let mut w: [i8; 3] = [-126, 16, 1];
        assert_eq!(norm2(&w) - TARGET, 4);
        correct_descriptor_norm(&mut w);
        assert_eq!(w, [-126, 16, 0]);
        // Too short by 29 (14400 + 1600 + 100): +21 (10 → 11) leaves −8, then +3 is not
        // there (no |y| = 1) and +81 (−40 → −41) overshoots: −8 stays.
        let mut v = [-120i8, 0, -40, 10, 0];
        assert_eq!(norm2(&v) - TARGET, -29);
        correct_descriptor_norm(&mut v);
        assert_eq!(v, [-120, 0, -40, 11, 0]);
    }

    /// The rule as NUMERICS.md §12 words it, one candidate step after another.
    fn correct_as_specified(d: &mut [i8]) {
        let mut e = norm2(d) - TARGET;
        for _ in 0..NORM_STEPS {
            if e == 0 {
                return;
            }
            let mut best: Option<(usize, i32)> = None;
            let mut best_err = e.abs();
            for (c, &y) in d.iter().enumerate() {
                let m = i32::from(y.unsigned_abs());
                let delta = match (e > 0, m) {
                    (_, 0) => continue,
                    (true, m) => 1 - 2 * m,
                    (false, 127..) => continue,
                    (false, m) => 2 * m + 1,
                };
                if (e + delta).abs() < best_err {
                    best_err = (e + delta).abs();
                    best = Some((c, delta));
                }
            }
            let Some((c, delta)) = best else {
                return;
            };
            d[c] = if (e > 0) == (d[c] > 0) {
                d[c] - 1
            } else {
                d[c] + 1
            };
            e += delta;
        }
    }

    #[test]
    fn the_search_takes_the_step_the_rule_words() {
        let mut next = crate::test_rng::xorshift(35);
        for trial in 0..20_000 {
            let n = 1 + (next() % 40) as usize;
            let mut buffer = [0i8; 40];
            let d = &mut buffer[..n];
            for y in d.iter_mut() {
                *y = match next() % 8 {
                    0 => 0,
                    1 => 127,
                    2 => -127,
                    3 => -128,
                    _ => next() as i8,
                };
            }
            if trial % 2 == 0 {
                normalize_descriptor(d);
            }
            let mut expected = buffer;
            correct_as_specified(&mut expected[..n]);
            correct_descriptor_norm(&mut buffer[..n]);
            assert_eq!(buffer, expected, "trial {trial}");
        }
    }

    /// The early-exit walk (M-profile) and the fold (everywhere else) pick the same step.
    #[test]
    fn both_walks_take_the_same_step() {
        let mut next = crate::test_rng::xorshift(36);
        for _ in 0..50_000 {
            let n = 1 + (next() % 64) as usize;
            let mut d = [0i8; 64];
            for y in d[..n].iter_mut() {
                *y = match next() % 6 {
                    0 => 0,
                    1 => (next() % 8) as i8,
                    _ => next() as i8,
                };
            }
            let t = (next() % 600) as i32;
            let eligible = [126, 128][(next() % 2) as usize];
            let bound = [1, 2, 7, 40, 300, 700, u32::MAX][(next() % 7) as usize];
            assert_eq!(
                least_step::<true>(&d[..n], t, eligible, bound),
                least_step::<false>(&d[..n], t, eligible, bound),
                "{:?} t = {t}",
                &d[..n]
            );
        }
    }

    #[test]
    fn the_all_zero_descriptor_stays_all_zero() {
        let mut z = [0i8; 8];
        correct_descriptor_norm(&mut z);
        assert_eq!(z, [0; 8]);
    }

    #[test]
    fn the_spread_of_normalised_norms_shrinks() {
        let mut seed = 7u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let (mut before, mut after) = (0i64, 0i64);
        for _ in 0..2000 {
            let mut d: [i8; 32] = core::array::from_fn(|_| (next() % 255) as i8);
            normalize_descriptor(&mut d);
            let e0 = norm2(&d) - TARGET;
            correct_descriptor_norm(&mut d);
            let e1 = norm2(&d) - TARGET;
            assert!(e1.abs() <= e0.abs());
            before += i64::from(e0 * e0);
            after += i64::from(e1 * e1);
        }
        assert!(after * 20 < before, "mean square {before} → {after}");
    }
}
