//! `autoscaler eval`: predicted matches or flow against ground-truth flow / disparity, or
//! matches against a known homography.

use std::path::PathBuf;

use clap::{ArgGroup, Args};

use crate::evaluate::{
    corner_error, evaluate, evaluate_homography, read_ground_truth, read_predicted_flow,
};
use crate::matching::geometry::read_homography;
use crate::matching::{matches_to_flow, read_matches_document, GeometryKind};

use super::{print_stdout, CliError};

/// `autoscaler eval`.
#[derive(Debug, Args)]
#[command(group(ArgGroup::new("prediction").required(true).args(["matches", "flo"])))]
#[command(group(ArgGroup::new("truth").required(true).args(["gt", "homography"])))]
pub struct EvalArgs {
    /// Predicted matches (.csv or .json from `match`).
    #[arg(long, value_name = "matches.csv|json")]
    pub matches: Option<PathBuf>,
    /// Predicted flow (.flo, or a KITTI flow .png).
    #[arg(long, value_name = "PRED.flo", conflicts_with = "homography")]
    pub flo: Option<PathBuf>,
    /// Ground truth: flow (.flo, KITTI .png, 3-channel .pfm) or disparity of a rectified
    /// pair (1-channel .pfm, gray .png).
    #[arg(long, value_name = "GT")]
    pub gt: Option<PathBuf>,
    /// Ground truth of a planar pair: the 3×3 homography mapping pixels of A to B (9 numbers,
    /// whitespace separated, row by row). Reports MMA@1/2/3/5 and the mutual share.
    #[arg(
        long,
        value_name = "H.txt",
        conflicts_with = "gt",
        requires = "matches"
    )]
    pub homography: Option<PathBuf>,
    /// Disparity PNG scale: d = value / scale [default: 256 for 16-bit PNGs, KITTI].
    #[arg(long, value_name = "S")]
    pub disp_scale: Option<f32>,
    /// Print the report as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn print_report<R: serde::Serialize + std::fmt::Display>(
    report: &R,
    json: bool,
) -> Result<(), CliError> {
    if json {
        let text = serde_json::to_string_pretty(report).map_err(|e| CliError(e.to_string()))?;
        print_stdout(&format!("{text}\n"))
    } else {
        print_stdout(&report.to_string())
    }
}

pub(crate) fn run_eval(args: &EvalArgs) -> Result<(), CliError> {
    let error = |e: &dyn std::fmt::Display| CliError(e.to_string());
    if let Some(h_path) = &args.homography {
        let h = read_homography(h_path).map_err(|e| error(&e))?;
        let path = args
            .matches
            .as_ref()
            .ok_or_else(|| CliError("--homography needs --matches".into()))?;
        let document = read_matches_document(path).map_err(|e| error(&e))?;
        let mut report = evaluate_homography(&document.matches, &h, &document.stages)
            .map_err(|e| CliError(format!("{}: {e}", path.display())))?;
        if let Some(g) = &document.geometry {
            if g.kind == GeometryKind::Homography && document.width > 0 {
                report.model_corner_error =
                    Some(corner_error(&g.matrix, &h, document.width, document.height));
            }
        }
        return print_report(&report, args.json);
    }
    let gt = args
        .gt
        .as_ref()
        .ok_or_else(|| CliError("give --gt or --homography".into()))?;
    let truth = read_ground_truth(gt, args.disp_scale).map_err(|e| error(&e))?;
    let predicted = match (&args.matches, &args.flo) {
        (Some(path), _) => {
            let matches = read_matches_document(path).map_err(|e| error(&e))?.matches;
            if matches.is_empty() {
                return Err(CliError(format!("{}: no matches", path.display())));
            }
            matches_to_flow(&matches, truth.width(), truth.height())
                .map_err(|e| CliError(format!("{}: {e}", path.display())))?
        }
        (None, Some(path)) => read_predicted_flow(path).map_err(|e| error(&e))?,
        (None, None) => return Err(CliError("give --matches or --flo".into())),
    };
    let report = evaluate(&predicted, &truth).map_err(|e| error(&e))?;
    print_report(&report, args.json)
}
