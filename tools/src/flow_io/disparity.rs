//! Disparity maps, PFM files and disparity PNGs (see the parent module for the formats).

use std::path::Path;

use image::{DynamicImage, ImageBuffer, Luma};

use super::{
    check_dimensions, decode_png, encode_png, invalid, read_file, with_path, write_file, Flow,
    FlowFileError, KITTI_DISPARITY_SCALE,
};

/// A disparity map of a rectified stereo pair: pixel `(x, y)` of the left image corresponds to
/// `(x − d, y)` in the right image.
#[derive(Clone, Debug, PartialEq)]
pub struct Disparity {
    width: usize,
    height: usize,
    values: Vec<Option<f32>>,
}

impl Disparity {
    /// A disparity map from row-major values.
    ///
    /// # Errors
    /// [`FlowFileError::Invalid`] if `values.len() != width·height` or a valid value is not
    /// finite.
    pub fn from_values(
        width: usize,
        height: usize,
        values: Vec<Option<f32>>,
    ) -> Result<Self, FlowFileError> {
        if values.len() != width * height {
            return Err(invalid(format!(
                "{} disparities for a {width}×{height} map",
                values.len()
            )));
        }
        if values.iter().flatten().any(|d| !d.is_finite()) {
            return Err(invalid("a valid disparity is not finite"));
        }
        Ok(Disparity {
            width,
            height,
            values,
        })
    }

    /// A disparity map from a 1-channel PFM; non-finite values (Middlebury writes `inf`) are
    /// invalid.
    ///
    /// # Errors
    /// [`FlowFileError::Invalid`] if the PFM does not have 1 channel.
    pub fn from_pfm(pfm: &Pfm) -> Result<Self, FlowFileError> {
        if pfm.channels != 1 {
            return Err(invalid(format!(
                "a disparity PFM needs 1 channel (Pf), this one has {}",
                pfm.channels
            )));
        }
        let values = pfm
            .data
            .iter()
            .map(|&d| d.is_finite().then_some(d))
            .collect();
        Ok(Disparity {
            width: pfm.width,
            height: pfm.height,
            values,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// All values, row-major.
    pub fn values(&self) -> &[Option<f32>] {
        &self.values
    }

    /// The equivalent flow from left to right: `(−d, 0)`.
    pub fn to_flow(&self) -> Flow {
        Flow {
            width: self.width,
            height: self.height,
            vectors: self.values.iter().map(|d| d.map(|d| [-d, 0.0])).collect(),
        }
    }

    /// A 1-channel PFM of this map, invalid values as `+inf` (Middlebury's convention).
    pub fn to_pfm(&self) -> Pfm {
        Pfm {
            width: self.width,
            height: self.height,
            channels: 1,
            data: self
                .values
                .iter()
                .map(|d| d.unwrap_or(f32::INFINITY))
                .collect(),
        }
    }
}
// ---------------------------------------------------------------------------------------------
// PFM

/// A Portable Float Map in memory: rows top-down (as images usually are), channels interleaved.
#[derive(Clone, Debug, PartialEq)]
pub struct Pfm {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// 1 (`Pf`) or 3 (`PF`).
    pub channels: usize,
    /// `height · width · channels` values, row 0 = top row.
    pub data: Vec<f32>,
}

/// Splits the next whitespace-separated ASCII token off `bytes[*pos..]`.
fn next_token<'a>(bytes: &'a [u8], pos: &mut usize) -> Option<&'a str> {
    while *pos < bytes.len() && bytes[*pos].is_ascii_whitespace() {
        *pos += 1;
    }
    let start = *pos;
    while *pos < bytes.len() && !bytes[*pos].is_ascii_whitespace() {
        *pos += 1;
    }
    if start == *pos {
        return None;
    }
    std::str::from_utf8(&bytes[start..*pos]).ok()
}

/// Parses a PFM file (`PF` or `Pf`, either byte order); rows are returned top-down.
///
/// # Errors
/// [`FlowFileError::Invalid`] on a bad header, a zero scale, an out-of-range size or a data
/// length that does not match the header.
pub fn parse_pfm(bytes: &[u8]) -> Result<Pfm, FlowFileError> {
    let mut pos = 0;
    let channels = match next_token(bytes, &mut pos) {
        Some("PF") => 3,
        Some("Pf") => 1,
        _ => return Err(invalid("not a PFM file: header must start with PF or Pf")),
    };
    let mut number = |what: &str| -> Result<&str, FlowFileError> {
        next_token(bytes, &mut pos).ok_or_else(|| invalid(format!("PFM header: missing {what}")))
    };
    let width: usize = number("width")?
        .parse()
        .map_err(|_| invalid("PFM header: width is not a positive integer"))?;
    let height: usize = number("height")?
        .parse()
        .map_err(|_| invalid("PFM header: height is not a positive integer"))?;
    let scale: f32 = number("scale")?
        .parse()
        .map_err(|_| invalid("PFM header: scale is not a number"))?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(invalid(
            "PFM header: scale must be non-zero (its sign gives the byte order)",
        ));
    }
    check_dimensions(width, height)?;
    // Exactly one whitespace byte separates the scale from the binary data.
    if pos >= bytes.len() || !bytes[pos].is_ascii_whitespace() {
        return Err(invalid("PFM header: no data after the scale"));
    }
    let data_bytes = &bytes[pos + 1..];
    let count = width * height * channels;
    if data_bytes.len() != count * 4 {
        return Err(invalid(format!(
            "PFM of {width}×{height}×{channels} needs {} data bytes, file has {}",
            count * 4,
            data_bytes.len()
        )));
    }
    let little_endian = scale < 0.0;
    let row_len = width * channels;
    let mut data = vec![0.0f32; count];
    for (file_row, chunk) in data_bytes.chunks_exact(row_len * 4).enumerate() {
        // The file's first row is the image's bottom row.
        let image_row = height - 1 - file_row;
        let target = &mut data[image_row * row_len..(image_row + 1) * row_len];
        for (value, raw) in target.iter_mut().zip(chunk.chunks_exact(4)) {
            let raw: [u8; 4] = raw.try_into().expect("4 bytes");
            *value = if little_endian {
                f32::from_le_bytes(raw)
            } else {
                f32::from_be_bytes(raw)
            };
        }
    }
    Ok(Pfm {
        width,
        height,
        channels,
        data,
    })
}

