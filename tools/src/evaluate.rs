//! Evaluation of predicted flow (dense or sparse) against ground truth.
//!
//! Over the pixels with valid ground truth:
//! - **matched**: the pixels that have a prediction;
//! - **all**: every pixel, a missing prediction taken from the nearest predicted pixel (exact
//!   Euclidean distance transform; a crude stand-in for the paper's EpicFlow interpolation, so
//!   that sparse and dense predictions get one comparable number);
//! - **EPE**: mean end-point error `‖u_pred − u_gt‖`;
//! - **Fl**: share of pixels whose error is > 3 px **and** > 5 % of `‖u_gt‖` (KITTI 2015);
//! - **within k px**: share of pixels whose error is ≤ k, k = 1, 2, 3;
//! - **coverage**: predicted pixels / valid GT pixels.
//!
//! Disparity ground truth of a rectified pair is compared as the flow `(−d, 0)`.
//!
//! Matches between two views of a plane are scored against the true homography `H` instead
//! ([`evaluate_homography`]): the error of a match `p → q` is `‖q − π(H·p)‖`, and MMA@k (mean
//! matching accuracy) is the share of matches with error ≤ k px.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;
use thiserror::Error;

use crate::flow_io::{
    decode_disparity_png, decode_kitti_flow_png, parse_flo, parse_pfm, Disparity, Flow,
    FlowFileError,
};
use crate::matching::geometry::transfer;
use crate::matching::linalg::Mat3;
use crate::matching::{Match, StageCount};

/// What went wrong in an evaluation.
#[derive(Debug, Error)]
pub enum EvalError {
    /// Prediction and ground truth differ in size.
    #[error("prediction is {predicted_width}×{predicted_height} but ground truth is {truth_width}×{truth_height}")]
    SizeMismatch {
        /// Prediction width.
        predicted_width: usize,
        /// Prediction height.
        predicted_height: usize,
        /// Ground-truth width.
        truth_width: usize,
        /// Ground-truth height.
        truth_height: usize,
    },
    /// The ground truth has no valid pixel.
    #[error("the ground truth has no valid pixel")]
    NoValidTruth,
    /// No prediction at a pixel with valid ground truth.
    #[error("no prediction falls on a pixel with valid ground truth")]
    NoPrediction,
    /// No match to score.
    #[error("no matches to evaluate")]
    NoMatches,
    /// A file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file with an extension the reader does not know.
    #[error("{}: {what} must be {expected}", path.display())]
    Extension {
        /// The file.
        path: PathBuf,
        /// Which input.
        what: &'static str,
        /// The accepted kinds.
        expected: &'static str,
    },
    /// A malformed flow or disparity file.
    #[error("{}: {source}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: FlowFileError,
    },
}

/// Error statistics over one set of pixels.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ErrorStats {
    /// Pixels counted.
    pub pixels: usize,
    /// Mean end-point error in pixels.
    pub epe: f64,
    /// Share (0..=1) of pixels with error > 3 px and > 5 % of the GT magnitude.
    pub fl: f64,
    /// Share (0..=1) of pixels with error ≤ 1 px.
    pub within_1px: f64,
    /// Share (0..=1) of pixels with error ≤ 2 px.
    pub within_2px: f64,
    /// Share (0..=1) of pixels with error ≤ 3 px.
    pub within_3px: f64,
}

/// The result of [`evaluate`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalReport {
    /// Pixels with valid ground truth.
    pub gt_pixels: usize,
    /// Valid-GT pixels that have a prediction.
    pub predicted_pixels: usize,
    /// Predictions at pixels without valid ground truth (not scored).
    pub predictions_without_gt: usize,
    /// `predicted_pixels / gt_pixels`.
    pub coverage: f64,
    /// Statistics over the predicted pixels.
    pub matched: ErrorStats,
    /// Statistics over all valid-GT pixels, gaps filled from the nearest prediction.
    pub all: ErrorStats,
}

