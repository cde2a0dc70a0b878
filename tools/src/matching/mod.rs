//! Sparse matching on dense descriptor maps: the paper's inference pipeline for flow, and
//! whole-image matching with geometric verification for pairs with large, unknown motion.
//!
//! For each source point `p` of image A, the best inner product in image B (NUMERICS.md §10:
//! i32 scores for int8 descriptors, f32 for float; the highest score wins and ties go to the
//! first candidate in row-major order), searched either
//! - over the window `[p.x − R, p.x + R] × [p.y − R_y, p.y + R_y]` clipped to B
//!   ([`search`]; A and B may differ in size), or
//! - over every pixel of B (`whole_image`): by default coarse to fine, through pyramids of
//!   pooled descriptors, at a cost linear in the number of points ([`pyramid`]), or exhaustively
//!   ([`WholeImageSearch::Exhaustive`]: chunked, threaded, vectorised, quadratic; [`search`]).
//!
//! With [`Similarity::Cosine`] both maps are L2-normalised first ([`descriptor`]), so scores
//! are cosines (×127² for int8). Then optional filters ([`filters`]), in this order:
//!
//! 1. minimum score (`min_score`),
//! 2. ratio test (`ratio`): the best score must be positive and the best score outside its 3×3
//!    neighbourhood must be at most `ratio · best`,
//! 3. forward-backward consistency (`fb_threshold`, the paper's `t = 3`): with `q = p + u_f(p)`
//!    and `u_b(q)` the best match of `q` back in A over the same window (or all of A), keep `p`
//!    if `‖u_b(q) + u_f(p)‖ ≤ t`. Both displacements are the integer ones, before refinement,
//! 4. mutual nearest (`mutual`): the backward match of `q` is exactly `p`,
//!
//! then sub-pixel refinement of the survivors (a parabola through the best score and its two
//! neighbours on each axis, in B; on x only for a row-only search, `radius_y = 0`, whose
//! matches stay on the source row), optionally neighbour support on the refined displacements
//! (`support`: enough nearby matches must move alike, [`filters::neighbour_support`]), and
//! optionally a robust geometric model ([`geometry`]) whose inliers are kept. The result does
//! not depend on the thread count.

pub mod descriptor;
pub mod filters;
pub mod geometry;
pub mod io;
pub mod linalg;
pub mod pyramid;
pub mod search;

use std::borrow::Cow;

use rayon::prelude::*;
use thiserror::Error;

pub use descriptor::{DescriptorElement, DescriptorError, DescriptorMap};
pub use geometry::{GeometryError, GeometryKind, GeometryOptions, GeometryRecord};
pub use io::{
    grid_points, matches_to_flow, parse_matches_csv, parse_matches_json, parse_points,
    read_matches, read_matches_document, read_points, write_matches, write_matches_csv, Match,
    MatchIoError, MatchesDocument, StageCount, CSV_HEADER,
};

use filters::Candidate;
pub use filters::SupportOptions;
use search::{search_window, Best};

/// How descriptors are compared.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Similarity {
    /// The raw inner product (the paper's).
    #[default]
    Dot,
    /// The inner product of L2-normalised descriptors (cosine; ×127² for int8).
    Cosine,
}

/// How [`MatchOptions::whole_image`] searches every pixel of the other picture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum WholeImageSearch {
    /// Pyramids of pooled descriptors, refined in windows down to full resolution
    /// ([`pyramid`]): linear in the number of points; the same result as exhaustive search
    /// wherever the true best lies in the windows.
    #[default]
    CoarseToFine,
    /// Every pixel scored for every point: exact, quadratic in the pixel count.
    Exhaustive,
}

