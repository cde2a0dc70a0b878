//! `Model`: a blob loaded as the CLI loads it, its figures, and extraction into numpy arrays
//! (the GIL released while the engine runs); the CLI's picture reader.

use std::borrow::Cow;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use numpy::ndarray::Array3;
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use autoscaler_tools::cli::backend::{all_cores, Backend};
use autoscaler_tools::cli::embedded::{EMBEDDED_BLOB, EMBEDDED_FLOAT};
use autoscaler_tools::cli::info::ModelInfo;
use autoscaler_tools::cli::input::load_image;
use autoscaler_tools::cli::ModelArgs;
use autoscaler_tools::identity::ModelIdentity;
use autoscaler_tools::npy::AnyDescriptorMap;

use crate::{image_from_array, json_to_py, raise, value_error, Kind};

/// Where the f32 reference of a model comes from, for `extract(reference=True)`.
enum FloatSource {
    Embedded,
    Files { weights: PathBuf, config: PathBuf },
    None(String),
}

/// A loaded int8 model (`autoscaler.Model` wraps it).
#[pyclass(frozen, module = "autoscaler._native", name = "Model")]
pub(crate) struct NativeModel {
    pub(crate) backend: Arc<Backend>,
    identity: ModelIdentity,
    untrained: bool,
    float_source: FloatSource,
    float: OnceLock<Result<Arc<(Backend, ModelIdentity)>, String>>,
}

pub(crate) fn int8_args(path: Option<PathBuf>) -> ModelArgs {
    ModelArgs {
        model: path,
        float: false,
        weights: None,
        config: None,
        tile: None,
    }
}

fn float_args(weights: Option<PathBuf>, config: Option<PathBuf>) -> ModelArgs {
    ModelArgs {
        model: None,
        float: true,
        weights,
        config,
        tile: None,
    }
}

impl NativeModel {
    fn new(backend: Backend, float_source: FloatSource) -> Self {
        let identity = backend.identity();
        let untrained = backend.is_untrained();
        NativeModel {
            backend: Arc::new(backend),
            identity,
            untrained,
            float_source,
            float: OnceLock::new(),
        }
    }

    fn float_backend(&self) -> Result<Arc<(Backend, ModelIdentity)>, String> {
        self.float
            .get_or_init(|| {
                let args = match &self.float_source {
                    FloatSource::Embedded => float_args(None, None),
                    FloatSource::Files { weights, config } => {
                        float_args(Some(weights.clone()), Some(config.clone()))
                    }
                    FloatSource::None(why) => return Err(why.clone()),
                };
                let backend = Backend::from_args(&args).map_err(|e| e.0)?;
                let identity = backend.identity();
                Ok(Arc::new((backend, identity)))
            })
            .clone()
    }
}

#[pymethods]
impl NativeModel {
    /// `Model(path=None)`: the blob at `path`, or the embedded default model.
    #[new]
    #[pyo3(signature = (path=None))]
    fn py_new(py: Python<'_>, path: Option<PathBuf>) -> PyResult<Self> {
        let backend = Backend::from_args(&int8_args(path.clone()))
            .map_err(|e| raise(py, Kind::Model, e.0))?;
        let float_source = match &path {
            None if EMBEDDED_FLOAT.is_some() => FloatSource::Embedded,
            None => FloatSource::None("this build embeds no float model".into()),
            Some(path) => {
                let (weights, config) = (
                    path.with_extension("safetensors"),
                    path.with_extension("json"),
                );
                if weights.is_file() && config.is_file() {
                    FloatSource::Files { weights, config }
                } else {
                    FloatSource::None(format!(
                        "no float weights beside {} (reference=True needs {} and {})",
                        path.display(),
                        weights.display(),
                        config.display()
                    ))
                }
            }
        };
        Ok(NativeModel::new(backend, float_source))
    }

