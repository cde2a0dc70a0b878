//! Calibration of the int8 activation parameters (docs/NUMERICS.md §8) on images, with the f32
//! reference, and the image loading it needs (png/jpeg; RGB → luma for gray models, §1).
//!
//! Every op of the network with its own `(s, z)` — conv, concat, add — is calibrated; relu and
//! upsample outputs keep their input's parameters (NUMERICS.md §11). Two passes over the
//! calibration images:
//! 1. the observed range `[min, max]` of every calibrated op's output, pooled over all images
//!    and all pyramid levels (an op shares one `(s, z)` across scales), and `max|D|` of the
//!    descriptors (before the §12 normalisation);
//! 2. for each of [`SHRINK_FACTORS`] (the range scaled towards 0), the exact quantization noise
//!    `Σ (v − dequant(quant(v)))²` of the op's own f32 output under the parameters of that
//!    range. [`Clipping::MinMax`] keeps the full range (factor 1); [`Clipping::Mse`] keeps the
//!    factor with the least noise. The report gives the SQNR of both.

use std::fmt;
use std::path::{Path, PathBuf};

use crate::model_file::{FloatOpKind, Network, Src};
use crate::quantize::{sqnr_db, QuantParams};
use crate::reference::{LayerObserver, Reference, ReferenceError, ReferenceImage, Tensor};

/// The range factors tried by [`Clipping::Mse`]: the calibrated range `[lo, hi]` becomes
/// `[f·lo, f·hi]`. Factor 1 is plain min/max.
pub const SHRINK_FACTORS: [f64; 12] = [
    1.0, 0.95, 0.9, 0.85, 0.8, 0.75, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2,
];

/// How activation ranges are chosen from the calibration statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clipping {
    /// The observed `[min, max]`.
    MinMax,
    /// The range among [`SHRINK_FACTORS`] with the least quantization noise (MSE).
    Mse,
}

/// An image as the model sees it: u8 HWC with the model's input channels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelInput {
    /// Where it came from.
    pub path: PathBuf,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// 1 or 3.
    pub channels: usize,
    /// `width·height·channels` bytes.
    pub pixels: Vec<u8>,
}

impl ModelInput {
    /// A borrowed view for [`Reference::run`].
    pub fn view(&self) -> ReferenceImage<'_> {
        ReferenceImage {
            width: self.width,
            height: self.height,
            channels: self.channels,
            pixels: &self.pixels,
        }
    }
}

