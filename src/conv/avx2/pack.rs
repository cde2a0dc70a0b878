//! The AVX2 kernel's form of a layer: weights widened to i16 and packed in input-channel pairs
//! for `vpmaddwd`, and the constants of the vectorised requantization, made once per model by
//! [`crate::prepare`] or per call on the stack.

use crate::format::{Layer, LayerKind};

use super::super::Params;
use super::{BLOCK, COUT_MAX, PACK_MAX, STRIP_MAX};

/// Words of [`prepare`]d form per layer, `None` when the layer is outside this kernel's budgets
/// (it then runs the portable kernel and needs no preparation).
pub(crate) fn prepared_words(layer: &Layer<'_>) -> Option<usize> {
    let g = Shape::of(layer)?;
    Some(CONSTANT_ROWS * g.cout8 + 1 + g.packed_len().div_ceil(4))
}

/// Channel and tap counts of a layer, `None` outside the budgets.
pub(super) struct Shape {
    pub(super) k: usize,
    pub(super) cin: usize,
    pub(super) cout: usize,
    /// `C_in` rounded up to a whole pair.
    pub(super) cin2: usize,
    /// `C_out` rounded up to whole 8-lane vectors.
    pub(super) cout8: usize,
}

impl Shape {
    pub(super) fn of(layer: &Layer<'_>) -> Option<Shape> {
        let rec = &layer.record;
        let k = match rec.kind {
            LayerKind::Conv3x3 => 3usize,
            LayerKind::Conv1x1 => 1,
            LayerKind::Depthwise3x3 => return None,
        };
        let cin = usize::from(rec.in_channels);
        let cout = usize::from(rec.out_channels);
        let cin2 = cin.div_ceil(2) * 2;
        let cout8 = cout.div_ceil(8) * 8;
        let ok = cin > 0
            && cout > 0
            && cout <= COUT_MAX
            && if k == 3 { WINOGRAD_TAPS } else { 1 } * cin2 * cout8 <= PACK_MAX
            && k * (BLOCK + k - 1) * cin2 <= STRIP_MAX;
        ok.then_some(Shape {
            k,
            cin,
            cout,
            cin2,
            cout8,
        })
    }
    /// Packed weights, in i16: 3×3 layers hold 4 Winograd taps per kernel row (see
    /// [`prepare`]), 1×1 layers their single tap.
    pub(super) fn packed_len(&self) -> usize {
        self.taps() * self.cin2 * self.cout8
    }
    /// Packed taps per input channel: `3·4` (Winograd) or 1.
    pub(super) fn taps(&self) -> usize {
        if self.k == 3 {
            WINOGRAD_TAPS
        } else {
            1
        }
    }
}

/// Packed taps of a 3×3 layer: the 4 × 4 Winograd F(2×2, 3×3) transformed taps.
pub(super) const WINOGRAD_TAPS: usize = 16;

/// Rows of `cout8` words of per-channel constants ahead of the flag word and the packed
/// weights: fast round (`2ⁿ⁻¹ ⊕ 2⁶³`), shift `n` and sign correction `2⁶³⁻ⁿ` (i64, in
/// `vpmuldq` lane order: per 8 channels the 4 even ones, then the 4 odd ones), then bias and
/// multiplier (i32, channel order, one row of words for both).
pub(super) const CONSTANT_ROWS: usize = 4;
/// Largest prepared form, the stack buffer of an unprepared call.
pub(super) const WORDS_MAX: usize = CONSTANT_ROWS * COUT_MAX + 1 + PACK_MAX / 4;

pub(super) fn as_i32(w: &[i64]) -> &[i32] {
    // SAFETY: i32 has a smaller alignment than i64 and every bit pattern is valid; the view
    // covers exactly the same bytes and borrows them for as long as `w`.
    unsafe { core::slice::from_raw_parts(w.as_ptr().cast::<i32>(), w.len() * 2) }
}

fn as_i32_mut(w: &mut [i64]) -> &mut [i32] {
    // SAFETY: as `as_i32`, with the unique borrow carried over.
    unsafe { core::slice::from_raw_parts_mut(w.as_mut_ptr().cast::<i32>(), w.len() * 2) }
}

