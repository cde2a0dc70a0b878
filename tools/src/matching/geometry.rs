//! Geometric verification of matches: a homography (normalised DLT, 4-point samples) or a
//! fundamental matrix (normalised 8-point, rank 2 enforced) fitted by LO-RANSAC.
//!
//! - Points are normalised (Hartley: centroid at 0, mean distance √2) before every fit.
//! - Residuals, in pixels of B: the transfer error `‖π(H·p) − q‖` for a homography, the
//!   Sampson distance for a fundamental matrix. A match is an inlier if its residual is at most
//!   the threshold.
//! - RANSAC draws minimal samples from a seeded generator (SplitMix64), so a run is
//!   reproducible; homography samples with three collinear points are skipped. The number of
//!   iterations adapts to the inlier ratio `w`: `log(1 − confidence) / log(1 − wˢ)`, capped.
//! - Local optimisation (Chum et al. 2003, "LO-RANSAC"): whenever a sample gives the most
//!   inliers so far, the model is refitted by least squares on all its inliers, repeatedly
//!   while the inlier count grows (at most 8 times). The final model is such a refit.
//!
//! A hand-written estimator rather than a crate: `arrsac` / `sample-consensus` (rust-cv) give
//! the consensus loop only — no homography or pixel fundamental-matrix estimator and no local
//! optimisation — and `nalgebra` would add a large dependency for one 9×9 eigenproblem.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::linalg::{apply, inverse, mul, smallest_eigenvector, transpose, Mat3};

/// Which model [`estimate`] fits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GeometryKind {
    /// A plane-to-plane homography `q ~ H·p`.
    Homography,
    /// A fundamental matrix, `qᵀ F p = 0`.
    Fundamental,
}

impl GeometryKind {
    /// The model's name as written in the JSON output.
    pub fn name(self) -> &'static str {
        match self {
            GeometryKind::Homography => "homography",
            GeometryKind::Fundamental => "fundamental",
        }
    }

    /// The size of a minimal sample.
    pub fn sample_size(self) -> usize {
        match self {
            GeometryKind::Homography => 4,
            GeometryKind::Fundamental => 8,
        }
    }
}

/// Settings of [`estimate`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GeometryOptions {
    /// The model.
    pub kind: GeometryKind,
    /// Inlier threshold in pixels.
    pub threshold: f64,
    /// Stop once a better model is this unlikely to be missed.
    pub confidence: f64,
    /// Most RANSAC samples.
    pub max_iterations: usize,
    /// Seed of the sample generator.
    pub seed: u64,
}

impl GeometryOptions {
    /// 3 px, confidence 0.9999, at most 10 000 samples, seed 0.
    pub fn new(kind: GeometryKind) -> Self {
        GeometryOptions {
            kind,
            threshold: 3.0,
            confidence: 0.9999,
            max_iterations: 10_000,
            seed: 0,
        }
    }
}

/// The model as written into the matches JSON (`"geometry"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeometryRecord {
    /// `"homography"` or `"fundamental"`.
    pub kind: GeometryKind,
    /// The 3×3 matrix, row-major, in pixel coordinates (A → B; H scaled so `H[2][2] = 1`, F to
    /// unit Frobenius norm).
    pub matrix: Mat3,
    /// Matches consistent with it.
    pub inliers: usize,
    /// The inlier threshold in pixels.
    pub threshold: f64,
}

/// A fitted model and which matches agree with it.
#[derive(Clone, Debug, PartialEq)]
pub struct Estimate {
    /// The model in pixel coordinates.
    pub matrix: Mat3,
    /// One flag per input correspondence.
    pub inliers: Vec<bool>,
}

impl Estimate {
    /// Number of inliers.
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|&&i| i).count()
    }
}

/// What went wrong fitting a model or reading one.
#[derive(Debug, Error)]
pub enum GeometryError {
    /// Fewer matches than a minimal sample.
    #[error("a {kind} needs at least {needed} matches, {got} survived the filters")]
    TooFewMatches {
        /// The model.
        kind: &'static str,
        /// Minimal sample size.
        needed: usize,
        /// Matches available.
        got: usize,
    },
    /// No sample gave a model supported by a minimal number of matches.
    #[error("no {kind} is supported by {needed} or more of the {got} matches (threshold {threshold} px)")]
    NoModel {
        /// The model.
        kind: &'static str,
        /// Minimal sample size.
        needed: usize,
        /// Matches available.
        got: usize,
        /// Inlier threshold.
        threshold: f64,
    },
    /// An option is out of range.
    #[error("geometry: {what} must be {range}, got {value}")]
    Option {
        /// Which option.
        what: &'static str,
        /// The valid range.
        range: &'static str,
        /// The value given.
        value: f64,
    },
    /// A homography file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A homography file is not 9 finite numbers of an invertible matrix.
    #[error("{}: {problem}", path.display())]
    BadMatrix {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
}

/// SplitMix64: a small, portable, seeded generator.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n ≥ 1), by rejection (no modulo bias).
    fn below(&mut self, n: usize) -> usize {
        let n = n as u64;
        let zone = u64::MAX - u64::MAX % n;
        loop {
            let v = self.next();
            if v < zone {
                return (v % n) as usize;
            }
        }
    }
}

