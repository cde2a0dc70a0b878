//! Descriptor maps as NumPy `.npy` files (FORMAT.md §3): format 1.0, C order, shape
//! `(H, W, C)`, dtype `|i1` (int8 engine) or `<f4` (f32 reference). Built on the `npyz` crate.

use std::io::{self, Read};
use std::path::{Path, PathBuf};

use npyz::WriterBuilder;
use thiserror::Error;

use crate::atomic::write_bytes_atomic;
use crate::matching::{DescriptorError, DescriptorMap};

/// A descriptor map of either element type, as stored in a `.npy`.
#[derive(Clone, Debug, PartialEq)]
pub enum AnyDescriptorMap {
    /// `|i1` descriptors of the int8 engine.
    Int8(DescriptorMap<i8>),
    /// `<f4` descriptors of the f32 reference.
    Float(DescriptorMap<f32>),
}

impl AnyDescriptorMap {
    /// `(width, height, channels)`.
    pub fn shape(&self) -> (usize, usize, usize) {
        match self {
            AnyDescriptorMap::Int8(m) => (m.width(), m.height(), m.channels()),
            AnyDescriptorMap::Float(m) => (m.width(), m.height(), m.channels()),
        }
    }

    /// `"int8"` or `"float32"`.
    pub fn dtype_name(&self) -> &'static str {
        match self {
            AnyDescriptorMap::Int8(_) => "int8",
            AnyDescriptorMap::Float(_) => "float32",
        }
    }
}

fn encode_map<T>(map: &DescriptorMap<T>) -> io::Result<Vec<u8>>
where
    T: crate::matching::DescriptorElement + npyz::AutoSerialize,
{
    let shape = [
        map.height() as u64,
        map.width() as u64,
        map.channels() as u64,
    ];
    let mut bytes = Vec::new();
    let mut writer = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(&mut bytes)
        .begin_nd()?;
    writer.extend(map.data().iter().copied())?;
    writer.finish()?;
    Ok(bytes)
}

/// The bytes of a descriptor map as `.npy` (what [`write_descriptors`] writes).
///
/// # Errors
/// Errors of the encoder (none for an in-memory buffer in practice).
pub fn encode_descriptors(map: &AnyDescriptorMap) -> io::Result<Vec<u8>> {
    match map {
        AnyDescriptorMap::Int8(m) => encode_map(m),
        AnyDescriptorMap::Float(m) => encode_map(m),
    }
}

/// Writes a descriptor map as `.npy`, atomically. `crate::identity::write_identified` also
/// writes the sidecar with the model's identity, as `autoscaler extract` does.
///
/// # Errors
/// I/O errors.
pub fn write_descriptors(path: &Path, map: &AnyDescriptorMap) -> io::Result<()> {
    write_bytes_atomic(path, &encode_descriptors(map)?)
}

/// Why a `.npy` descriptor map could not be read; every case names the file.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum NpyError {
    /// The file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
    /// The bytes are not a `.npy` file, or its data is cut short.
    #[error("{}: not a .npy file: {source}", path.display())]
    Malformed {
        /// The file.
        path: PathBuf,
        /// What `npyz` reported.
        source: io::Error,
    },
    /// The array is not three-dimensional.
    #[error("{}: descriptors must have shape (H, W, C), this array has shape {shape:?}", path.display())]
    Shape {
        /// The file.
        path: PathBuf,
        /// The array's shape.
        shape: Vec<u64>,
    },
    /// The array is in Fortran order.
    #[error("{}: descriptors must be in C order", path.display())]
    FortranOrder {
        /// The file.
        path: PathBuf,
    },
    /// The dtype is neither int8 nor little-endian float32.
    #[error("{}: descriptors must be int8 (|i1) or float32 (<f4), not {dtype}", path.display())]
    Dtype {
        /// The file.
        path: PathBuf,
        /// The dtype's descriptor string.
        dtype: String,
    },
    /// A float descriptor is NaN or infinite.
    #[error("{}: descriptors contain non-finite values", path.display())]
    NonFinite {
        /// The file.
        path: PathBuf,
    },
    /// The map was refused (a zero dimension).
    #[error("{}: {source}", path.display())]
    Map {
        /// The file.
        path: PathBuf,
        /// Why the map was refused.
        source: DescriptorError,
    },
}

/// Brackets a descriptor header may nest: its dict holds the shape tuple (a structured dtype,
/// which a descriptor map never has, would nest deeper).
const MAX_HEADER_NESTING: usize = 3;