pub(super) fn as_i16(w: &[i64]) -> &[i16] {
    // SAFETY: as `as_i32`.
    unsafe { core::slice::from_raw_parts(w.as_ptr().cast::<i16>(), w.len() * 4) }
}

fn as_i16_mut(w: &mut [i64]) -> &mut [i16] {
    // SAFETY: as `as_i32_mut`.
    unsafe { core::slice::from_raw_parts_mut(w.as_mut_ptr().cast::<i16>(), w.len() * 4) }
}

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
/// integers, `|·| ≤ 9·128`; the kernel's final exact division by 4 takes them back). The flag word says whether bounds computed from
/// the weights, biases and multipliers prove that no step of NUMERICS.md §8 can saturate (the
/// vectorised requantization is then exact); otherwise every output goes through the scalar
/// [`crate::numerics`] functions. Returns `false`, writing nothing meaningful, for a layer
/// outside the budgets.
pub(crate) fn prepare(layer: &Layer<'_>, words: &mut [i64]) -> bool {
    let (Some(g), Some(n_words)) = (Shape::of(layer), prepared_words(layer)) else {
        return false;
    };
    if words.len() != n_words {
        return false;
    }
    words.fill(0);
    let rec = &layer.record;
    let params = Params::of(layer);
    let n8 = g.cout8;
    let kk = g.k * g.k;
    let pairs = g.cin2 / 2;
    let weights = layer.weight_bytes();
    let taps = kk * g.cin;
    let (constants, rest) = words.split_at_mut(CONSTANT_ROWS * n8);
    let (flag, packed) = rest.split_at_mut(1);
    let packed = as_i16_mut(packed);
    let (round, constants) = constants.split_at_mut(n8);
    let (shift, constants) = constants.split_at_mut(n8);
    let (correction, constants) = constants.split_at_mut(n8);
    let (bias, mult) = as_i32_mut(constants).split_at_mut(n8);
    let shift_ok = |n: u8| (1..=62).contains(&n);
    let residual_bound = if rec.residual && shift_ok(rec.residual_shift) {
        // |rq(r − z_res)| for |r − z_res| ≤ 255, plus 1 for the floor of negative values.
        ((255 * i128::from(rec.residual_multiplier).abs() + (1i128 << (rec.residual_shift - 1)))
            >> rec.residual_shift)
            + 1
    } else {
        0
    };
    let mut fast_ok = !rec.residual || shift_ok(rec.residual_shift);
    for (o, w) in weights.chunks_exact(taps).take(g.cout).enumerate() {
        let (cb, lane) = (o / 8, o % 8);
        let mut sum_abs = 0i64;
        sum_abs += w
            .iter()
            .map(|&b| i64::from((b as i8).unsigned_abs()))
            .sum::<i64>();
        // [co/8][ci/2][tap][co%8][ci%2]: per input pair, the taps of 8 channels are adjacent.
        let taps_out = g.taps();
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
        bias[o] = params.bias(o);
        mult[o] = params.multiplier(o);
        let n = params.shift(o);
        if !shift_ok(n) {
            fast_ok = false;
            continue;
        }
        // |acc| ≤ 255·Σ|w| (|x − z_in| ≤ 255): with the bias it must fit i32 unsaturated, and
        // so must z_out + rq(acc + bias) + rq_res(r − z_res).
        let s_max = 255 * sum_abs + i64::from(params.bias(o)).abs();
        let rq_max = ((i128::from(s_max) * i128::from(params.multiplier(o)).abs()
            + (1i128 << (n - 1)))
            >> n)
            + 1;
        fast_ok &= s_max <= i64::from(i32::MAX)
            && i128::from(rec.output_zero).abs() + rq_max + residual_bound <= i128::from(i32::MAX);
        let at = lane_order(o);
        (round[at], shift[at], correction[at]) = shift_constants(n);
    }
    flag[0] = i64::from(fast_ok);
    true
}
