//! Descriptor `.npy` files with their model identity (the sidecar of FORMAT.md §3.1, written
//! and read by the tools crate as the CLI does), and the rule `match` applies to identities.

use std::path::PathBuf;

use numpy::ndarray::Array3;
use numpy::IntoPyArray;
use pyo3::prelude::*;

use autoscaler_tools::identity::{
    check_same_model, provenance_of, read_identified, write_identified, ModelIdentity, Provenance,
};
use autoscaler_tools::npy::{
    descriptors_from_bytes, write_descriptors, AnyDescriptorMap, NpyError,
};

use crate::matching::descriptors_from_array;
use crate::{io_error, raise, value_error, Kind};

/// Writes descriptors as `.npy` and, with an identity, its sidecar (`autoscaler.save`).
#[pyfunction]
#[pyo3(signature = (path, descriptors, name=None, digest=None, descriptor_scale=None))]
fn save(
    py: Python<'_>,
    path: PathBuf,
    descriptors: &Bound<'_, PyAny>,
    name: Option<String>,
    digest: Option<String>,
    descriptor_scale: Option<f32>,
) -> PyResult<()> {
    let map = descriptors_from_array(descriptors, "descriptors")?;
    let is_npy = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    if !is_npy {
        return Err(value_error(format!("{}: must end in .npy", path.display())));
    }
    py.detach(|| match (name, digest) {
        (Some(name), Some(digest)) => write_identified(
            &path,
            &map,
            &ModelIdentity { name, digest },
            descriptor_scale,
        )
        .map_err(std::io::Error::other),
        _ => write_descriptors(&path, &map)
            .map_err(|e| std::io::Error::other(format!("{}: {e}", path.display()))),
    })
    .map_err(|e| io_error(e.kind(), e.to_string()))
}

/// `(array, identity or None, reason or None)` of a descriptor `.npy` (`autoscaler.load`).
#[pyfunction]
#[allow(clippy::type_complexity)]
fn load<'py>(
    py: Python<'py>,
    path: PathBuf,
) -> PyResult<(
    Bound<'py, PyAny>,
    Option<(String, String, Option<f32>)>,
    Option<String>,
)> {
    let (map, provenance) = py.detach(|| read_identified(&path)).map_err(|e| match e {
        NpyError::Io { ref source, .. } => io_error(source.kind(), e.to_string()),
        e => value_error(e.to_string()),
    })?;
    let (w, h, c) = map.shape();
    let array = match map {
        AnyDescriptorMap::Int8(m) => Array3::from_shape_vec((h, w, c), m.into_data())
            .map_err(|e| raise(py, Kind::Match, e.to_string()))?
            .into_pyarray(py)
            .into_any(),
        AnyDescriptorMap::Float(m) => Array3::from_shape_vec((h, w, c), m.into_data())
            .map_err(|e| raise(py, Kind::Match, e.to_string()))?
            .into_pyarray(py)
            .into_any(),
    };
    Ok(match provenance {
        Provenance::Known(sidecar) => (
            array,
            Some((
                sidecar.model.name,
                sidecar.model.digest,
                sidecar.descriptor_scale,
            )),
            None,
        ),
        Provenance::Unknown { reason } => (array, None, Some(reason)),
    })
}

/// Whether `path` holds a `.npy` with a sidecar that describes it, by the model `digest`
/// (`autoscaler.batch`'s test for a finished output).
#[pyfunction]
fn is_complete(py: Python<'_>, path: PathBuf, digest: &str) -> bool {
    py.detach(|| {
        std::fs::read(&path).is_ok_and(|bytes| {
            descriptors_from_bytes(&bytes, &path).is_ok()
                && matches!(
                    provenance_of(&path, &bytes),
                    Provenance::Known(s) if s.model.digest == digest
                )
        })
    })
}

/// The rule of `match`: raises MatchError for two different models, returns the warning for a
/// map without identity beside one with.
#[pyfunction]
#[pyo3(signature = (a, b, label_a="A", label_b="B"))]
fn check_models(
    py: Python<'_>,
    a: Option<(String, String)>,
    b: Option<(String, String)>,
    label_a: &str,
    label_b: &str,
) -> PyResult<Option<String>> {
    let id = |x: Option<(String, String)>| x.map(|(name, digest)| ModelIdentity { name, digest });
    let (a, b) = (id(a), id(b));
    check_same_model(a.as_ref(), b.as_ref(), label_a, label_b)
        .map_err(|e| raise(py, Kind::Match, e))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(save, m)?)?;
    m.add_function(wrap_pyfunction!(load, m)?)?;
    m.add_function(wrap_pyfunction!(is_complete, m)?)?;
    m.add_function(wrap_pyfunction!(check_models, m)?)?;
    Ok(())
}
