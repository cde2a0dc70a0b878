//! The AVX2 and AVX-VNNI kernels' requantization of their i32 accumulators (NUMERICS.md §8):
//! on i32/i64 lanes where the layer's prepared flag says no step can saturate, through the
//! scalar [`crate::numerics`] functions otherwise and for channel tails.

use core::arch::x86_64::*;

use crate::error::{internal, Error};
use crate::format::Layer;
use crate::numerics::OutputStage;

use super::super::mac::{Lanes, Store};
use super::super::words::view;
use super::super::{output_stage, Params};
use super::pack::{shift_constants, CONSTANT_ROWS};
use super::Avx2;

/// The requantization of `layer` from its constant rows and flag (the first
/// `CONSTANT_ROWS·n8 + 1` words of `form`); `None` if `form` is shorter.
pub(super) fn requant_of<'a>(
    layer: &Layer<'a>,
    form: &'a [i64],
    n8: usize,
    correction: Option<&'a [i32]>,
) -> Option<Requant<'a>> {
    let rec = &layer.record;
    let row = |r: usize| form.get(r * n8..(r + 1) * n8);
    let bias_mult = view::<i32>(row(3)?);
    let fast_ok = *form.get(CONSTANT_ROWS * n8)? == 1;
    let residual = rec.residual.then(|| {
        let (round, shift, correction) = shift_constants(rec.residual_shift.clamp(1, 62));
        Residual {
            zero: i32::from(rec.residual_zero),
            mult: rec.residual_multiplier,
            round,
            shift,
            correction,
        }
    });
    let fast = if fast_ok {
        Some(Fast {
            round: row(0)?,
            shift: row(1)?,
            correction: row(2)?,
            bias: bias_mult.get(..n8)?,
            mult: bias_mult.get(n8..2 * n8)?,
            residual,
        })
    } else {
        None
    };
    Some(Requant {
        params: Params::of(layer),
        correction,
        stage: output_stage(layer),
        cout: usize::from(rec.out_channels),
        fast,
    })
}

/// How accumulators become output bytes.
pub(super) struct Requant<'a> {
    params: Params<'a>,
    /// Added (wrapping) to an accumulator before the scalar requantization: the AVX-VNNI
    /// kernel's `−(z_in + 128)·Σw` (its accumulators are `Σ w·u`).
    correction: Option<&'a [i32]>,
    stage: OutputStage,
    cout: usize,
    fast: Option<Fast<'a>>,
}

/// Constants of the vectorised requantization, used when bounds computed from the layer's
/// weights, biases and multipliers show that no step of NUMERICS.md §8 can saturate:
/// `acc + bias`, `rq(·)`, `z_out + rq + rq_res` all fit i32, so 8 channels go through i32
/// lanes with only the final clamp (the multiply and shift run on even/odd i64 lanes).
struct Fast<'a> {
    /// Per 8-channel block, the 4 even channels then the 4 odd ones: `2ⁿ⁻¹ ⊕ 2⁶³`.
    round: &'a [i64],
    /// `n`, laid out as `round`.
    shift: &'a [i64],
    /// `2⁶³⁻ⁿ`, laid out as `round`.
    correction: &'a [i64],
    /// Bias, per channel.
    bias: &'a [i32],
    /// `M`, per channel.
    mult: &'a [i32],
    residual: Option<Residual>,
}

/// The residual term's constants (NUMERICS.md §9), as [`Fast`] has them.
#[derive(Clone, Copy)]
struct Residual {
    zero: i32,
    mult: i32,
    round: i64,
    shift: i64,
    correction: i64,
}

/// [`store`], for [`super::super::mac::Blocked`]: the token of either kernel proves AVX2.
impl<L: Lanes<Acc = __m256i> + Into<Avx2>> Store<L> for Requant<'_> {
    #[inline(always)]
    fn store<const P: usize, const NV: usize>(
        &self,
        lanes: L,
        acc: &[[__m256i; NV]; P],
        c0: usize,
        n: usize,
        output: &mut [i8],
        at: impl Fn(usize) -> usize,
    ) -> Result<(), Error> {
        let _: Avx2 = lanes.into();
        // SAFETY: an `Avx2` token exists only where the CPU has AVX2.
        unsafe { store::<P, NV>(acc, self, c0, n, output, at) }
    }
}

