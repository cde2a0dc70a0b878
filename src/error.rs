//! Errors of the crate, embedded-hal 1.0 style: every detailed error carries the offending
//! values and maps, by `kind()`, to a small kind ([`ErrorKind`], [`FormatErrorKind`]) that
//! firmware can match on without caring about details. Every enum here is
//! `#[non_exhaustive]`: a later version may add variants (a minor release; see the README's
//! "Versioning"), so matches need a `_` arm.
//!
//! Nothing here allocates; `Display` writes fixed text plus numbers.

use core::fmt;
use core::panic::Location;

/// Which part of a quantized blob an offset/length error is about (FORMAT.md §2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Section {
    /// The 64-byte header.
    Header,
    /// The layer table (`L` records of 48 bytes).
    LayerTable,
    /// The op table of format version 2 (`N` records of 24 bytes).
    OpTable,
    /// The 16-byte fusion record.
    Fusion,
    /// The 1024-byte softmax table.
    SoftmaxTable,
    /// The i8 weights of layer `.0`.
    Weights(u16),
    /// The i32 biases of layer `.0`.
    Bias(u16),
    /// The i32 requantization multipliers of layer `.0`.
    Multiplier(u16),
    /// The u8 requantization shifts of layer `.0`.
    Shift(u16),
}

impl fmt::Display for Section {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Section::Header => f.write_str("header"),
            Section::LayerTable => f.write_str("layer table"),
            Section::OpTable => f.write_str("op table"),
            Section::Fusion => f.write_str("fusion record"),
            Section::SoftmaxTable => f.write_str("softmax table"),
            Section::Weights(l) => write!(f, "weights of layer {l}"),
            Section::Bias(l) => write!(f, "biases of layer {l}"),
            Section::Multiplier(l) => write!(f, "multipliers of layer {l}"),
            Section::Shift(l) => write!(f, "shifts of layer {l}"),
        }
    }
}

/// Coarse classification of a [`FormatError`], for code that only needs to know what went wrong
/// in general (like `embedded_hal::i2c::ErrorKind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum FormatErrorKind {
    /// The buffer is shorter than the blob claims or than a header.
    Truncated,
    /// Not an AutoScaler blob (magic bytes), or a format version this crate does not read.
    NotSupported,
    /// The stored CRC-32 does not match the bytes.
    Checksum,
    /// A field holds a value outside its documented range (FORMAT.md §2).
    OutOfRange,
    /// A section lies outside the blob or is not 4-aligned.
    Layout,
    /// Fields are individually valid but contradict each other (e.g. layer shapes vs header).
    Inconsistent,
}

