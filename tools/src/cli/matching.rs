//! `autoscaler match`: sparse correspondences from picture (or descriptor map) A to B.

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::{Args, ValueEnum};
use indicatif::ProgressBar;

use crate::flow_io::write_flo;
use crate::identity::{check_same_model, read_identified, Provenance};
use crate::matching::{
    grid_points, match_memory, match_points, matches_to_flow, read_points, write_matches,
    DescriptorElement, DescriptorMap, GeometryKind, GeometryOptions, MatchOptions, MatchResult,
    MatchesDocument, Similarity, SupportOptions, WholeImageSearch,
};
use crate::npy::AnyDescriptorMap;
use crate::viz;

use super::backend::Backend;
use super::input::{load_image, InputImage};
use super::{
    check_output, extension_of, print_stdout, warn_if_untrained, CliError, ModelArgs, Reporter,
};

/// How `--viz` draws matches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum VizStyle {
    /// A and B side by side, a line per match.
    Lines,
    /// Flow arrows on A.
    Arrows,
}

/// How descriptors are compared (`--similarity`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SimilarityArg {
    /// Inner product of L2-normalised descriptors.
    Cosine,
    /// Raw inner product (the paper's).
    Dot,
}

/// How `--whole-image` searches (`--search`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SearchArg {
    /// Pyramids of pooled descriptors refined down to full resolution: linear in the pixels.
    CoarseToFine,
    /// Every pixel for every point: exact, quadratic in the pixels (hours at 12 MP).
    Exhaustive,
}

/// The geometric model of `--geometry`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GeometryArg {
    /// A plane-to-plane homography (4-point samples).
    Homography,
    /// A fundamental matrix (8-point samples), for general scenes.
    Fundamental,
}

/// `autoscaler match`.
#[derive(Debug, Args)]
pub struct MatchArgs {
    /// Source picture A (or its descriptors, A.npy from `extract`).
    pub a: PathBuf,
    /// Target picture B (or B.npy); any size.
    pub b: PathBuf,
    /// Write the matches: .csv (x,y,x2,y2,score) or .json (with the filter counts and model).
    #[arg(short, long, value_name = "matches.csv|json")]
    pub output: Option<PathBuf>,
    /// Write a picture of the matches (.png).
    #[arg(long, value_name = "matches.png")]
    pub viz: Option<PathBuf>,
    /// Picture style for --viz.
    #[arg(long, value_enum, default_value_t = VizStyle::Lines)]
    pub viz_style: VizStyle,
    /// Enlarge the picture this many times (nearest neighbour) [default: the smallest of 1..=4
    /// that makes it at least 640 px wide].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=16))]
    pub viz_zoom: Option<u32>,
    /// At most this many matches are drawn, evenly spread (0 = all).
    #[arg(long, value_name = "N", default_value_t = 300)]
    pub viz_max: usize,
    /// Write the matches as a sparse Middlebury .flo (unmatched pixels invalid).
    #[arg(long, value_name = "sparse.flo")]
    pub flo: Option<PathBuf>,
    /// Source points, search, filters, geometry and model.
    #[command(flatten)]
    pub search: SearchArgs,
}