/// Requantizes `P` pixels × `NV`·8 channels of accumulators (channels `c0..`) and stores the
/// first `n` pixels' valid channels at `output[at(j) + c0..]`.
///
/// # Safety
/// The CPU must have AVX2. (Not a `#[target_feature]` function so that it can be
/// `#[inline(always)]`: inlined into its AVX2 callers, which then inline [`store_fast`].)
#[inline(always)]
pub(super) unsafe fn store<const P: usize, const NV: usize>(
    acc: &[[__m256i; NV]; P],
    rq: &Requant<'_>,
    c0: usize,
    n: usize,
    output: &mut [i8],
    at: impl Fn(usize) -> usize,
) -> Result<(), Error> {
    if let Some(fast) = &rq.fast {
        if c0 + 8 * NV <= rq.cout {
            // Not `array::from_fn`, whose call of `at` is not always inlined.
            let mut bases = [0; P];
            for (j, b) in bases.iter_mut().enumerate() {
                *b = at(j);
            }
            // SAFETY: the caller guarantees AVX2.
            return unsafe { store_fast::<P, NV>(acc, fast, rq, c0, n, output, &bases) };
        }
    }
    for (j, a) in acc.iter().enumerate().take(n) {
        let base = at(j);
        for (v, &sum) in a.iter().enumerate() {
            let mut lanes = [0i32; 8];
            // SAFETY: `lanes` is 8 writable i32 (32 bytes); the store writes all of them (AVX,
            // which the caller guarantees).
            unsafe { _mm256_storeu_si256(lanes.as_mut_ptr().cast(), sum) };
            let c = c0 + 8 * v;
            for (l, &acc) in lanes.iter().enumerate() {
                if c + l < rq.cout {
                    let d = &mut output[base + c + l];
                    *d = requantize_scalar(acc, rq, c + l, *d);
                }
            }
        }
    }
    Ok(())
}

/// NUMERICS.md §8 output of channel `o` from its accumulator, exactly as the portable kernel
/// computes it (`r` is the residual input stored in place).
#[inline]
fn requantize_scalar(acc: i32, rq: &Requant<'_>, o: usize, r: i8) -> i8 {
    // Exact: the true accumulator fits i32 (|acc| ≤ 255·9·256·128).
    let acc = match rq.correction {
        Some(c) => acc.wrapping_add(c.get(o).copied().unwrap_or(0)),
        None => acc,
    };
    rq.stage.apply(acc, rq.params.channel(o), r)
}

/// `(x·m + 2ⁿ⁻¹) >> n` per i32 lane (the caller guarantees the results fit i32): even lanes by
/// `vpmuldq` directly, odd lanes shifted down first; the arithmetic 64-bit shift AVX2 lacks is
/// a logical one on `x ⊕ 2⁶³` minus `2⁶³⁻ⁿ` (see [`shift_constants`]). Each pair holds the even
/// lanes' constants, then the odd lanes'.
#[target_feature(enable = "avx2")]
#[inline]
fn mul_round_shift(
    x: __m256i,
    m: __m256i,
    round: (__m256i, __m256i),
    shift: (__m256i, __m256i),
    correction: (__m256i, __m256i),
) -> __m256i {
    let even = _mm256_add_epi64(_mm256_mul_epi32(x, m), round.0);
    let even = _mm256_sub_epi64(_mm256_srlv_epi64(even, shift.0), correction.0);
    // vpmuldq reads the low i32 of each i64 lane: move the odd lanes there (a shuffle, not a
    // shift, so that LLVM keeps the signed multiply).
    let odd = _mm256_mul_epi32(
        _mm256_shuffle_epi32::<0xF5>(x),
        _mm256_shuffle_epi32::<0xF5>(m),
    );
    let odd = _mm256_add_epi64(odd, round.1);
    let odd = _mm256_sub_epi64(_mm256_srlv_epi64(odd, shift.1), correction.1);
    _mm256_blend_epi32::<0xAA>(even, _mm256_slli_epi64::<32>(odd))
}

/// The vectorised requantization for a whole block whose `NV`·8 channels are all valid: the
/// per-channel constants are loaded once, then every pixel `j < n` is requantized and stored
/// at `output[bases[j] + c0..]` (residual read from there first).
#[target_feature(enable = "avx2")]
#[inline]
fn store_fast<const P: usize, const NV: usize>(
    acc: &[[__m256i; NV]; P],
    fast: &Fast<'_>,
    rq: &Requant<'_>,
    c0: usize,
    n: usize,
    output: &mut [i8],
    bases: &[usize; P],
) -> Result<(), Error> {
    let z_out = _mm256_set1_epi32(i32::from(rq.stage.z_out()));
    let lo = _mm256_set1_epi32(i32::from(rq.stage.lo()));
    let hi = _mm256_set1_epi32(127);
    // Gathers byte 0 of each i32 lane after the two packs: dwords 0 and 4.
    let gather = _mm256_setr_epi32(0, 4, 0, 4, 0, 4, 0, 4);
    let res = fast.residual.map(|r| {
        (
            _mm256_set1_epi32(r.zero),
            _mm256_set1_epi32(r.mult),
            _mm256_set1_epi64x(r.round),
            _mm256_set1_epi64x(r.shift),
            _mm256_set1_epi64x(r.correction),
        )
    });
    for v in 0..NV {
        let c = c0 + 8 * v;
        let bias = lanes32(fast.bias, c);
        let mult = lanes32(fast.mult, c);
        let round = (lanes64(fast.round, c), lanes64(fast.round, c + 4));
        let shift = (lanes64(fast.shift, c), lanes64(fast.shift, c + 4));
        let corr = (lanes64(fast.correction, c), lanes64(fast.correction, c + 4));
        for j in 0..n.min(P) {
            let Some((dst, _)) = output[bases[j] + c..].split_first_chunk_mut::<8>() else {
                return Err(internal());
            };
            let s = _mm256_add_epi32(acc[j][v], bias);
            let mut y = _mm256_add_epi32(mul_round_shift(s, mult, round, shift, corr), z_out);
            if let Some((zero, m, r_round, r_shift, r_corr)) = res {
                // SAFETY: `dst` is 8 readable bytes; the load reads 8.
                let r8 = unsafe { _mm_loadl_epi64(dst.as_ptr().cast()) };
                let x = _mm256_sub_epi32(_mm256_cvtepi8_epi32(r8), zero);
                y = _mm256_add_epi32(
                    y,
                    mul_round_shift(
                        x,
                        m,
                        (r_round, r_round),
                        (r_shift, r_shift),
                        (r_corr, r_corr),
                    ),
                );
            }
            let y = _mm256_min_epi32(_mm256_max_epi32(y, lo), hi);
            // In [−128, 127] already: the saturating packs keep the values.
            let y = _mm256_packs_epi32(y, y);
            let y = _mm256_packs_epi16(y, y);
            let y = _mm256_permutevar8x32_epi32(y, gather);
            // SAFETY: `dst` is 8 writable bytes; the store writes 8.
            unsafe { _mm_storel_epi64(dst.as_mut_ptr().cast(), _mm256_castsi256_si128(y)) };
        }
    }
    Ok(())
}

