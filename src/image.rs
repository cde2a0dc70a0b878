//! The caller's frame, borrowed as is (no copies): gray, RGB or RGB565 pixels, with a row stride.

use crate::error::Error;
use crate::format::InputKind;

/// Largest width or height the engine accepts (of the original image). Bounds every size
/// computation and the planning work; far above any frame a microcontroller holds.
pub const MAX_DIMENSION: usize = 16384;

/// Pixel layout of an [`ImageView`]. Non-exhaustive: formats may be added.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum PixelFormat {
    /// One byte per pixel.
    Gray8,
    /// Three bytes per pixel, R, G, B.
    Rgb8,
    /// Two bytes per pixel, a little-endian 16-bit word `R5 G6 B5` (red in the top five bits):
    /// frame buffers and most display controllers. Read as RGB (NUMERICS.md §1's 5/6-bit
    /// expansion), for RGB models.
    Rgb565Le,
    /// Two bytes per pixel, the same word big-endian: the byte order in which camera sensors
    /// (OV7725, OV2640) send it, and so the order a DCMI's DMA stores it in. For RGB models.
    Rgb565Be,
}

impl PixelFormat {
    /// Bytes per pixel in the caller's buffer.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Gray8 => 1,
            PixelFormat::Rgb8 => 3,
            PixelFormat::Rgb565Le | PixelFormat::Rgb565Be => 2,
        }
    }

    /// Channels the engine reads from a pixel: 1 for gray, 3 (R, G, B) otherwise.
    pub fn channels(self) -> usize {
        match self {
            PixelFormat::Gray8 => 1,
            PixelFormat::Rgb8 | PixelFormat::Rgb565Le | PixelFormat::Rgb565Be => 3,
        }
    }

    /// Whether a model with this input kind reads this format.
    pub fn matches(self, input: InputKind) -> bool {
        self.channels() == input.channels()
    }
}

/// How a row's bytes hold each pixel's channels: the image pyramid and §13's statistics are
/// written once over this and instantiated per kind of format (not per format: each copy of the
/// pyramid's loop nest is about 2 KB of a firmware's flash).
pub(crate) trait Pixels: Copy {
    /// Channels of a pixel.
    fn channels(self) -> usize;

    /// Channel `ch` of pixel `x` of `row` as a u8 (NUMERICS.md §1), `None` past the row.
    fn get(self, row: &[u8], x: usize, ch: usize) -> Option<u8>;
}

/// Formats whose pixels are their channels' bytes ([`PixelFormat::Gray8`], [`PixelFormat::Rgb8`]).
#[derive(Clone, Copy)]
pub(crate) struct Bytes {
    pub channels: usize,
}

impl Pixels for Bytes {
    #[inline(always)]
    fn channels(self) -> usize {
        self.channels
    }

    #[inline(always)]
    fn get(self, row: &[u8], x: usize, ch: usize) -> Option<u8> {
        row.get(x * self.channels + ch).copied()
    }
}

/// [`PixelFormat::Rgb565Le`] and [`PixelFormat::Rgb565Be`].
#[derive(Clone, Copy)]
pub(crate) struct Rgb565 {
    pub big_endian: bool,
}

impl Rgb565 {
    /// The RGB565 reader of `format`, `None` for the byte formats.
    pub(crate) fn of(format: PixelFormat) -> Option<Rgb565> {
        match format {
            PixelFormat::Rgb565Le => Some(Rgb565 { big_endian: false }),
            PixelFormat::Rgb565Be => Some(Rgb565 { big_endian: true }),
            PixelFormat::Gray8 | PixelFormat::Rgb8 => None,
        }
    }
}

impl Pixels for Rgb565 {
    #[inline(always)]
    fn channels(self) -> usize {
        3
    }

    #[inline(always)]
    fn get(self, row: &[u8], x: usize, ch: usize) -> Option<u8> {
        let bytes = [*row.get(2 * x)?, *row.get(2 * x + 1)?];
        let word = match self.big_endian {
            true => u16::from_be_bytes(bytes),
            false => u16::from_le_bytes(bytes),
        };
        Some(crate::numerics::rgb565_channel(word, ch))
    }
}

/// A borrowed u8 image: row `y` starts at byte `y·stride_bytes`; pixel `x` of it at
/// `x·bytes_per_pixel` within the row. Bytes between rows (stride padding) are never read.
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    stride_bytes: usize,
    format: PixelFormat,
}

impl<'a> ImageView<'a> {
    /// A view of `data` as a `width × height` image with rows `stride_bytes` apart.
    ///
    /// # Errors
    /// [`Error::InvalidImageSize`] for a zero side or one above [`MAX_DIMENSION`];
    /// [`Error::InvalidStride`] if a row does not fit in the stride;
    /// [`Error::ImageBufferTooSmall`] if `data` is shorter than
    /// `(height − 1)·stride_bytes + width·bytes_per_pixel` (the last row needs no padding).
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        stride_bytes: usize,
        format: PixelFormat,
    ) -> Result<Self, Error> {
        if width == 0 || height == 0 || width > MAX_DIMENSION || height > MAX_DIMENSION {
            return Err(Error::InvalidImageSize { width, height });
        }
        let row_bytes = width * format.bytes_per_pixel();
        if stride_bytes < row_bytes {
            return Err(Error::InvalidStride {
                stride_bytes,
                row_bytes,
            });
        }
        let needed = (height - 1)
            .checked_mul(stride_bytes)
            .and_then(|v| v.checked_add(row_bytes))
            .ok_or(Error::SizeOverflow)?;
        if data.len() < needed {
            return Err(Error::ImageBufferTooSmall {
                needed,
                provided: data.len(),
            });
        }
        Ok(ImageView {
            data,
            width,
            height,
            stride_bytes,
            format,
        })
    }

    /// A view of a tightly packed image (`stride = width·bytes_per_pixel`).
    ///
    /// # Errors
    /// As [`ImageView::new`].
    pub fn packed(
        data: &'a [u8],
        width: usize,
        height: usize,
        format: PixelFormat,
    ) -> Result<Self, Error> {
        let stride = width
            .checked_mul(format.bytes_per_pixel())
            .ok_or(Error::SizeOverflow)?;
        Self::new(data, width, height, stride, format)
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Row stride in bytes.
    pub fn stride_bytes(&self) -> usize {
        self.stride_bytes
    }
    /// Pixel format.
    pub fn format(&self) -> PixelFormat {
        self.format
    }
    /// The borrowed bytes.
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// The bytes of pixel `(x, y)` ([`PixelFormat::bytes_per_pixel`]: 1, 3 or 2), `None`
    /// outside the image.
    #[inline]
    pub fn pixel(&self, x: usize, y: usize) -> Option<&'a [u8]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let bpp = self.format.bytes_per_pixel();
        let at = y * self.stride_bytes + x * bpp;
        self.data.get(at..at + bpp)
    }

    /// Row `y` without stride padding, `None` outside the image.
    #[inline]
    pub fn row(&self, y: usize) -> Option<&'a [u8]> {
        if y >= self.height {
            return None;
        }
        let at = y * self.stride_bytes;
        self.data
            .get(at..at + self.width * self.format.bytes_per_pixel())
    }
}
