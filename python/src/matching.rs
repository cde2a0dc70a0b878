//! Sparse matching (the CLI's pipeline and option mapping), dense flow and evaluation, on numpy
//! arrays.

use std::path::PathBuf;

use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{
    dtype, IntoPyArray, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyReadonlyArray2,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use autoscaler_tools::cli::matching::{
    match_options, GeometryArg, SearchArg, SearchArgs, SimilarityArg,
};
use autoscaler_tools::evaluate::{corner_error, evaluate, evaluate_homography, read_ground_truth};
use autoscaler_tools::flow::edges::luma;
use autoscaler_tools::flow::{interpolate, seeds_from_matches, InterpolationOptions, Method};
use autoscaler_tools::flow_io::{Disparity, Flow};
use autoscaler_tools::matching::{
    grid_points, match_points, DescriptorElement, DescriptorMap, Match, MatchResult, StageCount,
};
use autoscaler_tools::npy::AnyDescriptorMap;

use crate::model::int8_args;
use crate::{as_array, dtype_name, image_from_array, raise, value_error, Kind};

/// An `(H, W, C)` int8 or float32 array (any strides) as a descriptor map.
pub(crate) fn descriptors_from_array(
    obj: &Bound<'_, PyAny>,
    what: &str,
) -> PyResult<AnyDescriptorMap> {
    let py = obj.py();
    let fail = |message: String| raise(py, Kind::Match, message);
    let array = as_array(obj, Kind::Match, what)?;
    let shape = array.shape().to_vec();
    let [h, w, c] = shape[..] else {
        return Err(fail(format!(
            "{what} must have shape (H, W, C), got shape {shape:?}"
        )));
    };
    if h == 0 || w == 0 || c == 0 {
        return Err(fail(format!("{what} is empty: shape {shape:?}")));
    }
    let dt = array.dtype();
    if dt.is_equiv_to(&dtype::<i8>(py)) {
        let typed = array.cast::<PyArrayDyn<i8>>()?;
        let data: Vec<i8> = typed.try_readonly()?.as_array().iter().copied().collect();
        let map = DescriptorMap::new(w, h, c, data).map_err(|e| fail(e.to_string()))?;
        Ok(AnyDescriptorMap::Int8(map))
    } else if dt.is_equiv_to(&dtype::<f32>(py)) {
        let typed = array.cast::<PyArrayDyn<f32>>()?;
        let data: Vec<f32> = typed.try_readonly()?.as_array().iter().copied().collect();
        if data.iter().any(|v| !v.is_finite()) {
            return Err(fail(format!("{what} contains non-finite values")));
        }
        let map = DescriptorMap::new(w, h, c, data).map_err(|e| fail(e.to_string()))?;
        Ok(AnyDescriptorMap::Float(map))
    } else {
        Err(fail(format!(
            "{what} must be int8 or float32 descriptors, got dtype {}",
            dtype_name(array)
        )))
    }
}

/// Rows of an `(N, 2)` float32 array as points.
fn points_f32(array: &PyReadonlyArray2<'_, f32>) -> Vec<[f32; 2]> {
    array
        .as_array()
        .rows()
        .into_iter()
        .map(|r| [r[0], r[1]])
        .collect()
}

fn matches_from_arrays(
    py: Python<'_>,
    sources: PyReadonlyArray2<'_, f32>,
    targets: PyReadonlyArray2<'_, f32>,
    scores: Option<Vec<f64>>,
) -> PyResult<Vec<Match>> {
    let (a, b) = (points_f32(&sources), points_f32(&targets));
    if sources.shape()[1] != 2 || targets.shape()[1] != 2 || a.len() != b.len() {
        return Err(raise(
            py,
            Kind::Match,
            format!(
                "matches need (N, 2) source and target points, got {:?} and {:?}",
                sources.shape(),
                targets.shape()
            ),
        ));
    }
    Ok(a.iter()
        .zip(&b)
        .enumerate()
        .map(|(i, (p, q))| Match {
            x: p[0],
            y: p[1],
            x2: q[0],
            y2: q[1],
            score: scores
                .as_ref()
                .and_then(|s| s.get(i))
                .copied()
                .unwrap_or(f64::NAN),
        })
        .collect())
}

fn run_matching<T: DescriptorElement>(
    a: &DescriptorMap<T>,
    b: &DescriptorMap<T>,
    points: &[(usize, usize)],
    options: &autoscaler_tools::matching::MatchOptions,
) -> Result<MatchResult, String> {
    match_points(a, b, points, options, &|_| {}).map_err(|e| e.to_string())
}

fn stages_list<'py>(py: Python<'py>, stages: &[StageCount]) -> PyResult<Bound<'py, PyList>> {
    let rows: Vec<(String, usize)> = stages
        .iter()
        .map(|s| (s.stage.clone(), s.remaining))
        .collect();
    PyList::new(py, rows)
}

