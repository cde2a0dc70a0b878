//! The AVX-512 VNNI conv kernel ([`super::ConvKernel::Vnni512`]), compiled into every x86-64
//! build and run where [`Avx512Vnni::detect`] finds the features at run time (a Xeon since
//! Cascade Lake, say): the kernel's functions carry `#[target_feature]`, and the token that
//! proves detection is the only way to reach them.
//!
//! Same integers as the portable kernels, by exact integer algebra (NUMERICS.md §8):
//! `Σ w·(x − z) = Σ w·u − (z + 128)·Σ w` with `u = x + 128 ∈ [0, 255]` (the bit pattern of `x`
//! with the sign bit flipped). `vpdpbusd` multiplies four u8 `u` by four i8 `w` and adds them
//! to an i32 lane without saturation; the sums stay below 2²⁷ in magnitude, so nothing wraps.
//! Padding taps get `u = z + 128` and so contribute exactly 0, as in the portable kernels.
//!
//! Strided convs run the same loop on a strip of whole patches, each output pixel's `k²` taps
//! read as the inputs of a 1×1 conv (`Strip::patches` of `conv/vector.rs`, on the same packed
//! weights).
//!
//! Register blocking: 8 (or 4) adjacent output pixels × 32 (or 16) output channels of i32
//! accumulators; each packed weight vector (16 channels × 4 inputs) serves 8 pixels and each
//! broadcast input word serves 2 weight vectors. Requantization runs on i64 lanes with the
//! clamps of the portable code, so saturation behaves identically.
//!
//! `unsafe` here (detection is `crate::arch::x86`'s): calling the `#[target_feature]` functions
//! (sound because an [`Avx512Vnni`] token exists only where detection found the features) and
//! the unaligned vector loads/stores, each of whose bounds is checked in safe code first (see
//! each `SAFETY:`).

use core::arch::x86_64::*;

use crate::arch::x86::x86_token;
use crate::error::{internal, Error};
use crate::format::Layer;
use crate::map::Rect;

use super::mac::{x86_lanes, Blocked, Lanes, Order, Store};
use super::vector::{vector_kernel, Strip};
use super::Maps;

mod pack;
mod requant;

use super::words::view;
use pack::{prepare, prepared_words};
use pack::{shape, CONSTANT_ROWS, WORDS_MAX};
use requant::{copy_tail, requantize16, store_fast, Fast, Requant, Residual};

/// Packed-weight budget of a prepared layer in bytes (`k²·⌈C_in/4⌉·4·⌈C_out/16⌉·16`): every
/// 3×3 layer up to C_in = C_out = 128 (the mid model's strided 96 → 128). Wider layers use the
/// portable kernel.
const PACK_MAX: usize = 9 * 128 * 128;
/// The same budget for an unprepared call, which packs the layer on the stack: 3×3 layers up to
/// C_in = C_out = 64 (64 KiB of stack, README); wider ones run the portable kernel unprepared.
const STACK_PACK_MAX: usize = 9 * 64 * 64;
/// Most output channels handled (per-channel constants live on the stack).
const COUT_MAX: usize = 256;
/// Most input channels, `⌈C_in/4⌉·4`: a strided call's patches of [`HALF`] pixels fill at
/// most [`STRIP_MAX`].
const CIN_MAX: usize = 128;
/// Pixels per register block.
const BLOCK: usize = 8;
/// Pixels of the smaller register block (blocks' tails; strided calls of more than 64 input
/// channels, whose patches of [`BLOCK`] pixels would not fit [`STRIP_MAX`]).
const HALF: usize = 4;
/// The input strip buffer, one for both layouts: a stride-1 strip of `k` rows ×
/// `(BLOCK + k − 1)` pixels × `⌈C_in/4⌉·4` bytes, or a strided call's patches
/// ([`super::vector::Strip::patches`]), `BLOCK` (or [`HALF`]) pixels × `k²` taps ×
/// `⌈C_in/4⌉·4`. A call whose strip does not fit runs the portable kernel.
const STRIP_MAX: usize = BLOCK * 9 * 64;

x86_token! {
    /// Proof that this CPU has AVX-512 F, BW and VNNI and that the OS saves the AVX-512
    /// registers: made only by [`Avx512Vnni::detect`], it is what makes
    /// [`super::ConvKernel::Vnni512`] safe to run.
    pub struct Avx512Vnni;
    /// The token, if cpuid reports `avx512f`, `avx512bw` and `avx512vnni` and XCR0 shows the
    /// OS saving the SSE, AVX and AVX-512 state. Costs a few cpuid instructions (slow under a
    /// hypervisor): callers detect once per run.
    detect: avx512_vnni
}