    /// `Model.from_bytes(blob, name)`: a blob held in memory.
    #[staticmethod]
    #[pyo3(signature = (blob, name="<bytes>"))]
    fn from_bytes(py: Python<'_>, blob: Vec<u8>, name: &str) -> PyResult<Self> {
        let backend = Backend::from_blob(name.to_string(), Cow::Owned(blob), false, None)
            .map_err(|e| raise(py, Kind::Model, e.0))?;
        let why = format!(
            "model {name} was made from bytes: reference=True needs the float weights (load \
             the model from a file with its .safetensors and .json beside it)"
        );
        Ok(NativeModel::new(backend, FloatSource::None(why)))
    }

    /// The model's name (file stem or the embedded model's name).
    #[getter]
    fn name(&self) -> &str {
        &self.identity.name
    }

    /// `sha256:` and the hex SHA-256 of the blob.
    #[getter]
    fn digest(&self) -> &str {
        &self.identity.digest
    }

    /// The blob's bytes (a copy).
    #[getter]
    fn blob<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        match &*self.backend {
            Backend::Int8 { blob, .. } => PyBytes::new(py, blob),
            Backend::Float { .. } => PyBytes::new(py, &[]),
        }
    }

    /// Whether this is the random-init test model some builds embed.
    #[getter]
    fn untrained(&self) -> bool {
        self.untrained
    }

    /// The figures of `autoscaler info --json`, plus the digest and the descriptor scale.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let Backend::Int8 { blob, .. } = &*self.backend else {
            return Err(raise(py, Kind::Model, "not an int8 model"));
        };
        let model =
            autoscaler::Model::parse(blob).map_err(|e| raise(py, Kind::Model, e.to_string()))?;
        let info =
            ModelInfo::of(&self.identity.name, &model).map_err(|e| raise(py, Kind::Model, e.0))?;
        // Every field of `autoscaler info --json`, under its names, then what it lacks.
        let mut value =
            serde_json::to_value(&info).map_err(|e| raise(py, Kind::Model, e.to_string()))?;
        if let serde_json::Value::Object(fields) = &mut value {
            let extra = serde_json::json!({
                "digest": self.identity.digest,
                "channels": info.descriptor_channels,
                "input": match model.input() {
                    autoscaler::InputKind::Gray => "gray",
                    _ => "rgb",
                },
                "descriptor_scale": model.descriptor_scale(),
                "info_size": [
                    autoscaler_tools::cli::info::INFO_WIDTH,
                    autoscaler_tools::cli::info::INFO_HEIGHT,
                ],
                "untrained": self.untrained,
            });
            if let serde_json::Value::Object(extra) = extra {
                fields.extend(extra);
            }
        }
        let dict = json_to_py(py, &value)?.cast_into::<PyDict>()?;
        Ok(dict)
    }

    /// `(descriptors, name, digest, descriptor_scale)`; see `autoscaler.Model.extract`.
    #[pyo3(signature = (image, *, threads=None, tile=None, dtype=None, bgr=false, reference=false))]
    #[allow(clippy::too_many_arguments)]
    fn extract<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        threads: Option<usize>,
        tile: Option<usize>,
        dtype: Option<&str>,
        bgr: bool,
        reference: bool,
    ) -> PyResult<(Bound<'py, PyAny>, String, String, Option<f32>)> {
        let as_float =
            match (dtype, reference) {
                (None | Some("int8"), false) => false,
                (None | Some("float32"), true) | (Some("float32"), false) => true,
                (Some("int8"), true) => return Err(value_error(
                    "reference=True runs the f32 reference, whose descriptors are float32: pass \
                     dtype='float32' or leave dtype out",
                )),
                (Some(other), _) => {
                    return Err(value_error(format!(
                        "dtype must be 'int8' or 'float32', got {other:?}"
                    )))
                }
            };
        if threads == Some(0) {
            return Err(value_error("threads must be at least 1"));
        }
        if tile == Some(0) {
            return Err(value_error("tile must be at least 1"));
        }
        if reference && tile.is_some() {
            return Err(value_error(
                "tile sets the int8 engine's tiles; the f32 reference has none",
            ));
        }
        let input = image_from_array(image, bgr)?;
        let threads = threads.unwrap_or_else(all_cores);
        let (backend, identity) = if reference {
            let pair = self
                .float_backend()
                .map_err(|e| raise(py, Kind::Model, e))?;
            let identity = pair.1.clone();
            (EitherBackend::Float(pair), identity)
        } else {
            (
                EitherBackend::Int8(self.backend.clone()),
                self.identity.clone(),
            )
        };
        let scale = if reference {
            None
        } else {
            self.backend.descriptor_scale()
        };
        let result = py.detach(move || {
            let backend = backend.get();
            let extraction = backend.extract_with_tile(&input, false, threads, tile, &|_, _| {})?;
            let (w, h, c) = extraction.descriptors.shape();
            Ok::<_, autoscaler_tools::cli::CliError>((extraction.descriptors, w, h, c))
        });
        let (descriptors, w, h, c) = result.map_err(|e| raise(py, Kind::Model, e.0))?;
        let array = match descriptors {
            AnyDescriptorMap::Int8(map) if !as_float => {
                Array3::from_shape_vec((h, w, c), map.into_data())
                    .map_err(|e| raise(py, Kind::Model, e.to_string()))?
                    .into_pyarray(py)
                    .into_any()
            }
            AnyDescriptorMap::Int8(map) => {
                let s = scale.unwrap_or(1.0);
                let data: Vec<f32> = map.data().iter().map(|&q| f32::from(q) * s).collect();
                Array3::from_shape_vec((h, w, c), data)
                    .map_err(|e| raise(py, Kind::Model, e.to_string()))?
                    .into_pyarray(py)
                    .into_any()
            }
            AnyDescriptorMap::Float(map) => Array3::from_shape_vec((h, w, c), map.into_data())
                .map_err(|e| raise(py, Kind::Model, e.to_string()))?
                .into_pyarray(py)
                .into_any(),
        };
        Ok((array, identity.name, identity.digest, scale))
    }

    fn __repr__(&self) -> String {
        let Backend::Int8 { blob, .. } = &*self.backend else {
            return format!("Model({:?})", self.identity.name);
        };
        match autoscaler::Model::parse(blob) {
            Ok(model) => format!(
                "Model({:?}, {} descriptor channels, {})",
                self.identity.name,
                model.descriptor_channels(),
                self.identity.short().split_once(' ').map_or("", |(_, d)| d)
            ),
            Err(_) => format!("Model({:?})", self.identity.name),
        }
    }
}