/// The flags that choose source points, the search, the filters, the geometric model and the
/// model: shared by `match` and `flow`.
#[derive(Debug, Args)]
pub struct SearchArgs {
    /// Source points on a grid with this spacing in pixels.
    #[arg(long, value_name = "N", default_value_t = 8, conflicts_with = "points")]
    pub step: usize,
    /// Source points from a file: "x y" or "x,y" integer pixels per line, # comments.
    #[arg(long, value_name = "FILE")]
    pub points: Option<PathBuf>,
    /// Search every pixel of B, keeping mutual nearest neighbours (the best match of the
    /// target over all of A is the source itself), instead of a window.
    #[arg(long)]
    pub whole_image: bool,
    /// How --whole-image searches B (and A, for the mutual check).
    #[arg(long, value_enum, default_value_t = SearchArg::CoarseToFine, requires = "whole_image")]
    pub search: SearchArg,
    /// Refuse, before any work, a request whose estimated peak memory exceeds SIZE (bytes or
    /// K/M/G/T, e.g. 8G) [default: the memory available, MemAvailable of /proc/meminfo].
    #[arg(long, value_name = "SIZE", value_parser = super::memory::parse_size)]
    pub max_memory: Option<u64>,
    /// Worker threads of --whole-image [default: all cores]; the output is the same for any.
    #[arg(long, value_name = "N", requires = "whole_image")]
    pub threads: Option<usize>,
    /// Compare descriptors by cosine or raw inner product [default: cosine with --whole-image,
    /// dot otherwise].
    #[arg(long, value_enum)]
    pub similarity: Option<SimilarityArg>,
    /// Search radius R: candidates in [p − R, p + R]² (NUMERICS.md §10 for ties).
    #[arg(
        long,
        value_name = "R",
        default_value_t = 32,
        conflicts_with = "whole_image"
    )]
    pub radius: usize,
    /// Vertical search radius [default: R]; 0 searches along the row only (rectified stereo).
    #[arg(long, value_name = "RY", conflicts_with = "whole_image")]
    pub radius_y: Option<usize>,
    /// Forward-backward consistency threshold t in pixels (the paper's t = 3).
    #[arg(
        long,
        value_name = "T",
        default_value_t = 3.0,
        conflicts_with = "whole_image"
    )]
    pub fb_threshold: f32,
    /// Skip the forward-backward check.
    #[arg(long, conflicts_with = "whole_image")]
    pub no_fb: bool,
    /// Keep only mutual nearest neighbours (always on with --whole-image).
    #[arg(long)]
    pub mutual: bool,
    /// Drop matches whose inner product is below S (raw i32 units for int8 descriptors;
    /// 127²·cos with cosine similarity).
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    pub min_score: Option<f64>,
    /// Ratio test: best score outside the best's 3×3 neighbourhood must be ≤ RATIO·best.
    #[arg(long, value_name = "RATIO")]
    pub ratio: Option<f64>,
    /// Keep integer matches (no parabola sub-pixel refinement).
    #[arg(long)]
    pub no_subpixel: bool,
    /// Neighbour support: keep a match only if at least K other matches within
    /// --support-radius px of its source move within --support-tolerance px as it does
    /// (after sub-pixel refinement).
    #[arg(long, value_name = "K")]
    pub support: Option<usize>,
    /// Neighbourhood of --support: sources within this many pixels on each axis.
    #[arg(long, value_name = "PX", default_value_t = 8, requires = "support")]
    pub support_radius: usize,
    /// Displacement tolerance of --support in pixels.
    #[arg(long, value_name = "PX", default_value_t = 1.0, requires = "support")]
    pub support_tolerance: f32,
    /// Verify the matches with a robust geometric model (LO-RANSAC) and keep its inliers.
    #[arg(long, value_enum)]
    pub geometry: Option<GeometryArg>,
    /// Inlier threshold of --geometry in pixels (transfer error for a homography, Sampson
    /// distance for a fundamental matrix).
    #[arg(long, value_name = "PX", default_value_t = 3.0, requires = "geometry")]
    pub inlier_threshold: f64,
    /// Seed of the RANSAC sampler (the same seed gives the same model).
    #[arg(long, value_name = "N", default_value_t = 0, requires = "geometry")]
    pub seed: u64,
    /// Model selection.
    #[command(flatten)]
    pub model: ModelArgs,
}

/// The two descriptor maps of a match, and the pictures when the inputs were pictures.
struct MatchInputs {
    a: AnyDescriptorMap,
    b: AnyDescriptorMap,
    pictures: Option<(InputImage, InputImage)>,
}

