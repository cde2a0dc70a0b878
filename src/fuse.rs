//! Up-sampling of every scale's features to the output grid and their fusion into int8
//! descriptors (NUMERICS.md §5, §7).

use crate::attention::weight_at;
use crate::conv::Frame;
use crate::error::Error;
use crate::format::{FusionRecord, Variant};
use crate::numerics::{
    bilinear_weights, clamp_i8, fuse_term, upsample_q4, Rescale, Tap, TapWalk, MAX_SCALES, Q15_ONE,
};
use crate::plan::Rect;
use crate::pyramid::{second_tap, tap};

/// Most feature channels [`fuse_tile`] handles (a valid model has at most 256).
const MAX_FUSE_CHANNELS: usize = 256;

/// One scale's kept features for a tile: the region `Q_k` of `F_k` and the level size.
#[derive(Debug, Clone, Copy)]
pub struct ScaleFeatures<'a> {
    /// Stored features (int8, `C` channels), laid out as `frame`.
    pub data: &'a [i8],
    /// The stored region of the level's map.
    pub frame: Frame,
    /// Level width.
    pub level_w: usize,
    /// Level height.
    pub level_h: usize,
}

/// One scale's two source rows for an output row: element offsets of their first stored
/// column, and the row weight `λy`.
#[derive(Clone, Copy, Default)]
struct Rows {
    top: usize,
    bottom: usize,
    ly: u32,
}

/// `acc[c] (+)= a · u_c` for one scale (NUMERICS.md §5, §7), `u_c = upsample_q4(Σ w·v) − 16·z_F`
/// over the four corners' channel rows; `first` starts the sum (no zeroing pass).
///
/// Why its own frame, and the cases: inlined into the per-pixel loop nest, the channel loop's
/// weights and pointers were spilled and reloaded per value. At a scale whose level is the output
/// size the taps are the identity (`w = [2²⁰, 0, 0, 0]`) and along a source row the bottom
/// weights are 0: one or two corners instead of four, the same integers.
#[inline(never)]
fn add_scale(acc: &mut [i32], first: bool, a: u16, corners: [&[i8]; 4], w: [i32; 4], z_q4: i32) {
    let [w00, w01, w10, w11] = w;
    // Element by element: an array `==` became a `memcmp` call on Cortex-M.
    if w00 == 1 << 20 && w01 == 0 && w10 == 0 && w11 == 0 {
        // upsample_q4(2²⁰·v) = 16·v exactly.
        each(acc, first, a, corners, |v, _, _, _| {
            16 * i32::from(v) - z_q4
        });
    } else {
        // `upsample_q4(V) − z_q4 = (V + 2¹⁵ − z_q4·2¹⁶) >> 16` exactly (the subtracted term is
        // a multiple of 2¹⁶, and |V| ≤ 2²⁷, |z_q4·2¹⁶| ≤ 2²⁷ cannot overflow): one constant
        // register for both, where two were one more than the loop's registers on Cortex-M.
        let round = (1 << 15) - (z_q4 << 16);
        debug_assert_eq!(upsample_q4(0).wrapping_sub(z_q4), round >> 16);
        if w10 == 0 && w11 == 0 {
            each(acc, first, a, corners, |v00, v01, _, _| {
                (w00 * i32::from(v00) + w01 * i32::from(v01) + round) >> 16
            });
        } else {
            each(acc, first, a, corners, |v00, v01, v10, v11| {
                // §5 samples `F − z_F`; with weights summing to 2²⁰ that is the sample of the
                // stored values minus `z_F·2²⁰`, which the `>> 16` turns into an exact
                // `− 16·z_F`: one multiply-accumulate per corner, no per-value offset.
                let sample = w00 * i32::from(v00)
                    + w01 * i32::from(v01)
                    + w10 * i32::from(v10)
                    + w11 * i32::from(v11);
                (sample + round) >> 16
            });
        }
    }
}

/// [`add_scale`]'s channel loop for one way of sampling `u`.
#[inline(always)]
fn each(
    acc: &mut [i32],
    first: bool,
    a: u16,
    [r00, r01, r10, r11]: [&[i8]; 4],
    u: impl Fn(i8, i8, i8, i8) -> i32,
) {
    let values = acc.iter_mut().zip(r00).zip(r01).zip(r10).zip(r11);
    // All terms are wrapping i32 (NUMERICS.md §5, §7): the same integers in any order.
    if first {
        for ((((t, &v00), &v01), &v10), &v11) in values {
            crate::keep_rolled();
            *t = fuse_term(0, a, u(v00, v01, v10, v11));
        }
    } else {
        for ((((t, &v00), &v01), &v10), &v11) in values {
            crate::keep_rolled();
            *t = fuse_term(*t, a, u(v00, v01, v10, v11));
        }
    }
}

/// `D = clamp(rq(acc, M_D, n_D), −128, 127)` of a pixel's sums into `d`.
#[inline(never)]
fn requantize_into(d: &mut [i8], acc: &[i32], rescale: &Rescale) {
    match rescale.short() {
        Some(short) => {
            for (o, &t) in d.iter_mut().zip(acc) {
                crate::keep_rolled();
                *o = clamp_i8(short.apply(t), -128);
            }
        }
        None => {
            for (o, &t) in d.iter_mut().zip(acc) {
                *o = clamp_i8(rescale.apply(t), -128);
            }
        }
    }
}

