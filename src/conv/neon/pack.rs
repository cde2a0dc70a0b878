//! The NEON kernels' forms of a layer, made once per model by [`crate::prepare`] or per call
//! on the stack: for [`super::Neon`] the weights widened to i16 in `[co/8][tap][ci][co%8]`;
//! for [`super::Sdot`] the weights in `[co/8][tap][ci/4][co%8][ci%4]` (i8, zero past C_in)
//! after one row of per-channel corrections `z_in·Σw` (i32).

use crate::format::Layer;

use super::super::words::view_mut;

use super::super::PackShape;
use super::{BLOCK, COUT_MAX, PACK_MAX, STRIP_MAX};

/// Which of the two kernels a form is for.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Form {
    /// `smlal` on i16 (NEON, every AArch64 CPU).
    Widened,
    /// `sdot` on i8 (the dotprod extension).
    Dot,
}

/// The layer's counts (`C_in` padded to whole groups of 4, as the `sdot` form packs it; the
/// i16 form keeps `C_in`), `None` outside the budgets.
pub(super) fn shape(layer: &Layer<'_>) -> Option<PackShape> {
    let g = PackShape::of(layer, 4)?;
    (g.cout <= COUT_MAX
        && g.k * g.k * g.cin_padded * g.cout_to(8) <= PACK_MAX
        && g.strip_len(BLOCK) <= STRIP_MAX)
        .then_some(g)
}

/// Packed weights (i16 for [`Form::Widened`], i8 for [`Form::Dot`]).
pub(super) fn packed_len(g: &PackShape, form: Form) -> usize {
    let cin = if form == Form::Dot {
        g.cin_padded
    } else {
        g.cin
    };
    g.k * g.k * cin * g.cout_to(8)
}

/// Words of the correction row ([`Form::Dot`] only).
pub(super) fn correction_words(g: &PackShape, form: Form) -> usize {
    if form == Form::Dot {
        g.cout_to(8) / 2
    } else {
        0
    }
}

/// Largest form an unprepared call takes: `extract` packs it into scratch
/// (`packing_len`), a direct `conv` call on the stack only within `vector::STACK_FORM_WORDS`.
pub(super) const WORDS_MAX: usize = COUT_MAX / 2 + PACK_MAX / 4;

/// Words of [`prepare`]d form per layer, `None` when the layer is outside the budgets (it then
/// runs the portable kernel and needs no preparation).
pub(crate) fn prepared_words(layer: &Layer<'_>, form: Form) -> Option<usize> {
    let g = shape(layer)?;
    let per_word = if form == Form::Dot { 8 } else { 4 };
    Some(correction_words(&g, form) + packed_len(&g, form).div_ceil(per_word))
}

/// Writes the layer's `form` into `words` (exactly [`prepared_words`] long and zeroed, as
/// `vector_kernel!`'s `prepare` passes them). Returns `false`, writing nothing meaningful, for
/// a layer outside the budgets.
pub(crate) fn prepare(layer: &Layer<'_>, form: Form, words: &mut [i64]) -> bool {
    let Some(g) = shape(layer) else {
        return false;
    };
    let kk = g.k * g.k;
    let taps = kk * g.cin;
    let weights = layer.weight_bytes();
    let z_in = i32::from(layer.record.input_zero);
    let (corr, packed) = words.split_at_mut(correction_words(&g, form));
    let corr = view_mut::<i32>(corr);
    match form {
        Form::Widened => {
            let packed = view_mut::<i16>(packed);
            for (o, w) in weights.chunks_exact(taps).take(g.cout).enumerate() {
                let (cb, lane) = (o / 8, o % 8);
                for (t, src) in w.chunks_exact(g.cin).enumerate() {
                    for (ci, &b) in src.iter().enumerate() {
                        packed[((cb * kk + t) * g.cin + ci) * 8 + lane] = i16::from(b as i8);
                    }
                }
            }
        }
        Form::Dot => {
            let packed = view_mut::<i8>(packed);
            let groups = g.cin_padded / 4;
            for (o, w) in weights.chunks_exact(taps).take(g.cout).enumerate() {
                let (cb, lane) = (o / 8, o % 8);
                let mut sum = 0i32;
                for (t, src) in w.chunks_exact(g.cin).enumerate() {
                    for (ci, &b) in src.iter().enumerate() {
                        sum += i32::from(b as i8);
                        let at = ((cb * kk + t) * groups + ci / 4) * 32 + lane * 4 + ci % 4;
                        packed[at] = b as i8;
                    }
                }
                // |z_in·Σw| ≤ 128·9·256·128 < 2³¹.
                corr[o] = z_in * sum;
            }
        }
    }
    true
}