/// Hartley normalisation: `T` with `T·p` centred and of mean distance √2.
fn normalisation(points: &[[f64; 2]]) -> Mat3 {
    let n = points.len().max(1) as f64;
    let cx = points.iter().map(|p| p[0]).sum::<f64>() / n;
    let cy = points.iter().map(|p| p[1]).sum::<f64>() / n;
    let mean = points
        .iter()
        .map(|p| (p[0] - cx).hypot(p[1] - cy))
        .sum::<f64>()
        / n;
    let s = if mean > 1e-12 {
        2f64.sqrt() / mean
    } else {
        1.0
    };
    [[s, 0.0, -s * cx], [0.0, s, -s * cy], [0.0, 0.0, 1.0]]
}

fn transform(t: &Mat3, p: [f64; 2]) -> [f64; 2] {
    let [x, y, _] = apply(t, p);
    [x, y]
}

/// The smallest-eigenvalue solution of `Σ rowᵀ·row` over the rows, as a 3×3 matrix.
fn null_vector(rows: impl Iterator<Item = [f64; 9]>) -> Mat3 {
    let mut m = [0.0f64; 81];
    for row in rows {
        for i in 0..9 {
            for j in i..9 {
                m[i * 9 + j] += row[i] * row[j];
            }
        }
    }
    for i in 0..9 {
        for j in 0..i {
            m[i * 9 + j] = m[j * 9 + i];
        }
    }
    let v = smallest_eigenvector(&m, 9);
    [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]
}

/// Least-squares model of the (normalised) correspondences `pairs`.
fn fit(kind: GeometryKind, pairs: &[([f64; 2], [f64; 2])]) -> Mat3 {
    match kind {
        GeometryKind::Homography => null_vector(pairs.iter().flat_map(|&([x, y], [u, v])| {
            [
                [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u],
                [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v],
            ]
        })),
        GeometryKind::Fundamental => {
            let f = null_vector(
                pairs
                    .iter()
                    .map(|&([x, y], [u, v])| [u * x, u * y, u, v * x, v * y, v, x, y, 1.0]),
            );
            // Rank 2: F − (F·v₃)·v₃ᵀ, v₃ the right singular vector of the smallest singular
            // value (the smallest eigenvector of FᵀF).
            let ftf = mul(&transpose(&f), &f);
            let flat: Vec<f64> = ftf.iter().flatten().copied().collect();
            let v3 = smallest_eigenvector(&flat, 3);
            let fv: Vec<f64> = (0..3)
                .map(|i| (0..3).map(|k| f[i][k] * v3[k]).sum())
                .collect();
            let mut out = f;
            for (i, row) in out.iter_mut().enumerate() {
                for (j, value) in row.iter_mut().enumerate() {
                    *value -= fv[i] * v3[j];
                }
            }
            out
        }
    }
}

/// The model in pixel coordinates from one in normalised coordinates.
fn denormalise(kind: GeometryKind, m: &Mat3, t1: &Mat3, t2: &Mat3) -> Option<Mat3> {
    let out = match kind {
        GeometryKind::Homography => mul(&mul(&inverse(t2)?, m), t1),
        GeometryKind::Fundamental => mul(&mul(&transpose(t2), m), t1),
    };
    out.iter().flatten().all(|v| v.is_finite()).then_some(out)
}

/// Squared residual of one correspondence in pixels² (see the module docs).
fn residual2(kind: GeometryKind, m: &Mat3, p: [f64; 2], q: [f64; 2]) -> f64 {
    match kind {
        GeometryKind::Homography => {
            let [x, y, w] = apply(m, p);
            if w.abs() < 1e-12 {
                return f64::INFINITY;
            }
            (x / w - q[0]).powi(2) + (y / w - q[1]).powi(2)
        }
        GeometryKind::Fundamental => {
            let fp = apply(m, p);
            let ftq = apply(&transpose(m), q);
            let e = q[0] * fp[0] + q[1] * fp[1] + fp[2];
            let d = fp[0] * fp[0] + fp[1] * fp[1] + ftq[0] * ftq[0] + ftq[1] * ftq[1];
            if d <= 0.0 {
                return f64::INFINITY;
            }
            e * e / d
        }
    }
}