/// Why [`crate::Model::parse`] rejected a blob. Each variant names the offending values.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum FormatError {
    /// The buffer is shorter than the minimum a blob can be.
    TooShort {
        /// Bytes available.
        len: usize,
        /// Bytes needed at least.
        min: usize,
    },
    /// The first 8 bytes are not `b"ASCALER\0"`.
    BadMagic {
        /// The 8 bytes found.
        found: [u8; 8],
    },
    /// The format version is not one this crate reads.
    UnsupportedVersion {
        /// Version found in the header.
        found: u16,
    },
    /// A fixed-size record declares a length other than the one the format fixes.
    BadRecordLength {
        /// Header (64) or layer record (48).
        section: Section,
        /// Length found.
        found: u16,
    },
    /// The header's total length differs from the buffer length.
    LengthMismatch {
        /// Total length stored in the header.
        header: u32,
        /// Length of the buffer given to the parser.
        buffer: usize,
    },
    /// The CRC-32 at the end of the blob does not match its contents.
    ChecksumMismatch {
        /// CRC stored in the last 4 bytes.
        stored: u32,
        /// CRC computed over every byte before them.
        computed: u32,
    },
    /// A reserved byte is not zero.
    ReservedNotZero {
        /// Offset of the byte within its record.
        offset: usize,
        /// The record it belongs to.
        section: Section,
    },
    /// A header or fusion-record field is out of range.
    InvalidField {
        /// Field name as in FORMAT.md.
        field: &'static str,
        /// Value found.
        value: i64,
    },
    /// A layer record field is out of range or contradicts the header.
    InvalidLayer {
        /// Layer index (table order).
        layer: u16,
        /// Field name as in FORMAT.md.
        field: &'static str,
        /// Value the header implies.
        expected: i64,
        /// Value found.
        found: i64,
    },
    /// An op record (format version 2) is out of range or contradicts the ops it names.
    InvalidOp {
        /// Op index (table order).
        op: u16,
        /// Field name as in FORMAT.md §2.1.
        field: &'static str,
        /// Value the graph implies (or the bound it breaks).
        expected: i64,
        /// Value found.
        found: i64,
    },
    /// Scale factor `index` is not a valid `num/den` with `1 ≤ num, den ≤ 16`, or duplicates an
    /// earlier factor, or the variant lacks the factor 1 it requires.
    InvalidScale {
        /// Position in the factor list.
        index: u8,
        /// Numerator found.
        num: u8,
        /// Denominator found.
        den: u8,
    },
    /// A section does not fit in the blob (before the CRC).
    SectionOutOfBounds {
        /// Which section.
        section: Section,
        /// Its offset.
        offset: u32,
        /// Its length in bytes.
        len: u64,
    },
    /// A section does not start at a multiple of 4.
    Misaligned {
        /// Which section.
        section: Section,
        /// Its offset.
        offset: u32,
    },
    /// A requantization (multiplier, shift) pair outside the ranges of NUMERICS.md §8.
    InvalidMultiplier {
        /// Layer index, or `None` for the fusion record.
        layer: Option<u16>,
        /// Output channel (0 for per-tensor pairs).
        channel: u16,
        /// Multiplier found.
        multiplier: i32,
        /// Shift found.
        shift: u8,
    },
    /// The softmax table is not non-increasing from `E[0] = 65536` (NUMERICS.md §6).
    InvalidSoftmaxTable {
        /// First offending entry.
        index: u16,
        /// Its value.
        value: u32,
    },
}

impl FormatError {
    /// The coarse class of this error.
    pub fn kind(&self) -> FormatErrorKind {
        use FormatError::*;
        match self {
            TooShort { .. } | LengthMismatch { .. } => FormatErrorKind::Truncated,
            BadMagic { .. } | UnsupportedVersion { .. } => FormatErrorKind::NotSupported,
            ChecksumMismatch { .. } => FormatErrorKind::Checksum,
            BadRecordLength { .. }
            | ReservedNotZero { .. }
            | InvalidField { .. }
            | InvalidMultiplier { .. }
            | InvalidSoftmaxTable { .. } => FormatErrorKind::OutOfRange,
            SectionOutOfBounds { .. } | Misaligned { .. } => FormatErrorKind::Layout,
            InvalidLayer { .. } | InvalidOp { .. } | InvalidScale { .. } => {
                FormatErrorKind::Inconsistent
            }
        }
    }
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use FormatError::*;
        match *self {
            TooShort { len, min } => {
                write!(f, "blob is {len} bytes, shorter than the minimum of {min}")
            }
            BadMagic { found } => write!(f, "not an AutoScaler blob (magic {found:02x?})"),
            UnsupportedVersion { found } => {
                write!(f, "unsupported blob format version {found} (this crate reads 1 and 2)")
            }
            BadRecordLength { section, found } => {
                write!(f, "{section} declares length {found}, the format fixes another")
            }
            LengthMismatch { header, buffer } => write!(
                f,
                "header says the blob is {header} bytes but the buffer holds {buffer}"
            ),
            ChecksumMismatch { stored, computed } => write!(
                f,
                "CRC-32 mismatch: stored {stored:#010x}, computed {computed:#010x}"
            ),
            ReservedNotZero { offset, section } => {
                write!(f, "reserved byte {offset} of the {section} is not zero")
            }
            InvalidField { field, value } => write!(f, "field `{field}` has invalid value {value}"),
            InvalidLayer {
                layer,
                field,
                expected,
                found,
            } => write!(
                f,
                "layer {layer}: field `{field}` is {found}, expected {expected}"
            ),
            InvalidOp {
                op,
                field,
                expected,
                found,
            } => write!(f, "op {op}: field `{field}` is {found}, expected {expected}"),
            InvalidScale { index, num, den } => {
                write!(f, "scale factor {index} ({num}/{den}) is invalid or duplicated")
            }
            SectionOutOfBounds {
                section,
                offset,
                len,
            } => write!(
                f,
                "{section} at offset {offset} with length {len} does not fit in the blob"
            ),
            Misaligned { section, offset } => {
                write!(f, "{section} at offset {offset} is not 4-aligned")
            }
            InvalidMultiplier {
                layer,
                channel,
                multiplier,
                shift,
            } => match layer {
                Some(l) => write!(
                    f,
                    "layer {l} channel {channel}: invalid requantization multiplier {multiplier} / shift {shift}"
                ),
                None => write!(
                    f,
                    "fusion record: invalid requantization multiplier {multiplier} / shift {shift}"
                ),
            },
            InvalidSoftmaxTable { index, value } => write!(
                f,
                "softmax table entry {index} = {value} breaks E[0] = 65536, non-increasing"
            ),
        }
    }
}

