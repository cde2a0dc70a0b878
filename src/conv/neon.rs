//! The AArch64 conv kernels, compiled into every AArch64 build:
//!
//! - [`super::ConvKernel::Neon`] (NEON, part of the AArch64 baseline): activations stored as
//!   `x − z_in` in i16 (padding 0), weights widened to i16 once per model by
//!   [`crate::prepare`], `smlal`/`smlal2` of 8 output channels' weights by one activation into
//!   i32 lanes (`|255·128| · 9·256 < 2³¹`: nothing wraps).
//! - [`super::ConvKernel::Sdot`] (the dotprod extension, Armv8.2+: Cortex-A55/A76 and later,
//!   Apple M1, Neoverse): `sdot` of four i8 activations by four i8 weights into each i32 lane,
//!   on the raw activations `x` with the exact correction `Σ w·(x − z) = Σ w·x − z·Σ w` (the
//!   `z·Σw` per channel prepared once); padding taps hold `x = z`, so they contribute exactly
//!   0, as in the portable kernels. `sdot` is emitted by `asm!` (the Rust intrinsic is not
//!   stable).
//!
//! Both: 4 adjacent output pixels × 16 output channels of register accumulators over an input
//! strip, then requantization through the scalar [`crate::numerics`] functions (the
//! accumulation is the bulk of the work; the requantization is not vectorised here, so the
//! bytes are those of the portable code by construction). Strided convs, depthwise layers and
//! layers beyond the budgets below run [`super::ConvKernel::Block8`].
//!
//! Detection: NEON is baseline (the token is made wherever the build has the `neon` target
//! feature, i.e. every AArch64 Rust target). `sdot` is found at run time without `std` on
//! Linux and Android: `getauxval(AT_HWCAP)` from the C library (which every Linux program
//! links) has `HWCAP_ASIMDDP`, the kernel's report of the feature; elsewhere only a build
//! that enables `dotprod` (`-C target-feature=+dotprod`, or a target that has it, such as
//! `aarch64-apple-darwin`) makes the token.
//!
//! `unsafe` here: the auxiliary-vector call, calling the `#[target_feature]` functions (sound
//! because the tokens exist only where the features are), the `sdot` `asm!`, and the vector
//! loads, each of whose bounds is checked in safe code first (see each `SAFETY:`).

use core::arch::aarch64::*;

use crate::error::Error;
use crate::format::Layer;
use crate::map::Rect;
use crate::numerics::OutputStage;

use super::mac::{Blocked, Lanes, Order, Store};
use super::vector::{vector_kernel, Strip};
use super::{output_stage, Maps, Params};

mod pack;

use super::words::view;
use pack::{correction_words, packed_len, shape, Form, WORDS_MAX};
use pack::{prepare, prepared_words};

/// Packed-weight budget in elements (`k²·⌈C_in/4⌉·4·⌈C_out/8⌉·8`): every 3×3 layer up to
/// C_in = C_out = 64. Wider layers use the portable kernel.
const PACK_MAX: usize = 9 * 64 * 64;
/// Most output channels handled.
const COUT_MAX: usize = 256;
/// Pixels per register block.
const BLOCK: usize = 4;
/// Input strip budget in elements: `k` rows × `(BLOCK + k − 1)` pixels × `⌈C_in/4⌉·4`.
const STRIP_MAX: usize = 3 * (BLOCK + 2) * 64;

/// Proof that this CPU has NEON (every AArch64 CPU a Rust target builds for): made only by
/// [`Neon::detect`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Neon(());

impl Neon {
    /// The token, where the build targets NEON (the AArch64 default).
    pub fn detect() -> Option<Self> {
        cfg!(target_feature = "neon").then_some(Neon(()))
    }
}

/// Proof that this CPU has NEON and the dotprod extension (`sdot`): made only by
/// [`Sdot::detect`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sdot(());

#[cfg(any(target_os = "linux", target_os = "android"))]
extern "C" {
    /// The C library's auxiliary-vector lookup (glibc ≥ 2.16, musl, bionic).
    fn getauxval(kind: core::ffi::c_ulong) -> core::ffi::c_ulong;
}

impl Sdot {
    /// The token, if the build enables `dotprod` or (Linux, Android) the kernel reports
    /// `HWCAP_ASIMDDP`. Cheap, but callers detect once per run all the same.
    pub fn detect() -> Option<Self> {
        if !cfg!(target_feature = "neon") {
            return None;
        }
        if cfg!(target_feature = "dotprod") {
            return Some(Sdot(()));
        }
        #[cfg(any(target_os = "linux", target_os = "android"))]
        {
            const AT_HWCAP: core::ffi::c_ulong = 16;
            const HWCAP_ASIMDDP: core::ffi::c_ulong = 1 << 20;
            // SAFETY: getauxval has no preconditions; it returns 0 for unknown entries.
            let hwcap = unsafe { getauxval(AT_HWCAP) };
            if hwcap & HWCAP_ASIMDDP != 0 {
                return Some(Sdot(()));
            }
        }
        None
    }
}