/// Loads A and B: two `.npy` maps, or two pictures whose descriptors `search.model` computes
/// (then also the pictures). `pictures_needed` names what needs pictures, for the error.
fn load_match_inputs(
    a_path: &Path,
    b_path: &Path,
    search: &SearchArgs,
    pictures_needed: Option<&str>,
    reporter: &Reporter,
) -> Result<MatchInputs, CliError> {
    let is_npy = |p: &Path| extension_of(p).as_deref() == Some("npy");
    match (is_npy(a_path), is_npy(b_path)) {
        (true, true) => {
            if let Some(what) = pictures_needed {
                return Err(CliError(format!(
                    "{what} needs pictures as inputs, not .npy descriptors"
                )));
            }
            let (a, provenance_a) = read_identified(a_path).map_err(|e| CliError(e.to_string()))?;
            let (b, provenance_b) = read_identified(b_path).map_err(|e| CliError(e.to_string()))?;
            let (wa, ha, channels) = a.shape();
            let (wb, hb, _) = b.shape();
            let element = match &a {
                AnyDescriptorMap::Int8(_) => 1,
                AnyDescriptorMap::Float(_) => 4,
            };
            check_memory(search, ((wa, ha), (wb, hb)), (channels, element), |_| Ok(0))?;
            // Descriptors of two different models must not be matched (FORMAT.md §3.1).
            let (label_a, label_b) = (a_path.display().to_string(), b_path.display().to_string());
            let warning = check_same_model(
                provenance_a.model(),
                provenance_b.model(),
                &label_a,
                &label_b,
            )
            .map_err(CliError)?;
            if let Some(warning) = warning {
                let reasons: Vec<String> = [&provenance_a, &provenance_b]
                    .into_iter()
                    .filter_map(|p| match p {
                        Provenance::Unknown { reason } => Some(reason.clone()),
                        Provenance::Known(_) => None,
                    })
                    .collect();
                reporter.note(&format!("{warning} ({})", reasons.join("; ")));
            }
            Ok(MatchInputs {
                a,
                b,
                pictures: None,
            })
        }
        (false, false) => {
            let backend = Backend::from_args(&search.model)?;
            // From the headers, before decoding: a request too big is refused up front.
            if let (Ok(a), Ok(b)) = (
                image::image_dimensions(a_path),
                image::image_dimensions(b_path),
            ) {
                let size = |(w, h): (u32, u32)| (w as usize, h as usize);
                check_memory(
                    search,
                    (size(a), size(b)),
                    backend.descriptor_layout(),
                    |(w, h)| backend.extract_bytes(w, h, extract_threads()),
                )?;
            }
            let image_a = load_image(a_path)?;
            let image_b = load_image(b_path)?;
            warn_if_untrained(&backend, reporter);
            let started = Instant::now();
            let bar_a = reporter.bar(1, "descriptors A");
            let bar_b = reporter.bar(1, "descriptors B");
            let progress = |bar: &ProgressBar| {
                let bar = bar.clone();
                move |done: u64, total: u64| {
                    bar.set_length(total);
                    bar.set_position(done);
                }
            };
            let (on_a, on_b) = (progress(&bar_a), progress(&bar_b));
            let threads = extract_threads();
            let (a, b) = rayon::join(
                || backend.extract(&image_a, false, threads, &on_a),
                || backend.extract(&image_b, false, threads, &on_b),
            );
            bar_a.finish_and_clear();
            bar_b.finish_and_clear();
            let (a, b) = (a?, b?);
            reporter.note(&format!(
                "descriptors: {} in {:.2} s",
                backend.describe(),
                started.elapsed().as_secs_f64()
            ));
            Ok(MatchInputs {
                a: a.descriptors,
                b: b.descriptors,
                pictures: Some((image_a, image_b)),
            })
        }
        _ => Err(CliError(
            "A and B must both be pictures or both be .npy descriptor maps".into(),
        )),
    }
}

/// Threads of each of the two extractions, which run side by side on half the cores each.
fn extract_threads() -> usize {
    (super::backend::all_cores() / 2).max(1)
}

