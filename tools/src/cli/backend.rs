//! Which network computes the descriptors: the int8 engine (default, the embedded blob or
//! `--model`) or the f32 reference (`--float`).

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use autoscaler::conv::ConvKernel;
use autoscaler::{ExtractConfig, ImageView, InputKind, Model, PixelFormat, Plan};

use crate::identity::ModelIdentity;
use crate::matching::DescriptorMap;
use crate::model_file::{FloatModel, ModelConfig};
use crate::npy::AnyDescriptorMap;
use crate::reference::{Reference, ReferenceImage};

use super::embedded::{EMBEDDED_BLOB, EMBEDDED_FLOAT};
use super::input::InputImage;
use super::{CliError, ModelArgs};

/// Output tile edge of the int8 engine on the host when full-width bands do not fit
/// [`BAND_SCRATCH_BUDGET`]: larger than the engine's firmware default (32) because host memory
/// is plentiful and bigger tiles recompute fewer halos.
pub const DEFAULT_TILE: usize = 128;

/// Most scratch, in bytes over all threads, the default schedule may take: one full-width band
/// of `⌈H / threads⌉` rows per thread (untiled on one thread), which recomputes halos only where
/// two bands meet. Past it (x4 beyond about 1600×1200 on one thread) the default is
/// [`DEFAULT_TILE`] tiles.
pub const BAND_SCRATCH_BUDGET: usize = 1 << 30;

/// Dense descriptors of one picture, and its attention weights when asked for.
pub struct Extraction {
    /// `(H, W, C)` descriptors.
    pub descriptors: AnyDescriptorMap,
    /// `K` weights in [0, 1] per pixel, row-major (attention variants only).
    pub attention: Option<Vec<f32>>,
}

/// What [`Backend`]'s accessors report of an int8 model, read from the parse that validated
/// its blob, so that they need not parse it again.
#[derive(Debug, Clone, PartialEq)]
pub struct Int8Facts {
    /// The down-sample factors, in the model's order (the attention channels' order).
    pub scale_factors: Vec<f64>,
    /// Channels of one descriptor.
    pub descriptor_channels: usize,
    /// The real value of one int8 descriptor step (`Model::descriptor_scale`).
    pub descriptor_scale: f32,
    /// Whether the model has an attention net.
    pub has_attention: bool,
}

impl Int8Facts {
    fn of(model: &Model<'_>) -> Int8Facts {
        Int8Facts {
            scale_factors: model
                .scales()
                .iter()
                .map(|s| f64::from(s.num) / f64::from(s.den))
                .collect(),
            descriptor_channels: model.descriptor_channels(),
            descriptor_scale: model.descriptor_scale(),
            has_attention: model.softmax_table().is_some(),
        }
    }
}

/// A loaded model, ready to extract.
pub enum Backend {
    /// The int8 engine (the root crate).
    Int8 {
        /// Where the blob came from (file stem or embedded name).
        name: String,
        /// The validated blob (parsed again, cheaply, for each extraction).
        blob: Cow<'static, [u8]>,
        /// What the log and the maps need of the model, read when the blob was validated.
        facts: Int8Facts,
        /// Whether this is a random-init test model rather than the trained one.
        untrained: bool,
        /// Output tile edge in pixels; `None`: full-width bands, one per thread, where they fit
        /// [`BAND_SCRATCH_BUDGET`], else [`DEFAULT_TILE`].
        tile: Option<usize>,
    },
    /// The f32 reference.
    Float {
        /// Where the model came from (file stem or embedded name).
        name: String,
        /// The BN-folded float model.
        model: Box<FloatModel>,
        /// `sha256:` digest of the weights followed by the config ([`ModelIdentity`]).
        digest: String,
    },
}

fn float_from_files(weights: &Path, config: &Path) -> Result<Backend, CliError> {
    let model = FloatModel::load(weights, config).map_err(|e| CliError(e.to_string()))?;
    let name = weights
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let read =
        |path: &Path| std::fs::read(path).map_err(|e| CliError(format!("{}: {e}", path.display())));
    let digest = ModelIdentity::of_parts(&name, &[&read(weights)?, &read(config)?]).digest;
    Ok(Backend::Float {
        name,
        model: Box::new(model),
        digest,
    })
}

