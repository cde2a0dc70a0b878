//! The engine's Rust API prepared once on one image, for `bench/overhead.py`.

use pyo3::prelude::*;

use autoscaler_tools::cli::backend::Backend;

use crate::model::NativeModel;
use crate::{image_from_array, raise, Kind};

/// The engine's own API as a Rust program uses it on one image (`bench/overhead.py`): the
/// model parsed, prepared (`Prepared::new`) and planned (`Plan::new`, one untiled band, as
/// `extract(threads=1)` runs) once, scratch allocated once; [`RustApi::run`] is then one
/// `extract_planned` into a new output vector. Its model, prepared weights and pixels are
/// leaked (they must outlive the borrowing engine state): a benchmark tool, made once.
#[pyclass(frozen, module = "autoscaler._native", name = "_RustApi")]
struct RustApi {
    prepared: autoscaler::Prepared<'static, 'static>,
    plan: autoscaler::Plan,
    view: autoscaler::ImageView<'static>,
    scratch: std::sync::Mutex<Vec<i8>>,
    output_len: usize,
    channels: usize,
}

#[pymethods]
impl RustApi {
    #[new]
    fn py_new(py: Python<'_>, model: &NativeModel, image: &Bound<'_, PyAny>) -> PyResult<Self> {
        let input = image_from_array(image, false)?;
        let Backend::Int8 { blob, .. } = &*model.backend else {
            return Err(raise(py, Kind::Model, "not an int8 model"));
        };
        let fail = |e: String| raise(py, Kind::Model, e);
        let blob: &'static [u8] = Box::leak(blob.to_vec().into_boxed_slice());
        let parsed = autoscaler::Model::parse(blob).map_err(|e| fail(e.to_string()))?;
        let model: &'static autoscaler::Model<'static> = Box::leak(Box::new(parsed));
        let (channels, format) = if model.input() == autoscaler::InputKind::Gray {
            (1, autoscaler::PixelFormat::Gray8)
        } else {
            (3, autoscaler::PixelFormat::Rgb8)
        };
        let pixels: &'static [u8] = Box::leak(input.model_pixels(channels).into_boxed_slice());
        let (w, h) = (input.width(), input.height());
        let view =
            autoscaler::ImageView::packed(pixels, w, h, format).map_err(|e| fail(e.to_string()))?;
        let kernel = autoscaler_tools::cli::backend::kernel_from_env().map_err(|e| fail(e.0))?;
        let memory: &'static mut [i64] =
            Box::leak(vec![0i64; autoscaler::prepared_len(model, kernel)].into_boxed_slice());
        let prepared =
            autoscaler::Prepared::new(model, kernel, memory).map_err(|e| fail(e.to_string()))?;
        let config = autoscaler::ExtractConfig::new(w, h);
        let plan = autoscaler::Plan::new(model, w, h, &config).map_err(|e| fail(e.to_string()))?;
        let scratch = std::sync::Mutex::new(vec![0i8; plan.scratch_len()]);
        let c = model.descriptor_channels();
        Ok(RustApi {
            prepared,
            plan,
            view,
            scratch,
            output_len: w * h * c,
            channels: c,
        })
    }

    /// One extraction (the GIL released); returns the number of descriptor bytes.
    fn run(&self, py: Python<'_>) -> PyResult<usize> {
        py.detach(|| -> Result<usize, String> {
            let mut scratch = self
                .scratch
                .lock()
                .map_err(|_| "scratch poisoned".to_string())?;
            let (w, c) = (self.view.width(), self.channels);
            let mut out = vec![0i8; self.output_len];
            let mut sink = |t: &autoscaler::DescriptorTile<'_>| -> Result<(), ()> {
                for row in 0..t.height {
                    let src = &t.descriptors[row * t.width * c..(row + 1) * t.width * c];
                    let at = ((t.y + row) * w + t.x) * c;
                    out[at..at + t.width * c].copy_from_slice(src);
                }
                Ok(())
            };
            autoscaler::extract_planned(
                &self.prepared,
                &self.plan,
                &self.view,
                &mut scratch,
                &mut sink,
            )
            .map_err(|e| format!("{e:?}"))?;
            Ok(std::hint::black_box(out).len())
        })
        .map_err(|e| raise(py, Kind::Model, e))
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<RustApi>()?;
    Ok(())
}