vector_kernel!(
    Avx512Vnni,
    "vnni512",
    WORDS_MAX,
    prepared_words,
    prepare,
    conv_avx512,
    strided: true,
    lanes: "avx512f,avx512bw"
);

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn conv_avx512(
    token: Avx512Vnni,
    layer: &Layer<'_>,
    form: &[i64],
    maps: Maps<'_, '_>,
    region: &Rect,
) -> Result<bool, Error> {
    let Some(g) = shape(layer) else {
        return Ok(false);
    };
    let rec = &layer.record;
    let k = g.k;
    let (cout, cin4, cout16) = (g.cout, g.cin_padded, g.cout_to(16));
    let kk = k * k;
    let groups = cin4 / 4;
    let z_in = i32::from(rec.input_zero);
    let n16 = cout16;
    let row = |r: usize| form.get(r * n16..(r + 1) * n16).unwrap_or(&[]);
    let fast32 = view::<i32>(row(6));
    let fast_ok = form.get(CONSTANT_ROWS * n16).copied() == Some(1);
    let packed = view::<i8>(form.get(CONSTANT_ROWS * n16 + 1..).unwrap_or(&[]));
    if packed.len() < kk * groups * cout16 * 4 || fast32.len() < 2 * n16 {
        return Ok(false);
    }
    let packed = &packed[..kk * groups * cout16 * 4];
    let requant = Requant {
        offset: row(0),
        mult: row(1),
        round: row(2),
        shift: row(3),
        z_out: i64::from(rec.output_zero),
        lo: if rec.relu {
            i64::from(rec.output_zero)
        } else {
            -128
        },
        residual: rec.residual.then(|| Residual {
            zero: i64::from(rec.residual_zero),
            mult: i64::from(rec.residual_multiplier),
            round: 1i64 << (rec.residual_shift - 1),
            shift: i64::from(rec.residual_shift),
        }),
        cout,
        fast: fast_ok.then_some(Fast {
            offset: &fast32[..n16],
            mult: &fast32[n16..2 * n16],
            round: row(4),
            shift: row(5),
        }),
    };
    // Rows y−half..y+half, columns x−half..x+n+half, as u = x + 128; padding and the columns
    // past the block's n pixels hold `pad`, channels past C_in 0.
    let rows = Strip::row(&g, BLOCK, cin4, (z_in + 128) as u8);
    let width = if BLOCK * k * k * cin4 <= STRIP_MAX {
        BLOCK
    } else {
        HALF
    };
    let conv = Blocked {
        lanes: token,
        layout: match maps.stride {
            1 => rows,
            s => rows.patches(s, width),
        },
        packed,
        order: Order::Blocked,
        cout,
        store: requant,
    };
    // One buffer for both layouts: choosing one of two at run time kept LLVM from inlining
    // the register blocks' loop into this function (its intrinsics then ran as calls).
    let mut strip = [0u8; STRIP_MAX];
    conv.run::<BLOCK, HALF>(maps, region, &mut strip, super::vector::offset_u8)
}

x86_lanes!(
    /// `vpdpbusd` (EVEX) of a broadcast group of four `u = x + 128` (u8) by 16 output channels'
    /// groups of four i8 weights into each i32 lane.
    Avx512Vnni, __m512i, (u8, 4), (i8, 64), 16,
    _mm512_setzero_si512, _mm512_set1_epi32, _mm512_loadu_si512,
    |acc, x, w| _mm512_dpbusd_epi32(acc, x, w)
);

/// Requantizes `P` pixels × `NV`·16 output channels starting at channel `c0` and stores the
/// first `n` pixels' valid channels at `output[at(j) + c0..]`: 16 channels at a time, through
/// [`store_fast`] where the layer allows it and the block's channels are all valid.
impl Store<Avx512Vnni> for Requant<'_> {
    #[inline(always)]
    fn store<const P: usize, const NV: usize>(
        &self,
        _: Avx512Vnni,
        acc: &[[__m512i; NV]; P],
        c0: usize,
        n: usize,
        output: &mut [i8],
        at: impl Fn(usize) -> usize,
    ) -> Result<(), Error> {
        if let Some(fast) = &self.fast {
            if c0 < self.cout {
                // Not `array::from_fn`, whose call of `at` is not always inlined.
                let mut bases = [0; P];
                for (j, b) in bases.iter_mut().enumerate() {
                    *b = at(j);
                }
                // SAFETY: the token exists only where the CPU has AVX-512 F and BW.
                return unsafe { store_fast::<P, NV>(acc, self, fast, c0, n, output, &bases) };
            }
        }
        for (j, a) in acc.iter().enumerate().take(n) {
            let base = at(j);
            for (v, &sum) in a.iter().enumerate() {
                let c = c0 + 16 * v;
                if c >= self.cout {
                    continue;
                }
                let valid = (self.cout - c).min(16);
                // The residual input r (NUMERICS.md §9) is the block input stored in place.
                // The full 16-channel case uses fixed-size moves; the tail goes through an
                // out-of-line copy so LLVM cannot merge both into one variable-length memcpy
                // call. SAFETY (both `requantize16`): the token exists only where the CPU has
                // AVX-512 F and BW.
                if valid == 16 {
                    let Some((dst, _)) = output[base + c..].split_first_chunk_mut::<16>() else {
                        return Err(internal());
                    };
                    *dst = unsafe { requantize16(sum, self, c, dst) };
                } else {
                    let dst = &mut output[base + c..base + c + valid];
                    let mut r = [0i8; 16];
                    copy_tail(&mut r[..valid], dst);
                    let bytes = unsafe { requantize16(sum, self, c, &r) };
                    copy_tail(dst, &bytes[..valid]);
                }
            }
        }
        Ok(())
    }
}