/// Encodes a PFM, little-endian (scale −1), rows bottom-up as the format requires.
///
/// # Errors
/// [`FlowFileError::Invalid`] if `channels` is not 1 or 3 or the data length does not match.
pub fn encode_pfm(pfm: &Pfm) -> Result<Vec<u8>, FlowFileError> {
    let tag = match pfm.channels {
        1 => "Pf",
        3 => "PF",
        other => return Err(invalid(format!("PFM needs 1 or 3 channels, not {other}"))),
    };
    check_dimensions(pfm.width, pfm.height)?;
    let row_len = pfm.width * pfm.channels;
    if pfm.data.len() != row_len * pfm.height {
        return Err(invalid("PFM data length does not match its size"));
    }
    let mut bytes = format!("{tag}\n{} {}\n-1.0\n", pfm.width, pfm.height).into_bytes();
    bytes.reserve(pfm.data.len() * 4);
    for row in pfm.data.chunks_exact(row_len).rev() {
        for value in row {
            bytes.extend_from_slice(&value.to_le_bytes());
        }
    }
    Ok(bytes)
}

/// Reads a PFM file.
///
/// # Errors
/// I/O errors, and those of [`parse_pfm`] (prefixed with the path).
pub fn read_pfm(path: &Path) -> Result<Pfm, FlowFileError> {
    parse_pfm(&read_file(path)?).map_err(|e| with_path(path, e))
}

/// Writes a PFM file atomically.
///
/// # Errors
/// I/O errors and those of [`encode_pfm`].
pub fn write_pfm(path: &Path, pfm: &Pfm) -> Result<(), FlowFileError> {
    write_file(path, &encode_pfm(pfm)?)
}

