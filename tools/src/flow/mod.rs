//! Dense flow from sparse matches by edge-aware interpolation (EpicFlow's idea, Revaud et al.,
//! CVPR 2015), the last stage of the paper's flow pipeline.
//!
//! 1. **Seeds**: the matches, one flow vector `(x2 − x, y2 − y)` at each (rounded) source
//!    pixel of A ([`seeds_from_matches`]).
//! 2. **Edge map** of A ([`edges`]): gradient magnitude of a smoothed luma. EpicFlow uses SED
//!    (structured forest) edges; we have no such detector, so texture counts as edges too.
//! 3. **Geodesic distance** ([`geodesic`]) on the grid with per-pixel cost `1 + λ·e(p)`: exact
//!    multi-source Dijkstra gives every pixel its geodesically nearest seed (a geodesic Voronoi
//!    cell) and the distance to it; seed-to-seed distances are approximated as in EpicFlow by
//!    shortest paths on the graph of touching cells.
//! 4. **Outlier filter** (optional, `outlier_threshold`): a seed whose flow is farther than
//!    the threshold from the component-wise median of its `k` geodesic neighbours is dropped,
//!    and steps 3–5 use the survivors (EpicFlow's match pre-filtering, in a simple form).
//! 5. **Interpolation** ([`interpolate()`]): with EpicFlow's approximation — a pixel's `K` nearest
//!    seeds are its cell seed's `K` nearest seeds, at distance `d(p, s) + D(s, s_k)` — the
//!    weights `exp(−D/τ)` of all pixels of a cell differ by one factor, so one fit per cell is
//!    exact under it: [`Method::Affine`] (EpicFlow's LA: a weighted least-squares affine model
//!    `u(p) = u₀ + J·(p − s)` from the `K` nearest seeds, optionally with a ridge penalty
//!    `ρ·Σw·‖J‖²` that keeps it from fitting the matches' sub-pixel noise; when the seeds' weighted spread
//!    is degenerate or the fitted Jacobian is implausibly large it falls back to the NW mean),
//!    [`Method::NadarayaWatson`] (EpicFlow's NW: the weighted mean, constant per cell), or
//!    [`Method::Nearest`] (every pixel takes the flow of its Euclidean-nearest seed, the
//!    baseline the benchmark compares against).
//!
//! No variational refinement follows (EpicFlow's last step); the output is the interpolation.

pub mod edges;
pub mod geodesic;
pub mod interpolate;
pub mod viz;

use thiserror::Error;

use crate::matching::Match;

pub use interpolate::{interpolate, InterpolationReport};
pub use viz::flow_colour_picture;

/// What went wrong building a dense flow.
#[derive(Debug, Error, PartialEq)]
pub enum FlowError {
    /// There is no seed (no match) to interpolate from.
    #[error("no matches to interpolate from")]
    NoSeeds,
    /// A match's source pixel is outside image A.
    #[error("match source ({x}, {y}) is outside image A ({width}×{height})")]
    SeedOutside {
        /// Source column.
        x: f32,
        /// Source row.
        y: f32,
        /// Width of A.
        width: usize,
        /// Height of A.
        height: usize,
    },
    /// Two matches start from the same (rounded) pixel.
    #[error("two matches start from pixel ({x}, {y})")]
    DuplicateSeed {
        /// Column.
        x: usize,
        /// Row.
        y: usize,
    },
    /// A match's flow vector is not finite.
    #[error("the match from ({x}, {y}) has a non-finite target")]
    NonFiniteSeed {
        /// Source column.
        x: f32,
        /// Source row.
        y: f32,
    },
    /// The luma buffer does not match the image size, or the size is zero.
    #[error("image of {width}×{height} pixels with {pixels} luma values")]
    ImageSize {
        /// Width.
        width: usize,
        /// Height.
        height: usize,
        /// Luma values given.
        pixels: usize,
    },
    /// An option out of its range.
    #[error("{name} = {value} is out of range: {expected}")]
    BadOption {
        /// The option.
        name: &'static str,
        /// Its value.
        value: f64,
        /// The range.
        expected: &'static str,
    },
}

/// How a pixel's flow is computed from the seeds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Method {
    /// Locally weighted affine fit over the geodesic `K` nearest seeds (EpicFlow LA).
    #[default]
    Affine,
    /// Weighted mean over the geodesic `K` nearest seeds (EpicFlow NW).
    NadarayaWatson,
    /// The flow of the Euclidean-nearest seed (no edges, no fit).
    Nearest,
}

