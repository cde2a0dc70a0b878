//! The AVX-512 VNNI kernel's requantization (NUMERICS.md §8): i64 lanes with the clamps of
//! the portable code, or i32 lanes where the layer's prepared flag says no step can saturate.

use core::arch::x86_64::*;

use crate::error::{internal, Error};

/// The residual term's parameters (NUMERICS.md §9).
#[derive(Clone, Copy)]
pub(super) struct Residual {
    pub(super) zero: i64,
    pub(super) mult: i64,
    pub(super) round: i64,
    pub(super) shift: i64,
}

/// Per-channel requantization constants (i64 lanes) and the output clamp.
pub(super) struct Requant<'a> {
    pub(super) offset: &'a [i64],
    pub(super) mult: &'a [i64],
    pub(super) round: &'a [i64],
    pub(super) shift: &'a [i64],
    pub(super) z_out: i64,
    pub(super) lo: i64,
    pub(super) residual: Option<Residual>,
    pub(super) cout: usize,
    pub(super) fast: Option<Fast<'a>>,
}

/// Constants of the fast requantization, used when bounds computed from the layer's weights,
/// biases and multipliers show that no step of NUMERICS.md §8 can saturate: `acc + bias`,
/// `rq(·)`, `z_out + rq + rq_res` all fit i32, so 16 channels go through i32 lanes with only
/// the final clamp (the multiply and shift run on even/odd i64 lanes).
pub(super) struct Fast<'a> {
    /// `bias − (z_in + 128)·Σ w` (wrapping), per channel.
    pub(super) offset: &'a [i32],
    /// `M`, per channel.
    pub(super) mult: &'a [i32],
    /// `2ⁿ⁻¹`, per 16-channel block: the 8 even channels, then the 8 odd ones.
    pub(super) round: &'a [i64],
    /// `n`, laid out as `round`.
    pub(super) shift: &'a [i64],
}

/// `(x·m + round) >> shift` per i32 lane as [`mul_round_shift`], written out so that it is
/// inlined into [`store_fast`]'s loop.
macro_rules! mul_round_shift {
    ($x:expr, $m:expr, $round:expr, $shift:expr) => {{
        let (x, m) = ($x, $m);
        let even = _mm512_srav_epi64(_mm512_add_epi64(_mm512_mul_epi32(x, m), $round.0), $shift.0);
        let odd = _mm512_mul_epi32(_mm512_srli_epi64::<32>(x), _mm512_srli_epi64::<32>(m));
        let odd = _mm512_srav_epi64(_mm512_add_epi64(odd, $round.1), $shift.1);
        _mm512_mask_blend_epi32(0xAAAA, even, _mm512_slli_epi64::<32>(odd))
    }};
}

