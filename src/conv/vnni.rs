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

use crate::error::Error;
use crate::format::Layer;
use crate::plan::Rect;

use super::kernel::{Call, Kernel};
use super::mac::{accumulate, Lanes, Order};
use super::vector::{for_each_channel_block, run_blocks, run_prepared, Strip};
use super::Maps;

mod pack;
mod requant;

use super::words::view;
use pack::{prepare, prepared_words};
use pack::{shape, CONSTANT_ROWS, WORDS_MAX};
use requant::{copy_tail, requantize16, store_fast, Fast, Requant, Residual};

/// Packed-weight budget in bytes (`k²·⌈C_in/4⌉·4·⌈C_out/16⌉·16`): every 3×3 layer up to
/// C_in = C_out = 64. Wider layers use the portable kernel.
const PACK_MAX: usize = 9 * 64 * 64;
/// Most output channels handled (per-channel constants live on the stack).
const COUT_MAX: usize = 256;
/// Pixels per register block.
const BLOCK: usize = 8;
/// Input strip budget: `k` rows × `(BLOCK + k − 1)` pixels × `⌈C_in/4⌉·4` bytes.
const STRIP_MAX: usize = 3 * (BLOCK + 2) * 64;

/// Proof that this CPU has AVX-512 F, BW and VNNI and that the OS saves the AVX-512 registers:
/// made only by [`Avx512Vnni::detect`], it is what makes [`super::ConvKernel::Vnni512`] safe
/// to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Avx512Vnni(());

impl Avx512Vnni {
    /// The token, if cpuid reports `avx512f`, `avx512bw` and `avx512vnni` and XCR0 shows the
    /// OS saving the SSE, AVX and AVX-512 state. Costs a few cpuid instructions (slow under a
    /// hypervisor): callers detect once per run.
    pub fn detect() -> Option<Self> {
        crate::arch::x86::Features::read()?
            .avx512_vnni()
            .then_some(Avx512Vnni(()))
    }
}