/// Settings of [`interpolate()`].
#[derive(Clone, Debug, PartialEq)]
pub struct InterpolationOptions {
    /// The interpolation.
    pub method: Method,
    /// Seeds per fit (`K`).
    pub k: usize,
    /// Distance scale `τ` of the weights `exp(−D/τ)`, in the grid's cost units (pixels of
    /// edge-free image).
    pub tau: f32,
    /// Edge weight `λ` of the cost `1 + λ·e(p)`.
    pub edge_weight: f32,
    /// Ridge `ρ` (px²) of the affine fit: the penalty `ρ·Σw·‖J‖²` on its Jacobian (0: none;
    /// ρ = 30 gave EPE 0.900 / Fl 4.92 % instead of 0.919 / 5.30 % on the `train`-photo
    /// benchmark pairs, but biases exact affine fields).
    pub ridge: f32,
    /// Standard deviation of the Gaussian smoothing before the edge map, in pixels.
    pub edge_sigma: f32,
    /// Drop seeds farther than this (px) from the median flow of their `K` geodesic
    /// neighbours; `None` keeps every seed.
    pub outlier_threshold: Option<f32>,
}

impl Default for InterpolationOptions {
    fn default() -> Self {
        InterpolationOptions {
            method: Method::Affine,
            k: 32,
            tau: 20.0,
            edge_weight: 10.0,
            ridge: 0.0,
            edge_sigma: 1.0,
            outlier_threshold: Some(3.0),
        }
    }
}

impl InterpolationOptions {
    /// Checks every option's range.
    ///
    /// # Errors
    /// [`FlowError::BadOption`] naming the first one out of range.
    pub fn validate(&self) -> Result<(), FlowError> {
        let bad = |name, value: f64, expected| {
            Err(FlowError::BadOption {
                name,
                value,
                expected,
            })
        };
        if self.k == 0 {
            return bad("k", 0.0, "at least 1");
        }
        if !(self.tau.is_finite() && self.tau > 0.0) {
            return bad("tau", f64::from(self.tau), "finite and > 0");
        }
        if !(self.edge_weight.is_finite() && self.edge_weight >= 0.0) {
            return bad("edge weight", f64::from(self.edge_weight), "finite and ≥ 0");
        }
        if !(self.ridge.is_finite() && self.ridge >= 0.0) {
            return bad("ridge", f64::from(self.ridge), "finite and ≥ 0");
        }
        if !(self.edge_sigma.is_finite() && (0.0..=50.0).contains(&self.edge_sigma)) {
            return bad("edge sigma", f64::from(self.edge_sigma), "0 to 50");
        }
        if let Some(t) = self.outlier_threshold {
            if !(t.is_finite() && t > 0.0) {
                return bad("outlier threshold", f64::from(t), "finite and > 0");
            }
        }
        Ok(())
    }
}

/// A seed: a pixel of A with a known flow vector.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Seed {
    /// Column.
    pub x: usize,
    /// Row.
    pub y: usize,
    /// Flow `(u, v)`.
    pub flow: [f32; 2],
}

/// Seeds from matches over a `width × height` image A (sources rounded to pixels).
///
/// # Errors
/// No match, a source outside A, two sources on one pixel, a non-finite target.
pub fn seeds_from_matches(
    matches: &[Match],
    width: usize,
    height: usize,
) -> Result<Vec<Seed>, FlowError> {
    if matches.is_empty() {
        return Err(FlowError::NoSeeds);
    }
    let mut taken = vec![false; width * height];
    matches
        .iter()
        .map(|m| {
            let (x, y) = (m.x.round(), m.y.round());
            if !(x >= 0.0 && y >= 0.0 && (x as usize) < width && (y as usize) < height) {
                return Err(FlowError::SeedOutside {
                    x: m.x,
                    y: m.y,
                    width,
                    height,
                });
            }
            let flow = [m.x2 - m.x, m.y2 - m.y];
            if !flow.iter().all(|v| v.is_finite()) {
                return Err(FlowError::NonFiniteSeed { x: m.x, y: m.y });
            }
            let (x, y) = (x as usize, y as usize);
            if std::mem::replace(&mut taken[y * width + x], true) {
                return Err(FlowError::DuplicateSeed { x, y });
            }
            Ok(Seed { x, y, flow })
        })
        .collect()
}
