//! Dense descriptor maps, their element types, and per-pixel L2 normalisation (cosine
//! similarity, NUMERICS.md §12).

use thiserror::Error;

/// An element type of dense descriptors and the type of its inner products.
pub trait DescriptorElement: Copy + Send + Sync + 'static {
    /// The score type: `i32` for `i8` descriptors, `f32` for `f32` ones.
    type Score: Copy + PartialOrd + Send + Sync + std::fmt::Debug;

    /// The inner product of two descriptors of equal length.
    fn dot(a: &[Self], b: &[Self]) -> Self::Score;

    /// The score as `f64` (exact for `i32` and `f32`).
    fn score_to_f64(score: Self::Score) -> f64;

    /// The values as `i8` when this is `i8` (the whole-image search's AVX2 kernel), else `None`.
    fn as_i8(values: &[Self]) -> Option<&[i8]> {
        let _ = values;
        None
    }

    /// An `i32` inner product of `i8` descriptors as this type's score (used only when
    /// [`DescriptorElement::as_i8`] is `Some`).
    fn score_from_i32(score: i32) -> Self::Score;

    /// Normalises one descriptor in place to unit L2 norm (NUMERICS.md §12): `d / max(‖d‖, 1e-12)`
    /// for `f32`; for `i8` the fixed-point rule `round(127 · q / ‖q‖)` (half away from zero,
    /// computed exactly in integers, the engine's normalisation op), so a score is `≈ 127²·cos`.
    /// A zero descriptor stays zero.
    fn normalize(descriptor: &mut [Self]);

    /// The sum of `parts` (descriptors of `out.len()` values), normalised as
    /// [`DescriptorElement::normalize`] does: one descriptor for the region the parts cover
    /// (the coarse levels of the coarse-to-fine search). `sums` is scratch.
    fn pool(parts: &[&[Self]], out: &mut [Self], sums: &mut Vec<f64>);
}

/// Sums `parts` channel by channel into `sums` (exact for int8: at most 2⁴⁵ parts).
fn sum_parts<T: Copy + Into<f64>>(parts: &[&[T]], channels: usize, sums: &mut Vec<f64>) {
    sums.clear();
    sums.resize(channels, 0.0);
    for part in parts {
        for (s, &v) in sums.iter_mut().zip(part.iter()) {
            *s += v.into();
        }
    }
}

/// `r = ⌊√(S·2¹⁶)⌋ ≈ 2⁸‖q‖` for the sum of squares `S` of an integer descriptor, `None` for 0.
fn unit_i8_root(sum_of_squares: u64) -> Option<u64> {
    (sum_of_squares != 0).then(|| (sum_of_squares << 16).isqrt())
}

/// `round(127·q/‖q‖)` of one integer value `q` given [`unit_i8_root`]'s `r`:
/// `(2·|q|·127·2⁸ + r) div 2r`, half away from zero.
fn unit_i8_value(q: i64, r: u64) -> i8 {
    let magnitude = (2 * q.unsigned_abs() * 127 * 256 + r) / (2 * r);
    let magnitude = magnitude.min(127) as i8;
    if q < 0 {
        -magnitude
    } else {
        magnitude
    }
}

impl DescriptorElement for i8 {
    type Score = i32;

    #[inline]
    fn dot(a: &[i8], b: &[i8]) -> i32 {
        // |a·b| ≤ 128² per channel, so i32 holds any C ≤ 131071 without overflow. The widening
        // multiply-add is the pattern compilers turn into `pmaddwd`.
        a.iter()
            .zip(b)
            .map(|(&x, &y)| i32::from(x) * i32::from(y))
            .sum()
    }

    fn score_to_f64(score: i32) -> f64 {
        f64::from(score)
    }

    fn as_i8(values: &[i8]) -> Option<&[i8]> {
        Some(values)
    }

    fn score_from_i32(score: i32) -> i32 {
        score
    }

    fn normalize(descriptor: &mut [i8]) {
        let sum: u64 = descriptor
            .iter()
            .map(|&q| u64::from(q.unsigned_abs()).pow(2))
            .sum();
        let Some(r) = unit_i8_root(sum) else { return };
        for q in descriptor.iter_mut() {
            *q = unit_i8_value(i64::from(*q), r);
        }
    }

    fn pool(parts: &[&[i8]], out: &mut [i8], sums: &mut Vec<f64>) {
        sum_parts(parts, out.len(), sums);
        // The sums are integers of at most 2⁵³ (exact in f64).
        let sum: u64 = sums.iter().map(|&s| (s.abs() as u64).pow(2)).sum();
        match unit_i8_root(sum) {
            None => out.fill(0),
            Some(r) => {
                for (o, &s) in out.iter_mut().zip(sums.iter()) {
                    *o = unit_i8_value(s as i64, r);
                }
            }
        }
    }
}

impl DescriptorElement for f32 {
    type Score = f32;

    #[inline]
    fn dot(a: &[f32], b: &[f32]) -> f32 {
        // A plain left-to-right sum, so the score is the same on every host.
        a.iter().zip(b).fold(0.0, |acc, (&x, &y)| acc + x * y)
    }

    fn score_to_f64(score: f32) -> f64 {
        f64::from(score)
    }

    fn score_from_i32(score: i32) -> f32 {
        score as f32
    }

    fn normalize(descriptor: &mut [f32]) {
        let norm = descriptor
            .iter()
            .map(|&v| f64::from(v) * f64::from(v))
            .sum::<f64>()
            .sqrt()
            .max(1e-12);
        for v in descriptor.iter_mut() {
            *v = (f64::from(*v) / norm) as f32;
        }
    }