/// Refuses a header before `npyz` parses it: npyz's parser takes time exponential in the
/// nesting of brackets (a 200-byte header of nested `[` ran for minutes; found by
/// `fuzz/fuzz_targets/npy.rs`), and a descriptor header is a flat dict with one tuple.
fn check_header(bytes: &[u8]) -> Result<(), io::Error> {
    let invalid = |what: &str| io::Error::new(io::ErrorKind::InvalidData, what.to_string());
    if bytes.len() < 10 || !bytes.starts_with(b"\x93NUMPY") {
        return Err(invalid("no .npy magic"));
    }
    let (len, start): (usize, usize) = match bytes[6] {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        _ => return Err(invalid("unsupported .npy version")),
    };
    let header = bytes
        .get(start..start.saturating_add(len))
        .ok_or_else(|| invalid("header runs past the end of the file"))?;
    let mut depth = 0usize;
    for &b in header {
        match b {
            b'(' | b'[' | b'{' => {
                depth += 1;
                if depth > MAX_HEADER_NESTING {
                    return Err(invalid(
                        "header nests brackets deeper than a descriptor map's",
                    ));
                }
            }
            b')' | b']' | b'}' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    Ok(())
}

/// Reads a `(H, W, C)` `.npy` of dtype int8 or float32 (C order).
///
/// # Errors
/// I/O errors, a malformed file, another shape rank, Fortran order, another dtype, non-finite
/// floats or a zero dimension ([`NpyError`], naming the path).
pub fn read_descriptors(path: &Path) -> Result<AnyDescriptorMap, NpyError> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|source| NpyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    descriptors_from_bytes(&bytes, path)
}

/// Parses the bytes of a descriptor `.npy` read from `path` (named in the errors), as
/// [`read_descriptors`] does.
///
/// # Errors
/// As [`read_descriptors`], but for I/O.
pub fn descriptors_from_bytes(bytes: &[u8], path: &Path) -> Result<AnyDescriptorMap, NpyError> {
    let path_buf = || path.to_path_buf();
    let malformed = |source| NpyError::Malformed {
        path: path_buf(),
        source,
    };
    let map_error = |source| NpyError::Map {
        path: path_buf(),
        source,
    };
    check_header(bytes).map_err(malformed)?;
    let file = npyz::NpyFile::new(bytes).map_err(malformed)?;
    let shape = file.shape().to_vec();
    let [h, w, c] = shape[..] else {
        return Err(NpyError::Shape {
            path: path_buf(),
            shape,
        });
    };
    if file.order() != npyz::Order::C {
        return Err(NpyError::FortranOrder { path: path_buf() });
    }
    let (h, w, c) = (h as usize, w as usize, c as usize);
    let descr = file.dtype().descr();
    match descr.as_str() {
        "'|i1'" => {
            let data: Vec<i8> = file.into_vec().map_err(malformed)?;
            DescriptorMap::new(w, h, c, data)
                .map(AnyDescriptorMap::Int8)
                .map_err(map_error)
        }
        "'<f4'" => {
            let data: Vec<f32> = file.into_vec().map_err(malformed)?;
            if data.iter().any(|v| !v.is_finite()) {
                return Err(NpyError::NonFinite { path: path_buf() });
            }
            DescriptorMap::new(w, h, c, data)
                .map(AnyDescriptorMap::Float)
                .map_err(map_error)
        }
        other => Err(NpyError::Dtype {
            path: path_buf(),
            dtype: other.to_string(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_header_is_refused_at_once() {
        // The fuzzer's input: nested brackets that npyz's parser takes minutes over.
        let mut bytes =
            b"\x93NUMPY\x01\x00v\x00{'descr': '|i1', 'fortran_order': False, 'shape': ".to_vec();
        bytes.extend([b'['; 40]);
        bytes.extend(b"(3, 5, ,, ), }");
        bytes.resize(10 + 0x76, b' ');
        bytes.push(b'\n');
        let error = descriptors_from_bytes(&bytes, Path::new("d.npy")).unwrap_err();
        assert!(
            error.to_string().contains("nests brackets"),
            "unexpected error: {error}"
        );
    }

    #[test]
    fn int8_file_layout_is_numpy_1_0() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.npy");
        let map = DescriptorMap::new(3, 2, 2, (0..12).map(|v| v as i8 - 6).collect()).unwrap();
        write_descriptors(&path, &AnyDescriptorMap::Int8(map.clone())).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0, "data is 64-byte aligned");
        let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
        assert!(header.contains("'descr': '|i1'"), "{header}");
        assert!(header.contains("'fortran_order': False"), "{header}");
        // npyz writes the tuple with a trailing comma, which NumPy accepts.
        assert!(header.contains("'shape': (2, 3, 2, )"), "{header}");
        assert_eq!(bytes.len(), 10 + header_len + 12);
        assert_eq!(bytes[10 + header_len] as i8, -6);
        assert_eq!(
            read_descriptors(&path).unwrap(),
            AnyDescriptorMap::Int8(map)
        );
    }

    #[test]
    fn float_round_trip_and_rejections() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.npy");
        let map = DescriptorMap::new(1, 2, 3, vec![0.5f32, -1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
        write_descriptors(&path, &AnyDescriptorMap::Float(map.clone())).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let header = String::from_utf8_lossy(&bytes[10..128]).to_string();
        assert!(header.contains("'<f4'"), "{header}");
        assert_eq!(
            read_descriptors(&path).unwrap(),
            AnyDescriptorMap::Float(map)
        );

        let flat = dir.path().join("flat.npy");
        npyz::to_file_1d(&flat, vec![1i8, 2, 3]).unwrap();
        let error = read_descriptors(&flat).unwrap_err();
        assert!(
            matches!(&error, NpyError::Shape { shape, .. } if shape == &[3]),
            "{error:?}"
        );
        assert!(error.to_string().contains("flat.npy"), "{error}");
        let wrong = dir.path().join("wrong.npy");
        std::fs::write(&wrong, b"not numpy").unwrap();
        let error = read_descriptors(&wrong).unwrap_err();
        assert!(matches!(error, NpyError::Malformed { .. }), "{error:?}");
        assert!(error.to_string().contains("not a .npy"), "{error}");
    }
}
