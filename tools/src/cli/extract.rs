//! `autoscaler extract`: the dense descriptor map of one picture, and its scale attention.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use image::RgbImage;

use crate::identity::{sidecar_path, write_identified};
use crate::viz;

use super::backend::{Backend, Extraction};
use super::input::load_image;
use super::{check_output, warn_if_untrained, CliError, ModelArgs, Reporter};

/// `autoscaler extract`.
#[derive(Debug, Args)]
pub struct ExtractArgs {
    /// Input picture (8-bit PNG or JPEG, gray or colour).
    pub image: PathBuf,
    /// Output descriptor map (.npy).
    #[arg(short, long, value_name = "OUT.npy")]
    pub output: PathBuf,
    /// Also write the scale-attention map as a picture (one colour per scale, paper Fig. 4).
    #[arg(long, value_name = "OUT.png")]
    pub attention: Option<PathBuf>,
    /// Engine threads, each computing a part of the tile rows [default: all cores]; the
    /// output is the same for any count.
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Model selection.
    #[command(flatten)]
    pub model: ModelArgs,
}

fn attention_png(
    backend: &Backend,
    extraction: &Extraction,
    width: usize,
    height: usize,
) -> Result<RgbImage, CliError> {
    let weights = extraction
        .attention
        .as_ref()
        .ok_or_else(|| CliError("the model produced no attention weights".into()))?;
    let colours = viz::scale_colours(&backend.scale_factors());
    Ok(viz::attention_picture(
        width as u32,
        height as u32,
        weights,
        &colours,
    ))
}

pub(crate) fn run_extract(args: &ExtractArgs, reporter: &Reporter) -> Result<(), CliError> {
    check_output(&args.output, &["npy"], "the descriptor output")?;
    if let Some(path) = &args.attention {
        check_output(path, &["png"], "the attention picture")?;
    }
    if args.threads == Some(0) {
        return Err(CliError("--threads must be at least 1".into()));
    }
    let backend = Backend::from_args(&args.model)?;
    if args.attention.is_some() && !backend.has_attention() {
        return Err(CliError(format!(
            "--attention needs a model with scale attention (x2, x4); {} has none",
            backend.describe()
        )));
    }
    let image = load_image(&args.image)?;
    warn_if_untrained(&backend, reporter);
    let started = Instant::now();
    let bar = reporter.bar(1, "extract");
    let threads = args.threads.unwrap_or_else(super::backend::all_cores);
    let extraction =
        backend.extract(&image, args.attention.is_some(), threads, &|done, total| {
            bar.set_length(total);
            bar.set_position(done);
        })?;
    bar.finish_and_clear();
    // Encode the picture before writing anything, so a failure leaves no output at all.
    let picture = match &args.attention {
        Some(_) => Some(attention_png(
            &backend,
            &extraction,
            image.width(),
            image.height(),
        )?),
        None => None,
    };
    // The .npy, then its sidecar with the model's name and digest (FORMAT.md §3.1).
    write_identified(
        &args.output,
        &extraction.descriptors,
        &backend.identity(),
        backend.descriptor_scale(),
    )
    .map_err(CliError)?;
    if let (Some(path), Some(picture)) = (&args.attention, &picture) {
        viz::write_png(path, picture).map_err(|e| CliError(e.to_string()))?;
    }
    let (w, h, c) = extraction.descriptors.shape();
    let scale = backend
        .descriptor_scale()
        .map(|s| format!(" (real value = {s:e} · q)"))
        .unwrap_or_default();
    reporter.note(&format!(
        "{}: ({h}, {w}, {c}) {} descriptors{scale} from {} in {:.2} s; model identity in {}",
        args.output.display(),
        extraction.descriptors.dtype_name(),
        backend.describe(),
        started.elapsed().as_secs_f64(),
        sidecar_path(&args.output).display()
    ));
    Ok(())
}