impl core::error::Error for FormatError {}

/// Coarse classification of an [`Error`] ([`Error::kind`]), for code that only needs to know
/// what went wrong in general (like `embedded_hal::i2c::ErrorKind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ErrorKind {
    /// The model blob was rejected ([`FormatError::kind`] says more).
    Model,
    /// The image view does not fit its buffer, or its pixel format not the model.
    Image,
    /// A tile size, part, plan or output request that does not fit the model or image.
    Config,
    /// A caller's buffer (scratch, prepared memory, output, a kernel's maps) is too small or
    /// does not fit the call.
    Buffer,
    /// A size computation overflowed `usize`.
    Overflow,
    /// A bound inside the engine failed: a bug in this crate ([`Error::Internal`]).
    Internal,
}

/// Why an extraction (or its planning) could not run. Produced by [`crate::Plan::new`],
/// [`crate::scratch_len`], [`crate::extract()`] and the kernels; never by a panic.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Error {
    /// The model blob was rejected by [`crate::Model::parse`].
    Model(FormatError),
    /// Width or height is 0 or above [`crate::MAX_DIMENSION`].
    InvalidImageSize {
        /// Width given.
        width: usize,
        /// Height given.
        height: usize,
    },
    /// The row stride is shorter than a row of pixels.
    InvalidStride {
        /// Stride given, in bytes.
        stride_bytes: usize,
        /// Bytes in one row of pixels.
        row_bytes: usize,
    },
    /// The pixel buffer is shorter than `(height − 1)·stride + width·bytes_per_pixel`.
    ImageBufferTooSmall {
        /// Bytes needed.
        needed: usize,
        /// Bytes given.
        provided: usize,
    },
    /// The image's pixel format does not match the model's input kind.
    InputMismatch {
        /// Channels the model takes.
        model_channels: usize,
        /// Channels of the image.
        image_channels: usize,
    },
    /// A tile dimension is 0.
    InvalidTileSize {
        /// Tile width given.
        tile_width: usize,
        /// Tile height given.
        tile_height: usize,
    },
    /// Attention output was requested from a model without attention.
    NoAttention,
    /// [`crate::ExtractConfig::part`] names no part: `count` is 0 or `index ≥ count`.
    InvalidPart {
        /// Part index given.
        index: usize,
        /// Part count given.
        count: usize,
    },
    /// The scratch buffer is too small for this run ([`crate::scratch_len`] tells the size).
    ScratchTooSmall {
        /// Bytes needed.
        needed: usize,
        /// Bytes given.
        provided: usize,
    },
    /// The persistent memory given to [`crate::Prepared::new`] is too small
    /// ([`crate::prepared_len`] tells the size).
    PreparedTooSmall {
        /// Words needed.
        needed: usize,
        /// Words given.
        provided: usize,
    },
    /// A caller's output buffer has the wrong length ([`crate::extract_into`]).
    OutputSizeMismatch {
        /// Elements needed.
        needed: usize,
        /// Elements given.
        provided: usize,
    },
    /// The plan given to [`crate::extract_planned`] was made for another model or image size
    /// ([`crate::Plan::is_for`]).
    PlanMismatch,
    /// A size computation overflowed `usize`.
    SizeOverflow,
    /// A kernel was called with buffers, frames or a layer that do not fit together.
    KernelShape,
    /// A bound the engine's own sizing guarantees failed inside a kernel: a bug in this crate,
    /// reported instead of a panic or an unwritten output (debug builds panic at `site`).
    Internal {
        /// Where in the crate's source the bound failed.
        site: &'static Location<'static>,
    },
}

