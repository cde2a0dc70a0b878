//! The image pyramid (NUMERICS.md §2, §3): the int8 input of the feature net at each scale,
//! resampled from the caller's u8 image on demand, region by region (no full level is stored).

use crate::error::Error;
use crate::image::ImageView;
use crate::map::Frame;
use crate::numerics::{bilinear_q20, input_pixel, pyramid_pixel, resample_tap, Tap};

/// Second tap index actually read: with weight 0 the second tap is not read (§3), so a region
/// never depends on a pixel beyond the one it lands on.
#[inline]
pub(crate) fn tap(d: usize, n_in: usize, n_out: usize) -> Tap {
    second_tap(resample_tap(d, n_in, n_out).unwrap_or(Tap {
        i0: 0,
        i1: 0,
        lambda10: 0,
    }))
}

/// [`tap`]'s rule on a tap from [`resample_tap`] or a [`crate::numerics::TapWalk`].
#[inline]
pub(crate) fn second_tap(mut t: Tap) -> Tap {
    if t.lambda10 == 0 {
        t.i1 = t.i0;
    }
    t
}

/// Fills `out` (laid out as `frame`, one channel per image channel) with the int8 pyramid level
/// of size `level_w × level_h` on `frame`'s rectangle: `q = ((V + 2¹⁹) >> 20) − 128` of the
/// Q20 bilinear sample `V` of the u8 pixels (§3); at factor 1, `q = p − 128` (§1).
///
/// # Errors
/// [`Error::KernelShape`] if the frame's channels differ from the image's, the frame is outside
/// the level or `out` is shorter than the frame.
pub fn pyramid_region(
    image: &ImageView<'_>,
    level_w: usize,
    level_h: usize,
    frame: &Frame,
    out: &mut [i8],
) -> Result<(), Error> {
    let c = image.format().bytes_per_pixel();
    let r = frame.rect();
    if frame.channels != c
        || r.x.end > level_w
        || r.y.end > level_h
        || frame.len().is_none_or(|n| n > out.len())
    {
        return Err(Error::KernelShape);
    }
    let (w, h) = (image.width(), image.height());
    let identity = level_w == w && level_h == h;
    let mut at = 0;
    for dy in r.y.start..r.y.end {
        let ty = tap(dy, h, level_h);
        let (Some(row0), Some(row1)) = (image.row(ty.i0), image.row(ty.i1)) else {
            return Err(Error::KernelShape);
        };
        if identity {
            let src = &row0[r.x.start * c..r.x.end * c];
            for (o, &p) in out[at..at + src.len()].iter_mut().zip(src) {
                *o = input_pixel(p);
            }
            at += src.len();
            continue;
        }
        for dx in r.x.start..r.x.end {
            let tx = tap(dx, w, level_w);
            let (a, b) = (tx.i0 * c, tx.i1 * c);
            for ch in 0..c {
                let v = bilinear_q20(
                    row0[a + ch].into(),
                    row0[b + ch].into(),
                    row1[a + ch].into(),
                    row1[b + ch].into(),
                    tx.lambda10,
                    ty.lambda10,
                );
                out[at] = pyramid_pixel(v);
                at += 1;
            }
        }
    }
    Ok(())
}