/// Inlier flags, count and the sum of truncated squared residuals (a tie-break: lower is
/// better).
fn support(
    kind: GeometryKind,
    m: &Mat3,
    pairs: &[([f64; 2], [f64; 2])],
    t2: f64,
) -> (Vec<bool>, usize, f64) {
    let mut cost = 0.0;
    let flags: Vec<bool> = pairs
        .iter()
        .map(|&(p, q)| {
            let r = residual2(kind, m, p, q);
            let inlier = r <= t2;
            cost += if inlier { r } else { t2 };
            inlier
        })
        .collect();
    let count = flags.iter().filter(|&&f| f).count();
    (flags, count, cost)
}

fn cross(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// Whether a homography sample has three (nearly) collinear points in A or in B.
fn degenerate(sample: &[([f64; 2], [f64; 2])]) -> bool {
    let triples = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)];
    triples.iter().any(|&(i, j, k)| {
        cross(sample[i].0, sample[j].0, sample[k].0).abs() < 1e-3
            || cross(sample[i].1, sample[j].1, sample[k].1).abs() < 1e-3
    })
}

/// Scales a model to its canonical form (H: `H[2][2] = 1`; F: unit Frobenius norm, `F[2][2] ≥ 0`).
fn canonical(kind: GeometryKind, m: Mat3) -> Mat3 {
    let scale = match kind {
        GeometryKind::Homography if m[2][2].abs() > 1e-12 => m[2][2],
        _ => {
            let norm = m.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
            if m[2][2] < 0.0 {
                -norm
            } else {
                norm
            }
        }
    };
    m.map(|row| row.map(|v| v / scale))
}

struct Hypothesis {
    matrix: Mat3,
    inliers: Vec<bool>,
    count: usize,
    cost: f64,
}

impl Hypothesis {
    fn better_than(&self, other: &Hypothesis) -> bool {
        self.count > other.count || (self.count == other.count && self.cost < other.cost)
    }

    fn beats(&self, other: &Option<Hypothesis>) -> bool {
        other.as_ref().is_none_or(|o| self.better_than(o))
    }
}

/// Fits `options.kind` to `pairs` (`(p in A, q in B)`, pixels) by LO-RANSAC (module docs).
///
/// # Errors
/// Fewer pairs than a minimal sample, an option out of range, or no model with at least a
/// minimal sample's worth of inliers.
pub fn estimate(
    pairs: &[([f64; 2], [f64; 2])],
    options: &GeometryOptions,
) -> Result<Estimate, GeometryError> {
    let kind = options.kind;
    let s = kind.sample_size();
    if !(options.threshold > 0.0 && options.threshold.is_finite()) {
        return Err(GeometryError::Option {
            what: "the inlier threshold",
            range: "a positive number of pixels",
            value: options.threshold,
        });
    }
    if !(options.confidence > 0.0 && options.confidence < 1.0) {
        return Err(GeometryError::Option {
            what: "the confidence",
            range: "in (0, 1)",
            value: options.confidence,
        });
    }
    if pairs.len() < s {
        return Err(GeometryError::TooFewMatches {
            kind: kind.name(),
            needed: s,
            got: pairs.len(),
        });
    }
    let sources: Vec<[f64; 2]> = pairs.iter().map(|p| p.0).collect();
    let targets: Vec<[f64; 2]> = pairs.iter().map(|p| p.1).collect();
    let (t1, t2) = (normalisation(&sources), normalisation(&targets));
    let normalised: Vec<([f64; 2], [f64; 2])> = pairs
        .iter()
        .map(|&(p, q)| (transform(&t1, p), transform(&t2, q)))
        .collect();
    let threshold2 = options.threshold * options.threshold;
    let evaluate = |m_normalised: &Mat3| -> Option<Hypothesis> {
        let matrix = denormalise(kind, m_normalised, &t1, &t2)?;
        let (inliers, count, cost) = support(kind, &matrix, pairs, threshold2);
        Some(Hypothesis {
            matrix,
            inliers,
            count,
            cost,
        })
    };
    // Least-squares refits on the inliers while they grow.
    let optimise = |mut h: Hypothesis| -> Hypothesis {
        for _ in 0..8 {
            let chosen: Vec<([f64; 2], [f64; 2])> = normalised
                .iter()
                .zip(&h.inliers)
                .filter(|(_, &i)| i)
                .map(|(p, _)| *p)
                .collect();
            if chosen.len() < s {
                break;
            }
            match evaluate(&fit(kind, &chosen)) {
                Some(refit) if refit.better_than(&h) => h = refit,
                _ => break,
            }
        }
        h
    };

    let mut rng = SplitMix64(options.seed);
    let mut best: Option<Hypothesis> = None;
    let mut needed = options.max_iterations;
    let mut sample = vec![0usize; s];
    let mut chosen = Vec::with_capacity(s);
    let mut iteration = 0;
    while iteration < needed.min(options.max_iterations) {
        iteration += 1;
        for i in 0..s {
            sample[i] = loop {
                let candidate = rng.below(pairs.len());
                if !sample[..i].contains(&candidate) {
                    break candidate;
                }
            };
        }
        chosen.clear();
        chosen.extend(sample.iter().map(|&i| normalised[i]));
        if kind == GeometryKind::Homography && degenerate(&chosen) {
            continue;
        }
        let Some(hypothesis) = evaluate(&fit(kind, &chosen)) else {
            continue;
        };
        if hypothesis.count >= s && hypothesis.beats(&best) {
            let improved = optimise(hypothesis);
            let w = improved.count as f64 / pairs.len() as f64;
            let miss = 1.0 - w.powi(s as i32);
            needed = if miss <= 0.0 {
                0
            } else {
                ((1.0 - options.confidence).ln() / miss.ln())
                    .ceil()
                    .max(1.0) as usize
            };
            best = Some(improved);
        }
    }
    let best = best.ok_or(GeometryError::NoModel {
        kind: kind.name(),
        needed: s,
        got: pairs.len(),
        threshold: options.threshold,
    })?;
    Ok(Estimate {
        matrix: canonical(kind, best.matrix),
        inliers: best.inliers,
    })
}