// ---------------------------------------------------------------------------------------------
// Disparity PNG

/// Decodes a disparity PNG: `d = value / scale`, value 0 invalid.
///
/// `scale` may be omitted for 16-bit PNGs (KITTI's 256 is used); 8-bit PNGs need it stated
/// (Middlebury 2001–2003 used 4 or 8 depending on the scene).
///
/// # Errors
/// [`FlowFileError::Invalid`] if the bytes are not a gray PNG, if an 8-bit PNG has no scale, or
/// if the scale is not positive.
pub fn decode_disparity_png(bytes: &[u8], scale: Option<f32>) -> Result<Disparity, FlowFileError> {
    if let Some(scale) = scale {
        if !(scale > 0.0 && scale.is_finite()) {
            return Err(invalid(format!("disparity scale {scale} must be positive")));
        }
    }
    let (width, height, raw): (usize, usize, Vec<u16>) = match decode_png(bytes)? {
        DynamicImage::ImageLuma16(image) => (
            image.width() as usize,
            image.height() as usize,
            image.into_raw(),
        ),
        DynamicImage::ImageLuma8(image) => {
            if scale.is_none() {
                return Err(invalid(
                    "an 8-bit disparity PNG needs its scale stated (--disp-scale)",
                ));
            }
            (
                image.width() as usize,
                image.height() as usize,
                image.into_raw().into_iter().map(u16::from).collect(),
            )
        }
        other => {
            return Err(invalid(format!(
                "a disparity PNG must be 8- or 16-bit gray, this one is {:?}",
                other.color()
            )))
        }
    };
    check_dimensions(width, height)?;
    let scale = scale.unwrap_or(KITTI_DISPARITY_SCALE);
    let values = raw
        .into_iter()
        .map(|value| (value != 0).then(|| f32::from(value) / scale))
        .collect();
    Ok(Disparity {
        width,
        height,
        values,
    })
}

/// Encodes a disparity map as a 16-bit gray PNG storing `round(d·scale)`, invalid as 0.
///
/// # Errors
/// [`FlowFileError::Invalid`] if the scale is not positive or a valid disparity does not map to
/// a stored value in `1..=65535` (0 would read back as invalid).
pub fn encode_disparity_png(disparity: &Disparity, scale: f32) -> Result<Vec<u8>, FlowFileError> {
    if !(scale > 0.0 && scale.is_finite()) {
        return Err(invalid(format!("disparity scale {scale} must be positive")));
    }
    check_dimensions(disparity.width, disparity.height)?;
    let mut image =
        ImageBuffer::<Luma<u16>, Vec<u16>>::new(disparity.width as u32, disparity.height as u32);
    for (i, value) in disparity.values.iter().enumerate() {
        let (x, y) = (i % disparity.width, i / disparity.width);
        let stored = match value {
            None => 0,
            Some(d) => {
                let stored = (d * scale).round();
                if !(1.0..=65535.0).contains(&stored) {
                    return Err(invalid(format!(
                        "disparity {d} at ({x}, {y}) does not fit a 16-bit PNG at scale {scale}"
                    )));
                }
                stored as u16
            }
        };
        image.put_pixel(x as u32, y as u32, Luma([stored]));
    }
    encode_png(&DynamicImage::ImageLuma16(image))
}

/// Reads a disparity PNG (see [`decode_disparity_png`]).
///
/// # Errors
/// I/O errors, and those of [`decode_disparity_png`] (prefixed with the path).
pub fn read_disparity_png(path: &Path, scale: Option<f32>) -> Result<Disparity, FlowFileError> {
    decode_disparity_png(&read_file(path)?, scale).map_err(|e| with_path(path, e))
}

/// Writes a disparity PNG atomically (see [`encode_disparity_png`]).
///
/// # Errors
/// I/O errors and those of [`encode_disparity_png`].
pub fn write_disparity_png(
    path: &Path,
    disparity: &Disparity,
    scale: f32,
) -> Result<(), FlowFileError> {
    write_file(path, &encode_disparity_png(disparity, scale)?)
}