/// Refuses the match of pictures (or maps) of sizes `a` and `b` when its estimated peak exceeds
/// `--max-memory`: the pictures (RGB, 3 bytes a pixel; none for maps) with either both
/// extractions (`extract`: bytes of one) or the matching ([`match_memory`]), whichever is more.
fn check_memory(
    search: &SearchArgs,
    (a, b): ((usize, usize), (usize, usize)),
    (channels, element): (usize, usize),
    extract: impl Fn((usize, usize)) -> Result<u64, CliError>,
) -> Result<(), CliError> {
    let options = match_options(search);
    let (extract_a, extract_b) = (extract(a)?, extract(b)?);
    let pictures = if extract_a > 0 {
        3 * (a.0 * a.1 + b.0 * b.1) as u64
    } else {
        0
    };
    let points = match &search.points {
        // Each line of a points file holds at least 4 bytes ("x y\n").
        Some(path) => std::fs::metadata(path).map_or(0, |m| m.len() as usize / 4),
        None => a.0.div_ceil(search.step.max(1)) * a.1.div_ceil(search.step.max(1)),
    };
    let matching = match_memory(a, b, channels, element, points, &options);
    let peak = pictures + (extract_a + extract_b).max(matching);
    let hint = if options.whole_image && options.search == WholeImageSearch::Exhaustive {
        ""
    } else {
        " (smaller pictures or a larger --step need less)"
    };
    super::memory::check(peak, search.max_memory, "this match", hint)
}

fn run_matching<T: DescriptorElement>(
    a: &DescriptorMap<T>,
    b: &DescriptorMap<T>,
    points: &[(usize, usize)],
    options: &MatchOptions,
    reporter: &Reporter,
) -> Result<MatchResult, CliError> {
    let bar = reporter.bar(2 * points.len() as u64, "matching");
    let result = match_points(a, b, points, options, &|n| bar.inc(n));
    bar.finish_and_clear();
    result.map_err(|e| CliError(e.to_string()))
}

/// The matching options the flags ask for.
pub fn match_options(args: &SearchArgs) -> MatchOptions {
    let similarity = match (args.similarity, args.whole_image) {
        (Some(SimilarityArg::Cosine), _) | (None, true) => Similarity::Cosine,
        (Some(SimilarityArg::Dot), _) | (None, false) => Similarity::Dot,
    };
    let geometry = args.geometry.map(|kind| GeometryOptions {
        threshold: args.inlier_threshold,
        seed: args.seed,
        ..GeometryOptions::new(match kind {
            GeometryArg::Homography => GeometryKind::Homography,
            GeometryArg::Fundamental => GeometryKind::Fundamental,
        })
    });
    MatchOptions {
        radius: args.radius,
        radius_y: args.radius_y,
        whole_image: args.whole_image,
        search: match args.search {
            SearchArg::CoarseToFine => WholeImageSearch::CoarseToFine,
            SearchArg::Exhaustive => WholeImageSearch::Exhaustive,
        },
        threads: args.threads.unwrap_or(0),
        similarity,
        fb_threshold: (!args.no_fb && !args.whole_image).then_some(args.fb_threshold),
        mutual: args.mutual || args.whole_image,
        min_score: args.min_score,
        ratio: args.ratio,
        subpixel: !args.no_subpixel,
        support: args.support.map(|min_neighbours| SupportOptions {
            min_neighbours,
            radius: args.support_radius,
            tolerance: args.support_tolerance,
        }),
        geometry,
    }
}

/// The matches of A and B, A's size, and the pictures when the inputs were pictures.
pub(crate) struct Found {
    pub(crate) result: MatchResult,
    pub(crate) width: usize,
    pub(crate) height: usize,
    pub(crate) pictures: Option<(InputImage, InputImage)>,
}