impl Backend {
    /// Loads the model the flags ask for.
    ///
    /// # Errors
    /// Unreadable or invalid model files, or no model at all (nothing embedded and no flag).
    pub fn from_args(args: &ModelArgs) -> Result<Backend, CliError> {
        if args.float {
            return match (&args.weights, &args.config) {
                (Some(weights), config) => {
                    let config = config
                        .clone()
                        .unwrap_or_else(|| PathBuf::from(weights).with_extension("json"));
                    float_from_files(weights, &config)
                }
                (None, Some(_)) => Err(CliError(
                    "--config needs --weights (the .safetensors file)".into(),
                )),
                (None, None) => {
                    let (name, bytes, config) = EMBEDDED_FLOAT.ok_or_else(|| {
                        CliError(
                            "this build embeds no float model: pass --weights M.safetensors \
                             (and --config M.json if it is not beside it)"
                                .into(),
                        )
                    })?;
                    let digest = ModelIdentity::of_parts(name, &[bytes, config.as_bytes()]).digest;
                    let config = ModelConfig::from_json(config)
                        .map_err(|e| CliError(format!("embedded float model: {e}")))?;
                    let model = FloatModel::from_bytes(config, bytes)
                        .map_err(|e| CliError(format!("embedded float model: {e}")))?;
                    Ok(Backend::Float {
                        name: name.to_string(),
                        model: Box::new(model),
                        digest,
                    })
                }
            };
        }
        let (name, blob, untrained) = match &args.model {
            Some(path) => {
                let bytes = std::fs::read(path)
                    .map_err(|e| CliError(format!("{}: {e}", path.display())))?;
                let name = path
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default();
                (name, Cow::Owned(bytes), false)
            }
            None => {
                let (name, bytes, shipped) = EMBEDDED_BLOB.ok_or_else(|| {
                    CliError(
                        "this build embeds no quantized model: pass --model M.asq (or --float)"
                            .into(),
                    )
                })?;
                (name.to_string(), Cow::Borrowed(bytes), !shipped)
            }
        };
        Self::from_blob(name, blob, untrained, args.tile)
    }

    /// The int8 engine on `blob` (validated here), named `name`, with output tiles of `tile`
    /// pixels (`None`: the default schedule).
    ///
    /// # Errors
    /// A blob the engine refuses, or a zero tile.
    pub fn from_blob(
        name: String,
        blob: Cow<'static, [u8]>,
        untrained: bool,
        tile: Option<usize>,
    ) -> Result<Backend, CliError> {
        if tile == Some(0) {
            return Err(CliError("--tile must be at least 1".into()));
        }
        let model = Model::parse(&blob).map_err(|e| CliError(format!("model {name}: {e}")))?;
        let facts = Int8Facts::of(&model);
        Ok(Backend::Int8 {
            name,
            blob,
            facts,
            untrained,
            tile,
        })
    }

    /// Which model this is: its name and the digest of its file(s), as every descriptor map
    /// it computes carries them ([`crate::identity`]).
    pub fn identity(&self) -> ModelIdentity {
        match self {
            Backend::Int8 { name, blob, .. } => ModelIdentity::of_parts(name, &[blob]),
            Backend::Float { name, digest, .. } => ModelIdentity {
                name: name.clone(),
                digest: digest.clone(),
            },
        }
    }

    /// Whether the model is a random-init test model (the shipped one was missing at build
    /// time), so its matches mean nothing.
    pub fn is_untrained(&self) -> bool {
        matches!(
            self,
            Backend::Int8 {
                untrained: true,
                ..
            }
        )
    }

