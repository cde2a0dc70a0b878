//! How close the int8 engine (`autoscaler::extract_into`) comes to the f32 reference: mean
//! per-pixel cosine of the descriptors, and the mean absolute difference of the attention
//! weights.
//!
//! Cosine of one pixel: `⟨q, r⟩ / (|q|·|r|)` between the int8 descriptor `q` (its scale `s_D`
//! cancels) and the f32 reference descriptor `r`; 1 when both are zero vectors, 0 when exactly
//! one is. The mean is over every pixel of every image (pooled).

use std::fmt;
use std::path::PathBuf;

use autoscaler::{extract_into, scratch_len, ExtractConfig, ImageView, Model, PixelFormat};

use crate::calibrate::ModelInput;
use crate::reference::{Reference, ReferenceError};

/// Agreement of the int8 engine with the f32 reference on one image.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageFidelity {
    /// The image.
    pub path: PathBuf,
    /// Mean per-pixel descriptor cosine.
    pub mean_cosine: f64,
    /// Smallest per-pixel cosine.
    pub min_cosine: f64,
    /// Mean |a_int8 − a_f32| over pixels and scales (attention models only).
    pub attention_mae: Option<f64>,
}

/// Agreement over a set of images.
#[derive(Debug, Clone, PartialEq)]
pub struct Fidelity {
    /// Per image, in input order.
    pub images: Vec<ImageFidelity>,
    /// Mean per-pixel cosine over all pixels of all images.
    pub mean_cosine: f64,
    /// Mean |a_int8 − a_f32| over all pixels and scales (attention models only).
    pub attention_mae: Option<f64>,
}

/// Why the comparison failed.
#[derive(Debug, Clone, PartialEq)]
pub enum FidelityError {
    /// The blob does not parse.
    Model(autoscaler::FormatError),
    /// The engine refused an image.
    Engine {
        /// The image.
        path: PathBuf,
        /// The engine's error, as text.
        error: String,
    },
    /// The reference refused an image.
    Reference {
        /// The image.
        path: PathBuf,
        /// Why.
        error: ReferenceError,
    },
}

impl fmt::Display for FidelityError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Model(e) => write!(f, "quantized model: {e}"),
            Self::Engine { path, error } => {
                write!(f, "int8 engine on {}: {error}", path.display())
            }
            Self::Reference { path, error } => {
                write!(f, "f32 reference on {}: {error}", path.display())
            }
        }
    }
}

impl std::error::Error for FidelityError {}

/// Cosine of one pixel's int8 and f32 descriptors, as the module documentation defines it.
pub fn pixel_cosine(q: &[i8], r: &[f32]) -> f64 {
    let (mut dot, mut nq, mut nr) = (0f64, 0f64, 0f64);
    for (&a, &b) in q.iter().zip(r) {
        let (a, b) = (f64::from(a), f64::from(b));
        dot += a * b;
        nq += a * a;
        nr += b * b;
    }
    match (nq > 0.0, nr > 0.0) {
        (true, true) => dot / (nq.sqrt() * nr.sqrt()),
        (false, false) => 1.0,
        _ => 0.0,
    }
}

/// Runs the int8 engine (64×64 tiles; the output is bit-identical for every tiling, NUMERICS.md §9)
/// and the f32 reference on every image and compares them.
///
/// # Errors
/// [`FidelityError`] if the blob does not parse or either side refuses an image.
pub fn int8_vs_reference(
    blob: &[u8],
    reference: &Reference<'_>,
    images: &[ModelInput],
) -> Result<Fidelity, FidelityError> {
    let model = Model::parse(blob).map_err(FidelityError::Model)?;
    let c = model.descriptor_channels();
    let k = model.scales().len();
    // 64×64 tiles: little halo recomputation (×1.26 MACs for x4) with a few MB of scratch.
    let config = ExtractConfig::new(64, 64);
    let mut per_image = Vec::with_capacity(images.len());
    let (mut cos_sum, mut pixels) = (0f64, 0u64);
    let (mut att_sum, mut att_n) = (0f64, 0u64);
    for img in images {
        let engine_err = |e: autoscaler::Error| FidelityError::Engine {
            path: img.path.clone(),
            error: e.to_string(),
        };
        let format = if img.channels == 1 {
            PixelFormat::Gray8
        } else {
            PixelFormat::Rgb8
        };
        let view =
            ImageView::packed(&img.pixels, img.width, img.height, format).map_err(engine_err)?;
        let n = img.width * img.height;
        let mut scratch =
            vec![0i8; scratch_len(&model, img.width, img.height, &config).map_err(engine_err)?];
        let mut desc = vec![0i8; n * c];
        let want_attention = reference.model().config.variant.has_attention();
        let mut att = vec![0u16; if want_attention { n * k } else { 0 }];
        extract_into(
            &model,
            &view,
            &config,
            &mut scratch,
            &mut desc,
            want_attention.then_some(&mut att[..]),
        )
        .map_err(engine_err)?;
        let out = reference
            .run(img.view())
            .map_err(|e| FidelityError::Reference {
                path: img.path.clone(),
                error: e,
            })?;
        let (mut sum, mut min) = (0f64, f64::INFINITY);
        for (q, r) in desc
            .chunks_exact(c)
            .zip(out.descriptors.data.chunks_exact(c))
        {
            let cs = pixel_cosine(q, r);
            sum += cs;
            min = min.min(cs);
        }
        cos_sum += sum;
        pixels += n as u64;
        let attention_mae = out.attention.as_ref().map(|a| {
            let e: f64 = att
                .iter()
                .zip(&a.data)
                .map(|(&q, &f)| (f64::from(q) / 32768.0 - f64::from(f)).abs())
                .sum();
            att_sum += e;
            att_n += a.data.len() as u64;
            e / a.data.len() as f64
        });
        per_image.push(ImageFidelity {
            path: img.path.clone(),
            mean_cosine: sum / n as f64,
            min_cosine: min,
            attention_mae,
        });
    }
    Ok(Fidelity {
        images: per_image,
        mean_cosine: if pixels > 0 {
            cos_sum / pixels as f64
        } else {
            f64::NAN
        },
        attention_mae: (att_n > 0).then(|| att_sum / att_n as f64),
    })
}

#[cfg(test)]
mod tests {
    use super::pixel_cosine as cosine;

    #[test]
    fn cosine_edge_cases() {
        assert!((cosine(&[1, 2], &[2.0, 4.0]) - 1.0).abs() < 1e-12);
        assert!((cosine(&[1, 0], &[0.0, 3.0])).abs() < 1e-12);
        assert_eq!(cosine(&[0, 0], &[0.0, 0.0]), 1.0);
        assert_eq!(cosine(&[0, 0], &[1.0, 0.0]), 0.0);
    }
}