/// `sdot` implies NEON ([`Sdot::detect`] checks both).
impl From<Sdot> for Neon {
    fn from(_: Sdot) -> Neon {
        Neon(())
    }
}

vector_kernel!(
    Neon,
    "neon",
    WORDS_MAX,
    |layer| prepared_words(layer, Form::Widened),
    |layer, dst| prepare(layer, Form::Widened, dst),
    conv_neon,
    strided: false,
    lanes: "neon"
);

vector_kernel!(
    Sdot,
    "sdot",
    WORDS_MAX,
    |layer| prepared_words(layer, Form::Dot),
    |layer, dst| prepare(layer, Form::Dot, dst),
    conv_sdot,
    strided: false,
    lanes: "neon"
);

/// How accumulators become output bytes (NUMERICS.md §8), with the per-channel constants read
/// from the blob.
struct Requant<'a> {
    params: Params<'a>,
    stage: OutputStage,
    cout: usize,
    /// Subtracted from each accumulator first: `sdot`'s `z_in·Σw` (its sums are `Σ w·x`).
    corr: Option<&'a [i32]>,
}

impl<'a> Requant<'a> {
    fn of(layer: &Layer<'a>, corr: Option<&'a [i32]>) -> Self {
        Requant {
            params: Params::of(layer),
            stage: output_stage(layer),
            cout: usize::from(layer.record.out_channels),
            corr,
        }
    }
}

/// Stores channels `c0..c0 + 8·NV` (those below C_out) of the first `n` pixels through the
/// scalar output stage, exactly as the portable kernel computes them (the residual input is
/// read in place); the token of either kernel proves NEON.
impl<L: Lanes<Acc = [int32x4_t; 2]> + Into<Neon>> Store<L> for Requant<'_> {
    #[inline(always)]
    fn store<const P: usize, const NV: usize>(
        &self,
        lanes: L,
        acc: &[[[int32x4_t; 2]; NV]; P],
        c0: usize,
        n: usize,
        output: &mut [i8],
        at: impl Fn(usize) -> usize,
    ) -> Result<(), Error> {
        let acc = spill(lanes.into(), acc);
        for (j, a) in acc.iter().enumerate().take(n) {
            let base = at(j);
            for (v, lanes) in a.iter().enumerate() {
                for (l, &sum) in lanes.iter().enumerate() {
                    let c = c0 + 8 * v + l;
                    if c < self.cout {
                        let sum = match self.corr {
                            // Exact: the true accumulator fits i32 (NUMERICS.md §8 bounds).
                            Some(corr) => sum.wrapping_sub(corr.get(c).copied().unwrap_or(0)),
                            None => sum,
                        };
                        let d = &mut output[base + c];
                        *d = self.stage.apply(sum, self.params.channel(c), *d);
                    }
                }
            }
        }
        Ok(())
    }
}

/// [`super::ConvKernel::Neon`]: see the module documentation.
#[target_feature(enable = "neon")]
fn conv_neon(
    token: Neon,
    layer: &Layer<'_>,
    form: &[i64],
    maps: Maps<'_, '_>,
    region: &Rect,
) -> Result<bool, Error> {
    let Some(g) = shape(layer) else {
        return Ok(false);
    };
    let packed = view::<i16>(form);
    if packed.len() < packed_len(&g, Form::Widened) {
        return Ok(false);
    }
    let z_in = i16::from(layer.record.input_zero);
    let conv = Blocked {
        lanes: token,
        layout: Strip::row(&g, BLOCK, g.cin, 0),
        packed,
        order: Order::Blocked,
        cout: g.cout,
        store: Requant::of(layer, None),
    };
    let mut strip = [0i16; STRIP_MAX];
    conv.run::<BLOCK, BLOCK>(maps, region, &mut strip, |v| i16::from(v) - z_in)
}

/// `smlal`/`smlal2` of one `x − z_in` (i16) by 8 output channels' i16 weights into two
/// vectors of 4 i32 lanes.
impl Lanes for Neon {
    type In = i16;
    type W = i16;
    type X = i16;
    type Wv = int16x8_t;
    type Acc = [int32x4_t; 2];
    const GROUP: usize = 1;
    const WIDTH: usize = 8;
    const CHANNELS: usize = 8;
    #[inline(always)]
    fn zero(self) -> [int32x4_t; 2] {
        // SAFETY: the token exists only where the CPU has NEON.
        [unsafe { vdupq_n_s32(0) }; 2]
    }
    #[inline(always)]
    unsafe fn input(self, p: *const i16) -> i16 {
        // SAFETY: `p` is valid for one i16 (the caller's contract).
        unsafe { *p }
    }
    #[inline(always)]
    unsafe fn weights(self, p: *const i16) -> int16x8_t {
        // SAFETY: `p` is valid for 8 i16 (the caller's contract).
        unsafe { vld1q_s16(p) }
    }
    #[inline(always)]
    fn mac(self, acc: [int32x4_t; 2], x: i16, w: int16x8_t) -> [int32x4_t; 2] {
        // SAFETY: the token exists only where the CPU has NEON.
        unsafe {
            [
                vmlal_n_s16(acc[0], vget_low_s16(w), x),
                vmlal_high_n_s16(acc[1], w, x),
            ]
        }
    }
}