    fn pool(parts: &[&[f32]], out: &mut [f32], sums: &mut Vec<f64>) {
        sum_parts(parts, out.len(), sums);
        let norm = sums.iter().map(|s| s * s).sum::<f64>().sqrt().max(1e-12);
        for (o, &s) in out.iter_mut().zip(sums.iter()) {
            *o = (s / norm) as f32;
        }
    }
}

/// Why a descriptor map could not be built.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DescriptorError {
    /// A dimension is zero.
    #[error("descriptor map {width}×{height}×{channels} has an empty dimension")]
    EmptyDimension {
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
        /// Channels.
        channels: usize,
    },
    /// The data does not hold `width·height·channels` values.
    #[error("descriptor map {width}×{height}×{channels} needs {expected} values, got {got}")]
    Length {
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
        /// Channels.
        channels: usize,
        /// `width·height·channels`.
        expected: usize,
        /// The number of values given.
        got: usize,
    },
}

/// A dense descriptor map, shape `(height, width, channels)`, C order (as in the `.npy`).
#[derive(Clone, Debug, PartialEq)]
pub struct DescriptorMap<T> {
    pub(crate) width: usize,
    pub(crate) height: usize,
    pub(crate) channels: usize,
    pub(crate) data: Vec<T>,
}

impl<T: DescriptorElement> DescriptorMap<T> {
    /// Wraps `data` of shape `(height, width, channels)`.
    ///
    /// # Errors
    /// If a dimension is zero or `data.len() != height·width·channels`.
    pub fn new(
        width: usize,
        height: usize,
        channels: usize,
        data: Vec<T>,
    ) -> Result<Self, DescriptorError> {
        if width == 0 || height == 0 || channels == 0 {
            return Err(DescriptorError::EmptyDimension {
                width,
                height,
                channels,
            });
        }
        let expected = width
            .checked_mul(height)
            .and_then(|n| n.checked_mul(channels));
        if expected != Some(data.len()) {
            return Err(DescriptorError::Length {
                width,
                height,
                channels,
                expected: expected.unwrap_or(usize::MAX),
                got: data.len(),
            });
        }
        Ok(DescriptorMap {
            width,
            height,
            channels,
            data,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Descriptor length C.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// The values, shape `(height, width, channels)`.
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// The values, shape `(height, width, channels)`, without a copy.
    pub fn into_data(self) -> Vec<T> {
        self.data
    }

    /// The descriptor at `(x, y)`.
    ///
    /// # Panics
    /// If `(x, y)` is outside the map.
    pub fn descriptor(&self, x: usize, y: usize) -> &[T] {
        assert!(x < self.width && y < self.height, "pixel outside the map");
        let start = (y * self.width + x) * self.channels;
        &self.data[start..start + self.channels]
    }

    /// The descriptors at `pixels`, one after the other.
    pub(crate) fn gather(&self, pixels: &[(usize, usize)]) -> Vec<T> {
        pixels
            .iter()
            .flat_map(|&(x, y)| self.descriptor(x, y).iter().copied())
            .collect()
    }

    /// The map with every descriptor L2-normalised ([`DescriptorElement::normalize`]), so inner
    /// products become cosines (scaled by 127² for int8).
    pub fn normalized(&self) -> Self {
        self.normalized_on(1)
    }

    /// [`DescriptorMap::normalized`] on `threads` threads (0 = all cores); the same values.
    pub(crate) fn normalized_on(&self, threads: usize) -> Self {
        let mut data = self.data.clone();
        let channels = self.channels;
        super::search::parallel_chunks(&mut data, channels * 4096, threads, |_, chunk| {
            for d in chunk.chunks_exact_mut(channels) {
                T::normalize(d);
            }
        });
        DescriptorMap { data, ..*self }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int8_normalisation_is_rounded_127_q_over_norm() {
        let mut state = 7u32;
        for channels in [1usize, 3, 32, 64] {
            for _ in 0..200 {
                let mut q: Vec<i8> = (0..channels)
                    .map(|_| {
                        state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                        (state >> 24) as u8 as i8
                    })
                    .collect();
                if q.iter().all(|&v| v == 0) {
                    q[0] = 1;
                }
                let original = q.clone();
                i8::normalize(&mut q);
                let norm = original
                    .iter()
                    .map(|&v| f64::from(v).powi(2))
                    .sum::<f64>()
                    .sqrt();
                for (&y, &v) in q.iter().zip(&original) {
                    let exact = 127.0 * f64::from(v) / norm;
                    // Half away from zero; the integer square root is off by < 1/2⁸ relative.
                    assert!(
                        (f64::from(y) - exact).abs() <= 0.5 + 1e-2,
                        "{v} → {y}, exact {exact}"
                    );
                }
            }
        }
        let mut zero = [0i8; 4];
        i8::normalize(&mut zero);
        assert_eq!(zero, [0; 4]);
        let mut one = [-5i8, 0, 0];
        i8::normalize(&mut one);
        assert_eq!(one, [-127, 0, 0]);
        let mut pair = [3i8, 4];
        i8::normalize(&mut pair);
        // 127·0.6 = 76.2, 127·0.8 = 101.6.
        assert_eq!(pair, [76, 102]);
    }

    #[test]
    fn float_normalisation_and_map() {
        let map = DescriptorMap::new(2, 1, 2, vec![3.0f32, 4.0, 0.0, 0.0]).unwrap();
        let n = map.normalized();
        assert_eq!(n.data(), &[0.6, 0.8, 0.0, 0.0]);
        assert_eq!(
            DescriptorMap::new(2, 2, 1, vec![1i8; 3]).unwrap_err(),
            DescriptorError::Length {
                width: 2,
                height: 2,
                channels: 1,
                expected: 4,
                got: 3
            }
        );
        assert!(DescriptorMap::<i8>::new(0, 2, 1, vec![]).is_err());
    }
}
