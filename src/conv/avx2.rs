//! The AVX2 conv kernel ([`super::ConvKernel::Avx2`]), compiled into every x86-64 build and run
//! where [`Avx2::detect`] finds the feature at run time (most x86-64 CPUs since 2013–2015): the
//! kernel's functions carry `#[target_feature(enable = "avx2")]`, and the token that proves
//! detection is the only way to reach them. Also the AVX-VNNI kernel
//! ([`super::ConvKernel::AvxVnni`], [`conv_avxvnni`]): `vpdpbusd` on ymm for CPUs with AVX-VNNI
//! but no AVX-512, sharing this kernel's requantization.
//!
//! Same integers as the portable kernels: activations are stored as `x − z_in` in i16
//! (`[−255, 255]`; padding taps are 0, as in the portable im2col), weights are widened to i16
//! once per model by [`crate::prepare`] and packed in input-channel pairs, and `vpmaddwd`
//! multiplies a broadcast pair of activations by 8 output channels' pairs of weights and adds
//! each pair into an i32 lane — exact, since `|2·255·128| < 2³¹` and `vpmaddwd` saturates only
//! for two products of −32768·−32768. (`vpmaddubsw`, u8 × i8 into i16, would do twice the MACs
//! per instruction but saturates for `u = x + 128` with full-range weights; splitting the
//! activations into 7-bit halves to avoid that costs more instructions than it saves.)
//!
//! 3×3 layers (the bulk of every model) run an exact integer Winograd F(2×2, 3×3): per 4×4
//! input tile (2 × 2 output pixels) and input channel, 16 products of transformed inputs
//! `U = Bᵀ d B` (`|U| ≤ 4·255`) by transformed weights `W = G g Gᵀ` (`G` without its halves,
//! `|W| ≤ 9·128`, prepared once) instead of 36, then `4Y = Aᵀ m A`, divided exactly by 4 —
//! 2.25× fewer `vpmaddwd`, the same integers (bounds in [`winograd`]). Blocks of 8 × 2 output
//! pixels × 8 channels, two of the 16 tile positions at a time (8 accumulators in registers).
//! 1×1 layers run a direct loop over 6 pixels × 16 channels. Requantization runs on i32/i64
//! lanes where per-layer bounds prove that no step of NUMERICS.md §8 can saturate (see
//! [`pack::prepare`]); other layers, and output-channel tails that do not fill 8 lanes, go
//! through the scalar [`crate::numerics`] functions.
//!
//! Strided convs and depthwise layers run [`super::ConvKernel::Block8`] (the caller falls back
//! when [`super::kernel::Kernel::run`] returns `false`), as do layers beyond the budgets below.
//! The AVX-VNNI kernel here takes strided convs (`Strip::patches` of `conv/vector.rs`).
//!
//! `unsafe` here (detection is `crate::arch::x86`'s): calling the `#[target_feature]` functions
//! (sound because an [`Avx2`] token exists only where detection found the feature) and the
//! unaligned vector loads/stores, each of whose bounds is checked in safe code first (see each
//! `SAFETY:`).

use core::arch::x86_64::*;

use crate::arch::x86::x86_token;
use crate::error::{ensure, Error};
use crate::format::Layer;
use crate::map::Rect;

use super::mac::{x86_lanes, Blocked, Lanes, Order};
use super::vector::{run_blocks, vector_kernel, Strip};
use super::Maps;

mod pack;
mod requant;

use requant::{requant_of, store, Requant};

use super::words::view;

use pack::{
    packed_len, shape, vnni_packed_len, vnni_shape, CONSTANT_ROWS, VNNI_WORDS_MAX, WINOGRAD_TAPS,
    WORDS_MAX,
};
use pack::{prepare, prepare_vnni, prepared_words, vnni_prepared_words};

