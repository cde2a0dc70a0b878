//! The NEON kernels' forms of a layer, made once per model by [`crate::prepare`] or per call
//! on the stack: for [`super::Neon`] the weights widened to i16 in `[co/8][tap][ci][co%8]`;
//! for [`super::Sdot`] the weights in `[co/8][tap][ci/4][co%8][ci%4]` (i8, zero past C_in)
//! after one row of per-channel corrections `z_in·Σw` (i32).

use crate::format::{Layer, LayerKind};

use super::{BLOCK, COUT_MAX, PACK_MAX, STRIP_MAX};

/// Which of the two kernels a form is for.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Form {
    /// `smlal` on i16 (NEON, every AArch64 CPU).
    Widened,
    /// `sdot` on i8 (the dotprod extension).
    Dot,
}

/// Channel and tap counts of a layer, `None` outside the budgets.
pub(super) struct Shape {
    pub(super) k: usize,
    pub(super) cin: usize,
    pub(super) cout: usize,
    /// `C_in` rounded up to whole groups of 4 (the `sdot` form; the i16 form uses `cin`).
    pub(super) cin4: usize,
    /// `C_out` rounded up to whole groups of 8.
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
        let cin4 = cin.div_ceil(4) * 4;
        let cout8 = cout.div_ceil(8) * 8;
        let ok = cin > 0
            && cout > 0
            && cout <= COUT_MAX
            && k * k * cin4 * cout8 <= PACK_MAX
            && k * (BLOCK + k - 1) * cin4 <= STRIP_MAX;
        ok.then_some(Shape {
            k,
            cin,
            cout,
            cin4,
            cout8,
        })
    }
    /// Packed weights (i16 for [`Form::Widened`], i8 for [`Form::Dot`]).
    pub(super) fn packed_len(&self, form: Form) -> usize {
        let cin = if form == Form::Dot {
            self.cin4
        } else {
            self.cin
        };
        self.k * self.k * cin * self.cout8
    }
    /// Words of the correction row ([`Form::Dot`] only).
    pub(super) fn correction_words(&self, form: Form) -> usize {
        if form == Form::Dot {
            self.cout8 / 2
        } else {
            0
        }
    }
}

/// Largest prepared form, the stack buffer of an unprepared call.
pub(super) const WORDS_MAX: usize = COUT_MAX / 2 + PACK_MAX / 4;

/// Words of [`prepare`]d form per layer, `None` when the layer is outside the budgets (it then
/// runs the portable kernel and needs no preparation).
pub(crate) fn prepared_words(layer: &Layer<'_>, form: Form) -> Option<usize> {
    let g = Shape::of(layer)?;
    let per_word = if form == Form::Dot { 8 } else { 4 };
    Some(g.correction_words(form) + g.packed_len(form).div_ceil(per_word))
}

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

pub(super) fn as_i8(w: &[i64]) -> &[i8] {
    // SAFETY: as `as_i32`.
    unsafe { core::slice::from_raw_parts(w.as_ptr().cast::<i8>(), w.len() * 8) }
}

fn as_i8_mut(w: &mut [i64]) -> &mut [i8] {
    // SAFETY: as `as_i32_mut`.
    unsafe { core::slice::from_raw_parts_mut(w.as_mut_ptr().cast::<i8>(), w.len() * 8) }
}

/// Writes the layer's `form` into `words` (exactly [`prepared_words`] long). Returns `false`,
/// writing nothing meaningful, for a layer outside the budgets.
pub(crate) fn prepare(layer: &Layer<'_>, form: Form, words: &mut [i64]) -> bool {
    let (Some(g), Some(n_words)) = (Shape::of(layer), prepared_words(layer, form)) else {
        return false;
    };
    if words.len() != n_words {
        return false;
    }
    words.fill(0);
    let kk = g.k * g.k;
    let taps = kk * g.cin;
    let weights = layer.weight_bytes();
    let z_in = i32::from(layer.record.input_zero);
    let (corr, packed) = words.split_at_mut(g.correction_words(form));
    let corr = as_i32_mut(corr);
    match form {
        Form::Widened => {
            let packed = as_i16_mut(packed);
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
            let packed = as_i8_mut(packed);
            let groups = g.cin4 / 4;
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
