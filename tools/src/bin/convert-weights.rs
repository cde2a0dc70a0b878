//! `convert-weights`: float AutoScaler model (safetensors + JSON, docs/FORMAT.md §1) →
//! calibrated int8 blob (FORMAT.md §2), with a per-layer report.
//!
//! Any failure prints one line `convert-weights: error: …` naming the problem, exits with
//! status 1 and leaves no output file behind (outputs are written to a temporary file in the
//! destination directory and renamed at the end).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, ValueEnum};

use autoscaler_tools::atomic::write_bytes_atomic;
use autoscaler_tools::calibrate::{load_images, Clipping};
use autoscaler_tools::convert::{convert, int8_graph};
use autoscaler_tools::model_file::FloatModel;

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ClippingArg {
    /// Observed [min, max] of each layer.
    Minmax,
    /// The range shrink with the least quantization noise (docs/NUMERICS.md §8).
    Mse,
}

/// Convert a float AutoScaler model into the quantized int8 blob read by `autoscaler::Model`.
#[derive(Debug, Parser)]
#[command(name = "convert-weights", version)]
struct Args {
    /// Float weights (safetensors, docs/FORMAT.md §1).
    #[arg(long, value_name = "M.safetensors")]
    weights: PathBuf,
    /// Model config (JSON, docs/FORMAT.md §1).
    #[arg(long, value_name = "M.json")]
    config: PathBuf,
    /// Calibration images: png/jpeg files or directories of them (not the validation images).
    #[arg(long, value_name = "DIR_OR_FILE", num_args = 1.., required = true)]
    calibration: Vec<PathBuf>,
    /// Output blob (docs/FORMAT.md §2).
    #[arg(long, value_name = "M.asq")]
    output: PathBuf,
    /// Also write the report as JSON.
    #[arg(long, value_name = "report.json")]
    report: Option<PathBuf>,
    /// Images outside calibration on which to compare the int8 engine with the f32 reference
    /// (files or directories).
    #[arg(long, value_name = "DIR_OR_FILE", num_args = 1..)]
    eval_images: Vec<PathBuf>,
    /// How activation ranges are chosen.
    #[arg(long, value_enum, default_value = "mse")]
    clipping: ClippingArg,
    /// Quantize the graph as trained. By default each 1×1 conv over `concat(upsample(a), b)`
    /// is split into a conv of `a` at its lower resolution, up-sampled, and added as the
    /// residual of a conv of `b`: the same float function at a fraction of the MACs
    /// (docs/NUMERICS.md §11).
    #[arg(long)]
    as_trained: bool,
}

/// Fails early, before the long calibration, if `path` cannot be created where it is.
fn check_writable_destination(path: &Path) -> Result<(), String> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        return Err(format!(
            "cannot write {}: directory {} does not exist",
            path.display(),
            dir.display()
        ));
    }
    if path.is_dir() {
        return Err(format!(
            "cannot write {}: it is a directory",
            path.display()
        ));
    }
    Ok(())
}

fn run(args: Args) -> Result<(), String> {
    check_writable_destination(&args.output)?;
    if let Some(r) = &args.report {
        check_writable_destination(r)?;
    }
    let model = FloatModel::load(&args.weights, &args.config).map_err(|e| e.to_string())?;
    let (model, rewrites) = if args.as_trained {
        (model, Vec::new())
    } else {
        int8_graph(&model)
    };
    for line in &rewrites {
        println!("rewrite: {line}");
    }
    let images = load_images(&args.calibration, model.config.input_channels)
        .map_err(|e| format!("calibration: {e}"))?;
    let eval_images = if args.eval_images.is_empty() {
        Vec::new()
    } else {
        load_images(&args.eval_images, model.config.input_channels)
            .map_err(|e| format!("eval images: {e}"))?
    };
    let clipping = match args.clipping {
        ClippingArg::Minmax => Clipping::MinMax,
        ClippingArg::Mse => Clipping::Mse,
    };
    let conversion = convert(&model, &images, &eval_images, clipping).map_err(|e| e.to_string())?;
    print!("{}", conversion.table());
    write_bytes_atomic(&args.output, &conversion.quantized.blob)
        .map_err(|e| format!("cannot write {}: {e}", args.output.display()))?;
    if let Some(r) = &args.report {
        let mut report = conversion.report_json();
        report["rewrites"] = serde_json::json!(rewrites);
        let mut text = serde_json::to_string_pretty(&report).map_err(|e| format!("report: {e}"))?;
        text.push('\n');
        if let Err(e) = write_bytes_atomic(r, text.as_bytes()) {
            // No half-done conversion: the blob goes too if its report cannot be written.
            let _ = std::fs::remove_file(&args.output);
            return Err(format!("cannot write {}: {e}", r.display()));
        }
    }
    println!(
        "wrote {} ({} bytes, {} calibration images, clipping {:?})",
        args.output.display(),
        conversion.quantized.blob.len(),
        images.len(),
        clipping
    );
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("convert-weights: error: {e}");
            ExitCode::FAILURE
        }
    }
}
