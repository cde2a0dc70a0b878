//! Readers and writers for optical-flow and disparity files.
//!
//! - Middlebury `.flo`: magic float `202021.25` (bytes `PIEH`), i32 width, i32 height, then
//!   `width·height` pairs of little-endian f32 `(u, v)` in row-major order. A vector with
//!   `|u| ≥ 1e9` or `|v| ≥ 1e9` (or a NaN) is invalid; [`encode_flo`] writes invalid vectors as
//!   `(1e10, 1e10)`.
//! - KITTI flow PNG: 16-bit RGB, `u = (R − 2¹⁵)/64`, `v = (G − 2¹⁵)/64`, `B` = 1 for valid
//!   pixels, 0 for invalid ones.
//! - PFM: `PF` (3 channels) or `Pf` (1 channel), width and height, a scale whose sign gives the
//!   byte order (negative = little-endian), then f32 rows from the **bottom** row up.
//! - Disparity PNG: gray, `d = value / scale`, value 0 = invalid (KITTI: 16-bit, scale 256).
//!
//! Every `write_*` function writes atomically ([`crate::atomic`]).

use std::fmt;
use std::io::{self, Cursor};
use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageBuffer, ImageFormat, Rgb};

use crate::atomic::write_bytes_atomic;

mod disparity;

pub use disparity::{
    decode_disparity_png, encode_disparity_png, encode_pfm, parse_pfm, read_disparity_png,
    read_pfm, write_disparity_png, write_pfm, Disparity, Pfm,
};

/// Magic number at the start of a Middlebury `.flo` file (the bytes `PIEH`).
pub const FLO_MAGIC: f32 = 202021.25;
/// A `.flo` component at or above this magnitude marks the vector invalid.
pub const FLO_INVALID_THRESHOLD: f32 = 1e9;
/// The value [`encode_flo`] writes for both components of an invalid vector.
pub const FLO_INVALID_VALUE: f32 = 1e10;
/// KITTI flow PNGs store `64·u + 2¹⁵`.
pub const KITTI_FLOW_SCALE: f32 = 64.0;
const KITTI_FLOW_OFFSET: f32 = 32768.0;
/// KITTI disparity PNGs store `256·d`.
pub const KITTI_DISPARITY_SCALE: f32 = 256.0;

/// Largest width or height accepted by the readers (guards allocations on corrupt headers).
pub const MAX_DIMENSION: usize = 1 << 15;

/// What went wrong reading or writing a flow or disparity file.
#[derive(Debug)]
pub enum FlowFileError {
    /// The file could not be read or written.
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// The bytes are not a valid file of the expected format.
    Invalid(String),
}

impl fmt::Display for FlowFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FlowFileError::Io { path, source } => write!(f, "{}: {}", path.display(), source),
            FlowFileError::Invalid(message) => f.write_str(message),
        }
    }
}

impl std::error::Error for FlowFileError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            FlowFileError::Io { source, .. } => Some(source),
            FlowFileError::Invalid(_) => None,
        }
    }
}

fn invalid(message: impl Into<String>) -> FlowFileError {
    FlowFileError::Invalid(message.into())
}