/// `π(H·p)`: where the homography `h` maps pixel `p` (`None` at infinity).
pub fn transfer(h: &Mat3, p: [f64; 2]) -> Option<[f64; 2]> {
    let [x, y, w] = apply(h, p);
    (w.abs() > 1e-12).then(|| [x / w, y / w])
}

/// Parses a 3×3 homography: 9 whitespace-separated finite numbers, row by row, of an
/// invertible matrix.
///
/// # Errors
/// [`GeometryError::BadMatrix`] naming `path` (used in the message only).
pub fn parse_homography(text: &str, path: &Path) -> Result<Mat3, GeometryError> {
    let bad = |problem: String| GeometryError::BadMatrix {
        path: path.to_path_buf(),
        problem,
    };
    let values: Vec<f64> = text
        .split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(format!("\"{t}\" is not a finite number")))
        })
        .collect::<Result<_, _>>()?;
    if values.len() != 9 {
        return Err(bad(format!(
            "a homography is 9 numbers (3 rows of 3), this file has {}",
            values.len()
        )));
    }
    let h = [
        [values[0], values[1], values[2]],
        [values[3], values[4], values[5]],
        [values[6], values[7], values[8]],
    ];
    if inverse(&h).is_none() {
        return Err(bad("the homography is singular".into()));
    }
    Ok(h)
}

