//! The AVX2 kernel's form of a layer: weights widened to i16 and packed in input-channel pairs
//! for `vpmaddwd`, and the constants of the vectorised requantization, made once per model by
//! [`crate::prepare`] or per call on the stack.

use crate::format::Layer;

use super::super::words::view_mut;

use super::super::vector::Saturation;
use super::super::{PackShape, Params};
use super::{BLOCK, COUT_MAX, PACK_MAX, STRIP_MAX};

/// Words of [`prepare`]d form per layer, `None` when the layer is outside this kernel's budgets
/// (it then runs the portable kernel and needs no preparation).
pub(crate) fn prepared_words(layer: &Layer<'_>) -> Option<usize> {
    let g = shape(layer)?;
    Some(CONSTANT_ROWS * g.cout_to(8) + 1 + packed_len(&g).div_ceil(4))
}

/// The layer's counts (`C_in` padded to whole pairs), `None` outside the budgets.
pub(super) fn shape(layer: &Layer<'_>) -> Option<PackShape> {
    let g = PackShape::of(layer, 2)?;
    (g.cout <= COUT_MAX && packed_len(&g) <= PACK_MAX && g.strip_len(BLOCK) <= STRIP_MAX)
        .then_some(g)
}

/// Packed weights, in i16: 3×3 layers hold the 16 Winograd taps (see [`prepare`]), 1×1 layers
/// their single tap, per input pair and 8-channel block.
pub(super) fn packed_len(g: &PackShape) -> usize {
    packed_taps(g) * g.cin_padded * g.cout_to(8)
}

/// Packed taps per input channel: [`WINOGRAD_TAPS`] or 1.
pub(super) fn packed_taps(g: &PackShape) -> usize {
    if g.k == 3 {
        WINOGRAD_TAPS
    } else {
        1
    }
}

/// Packed taps of a 3×3 layer: the 4 × 4 Winograd F(2×2, 3×3) transformed taps.
pub(super) const WINOGRAD_TAPS: usize = 16;

/// Rows of `cout_to(8)` words of per-channel constants ahead of the flag word and the packed
/// weights: fast round (`2ⁿ⁻¹ ⊕ 2⁶³`), shift `n` and sign correction `2⁶³⁻ⁿ` (i64, in
/// `vpmuldq` lane order: per 8 channels the 4 even ones, then the 4 odd ones), then bias and
/// multiplier (i32, channel order, one row of words for both).
pub(super) const CONSTANT_ROWS: usize = 4;
/// Largest form an unprepared call takes: `extract` packs it into scratch
/// (`packing_len`), a direct `conv` call on the stack only within `vector::STACK_FORM_WORDS`.
pub(super) const WORDS_MAX: usize = CONSTANT_ROWS * COUT_MAX + 1 + PACK_MAX / 4;

/// The position of channel `o`'s i64 constant in a fast row: per 8 channels, the even
/// channels first, then the odd ones (the lanes `vpmuldq` multiplies).
pub(super) fn lane_order(o: usize) -> usize {
    o / 8 * 8 + (o % 2) * 4 + (o % 8) / 2
}

/// `(2ⁿ⁻¹ ⊕ 2⁶³, n, 2⁶³⁻ⁿ)`: with them `(x + 2ⁿ⁻¹) >> n` (arithmetic) is
/// `((x + round) >>> n) − correction` (logical shift, wrapping add and subtract), for every i64
/// `x` for which `x + 2ⁿ⁻¹` does not overflow. AVX2 has no 64-bit arithmetic shift.
pub(super) fn shift_constants(n: u8) -> (i64, i64, i64) {
    let n = u32::from(n);
    let round = (1u64 << (n - 1)) ^ (1u64 << 63);
    (round as i64, i64::from(n), (1u64 << (63 - n)) as i64)
}