/// The backend one extraction runs on, owned by the closure that runs without the GIL.
enum EitherBackend {
    Int8(Arc<Backend>),
    Float(Arc<(Backend, ModelIdentity)>),
}

impl EitherBackend {
    fn get(&self) -> &Backend {
        match self {
            EitherBackend::Int8(b) => b,
            EitherBackend::Float(pair) => &pair.0,
        }
    }
}

/// The name of the embedded model, or None when this build embeds none.
#[pyfunction]
fn embedded_model_name() -> Option<&'static str> {
    EMBEDDED_BLOB.map(|(name, _, _)| name)
}

/// The CLI's picture loader: 8-bit gray or colour PNG/JPEG as an `(H, W, 3)` uint8 array.
#[pyfunction]
fn read_image<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyAny>> {
    let image = load_image(&path).map_err(|e| raise(py, Kind::Image, e.0))?;
    let (w, h) = (image.width(), image.height());
    Ok(Array3::from_shape_vec((h, w, 3), image.rgb.into_raw())
        .map_err(|e| raise(py, Kind::Image, e.to_string()))?
        .into_pyarray(py)
        .into_any())
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeModel>()?;
    m.add_function(wrap_pyfunction!(embedded_model_name, m)?)?;
    m.add_function(wrap_pyfunction!(read_image, m)?)?;
    Ok(())
}