/// [`requantize16_fast`] for a whole block: the per-channel constants are loaded once, then
/// every pixel `j < n` is requantized and stored at `output[bases[j] + c0..]` (residual read
/// from there first). Channels at or past `cout` are neither read nor written: the last
/// vector's loads and stores are masked to its valid lanes (a layer of 12, 24 or 40 channels,
/// whose tail went through a scalar copy and an out-of-line requantization per pixel). `#[inline]` because its
/// caller, `block`, is in another module and may be in another codegen unit: without it the
/// call stays out of line, and the kernel runs at half speed.
#[target_feature(enable = "avx512f,avx512bw")]
#[inline]
pub(super) fn store_fast<const P: usize, const NV: usize>(
    acc: &[[__m512i; NV]; P],
    rq: &Requant<'_>,
    fast: &Fast<'_>,
    c0: usize,
    n: usize,
    output: &mut [i8],
    bases: &[usize; P],
) -> Result<(), Error> {
    let z_out = _mm512_set1_epi32(rq.z_out as i32);
    let lo = _mm512_set1_epi32(rq.lo as i32);
    let hi = _mm512_set1_epi32(127);
    let res = rq.residual.map(|r| {
        (
            _mm512_set1_epi32(r.zero as i32),
            _mm512_set1_epi32(r.mult as i32),
            _mm512_set1_epi64(r.round),
            _mm512_set1_epi64(r.shift),
        )
    });
    for v in 0..NV {
        let c = c0 + 16 * v;
        let valid = rq.cout.saturating_sub(c).min(16);
        if valid == 0 {
            break;
        }
        // The valid lanes of the vector, as a byte mask of its 16 outputs.
        let mask = (u64::MAX >> (64 - valid)) & 0xffff;
        let offset = lanes32(fast.offset, c);
        let mult = lanes32(fast.mult, c);
        let round = (lanes(fast.round, c), lanes(fast.round, c + 8));
        let shift = (lanes(fast.shift, c), lanes(fast.shift, c + 8));
        for j in 0..n.min(P) {
            let Some(dst) = output.get_mut(bases[j] + c..bases[j] + c + valid) else {
                return Err(internal());
            };
            let s = _mm512_add_epi32(acc[j][v], offset);
            let mut y = _mm512_add_epi32(mul_round_shift!(s, mult, round, shift), z_out);
            if let Some((zero, m, r_round, r_shift)) = res {
                // SAFETY: `dst` is `valid` readable bytes, and the load reads only those (the
                // masked-off lanes are not accessed, and read as 0).
                let r8 = unsafe { _mm512_maskz_loadu_epi8(mask, dst.as_ptr().cast()) };
                let r8 = _mm512_castsi512_si128(r8);
                let x = _mm512_sub_epi32(_mm512_cvtepi8_epi32(r8), zero);
                y = _mm512_add_epi32(
                    y,
                    mul_round_shift!(x, m, (r_round, r_round), (r_shift, r_shift)),
                );
            }
            let y = _mm512_min_epi32(_mm512_max_epi32(y, lo), hi);
            let bytes = _mm512_castsi128_si512(_mm512_cvtepi32_epi8(y));
            // SAFETY: `dst` is `valid` writable bytes; the masked store writes only those.
            unsafe { _mm512_mask_storeu_epi8(dst.as_mut_ptr().cast(), mask, bytes) };
        }
    }
    Ok(())
}

/// `dst.copy_from_slice(src)` kept out of line (see the caller).
#[inline(never)]
pub(super) fn copy_tail(dst: &mut [i8], src: &[i8]) {
    dst.copy_from_slice(src);
}

/// [`requantize8`] of the 16 channels `c..c + 16` (`c` a multiple of 16) of one accumulator
/// vector, through [`requantize16_fast`] when the layer allows it.
#[target_feature(enable = "avx512f,avx512bw")]
#[inline]
pub(super) fn requantize16(sum: __m512i, rq: &Requant<'_>, c: usize, resid: &[i8; 16]) -> [i8; 16] {
    if let Some(fast) = &rq.fast {
        return requantize16_fast(sum, rq, fast, c, resid);
    }
    let lo = requantize8(
        _mm512_cvtepi32_epi64(_mm512_castsi512_si256(sum)),
        rq,
        c,
        &resid[..8],
    );
    let hi = requantize8(
        _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(sum)),
        rq,
        c + 8,
        &resid[8..],
    );
    let mut bytes = [0i8; 16];
    bytes[..8].copy_from_slice(&lo[..8]);
    bytes[8..].copy_from_slice(&hi[..8]);
    bytes
}

/// `(x·m + round) >> shift` per i32 lane, exact in i64 and truncated back to i32 (the caller
/// guarantees the results fit); `round`/`shift` hold the even lanes' constants, then the odd.
#[target_feature(enable = "avx512f")]
#[inline]
fn mul_round_shift(
    x: __m512i,
    m: __m512i,
    round: (__m512i, __m512i),
    shift: (__m512i, __m512i),
) -> __m512i {
    let even = _mm512_srav_epi64(_mm512_add_epi64(_mm512_mul_epi32(x, m), round.0), shift.0);
    let odd = _mm512_mul_epi32(_mm512_srli_epi64::<32>(x), _mm512_srli_epi64::<32>(m));
    let odd = _mm512_srav_epi64(_mm512_add_epi64(odd, round.1), shift.1);
    _mm512_mask_blend_epi32(0xAAAA, even, _mm512_slli_epi64::<32>(odd))
}