    /// A one-line description for the log, e.g. `random-x4-c8 (f32 reference, x4, C=8)`.
    pub fn describe(&self) -> String {
        match self {
            Backend::Int8 {
                name, facts, tile, ..
            } => {
                let schedule = match tile {
                    Some(t) => format!("{t}×{t} tiles"),
                    None => "a full-width band per thread".to_string(),
                };
                format!(
                    "{name} (int8 engine, {} scales, C={}, {schedule})",
                    facts.scale_factors.len(),
                    facts.descriptor_channels
                )
            }
            Backend::Float { name, model, .. } => format!(
                "{name} (f32 reference, {}, C={})",
                model.config.variant.name(),
                model.config.channels
            ),
        }
    }

    /// Channels of one descriptor, and bytes of one channel (1 for int8, 4 for f32).
    pub fn descriptor_layout(&self) -> (usize, usize) {
        match self {
            Backend::Int8 { facts, .. } => (facts.descriptor_channels, 1),
            Backend::Float { model, .. } => (model.config.channels, 4),
        }
    }

    /// The model's down-sample factors, in its order (the attention channels' order).
    pub fn scale_factors(&self) -> Vec<f64> {
        match self {
            Backend::Int8 { facts, .. } => facts.scale_factors.clone(),
            Backend::Float { model, .. } => {
                model.config.scales.iter().map(|s| s.as_f64()).collect()
            }
        }
    }

    /// The real value of one int8 descriptor step (`Model::descriptor_scale`: 1/127 for a
    /// normalising model, else the fusion record's `s_D`); `None` for float descriptors.
    pub fn descriptor_scale(&self) -> Option<f32> {
        match self {
            Backend::Int8 { facts, .. } => Some(facts.descriptor_scale),
            Backend::Float { .. } => None,
        }
    }

    /// Whether the model has an attention net (so `--attention` can be written).
    pub fn has_attention(&self) -> bool {
        match self {
            Backend::Int8 { facts, .. } => facts.has_attention,
            Backend::Float { model, .. } => model.config.variant.has_attention(),
        }
    }

    /// Extracts dense descriptors (and attention weights if `want_attention`) with the int8
    /// engine on `threads` threads (the same bytes for any count); `on_tile` is called after
    /// each finished engine tile with the number of tiles (for a progress bar).
    ///
    /// # Errors
    /// If the model refuses the picture.
    pub fn extract(
        &self,
        image: &InputImage,
        want_attention: bool,
        threads: usize,
        on_tile: &(dyn Fn(u64, u64) + Sync),
    ) -> Result<Extraction, CliError> {
        let tile = match self {
            Backend::Int8 { tile, .. } => *tile,
            Backend::Float { .. } => None,
        };
        self.extract_with_tile(image, want_attention, threads, tile, on_tile)
    }

    /// Bytes [`Backend::extract`] holds at its peak for a `width × height` picture on
    /// `threads` threads, without attention: the model's input pixels, the prepared model, the
    /// scratch of every thread and the descriptors (the picture itself not included). For the
    /// f32 reference, which keeps whole feature maps, a rough 8 descriptor maps.
    ///
    /// # Errors
    /// If the model refuses the picture size.
    pub fn extract_bytes(
        &self,
        width: usize,
        height: usize,
        threads: usize,
    ) -> Result<u64, CliError> {
        let pixels = (width * height) as u64;
        match self {
            Backend::Int8 { blob, tile, .. } => {
                let model =
                    Model::parse(blob).map_err(|e| CliError(format!("int8 engine: {e}")))?;
                let input = if model.input() == InputKind::Gray {
                    1
                } else {
                    3
                };
                let (_, plan) = schedule(&model, (width, height), threads, *tile, false)?;
                let parts = threads.max(1).min(plan.tiles_y()) as u64;
                let kernel = kernel_from_env()?;
                Ok(pixels * input
                    + 8 * autoscaler::prepared_len(&model, kernel) as u64
                    + parts * plan.scratch_len() as u64
                    + pixels * model.descriptor_channels() as u64)
            }
            Backend::Float { model, .. } => Ok(pixels
                * (4 * model.config.input_channels as u64 + 8 * 4 * model.config.channels as u64)),
        }
    }