/// Writes the layer's form for this kernel into `words` (exactly [`prepared_words`] long):
/// weights widened to i16 in `[co/8][ci/2][tap][co%8][ci%2]`, zero where co ≥ C_out or
/// ci ≥ C_in, and the per-channel constants. A 3×3 layer's 16 taps are the Winograd
/// F(2×2, 3×3) transform `G g Gᵀ` of each 3×3 filter, with `G`'s halves left out (all
/// integers, `|·| ≤ 9·128`; the kernel's final exact division by 4 takes them back). The
/// flag word says whether bounds computed from the weights, biases and multipliers prove that
/// no step of NUMERICS.md §8 can saturate (the vectorised requantization is then exact);
/// otherwise every output goes through the scalar [`crate::numerics`] functions (see
/// [`write_constants`]). `words` is exactly [`prepared_words`] long and zeroed, as
/// `vector_kernel!`'s `prepare` passes them. Returns `false`, writing nothing meaningful, for a
/// layer outside the budgets.
pub(crate) fn prepare(layer: &Layer<'_>, words: &mut [i64]) -> bool {
    let Some(g) = shape(layer) else {
        return false;
    };
    let n8 = g.cout_to(8);
    let pairs = g.cin_padded / 2;
    let weights = layer.weight_bytes();
    let taps = g.k * g.k * g.cin;
    let (constants, packed) = words.split_at_mut(CONSTANT_ROWS * n8 + 1);
    write_constants(layer, g.cout, n8, constants, |_| 0);
    let packed = view_mut::<i16>(packed);
    for (o, w) in weights.chunks_exact(taps).take(g.cout).enumerate() {
        let (cb, lane) = (o / 8, o % 8);
        // [co/8][ci/2][tap][co%8][ci%2]: per input pair, the taps of 8 channels are adjacent.
        let taps_out = packed_taps(&g);
        let mut put = |t: usize, ci: usize, v: i16| {
            packed[((cb * pairs + ci / 2) * taps_out + t) * 16 + lane * 2 + ci % 2] = v;
        };
        if g.k == 3 {
            // G g Gᵀ with G = [2 0 0; 1 1 1; 1 −1 1; 0 0 2] (Winograd's G times 2): the kernel
            // divides the result by 4.
            let tap =
                |ky: usize, kx: usize, ci: usize| i16::from(w[(ky * 3 + kx) * g.cin + ci] as i8);
            let gt = |v: [i16; 3]| [2 * v[0], v[0] + v[1] + v[2], v[0] - v[1] + v[2], 2 * v[2]];
            for ci in 0..g.cin {
                let h: [[i16; 4]; 3] =
                    core::array::from_fn(|ky| gt([tap(ky, 0, ci), tap(ky, 1, ci), tap(ky, 2, ci)]));
                for j in 0..4 {
                    let col = gt([h[0][j], h[1][j], h[2][j]]);
                    for (i, &v) in col.iter().enumerate() {
                        put(i * 4 + j, ci, v);
                    }
                }
            }
        } else {
            for (ci, &b) in w.iter().enumerate().take(g.cin) {
                put(0, ci, i16::from(b as i8));
            }
        }
    }
    true
}

/// The constant rows and the flag word (`constants`, `CONSTANT_ROWS·n8 + 1` words) of a layer
/// whose accumulators are `acc + correction(o)` (wrapping; `acc` the portable kernel's): the
/// bias row holds `bias + correction(o)`, so that the vectorised requantization adds it to the
/// raw accumulator. The fast flag is set where bounds computed from the weights, biases and
/// multipliers prove that no step of NUMERICS.md §8 can saturate.
pub(super) fn write_constants(
    layer: &Layer<'_>,
    cout: usize,
    n8: usize,
    constants: &mut [i64],
    correction_of: impl Fn(usize) -> i32,
) {
    let rec = &layer.record;
    let params = Params::of(layer);
    let weights = layer.weight_bytes();
    let taps = rec.weights_len() / cout.max(1);
    let (constants, flag) = constants.split_at_mut(CONSTANT_ROWS * n8);
    let (round, constants) = constants.split_at_mut(n8);
    let (shift, constants) = constants.split_at_mut(n8);
    let (correction, constants) = constants.split_at_mut(n8);
    let (bias, mult) = view_mut::<i32>(constants).split_at_mut(n8);
    let shift_ok = |n: u8| (1..=62).contains(&n);
    let bounds = Saturation::of(layer);
    let mut fast_ok = taps > 0 && (!rec.residual || shift_ok(rec.residual_shift));
    for (o, w) in weights.chunks_exact(taps.max(1)).take(cout).enumerate() {
        let sum_abs = w
            .iter()
            .map(|&b| i64::from((b as i8).unsigned_abs()))
            .sum::<i64>();
        bias[o] = params.bias(o).wrapping_add(correction_of(o));
        mult[o] = params.multiplier(o);
        let n = params.shift(o);
        if !shift_ok(n) {
            fast_ok = false;
            continue;
        }
        // (Unsaturated, the wrapping sum of the raw accumulator and `bias + correction` is the
        // exact `acc + bias`.)
        fast_ok &= bounds.unsaturated(&params, o, sum_abs);
        let at = lane_order(o);
        (round[at], shift[at], correction[at]) = shift_constants(n);
    }
    if let Some(f) = flag.first_mut() {
        *f = i64::from(fast_ok);
    }
}