/// [`super::ConvKernel::Sdot`]: see the module documentation.
#[target_feature(enable = "neon,dotprod")]
fn conv_sdot(
    token: Sdot,
    layer: &Layer<'_>,
    form: &[i64],
    maps: Maps<'_, '_>,
    region: &Rect,
) -> Result<bool, Error> {
    let Some(g) = shape(layer) else {
        return Ok(false);
    };
    let (corr, packed) = form.split_at(correction_words(&g, Form::Dot).min(form.len()));
    let (corr, packed) = (view::<i32>(corr), view::<i8>(packed));
    if packed.len() < packed_len(&g, Form::Dot) || corr.len() < g.cout_to(8) {
        return Ok(false);
    }
    // Padding taps hold z_in (w·(z_in − z_in) = 0 after the correction); the channels past
    // C_in meet zero weights.
    let conv = Blocked {
        lanes: token,
        layout: Strip::row(&g, BLOCK, g.cin_padded, layer.record.input_zero),
        packed,
        order: Order::Blocked,
        cout: g.cout,
        store: Requant::of(layer, Some(corr)),
    };
    let mut strip = [0i8; STRIP_MAX];
    conv.run::<BLOCK, BLOCK>(maps, region, &mut strip, |v| v)
}

/// `acc + Σ_{i<4} w[4l + i]·x[4l + i]` in each i32 lane `l`: one `sdot`.
#[target_feature(enable = "neon,dotprod")]
#[inline]
fn sdot(acc: int32x4_t, w: int8x16_t, x: int8x16_t) -> int32x4_t {
    let mut acc = acc;
    // SAFETY: `sdot` (dotprod, which this function requires) reads and writes registers only.
    unsafe {
        core::arch::asm!(
            "sdot {acc:v}.4s, {w:v}.16b, {x:v}.16b",
            acc = inout(vreg) acc,
            w = in(vreg) w,
            x = in(vreg) x,
            options(pure, nomem, nostack, preserves_flags)
        );
    }
    acc
}

/// `sdot` of a broadcast group of four i8 by 8 output channels' groups of four i8 weights
/// into two vectors of 4 i32 lanes.
impl Lanes for Sdot {
    type In = i8;
    type W = i8;
    type X = int8x16_t;
    type Wv = [int8x16_t; 2];
    type Acc = [int32x4_t; 2];
    const GROUP: usize = 4;
    const WIDTH: usize = 32;
    const CHANNELS: usize = 8;
    #[inline(always)]
    fn zero(self) -> [int32x4_t; 2] {
        Neon::from(self).zero()
    }
    #[inline(always)]
    unsafe fn input(self, p: *const i8) -> int8x16_t {
        // SAFETY: `p` is valid for 4 bytes (the caller's contract); read_unaligned needs no
        // alignment; the token exists only where the CPU has NEON.
        unsafe { vreinterpretq_s8_s32(vdupq_n_s32(p.cast::<i32>().read_unaligned())) }
    }
    #[inline(always)]
    unsafe fn weights(self, p: *const i8) -> [int8x16_t; 2] {
        // SAFETY: `p` is valid for 32 bytes (the caller's contract).
        unsafe { [vld1q_s8(p), vld1q_s8(p.add(16))] }
    }
    #[inline(always)]
    fn mac(self, acc: [int32x4_t; 2], x: int8x16_t, w: [int8x16_t; 2]) -> [int32x4_t; 2] {
        // SAFETY: the token exists only where the CPU has NEON and dotprod.
        unsafe { [sdot(acc[0], w[0], x), sdot(acc[1], w[1], x)] }
    }
}

/// The output stage of both kernels' accumulation: `P` pixels × `NV`·8 channels of i32 lanes
/// (two vectors per 8 channels) stored to the arrays [`Requant`]'s store reads.
#[inline(always)]
fn spill<const P: usize, const NV: usize>(
    _: Neon,
    acc: &[[[int32x4_t; 2]; NV]; P],
) -> [[[i32; 8]; NV]; P] {
    let mut out = [[[0i32; 8]; NV]; P];
    for (o, a) in out.iter_mut().zip(acc) {
        for (o, a) in o.iter_mut().zip(a) {
            let (lo, hi) = o.split_at_mut(4);
            // SAFETY: `lo` and `hi` are 4 writable i32 each; each store writes 4 (NEON, which
            // the token proves).
            unsafe {
                vst1q_s32(lo.as_mut_ptr(), a[0]);
                vst1q_s32(hi.as_mut_ptr(), a[1]);
            }
        }
    }
    out
}