impl Kernel for Avx512Vnni {
    const NAME: &'static str = "vnni512";
    fn detect() -> Option<Self> {
        Avx512Vnni::detect()
    }
    fn prepared_words(layer: &Layer<'_>) -> Option<usize> {
        prepared_words(layer)
    }
    fn prepare(layer: &Layer<'_>, dst: &mut [i64]) -> bool {
        prepare(layer, dst)
    }
    /// Runs a stride-1 conv; `false` (nothing written) for a strided one and a layer outside
    /// this kernel's budgets (more than 64 input channels for 3×3, a shift outside `[1, 62]`).
    /// The call's prepared form is the layer's [`prepare`]d form, or empty: then the layer is
    /// prepared on the stack for this call.
    fn run(self, call: Call<'_, '_>, region: &Rect) -> Result<bool, Error> {
        run_prepared::<Self, WORDS_MAX>(call, |layer, form, maps| {
            // SAFETY: the token exists only where `detect` found every feature `conv_avx512`
            // enables.
            unsafe { conv_avx512(layer, form, maps, region) }
        })
    }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn conv_avx512(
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
    let (cin, cout, cin4, cout16) = (g.cin, g.cout, g.cin_padded, g.cout_to(16));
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
    let layout = Strip {
        k,
        rows: 1,
        width: BLOCK,
        cin,
        stride: cin4,
        pad: (z_in + 128) as u8,
        tail: 0,
    };
    let mut strip = [0u8; STRIP_MAX];
    let out_frame = maps.out_frame;
    let to = |v: i8| (v as u8) ^ 0x80;
    run_blocks(maps, region, &mut strip, &layout, to, |strip, b, output| {
        let at = |j: usize| out_frame.index(b.x + j, b.y);
        // `block` needs the features this function is compiled with: a safe call.
        for_each_channel_block(cout, 16, |c0, wide| {
            let wb = &packed[c0 / 16 * kk * groups * 64..];
            let (layout, rq, n) = (&layout, &requant, b.n);
            match (wide, n > 4) {
                (true, true) => block::<8, 2>(strip, wb, layout, rq, c0, n, output, at),
                (true, false) => block::<4, 2>(strip, wb, layout, rq, c0, n, output, at),
                (false, true) => block::<8, 1>(strip, wb, layout, rq, c0, n, output, at),
                (false, false) => block::<4, 1>(strip, wb, layout, rq, c0, n, output, at),
            }
        })
    })
}

/// `vpdpbusd` (EVEX) of a broadcast group of four `u = x + 128` (u8) by 16 output channels'
/// groups of four i8 weights into each i32 lane.
impl Lanes for Avx512Vnni {
    type In = u8;
    type W = i8;
    type X = __m512i;
    type Wv = __m512i;
    type Acc = __m512i;
    const GROUP: usize = 4;
    const WIDTH: usize = 64;
    // SAFETY (every intrinsic below): the token exists only where the CPU has AVX-512 F, BW
    // and VNNI.
    #[inline(always)]
    fn zero(self) -> __m512i {
        unsafe { _mm512_setzero_si512() }
    }
    #[inline(always)]
    unsafe fn input(self, p: *const u8) -> __m512i {
        // SAFETY: `p` is valid for 4 bytes (the caller's contract); read_unaligned needs no
        // alignment.
        unsafe { _mm512_set1_epi32(p.cast::<i32>().read_unaligned()) }
    }
    #[inline(always)]
    unsafe fn weights(self, p: *const i8) -> __m512i {
        // SAFETY: `p` is valid for 64 bytes (the caller's contract), an unaligned load.
        unsafe { _mm512_loadu_si512(p.cast()) }
    }
    #[inline(always)]
    fn mac(self, acc: __m512i, x: __m512i, w: __m512i) -> __m512i {
        unsafe { _mm512_dpbusd_epi32(acc, x, w) }
    }
}

/// `P` pixels × `NV`·16 output channels starting at channel `c0`: accumulate over the strip,
/// requantize, store the first `n` pixels' valid channels at `output[at(j) + c0..]`.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
#[allow(clippy::too_many_arguments)]
fn block<const P: usize, const NV: usize>(
    strip: &[u8],
    packed: &[i8],
    layout: &Strip<u8>,
    rq: &Requant<'_>,
    c0: usize,
    n: usize,
    output: &mut [i8],
    at: impl Fn(usize) -> usize,
) -> Result<(), Error> {
    // The token: this function is compiled for these features, and `Avx512Vnni::run` only
    // reaches it where `Avx512Vnni::detect` found them.
    let acc = accumulate::<_, P, NV>(Avx512Vnni(()), strip, layout, packed, Order::Blocked)?;
    if let Some(fast) = &rq.fast {
        if c0 + 16 * NV <= rq.cout {
            let bases: [usize; P] = core::array::from_fn(&at);
            store_fast::<P, NV>(&acc, rq, fast, c0, n, output, &bases);
            return Ok(());
        }
    }
    for (j, a) in acc.iter().enumerate().take(n) {
        let base = at(j);
        for (v, &sum) in a.iter().enumerate() {
            let c = c0 + 16 * v;
            if c >= rq.cout {
                continue;
            }
            let valid = (rq.cout - c).min(16);
            // The residual input r (NUMERICS.md §9) is the block input stored in place. The
            // full 16-channel case uses fixed-size moves; the tail goes through an out-of-line
            // copy so LLVM cannot merge both into one variable-length memcpy call.
            if valid == 16 {
                if let Some((dst, _)) = output[base + c..].split_first_chunk_mut::<16>() {
                    *dst = requantize16(sum, rq, c, dst);
                }
            } else {
                let dst = &mut output[base + c..base + c + valid];
                let mut r = [0i8; 16];
                copy_tail(&mut r[..valid], dst);
                let bytes = requantize16(sum, rq, c, &r);
                copy_tail(dst, &bytes[..valid]);
            }
        }
    }
    Ok(())
}