/// Loads a png/jpeg image (format sniffed from the content) for a model with `channels` input
/// channels: RGB models get R, G, B (a gray file is replicated, alpha is dropped); gray models
/// get the luma of NUMERICS.md §1 of the RGB pixels (a gray file is used as is).
///
/// # Errors
/// [`CalibrateError::Image`] naming the file when it cannot be opened or decoded or is empty.
pub fn load_model_input(path: &Path, channels: usize) -> Result<ModelInput, CalibrateError> {
    let err = |reason: String| CalibrateError::Image {
        path: path.to_path_buf(),
        reason,
    };
    let img = image::ImageReader::open(path)
        .map_err(|e| err(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| err(e.to_string()))?
        .decode()
        .map_err(|e| err(e.to_string()))?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    if width == 0 || height == 0 {
        return Err(err("the image is empty".into()));
    }
    let pixels = if channels == 3 {
        img.to_rgb8().into_raw()
    } else if img.color().has_color() {
        img.to_rgb8()
            .pixels()
            .map(|p| autoscaler::numerics::luma(p[0], p[1], p[2]))
            .collect()
    } else {
        img.to_luma8().into_raw()
    };
    Ok(ModelInput {
        path: path.to_path_buf(),
        width,
        height,
        channels,
        pixels,
    })
}

/// Whether a file name has an image extension we read (png, jpg, jpeg; any case).
fn is_image_name(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

/// Expands calibration arguments: a directory contributes its png/jpeg files (sorted by name,
/// not recursive), a file is taken as is; the order of the arguments is kept.
///
/// # Errors
/// [`CalibrateError::NotFound`] for an argument that does not exist or a directory that cannot
/// be listed; [`CalibrateError::Empty`] if no image results.
pub fn collect_image_paths(args: &[PathBuf]) -> Result<Vec<PathBuf>, CalibrateError> {
    let mut out = Vec::new();
    for arg in args {
        if arg.is_dir() {
            let entries = std::fs::read_dir(arg).map_err(|e| CalibrateError::NotFound {
                path: arg.clone(),
                reason: e.to_string(),
            })?;
            let mut files: Vec<PathBuf> = entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file() && is_image_name(p))
                .collect();
            files.sort();
            out.extend(files);
        } else if arg.exists() {
            out.push(arg.clone());
        } else {
            return Err(CalibrateError::NotFound {
                path: arg.clone(),
                reason: "no such file or directory".into(),
            });
        }
    }
    if out.is_empty() {
        return Err(CalibrateError::Empty);
    }
    Ok(out)
}

/// Loads every image of [`collect_image_paths`]`(args)`.
///
/// # Errors
/// As [`collect_image_paths`] and [`load_model_input`].
pub fn load_images(args: &[PathBuf], channels: usize) -> Result<Vec<ModelInput>, CalibrateError> {
    collect_image_paths(args)?
        .iter()
        .map(|p| load_model_input(p, channels))
        .collect()
}

/// Calibration result of one calibrated op (conv, concat, add).
#[derive(Debug, Clone, PartialEq)]
pub struct LayerCalibration {
    /// The op (index into [`Network::ops`]).
    pub op: usize,
    /// Smallest observed output value (all images, all levels).
    pub observed_min: f32,
    /// Largest observed output value.
    pub observed_max: f32,
    /// The range the parameters were made from (after clipping).
    pub range: (f64, f64),
    /// The chosen `(s, z)`.
    pub params: QuantParams,
    /// SQNR (dB) of the output under `params`.
    pub sqnr_db: f64,
    /// SQNR (dB) under plain min/max parameters.
    pub minmax_sqnr_db: f64,
    /// Number of values observed.
    pub elements: u64,
}

/// Calibration result of the descriptors (symmetric, NUMERICS.md §7).
#[derive(Debug, Clone, PartialEq)]
pub struct DescriptorCalibration {
    /// Largest observed `|D|`.
    pub observed_absmax: f32,
    /// The `max|D|` the scale was made from (after clipping).
    pub absmax: f64,
    /// `(s_D, 0)`.
    pub params: QuantParams,
    /// SQNR (dB) of the descriptors under `params`.
    pub sqnr_db: f64,
    /// SQNR (dB) under plain max|D| parameters.
    pub minmax_sqnr_db: f64,
}

/// Activation parameters of every op and of the descriptors.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Per calibrated op, in op order (for a version-1 model: the convs, in blob order).
    pub layers: Vec<LayerCalibration>,
    /// The output `(s, z)` of every op (relu and upsample: their input's), in op order.
    pub op_params: Vec<QuantParams>,
    /// Descriptors.
    pub descriptor: DescriptorCalibration,
    /// The clipping rule used.
    pub clipping: Clipping,
    /// Number of calibration images.
    pub images: usize,
}

/// Pass 1: observed ranges.
struct RangeObserver {
    min: Vec<f32>,
    max: Vec<f32>,
    count: Vec<u64>,
    desc_absmax: f32,
}