/// [`requantize16`] without intermediate clamps (see [`Fast`]): 16 channels in i32 lanes.
#[target_feature(enable = "avx512f,avx512bw")]
#[inline]
fn requantize16_fast(
    sum: __m512i,
    rq: &Requant<'_>,
    fast: &Fast<'_>,
    c: usize,
    resid: &[i8; 16],
) -> [i8; 16] {
    let s = _mm512_add_epi32(sum, lanes32(fast.offset, c));
    let round = (lanes(fast.round, c), lanes(fast.round, c + 8));
    let shift = (lanes(fast.shift, c), lanes(fast.shift, c + 8));
    let r = mul_round_shift(s, lanes32(fast.mult, c), round, shift);
    let mut v = _mm512_add_epi32(r, _mm512_set1_epi32(rq.z_out as i32));
    if let Some(res) = &rq.residual {
        // SAFETY: `resid` is 16 readable bytes.
        let r8 = unsafe { _mm_loadu_si128(resid.as_ptr().cast()) };
        let x = _mm512_sub_epi32(_mm512_cvtepi8_epi32(r8), _mm512_set1_epi32(res.zero as i32));
        let round = _mm512_set1_epi64(res.round);
        let shift = _mm512_set1_epi64(res.shift);
        let m = _mm512_set1_epi32(res.mult as i32);
        v = _mm512_add_epi32(v, mul_round_shift(x, m, (round, round), (shift, shift)));
    }
    let v = _mm512_min_epi32(
        _mm512_max_epi32(v, _mm512_set1_epi32(rq.lo as i32)),
        _mm512_set1_epi32(127),
    );
    let mut out = [0i8; 16];
    // SAFETY: `out` is 16 writable bytes; the store writes all of them.
    unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), _mm512_cvtepi32_epi8(v)) };
    out
}

/// Loads 16 i32 lanes from `s[c..c + 16]`.
#[target_feature(enable = "avx512f")]
#[inline]
fn lanes32(s: &[i32], c: usize) -> __m512i {
    let s = &s[c..c + 16];
    // SAFETY: `s` has exactly 16 i32 (64 bytes), checked by the slice above.
    unsafe { _mm512_loadu_si512(s.as_ptr().cast()) }
}

/// Loads 8 i64 lanes from `s[c..c + 8]`.
#[target_feature(enable = "avx512f")]
#[inline]
fn lanes(s: &[i64], c: usize) -> __m512i {
    let s = &s[c..c + 8];
    // SAFETY: `s` has exactly 8 i64 (64 bytes), checked by the slice above.
    unsafe { _mm512_loadu_si512(s.as_ptr().cast()) }
}

/// NUMERICS.md §8 output of 8 channels from their accumulators `x` (i64 lanes), exactly as
/// `Ctx::run` computes it: `clamp(z_out ⊕ rq(acc ⊕ bias) [⊕ rq_res(r − z_res)], lo, 127)` with
/// `⊕` the i32 saturating add. `resid` holds the 8 channels' residual inputs.
#[target_feature(enable = "avx512f,avx512bw")]
#[inline(never)]
fn requantize8(x: __m512i, rq: &Requant<'_>, c: usize, resid: &[i8]) -> [i8; 16] {
    let i32_min = _mm512_set1_epi64(i64::from(i32::MIN));
    let i32_max = _mm512_set1_epi64(i64::from(i32::MAX));
    let clamp32 = |v| _mm512_min_epi64(_mm512_max_epi64(v, i32_min), i32_max);
    let s = clamp32(_mm512_add_epi64(x, lanes(rq.offset, c)));
    // s and M are in i32 range, so the low-half signed product vpmuldq is the exact i64
    // product; |s·M| ≤ 2⁶² leaves room for the rounding term.
    let prod = _mm512_add_epi64(_mm512_mul_epi32(s, lanes(rq.mult, c)), lanes(rq.round, c));
    let r = clamp32(_mm512_srav_epi64(prod, lanes(rq.shift, c)));
    let mut v = clamp32(_mm512_add_epi64(r, _mm512_set1_epi64(rq.z_out)));
    if let Some(res) = &rq.residual {
        let resid = &resid[..8];
        // SAFETY: `resid` has 8 readable bytes (checked by the slice above); the load reads 8.
        let r8 = unsafe { _mm_loadl_epi64(resid.as_ptr().cast()) };
        let r = _mm512_sub_epi64(_mm512_cvtepi8_epi64(r8), _mm512_set1_epi64(res.zero));
        let prod = _mm512_add_epi64(
            _mm512_mul_epi32(r, _mm512_set1_epi64(res.mult)),
            _mm512_set1_epi64(res.round),
        );
        let rr = clamp32(_mm512_srav_epi64(prod, _mm512_set1_epi64(res.shift)));
        v = clamp32(_mm512_add_epi64(v, rr));
    }
    let v = _mm512_min_epi64(
        _mm512_max_epi64(v, _mm512_set1_epi64(rq.lo)),
        _mm512_set1_epi64(127),
    );
    let mut out = [0i8; 16];
    // SAFETY: `out` is 16 writable bytes; the store writes all of them.
    unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), _mm512_cvtepi64_epi8(v)) };
    out
}

