//! `autoscaler info`: what a quantized model costs — parameters, flash bytes, MACs per output
//! pixel and scratch — from the blob itself, through the engine's own planner.

use std::path::PathBuf;

use autoscaler::{ExtractConfig, InputNorm, Model, NormRounding, Plan, Variant};
use clap::Args;
use serde::Serialize;

use super::embedded::EMBEDDED_BLOB;
use super::CliError;

/// The picture size the cost figures are given for.
pub const INFO_WIDTH: usize = 320;
/// See [`INFO_WIDTH`].
pub const INFO_HEIGHT: usize = 240;

/// Flags of `autoscaler info`.
#[derive(Debug, Clone, Args)]
pub struct InfoArgs {
    /// Quantized model blob (.asq) [default: the embedded model].
    #[arg(long, value_name = "BLOB")]
    pub model: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// The figures `info` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelInfo {
    /// Model name (file stem, or the embedded model's name).
    pub name: String,
    /// Blob format version (1: layout from block counts, 2: op table).
    pub format_version: u16,
    /// `single`, `concat` or `attention`.
    pub variant: &'static str,
    /// Scale factors of the pyramid.
    pub scales: Vec<f64>,
    /// Ops of the graph.
    pub ops: usize,
    /// Conv layers.
    pub layers: usize,
    /// Weights plus biases.
    pub params: u64,
    /// Bytes of the blob, which is what goes to flash.
    pub flash_bytes: usize,
    /// Descriptor channels.
    pub descriptor_channels: usize,
    /// Whether descriptors are L2-normalised (NUMERICS.md §12).
    pub normalized: bool,
    /// How the L2 normalisation rounds (NUMERICS.md §12): `nearest` or `norm-exact` (the norm
    /// correction); `nearest` when descriptors are not normalised.
    pub norm_rounding: &'static str,
    /// The input normalisation (NUMERICS.md §13): `none` or `image`.
    pub input_norm: &'static str,
    /// Multiply-accumulates per output pixel, untiled, at 320×240.
    pub macs_per_pixel: f64,
    /// Scratch bytes at 320×240 with 16×16 tiles.
    pub scratch_16: usize,
    /// Scratch bytes at 320×240 with 32×32 tiles.
    pub scratch_32: usize,
    /// MACs of a 16×16-tiled run relative to an untiled one (halo recomputation).
    pub recompute_16: f64,
    /// MACs of a 32×32-tiled run relative to an untiled one.
    pub recompute_32: f64,
}

impl ModelInfo {
    /// The figures of `model`.
    ///
    /// # Errors
    /// A planning error (never for a blob that parsed: 320×240 is a valid size).
    pub fn of(name: &str, model: &Model<'_>) -> Result<Self, CliError> {
        let plan = |tile: Option<usize>| {
            let config = tile.map_or(ExtractConfig::untiled(), |t| ExtractConfig::new(t, t));
            Plan::new(model, INFO_WIDTH, INFO_HEIGHT, &config)
                .map_err(|e| CliError(format!("model {name}: {e}")))
        };
        let (untiled, t16, t32) = (plan(None)?, plan(Some(16))?, plan(Some(32))?);
        let params = model
            .layer_records()
            .iter()
            .map(|r| (r.weights_len() + usize::from(r.out_channels)) as u64)
            .sum();
        Ok(ModelInfo {
            name: name.to_string(),
            format_version: model.header().version,
            variant: match model.variant() {
                Variant::Single => "single",
                Variant::Concat => "concat",
                Variant::Attention => "attention",
            },
            scales: model
                .scales()
                .iter()
                .map(|s| f64::from(s.num) / f64::from(s.den))
                .collect(),
            ops: model.graph().ops().len(),
            layers: model.layer_count(),
            params,
            flash_bytes: model.bytes().len(),
            descriptor_channels: model.descriptor_channels(),
            normalized: model.normalize(),
            norm_rounding: match model.norm_rounding() {
                NormRounding::Nearest => "nearest",
                NormRounding::NormExact => "norm-exact",
            },
            input_norm: match model.input_norm() {
                InputNorm::None => "none",
                InputNorm::Image => "image",
            },
            macs_per_pixel: untiled.macs().untiled as f64 / (INFO_WIDTH * INFO_HEIGHT) as f64,
            scratch_16: t16.scratch_len(),
            scratch_32: t32.scratch_len(),
            recompute_16: t16.macs().overhead(),
            recompute_32: t32.macs().overhead(),
        })
    }

    /// The human-readable table.
    pub fn table(&self) -> String {
        let scales: Vec<String> = self.scales.iter().map(|s| format!("{s}")).collect();
        [
            format!("model                 {}", self.name),
            format!(
                "format                version {}, {}, scales [{}], {} ops, {} conv layers",
                self.format_version,
                self.variant,
                scales.join(", "),
                self.ops,
                self.layers
            ),
            format!(
                "input                 {}",
                if self.input_norm == "image" {
                    "each channel normalised by the picture's mean and spread (NUMERICS.md §13)"
                } else {
                    "as given"
                }
            ),
            format!("params                {}", self.params),
            format!("flash (blob) bytes    {}", self.flash_bytes),
            format!(
                "descriptors           {} channels{}",
                self.descriptor_channels,
                match (self.normalized, self.norm_rounding) {
                    (false, _) => "",
                    (true, "norm-exact") => ", L2-normalised, norm correction (NUMERICS.md §12)",
                    (true, _) => ", L2-normalised",
                }
            ),
            format!(
                "MACs per pixel        {:.0} (untiled, {INFO_WIDTH}×{INFO_HEIGHT})",
                self.macs_per_pixel
            ),
            format!(
                "scratch, 16×16 tiles  {} bytes (MACs ×{:.2})",
                self.scratch_16, self.recompute_16
            ),
            format!(
                "scratch, 32×32 tiles  {} bytes (MACs ×{:.2})",
                self.scratch_32, self.recompute_32
            ),
        ]
        .join("\n")
    }
}

/// Runs `autoscaler info`.
///
/// # Errors
/// An unreadable or invalid blob, or none at all.
pub fn run_info(args: &InfoArgs) -> Result<(), CliError> {
    let (name, bytes) = match &args.model {
        Some(path) => {
            let bytes =
                std::fs::read(path).map_err(|e| CliError(format!("{}: {e}", path.display())))?;
            let name = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            (name, bytes)
        }
        None => {
            let (name, bytes, _) = EMBEDDED_BLOB.ok_or_else(|| {
                CliError("this build embeds no quantized model: pass --model M.asq".into())
            })?;
            (name.to_string(), bytes.to_vec())
        }
    };
    let model = Model::parse(&bytes).map_err(|e| CliError(format!("model {name}: {e}")))?;
    let info = ModelInfo::of(&name, &model)?;
    if args.json {
        let text = serde_json::to_string_pretty(&info)
            .map_err(|e| CliError(format!("cannot format JSON: {e}")))?;
        println!("{text}");
    } else {
        println!("{}", info.table());
    }
    Ok(())
}