impl LayerObserver for RangeObserver {
    fn op_output(&mut self, layer: usize, _level: usize, output: &Tensor) {
        let (lo, hi) = output
            .data
            .iter()
            .fold((self.min[layer], self.max[layer]), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        self.min[layer] = lo;
        self.max[layer] = hi;
        self.count[layer] += output.data.len() as u64;
    }

    fn descriptors(&mut self, d: &Tensor) {
        self.desc_absmax = d.data.iter().fold(self.desc_absmax, |m, v| m.max(v.abs()));
    }
}

/// Quantization noise of a set of candidate parameters over a stream of tensors.
struct NoiseStats {
    candidates: Vec<QuantParams>,
    /// Lower clamp of each candidate (z after ReLU, −128 otherwise).
    lower: Vec<i8>,
    noise: Vec<f64>,
    signal: f64,
}

impl NoiseStats {
    fn new(candidates: Vec<QuantParams>, relu: bool) -> Self {
        let lower = candidates
            .iter()
            .map(|p| if relu { p.zero } else { -128 })
            .collect();
        let n = candidates.len();
        NoiseStats {
            candidates,
            lower,
            noise: vec![0.0; n],
            signal: 0.0,
        }
    }

    fn add(&mut self, values: &[f32]) {
        self.signal += values
            .iter()
            .map(|&v| f64::from(v) * f64::from(v))
            .sum::<f64>();
        for ((p, &lower), noise) in self.candidates.iter().zip(&self.lower).zip(&mut self.noise) {
            let (s, z) = (p.scale, f32::from(p.zero));
            let (lo, hi) = (f32::from(lower), 127.0f32);
            let mut sum = 0f64;
            for &v in values {
                // quantize → dequantize (QuantParams::quantize, in f32 for speed).
                let q = ((v / s).round() + z).clamp(lo, hi);
                let e = v - (q - z) * s;
                sum += f64::from(e * e);
            }
            *noise += sum;
        }
    }

    /// Index of the least-noise candidate (the first on ties).
    fn best(&self) -> usize {
        let mut best = 0;
        for (i, &n) in self.noise.iter().enumerate() {
            if n < self.noise[best] {
                best = i;
            }
        }
        best
    }
}

/// Pass 2: noise of every candidate.
struct NoiseObserver {
    layers: Vec<Option<NoiseStats>>,
    descriptor: NoiseStats,
}

impl LayerObserver for NoiseObserver {
    fn op_output(&mut self, op: usize, _level: usize, output: &Tensor) {
        if let Some(st) = self.layers[op].as_mut() {
            st.add(&output.data);
        }
    }