    /// [`Backend::extract`] with output tiles of `tile` pixels instead of the backend's own
    /// (`None`: the default schedule; unused by the f32 reference), so one loaded model can
    /// serve calls with different tiles.
    ///
    /// # Errors
    /// If the model refuses the picture, or a zero tile.
    pub fn extract_with_tile(
        &self,
        image: &InputImage,
        want_attention: bool,
        threads: usize,
        tile: Option<usize>,
        on_tile: &(dyn Fn(u64, u64) + Sync),
    ) -> Result<Extraction, CliError> {
        if tile == Some(0) {
            return Err(CliError("--tile must be at least 1".into()));
        }
        match self {
            Backend::Int8 { blob, .. } => {
                let model =
                    Model::parse(blob).map_err(|e| CliError(format!("int8 engine: {e}")))?;
                let gray = model.input() == InputKind::Gray;
                let (channels, format) = if gray {
                    (1, PixelFormat::Gray8)
                } else {
                    (3, PixelFormat::Rgb8)
                };
                let pixels = image.model_pixels(channels);
                let (width, height) = (image.width(), image.height());
                let view = ImageView::packed(&pixels, width, height, format)
                    .map_err(|e| CliError(format!("int8 engine: {e}")))?;
                let attention = want_attention && model.softmax_table().is_some();
                let kernel = kernel_from_env()?;
                let mut prepared_memory = vec![0i64; autoscaler::prepared_len(&model, kernel)];
                let prepared = autoscaler::Prepared::new(&model, kernel, &mut prepared_memory)
                    .map_err(|e| CliError(format!("int8 engine: {e}")))?;
                let (config, plan) = schedule(&model, (width, height), threads, tile, attention)?;
                let tiles = (plan.tiles_x() * plan.tiles_y()) as u64;
                let c = model.descriptor_channels();
                let k = model.scales().len();
                let output = Mutex::new((
                    vec![0i8; width * height * c],
                    attention.then(|| vec![0u16; width * height * k]),
                ));
                let done = AtomicU64::new(0);
                // Each thread computes one part of the tile rows with its own scratch (the
                // engine's ExtractConfig::part); tiles are independent, so the bytes are those
                // of one thread.
                let parts = threads.max(1).min(plan.tiles_y());
                let run_part = |index: usize| -> Result<(), CliError> {
                    let config = config.with_part(index, parts);
                    let mut scratch = vec![0i8; plan.scratch_len()];
                    let mut sink = |t: &autoscaler::DescriptorTile<'_>| -> Result<(), CliError> {
                        let mut guard = output
                            .lock()
                            .map_err(|_| CliError("int8 engine: a worker thread failed".into()))?;
                        let (descriptors, weights) = &mut *guard;
                        for row in 0..t.height {
                            let src = &t.descriptors[row * t.width * c..(row + 1) * t.width * c];
                            let at = ((t.y + row) * width + t.x) * c;
                            descriptors[at..at + t.width * c].copy_from_slice(src);
                            if let Some(weights) = weights.as_mut() {
                                for col in 0..t.width {
                                    for s in 0..k {
                                        let w = t.attention(col, row, s).ok_or_else(|| {
                                            CliError("int8 engine: tile without attention".into())
                                        })?;
                                        weights[((t.y + row) * width + t.x + col) * k + s] = w;
                                    }
                                }
                            }
                        }
                        drop(guard);
                        on_tile(done.fetch_add(1, Ordering::Relaxed) + 1, tiles);
                        Ok(())
                    };
                    autoscaler::extract_prepared(&prepared, &view, &config, &mut scratch, &mut sink)
                        .map_err(|e| match e {
                            autoscaler::ExtractError::Engine(e) => {
                                CliError(format!("int8 engine: {e}"))
                            }
                            autoscaler::ExtractError::Sink(e) => e,
                        })
                };
                std::thread::scope(|scope| {
                    let workers: Vec<_> = (1..parts)
                        .map(|index| scope.spawn(move || run_part(index)))
                        .collect();
                    let first = run_part(0);
                    workers
                        .into_iter()
                        .map(|w| {
                            w.join().unwrap_or_else(|_| {
                                Err(CliError("int8 engine: a worker thread panicked".into()))
                            })
                        })
                        .fold(first, Result::and)
                })?;
                let (descriptors, weights) = output
                    .into_inner()
                    .map_err(|_| CliError("int8 engine: a worker thread failed".into()))?;
                let descriptors = DescriptorMap::new(width, height, c, descriptors)
                    .map_err(|e| CliError(e.to_string()))?;
                Ok(Extraction {
                    descriptors: AnyDescriptorMap::Int8(descriptors),
                    attention: weights.map(|w| crate::viz::q15_to_unit(&w)),
                })
            }
            Backend::Float { model, .. } => {
                let channels = model.config.input_channels;
                let pixels = image.model_pixels(channels);
                let view = ReferenceImage {
                    width: image.width(),
                    height: image.height(),
                    channels,
                    pixels: &pixels,
                };
                on_tile(0, 1);
                let output = Reference::new(model)
                    .run(view)
                    .map_err(|e| CliError(format!("f32 reference: {e}")))?;
                let d = output.descriptors;
                let descriptors = DescriptorMap::new(d.width, d.height, d.channels, d.data)
                    .map_err(|e| CliError(e.to_string()))?;
                on_tile(1, 1);
                Ok(Extraction {
                    descriptors: AnyDescriptorMap::Float(descriptors),
                    attention: want_attention
                        .then_some(output.attention)
                        .flatten()
                        .map(|a| a.data),
                })
            }
        }
    }
}