#[derive(Default)]
struct Accumulator {
    pixels: usize,
    error_sum: f64,
    outliers: usize,
    within: [usize; 3],
}

impl Accumulator {
    fn add(&mut self, predicted: [f32; 2], truth: [f32; 2]) {
        let du = f64::from(predicted[0]) - f64::from(truth[0]);
        let dv = f64::from(predicted[1]) - f64::from(truth[1]);
        let error = (du * du + dv * dv).sqrt();
        let magnitude = f64::from(truth[0]).hypot(f64::from(truth[1]));
        self.pixels += 1;
        self.error_sum += error;
        if error > 3.0 && error > 0.05 * magnitude {
            self.outliers += 1;
        }
        for (k, count) in self.within.iter_mut().enumerate() {
            if error <= (k + 1) as f64 {
                *count += 1;
            }
        }
    }

    fn finish(&self) -> ErrorStats {
        let n = self.pixels.max(1) as f64;
        ErrorStats {
            pixels: self.pixels,
            epe: self.error_sum / n,
            fl: self.outliers as f64 / n,
            within_1px: self.within[0] as f64 / n,
            within_2px: self.within[1] as f64 / n,
            within_3px: self.within[2] as f64 / n,
        }
    }
}

/// For every pixel, the index of a nearest valid pixel (exact squared Euclidean distance;
/// Felzenszwalb & Huttenlocher's two-pass distance transform), `None` if nothing is valid.
pub(crate) fn nearest_valid(width: usize, height: usize, valid: &[bool]) -> Option<Vec<usize>> {
    if !valid.iter().any(|&v| v) {
        return None;
    }
    // Pass 1, per column: the nearest valid row in that column (usize::MAX if none).
    let mut column_row = vec![usize::MAX; width * height];
    for x in 0..width {
        let mut last = None;
        for y in 0..height {
            if valid[y * width + x] {
                last = Some(y);
            }
            if let Some(l) = last {
                column_row[y * width + x] = l;
            }
        }
        let mut next = None;
        for y in (0..height).rev() {
            if valid[y * width + x] {
                next = Some(y);
            }
            if let Some(n) = next {
                let current = column_row[y * width + x];
                if current == usize::MAX || n - y < y - current {
                    column_row[y * width + x] = n;
                }
            }
        }
    }
    // Pass 2, per row: lower envelope of the parabolas (x − q)² + g(q)².
    let mut nearest = vec![0usize; width * height];
    let mut sites: Vec<usize> = Vec::with_capacity(width);
    let mut bounds: Vec<f64> = Vec::with_capacity(width + 1);
    for y in 0..height {
        let g2 = |q: usize| -> Option<f64> {
            let r = column_row[y * width + q];
            (r != usize::MAX).then(|| {
                let d = r.abs_diff(y) as f64;
                d * d
            })
        };
        sites.clear();
        bounds.clear();
        for q in 0..width {
            let Some(fq) = g2(q) else { continue };
            loop {
                let Some(&p) = sites.last() else {
                    sites.push(q);
                    bounds.push(f64::NEG_INFINITY);
                    break;
                };
                let fp = g2(p).expect("sites have a value");
                let (qf, pf) = (q as f64, p as f64);
                let s = ((fq + qf * qf) - (fp + pf * pf)) / (2.0 * (qf - pf));
                if s <= *bounds.last().expect("one bound per site") {
                    sites.pop();
                    bounds.pop();
                } else {
                    sites.push(q);
                    bounds.push(s);
                    break;
                }
            }
        }
        let mut k = 0;
        for x in 0..width {
            while k + 1 < sites.len() && bounds[k + 1] < x as f64 {
                k += 1;
            }
            let q = sites[k];
            nearest[y * width + x] = column_row[y * width + q] * width + q;
        }
    }
    Some(nearest)
}