    fn descriptors(&mut self, d: &Tensor) {
        self.descriptor.add(&d.data);
    }
}

/// Calibrates every layer's `(s, z)` and the descriptor scale on `images` (NUMERICS.md §8).
///
/// # Errors
/// [`CalibrateError::Empty`] for no images; [`CalibrateError::Reference`] if an image does not
/// fit the model (channel count).
pub fn calibrate(
    reference: &Reference<'_>,
    images: &[ModelInput],
    clipping: Clipping,
) -> Result<Calibration, CalibrateError> {
    if images.is_empty() {
        return Err(CalibrateError::Empty);
    }
    let net = &reference.model().net;
    let n = net.ops.len();
    let mut ranges = RangeObserver {
        min: vec![f32::INFINITY; n],
        max: vec![f32::NEG_INFINITY; n],
        count: vec![0; n],
        desc_absmax: 0.0,
    };
    let run = |img: &ModelInput, obs: &mut dyn LayerObserver| {
        reference
            .run_observed(img.view(), obs)
            .map(|_| ())
            .map_err(|e| CalibrateError::Reference {
                path: img.path.clone(),
                error: e,
            })
    };
    for img in images {
        run(img, &mut ranges)?;
    }

    let factors: &[f64] = match clipping {
        Clipping::MinMax => &SHRINK_FACTORS[..1],
        Clipping::Mse => &SHRINK_FACTORS,
    };
    let mut noise = NoiseObserver {
        layers: net
            .ops
            .iter()
            .enumerate()
            .map(|(l, op)| {
                op.is_calibrated().then(|| {
                    let (lo, hi) = (f64::from(ranges.min[l]), f64::from(ranges.max[l]));
                    let c = factors
                        .iter()
                        .map(|f| QuantParams::asymmetric(f * lo, f * hi))
                        .collect();
                    NoiseStats::new(c, op.relu_output())
                })
            })
            .collect(),
        descriptor: NoiseStats::new(
            factors
                .iter()
                .map(|f| QuantParams::symmetric(f * f64::from(ranges.desc_absmax)))
                .collect(),
            false,
        ),
    };
    for img in images {
        run(img, &mut noise)?;
    }

    let layers: Vec<LayerCalibration> = (0..n)
        .filter_map(|l| {
            let st = noise.layers[l].as_ref()?;
            let b = st.best();
            let (lo, hi) = (f64::from(ranges.min[l]), f64::from(ranges.max[l]));
            Some(LayerCalibration {
                op: l,
                observed_min: ranges.min[l],
                observed_max: ranges.max[l],
                range: (factors[b] * lo, factors[b] * hi),
                params: st.candidates[b],
                sqnr_db: sqnr_db(st.signal, st.noise[b]),
                minmax_sqnr_db: sqnr_db(st.signal, st.noise[0]),
                elements: ranges.count[l],
            })
        })
        .collect();
    let op_params = resolve_op_params(net, &layers);
    let d = &noise.descriptor;
    let b = d.best();
    Ok(Calibration {
        layers,
        op_params,
        descriptor: DescriptorCalibration {
            observed_absmax: ranges.desc_absmax,
            absmax: factors[b] * f64::from(ranges.desc_absmax),
            params: d.candidates[b],
            sqnr_db: sqnr_db(d.signal, d.noise[b]),
            minmax_sqnr_db: sqnr_db(d.signal, d.noise[0]),
        },
        clipping,
        images: images.len(),
    })
}

/// The output `(s, z)` of every op: a calibrated op's own, a relu's or upsample's that of its
/// input (NUMERICS.md §11), where the attention net's input F_1 has the feature op's and the
/// feature net's input the fixed §1 parameters. `layers` must hold one entry per calibrated op
/// (ops without one get the input parameters of §1, which [`crate::quantize`] never meets:
/// it checks the calibration against the network first).
pub fn resolve_op_params(net: &Network, layers: &[LayerCalibration]) -> Vec<QuantParams> {
    let mut out: Vec<QuantParams> = Vec::with_capacity(net.ops.len());
    for (i, op) in net.ops.iter().enumerate() {
        let p = match op.kind {
            FloatOpKind::Relu | FloatOpKind::Upsample { .. } => match op.inputs[0] {
                Src::Op(j) => out[j],
                Src::Input if op.net == crate::model_file::SubNet::Attention => out[net.features],
                Src::Input => QuantParams::INPUT,
            },
            _ => layers
                .iter()
                .find(|l| l.op == i)
                .map_or(QuantParams::INPUT, |l| l.params),
        };
        out.push(p);
    }
    out
}

/// Why calibration (or loading its images) failed. `Display` is one line naming the problem.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CalibrateError {
    /// No calibration image was given or found.
    Empty,
    /// A calibration argument does not exist or cannot be listed.
    NotFound {
        /// The argument.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// An image cannot be read or decoded.
    Image {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The reference refused an image.
    Reference {
        /// The file.
        path: PathBuf,
        /// Why.
        error: ReferenceError,
    },
}

impl fmt::Display for CalibrateError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Empty => write!(f, "the calibration set is empty (no png/jpeg images found)"),
            Self::NotFound { path, reason } => write!(f, "{}: {reason}", path.display()),
            Self::Image { path, reason } => {
                write!(f, "cannot read image {}: {reason}", path.display())
            }
            Self::Reference { path, error } => write!(f, "image {}: {error}", path.display()),
        }
    }
}

impl std::error::Error for CalibrateError {}
