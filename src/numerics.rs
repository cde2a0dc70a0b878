//! The code form of `docs/NUMERICS.md`: every integer rule the engine uses, and the few
//! float-to-integer conversions the converter (`tools/convert-weights`) needs so that both sides
//! share one implementation. Each function cites its section.
//!
//! All functions are total: no input makes them panic (degenerate inputs are documented).

mod descriptor_norm;
mod input_norm;
mod norm_rounding;
mod requant;
mod resample;

pub use descriptor_norm::normalize_descriptor;
pub(crate) use descriptor_norm::normalize_descriptors;
pub use input_norm::{input_norm_table, ChannelSums, INPUT_NORM_MIN_STD, INPUT_NORM_TARGET};
pub use norm_rounding::{correct_descriptor_norm, NORM_STEPS};

#[cfg(autoscaler_smlad)]
pub(crate) use requant::short_rescale_pair;
pub use requant::{
    clamp_i8, multiplier_is_valid, quantize_multiplier, requantize, OutputStage, Rescale,
    ShortRescale,
};
pub(crate) use resample::blend_rows;
pub use resample::{
    bilinear_q20, bilinear_weights, input_pixel, luma, pyramid_pixel, pyramid_size, resample_tap,
    rgb565_channel, upsample_q4, Tap, TapWalk,
};

/// Largest number of scales a model has (FORMAT.md §2 header byte 20).
pub const MAX_SCALES: usize = 4;

/// Q15 one: the attention weight of a single term (NUMERICS.md §6, §7).
pub const Q15_ONE: u32 = 1 << 15;

/// `E[0]` of the softmax table (NUMERICS.md §6).
pub const SOFTMAX_ONE: u32 = 1 << 16;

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

/// `floor(sqrt(v))`, exact, by the bit-by-bit method (no floats: the same on every target),
/// for each unsigned width a rule needs.
macro_rules! isqrt_exact {
    ($(#[$doc:meta])* $name:ident, $t:ty) => {
        $(#[$doc])*
        pub fn $name(v: $t) -> $t {
            let mut rem = v;
            let mut root: $t = 0;
            let mut bit: $t = 1 << (<$t>::BITS - 2);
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
    };
}
isqrt_exact!(
    /// `floor(sqrt(v))`, exact, by the bit-by-bit method (no floats: the same on every target).
    isqrt_u64,
    u64
);
isqrt_exact!(
    /// [`isqrt_u64`] for the u128 variances of NUMERICS.md §13.
    isqrt_u128,
    u128
);

/// [`isqrt_u64`]`(s·2¹⁶)` for a u32 `s`, in u32 arithmetic: the digit-by-digit method on the
/// 8 zero bit pairs past `s`, from the state it has after `s`'s own pairs — root `a =
/// ⌊√s⌋` and remainder `s − a²` — with `a` found by Newton's iteration (a handful of UDIVs
/// where `s`'s 16 pairs took about 170 instructions on Cortex-M). The partial root stays
/// below 2²⁴ and the remainder below 2²⁵.
#[cfg_attr(not(autoscaler_mclass), inline(always))]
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

/// `⌊√s⌋`, exact: Newton's iteration from a start at or above the root, which decreases to the
/// floor and stops there.
///
/// The start is the tangent of √ at 2 on `s = 2²ᵉ·t`, `t ∈ [1, 4)`: `2ᵉ·(t + 2)/(2√2)`, above
/// the root (√ is concave) by at most 6 %, so two steps and the stopping one follow (a power of
/// two above the root, up to 41 % off, took four to six divisions: a third of §12's
/// normalisation on the host). Rounded up throughout, so it stays at or above the root.
#[cfg_attr(not(autoscaler_mclass), inline(always))]
fn isqrt_u32(s: u32) -> u32 {
    if s < 2 {
        return s;
    }
    let e = (31 - s.leading_zeros()) / 2;
    // ⌈2¹⁶ / (2√2)⌉; (s >> e) + 1 ≥ s / 2ᵉ, and the final + 1 covers the shift's floor.
    let tangent = (u64::from(s >> e) + (2 << e) + 1) * 23_171;
    let mut x = (tangent >> 16) as u32 + 1;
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

    /// NUMERICS.md §8 written out: the output stage is the saturating sum of the two
    /// requantizations and the output zero point, clamped to `[lo, 127]`.
    #[test]
    fn output_stage_is_numerics_8() {
        let accs = [i32::MIN, -1 << 20, -300, -1, 0, 1, 77, 1 << 20, i32::MAX];
        let channels = [
            (0, 0, 62),
            (5, 1 << 30, 31),
            (-9, i32::MAX, 40),
            (i32::MAX, 1 << 30, 1),
        ];
        for relu in [false, true] {
            for z_out in [-128i8, -3, 0, 12, 127] {
                for residual in [None, Some((-7i8, 1 << 30, 31)), Some((100, i32::MAX, 1))] {
                    let stage = OutputStage::new(z_out, relu, residual);
                    let lo = if relu { z_out } else { -128 };
                    assert_eq!((stage.z_out(), stage.lo()), (z_out, lo));
                    for acc in accs {
                        for (b, m, n) in channels {
                            for r in [-128i8, -1, 0, 127] {
                                let mut v = i32::from(z_out).saturating_add(requantize(
                                    acc.saturating_add(b),
                                    m,
                                    n,
                                ));
                                if let Some((zr, mr, nr)) = residual {
                                    v = v.saturating_add(requantize(
                                        i32::from(r) - i32::from(zr),
                                        mr,
                                        nr,
                                    ));
                                }
                                let want = v.clamp(i32::from(lo), 127) as i8;
                                assert_eq!(stage.apply(acc, (b, m, n), r), want);
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn isqrt_shifted16_is_isqrt_u64() {
        let mut next = crate::test_rng::xorshift(0x9e37_79b9_7f4a_7c15);
        // Every value to 70,000, a sweep of the descriptor range (below 2²¹), the edge of the
        // counting-down path (2²⁶) and of u32.
        let edges = (0..70_000u32)
            .chain((70_000..1 << 21).step_by(7))
            .chain((1 << 26) - 3..(1 << 26) + 3)
            .chain([u32::MAX, u32::MAX - 1, 1 << 31, (1 << 31) - 1]);
        let random = (0..200_000).map(|_| {
            let state = next();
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
    fn rgb565_channels_expand_every_field() {
        // Every field value of each channel, through the word both ways round.
        for v in 0u16..32 {
            let expected = ((v << 3) | (v >> 2)) as u8;
            assert_eq!(rgb565_channel(v << 11, 0), expected);
            assert_eq!(rgb565_channel(v, 2), expected);
        }
        for v in 0u16..64 {
            assert_eq!(rgb565_channel(v << 5, 1), ((v << 2) | (v >> 4)) as u8);
        }
        assert_eq!(rgb565_channel(0xffff, 0), 255);
        assert_eq!(rgb565_channel(0xffff, 1), 255);
        assert_eq!(rgb565_channel(0xffff, 2), 255);
        // Fields do not leak into each other.
        assert_eq!(rgb565_channel(0x07ff, 0), 0);
        assert_eq!(rgb565_channel(0xf81f, 1), 0);
        assert_eq!(rgb565_channel(0xffe0, 2), 0);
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
}