/// Loads 8 i32 lanes from `s[c..c + 8]`.
#[target_feature(enable = "avx2")]
#[inline]
fn lanes32(s: &[i32], c: usize) -> __m256i {
    let s = &s[c..c + 8];
    // SAFETY: `s` has exactly 8 i32 (32 bytes), checked by the slice above.
    unsafe { _mm256_loadu_si256(s.as_ptr().cast()) }
}

/// Loads 4 i64 lanes from `s[c..c + 4]`.
#[target_feature(enable = "avx2")]
#[inline]
fn lanes64(s: &[i64], c: usize) -> __m256i {
    let s = &s[c..c + 4];
    // SAFETY: `s` has exactly 4 i64 (32 bytes), checked by the slice above.
    unsafe { _mm256_loadu_si256(s.as_ptr().cast()) }
}

#[cfg(test)]
mod tests {
    use super::super::{pack, Avx2};
    use super::*;
    use crate::numerics::requantize;

    /// The logical-shift form of the arithmetic shift with rounding equals `requantize` at the
    /// extremes of every valid shift, on all 8 lanes (even and odd use different constants).
    #[test]
    fn mul_round_shift_matches_requantize() {
        let Some(_token) = Avx2::detect() else {
            return;
        };
        let mut next = crate::test_rng::xorshift(0x9e37_79b9_7f4a_7c15u64);
        for case in 0..4000 {
            let n: [u8; 8] = core::array::from_fn(|_| 1 + (next() % 62) as u8);
            let m: [i32; 8] = core::array::from_fn(|_| match next() % 3 {
                0 => i32::MAX,
                1 => 0,
                _ => (1 << 30) + (next() >> 34) as i32,
            });
            let x: [i32; 8] = core::array::from_fn(|_| match next() % 4 {
                0 => i32::MIN,
                1 => i32::MAX,
                _ => next() as i32,
            });
            let mut c = [[0i64; 8]; 3];
            for o in 0..8 {
                let at = pack::lane_order(o);
                (c[0][at], c[1][at], c[2][at]) = shift_constants(n[o]);
            }
            // Where the true result does not fit i32 the kernel never runs this path: compare
            // the i64 results' low halves with the unclamped formula instead.
            let want: [i32; 8] = core::array::from_fn(|o| {
                ((i64::from(x[o]) * i64::from(m[o]) + (1i64 << (n[o] - 1))) >> n[o]) as i32
            });
            // SAFETY: the token shows AVX2; the loads read 32 bytes from 8-lane arrays.
            let got = unsafe {
                let v = |s: &[i64], at: usize| _mm256_loadu_si256(s[at..at + 4].as_ptr().cast());
                let r = mul_round_shift(
                    _mm256_loadu_si256(x.as_ptr().cast()),
                    _mm256_loadu_si256(m.as_ptr().cast()),
                    (v(&c[0], 0), v(&c[0], 4)),
                    (v(&c[1], 0), v(&c[1], 4)),
                    (v(&c[2], 0), v(&c[2], 4)),
                );
                let mut out = [0i32; 8];
                _mm256_storeu_si256(out.as_mut_ptr().cast(), r);
                out
            };
            assert_eq!(got, want, "case {case}");
            for o in 0..8 {
                let exact = requantize(x[o], m[o], n[o]);
                if i64::from(exact)
                    == ((i64::from(x[o]) * i64::from(m[o]) + (1i64 << (n[o] - 1))) >> n[o])
                {
                    assert_eq!(got[o], exact, "case {case} lane {o}");
                }
            }
        }
    }
}