/// Evaluates `predicted` against `truth` (see the module docs for the metrics).
///
/// # Errors
/// If the sizes differ, the ground truth has no valid pixel, or there is no prediction at a
/// valid ground-truth pixel.
pub fn evaluate(predicted: &Flow, truth: &Flow) -> Result<EvalReport, EvalError> {
    if (predicted.width(), predicted.height()) != (truth.width(), truth.height()) {
        return Err(EvalError::SizeMismatch {
            predicted_width: predicted.width(),
            predicted_height: predicted.height(),
            truth_width: truth.width(),
            truth_height: truth.height(),
        });
    }
    let (width, height) = (truth.width(), truth.height());
    let pred = predicted.vectors();
    let gt = truth.vectors();
    let gt_pixels = gt.iter().filter(|v| v.is_some()).count();
    if gt_pixels == 0 {
        return Err(EvalError::NoValidTruth);
    }
    let mut matched = Accumulator::default();
    let mut predictions_without_gt = 0;
    for (p, g) in pred.iter().zip(gt) {
        match (p, g) {
            (Some(p), Some(g)) => matched.add(*p, *g),
            (Some(_), None) => predictions_without_gt += 1,
            _ => {}
        }
    }
    if matched.pixels == 0 {
        return Err(EvalError::NoPrediction);
    }
    let valid: Vec<bool> = pred.iter().map(Option::is_some).collect();
    let nearest = nearest_valid(width, height, &valid).expect("some prediction is valid");
    let mut all = Accumulator::default();
    for (i, g) in gt.iter().enumerate() {
        if let Some(g) = g {
            let p = pred[i]
                .or(pred[nearest[i]])
                .expect("nearest pixel is valid");
            all.add(p, *g);
        }
    }
    Ok(EvalReport {
        gt_pixels,
        predicted_pixels: matched.pixels,
        predictions_without_gt,
        coverage: matched.pixels as f64 / gt_pixels as f64,
        matched: matched.finish(),
        all: all.finish(),
    })
}

