//! Status codes: what every function of the C API returns.

use core::ffi::c_char;

use autoscaler::ErrorKind;

/// The result of a call: `AUTOSCALER_STATUS_OK` (0) or why it failed.
///
/// Functions return it as `int32_t`. The numbers are stable: a value keeps its meaning in
/// every later release and is never reused; a new kind of failure gets a new number (1 to 15
/// mirror the engine's `autoscaler::ErrorKind`, in its order, and leave room for the kinds it
/// may add; 16 and up are the C boundary's own). Treat an unknown non-zero value as a failure.
/// A call that fails writes nothing to its outputs, except that an extraction whose callback
/// failed has delivered the tiles before it.
#[repr(i32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AutoscalerStatus {
    /// Success.
    Ok = 0,
    /// The model blob was rejected: truncated, not a blob, an unsupported format version, a
    /// CRC-32 mismatch, a field out of range or an inconsistent layout (`ErrorKind::Model`).
    Model = 1,
    /// The image does not fit its buffer (zero or too large a side, a row stride shorter than
    /// width × bytes per pixel, a buffer shorter than the view), or its pixel format is not
    /// the one the model takes (`ErrorKind::Image`).
    Image = 2,
    /// A tile size, schedule, part, kernel or plan that does not fit the model or the image
    /// (`ErrorKind::Config`).
    Config = 3,
    /// A caller's buffer (scratch, prepared memory, descriptor output) is too small or of the
    /// wrong length (`ErrorKind::Buffer`).
    Buffer = 4,
    /// A size computation overflowed `size_t` (`ErrorKind::Overflow`).
    Overflow = 5,
    /// A bound inside the engine failed: a bug in the engine, reported instead of a crash
    /// (`ErrorKind::Internal`).
    Internal = 6,
    /// A required pointer argument is NULL.
    NullPointer = 16,
    /// A pointer is not aligned for its type (prepared memory: 8 bytes).
    Misaligned = 17,
    /// A model, plan or prepared-model object that was never set up by its function
    /// (`autoscaler_model_parse`, `autoscaler_plan_new`, `autoscaler_prepare`).
    BadHandle = 18,
    /// The tile callback returned non-zero; the extraction stopped there.
    Sink = 19,
    /// A failure of a kind this version of the C API does not know (an engine newer than its
    /// mapping); never returned by a build whose mapping is complete.
    Unknown = 127,
}

pub(crate) use AutoscalerStatus as Status;

impl From<autoscaler::Error> for Status {
    fn from(e: autoscaler::Error) -> Status {
        match e.kind() {
            ErrorKind::Model => Status::Model,
            ErrorKind::Image => Status::Image,
            ErrorKind::Config => Status::Config,
            ErrorKind::Buffer => Status::Buffer,
            ErrorKind::Overflow => Status::Overflow,
            ErrorKind::Internal => Status::Internal,
            _ => Status::Unknown,
        }
    }
}

impl From<autoscaler::FormatError> for Status {
    fn from(_: autoscaler::FormatError) -> Status {
        Status::Model
    }
}

/// One line naming `status`, NUL-terminated, static: for logs.
pub(crate) fn name(status: i32) -> *const c_char {
    text(status).as_ptr().cast()
}

/// The bytes of [`name`], NUL included.
pub(crate) fn text(status: i32) -> &'static [u8] {
    match status {
        0 => b"ok\0",
        1 => b"the model blob was rejected (truncated, corrupt or not supported)\0",
        2 => b"the image does not fit its buffer or the model\0",
        3 => b"a tile size, schedule, part, kernel or plan does not fit the model or image\0",
        4 => b"a buffer is too small or of the wrong length\0",
        5 => b"a size computation overflowed\0",
        6 => b"an internal bound failed (a bug in autoscaler)\0",
        16 => b"a required pointer is NULL\0",
        17 => b"a pointer is misaligned\0",
        18 => b"the object was not set up by its function\0",
        19 => b"the tile callback stopped the extraction\0",
        127 => b"a failure this version of the C API does not know\0",
        _ => b"not an autoscaler status code\0",
    }
}
