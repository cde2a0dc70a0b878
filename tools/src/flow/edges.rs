//! The edge map of image A that steers the geodesic distance.
//!
//! EpicFlow uses structured-forest (SED) edges, a learned boundary detector; this crate has no
//! such model, so the edge map here is the **gradient magnitude of a Gaussian-smoothed luma**
//! (Sobel on `G_σ ∗ Y`, `Y` the BT.601 luma in `[0, 1]`), divided by its 95th percentile and
//! clipped to `[0, 1]`. It responds to texture as well as to object boundaries, which SED
//! edges do not; the cost `1 + λ·e` keeps flat and textured regions traversable and makes
//! strong edges expensive.

use image::RgbImage;

/// The luma of an RGB picture in `[0, 1]` (BT.601 weights), row-major.
pub fn luma(rgb: &RgbImage) -> Vec<f32> {
    rgb.pixels()
        .map(|p| {
            let [r, g, b] = p.0.map(f32::from);
            (0.299 * r + 0.587 * g + 0.114 * b) / 255.0
        })
        .collect()
}

/// Separable Gaussian blur with standard deviation `sigma` (kernel radius `⌈3σ⌉`, borders
/// replicated); `sigma ≤ 0` returns the input.
pub fn gaussian_blur(data: &[f32], width: usize, height: usize, sigma: f32) -> Vec<f32> {
    if sigma <= 0.0 || data.is_empty() {
        return data.to_vec();
    }
    let radius = (3.0 * sigma).ceil() as isize;
    let mut kernel: Vec<f32> = (-radius..=radius)
        .map(|i| (-((i * i) as f32) / (2.0 * sigma * sigma)).exp())
        .collect();
    let total: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= total);
    let clamp = |v: isize, n: usize| v.clamp(0, n as isize - 1) as usize;
    let mut horizontal = vec![0.0f32; data.len()];
    for y in 0..height {
        let row = &data[y * width..(y + 1) * width];
        for x in 0..width {
            horizontal[y * width + x] = kernel
                .iter()
                .enumerate()
                .map(|(k, w)| w * row[clamp(x as isize + k as isize - radius, width)])
                .sum();
        }
    }
    let mut out = vec![0.0f32; data.len()];
    for y in 0..height {
        for x in 0..width {
            out[y * width + x] = kernel
                .iter()
                .enumerate()
                .map(|(k, w)| {
                    w * horizontal[clamp(y as isize + k as isize - radius, height) * width + x]
                })
                .sum();
        }
    }
    out
}

/// The edge map in `[0, 1]`: Sobel gradient magnitude of the luma blurred with `sigma`,
/// divided by its 95th percentile (a flat picture gives all zeros) and clipped to 1.
pub fn edge_map(luma: &[f32], width: usize, height: usize, sigma: f32) -> Vec<f32> {
    let smooth = gaussian_blur(luma, width, height, sigma);
    let at = |x: isize, y: isize| {
        let x = x.clamp(0, width as isize - 1) as usize;
        let y = y.clamp(0, height as isize - 1) as usize;
        smooth[y * width + x]
    };
    let mut magnitude = vec![0.0f32; luma.len()];
    for y in 0..height as isize {
        for x in 0..width as isize {
            let gx = (at(x + 1, y - 1) + 2.0 * at(x + 1, y) + at(x + 1, y + 1))
                - (at(x - 1, y - 1) + 2.0 * at(x - 1, y) + at(x - 1, y + 1));
            let gy = (at(x - 1, y + 1) + 2.0 * at(x, y + 1) + at(x + 1, y + 1))
                - (at(x - 1, y - 1) + 2.0 * at(x, y - 1) + at(x + 1, y - 1));
            magnitude[y as usize * width + x as usize] = gx.hypot(gy) / 8.0;
        }
    }
    let mut sorted = magnitude.clone();
    sorted.sort_by(f32::total_cmp);
    let p95 = sorted
        .get((sorted.len() * 95 / 100).min(sorted.len().saturating_sub(1)))
        .copied()
        .unwrap_or(0.0);
    if p95 <= 1e-6 {
        return vec![0.0; luma.len()];
    }
    magnitude.iter().map(|m| (m / p95).min(1.0)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_gives_an_edge_on_the_step_only() {
        let (w, h) = (20, 10);
        let data: Vec<f32> = (0..w * h)
            .map(|i| if i % w < 10 { 0.0 } else { 1.0 })
            .collect();
        let edges = edge_map(&data, w, h, 1.0);
        assert!(edges[5 * w + 9] > 0.9 && edges[5 * w + 10] > 0.9);
        assert!(edges[5 * w + 2] < 0.01 && edges[5 * w + 17] < 0.01);
        let flat = edge_map(&vec![0.5; w * h], w, h, 1.0);
        assert!(flat.iter().all(|&e| e == 0.0));
        let blurred = gaussian_blur(&vec![0.25; w * h], w, h, 2.0);
        assert!(blurred.iter().all(|&v| (v - 0.25).abs() < 1e-6));
    }
}