/// Settings of [`match_points`].
#[derive(Clone, Debug, PartialEq)]
pub struct MatchOptions {
    /// Search radius R: the window is `[p − R, p + R]` horizontally, clipped to the target
    /// image (ignored with `whole_image`).
    pub radius: usize,
    /// Vertical search radius; `None` = `radius` (a square window). 0 searches the same row
    /// only, which is what a rectified stereo pair needs.
    pub radius_y: Option<usize>,
    /// Search every pixel of B (and of A for the backward match) instead of a window.
    pub whole_image: bool,
    /// How `whole_image` searches.
    pub search: WholeImageSearch,
    /// Worker threads of the whole-image search (0 = every core); the result is the same for
    /// every count.
    pub threads: usize,
    /// Raw inner product or cosine.
    pub similarity: Similarity,
    /// Forward-backward threshold `t` in pixels; `None` skips the check.
    pub fb_threshold: Option<f32>,
    /// Keep only mutual nearest neighbours.
    pub mutual: bool,
    /// Drop matches whose score is below this (in descriptor units: the raw i32 inner product
    /// for int8 descriptors).
    pub min_score: Option<f64>,
    /// Ratio test threshold in (0, 1]; `None` skips it.
    pub ratio: Option<f64>,
    /// Refine the surviving matches to sub-pixel precision.
    pub subpixel: bool,
    /// Keep only matches that enough neighbouring matches agree with; `None` skips it.
    pub support: Option<SupportOptions>,
    /// Fit a geometric model to the survivors and keep its inliers.
    pub geometry: Option<GeometryOptions>,
}

impl Default for MatchOptions {
    /// R = 32 window, raw inner product, t = 3 px (the paper's), no mutual / score / ratio
    /// filter, sub-pixel on, no neighbour support, no geometry.
    fn default() -> Self {
        MatchOptions {
            radius: 32,
            radius_y: None,
            whole_image: false,
            search: WholeImageSearch::CoarseToFine,
            threads: 0,
            similarity: Similarity::Dot,
            fb_threshold: Some(3.0),
            mutual: false,
            min_score: None,
            ratio: None,
            subpixel: true,
            support: None,
            geometry: None,
        }
    }
}

/// The matches, the count after each stage and the geometric model.
#[derive(Clone, Debug, PartialEq)]
pub struct MatchResult {
    /// Surviving matches, in the order of the source points.
    pub matches: Vec<Match>,
    /// Counts after each stage, first = source points.
    pub stages: Vec<StageCount>,
    /// The model fitted with [`MatchOptions::geometry`].
    pub geometry: Option<GeometryRecord>,
}

/// What went wrong setting up or running a match.
#[derive(Debug, Error)]
pub enum MatchError {
    /// A and B have descriptors of different lengths.
    #[error("descriptor lengths differ: {a} in A, {b} in B")]
    ChannelMismatch {
        /// Channels of A.
        a: usize,
        /// Channels of B.
        b: usize,
    },
    /// A source point is outside A.
    #[error("source point ({x}, {y}) is outside the {width}×{height} image")]
    PointOutside {
        /// Column.
        x: usize,
        /// Row.
        y: usize,
        /// Width of A.
        width: usize,
        /// Height of A.
        height: usize,
    },
    /// The forward-backward threshold is negative or not finite.
    #[error("forward-backward threshold {value} must be a non-negative number")]
    FbThreshold {
        /// The value given.
        value: f32,
    },
    /// The ratio is outside (0, 1].
    #[error("ratio {value} must be in (0, 1]")]
    Ratio {
        /// The value given.
        value: f64,
    },
    /// Neighbour support asks for no neighbours, or its tolerance is negative or not finite.
    #[error(
        "neighbour support needs at least 1 neighbour and a non-negative tolerance \
         (got {min_neighbours} and {tolerance} px)"
    )]
    Support {
        /// Neighbours asked for.
        min_neighbours: usize,
        /// Tolerance given.
        tolerance: f32,
    },
    /// Geometric verification failed.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
}

fn validate<T: DescriptorElement>(
    a: &DescriptorMap<T>,
    b: &DescriptorMap<T>,
    points: &[(usize, usize)],
    options: &MatchOptions,
) -> Result<(), MatchError> {
    if a.channels != b.channels {
        return Err(MatchError::ChannelMismatch {
            a: a.channels,
            b: b.channels,
        });
    }
    if let Some(&(x, y)) = points.iter().find(|&&(x, y)| x >= a.width || y >= a.height) {
        return Err(MatchError::PointOutside {
            x,
            y,
            width: a.width,
            height: a.height,
        });
    }
    if let Some(t) = options.fb_threshold {
        if !(t >= 0.0 && t.is_finite()) {
            return Err(MatchError::FbThreshold { value: t });
        }
    }
    if let Some(r) = options.ratio {
        if !(r > 0.0 && r <= 1.0) {
            return Err(MatchError::Ratio { value: r });
        }
    }
    if let Some(s) = options.support {
        if s.min_neighbours == 0 || !(s.tolerance >= 0.0 && s.tolerance.is_finite()) {
            return Err(MatchError::Support {
                min_neighbours: s.min_neighbours,
                tolerance: s.tolerance,
            });
        }
    }
    Ok(())
}