/// Packed-weight budget in i16 (`taps·⌈C_in/2⌉·2·⌈C_out/8⌉·8`, 16 taps for 3×3, 1 for
/// 1×1): every 3×3 layer up to C_in = C_out = 64, 1×1 layers up to 256 × 256. Wider layers
/// use the portable kernel. (The Winograd sums' i32 bound also needs C_in ≤ 64 for 3×3.)
const PACK_MAX: usize = 16 * 64 * 64;
/// Most output channels handled (per-channel constants live on the stack).
const COUT_MAX: usize = 256;
/// Pixels per register block (1×1 layers).
const BLOCK: usize = 6;
/// Pixels per row of a Winograd block (3×3 layers: 4 pixel pairs × 2 rows).
const WBLOCK: usize = 8;
/// Input strip budget in i16: `k` rows × `(BLOCK + k − 1)` pixels × `⌈C_in/2⌉·2`.
const STRIP_MAX: usize = 3 * (BLOCK + 2) * 64;
/// The strip of a 3×3 pair of output rows: 4 input rows (and room for the 16-lane loads of
/// [`winograd_input`] past the last channel).
const STRIP2_MAX: usize = 4 * (WBLOCK + 2) * 64 + 16;
/// Winograd-transformed tiles: `WBLOCK/2` pixel pairs × 4 × 4 transformed inputs, each of
/// [`TROW`] i16 (`C_in` ≤ 64 used), so that every load offset is a constant.
const TSTRIP_MAX: usize = (WBLOCK / 2) * 16 * TROW;
/// One transformed column's stride in the Winograd strip, in i16.
const TROW: usize = 64;

x86_token! {
    /// Proof that this CPU has AVX2 and that the OS saves the AVX registers: made only by
    /// [`Avx2::detect`], it is what makes [`super::ConvKernel::Avx2`] safe to run.
    pub struct Avx2;
    /// The token, if cpuid reports `avx` and `avx2` and XCR0 shows the OS saving the SSE and
    /// AVX state. Costs a few cpuid instructions (slow under a hypervisor): callers detect once
    /// per run.
    detect: avx2
}

x86_token! {
    /// Proof that this CPU has AVX2 and AVX-VNNI (`vpdpbusd` on ymm, VEX-encoded: Alder Lake
    /// and later client CPUs, Sapphire Rapids, Zen 5) and that the OS saves the AVX registers:
    /// made only by [`AvxVnni::detect`], it is what makes [`super::ConvKernel::AvxVnni`] safe to
    /// run.
    pub struct AvxVnni;
    /// The token, if [`Avx2::detect`] finds AVX2 and cpuid leaf 7 sub-leaf 1 reports AVX-VNNI.
    detect: avx_vnni
}

/// AVX-VNNI implies AVX2 ([`AvxVnni::detect`] checks both).
impl From<AvxVnni> for Avx2 {
    fn from(_: AvxVnni) -> Avx2 {
        Avx2(())
    }
}

// Not strided: its 3×3 form is Winograd's, whose tiles hold only at stride 1.
vector_kernel!(
    Avx2,
    "avx2",
    WORDS_MAX,
    prepared_words,
    prepare,
    conv_avx2,
    strided: false,
    lanes: "avx2"
);

#[target_feature(enable = "avx2")]
fn conv_avx2(
    token: Avx2,
    layer: &Layer<'_>,
    form: &[i64],
    maps: Maps<'_, '_>,
    region: &Rect,
) -> Result<bool, Error> {
    let Some(g) = shape(layer) else {
        return Ok(false);
    };
    let (k, cin2, n8) = (g.k, g.cin_padded, g.cout_to(8));
    let pairs = cin2 / 2;
    let z_in = i16::from(layer.record.input_zero);
    let Some(requant) = requant_of(layer, form, n8, None) else {
        return Ok(false);
    };
    let packed = view::<i16>(form.get(CONSTANT_ROWS * n8 + 1..).unwrap_or(&[]));
    if packed.len() < packed_len(&g) || (k == 3 && cin2 > TROW) {
        return Ok(false);
    }
    let packed = &packed[..packed_len(&g)];
    let layout = |rows, width| Strip {
        rows,
        ..Strip::row(&g, width, cin2, 0)
    };
    let mut strip = [0i16; STRIP2_MAX];
    let to = |v: i8| i16::from(v) - z_in;
    if k == 1 {
        let conv = Blocked {
            lanes: token,
            layout: layout(1, BLOCK),
            packed,
            order: Order::Blocked,
            cout: g.cout,
            store: requant,
        };
        return conv.run::<BLOCK, 3>(maps, region, &mut strip, to);
    }
    // 3×3 layers: two output rows at a time (4 input rows); a last single row computes a
    // phantom second row that is not stored (its extra input row is 0).
    let layout = layout(2, WBLOCK);
    let strip_w = layout.strip_w();
    let mut tstrip = [0i16; TSTRIP_MAX];
    let out_frame = maps.out_frame;
    run_blocks(maps, region, &mut strip, &layout, to, |strip, b, output| {
        let at = |j: usize| out_frame.index(b.x + j, b.y);
        let at1 = |j: usize| out_frame.index(b.x + j, b.y + 1);
        let q_n = b.n.div_ceil(2);
        winograd_input(strip, strip_w, cin2, q_n, &mut tstrip)?;
        let tstrip = &tstrip[..q_n * 16 * TROW];
        for cb in 0..n8 / 8 {
            let wb = &packed[cb * WINOGRAD_TAPS * pairs * 16..];
            let out = (&requant, cb * 8, b.n, b.rows);
            match q_n {
                4 => winograd::<4, 8>(tstrip, wb, pairs, out, output, at, at1),
                3 => winograd::<3, 6>(tstrip, wb, pairs, out, output, at, at1),
                2 => winograd::<2, 4>(tstrip, wb, pairs, out, output, at, at1),
                _ => winograd::<1, 2>(tstrip, wb, pairs, out, output, at, at1),
            }?;
        }
        Ok(())
    })
}

