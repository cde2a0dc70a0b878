//! Up-sampling of every scale's features to the output grid and their fusion into int8
//! descriptors (NUMERICS.md §5, §7).

use crate::attention::weight_at;
use crate::conv::Frame;
use crate::error::Error;
use crate::format::{FusionRecord, Variant};
use crate::numerics::{
    bilinear_weights, clamp_i8, fuse_term, upsample_q4, Rescale, MAX_SCALES, Q15_ONE,
};
use crate::plan::Rect;
use crate::pyramid::tap;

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

/// Element offsets of the four bilinear corners of one output pixel in one scale's frame, and
/// their Q20 weights ([`bilinear_weights`]).
#[derive(Clone, Copy, Default)]
struct Corners {
    i00: usize,
    i01: usize,
    i10: usize,
    i11: usize,
    w: [i32; 4],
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
    let z_f = i32::from(fusion.feature_zero);
    let rescale = Rescale::new(fusion.multiplier, fusion.shift);
    let mut corners = [Corners::default(); MAX_SCALES];
    let mut a = [Q15_ONE as u16; MAX_SCALES];
    let mut pixel = 0;
    let mut acc_buf = [0i32; MAX_FUSE_CHANNELS];
    for y in tile.y.start..tile.y.end {
        for x in tile.x.start..tile.x.end {
            for (k, s) in scales.iter().enumerate() {
                let tx = tap(x, s.level_w, width);
                let ty = tap(y, s.level_h, height);
                let f = &s.frame;
                corners[k] = Corners {
                    i00: f.index(tx.i0, ty.i0),
                    i01: f.index(tx.i1, ty.i0),
                    i10: f.index(tx.i0, ty.i1),
                    i11: f.index(tx.i1, ty.i1),
                    w: bilinear_weights(tx.lambda10, ty.lambda10),
                };
                if variant == Variant::Attention {
                    a[k] = weight_at(attention, pixel * k_count + k);
                }
            }
            let d = &mut out[pixel * dc..(pixel + 1) * dc];
            let rq = |acc: i32| clamp_i8(rescale.apply(acc), -128);
            // Channels innermost over contiguous slices of the four corners, so the loop
            // vectorises; all terms are wrapping i32 (NUMERICS.md §5, §7), the same integers
            // in any order.
            let acc = acc_buf.get_mut(..channels).ok_or(Error::KernelShape)?;
            for k in 0..k_count {
                let (s, q) = (&scales[k], &corners[k]);
                let row = |i: usize| &s.data[i..i + channels];
                let (r00, r01, r10, r11) = (row(q.i00), row(q.i01), row(q.i10), row(q.i11));
                let ak = match variant {
                    Variant::Attention => a[k],
                    Variant::Single | Variant::Concat => Q15_ONE as u16,
                };
                let terms = acc
                    .iter_mut()
                    .zip(r00)
                    .zip(r01)
                    .zip(r10)
                    .zip(r11)
                    .map(|((((t, &v00), &v01), &v10), &v11)| (t, v00, v01, v10, v11));
                // §5 samples `F − z_F`; with weights summing to 2²⁰ that is the sample of the
                // stored values minus `z_F·2²⁰`, which `upsample_q4`'s `>> 16` turns into an
                // exact `− 16·z_F`: one multiply-accumulate per corner, no per-value offset.
                let [w00, w01, w10, w11] = q.w;
                let z_q4 = 16 * z_f;
                for (t, v00, v01, v10, v11) in terms {
                    let v = |w: i32, x: i8| w.wrapping_mul(i32::from(x));
                    let sample = v(w00, v00)
                        .wrapping_add(v(w01, v01))
                        .wrapping_add(v(w10, v10))
                        .wrapping_add(v(w11, v11));
                    let up = upsample_q4(sample).wrapping_sub(z_q4);
                    // The first scale starts the sum (no zeroing pass over the buffer).
                    let start = if variant == Variant::Attention && k > 0 {
                        *t
                    } else {
                        0
                    };
                    *t = fuse_term(start, ak, up);
                }
                if variant != Variant::Attention {
                    for (o, &t) in d[k * channels..(k + 1) * channels]
                        .iter_mut()
                        .zip(acc.iter())
                    {
                        *o = rq(t);
                    }
                }
            }
            if variant == Variant::Attention {
                for (o, &t) in d.iter_mut().zip(acc.iter()) {
                    *o = rq(t);
                }
            }
            pixel += 1;
        }
    }
    Ok(())
}