/// Words of the AVX-VNNI form ([`prepare_vnni`]), `None` outside its budgets.
pub(crate) fn vnni_prepared_words(layer: &Layer<'_>) -> Option<usize> {
    let g = vnni_shape(layer)?;
    let n8 = g.cout_to(8);
    Some(CONSTANT_ROWS * n8 + 1 + n8 / 2 + vnni_packed_len(&g).div_ceil(8))
}

/// The layer's counts for the AVX-VNNI kernel (`C_in` padded to whole groups of 4), `None`
/// outside its budgets.
pub(super) fn vnni_shape(layer: &Layer<'_>) -> Option<PackShape> {
    let g = PackShape::of(layer, 4)?;
    (g.cout <= COUT_MAX
        && vnni_packed_len(&g) <= VNNI_PACK_MAX
        && g.strip_len(BLOCK) <= 2 * STRIP_MAX)
        .then_some(g)
}

/// Packed AVX-VNNI weights, in bytes: per tap and group of 4 input channels, whole
/// 16-channel blocks.
pub(super) fn vnni_packed_len(g: &PackShape) -> usize {
    g.k * g.k * g.cin_padded * g.cout_to(16)
}

/// Packed-weight budget of the AVX-VNNI form in bytes: every 3×3 layer up to 64 × 64.
pub(super) const VNNI_PACK_MAX: usize = 9 * 64 * 64;
/// Largest AVX-VNNI form an unprepared call takes (packed as [`WORDS_MAX`]'s).
pub(super) const VNNI_WORDS_MAX: usize =
    CONSTANT_ROWS * COUT_MAX + 1 + COUT_MAX / 2 + VNNI_PACK_MAX / 8;

/// Writes the layer's AVX-VNNI form into `words` (exactly [`vnni_prepared_words`] long and
/// zeroed, as `vector_kernel!`'s `prepare` passes them): the
/// constant rows for accumulators `Σ w·u` with `u = x + 128` (correction `−(z_in + 128)·Σw`,
/// folded into the bias row and kept in a row of its own for the scalar path), then the weights
/// in `[co/16][tap][ci/4][co%16][ci%4]` (i8, zero past C_in and C_out: the AVX-512 VNNI
/// kernel's layout, each 64-byte group two 8-channel halves). `false` outside the budgets.
pub(crate) fn prepare_vnni(layer: &Layer<'_>, words: &mut [i64]) -> bool {
    let Some(g) = vnni_shape(layer) else {
        return false;
    };
    let kk = g.k * g.k;
    let groups = g.cin_padded / 4;
    let n8 = g.cout_to(8);
    let taps = kk * g.cin;
    let weights = layer.weight_bytes();
    let z = i32::from(layer.record.input_zero) + 128;
    let sum = |o: usize| -> i32 {
        weights
            .get(o * taps..(o + 1) * taps)
            .map_or(0, |w| w.iter().map(|&b| i32::from(b as i8)).sum())
    };
    // |(z_in + 128)·Σw| ≤ 255·9·256·128 < 2³¹.
    let correction = |o: usize| -z * sum(o);
    let (constants, rest) = words.split_at_mut(CONSTANT_ROWS * n8 + 1);
    write_constants(layer, g.cout, n8, constants, correction);
    let (corr, packed) = rest.split_at_mut(n8 / 2);
    let corr = view_mut::<i32>(corr);
    for (o, c) in corr.iter_mut().enumerate().take(g.cout) {
        *c = correction(o);
    }
    let packed = view_mut::<i8>(packed);
    for (o, w) in weights.chunks_exact(taps).take(g.cout).enumerate() {
        let (cb, lane) = (o / 16, o % 16);
        for (t, src) in w.chunks_exact(g.cin).enumerate() {
            for (ci, &b) in src.iter().enumerate() {
                packed[((cb * kk + t) * groups + ci / 4) * 64 + lane * 4 + ci % 4] = b as i8;
            }
        }
    }
    true
}
