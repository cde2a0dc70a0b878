//! Depthwise 3×3 conv (NUMERICS.md §11), every kernel's: `acc[c] = bias[c] + Σ_t w[c][t]·(x[c] −
//! z_in)` over the taps inside the input map, then §8's requantization, residual and clamp.
//!
//! Why channel-outer: a depthwise output reads 9 inputs of its own channel and nothing else, so
//! the loop walks one channel along one output row at a time. Its 9 weights and its
//! requantization constants stay in registers, each row tap keeps a sliding window of three
//! inputs, and an output costs 3 loads (stride 1; 6 at stride 2), 9 multiply-accumulates and
//! the output stage. The previous loop (taps outermost, one i32 accumulator per channel in
//! memory) spent a load, a store and a widening per multiply-accumulate.
//!
//! Borders: a tap row outside the map gets zero weights and reads the centre row (always inside:
//! the output map is `⌈input / stride⌉`), a tap column outside it reads the value `z_in`, so
//! both contribute exactly 0, as §11's "taps inside the map" requires.

use super::pairs::{Channel, Out};
use super::{ConvDims, Frame, Params};

use crate::error::Error;
use crate::format::Layer;
use crate::plan::Rect;

/// Most channels a depthwise layer may have: the blob's channel bound.
const MAX: usize = crate::format::MAX_CHANNELS as usize;

/// The depthwise conv of `layer` over `region` of the output map; the caller has checked the
/// shapes ([`super::check_shapes`]), this checks the slices it cuts.
pub(super) fn depthwise(
    layer: &Layer<'_>,
    dims: &ConvDims,
    input: &[i8],
    in_frame: &Frame,
    output: &mut [i8],
    out_frame: &Frame,
    region: &Rect,
) -> Result<(), Error> {
    let rec = &layer.record;
    let c = usize::from(rec.out_channels);
    if c > MAX || usize::from(rec.in_channels) != c || region.area() == 0 {
        return if c > MAX || usize::from(rec.in_channels) != c {
            Err(Error::KernelShape)
        } else {
            Ok(())
        };
    }
    let weights = layer.weight_bytes();
    let params = Params::of(layer);
    let out = Out::of(layer);
    let z_in = i32::from(rec.input_zero);
    let stride = dims.stride;
    let (x0, x1) = (region.x.start, region.x.end);
    let n_out = x1 - x0;
    // Input columns the row reads: `stride·x − 1 ..= stride·(x1 − 1) + 1`, clipped to the map.
    let first = (stride * x0).checked_sub(1);
    let lo = first.unwrap_or(0);
    let hi = (stride * (x1 - 1) + 2).min(dims.in_w);
    for y in region.y.start..region.y.end {
        let centre = stride * y;
        let mut rows: [&[i8]; 3] = [&[]; 3];
        let mut inside = [false; 3];
        for ky in 0..3 {
            let iy = (centre + ky).checked_sub(1).filter(|&iy| iy < dims.in_h);
            inside[ky] = iy.is_some();
            let iy = iy.unwrap_or(centre);
            let at = in_frame.index(lo, iy);
            rows[ky] = input
                .get(at..at + (hi - lo) * c)
                .ok_or(Error::KernelShape)?;
        }
        let at = out_frame.index(x0, y);
        let out_row = output
            .get_mut(at..at + n_out * c)
            .ok_or(Error::KernelShape)?;
        for o in 0..c {
            let mut w = [0i32; 9];
            for (t, w) in w.iter_mut().enumerate() {
                // Weights are `[c][ky][kx]`: tap `t` of channel `o` is byte `9·o + t`.
                if inside[t / 3] {
                    *w = i32::from(weights.get(9 * o + t).copied().unwrap_or(0) as i8);
                }
            }
            let ch = Channel::new(params.bias(o), params.multiplier(o), params.shift(o));
            let taps = Taps {
                rows: &rows,
                c,
                o,
                z_in,
                left_pad: first.is_none(),
            };
            let dst = out_row
                .get_mut(o..)
                .unwrap_or(&mut [])
                .iter_mut()
                .step_by(c);
            match stride {
                1 => taps.run::<1>(&w, &ch, &out, dst),
                _ => taps.run::<2>(&w, &ch, &out, dst),
            }
        }
    }
    Ok(())
}

/// One channel of one output row's three input rows.
struct Taps<'r, 'i> {
    rows: &'r [&'i [i8]; 3],
    c: usize,
    o: usize,
    z_in: i32,
    /// Whether the first output's left tap column is outside the map.
    left_pad: bool,
}

impl Taps<'_, '_> {
    /// Every output of `dst` (channel `o`, consecutive pixels) at stride `S`.
    #[inline(always)]
    fn run<'d, const S: usize>(
        &self,
        w: &[i32; 9],
        ch: &Channel,
        out: &Out,
        dst: impl Iterator<Item = &'d mut i8>,
    ) {
        let z = self.z_in;
        let (c, o) = (self.c, self.o);
        // Σ w·(x − z) as Σ w·x − z·Σw: the offset leaves the per-output loop. Taps outside the
        // map read x = z (so contribute w·z − w·z = 0) and rows outside have zero weights.
        let correction = z.wrapping_mul(w.iter().sum::<i32>());
        let column = |k: usize| {
            self.rows[k]
                .get(o..)
                .unwrap_or(&[])
                .iter()
                .step_by(c)
                .map(|&v| i32::from(v))
        };
        let mut cols = [column(0), column(1), column(2)];
        // Past the map's right edge a tap reads x = z_in.
        let mut next = |k: usize| cols[k].next().unwrap_or(z);
        let mut left = [z; 3];
        if !self.left_pad {
            left = [next(0), next(1), next(2)];
        }
        let mut mid = [0i32; 3];
        if S == 1 {
            mid = [next(0), next(1), next(2)];
        }
        for d in dst {
            if S == 2 {
                mid = [next(0), next(1), next(2)];
            }
            let right = [next(0), next(1), next(2)];
            let mut acc = correction.wrapping_neg();
            for k in 0..3 {
                acc = acc.wrapping_add(
                    w[3 * k] * left[k] + w[3 * k + 1] * mid[k] + w[3 * k + 2] * right[k],
                );
            }
            out.store_to(ch, acc, d);
            if S == 1 {
                left = mid;
                mid = right;
            } else {
                left = right;
            }
        }
    }
}
