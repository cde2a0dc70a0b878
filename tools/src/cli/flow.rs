//! `autoscaler flow`: dense flow from A to B by edge-aware interpolation of the matches
//! ([`crate::flow`]).

use std::path::PathBuf;
use std::time::Instant;

use clap::{Args, ValueEnum};

use crate::atomic::write_bytes_atomic;
use crate::flow::edges::luma;
use crate::flow::{
    flow_colour_picture, interpolate, seeds_from_matches, InterpolationOptions, Method,
};
use crate::flow_io::{encode_flo, encode_kitti_flow_png};
use crate::matching::{read_matches_document, Match};
use crate::viz;

use super::input::load_image;
use super::matching::{find_matches, Found, SearchArgs};
use super::{check_output, extension_of, print_stdout, CliError, Reporter};

/// How pixels between the matches get their flow (`--interpolation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum InterpolationArg {
    /// Locally weighted affine fit over the geodesic K nearest matches (EpicFlow LA).
    Affine,
    /// Weighted mean over the geodesic K nearest matches (EpicFlow NW).
    Nw,
    /// The flow of the nearest match (Euclidean; the baseline).
    Nearest,
}

/// `autoscaler flow`.
#[derive(Debug, Args)]
#[command(mut_arg("step", |a| a.default_value("4")))]
pub struct FlowArgs {
    /// Source picture A (its edges steer the interpolation).
    pub a: PathBuf,
    /// Target picture B; not needed with --matches.
    #[arg(required_unless_present = "matches")]
    pub b: Option<PathBuf>,
    /// Write the dense flow: .flo (Middlebury) or .png (KITTI 16-bit flow).
    #[arg(short, long, value_name = "flow.flo|png")]
    pub output: PathBuf,
    /// Write the Middlebury colour picture of the flow (.png).
    #[arg(long, value_name = "flow.png")]
    pub viz: Option<PathBuf>,
    /// Interpolate these matches (.csv or .json from `match`, sources in A) instead of
    /// matching A and B; the search and model flags are then unused.
    #[arg(long, value_name = "matches.csv|json")]
    pub matches: Option<PathBuf>,
    /// How pixels between the matches get their flow.
    #[arg(long, value_enum, default_value_t = InterpolationArg::Affine)]
    pub interpolation: InterpolationArg,
    /// Matches per fit (K).
    #[arg(long, value_name = "K", default_value_t = InterpolationOptions::default().k)]
    pub neighbours: usize,
    /// Distance scale τ of the weights exp(−D/τ) (edge-free pixels).
    #[arg(long, value_name = "TAU", default_value_t = InterpolationOptions::default().tau)]
    pub tau: f32,
    /// Edge weight λ of the geodesic cost 1 + λ·edge.
    #[arg(long, value_name = "LAMBDA", default_value_t = InterpolationOptions::default().edge_weight)]
    pub edge_weight: f32,
    /// Ridge ρ (px²) of the affine fit: penalty ρ·Σw·‖J‖² on its Jacobian J.
    #[arg(long, value_name = "RHO", default_value_t = InterpolationOptions::default().ridge)]
    pub ridge: f32,
    /// Gaussian smoothing (σ, px) of A's luma before its edge map.
    #[arg(long, value_name = "SIGMA", default_value_t = InterpolationOptions::default().edge_sigma)]
    pub edge_sigma: f32,
    /// Drop matches farther than PX from the median flow of their K geodesic neighbours.
    #[arg(
        long,
        value_name = "PX",
        default_value_t = 3.0,
        conflicts_with = "no_outlier_filter"
    )]
    pub outlier_threshold: f32,
    /// Keep every match (no outlier filter).
    #[arg(long)]
    pub no_outlier_filter: bool,
    /// Source points, search, filters and model, as for `match`.
    #[command(flatten)]
    pub search: SearchArgs,
}