/// Sparse matches of descriptor maps A → B with the CLI's options; a dict of arrays
/// (`autoscaler.match`, which checks the models first).
#[pyfunction]
#[pyo3(signature = (
    a, b, *, points=None, step=8, whole_image=false, search=None, threads=None, similarity=None,
    radius=None, radius_y=None, fb_threshold=None, no_fb=false, mutual=false, min_score=None,
    ratio=None, subpixel=true, support=None, support_radius=None, support_tolerance=None,
    geometry=None, inlier_threshold=None, seed=None
))]
#[allow(clippy::too_many_arguments)]
fn match_maps<'py>(
    py: Python<'py>,
    a: &Bound<'py, PyAny>,
    b: &Bound<'py, PyAny>,
    points: Option<PyReadonlyArray2<'py, i64>>,
    step: usize,
    whole_image: bool,
    search: Option<&str>,
    threads: Option<usize>,
    similarity: Option<&str>,
    radius: Option<usize>,
    radius_y: Option<usize>,
    fb_threshold: Option<f32>,
    no_fb: bool,
    mutual: bool,
    min_score: Option<f64>,
    ratio: Option<f64>,
    subpixel: bool,
    support: Option<usize>,
    support_radius: Option<usize>,
    support_tolerance: Option<f32>,
    geometry: Option<&str>,
    inlier_threshold: Option<f64>,
    seed: Option<u64>,
) -> PyResult<Bound<'py, PyDict>> {
    // The CLI's conflicts and requirements (clap checks them there).
    let conflicts = |name: &str, given: bool, other: &str, ok: bool| -> PyResult<()> {
        if given && !ok {
            Err(value_error(format!("{name} needs {other}")))
        } else {
            Ok(())
        }
    };
    for (name, given) in [
        ("radius", radius.is_some()),
        ("radius_y", radius_y.is_some()),
        ("fb_threshold", fb_threshold.is_some()),
        ("no_fb", no_fb),
    ] {
        if whole_image && given {
            return Err(value_error(format!(
                "{name} applies to the window search; whole_image=True searches all of B \
                 (the CLI's --{} conflicts with --whole-image)",
                name.replace('_', "-")
            )));
        }
    }
    conflicts(
        "threads",
        threads.is_some(),
        "whole_image=True",
        whole_image,
    )?;
    conflicts("search", search.is_some(), "whole_image=True", whole_image)?;
    conflicts(
        "support_radius",
        support_radius.is_some(),
        "support",
        support.is_some(),
    )?;
    conflicts(
        "support_tolerance",
        support_tolerance.is_some(),
        "support",
        support.is_some(),
    )?;
    conflicts(
        "inlier_threshold",
        inlier_threshold.is_some(),
        "geometry",
        geometry.is_some(),
    )?;
    conflicts("seed", seed.is_some(), "geometry", geometry.is_some())?;
    if no_fb && fb_threshold.is_some() {
        return Err(value_error("no_fb skips the check that fb_threshold sets"));
    }
    if threads == Some(0) {
        return Err(value_error("threads must be at least 1"));
    }
    if step == 0 && points.is_none() {
        return Err(value_error("step must be at least 1"));
    }
    let similarity = match similarity {
        None => None,
        Some("cosine") => Some(SimilarityArg::Cosine),
        Some("dot") => Some(SimilarityArg::Dot),
        Some(other) => {
            return Err(value_error(format!(
                "similarity must be 'cosine' or 'dot', got {other:?}"
            )))
        }
    };
    let whole_image_search = match search {
        None | Some("coarse-to-fine") => SearchArg::CoarseToFine,
        Some("exhaustive") => SearchArg::Exhaustive,
        Some(other) => {
            return Err(value_error(format!(
                "search must be 'coarse-to-fine' or 'exhaustive', got {other:?}"
            )))
        }
    };
    let geometry = match geometry {
        None => None,
        Some("homography") => Some(GeometryArg::Homography),
        Some("fundamental") => Some(GeometryArg::Fundamental),
        Some(other) => {
            return Err(value_error(format!(
                "geometry must be 'homography' or 'fundamental', got {other:?}"
            )))
        }
    };
    let search = SearchArgs {
        step,
        points: None,
        whole_image,
        search: whole_image_search,
        // The CLI's guard before it loads pictures; here the maps are the caller's already.
        max_memory: None,
        threads,
        similarity,
        radius: radius.unwrap_or(32),
        radius_y,
        fb_threshold: fb_threshold.unwrap_or(3.0),
        no_fb,
        mutual,
        min_score,
        ratio,
        no_subpixel: !subpixel,
        support,
        support_radius: support_radius.unwrap_or(8),
        support_tolerance: support_tolerance.unwrap_or(1.0),
        geometry,
        inlier_threshold: inlier_threshold.unwrap_or(3.0),
        seed: seed.unwrap_or(0),
        model: int8_args(None),
    };
    let options = match_options(&search);
    let map_a = descriptors_from_array(a, "descriptors A")?;
    let map_b = descriptors_from_array(b, "descriptors B")?;
    let (wa, ha, ca) = map_a.shape();
    let (_, _, cb) = map_b.shape();
    if ca != cb {
        return Err(raise(
            py,
            Kind::Match,
            format!("A has {ca} descriptor channels but B has {cb}"),
        ));
    }
    let points: Vec<(usize, usize)> = match &points {
        Some(array) => {
            if array.shape()[1] != 2 {
                return Err(raise(
                    py,
                    Kind::Match,
                    format!("points must have shape (N, 2), got {:?}", array.shape()),
                ));
            }
            let mut out = Vec::with_capacity(array.shape()[0]);
            for row in array.as_array().rows() {
                let (x, y) = (row[0], row[1]);
                if x < 0 || y < 0 || x as u64 >= wa as u64 || y as u64 >= ha as u64 {
                    return Err(raise(
                        py,
                        Kind::Match,
                        format!("source point ({x}, {y}) is outside the {wa}×{ha} image A"),
                    ));
                }
                out.push((x as usize, y as usize));
            }
            out
        }
        None => grid_points(wa, ha, step).map_err(|e| raise(py, Kind::Match, e.to_string()))?,
    };
    let result = py
        .detach(|| match (&map_a, &map_b) {
            (AnyDescriptorMap::Int8(a), AnyDescriptorMap::Int8(b)) => {
                run_matching(a, b, &points, &options)
            }
            (AnyDescriptorMap::Float(a), AnyDescriptorMap::Float(b)) => {
                run_matching(a, b, &points, &options)
            }
            _ => Err("A and B descriptors have different dtypes (int8 vs float32)".into()),
        })
        .map_err(|e| raise(py, Kind::Match, e))?;
    let n = result.matches.len();
    let mut sources = Array2::<f32>::zeros((n, 2));
    let mut targets = Array2::<f32>::zeros((n, 2));
    let mut scores = Array1::<f64>::zeros(n);
    for (i, m) in result.matches.iter().enumerate() {
        sources[[i, 0]] = m.x;
        sources[[i, 1]] = m.y;
        targets[[i, 0]] = m.x2;
        targets[[i, 1]] = m.y2;
        scores[i] = m.score;
    }
    let dict = PyDict::new(py);
    dict.set_item("a", sources.into_pyarray(py))?;
    dict.set_item("b", targets.into_pyarray(py))?;
    dict.set_item("scores", scores.into_pyarray(py))?;
    dict.set_item("stages", stages_list(py, &result.stages)?)?;
    dict.set_item("size", (wa, ha))?;
    match &result.geometry {
        None => dict.set_item("geometry", py.None())?,
        Some(g) => {
            let geometry = PyDict::new(py);
            geometry.set_item("kind", g.kind.name())?;
            let matrix = Array2::from_shape_fn((3, 3), |(r, c)| g.matrix[r][c]);
            geometry.set_item("matrix", matrix.into_pyarray(py))?;
            geometry.set_item("inliers", g.inliers)?;
            geometry.set_item("threshold", g.threshold)?;
            dict.set_item("geometry", geometry)?;
        }
    }
    Ok(dict)
}