x86_lanes!(
    /// `vpmaddwd` of a broadcast pair of `x − z_in` (i16) by 8 output channels' pairs of i16
    /// weights, each pair summed into an i32 lane.
    Avx2, __m256i, (i16, 2), (i16, 16), 8,
    _mm256_setzero_si256, _mm256_set1_epi32, _mm256_loadu_si256,
    |acc, x, w| _mm256_add_epi32(acc, _mm256_madd_epi16(x, w))
);

x86_lanes!(
    /// `vpdpbusd` (VEX) of a broadcast group of four `u = x + 128` (u8) by 8 output channels'
    /// groups of four i8 weights into each i32 lane.
    AvxVnni, __m256i, (u8, 4), (i8, 32), 8,
    _mm256_setzero_si256, _mm256_set1_epi32, _mm256_loadu_si256,
    |acc, x, w| _mm256_dpbusd_avx_epi32(acc, x, w)
);

/// Winograd F(2×2, 3×3)'s input transform `Bᵀ d B` of the 4×4 tile of each pixel pair
/// `q < q_n` (input rows 0..4, columns 2q..2q + 3 of `strip`, `cin2` channels per pixel) into
/// `tstrip[q][i][j][c]` ([`TROW`]-strided rows): along x and then along y,
/// `(d₀ − d₂, d₁ + d₂, d₂ − d₁, d₁ − d₃)`. 16 channels at a time; lanes past `cin2` hold
/// whatever follows in the strip and are never read.
#[target_feature(enable = "avx2")]
fn winograd_input(
    strip: &[i16],
    strip_w: usize,
    cin2: usize,
    q_n: usize,
    tstrip: &mut [i16],
) -> Result<(), Error> {
    // Bounds of the unchecked loads and stores below, checked once: the last load starts at
    // pixel 3·strip_w + 2·q_n + 1 and ends at its channel cin2 rounded up to 16; the last store
    // ends at pair q_n − 1, row 15, lane TROW.
    let last = (3 * strip_w + 2 * q_n + 1) * cin2 + cin2.div_ceil(16) * 16;
    ensure(
        cin2 <= TROW
            && q_n >= 1
            && 2 * q_n + 2 <= strip_w
            && last <= strip.len()
            && tstrip.len() >= q_n * 16 * TROW,
    )?;
    let combine = |d: [__m256i; 4]| {
        [
            _mm256_sub_epi16(d[0], d[2]),
            _mm256_add_epi16(d[1], d[2]),
            _mm256_sub_epi16(d[2], d[1]),
            _mm256_sub_epi16(d[1], d[3]),
        ]
    };
    let (sp, tp) = (strip.as_ptr(), tstrip.as_mut_ptr());
    for q in 0..q_n {
        let mut c = 0;
        while c < cin2 {
            let t: [[__m256i; 4]; 4] = core::array::from_fn(|r| {
                combine(core::array::from_fn(|i| {
                    let a = (r * strip_w + 2 * q + i) * cin2 + c;
                    // SAFETY: a + 16 ≤ `last` ≤ strip.len() (r ≤ 3, i ≤ 3, q < q_n,
                    // c < cin2 in steps of 16; checked above).
                    unsafe { _mm256_loadu_si256(sp.add(a).cast()) }
                }))
            });
            for j in 0..4 {
                let u = combine([t[0][j], t[1][j], t[2][j], t[3][j]]);
                for (i, &u) in u.iter().enumerate() {
                    let a = ((q * 4 + i) * 4 + j) * TROW + c;
                    // SAFETY: a + 16 ≤ (q·16 + 15)·TROW + TROW ≤ tstrip.len() since c + 16 ≤
                    // TROW (c < cin2 ≤ TROW, both multiples of 16 or c + 16 ≤ 64 = TROW).
                    unsafe { _mm256_storeu_si256(tp.add(a).cast(), u) };
                }
            }
            c += 16;
        }
    }
    Ok(())
}