/// Descriptors, source points, search and filters: everything `match` and `flow` share. Prints
/// the stage table (unless quiet); no surviving match is an error.
pub(crate) fn find_matches(
    a_path: &Path,
    b_path: &Path,
    search: &SearchArgs,
    pictures_needed: Option<&str>,
    reporter: &Reporter,
) -> Result<Found, CliError> {
    if search.threads == Some(0) {
        return Err(CliError("--threads must be at least 1".into()));
    }
    let options = match_options(search);
    let inputs = load_match_inputs(a_path, b_path, search, pictures_needed, reporter)?;
    let (wa, ha, ca) = inputs.a.shape();
    let (_, _, cb) = inputs.b.shape();
    if ca != cb {
        return Err(CliError(format!(
            "A has {ca} descriptor channels but B has {cb}"
        )));
    }
    let points = match &search.points {
        Some(path) => read_points(path, wa, ha),
        None => grid_points(wa, ha, search.step),
    }
    .map_err(|e| CliError(e.to_string()))?;
    if points.is_empty() {
        return Err(CliError("no source points to match".into()));
    }
    let started = Instant::now();
    let result = match (&inputs.a, &inputs.b) {
        (AnyDescriptorMap::Int8(a), AnyDescriptorMap::Int8(b)) => {
            run_matching(a, b, &points, &options, reporter)?
        }
        (AnyDescriptorMap::Float(a), AnyDescriptorMap::Float(b)) => {
            run_matching(a, b, &points, &options, reporter)?
        }
        _ => {
            return Err(CliError(
                "A and B descriptors have different dtypes (int8 vs float32)".into(),
            ))
        }
    };
    let elapsed = started.elapsed().as_secs_f64();
    if !reporter.quiet {
        let table: String = result
            .stages
            .iter()
            .map(|stage| format!("{:<32}{:>8}\n", stage.stage, stage.remaining))
            .collect();
        print_stdout(&table)?;
    }
    if result.matches.is_empty() {
        return Err(CliError(
            "no match survived the filters; nothing written (try a larger --radius or \
             --fb-threshold)"
                .into(),
        ));
    }
    reporter.note(&format!(
        "matched {} points in {elapsed:.2} s: {} matches",
        points.len(),
        result.matches.len()
    ));
    if let Some(g) = &result.geometry {
        let rows: Vec<String> = g
            .matrix
            .iter()
            .map(|r| format!("[{:.6e}, {:.6e}, {:.6e}]", r[0], r[1], r[2]))
            .collect();
        reporter.note(&format!(
            "{}: {} inliers, matrix [{}]",
            g.kind.name(),
            g.inliers,
            rows.join(", ")
        ));
    }
    Ok(Found {
        result,
        width: wa,
        height: ha,
        pictures: inputs.pictures,
    })
}

pub(crate) fn run_match(args: &MatchArgs, reporter: &Reporter) -> Result<(), CliError> {
    if let Some(path) = &args.output {
        check_output(path, &["csv", "json"], "the matches output")?;
    }
    if let Some(path) = &args.viz {
        check_output(path, &["png"], "the match picture")?;
    }
    if let Some(path) = &args.flo {
        check_output(path, &["flo"], "the sparse flow output")?;
    }
    let Found {
        result,
        width: wa,
        height: ha,
        pictures,
    } = find_matches(
        &args.a,
        &args.b,
        &args.search,
        args.viz.as_ref().map(|_| "--viz"),
        reporter,
    )?;
    // Build every output in memory first; then write them, each atomically.
    let flow = match &args.flo {
        Some(_) => {
            Some(matches_to_flow(&result.matches, wa, ha).map_err(|e| CliError(e.to_string()))?)
        }
        None => None,
    };
    let picture = match (&args.viz, &pictures) {
        (Some(_), Some((a, b))) => Some(match args.viz_style {
            VizStyle::Lines => {
                let zoom = args
                    .viz_zoom
                    .unwrap_or_else(|| viz::auto_zoom(a.rgb.width() + b.rgb.width(), 640));
                viz::side_by_side(&a.rgb, &b.rgb, &result.matches, args.viz_max, zoom)
            }
            VizStyle::Arrows => {
                let zoom = args
                    .viz_zoom
                    .unwrap_or_else(|| viz::auto_zoom(a.rgb.width(), 640));
                viz::flow_arrows(&a.rgb, &result.matches, args.viz_max, zoom)
            }
        }),
        _ => None,
    };
    if let Some(path) = &args.output {
        let document = MatchesDocument {
            width: wa,
            height: ha,
            stages: result.stages.clone(),
            geometry: result.geometry.clone(),
            matches: result.matches.clone(),
        };
        write_matches(path, &document).map_err(|e| CliError(e.to_string()))?;
    }
    if let (Some(path), Some(flow)) = (&args.flo, &flow) {
        write_flo(path, flow).map_err(|e| CliError(e.to_string()))?;
    }
    if let (Some(path), Some(picture)) = (&args.viz, &picture) {
        viz::write_png(path, picture).map_err(|e| CliError(e.to_string()))?;
    }
    for path in [&args.output, &args.flo, &args.viz].into_iter().flatten() {
        reporter.note(&format!("wrote {}", path.display()));
    }
    Ok(())
}