/// Reads a homography file ([`parse_homography`]).
///
/// # Errors
/// I/O errors and those of [`parse_homography`].
pub fn read_homography(path: &Path) -> Result<Mat3, GeometryError> {
    let text = std::fs::read_to_string(path).map_err(|source| GeometryError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_homography(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_pairs(h: &Mat3) -> Vec<([f64; 2], [f64; 2])> {
        (0..10)
            .flat_map(|j| {
                (0..12).map(move |i| [8.0 + 30.0 * f64::from(i), 5.0 + 28.0 * f64::from(j)])
            })
            .map(|p| (p, transfer(h, p).unwrap()))
            .collect()
    }

    fn max_corner_error(a: &Mat3, b: &Mat3) -> f64 {
        [[0.0, 0.0], [400.0, 0.0], [0.0, 320.0], [400.0, 320.0]]
            .iter()
            .map(|&p| {
                let (u, v) = (transfer(a, p).unwrap(), transfer(b, p).unwrap());
                (u[0] - v[0]).hypot(u[1] - v[1])
            })
            .fold(0.0, f64::max)
    }

    const H: Mat3 = [
        [0.9, 0.12, 14.0],
        [-0.08, 1.05, -6.0],
        [0.0004, -0.0002, 1.0],
    ];

    #[test]
    fn homography_is_recovered_with_outliers() {
        let mut pairs = grid_pairs(&H);
        // 40 % outliers, deterministic.
        let mut rng = SplitMix64(9);
        let n = pairs.len();
        for pair in pairs.iter_mut().take(n * 2 / 5) {
            pair.1 = [rng.below(400) as f64, rng.below(320) as f64];
        }
        let options = GeometryOptions::new(GeometryKind::Homography);
        let estimate = super::estimate(&pairs, &options).unwrap();
        assert!(max_corner_error(&estimate.matrix, &H) < 1e-6);
        assert!(estimate.inlier_count() >= n - n * 2 / 5);
        assert!((estimate.matrix[2][2] - 1.0).abs() < 1e-12);
        // The same seed gives the same bytes.
        assert_eq!(super::estimate(&pairs, &options).unwrap(), estimate);
    }

    #[test]
    fn fundamental_matrix_of_a_homography_free_scene() {
        // Two views of random 3-D points: camera 2 rotated 10° about y and moved along x.
        let mut rng = SplitMix64(3);
        let (f, c) = (300.0, [200.0, 160.0]);
        let (cos, sin) = (10f64.to_radians().cos(), 10f64.to_radians().sin());
        let mut pairs = Vec::new();
        for _ in 0..150 {
            let x = rng.below(2000) as f64 / 1000.0 - 1.0;
            let y = rng.below(1600) as f64 / 1000.0 - 0.8;
            let z = 3.0 + rng.below(3000) as f64 / 1000.0;
            let p = [f * x / z + c[0], f * y / z + c[1]];
            let (x2, z2) = (cos * x + sin * z - 0.5, -sin * x + cos * z);
            let q = [f * x2 / z2 + c[0], f * y / z2 + c[1]];
            pairs.push((p, q));
        }
        for pair in pairs.iter_mut().take(30) {
            pair.1 = [rng.below(400) as f64, rng.below(320) as f64];
        }
        let mut options = GeometryOptions::new(GeometryKind::Fundamental);
        options.threshold = 0.5;
        let estimate = super::estimate(&pairs, &options).unwrap();
        let good = estimate.inliers[30..].iter().filter(|&&i| i).count();
        assert_eq!(good, 120);
        // Random targets are rarely on their epipolar line.
        assert!(estimate.inlier_count() < 120 + 10);
        let worst = pairs[30..]
            .iter()
            .map(|&(p, q)| residual2(GeometryKind::Fundamental, &estimate.matrix, p, q).sqrt())
            .fold(0.0, f64::max);
        // Not exactly 0: a random target or two within 0.5 px of its epipolar line joins the fit.
        assert!(worst < 0.1, "Sampson distance {worst} px");
    }

    #[test]
    fn too_few_and_unsupported() {
        let pairs = grid_pairs(&H);
        let options = GeometryOptions::new(GeometryKind::Fundamental);
        assert!(matches!(
            super::estimate(&pairs[..7], &options),
            Err(GeometryError::TooFewMatches {
                needed: 8,
                got: 7,
                ..
            })
        ));
        let mut bad = GeometryOptions::new(GeometryKind::Homography);
        bad.threshold = 0.0;
        assert!(matches!(
            super::estimate(&pairs, &bad),
            Err(GeometryError::Option { .. })
        ));
        // Four points on a line: every sample is degenerate.
        let line: Vec<_> = (0..6)
            .map(|i| ([f64::from(i), 0.0], [f64::from(i), 1.0]))
            .collect();
        assert!(matches!(
            super::estimate(&line, &GeometryOptions::new(GeometryKind::Homography)),
            Err(GeometryError::NoModel { .. })
        ));
    }

    #[test]
    fn homography_files() {
        let p = Path::new("h.txt");
        let h = parse_homography("1 0 5\n0 1 -2\n0 0 1\n", p).unwrap();
        assert_eq!(transfer(&h, [1.0, 1.0]), Some([6.0, -1.0]));
        let message = parse_homography("1 0 5\n0 1\n", p).unwrap_err().to_string();
        assert!(
            message.contains("h.txt") && message.contains("9 numbers"),
            "{message}"
        );
        assert!(parse_homography("1 0 0 0 1 0 0 0 x", p).is_err());
        assert!(parse_homography("1 0 0 0 1 0 0 0 nan", p).is_err());
        assert!(parse_homography("1 2 3 2 4 6 0 0 1", p)
            .unwrap_err()
            .to_string()
            .contains("singular"));
    }
}
