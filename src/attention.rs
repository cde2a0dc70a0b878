//! The fixed-point softmax over scales of the attention head's logits (NUMERICS.md §6, §11).

use crate::error::Error;
use crate::map::{Frame, Interval, MapMut, MapRef, Rect};
use crate::numerics::{softmax_q15, MAX_SCALES};
use crate::ops::upsample_region_with;

/// For every pixel of `tile` of the `width × height` output, the Q15 softmax (NUMERICS.md §6)
/// over the K logits of the head's output map `logits` (int8, scale `s_L`; the softmax and the
/// upsampling read differences of logits only, so their zero point does not enter), upsampled to the output first when that map is smaller (§11's upsample rule; at the same
/// size it reads the logits as they are). Stores the K weights of each pixel, row-major over
/// the tile, as little-endian u16 bit patterns (2 bytes each) in `out`.
///
/// # Errors
/// [`Error::KernelShape`] if K exceeds 4, a tap lies outside the logits frame or a buffer is
/// too short.
pub fn softmax_tile(
    logits: &MapRef<'_>,
    tile: &Rect,
    width: usize,
    height: usize,
    table: &[u32; 256],
    out: &mut [i8],
) -> Result<(), Error> {
    let k = logits.frame.channels;
    if k > MAX_SCALES
        || tile.area() * 2 * k > out.len()
        || tile.x.end > width
        || tile.y.end > height
    {
        return Err(Error::KernelShape);
    }
    // One upsampling pass per run of up to 64 pixels of a row, the same rule as the upsample
    // op (per pixel, its set-up was about 500 instructions on Cortex-M).
    const RUN: usize = 64;
    let mut run = [0i8; RUN * MAX_SCALES];
    // The run's vertically blended source columns (`upsample_region_with`): taps stepped along
    // the row, where each pixel's own tap (a division each) and four corners were a third of
    // the softmax's time on the host (MCU model, 320×240: 3.0–3.2 → 1.8–2.1 ms).
    let mut columns = [0i32; (RUN + 1) * MAX_SCALES];
    let mut weights = [0u16; MAX_SCALES];
    let mut at = 0;
    for y in tile.y.start..tile.y.end {
        let mut x = tile.x.start;
        while x < tile.x.end {
            let n = RUN.min(tile.x.end - x);
            let pixels = Rect {
                x: Interval {
                    start: x,
                    end: x + n,
                },
                y: Interval {
                    start: y,
                    end: y + 1,
                },
            };
            let mut map = MapMut {
                data: &mut run[..n * k],
                frame: Frame::of(&pixels, k),
                width,
                height,
            };
            upsample_region_with(logits, &mut map, &pixels, &mut columns[..(n + 1) * k])?;
            for px in run[..n * k].chunks_exact(k.max(1)) {
                softmax_q15(px, table, &mut weights[..k]);
                for &a in &weights[..k] {
                    let [lo, hi] = a.to_le_bytes();
                    out[at] = lo as i8;
                    out[at + 1] = hi as i8;
                    at += 2;
                }
            }
            x += n;
        }
    }
    Ok(())
}

/// Reads Q15 weight `i` from a buffer written by [`softmax_tile`].
#[inline]
pub(crate) fn weight_at(buf: &[i8], i: usize) -> u16 {
    match buf.get(2 * i..2 * i + 2) {
        Some(&[lo, hi]) => u16::from_le_bytes([lo as u8, hi as u8]),
        _ => 0,
    }
}
