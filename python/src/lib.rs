//! `autoscaler._native`: the extension module under the `autoscaler` Python package.
//!
//! Everything here is a thin layer over the `autoscaler-tools` crate, the library the
//! `autoscaler` CLI is made of: the same model loading (`Backend`), extraction, matching
//! (`match_points` with the CLI's option mapping), interpolation, evaluation, `.npy` files and
//! model identity. Python-facing names, docstrings and argument normalisation live in the
//! package's Python files (`autoscaler/__init__.py`); this module checks every array it is
//! given (type, dtype, rank, shape, emptiness, contiguity, size) before any work and raises the
//! package's exceptions with the library's messages.
//!
//! - `model`: `Model` (load, info, extract) and the CLI's picture reader;
//! - `matching`: sparse matching, dense flow and evaluation on arrays;
//! - `files`: descriptor `.npy` files with their model identity, and the identity rule;
//! - `bench`: the engine's Rust API prepared once, for `bench/overhead.py`.

mod bench;
mod files;
mod matching;
mod model;

use numpy::{
    dtype, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyList, PyType};

use autoscaler_tools::cli::input::InputImage;

// ---------------------------------------------------------------------------------------------
// Exceptions: classes of autoscaler/_errors.py (so that ImageError and MatchError can also be
// ValueErrors), imported once.

#[derive(Clone, Copy)]
enum Kind {
    Model,
    Image,
    Match,
}

fn raise(py: Python<'_>, kind: Kind, message: impl Into<String>) -> PyErr {
    static MODEL: PyOnceLock<Py<PyType>> = PyOnceLock::new();
    static IMAGE: PyOnceLock<Py<PyType>> = PyOnceLock::new();
    static MATCH: PyOnceLock<Py<PyType>> = PyOnceLock::new();
    let (cell, name) = match kind {
        Kind::Model => (&MODEL, "ModelError"),
        Kind::Image => (&IMAGE, "ImageError"),
        Kind::Match => (&MATCH, "MatchError"),
    };
    match cell.import(py, "autoscaler._errors", name) {
        Ok(class) => PyErr::from_type(class.clone(), message.into()),
        Err(e) => e,
    }
}

/// The OSError subclass Python raises for `kind` (FileNotFoundError, PermissionError, ...).
fn io_error(kind: std::io::ErrorKind, message: String) -> PyErr {
    use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyPermissionError};
    match kind {
        std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(message),
        std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(message),
        _ => PyOSError::new_err(message),
    }
}

fn value_error(message: impl Into<String>) -> PyErr {
    pyo3::exceptions::PyValueError::new_err(message.into())
}

// ---------------------------------------------------------------------------------------------
// Arrays in.

/// `obj` as a numpy array, or `kind`'s error naming `what` and the type given.
fn as_array<'a, 'py>(
    obj: &'a Bound<'py, PyAny>,
    kind: Kind,
    what: &str,
) -> PyResult<&'a Bound<'py, PyUntypedArray>> {
    obj.cast::<PyUntypedArray>().map_err(|_| {
        let type_name = obj
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "?".into());
        raise(
            obj.py(),
            kind,
            format!("{what} must be a numpy array, got {type_name}"),
        )
    })
}

fn dtype_name(array: &Bound<'_, PyUntypedArray>) -> String {
    array
        .dtype()
        .str()
        .map(|s| s.to_string())
        .unwrap_or_else(|_| "?".into())
}

/// An `H×W×3` (RGB, or BGR with `bgr`) or `H×W` / `H×W×1` (gray) `uint8` C-contiguous array
/// as the CLI's [`InputImage`]: 8-bit RGB, gray replicated to R = G = B as the CLI does for a
/// gray PNG.
fn image_from_array(image: &Bound<'_, PyAny>, bgr: bool) -> PyResult<InputImage> {
    let py = image.py();
    let fail = |message: String| raise(py, Kind::Image, message);
    let array = as_array(image, Kind::Image, "the image")?;
    if !array.dtype().is_equiv_to(&dtype::<u8>(py)) {
        return Err(fail(format!(
            "the image must be uint8 (8-bit pixels), got dtype {}",
            dtype_name(array)
        )));
    }
    let shape = array.shape().to_vec();
    let (h, w, channels) = match shape[..] {
        [h, w] => (h, w, 1),
        [h, w, c @ (1 | 3)] => (h, w, c),
        [_, _, c] => {
            return Err(fail(format!(
                "the image must have 3 channels (RGB) or 1 (gray), this one has shape {shape:?} \
                 ({c} channels{})",
                if c == 4 {
                    "; drop the alpha channel: image[..., :3]"
                } else {
                    ""
                }
            )))
        }
        _ => {
            return Err(fail(format!(
                "the image must have shape (H, W, 3) or (H, W), got shape {shape:?}"
            )))
        }
    };
    if h == 0 || w == 0 {
        return Err(fail(format!("the image is empty: shape {shape:?}")));
    }
    if h > autoscaler::MAX_DIMENSION || w > autoscaler::MAX_DIMENSION {
        return Err(fail(format!(
            "the image is {w}×{h} pixels; the engine takes at most {} on a side",
            autoscaler::MAX_DIMENSION
        )));
    }
    if !array.is_c_contiguous() {
        return Err(fail(
            "the image must be C-contiguous (a crop, a transpose or image[..., ::-1] is a \
             strided view): pass np.ascontiguousarray(image)"
                .to_string(),
        ));
    }
    let typed = array
        .cast::<PyArrayDyn<u8>>()
        .map_err(|_| fail("the image must be uint8".into()))?;
    let readonly = typed.try_readonly().map_err(|e| fail(e.to_string()))?;
    let pixels = readonly.as_slice().map_err(|e| fail(e.to_string()))?;
    // One copy, so the engine never reads memory that Python code could change while the GIL
    // is released.
    let rgb: Vec<u8> = match (channels, bgr) {
        (3, false) => pixels.to_vec(),
        (3, true) => pixels
            .chunks_exact(3)
            .flat_map(|p| [p[2], p[1], p[0]])
            .collect(),
        _ => pixels.iter().flat_map(|&v| [v, v, v]).collect(),
    };
    let rgb = image::RgbImage::from_raw(w as u32, h as u32, rgb)
        .ok_or_else(|| fail("the image buffer does not match its shape".into()))?;
    Ok(InputImage {
        rgb,
        was_gray: channels == 1,
    })
}

/// A JSON value as the Python object `json.loads` would give.
fn json_to_py<'py>(py: Python<'py>, value: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    use pyo3::IntoPyObjectExt;
    use serde_json::Value;
    Ok(match value {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => b.into_bound_py_any(py)?,
        Value::Number(n) => match (n.as_i64(), n.as_u64()) {
            (Some(i), _) => i.into_bound_py_any(py)?,
            (None, Some(u)) => u.into_bound_py_any(py)?,
            _ => n.as_f64().unwrap_or(f64::NAN).into_bound_py_any(py)?,
        },
        Value::String(s) => s.into_bound_py_any(py)?,
        Value::Array(items) => {
            let list = PyList::empty(py);
            for item in items {
                list.append(json_to_py(py, item)?)?;
            }
            list.into_any()
        }
        Value::Object(fields) => {
            let dict = PyDict::new(py);
            for (key, item) in fields {
                dict.set_item(key, json_to_py(py, item)?)?;
            }
            dict.into_any()
        }
    })
}

/// The `autoscaler._native` module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    model::register(m)?;
    matching::register(m)?;
    files::register(m)?;
    bench::register(m)?;
    m.add("MAX_DIMENSION", autoscaler::MAX_DIMENSION)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