/// The scalar form of [`requantize8`] for one channel (used by the tests of this module).
#[cfg(test)]
fn requantize_scalar(x: i64, rq: &Requant<'_>, c: usize, r: i8) -> i8 {
    let s = (x + rq.offset[c]).clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
    use crate::numerics::requantize;
    let mut v =
        (rq.z_out as i32).saturating_add(requantize(s, rq.mult[c] as i32, rq.shift[c] as u8));
    if let Some(res) = &rq.residual {
        v = v.saturating_add(requantize(
            i32::from(r) - res.zero as i32,
            res.mult as i32,
            res.shift as u8,
        ));
    }
    v.clamp(rq.lo as i32, 127) as i8
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Extreme accumulators, offsets, multipliers and shifts: the vector requantization equals
    /// the scalar NUMERICS.md §8 formula, saturations included.
    #[test]
    fn requantize8_matches_scalar_at_the_extremes() {
        // The vector code needs AVX-512 F and BW: on a CPU without them there is nothing to
        // compare (the engine never dispatches there either).
        let Some(_token) = super::super::Avx512Vnni::detect() else {
            return;
        };
        let mut next = crate::test_rng::xorshift(0x9e37_79b9_7f4a_7c15u64);
        let edge = [
            0i64,
            1,
            -1,
            i64::from(i32::MAX),
            i64::from(i32::MIN),
            1 << 26,
            -(1 << 26),
        ];
        for case in 0..4000 {
            let pick = |v: u64, e: &[i64]| e[(v % e.len() as u64) as usize];
            let x: [i64; 8] = core::array::from_fn(|_| {
                let v = next();
                if v.is_multiple_of(3) {
                    pick(v >> 8, &edge[..3]) * (1 << 26)
                } else {
                    (v as i64 >> 37).clamp(-(1 << 27), 1 << 27)
                }
            });
            let offset: [i64; 8] = core::array::from_fn(|_| {
                let v = next();
                if v.is_multiple_of(4) {
                    pick(v >> 8, &edge)
                } else {
                    i64::from(v as i32)
                }
            });
            let mult: [i64; 8] = core::array::from_fn(|_| {
                let v = next();
                match v % 4 {
                    0 => 0,
                    1 => i64::from(i32::MAX),
                    _ => (1 << 30) + (v >> 34) as i64,
                }
            });
            let shift: [i64; 8] = core::array::from_fn(|_| 1 + (next() % 62) as i64);
            let round: [i64; 8] = core::array::from_fn(|i| 1i64 << (shift[i] - 1));
            let res_shift = 1 + (next() % 62) as i64;
            let rq = Requant {
                offset: &offset,
                mult: &mult,
                round: &round,
                shift: &shift,
                z_out: (next() % 256) as i64 - 128,
                lo: if case % 2 == 0 { -128 } else { 5 },
                residual: (case % 3 != 0).then(|| Residual {
                    zero: (next() % 256) as i64 - 128,
                    mult: (1 << 30) + (next() % (1 << 30)) as i64,
                    round: 1i64 << (res_shift - 1),
                    shift: res_shift,
                }),
                cout: 8,
                fast: None,
            };
            let r: [i8; 8] = core::array::from_fn(|_| next() as i8);
            // SAFETY: `x` is 8 readable i64 (64 bytes).
            let xv = unsafe { _mm512_loadu_si512(x.as_ptr().cast()) };
            // SAFETY: `detect` found avx512f and avx512bw (and the OS saving their state).
            let got = unsafe { requantize8(xv, &rq, 0, &r) };
            for i in 0..8 {
                // Each lane sees only its own channel's constants: evaluate lane i scalar.
                let want = requantize_scalar(x[i], &rq, i, r[i]);
                assert_eq!(got[i], want, "case {case} lane {i}");
            }
        }
    }

    /// Where the bounds allow the fast path, it gives the general path's bytes: random
    /// accumulators within `255·Σ|w|`, random biases, multipliers, shifts, zero points and
    /// residuals, on all 16 lanes (even and odd channels use different constants).
    #[test]
    fn fast_requantization_matches_the_general_one() {
        // The vector code needs AVX-512 F and BW: on a CPU without them there is nothing to
        // compare (the engine never dispatches there either).
        let Some(_token) = super::super::Avx512Vnni::detect() else {
            return;
        };
        let mut next = crate::test_rng::xorshift(0x2545_f491_4f6c_dd1du64);
        for case in 0..3000 {
            let acc_max = 1 + (next() % (1 << 24)) as i64;
            let bias: [i32; 16] = core::array::from_fn(|_| (next() % (1 << 20)) as i32 - (1 << 19));
            let z_in = (next() % 256) as i32 - 128;
            let corr: [i32; 16] = core::array::from_fn(|_| (next() % 20000) as i32 - 10000);
            let mult: [i32; 16] =
                core::array::from_fn(|_| ((1u64 << 30) + next() % (1 << 30)) as i32);
            let shift: [u8; 16] = core::array::from_fn(|_| 31 + (next() % 32) as u8);
            // dot_u = acc + (z_in + 128)·Σw, with acc the portable kernel's accumulator.
            let acc: [i32; 16] =
                core::array::from_fn(|_| ((next() % (2 * acc_max as u64)) as i64 - acc_max) as i32);
            let dot_u: [i32; 16] = core::array::from_fn(|i| acc[i] + (z_in + 128) * corr[i]);
            let offset: [i64; 16] =
                core::array::from_fn(|i| i64::from(bias[i]) - i64::from((z_in + 128) * corr[i]));
            let fast_offset: [i32; 16] =
                core::array::from_fn(|i| bias[i].wrapping_sub((z_in + 128) * corr[i]));
            let mut fast_round = [0i64; 16];
            let mut fast_shift = [0i64; 16];
            for o in 0..16 {
                let at = (o % 2) * 8 + o / 2;
                fast_round[at] = 1i64 << (shift[o] - 1);
                fast_shift[at] = i64::from(shift[o]);
            }
            let mult64: [i64; 16] = core::array::from_fn(|i| i64::from(mult[i]));
            let round64: [i64; 16] = core::array::from_fn(|i| 1i64 << (shift[i] - 1));
            let shift64: [i64; 16] = core::array::from_fn(|i| i64::from(shift[i]));
            let res_shift = 20 + (next() % 40) as i64;
            let general = Requant {
                offset: &offset,
                mult: &mult64,
                round: &round64,
                shift: &shift64,
                z_out: (next() % 256) as i64 - 128,
                lo: if case % 2 == 0 { -128 } else { 3 },
                residual: (case % 3 != 0).then(|| Residual {
                    zero: (next() % 256) as i64 - 128,
                    mult: (1 << 30) + (next() % (1 << 30)) as i64,
                    round: 1i64 << (res_shift - 1),
                    shift: res_shift,
                }),
                cout: 16,
                fast: None,
            };
            let fast = Requant {
                residual: general.residual.as_ref().map(|r| Residual { ..*r }),
                fast: Some(Fast {
                    offset: &fast_offset,
                    mult: &mult,
                    round: &fast_round,
                    shift: &fast_shift,
                }),
                ..general
            };
            let resid: [i8; 16] = core::array::from_fn(|_| next() as i8);
            // SAFETY: `dot_u` is 16 readable i32 (64 bytes).
            let sum = unsafe { _mm512_loadu_si512(dot_u.as_ptr().cast()) };
            // SAFETY: `detect` found avx512f and avx512bw (and the OS saving their state).
            let (want, got) = unsafe {
                (
                    requantize16(sum, &general, 0, &resid),
                    requantize16(sum, &fast, 0, &resid),
                )
            };
            assert_eq!(got, want, "case {case}");
        }
    }
}