/// The maps and, for a coarse-to-fine whole-image search, their pyramids (empty otherwise).
struct Maps<'a, T> {
    a: &'a DescriptorMap<T>,
    b: &'a DescriptorMap<T>,
    a_levels: Vec<DescriptorMap<T>>,
    b_levels: Vec<DescriptorMap<T>>,
}

/// The backward match in A of each survivor's target.
fn backward_matches<T: DescriptorElement>(
    maps: &Maps<'_, T>,
    survivors: &[Candidate<T::Score>],
    options: &MatchOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Vec<Option<(usize, usize)>> {
    let (a, b) = (maps.a, maps.b);
    let radii = (options.radius, options.radius_y.unwrap_or(options.radius));
    if !options.whole_image {
        return survivors
            .par_iter()
            .map_init(Vec::new, |scores, (_, best)| {
                let back = search_window(
                    b.descriptor(best.x, best.y),
                    a,
                    (best.x, best.y),
                    radii,
                    false,
                    scores,
                )
                .map(|w| (w.x, w.y));
                progress(1);
                back
            })
            .collect();
    }
    // Each distinct target once (in row-major order of B).
    let mut targets: Vec<(usize, usize)> = survivors.iter().map(|(_, b)| (b.y, b.x)).collect();
    targets.sort_unstable();
    targets.dedup();
    let targets: Vec<(usize, usize)> = targets.into_iter().map(|(y, x)| (x, y)).collect();
    let found = pyramid::search_coarse_to_fine(
        (b, &maps.b_levels),
        (a, &maps.a_levels),
        &targets,
        false,
        options.threads,
        progress,
    );
    // The bar counts survivors; distinct targets can be fewer.
    progress((survivors.len() - targets.len()) as u64);
    survivors
        .iter()
        .map(|(_, best)| {
            let at = targets
                .binary_search_by(|&(x, y)| (y, x).cmp(&(best.y, best.x)))
                .expect("every target was searched");
            Some((found[at].x, found[at].y))
        })
        .collect()
}

/// Bytes [`match_points`] holds at its peak, the two maps included, for maps of `a` and `b`
/// pixels (width, height) with `channels` values of `element` bytes and `points` source
/// points: the maps, their normalised copies (cosine), the pyramids (coarse to fine) and a
/// few hundred bytes per point for the forward and backward searches and the matches.
pub fn match_memory(
    a: (usize, usize),
    b: (usize, usize),
    channels: usize,
    element: usize,
    points: usize,
    options: &MatchOptions,
) -> u64 {
    let map = |(w, h): (usize, usize)| (w * h * channels * element) as u64;
    let mut bytes = map(a) + map(b);
    if options.similarity == Similarity::Cosine {
        bytes *= 2;
    }
    if options.whole_image && options.search == WholeImageSearch::CoarseToFine {
        let levels = pyramid::levels_for(a, b);
        let pooled = |size: (usize, usize)| -> u64 {
            (1..=levels)
                .map(|l| (pyramid::cells(size, l) * channels * element) as u64)
                .sum()
        };
        bytes += pooled(a) + pooled(b);
    }
    bytes + points as u64 * 2 * (channels * element + 256) as u64
}

/// Matches `points` of A into B with the pipeline described in the module docs.
///
/// `progress` is called with the number of points finished since its last call (from any
/// thread); it lets the CLI drive a progress bar over `2 · points.len()` units (forward and
/// backward passes).
///
/// # Errors
/// If the descriptor lengths differ, a point is outside A, an option is out of range, or the
/// geometric model cannot be fitted.
pub fn match_points<T: DescriptorElement>(
    a: &DescriptorMap<T>,
    b: &DescriptorMap<T>,
    points: &[(usize, usize)],
    options: &MatchOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<MatchResult, MatchError> {
    validate(a, b, points, options)?;
    let (a, b): (Cow<DescriptorMap<T>>, Cow<DescriptorMap<T>>) = match options.similarity {
        Similarity::Dot => (Cow::Borrowed(a), Cow::Borrowed(b)),
        Similarity::Cosine => (
            Cow::Owned(a.normalized_on(options.threads)),
            Cow::Owned(b.normalized_on(options.threads)),
        ),
    };
    let (a, b) = (a.as_ref(), b.as_ref());
    let levels = match (options.whole_image, options.search) {
        (true, WholeImageSearch::CoarseToFine) => {
            pyramid::levels_for((a.width, a.height), (b.width, b.height))
        }
        _ => 0,
    };
    let maps = Maps {
        a,
        b,
        a_levels: pyramid::pyramid(a, levels, options.threads),
        b_levels: pyramid::pyramid(b, levels, options.threads),
    };
    let want_second = options.ratio.is_some();
    let radii = (options.radius, options.radius_y.unwrap_or(options.radius));

    let forward: Vec<Option<Best<T::Score>>> = if options.whole_image {
        pyramid::search_coarse_to_fine(
            (a, &maps.a_levels),
            (b, &maps.b_levels),
            points,
            want_second,
            options.threads,
            progress,
        )
        .into_iter()
        .map(Some)
        .collect()
    } else {
        points
            .par_iter()
            .map_init(Vec::new, |scores, &(x, y)| {
                let best = search_window(a.descriptor(x, y), b, (x, y), radii, want_second, scores);
                progress(1);
                best
            })
            .collect()
    };

    let mut stages = vec![StageCount {
        stage: "source points".into(),
        remaining: points.len(),
    }];
    let mut survivors: Vec<Candidate<T::Score>> = points
        .iter()
        .zip(forward)
        .filter_map(|(&p, best)| best.map(|best| (p, best)))
        .collect();
    stages.push(StageCount {
        stage: if options.whole_image {
            "best match in B".into()
        } else {
            "best match in window".into()
        },
        remaining: survivors.len(),
    });
    if let Some(min_score) = options.min_score {
        filters::min_score(&mut survivors, min_score, T::score_to_f64, &mut stages);
    }
    if let Some(ratio) = options.ratio {
        filters::ratio(&mut survivors, ratio, T::score_to_f64, &mut stages);
    }
    if options.fb_threshold.is_some() || options.mutual {
        let backward = backward_matches(&maps, &survivors, options, progress);
        survivors = filters::forward_backward(
            survivors,
            &backward,
            options.fb_threshold,
            options.mutual,
            &mut stages,
        );
    } else {
        progress(survivors.len() as u64);
    }

    // A row-only search (rectified stereo) keeps its matches on the row.
    let refine_y = options.whole_image || options.radius_y != Some(0);
    let mut matches: Vec<Match> = survivors
        .par_iter()
        .map(|&((x, y), best)| {
            let score = T::score_to_f64(best.score);
            let (x2, y2) = if options.subpixel {
                filters::refine(a.descriptor(x, y), b, (best.x, best.y), score, refine_y)
            } else {
                (best.x as f32, best.y as f32)
            };
            Match {
                x: x as f32,
                y: y as f32,
                x2,
                y2,
                score,
            }
        })
        .collect();
    if let Some(support) = &options.support {
        matches = filters::neighbour_support(matches, support, &mut stages);
    }

    let geometry = match &options.geometry {
        None => None,
        Some(geometry) => {
            let pairs: Vec<([f64; 2], [f64; 2])> = matches
                .iter()
                .map(|m| {
                    (
                        [f64::from(m.x), f64::from(m.y)],
                        [f64::from(m.x2), f64::from(m.y2)],
                    )
                })
                .collect();
            let estimate = geometry::estimate(&pairs, geometry)?;
            let mut flags = estimate.inliers.iter();
            matches.retain(|_| *flags.next().expect("one flag per match"));
            stages.push(StageCount {
                stage: format!("{} <= {} px", geometry.kind.name(), geometry.threshold),
                remaining: matches.len(),
            });
            Some(GeometryRecord {
                kind: geometry.kind,
                matrix: estimate.matrix,
                inliers: matches.len(),
                threshold: geometry.threshold,
            })
        }
    };
    Ok(MatchResult {
        matches,
        stages,
        geometry,
    })
}

#[cfg(test)]
mod tests;