/// Reads ground truth as flow, choosing the reader by extension and content:
/// `.flo` (Middlebury flow), `.pfm` (1 channel: disparity; 3 channels: flow), `.png`
/// (16-bit RGB: KITTI flow; gray: disparity with `disparity_scale`, default 256 for 16-bit).
///
/// # Errors
/// Unreadable or malformed files, unknown extensions.
pub fn read_ground_truth(path: &Path, disparity_scale: Option<f32>) -> Result<Flow, EvalError> {
    let bytes = std::fs::read(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let flow = match extension.as_deref() {
        Some("flo") => parse_flo(&bytes),
        Some("pfm") => parse_pfm(&bytes).and_then(|pfm| match pfm.channels {
            1 => Disparity::from_pfm(&pfm).map(|d| d.to_flow()),
            _ => Flow::from_pfm(&pfm),
        }),
        Some("png") => {
            // PNG IHDR: colour type at byte 25 (2 = RGB).
            if bytes.len() > 25 && bytes[25] == 2 {
                decode_kitti_flow_png(&bytes)
            } else {
                decode_disparity_png(&bytes, disparity_scale).map(|d| d.to_flow())
            }
        }
        _ => {
            return Err(EvalError::Extension {
                path: path.to_path_buf(),
                what: "ground truth",
                expected: ".flo, .pfm or .png",
            })
        }
    };
    flow.map_err(|source| EvalError::Format {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a dense or sparse predicted flow: `.flo` or KITTI flow `.png`.
///
/// # Errors
/// Unreadable or malformed files, unknown extensions.
pub fn read_predicted_flow(path: &Path) -> Result<Flow, EvalError> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let flow = match extension.as_deref() {
        Some("flo") => crate::flow_io::read_flo(path),
        Some("png") => crate::flow_io::read_kitti_flow_png(path),
        _ => {
            return Err(EvalError::Extension {
                path: path.to_path_buf(),
                what: "predicted flow",
                expected: ".flo or a KITTI .png",
            })
        }
    };
    flow.map_err(|source| match source {
        FlowFileError::Io { path, source } => EvalError::Io { path, source },
        source => EvalError::Format {
            path: path.to_path_buf(),
            source,
        },
    })
}

/// The thresholds of [`HomographyReport::mma`], in pixels.
pub const MMA_THRESHOLDS: [f64; 4] = [1.0, 2.0, 3.0, 5.0];

/// Matches scored against a known homography ([`evaluate_homography`]).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct HomographyReport {
    /// Matches scored.
    pub matches: usize,
    /// Share (0..=1) of matches within 1, 2, 3 and 5 px of `π(H·p)`.
    pub mma: [f64; 4],
    /// Mean error in pixels.
    pub mean_error: f64,
    /// Median error in pixels.
    pub median_error: f64,
    /// Source points of the match run (from the JSON's stages).
    pub source_points: Option<usize>,
    /// Share of the source points whose match was a mutual nearest neighbour (from the JSON's
    /// `mutual nearest` stage).
    pub mutual_share: Option<f64>,
    /// Mean distance between where the fitted homography (the JSON's `geometry`) and the true
    /// one send the four corners of A ([`corner_error`]).
    pub model_corner_error: Option<f64>,
}

/// Mean distance in pixels between `π(fitted·c)` and `π(truth·c)` over the four corner pixels
/// `c` of a `width × height` image (infinite if either sends a corner to infinity).
pub fn corner_error(fitted: &Mat3, truth: &Mat3, width: usize, height: usize) -> f64 {
    let (w, h) = (
        width.saturating_sub(1) as f64,
        height.saturating_sub(1) as f64,
    );
    [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]]
        .iter()
        .map(|&c| match (transfer(fitted, c), transfer(truth, c)) {
            (Some(a), Some(b)) => (a[0] - b[0]).hypot(a[1] - b[1]),
            _ => f64::INFINITY,
        })
        .sum::<f64>()
        / 4.0
}

/// Scores `matches` (pixels of A → B) against the homography `h` (A → B); `stages` are the
/// match run's counts, for the mutual share (empty for a CSV: not reported).
///
/// # Errors
/// [`EvalError::NoMatches`] for an empty list.
pub fn evaluate_homography(
    matches: &[Match],
    h: &Mat3,
    stages: &[StageCount],
) -> Result<HomographyReport, EvalError> {
    if matches.is_empty() {
        return Err(EvalError::NoMatches);
    }
    let mut errors: Vec<f64> = matches
        .iter()
        .map(|m| {
            transfer(h, [f64::from(m.x), f64::from(m.y)]).map_or(f64::INFINITY, |[u, v]| {
                (f64::from(m.x2) - u).hypot(f64::from(m.y2) - v)
            })
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    let n = errors.len() as f64;
    let mma = MMA_THRESHOLDS.map(|t| errors.iter().filter(|&&e| e <= t).count() as f64 / n);
    let median_error = if errors.len() % 2 == 1 {
        errors[errors.len() / 2]
    } else {
        0.5 * (errors[errors.len() / 2 - 1] + errors[errors.len() / 2])
    };
    let stage = |name: &str| stages.iter().find(|s| s.stage == name).map(|s| s.remaining);
    let source_points = stage("source points");
    let mutual_share = source_points
        .zip(stage("mutual nearest"))
        .map(|(all, mutual)| mutual as f64 / all.max(1) as f64);
    Ok(HomographyReport {
        matches: matches.len(),
        mma,
        mean_error: errors.iter().sum::<f64>() / n,
        median_error,
        source_points,
        mutual_share,
        model_corner_error: None,
    })
}

impl fmt::Display for HomographyReport {
    /// The report as plain text (percentages for shares).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{:<24}{:>10}", "matches", self.matches)?;
        for (t, share) in MMA_THRESHOLDS.iter().zip(&self.mma) {
            writeln!(f, "{:<24}{:>10.2}", format!("MMA@{t} (%)"), 100.0 * share)?;
        }
        writeln!(f, "{:<24}{:>10.3}", "mean error (px)", self.mean_error)?;
        writeln!(f, "{:<24}{:>10.3}", "median error (px)", self.median_error)?;
        if let Some(error) = self.model_corner_error {
            writeln!(f, "{:<24}{:>10.3}", "model corner error (px)", error)?;
        }
        if let (Some(share), Some(points)) = (self.mutual_share, self.source_points) {
            writeln!(
                f,
                "{:<24}{:>10.2}",
                format!("mutual share (%) of {points}"),
                100.0 * share
            )?;
        }
        Ok(())
    }
}

impl fmt::Display for EvalReport {
    /// The report as a plain-text table (percentages for shares).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        type Cell = fn(&ErrorStats) -> String;
        let rows: [(&str, Cell); 6] = [
            ("pixels", |s| s.pixels.to_string()),
            ("EPE (px)", |s| format!("{:.3}", s.epe)),
            ("Fl (%)", |s| format!("{:.2}", 100.0 * s.fl)),
            ("within 1 px (%)", |s| {
                format!("{:.2}", 100.0 * s.within_1px)
            }),
            ("within 2 px (%)", |s| {
                format!("{:.2}", 100.0 * s.within_2px)
            }),
            ("within 3 px (%)", |s| {
                format!("{:.2}", 100.0 * s.within_3px)
            }),
        ];
        writeln!(f, "{:<18}{:>12}{:>12}", "", "matched", "all")?;
        for (name, value) in rows {
            writeln!(
                f,
                "{:<18}{:>12}{:>12}",
                name,
                value(&self.matched),
                value(&self.all)
            )?;
        }
        writeln!(
            f,
            "coverage: {:.2} % ({} of {} ground-truth pixels predicted)",
            100.0 * self.coverage,
            self.predicted_pixels,
            self.gt_pixels
        )?;
        if self.predictions_without_gt > 0 {
            writeln!(
                f,
                "{} predictions fall on pixels without ground truth (not scored)",
                self.predictions_without_gt
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute_force_nearest_distance(width: usize, valid: &[bool], i: usize) -> usize {
        let (x, y) = (i % width, i / width);
        valid
            .iter()
            .enumerate()
            .filter(|(_, &v)| v)
            .map(|(j, _)| {
                let (qx, qy) = (j % width, j / width);
                qx.abs_diff(x).pow(2) + qy.abs_diff(y).pow(2)
            })
            .min()
            .unwrap()
    }

    #[test]
    fn nearest_valid_is_exact() {
        let (width, height) = (13, 9);
        let mut state = 12345u32;
        for density in [1u32, 3, 20, 60] {
            let valid: Vec<bool> = (0..width * height)
                .map(|_| {
                    state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (state >> 8) % 100 < density
                })
                .collect();
            let Some(nearest) = nearest_valid(width, height, &valid) else {
                continue;
            };
            for (i, &n) in nearest.iter().enumerate() {
                assert!(valid[n]);
                let (x, y, qx, qy) = (i % width, i / width, n % width, n / width);
                let d = qx.abs_diff(x).pow(2) + qy.abs_diff(y).pow(2);
                assert_eq!(
                    d,
                    brute_force_nearest_distance(width, &valid, i),
                    "pixel {i}"
                );
            }
        }
        assert!(nearest_valid(2, 2, &[false; 4]).is_none());
    }

    /// GT (10, 0) everywhere but (100, 0) at x = 2 and nothing at x = 5; predictions at
    /// x = 1, 2, 3 with errors 1, 4 (under 5 % of 100: not an Fl outlier) and 5.
    pub(crate) fn synthetic_pair() -> (Flow, Flow) {
        let mut truth = vec![Some([10.0f32, 0.0]); 6];
        truth[2] = Some([100.0, 0.0]);
        truth[5] = None;
        let predicted = vec![
            None,
            Some([11.0f32, 0.0]),
            Some([104.0, 0.0]),
            Some([13.0, 4.0]),
            None,
            None,
        ];
        (
            Flow::from_vectors(6, 1, predicted).unwrap(),
            Flow::from_vectors(6, 1, truth).unwrap(),
        )
    }

    #[test]
    fn synthetic_flow_with_known_errors() {
        let (predicted, truth) = synthetic_pair();
        let report = evaluate(&predicted, &truth).unwrap();
        assert_eq!(report.gt_pixels, 5);
        assert_eq!(report.predicted_pixels, 3);
        assert_eq!(report.predictions_without_gt, 0);
        assert_eq!(report.coverage, 0.6);
        let third = 1.0 / 3.0;
        assert_eq!(
            report.matched,
            ErrorStats {
                pixels: 3,
                epe: 10.0 / 3.0,
                fl: third,
                within_1px: third,
                within_2px: third,
                within_3px: third,
            }
        );
        // x = 0 takes x = 1's vector (error 1), x = 4 takes x = 3's (error 5).
        assert_eq!(
            report.all,
            ErrorStats {
                pixels: 5,
                epe: 3.2,
                fl: 0.4,
                within_1px: 0.4,
                within_2px: 0.4,
                within_3px: 0.4,
            }
        );
    }

    #[test]
    fn disparity_and_error_cases() {
        let truth = Disparity::from_values(2, 1, vec![Some(4.0), Some(2.0)])
            .unwrap()
            .to_flow();
        let predicted =
            Flow::from_vectors(2, 1, vec![Some([-4.0, 0.0]), Some([-2.0, 1.0])]).unwrap();
        let report = evaluate(&predicted, &truth).unwrap();
        assert_eq!(report.matched.epe, 0.5);
        assert_eq!(report.matched.within_1px, 1.0);
        let small = Flow::new_invalid(1, 1);
        assert!(evaluate(&small, &truth)
            .unwrap_err()
            .to_string()
            .contains("1×1"));
        assert!(evaluate(&Flow::new_invalid(2, 1), &truth).is_err());
        assert!(evaluate(&predicted, &Flow::new_invalid(2, 1)).is_err());
        let extra = Flow::from_vectors(2, 1, vec![Some([0.0, 0.0]); 2]).unwrap();
        let half = Flow::from_vectors(2, 1, vec![Some([0.0, 0.0]), None]).unwrap();
        assert_eq!(evaluate(&extra, &half).unwrap().predictions_without_gt, 1);
    }

    #[test]
    fn homography_accuracy_counts_thresholds_inclusively() {
        // H: shift by (10, −4). Errors 0, 1, 2.5, 5, 9.
        let h = [[1.0, 0.0, 10.0], [0.0, 1.0, -4.0], [0.0, 0.0, 1.0]];
        let m = |x: f32, dx: f32| Match {
            x,
            y: 3.0,
            x2: x + 10.0 + dx,
            y2: -1.0,
            score: 0.0,
        };
        let matches = [
            m(0.0, 0.0),
            m(1.0, 1.0),
            m(2.0, -2.5),
            m(3.0, 5.0),
            m(4.0, 9.0),
        ];
        let stages = [
            StageCount {
                stage: "source points".into(),
                remaining: 20,
            },
            StageCount {
                stage: "mutual nearest".into(),
                remaining: 5,
            },
        ];
        let report = evaluate_homography(&matches, &h, &stages).unwrap();
        assert_eq!(report.mma, [0.4, 0.4, 0.6, 0.8]);
        assert_eq!(report.median_error, 2.5);
        assert_eq!(report.mean_error, 17.5 / 5.0);
        assert_eq!(report.mutual_share, Some(0.25));
        assert_eq!(report.source_points, Some(20));
        let no_stages = evaluate_homography(&matches[..2], &h, &[]).unwrap();
        assert_eq!(no_stages.mutual_share, None);
        assert_eq!(no_stages.median_error, 0.5);
        assert!(matches!(
            evaluate_homography(&[], &h, &[]),
            Err(EvalError::NoMatches)
        ));
        // A model off by (3, 4) everywhere: 5 px at every corner.
        let off = [[1.0, 0.0, 13.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert_eq!(corner_error(&off, &h, 10, 8), 5.0);
    }
}