/// Fuses the tile `tile` of a `width × height` output (NUMERICS.md §7) into `out`
/// (row-major over the tile, `descriptor channels` per pixel):
/// `acc = Σ_k a_k · u_k` with `u_k = (V_k + 2¹⁵) >> 16` the Q4 up-sampled `F_k − z_F` and `a_k`
/// the Q15 attention (`a = 32768` for single and concat, whose concat puts scale `k` in
/// channels `k·C..(k+1)·C`), then `D = clamp(rq(acc, M_D, n_D), −128, 127)`.
///
/// `attention` holds K Q15 weights per tile pixel as written by
/// [`crate::attention::softmax_tile`] (ignored unless `variant` is attention).
///
/// # Errors
/// [`Error::KernelShape`] if a scale's frame lacks a tap the tile needs or a buffer is short.
#[allow(clippy::too_many_arguments)]
pub fn fuse_tile(
    variant: Variant,
    scales: &[ScaleFeatures<'_>],
    channels: usize,
    fusion: &FusionRecord,
    attention: &[i8],
    width: usize,
    height: usize,
    tile: &Rect,
    out: &mut [i8],
) -> Result<(), Error> {
    let k_count = scales.len();
    let dc = match variant {
        Variant::Concat => channels * k_count,
        _ => channels,
    };
    if k_count == 0
        || k_count > MAX_SCALES
        || tile.x.end > width
        || tile.y.end > height
        || tile.area() * dc > out.len()
        || (variant == Variant::Attention && tile.area() * 2 * k_count > attention.len())
        || scales
            .iter()
            .any(|s| s.frame.channels != channels || s.frame.len().is_none_or(|n| n > s.data.len()))
    {
        return Err(Error::KernelShape);
    }
    // Every tap the tile reads must be stored (checked once at the tile's corners: taps are
    // monotone in the output index).
    for s in scales {
        let fr = s.frame.rect();
        for (x, y) in [
            (tile.x.start, tile.y.start),
            (tile.x.end.saturating_sub(1), tile.y.end.saturating_sub(1)),
        ] {
            let tx = tap(x, s.level_w, width);
            let ty = tap(y, s.level_h, height);
            let inside = |v: usize, iv: &crate::plan::Interval| v >= iv.start && v < iv.end;
            if tile.area() != 0
                && !(inside(tx.i0, &fr.x)
                    && inside(tx.i1, &fr.x)
                    && inside(ty.i0, &fr.y)
                    && inside(ty.i1, &fr.y))
            {
                return Err(Error::KernelShape);
            }
        }
    }
    let z_q4 = 16 * i32::from(fusion.feature_zero);
    let rescale = Rescale::new(fusion.multiplier, fusion.shift);
    let mut acc_buf = [0i32; MAX_FUSE_CHANNELS];
    let acc = acc_buf.get_mut(..channels).ok_or(Error::KernelShape)?;
    let mut rows = [Rows::default(); MAX_SCALES];
    let mut walks: [Option<TapWalk>; MAX_SCALES] = Default::default();
    let mut pixel = 0;
    for y in tile.y.start..tile.y.end {
        for (k, s) in scales.iter().enumerate() {
            let ty = tap(y, s.level_h, height);
            let f = &s.frame;
            rows[k] = Rows {
                top: f.index(f.x0, ty.i0),
                bottom: f.index(f.x0, ty.i1),
                ly: ty.lambda10,
            };
            walks[k] = Some(TapWalk::new(tile.x.start, s.level_w, width));
        }
        for _ in tile.x.start..tile.x.end {
            let d = out
                .get_mut(pixel * dc..(pixel + 1) * dc)
                .ok_or(Error::KernelShape)?;
            for (k, s) in scales.iter().enumerate() {
                let tx = walks[k].as_mut().and_then(Iterator::next).map_or(
                    Tap {
                        i0: 0,
                        i1: 0,
                        lambda10: 0,
                    },
                    second_tap,
                );
                let (r, c) = (&rows[k], channels);
                let (x0, x1) = ((tx.i0 - s.frame.x0) * c, (tx.i1 - s.frame.x0) * c);
                let corner = |i: usize| s.data.get(i..i + c).ok_or(Error::KernelShape);
                let corners = [
                    corner(r.top + x0)?,
                    corner(r.top + x1)?,
                    corner(r.bottom + x0)?,
                    corner(r.bottom + x1)?,
                ];
                let weights = bilinear_weights(tx.lambda10, r.ly);
                match variant {
                    Variant::Attention => {
                        let a = weight_at(attention, pixel * k_count + k);
                        add_scale(acc, k == 0, a, corners, weights, z_q4);
                    }
                    Variant::Single | Variant::Concat => {
                        add_scale(acc, true, Q15_ONE as u16, corners, weights, z_q4);
                        requantize_into(&mut d[k * c..(k + 1) * c], acc, &rescale);
                    }
                }
            }
            if variant == Variant::Attention {
                requantize_into(d, acc, &rescale);
            }
            pixel += 1;
        }
    }
    Ok(())
}