fn interpolation_options(args: &FlowArgs) -> InterpolationOptions {
    InterpolationOptions {
        method: match args.interpolation {
            InterpolationArg::Affine => Method::Affine,
            InterpolationArg::Nw => Method::NadarayaWatson,
            InterpolationArg::Nearest => Method::Nearest,
        },
        k: args.neighbours,
        tau: args.tau,
        edge_weight: args.edge_weight,
        ridge: args.ridge,
        edge_sigma: args.edge_sigma,
        outlier_threshold: (!args.no_outlier_filter).then_some(args.outlier_threshold),
    }
}

pub(crate) fn run_flow(args: &FlowArgs, reporter: &Reporter) -> Result<(), CliError> {
    check_output(&args.output, &["flo", "png"], "the flow output")?;
    if let Some(path) = &args.viz {
        check_output(path, &["png"], "the flow picture")?;
        if *path == args.output {
            return Err(CliError(format!(
                "{}: --viz and -o name the same file",
                path.display()
            )));
        }
    }
    let options = interpolation_options(args);
    options.validate().map_err(|e| CliError(e.to_string()))?;
    let (image_a, matches): (_, Vec<Match>) = match (&args.matches, &args.b) {
        (Some(path), _) => {
            let image_a = load_image(&args.a)?;
            let document = read_matches_document(path).map_err(|e| CliError(e.to_string()))?;
            let (w, h) = (image_a.width(), image_a.height());
            if document.width > 0 && (document.width, document.height) != (w, h) {
                return Err(CliError(format!(
                    "{}: the matches are for a {}×{} image A but {} is {w}×{h}",
                    path.display(),
                    document.width,
                    document.height,
                    args.a.display()
                )));
            }
            if document.matches.is_empty() {
                return Err(CliError(format!(
                    "{}: no matches; nothing written",
                    path.display()
                )));
            }
            (image_a, document.matches)
        }
        (None, Some(b)) => {
            let Found {
                result, pictures, ..
            } = find_matches(&args.a, b, &args.search, Some("flow"), reporter)?;
            let (image_a, _) = pictures.ok_or_else(|| CliError("flow needs pictures".into()))?;
            (image_a, result.matches)
        }
        (None, None) => return Err(CliError("give B or --matches".into())),
    };
    let (width, height) = (image_a.width(), image_a.height());
    let started = Instant::now();
    let seeds = seeds_from_matches(&matches, width, height)
        .map_err(|e| CliError(format!("{e}; nothing written")))?;
    let (flow, report) = interpolate(&luma(&image_a.rgb), width, height, &seeds, &options)
        .map_err(|e| CliError(format!("{e}; nothing written")))?;
    let elapsed = started.elapsed().as_secs_f64();
    if !reporter.quiet {
        print_stdout(&format!(
            "{:<32}{:>8}\n{:<32}{:>8}\n{:<32}{:>8}\n{:<32}{:>8}\n",
            "seeds (matches)",
            report.seeds,
            "dropped as outliers",
            report.outliers,
            "affine cells",
            report.affine_cells,
            "weighted-mean cells",
            report.mean_cells,
        ))?;
    }
    reporter.note(&format!(
        "interpolated {width}×{height} in {elapsed:.2} s ({:?})",
        args.interpolation
    ));

    // Encode everything first; then write, each file atomically.
    let bytes = match extension_of(&args.output).as_deref() {
        Some("png") => encode_kitti_flow_png(&flow)
            .map_err(|e| CliError(format!("{}: {e}", args.output.display())))?,
        _ => encode_flo(&flow),
    };
    let picture = args.viz.as_ref().map(|_| flow_colour_picture(&flow));
    write_bytes_atomic(&args.output, &bytes)
        .map_err(|e| CliError(format!("{}: {e}", args.output.display())))?;
    if let (Some(path), Some(picture)) = (&args.viz, &picture) {
        viz::write_png(path, picture).map_err(|e| CliError(e.to_string()))?;
    }
    for path in std::iter::once(&args.output).chain(&args.viz) {
        reporter.note(&format!("wrote {}", path.display()));
    }
    Ok(())
}