fn read_file(path: &Path) -> Result<Vec<u8>, FlowFileError> {
    std::fs::read(path).map_err(|source| FlowFileError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), FlowFileError> {
    write_bytes_atomic(path, bytes).map_err(|source| FlowFileError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn with_path(path: &Path, error: FlowFileError) -> FlowFileError {
    match error {
        FlowFileError::Invalid(message) => invalid(format!("{}: {}", path.display(), message)),
        io @ FlowFileError::Io { .. } => io,
    }
}

fn check_dimensions(width: usize, height: usize) -> Result<(), FlowFileError> {
    if width == 0 || height == 0 || width > MAX_DIMENSION || height > MAX_DIMENSION {
        return Err(invalid(format!(
            "image size {width}×{height} is out of range (1..={MAX_DIMENSION} on each axis)"
        )));
    }
    Ok(())
}

/// A flow field: one optional `(u, v)` displacement per pixel, row-major.
///
/// Pixel `(x, y)` of the first image corresponds to `(x + u, y + v)` in the second.
#[derive(Clone, Debug, PartialEq)]
pub struct Flow {
    width: usize,
    height: usize,
    vectors: Vec<Option<[f32; 2]>>,
}

impl Flow {
    /// A `width × height` field with every vector invalid.
    pub fn new_invalid(width: usize, height: usize) -> Self {
        Flow {
            width,
            height,
            vectors: vec![None; width * height],
        }
    }

    /// A field from row-major vectors.
    ///
    /// # Errors
    /// [`FlowFileError::Invalid`] if `vectors.len() != width·height` or a valid vector is not
    /// finite.
    pub fn from_vectors(
        width: usize,
        height: usize,
        vectors: Vec<Option<[f32; 2]>>,
    ) -> Result<Self, FlowFileError> {
        if vectors.len() != width * height {
            return Err(invalid(format!(
                "{} flow vectors for a {width}×{height} field",
                vectors.len()
            )));
        }
        if vectors
            .iter()
            .flatten()
            .any(|[u, v]| !u.is_finite() || !v.is_finite())
        {
            return Err(invalid("a valid flow vector is not finite"));
        }
        Ok(Flow {
            width,
            height,
            vectors,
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

    /// The vector at `(x, y)`, `None` where invalid.
    ///
    /// # Panics
    /// If `(x, y)` is outside the field.
    pub fn get(&self, x: usize, y: usize) -> Option<[f32; 2]> {
        assert!(x < self.width && y < self.height, "pixel outside the flow");
        self.vectors[y * self.width + x]
    }

    /// Sets the vector at `(x, y)`.
    ///
    /// # Panics
    /// If `(x, y)` is outside the field.
    pub fn set(&mut self, x: usize, y: usize, vector: Option<[f32; 2]>) {
        assert!(x < self.width && y < self.height, "pixel outside the flow");
        self.vectors[y * self.width + x] = vector;
    }

    /// All vectors, row-major.
    pub fn vectors(&self) -> &[Option<[f32; 2]>] {
        &self.vectors
    }

    /// Number of valid vectors.
    pub fn valid_count(&self) -> usize {
        self.vectors.iter().filter(|v| v.is_some()).count()
    }

    /// A flow from a 3-channel PFM (channels 0 and 1 are `u` and `v`, as in FlyingThings3D);
    /// non-finite vectors are invalid.
    ///
    /// # Errors
    /// [`FlowFileError::Invalid`] if the PFM does not have 3 channels.
    pub fn from_pfm(pfm: &Pfm) -> Result<Self, FlowFileError> {
        if pfm.channels != 3 {
            return Err(invalid(format!(
                "a flow PFM needs 3 channels (PF), this one has {}",
                pfm.channels
            )));
        }
        let vectors = pfm
            .data
            .chunks_exact(3)
            .map(|px| (px[0].is_finite() && px[1].is_finite()).then_some([px[0], px[1]]))
            .collect();
        Ok(Flow {
            width: pfm.width,
            height: pfm.height,
            vectors,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Middlebury .flo

/// Parses a Middlebury `.flo` file.
///
/// # Errors
/// [`FlowFileError::Invalid`] on a wrong magic, an out-of-range size or a length that does not
/// match the size.
pub fn parse_flo(bytes: &[u8]) -> Result<Flow, FlowFileError> {
    if bytes.len() < 12 {
        return Err(invalid("not a .flo file: shorter than its 12-byte header"));
    }
    let magic = f32::from_le_bytes(bytes[0..4].try_into().expect("4 bytes"));
    if magic != FLO_MAGIC {
        return Err(invalid("not a .flo file: wrong magic (expected PIEH)"));
    }
    let width = i32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes"));
    let height = i32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    let (width, height) = match (usize::try_from(width), usize::try_from(height)) {
        (Ok(w), Ok(h)) => (w, h),
        _ => return Err(invalid(format!(".flo size {width}×{height} is negative"))),
    };
    check_dimensions(width, height)?;
    let expected = 12 + width * height * 8;
    if bytes.len() != expected {
        return Err(invalid(format!(
            ".flo of {width}×{height} must be {expected} bytes, file has {}",
            bytes.len()
        )));
    }
    let vectors = bytes[12..]
        .chunks_exact(8)
        .map(|px| {
            let u = f32::from_le_bytes(px[0..4].try_into().expect("4 bytes"));
            let v = f32::from_le_bytes(px[4..8].try_into().expect("4 bytes"));
            // NaN fails both comparisons, so it is invalid too.
            (u.abs() < FLO_INVALID_THRESHOLD && v.abs() < FLO_INVALID_THRESHOLD).then_some([u, v])
        })
        .collect();
    Ok(Flow {
        width,
        height,
        vectors,
    })
}

/// Encodes a flow as a Middlebury `.flo` file; invalid vectors become `(1e10, 1e10)`.
pub fn encode_flo(flow: &Flow) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(12 + flow.vectors.len() * 8);
    bytes.extend_from_slice(&FLO_MAGIC.to_le_bytes());
    bytes.extend_from_slice(&(flow.width as i32).to_le_bytes());
    bytes.extend_from_slice(&(flow.height as i32).to_le_bytes());
    for vector in &flow.vectors {
        let [u, v] = vector.unwrap_or([FLO_INVALID_VALUE, FLO_INVALID_VALUE]);
        bytes.extend_from_slice(&u.to_le_bytes());
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    bytes
}

/// Reads a Middlebury `.flo` file.
///
/// # Errors
/// I/O errors, and those of [`parse_flo`] (prefixed with the path).
pub fn read_flo(path: &Path) -> Result<Flow, FlowFileError> {
    parse_flo(&read_file(path)?).map_err(|e| with_path(path, e))
}

/// Writes a Middlebury `.flo` file atomically.
///
/// # Errors
/// I/O errors.
pub fn write_flo(path: &Path, flow: &Flow) -> Result<(), FlowFileError> {
    write_file(path, &encode_flo(flow))
}

// ---------------------------------------------------------------------------------------------
// KITTI flow PNG

fn decode_png(bytes: &[u8]) -> Result<DynamicImage, FlowFileError> {
    image::load_from_memory_with_format(bytes, ImageFormat::Png)
        .map_err(|e| invalid(format!("not a readable PNG: {e}")))
}

fn encode_png(image: &DynamicImage) -> Result<Vec<u8>, FlowFileError> {
    let mut bytes = Vec::new();
    image
        .write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
        .map_err(|e| invalid(format!("PNG encoding failed: {e}")))?;
    Ok(bytes)
}

/// Decodes a KITTI flow PNG (16-bit RGB).
///
/// # Errors
/// [`FlowFileError::Invalid`] if the bytes are not a PNG or not 16-bit RGB.
pub fn decode_kitti_flow_png(bytes: &[u8]) -> Result<Flow, FlowFileError> {
    let image = match decode_png(bytes)? {
        DynamicImage::ImageRgb16(image) => image,
        other => {
            return Err(invalid(format!(
                "a KITTI flow PNG must be 16-bit RGB, this one is {:?}",
                other.color()
            )))
        }
    };
    let (width, height) = (image.width() as usize, image.height() as usize);
    check_dimensions(width, height)?;
    let vectors = image
        .pixels()
        .map(|Rgb([r, g, b])| {
            (*b != 0).then(|| {
                [
                    (f32::from(*r) - KITTI_FLOW_OFFSET) / KITTI_FLOW_SCALE,
                    (f32::from(*g) - KITTI_FLOW_OFFSET) / KITTI_FLOW_SCALE,
                ]
            })
        })
        .collect();
    Ok(Flow {
        width,
        height,
        vectors,
    })
}

fn kitti_component(value: f32, what: &str, x: usize, y: usize) -> Result<u16, FlowFileError> {
    let stored = (value * KITTI_FLOW_SCALE + KITTI_FLOW_OFFSET).round();
    if !(0.0..=65535.0).contains(&stored) {
        return Err(invalid(format!(
            "flow {what} = {value} at ({x}, {y}) is outside KITTI's range [−512, 512)"
        )));
    }
    Ok(stored as u16)
}

/// Encodes a flow as a KITTI flow PNG (components rounded to 1/64 px).
///
/// # Errors
/// [`FlowFileError::Invalid`] if a component is outside `[−512, 512)` or the field is empty.
pub fn encode_kitti_flow_png(flow: &Flow) -> Result<Vec<u8>, FlowFileError> {
    check_dimensions(flow.width, flow.height)?;
    let mut image = ImageBuffer::<Rgb<u16>, Vec<u16>>::new(flow.width as u32, flow.height as u32);
    for (i, vector) in flow.vectors.iter().enumerate() {
        let (x, y) = (i % flow.width, i / flow.width);
        let pixel = match vector {
            Some([u, v]) => Rgb([
                kitti_component(*u, "u", x, y)?,
                kitti_component(*v, "v", x, y)?,
                1,
            ]),
            None => Rgb([0, 0, 0]),
        };
        image.put_pixel(x as u32, y as u32, pixel);
    }
    encode_png(&DynamicImage::ImageRgb16(image))
}

/// Reads a KITTI flow PNG.
///
/// # Errors
/// I/O errors, and those of [`decode_kitti_flow_png`] (prefixed with the path).
pub fn read_kitti_flow_png(path: &Path) -> Result<Flow, FlowFileError> {
    decode_kitti_flow_png(&read_file(path)?).map_err(|e| with_path(path, e))
}

/// Writes a KITTI flow PNG atomically.
///
/// # Errors
/// I/O errors and those of [`encode_kitti_flow_png`].
pub fn write_kitti_flow_png(path: &Path, flow: &Flow) -> Result<(), FlowFileError> {
    write_file(path, &encode_kitti_flow_png(flow)?)
}