/// The engine schedule for a `width × height` picture on `threads` threads: `tile`×`tile`
/// tiles, or by default one full-width band per thread unless the bands' scratch exceeds
/// [`BAND_SCRATCH_BUDGET`], then [`DEFAULT_TILE`] tiles. The plan is boxed: 6.5 KiB that
/// would otherwise be copied through the callers' frames (docs/RELIABILITY.md, "Bounded
/// stack").
fn schedule(
    model: &Model<'_>,
    (width, height): (usize, usize),
    threads: usize,
    tile: Option<usize>,
    attention: bool,
) -> Result<(ExtractConfig, Box<Plan>), CliError> {
    let plan_of = |config: &ExtractConfig| {
        Plan::new(model, width, height, config)
            .map(Box::new)
            .map_err(|e| CliError(format!("int8 engine: {e}")))
    };
    match tile {
        Some(t) => {
            let config = ExtractConfig::new(t, t).with_attention(attention);
            Ok((config, plan_of(&config)?))
        }
        None => {
            let rows = height.div_ceil(threads.max(1)).max(1);
            let bands = ExtractConfig::new(width.max(1), rows).with_attention(attention);
            let plan = plan_of(&bands)?;
            let total = plan.scratch_len().saturating_mul(plan.tiles_y());
            if total <= BAND_SCRATCH_BUDGET {
                Ok((bands, plan))
            } else {
                let config =
                    ExtractConfig::new(DEFAULT_TILE, DEFAULT_TILE).with_attention(attention);
                Ok((config, plan_of(&config)?))
            }
        }
    }
}

/// The number of threads the machine runs at once (1 if unknown).
pub fn all_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The conv kernel the int8 engine runs: `AUTOSCALER_KERNEL` (`block8`, `pairs`; `vnni512`,
/// `avxvnni`, `avx2` on x86-64; `neon`, `sdot` on AArch64)
/// when set, for comparing kernels and testing each one, else [`ConvKernel::detect`]'s choice.
/// Every kernel gives the same bytes.
///
/// # Errors
/// If the variable names a kernel this CPU does not run.
pub fn kernel_from_env() -> Result<ConvKernel, CliError> {
    match std::env::var("AUTOSCALER_KERNEL") {
        Ok(name) if !name.is_empty() => ConvKernel::by_name(&name).ok_or_else(|| {
            let names: Vec<&str> = ConvKernel::available().iter().map(|k| k.name()).collect();
            CliError(format!(
                "AUTOSCALER_KERNEL={name}: not a kernel this CPU runs (it runs {})",
                names.join(", ")
            ))
        }),
        _ => Ok(ConvKernel::detect()),
    }
}