impl Error {
    /// The coarse class of this error.
    pub fn kind(&self) -> ErrorKind {
        use Error::*;
        match self {
            Model(_) => ErrorKind::Model,
            InvalidImageSize { .. }
            | InvalidStride { .. }
            | ImageBufferTooSmall { .. }
            | InputMismatch { .. } => ErrorKind::Image,
            InvalidTileSize { .. } | NoAttention | InvalidPart { .. } | PlanMismatch => {
                ErrorKind::Config
            }
            ScratchTooSmall { .. }
            | PreparedTooSmall { .. }
            | OutputSizeMismatch { .. }
            | KernelShape => ErrorKind::Buffer,
            SizeOverflow => ErrorKind::Overflow,
            Internal { .. } => ErrorKind::Internal,
        }
    }
}

/// `Ok(())` where `holds`, else [`internal`] at the caller's site: for the bounds a kernel's
/// caller sizes so that they always hold.
#[track_caller]
#[inline(always)]
pub(crate) fn ensure(holds: bool) -> Result<(), Error> {
    if holds {
        Ok(())
    } else {
        Err(internal())
    }
}

/// [`Error::Internal`] at the caller's site; a panic there in debug builds (it is a bug).
#[track_caller]
#[cold]
pub(crate) fn internal() -> Error {
    debug_assert!(false, "internal bound failed");
    Error::Internal {
        site: Location::caller(),
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use Error::*;
        match *self {
            Model(e) => write!(f, "invalid model: {e}"),
            InvalidImageSize { width, height } => write!(
                f,
                "image size {width}x{height} is empty or exceeds {} on a side",
                crate::MAX_DIMENSION
            ),
            InvalidStride {
                stride_bytes,
                row_bytes,
            } => write!(
                f,
                "row stride {stride_bytes} bytes is shorter than a row of {row_bytes} bytes"
            ),
            ImageBufferTooSmall { needed, provided } => write!(
                f,
                "image buffer holds {provided} bytes, the view needs {needed}"
            ),
            InputMismatch {
                model_channels,
                image_channels,
            } => write!(
                f,
                "model takes {model_channels}-channel input, image has {image_channels} channels"
            ),
            InvalidTileSize {
                tile_width,
                tile_height,
            } => write!(f, "tile size {tile_width}x{tile_height} has a zero side"),
            NoAttention => f.write_str("attention output requested from a model without attention"),
            InvalidPart { index, count } => {
                write!(f, "part {index} of {count} does not exist")
            }
            ScratchTooSmall { needed, provided } => write!(
                f,
                "scratch buffer holds {provided} bytes, this run needs {needed}"
            ),
            PreparedTooSmall { needed, provided } => write!(
                f,
                "prepared-model memory holds {provided} words, the model needs {needed}"
            ),
            OutputSizeMismatch { needed, provided } => write!(
                f,
                "output buffer holds {provided} elements, the image needs {needed}"
            ),
            PlanMismatch => f.write_str("the plan was made for another model or image size"),
            SizeOverflow => f.write_str("size computation overflows usize"),
            KernelShape => f.write_str("kernel buffers, frames and layer do not fit together"),
            Internal { site } => write!(
                f,
                "internal bound failed at {}:{} (a bug in autoscaler)",
                site.file(),
                site.line()
            ),
        }
    }
}

impl core::error::Error for Error {}

/// Error of [`crate::extract()`]: the engine's own, or the one the sink returned (which stops the
/// run at once).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ExtractError<E> {
    /// The engine could not run.
    Engine(Error),
    /// The sink failed; tiles before this one were delivered.
    Sink(E),
}

impl<E> From<Error> for ExtractError<E> {
    fn from(e: Error) -> Self {
        ExtractError::Engine(e)
    }
}

impl<E: fmt::Display> fmt::Display for ExtractError<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ExtractError::Engine(e) => e.fmt(f),
            ExtractError::Sink(e) => write!(f, "descriptor sink failed: {e}"),
        }
    }
}

impl<E: fmt::Debug + fmt::Display> core::error::Error for ExtractError<E> {}