// ---------------------------------------------------------------------------------------------
// Flow and evaluation.

/// Dense flow of image A from matches (`autoscaler.flow`): `(H, W, 2)` float32, NaN where
/// invalid, and the interpolation's counts.
#[pyfunction]
#[pyo3(signature = (
    image, sources, targets, *, interpolation="affine", neighbours=None, tau=None,
    edge_weight=None, ridge=None, edge_sigma=None, outlier_threshold=None,
    no_outlier_filter=false, bgr=false
))]
#[allow(clippy::too_many_arguments)]
fn flow<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    sources: PyReadonlyArray2<'py, f32>,
    targets: PyReadonlyArray2<'py, f32>,
    interpolation: &str,
    neighbours: Option<usize>,
    tau: Option<f32>,
    edge_weight: Option<f32>,
    ridge: Option<f32>,
    edge_sigma: Option<f32>,
    outlier_threshold: Option<f32>,
    no_outlier_filter: bool,
    bgr: bool,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyDict>)> {
    let defaults = InterpolationOptions::default();
    let method = match interpolation {
        "affine" => Method::Affine,
        "nw" => Method::NadarayaWatson,
        "nearest" => Method::Nearest,
        other => {
            return Err(value_error(format!(
                "interpolation must be 'affine', 'nw' or 'nearest', got {other:?}"
            )))
        }
    };
    if no_outlier_filter && outlier_threshold.is_some() {
        return Err(value_error(
            "no_outlier_filter keeps every match; outlier_threshold sets the filter",
        ));
    }
    let options = InterpolationOptions {
        method,
        k: neighbours.unwrap_or(defaults.k),
        tau: tau.unwrap_or(defaults.tau),
        edge_weight: edge_weight.unwrap_or(defaults.edge_weight),
        ridge: ridge.unwrap_or(defaults.ridge),
        edge_sigma: edge_sigma.unwrap_or(defaults.edge_sigma),
        outlier_threshold: (!no_outlier_filter).then_some(outlier_threshold.unwrap_or(3.0)),
    };
    options.validate().map_err(|e| value_error(e.to_string()))?;
    let input = image_from_array(image, bgr)?;
    let matches = matches_from_arrays(py, sources, targets, None)?;
    let (width, height) = (input.width(), input.height());
    let (field, report) = py
        .detach(|| {
            let seeds = seeds_from_matches(&matches, width, height)?;
            interpolate(&luma(&input.rgb), width, height, &seeds, &options)
        })
        .map_err(|e| raise(py, Kind::Match, e.to_string()))?;
    let mut data = Vec::with_capacity(width * height * 2);
    for v in field.vectors() {
        data.extend_from_slice(&v.unwrap_or([f32::NAN, f32::NAN]));
    }
    let array = Array3::from_shape_vec((height, width, 2), data)
        .map_err(|e| raise(py, Kind::Match, e.to_string()))?
        .into_pyarray(py)
        .into_any();
    let counts = PyDict::new(py);
    counts.set_item("seeds", report.seeds)?;
    counts.set_item("outliers", report.outliers)?;
    counts.set_item("affine_cells", report.affine_cells)?;
    counts.set_item("mean_cells", report.mean_cells)?;
    Ok((array, counts))
}

