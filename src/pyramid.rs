//! The image pyramid (NUMERICS.md §2, §3): the int8 input of the feature net at each scale,
//! resampled from the caller's u8 image on demand, region by region (no full level is stored),
//! with the model's input normalisation (§13) applied as the pixels are read.

use crate::error::Error;
use crate::format::{InputNorm, Model};
use crate::image::{Bytes, ImageView, Pixels, Rgb565};
use crate::map::Frame;
use crate::numerics::{
    bilinear_q20, input_norm_table, input_pixel, pyramid_pixel, resample_tap, ChannelSums, Tap,
};

/// NUMERICS.md §13 (`"image"`) for one picture: a table per channel from that channel's sums
/// over the whole picture, which maps each u8 pixel to the value the model reads. 768 bytes:
/// a run keeps it on the stack, so the picture is measured once per call and never copied.
#[derive(Debug, Clone)]
pub struct InputTables {
    tables: [[u8; 256]; 3],
}

impl InputTables {
    /// One pass over `image`: each channel's sums, then its table.
    pub fn measure(image: &ImageView<'_>) -> Self {
        let rows = (0..image.height()).filter_map(|y| image.row(y));
        match Rgb565::of(image.format()) {
            None => Self::from_rows(image.format().channels(), rows),
            Some(pixels) => Self::from_pixels(pixels, image.width(), rows),
        }
    }

    /// [`InputTables::measure`] over pixel rows of `channels` interleaved channels (1 or 3; a
    /// partial last pixel of a row is not read).
    pub fn from_rows<'a>(channels: usize, rows: impl Iterator<Item = &'a [u8]>) -> Self {
        let mut sums = [ChannelSums::default(); 3];
        for row in rows {
            for px in row.chunks_exact(channels.clamp(1, 3)) {
                for (s, &p) in sums.iter_mut().zip(px) {
                    s.add(p);
                }
            }
        }
        InputTables {
            tables: sums.map(|s| input_norm_table(&s)),
        }
    }

    /// [`InputTables::measure`] over rows of `width` pixels of `pixels`' format.
    fn from_pixels<'a>(
        pixels: impl Pixels,
        width: usize,
        rows: impl Iterator<Item = &'a [u8]>,
    ) -> Self {
        let mut sums = [ChannelSums::default(); 3];
        for row in rows {
            for x in 0..width {
                for (ch, s) in sums.iter_mut().enumerate().take(pixels.channels()) {
                    if let Some(p) = pixels.get(row, x, ch) {
                        s.add(p);
                    }
                }
            }
        }
        InputTables {
            tables: sums.map(|s| input_norm_table(&s)),
        }
    }

    /// The tables `model` asks for on `image`: `None` for a model without §13.
    pub fn for_model(model: &Model<'_>, image: &ImageView<'_>) -> Option<Self> {
        match model.input_norm() {
            InputNorm::None => None,
            InputNorm::Image => Some(Self::measure(image)),
        }
    }

    /// Pixel value `p` of channel `channel` (0 for gray; R, G, B) as the model reads it.
    #[inline]
    pub fn map(&self, channel: usize, p: u8) -> u8 {
        self.tables[channel % 3][usize::from(p)]
    }
}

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
/// Q20 bilinear sample `V` of the u8 pixels (§3); at factor 1, `q = p − 128` (§1). With
/// `tables`, every pixel is read through them first (§13).
///
/// # Errors
/// [`Error::KernelShape`] if the frame's channels differ from the image's, the frame is outside
/// the level or `out` is shorter than the frame.
pub fn pyramid_region(
    image: &ImageView<'_>,
    tables: Option<&InputTables>,
    level_w: usize,
    level_h: usize,
    frame: &Frame,
    out: &mut [i8],
) -> Result<(), Error> {
    // One loop nest, instantiated per source for the byte formats (a model without §13 reads
    // the values as they are, with no table lookup in its inner loop) and once for RGB565
    // (its per-value decoding outweighs the lookup).
    match Rgb565::of(image.format()) {
        None => {
            let pixels = Bytes {
                channels: image.format().channels(),
            };
            match tables {
                None => region_through(
                    pixels,
                    image,
                    None,
                    |_, p| p,
                    (level_w, level_h),
                    frame,
                    out,
                ),
                Some(t) => region_through(
                    pixels,
                    image,
                    Some(t),
                    |ch, p| t.map(ch, p),
                    (level_w, level_h),
                    frame,
                    out,
                ),
            }
        }
        Some(pixels) => {
            let read = |ch, p| tables.map_or(p, |t| t.map(ch, p));
            region_through(pixels, image, tables, read, (level_w, level_h), frame, out)
        }
    }
}

#[inline(always)]
fn region_through(
    pixels: impl Pixels,
    image: &ImageView<'_>,
    tables: Option<&InputTables>,
    read: impl Fn(usize, u8) -> u8,
    (level_w, level_h): (usize, usize),
    frame: &Frame,
    out: &mut [i8],
) -> Result<(), Error> {
    let c = pixels.channels();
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
    // The channels' bytes of a pixel are its values: the identity rows copy them as slices.
    let bytes = image.format().bytes_per_pixel() == c;
    let pixel = |row: &[u8], x: usize, ch: usize| pixels.get(row, x, ch).ok_or(Error::KernelShape);
    let mut at = 0;
    for dy in r.y.start..r.y.end {
        let ty = tap(dy, h, level_h);
        let (Some(row0), Some(row1)) = (image.row(ty.i0), image.row(ty.i1)) else {
            return Err(Error::KernelShape);
        };
        if identity && bytes {
            let src = &row0[r.x.start * c..r.x.end * c];
            let dst = &mut out[at..at + src.len()];
            if tables.is_none() {
                for (o, &p) in dst.iter_mut().zip(src) {
                    *o = input_pixel(p);
                }
            } else {
                for (o, px) in dst.chunks_exact_mut(c).zip(src.chunks_exact(c)) {
                    for (ch, (o, &p)) in o.iter_mut().zip(px).enumerate() {
                        *o = input_pixel(read(ch, p));
                    }
                }
            }
            at += src.len();
            continue;
        }
        if identity {
            for x in r.x.start..r.x.end {
                for ch in 0..c {
                    out[at] = input_pixel(read(ch, pixel(row0, x, ch)?));
                    at += 1;
                }
            }
            continue;
        }
        for dx in r.x.start..r.x.end {
            let tx = tap(dx, w, level_w);
            for ch in 0..c {
                let v = bilinear_q20(
                    read(ch, pixel(row0, tx.i0, ch)?).into(),
                    read(ch, pixel(row0, tx.i1, ch)?).into(),
                    read(ch, pixel(row1, tx.i0, ch)?).into(),
                    read(ch, pixel(row1, tx.i1, ch)?).into(),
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
