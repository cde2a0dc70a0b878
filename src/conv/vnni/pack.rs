//! The VNNI kernel's form of a layer: weights packed for `vpdpbusd` and the per-channel
//! constants, made once per model by [`crate::prepare`] or per call on the stack.

use crate::format::Layer;

use super::super::words::view_mut;

use super::super::vector::Saturation;
use super::super::{PackShape, Params};
use super::{CIN_MAX, COUT_MAX, PACK_MAX, STACK_PACK_MAX};

/// Words of [`prepare`]d form per layer, `None` when the layer is outside this kernel's budgets
/// (it then runs the portable kernel and needs no preparation).
pub(crate) fn prepared_words(layer: &Layer<'_>) -> Option<usize> {
    let g = shape(layer)?;
    let params = Params::of(layer);
    let rec = &layer.record;
    let shifts_ok = (0..g.cout).all(|o| (1..=62).contains(&params.shift(o)))
        && (!rec.residual || (1..=62).contains(&rec.residual_shift));
    shifts_ok.then(|| CONSTANT_ROWS * g.cout_to(16) + 1 + packed_len(&g).div_ceil(8))
}

/// The layer's counts (`C_in` padded to whole groups of 4), `None` outside the budgets.
pub(super) fn shape(layer: &Layer<'_>) -> Option<PackShape> {
    let g = PackShape::of(layer, 4)?;
    (g.cout <= COUT_MAX && g.cin_padded <= CIN_MAX && packed_len(&g) <= PACK_MAX).then_some(g)
}

/// Packed weights, in bytes: per tap and group of 4 input channels, whole 16-channel blocks.
pub(super) fn packed_len(g: &PackShape) -> usize {
    g.k * g.k * g.cin_padded * g.cout_to(16)
}

/// Rows of `cout_to(16)` words of per-channel constants ahead of the flag word and the packed
/// weights: offset, mult, round, shift (general requantization, i64), fast round and shift
/// (i64, vpmuldq lane order), fast offset and mult (i32, one row of words for both).
pub(super) const CONSTANT_ROWS: usize = 7;
/// Largest form an unprepared call takes: a layer within [`STACK_PACK_MAX`] (a larger one's
/// call runs the portable kernel); `extract` packs it into scratch (`packing_len`), a direct
/// `conv` call on the stack only within `vector::STACK_FORM_WORDS`.
pub(super) const WORDS_MAX: usize = CONSTANT_ROWS * COUT_MAX + 1 + STACK_PACK_MAX / 8;

/// Writes the layer's form for this kernel into `words` (exactly [`prepared_words`] long and
/// zeroed, as `vector_kernel!`'s `prepare` passes them):
/// weights packed into `[co/16][tap][ci/4][co%16][ci%4]`, zero where co ≥ C_out or ci ≥ C_in,
/// and the per-channel constants, which fold the bias and the zero-point correction. Returns
/// `false`, writing nothing meaningful, for a layer outside the budgets.
pub(crate) fn prepare(layer: &Layer<'_>, words: &mut [i64]) -> bool {
    let Some(g) = shape(layer) else {
        return false;
    };
    let rec = &layer.record;
    let params = Params::of(layer);
    let n16 = g.cout_to(16);
    let kk = g.k * g.k;
    let groups = g.cin_padded / 4;
    let z_in = i32::from(rec.input_zero);
    let weights = layer.weight_bytes();
    let taps = kk * g.cin;
    let (constants, rest) = words.split_at_mut(CONSTANT_ROWS * n16);
    let (flag, packed) = rest.split_at_mut(1);
    let packed = view_mut::<i8>(packed);
    let (offset, constants) = constants.split_at_mut(n16);
    let (mult, constants) = constants.split_at_mut(n16);
    let (round, constants) = constants.split_at_mut(n16);
    let (shift, constants) = constants.split_at_mut(n16);
    // The fast requantization (i32 lanes, no intermediate clamps) where bounds prove that no
    // saturation can happen; see `Fast`.
    let (fast_round, constants) = constants.split_at_mut(n16);
    let (fast_shift, fast32) = constants.split_at_mut(n16);
    let (fast_offset, fast_mult) = view_mut::<i32>(fast32).split_at_mut(n16);
    let bounds = Saturation::of(layer);
    let mut fast_ok = true;
    for (o, w) in weights.chunks_exact(taps).take(g.cout).enumerate() {
        let (cb, lane) = (o / 16, o % 16);
        let mut sum = 0i32;
        let mut sum_abs = 0i64;
        for (t, src) in w.chunks_exact(g.cin).enumerate() {
            sum += src.iter().map(|&b| i32::from(b as i8)).sum::<i32>();
            sum_abs += src
                .iter()
                .map(|&b| i64::from((b as i8).unsigned_abs()))
                .sum::<i64>();
            // Four input channels at a time: one word per (tap, group, channel).
            for (q, quad) in src.chunks(4).enumerate() {
                let at = ((cb * kk + t) * groups + q) * 64 + lane * 4;
                for (d, &b) in packed[at..at + quad.len()].iter_mut().zip(quad) {
                    *d = b as i8;
                }
            }
        }
        // |Σ w·u| ≤ 9·256·128·255 and |(z+128)·Σ w| ≤ 255·9·256·128: both far inside i32, and
        // their difference is exactly the portable kernel's accumulator.
        offset[o] = i64::from(params.bias(o)) - i64::from((z_in + 128) * sum);
        mult[o] = i64::from(params.multiplier(o));
        let n = params.shift(o);
        round[o] = 1i64 << (n - 1);
        shift[o] = i64::from(n);
        fast_ok &= bounds.unsaturated(&params, o, sum_abs);
        // bias − correction may wrap: the lane sum with the accumulator is exact when the true
        // value fits i32, which the bound above guarantees.
        fast_offset[o] = params.bias(o).wrapping_sub((z_in + 128) * sum);
        fast_mult[o] = params.multiplier(o);
        // Even channels of each 16-channel block first, then the odd ones (vpmuldq lanes).
        let at = o / 16 * 16 + (o % 2) * 8 + (o % 16) / 2;
        fast_round[at] = 1i64 << (n - 1);
        fast_shift[at] = i64::from(n);
    }
    flag[0] = i64::from(fast_ok);
    true
}