/// A flow field from an `(H, W, 2)` float array (NaN or inf: invalid) or, for a rectified
/// pair, an `(H, W)` disparity (the CLI's disparity rule: flow `(−d, 0)`).
fn flow_from_array(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Flow> {
    let py = obj.py();
    let fail = |message: String| raise(py, Kind::Match, message);
    let array = as_array(obj, Kind::Match, what)?;
    let shape = array.shape().to_vec();
    let values: Vec<f32> = if array.dtype().is_equiv_to(&dtype::<f32>(py)) {
        array
            .cast::<PyArrayDyn<f32>>()?
            .try_readonly()?
            .as_array()
            .iter()
            .copied()
            .collect()
    } else if array.dtype().is_equiv_to(&dtype::<f64>(py)) {
        array
            .cast::<PyArrayDyn<f64>>()?
            .try_readonly()?
            .as_array()
            .iter()
            .map(|&v| v as f32)
            .collect()
    } else {
        return Err(fail(format!(
            "{what} must be float32 or float64, got dtype {}",
            dtype_name(array)
        )));
    };
    match shape[..] {
        [h, w, 2] if h > 0 && w > 0 => {
            let vectors = values
                .chunks_exact(2)
                .map(|v| (v[0].is_finite() && v[1].is_finite()).then_some([v[0], v[1]]))
                .collect();
            Flow::from_vectors(w, h, vectors).map_err(|e| fail(format!("{what}: {e}")))
        }
        [h, w] if h > 0 && w > 0 => {
            let values = values.iter().map(|&d| d.is_finite().then_some(d)).collect();
            Disparity::from_values(w, h, values)
                .map(|d| d.to_flow())
                .map_err(|e| fail(format!("{what}: {e}")))
        }
        _ => Err(fail(format!(
            "{what} must be a flow of shape (H, W, 2) or a disparity of shape (H, W), got \
             shape {shape:?}"
        ))),
    }
}

fn truth_flow(py: Python<'_>, gt: &Bound<'_, PyAny>, disp_scale: Option<f32>) -> PyResult<Flow> {
    if let Ok(path) = gt.extract::<PathBuf>() {
        return read_ground_truth(&path, disp_scale)
            .map_err(|e| raise(py, Kind::Match, e.to_string()));
    }
    flow_from_array(gt, "the ground truth")
}

fn report_json<T: serde::Serialize>(py: Python<'_>, report: &T) -> PyResult<String> {
    serde_json::to_string(report).map_err(|e| raise(py, Kind::Match, e.to_string()))
}

/// `autoscaler eval --flo` on arrays: a predicted flow against ground truth; the report as
/// JSON text (the CLI's `--json`).
#[pyfunction]
#[pyo3(signature = (predicted, gt, disp_scale=None))]
fn evaluate_flow(
    py: Python<'_>,
    predicted: &Bound<'_, PyAny>,
    gt: &Bound<'_, PyAny>,
    disp_scale: Option<f32>,
) -> PyResult<String> {
    let predicted = flow_from_array(predicted, "the predicted flow")?;
    let truth = truth_flow(py, gt, disp_scale)?;
    let report = evaluate(&predicted, &truth).map_err(|e| raise(py, Kind::Match, e.to_string()))?;
    report_json(py, &report)
}

/// `autoscaler eval --matches`: matches against a ground-truth flow / disparity (`gt`) or a
/// homography (`homography`, 3×3); the report as JSON text.
#[pyfunction]
#[pyo3(signature = (
    sources, targets, scores, stages, *, gt=None, homography=None, disp_scale=None,
    fitted=None, size=None
))]
#[allow(clippy::too_many_arguments)]
fn evaluate_matches(
    py: Python<'_>,
    sources: PyReadonlyArray2<'_, f32>,
    targets: PyReadonlyArray2<'_, f32>,
    scores: Vec<f64>,
    stages: Vec<(String, usize)>,
    gt: Option<&Bound<'_, PyAny>>,
    homography: Option<PyReadonlyArray2<'_, f64>>,
    disp_scale: Option<f32>,
    fitted: Option<PyReadonlyArray2<'_, f64>>,
    size: Option<(usize, usize)>,
) -> PyResult<String> {
    let matches = matches_from_arrays(py, sources, targets, Some(scores))?;
    if matches.is_empty() {
        return Err(raise(py, Kind::Match, "no matches to evaluate"));
    }
    let mat3 = |a: &PyReadonlyArray2<'_, f64>, what: &str| -> PyResult<[[f64; 3]; 3]> {
        if a.shape() != [3, 3] {
            return Err(raise(
                py,
                Kind::Match,
                format!("{what} must be a 3×3 matrix, got shape {:?}", a.shape()),
            ));
        }
        let v = a.as_array();
        Ok(std::array::from_fn(|r| std::array::from_fn(|c| v[[r, c]])))
    };
    match (gt, homography) {
        (Some(_), Some(_)) => Err(value_error("give gt or homography, not both")),
        (None, None) => Err(value_error("give gt (flow or disparity) or homography")),
        (None, Some(h)) => {
            let h = mat3(&h, "the homography")?;
            let stages: Vec<StageCount> = stages
                .into_iter()
                .map(|(stage, remaining)| StageCount { stage, remaining })
                .collect();
            let mut report = evaluate_homography(&matches, &h, &stages)
                .map_err(|e| raise(py, Kind::Match, e.to_string()))?;
            if let (Some(f), Some((w, hgt))) = (fitted, size) {
                report.model_corner_error = Some(corner_error(
                    &mat3(&f, "the fitted homography")?,
                    &h,
                    w,
                    hgt,
                ));
            }
            report_json(py, &report)
        }
        (Some(gt), None) => {
            let truth = truth_flow(py, gt, disp_scale)?;
            let predicted = autoscaler_tools::matching::matches_to_flow(
                &matches,
                truth.width(),
                truth.height(),
            )
            .map_err(|e| raise(py, Kind::Match, e.to_string()))?;
            let report =
                evaluate(&predicted, &truth).map_err(|e| raise(py, Kind::Match, e.to_string()))?;
            report_json(py, &report)
        }
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(match_maps, m)?)?;
    m.add_function(wrap_pyfunction!(flow, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate_flow, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate_matches, m)?)?;
    Ok(())
}