vector_kernel!(
    AvxVnni,
    "avxvnni",
    VNNI_WORDS_MAX,
    vnni_prepared_words,
    prepare_vnni,
    conv_avxvnni,
    strided: true,
    lanes: "avx2"
);

/// The AVX-VNNI kernel: the AVX-512 VNNI kernel's arithmetic on ymm — `vpdpbusd` of four
/// `u = x + 128` (u8) by four i8 weights into each i32 lane, the correction `−(z_in + 128)·Σw`
/// folded into the bias — over an input strip, 6 pixels × 16 channels of accumulators, then
/// the AVX2 kernel's requantization.
#[target_feature(enable = "avx2,avxvnni")]
fn conv_avxvnni(
    token: AvxVnni,
    layer: &Layer<'_>,
    form: &[i64],
    maps: Maps<'_, '_>,
    region: &Rect,
) -> Result<bool, Error> {
    let Some(g) = vnni_shape(layer) else {
        return Ok(false);
    };
    let n8 = g.cout_to(8);
    let head = CONSTANT_ROWS * n8 + 1;
    let corr = view::<i32>(form.get(head..head + n8 / 2).unwrap_or(&[]));
    let packed = view::<i8>(form.get(head + n8 / 2..).unwrap_or(&[]));
    if corr.len() < n8 || packed.len() < vnni_packed_len(&g) {
        return Ok(false);
    }
    let Some(requant) = requant_of(layer, form, n8, Some(corr)) else {
        return Ok(false);
    };
    // As the AVX-512 VNNI kernel's strip: u = x + 128, padding and the columns past the block
    // hold `pad` (w·(pad − z_in − 128) = 0), channels past C_in 0. Each 16-channel weight
    // block holds its two 8-channel vectors side by side.
    let rows = Strip::row(
        &g,
        BLOCK,
        g.cin_padded,
        (i32::from(layer.record.input_zero) + 128) as u8,
    );
    let conv = Blocked {
        lanes: token,
        layout: match maps.stride {
            1 => rows,
            s => rows.patches(s, BLOCK),
        },
        packed,
        order: Order::Paired,
        cout: g.cout,
        store: requant,
    };
    // One buffer for both layouts (as the AVX-512 VNNI kernel's): 2·STRIP_MAX bytes, or the
    // strided calls' patches, `BLOCK` pixels × 9 taps × 64.
    const PATCHES_MAX: usize = BLOCK * 9 * 64;
    let mut strip = [0u8; if PATCHES_MAX > 2 * STRIP_MAX {
        PATCHES_MAX
    } else {
        2 * STRIP_MAX
    }];
    conv.run::<BLOCK, 3>(maps, region, &mut strip, super::vector::offset_u8)
}

/// A 3×3 conv of `2Q = P` pixels (`Q` pairs) × 2 rows × 8 output channels starting at channel
/// `c0` by Winograd F(2×2, 3×3): per 4×4 input tile and input channel, the 16 products
/// `U_ij · W_ij` (transformed inputs `tstrip[q][i][j]`, transformed weights `packed`, see
/// [`pack::prepare`]) instead of 36, summed per position into `m_ij` (4 positions at a time,
/// so that 12 accumulators stay in registers); then `4Y = Aᵀ m A` (`Aᵀ = [1 1 1 0; 0 1 −1 −1]`),
/// divided exactly by 4. `rows` (1 or 2) output rows are stored: row `y` at `at`, `y + 1` at
/// `at1`.
///
/// No i32 overflow: `|U| ≤ 4·255`, `|W| ≤ 9·128`, so with C_in ≤ 64 each
/// `|m_ij| ≤ 64·1020·1152 < 2²⁷` and `|4Y| ≤ 9·that < 2³¹`; `vpmaddwd` saturates only for
/// −32768·−32768 pairs.
#[target_feature(enable = "avx2")]
fn winograd<const Q: usize, const P: usize>(
    tstrip: &[i16],
    packed: &[i16],
    pairs: usize,
    (rq, c0, n, rows): (&Requant<'_>, usize, usize, usize),
    output: &mut [i8],
    at: impl Fn(usize) -> usize,
    at1: impl Fn(usize) -> usize,
) -> Result<(), Error> {
    // Bounds for the unchecked loads below, checked once (`conv_avx2` sizes both so that this
    // always holds).
    ensure(
        P == 2 * Q
            && 2 * pairs <= TROW
            && tstrip.len() >= Q * 16 * TROW
            && packed.len() >= WINOGRAD_TAPS * pairs * 16,
    )?;
    let mut m = [[[_mm256_setzero_si256(); 4]; 4]; Q];
    // Two of the 16 positions at a time: 2·Q ≤ 8 accumulators, 2 weight vectors and a
    // broadcast stay in registers.
    for ij in (0..16).step_by(2) {
        let mut acc = [[_mm256_setzero_si256(); 2]; Q];
        // SAFETY (both): in bounds by the check above, ij < 16.
        let tp = unsafe { tstrip.as_ptr().add(ij * TROW) };
        let wp = unsafe { packed.as_ptr().add(ij * 16) };
        for gi in 0..pairs {
            let wv: [__m256i; 2] = core::array::from_fn(|j| {
                // SAFETY: gi·256 + (ij + j)·16 + 16 ≤ pairs·256 ≤ packed.len().
                unsafe { _mm256_loadu_si256(wp.add(gi * 256 + j * 16).cast()) }
            });
            for (q, aq) in acc.iter_mut().enumerate() {
                for j in 0..2 {
                    let off = (q * 16 + j) * TROW + 2 * gi;
                    // SAFETY: ij·TROW + off + 2 ≤ Q·16·TROW ≤ tstrip.len() since q < Q,
                    // ij + j < 16 and 2·gi + 2 ≤ TROW (checked above).
                    let word = unsafe { tp.add(off).cast::<i32>().read_unaligned() };
                    let b = _mm256_set1_epi32(word);
                    aq[j] = _mm256_add_epi32(aq[j], _mm256_madd_epi16(b, wv[j]));
                }
            }
        }
        for (mq, aq) in m.iter_mut().zip(&acc) {
            mq[ij / 4][ij % 4] = aq[0];
            mq[ij / 4][ij % 4 + 1] = aq[1];
        }
    }
    let mut y0 = [[_mm256_setzero_si256(); 1]; P];
    let mut y1 = [[_mm256_setzero_si256(); 1]; P];
    let add = |a, b| _mm256_add_epi32(a, b);
    let sub = |a, b| _mm256_sub_epi32(a, b);
    for (q, mq) in m.iter().enumerate() {
        // Along x: a_i (left output column), b_i (right).
        let a: [__m256i; 4] = core::array::from_fn(|i| add(add(mq[i][0], mq[i][1]), mq[i][2]));
        let b: [__m256i; 4] = core::array::from_fn(|i| sub(sub(mq[i][1], mq[i][2]), mq[i][3]));
        // Along y, then the exact division by 4.
        y0[2 * q][0] = _mm256_srai_epi32::<2>(add(add(a[0], a[1]), a[2]));
        y0[2 * q + 1][0] = _mm256_srai_epi32::<2>(add(add(b[0], b[1]), b[2]));
        y1[2 * q][0] = _mm256_srai_epi32::<2>(sub(sub(a[1], a[2]), a[3]));
        y1[2 * q + 1][0] = _mm256_srai_epi32::<2>(sub(sub(b[1], b[2]), b[3]));
    }
    // SAFETY: this function is compiled for AVX2, so the CPU has it.
    unsafe { store::<P, 1>(&y0, rq, c0, n, output, at) }?;
    if rows == 2 {
        // SAFETY: as above.
        unsafe { store::<P, 1>(&y1, rq, c0, n, output, at1) }?;
    }
    Ok(())
}
