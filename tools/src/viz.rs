//! Pictures: matches (side by side with lines, or flow arrows on image A) and scale-attention
//! maps (one colour per scale, as in the paper's Fig. 4).
//!
//! Lines are anti-aliased by splatting samples every half pixel with bilinear weights; colours
//! encode the displacement direction (hue) so consistent motion shows as one colour.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageFormat, Rgb, RgbImage};
use thiserror::Error;

use crate::atomic::write_bytes_atomic;
use crate::matching::Match;

/// The paper's Fig. 4 colours for the factors 0.5, 1, 1.5 and 2.
pub const PAPER_SCALE_COLOURS: [(f64, [u8; 3]); 4] = [
    (0.5, [252, 103, 105]),
    (1.0, [254, 230, 74]),
    (1.5, [90, 253, 137]),
    (2.0, [176, 74, 251]),
];

/// Colours for factors the paper does not show, in order of use.
const EXTRA_COLOURS: [[u8; 3]; 4] = [
    [64, 160, 255],
    [255, 255, 255],
    [255, 140, 0],
    [0, 200, 200],
];

/// The colour of each down-sample factor: the paper's colour where it has one, otherwise a
/// distinct extra colour.
pub fn scale_colours(factors: &[f64]) -> Vec<[u8; 3]> {
    let mut extra = EXTRA_COLOURS.iter().cycle();
    factors
        .iter()
        .map(|&f| {
            PAPER_SCALE_COLOURS
                .iter()
                .find(|(paper, _)| (paper - f).abs() < 1e-9)
                .map(|(_, colour)| *colour)
                .unwrap_or_else(|| *extra.next().expect("cycle never ends"))
        })
        .collect()
}

/// The attention map as a picture: each pixel is `Σ_k a_k · colour_k`.
///
/// `weights` holds `k` values per pixel, row-major, each in [0, 1] (the softmax output; use
/// [`q15_to_unit`] for the engine's Q15 weights).
///
/// # Panics
/// If `weights.len() != width·height·colours.len()` or `colours` is empty.
pub fn attention_picture(
    width: u32,
    height: u32,
    weights: &[f32],
    colours: &[[u8; 3]],
) -> RgbImage {
    let k = colours.len();
    assert!(k > 0, "at least one scale");
    assert_eq!(
        weights.len(),
        width as usize * height as usize * k,
        "K weights per pixel"
    );
    let mut picture = RgbImage::new(width, height);
    for (pixel, a) in picture.pixels_mut().zip(weights.chunks_exact(k)) {
        let mut rgb = [0.0f32; 3];
        for (weight, colour) in a.iter().zip(colours) {
            for (c, &v) in rgb.iter_mut().zip(colour) {
                *c += weight.clamp(0.0, 1.0) * f32::from(v);
            }
        }
        *pixel = Rgb(rgb.map(|c| c.round().clamp(0.0, 255.0) as u8));
    }
    picture
}

/// Converts Q15 attention weights (32768 = 1, NUMERICS.md §6) to [0, 1].
pub fn q15_to_unit(weights: &[u16]) -> Vec<f32> {
    weights.iter().map(|&w| f32::from(w) / 32768.0).collect()
}

/// A fully saturated colour whose hue is the direction of `(dx, dy)`.
fn direction_colour(dx: f32, dy: f32) -> [u8; 3] {
    let hue = (dy.atan2(dx).to_degrees() + 360.0) % 360.0;
    let sector = hue / 60.0;
    let fraction = sector - sector.floor();
    let (rising, falling) = ((255.0 * fraction) as u8, (255.0 * (1.0 - fraction)) as u8);
    match sector as u32 {
        0 => [255, rising, 0],
        1 => [falling, 255, 0],
        2 => [0, 255, rising],
        3 => [0, falling, 255],
        4 => [rising, 0, 255],
        _ => [255, 0, falling],
    }
}

/// Blends `colour` into the pixel at integer position with weight `alpha` in [0, 1].
fn blend(image: &mut RgbImage, x: i64, y: i64, colour: [u8; 3], alpha: f32) {
    if x < 0 || y < 0 || x >= i64::from(image.width()) || y >= i64::from(image.height()) {
        return;
    }
    let pixel = image.get_pixel_mut(x as u32, y as u32);
    for (p, &c) in pixel.0.iter_mut().zip(&colour) {
        *p = (f32::from(*p) * (1.0 - alpha) + f32::from(c) * alpha).round() as u8;
    }
}

/// Draws an anti-aliased line of about one pixel width.
fn draw_line(image: &mut RgbImage, from: (f32, f32), to: (f32, f32), colour: [u8; 3]) {
    let length = (to.0 - from.0).hypot(to.1 - from.1);
    let steps = (length * 2.0).ceil().max(1.0) as usize;
    for i in 0..=steps {
        let t = i as f32 / steps as f32;
        let x = from.0 + t * (to.0 - from.0);
        let y = from.1 + t * (to.1 - from.1);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (xi, yi) = (x0 as i64, y0 as i64);
        // Half-pixel steps overlap, so cap the alpha to keep lines from saturating.
        let strength = 0.6;
        blend(image, xi, yi, colour, strength * (1.0 - fx) * (1.0 - fy));
        blend(image, xi + 1, yi, colour, strength * fx * (1.0 - fy));
        blend(image, xi, yi + 1, colour, strength * (1.0 - fx) * fy);
        blend(image, xi + 1, yi + 1, colour, strength * fx * fy);
    }
}

fn draw_dot(image: &mut RgbImage, at: (f32, f32), colour: [u8; 3]) {
    let (cx, cy) = (at.0.round() as i64, at.1.round() as i64);
    for dy in -1..=1 {
        for dx in -1..=1 {
            let alpha = if dx == 0 && dy == 0 { 1.0 } else { 0.5 };
            blend(image, cx + dx, cy + dy, colour, alpha);
        }
    }
}

/// Darkens an image towards gray so drawn colours stand out.
fn dimmed(image: &RgbImage) -> RgbImage {
    let mut out = image.clone();
    for pixel in out.pixels_mut() {
        let Rgb([r, g, b]) = *pixel;
        let luma = (77 * u32::from(r) + 150 * u32::from(g) + 29 * u32::from(b) + 128) >> 8;
        let v = (luma * 3 / 5) as u8;
        *pixel = Rgb([v, v, v]);
    }
    out
}

/// Picks at most `limit` matches, evenly spread over the list (all of them if `limit` is 0).
fn subsample(matches: &[Match], limit: usize) -> Vec<Match> {
    if limit == 0 || matches.len() <= limit {
        return matches.to_vec();
    }
    (0..limit)
        .map(|i| matches[i * matches.len() / limit])
        .collect()
}

/// The smallest integer zoom (1..=4) that makes a picture `width` pixels wide at least
/// `target` pixels wide, so matches on small images stay visible.
pub fn auto_zoom(width: u32, target: u32) -> u32 {
    target.div_ceil(width.max(1)).clamp(1, 4)
}

/// Nearest-neighbour enlargement by an integer factor, dimmed.
fn zoomed(image: &RgbImage, zoom: u32) -> RgbImage {
    let dim = dimmed(image);
    if zoom <= 1 {
        return dim;
    }
    image::imageops::resize(
        &dim,
        image.width() * zoom,
        image.height() * zoom,
        image::imageops::FilterType::Nearest,
    )
}

/// Pixel `(x, y)` of the original picture at `zoom`: the centre of its enlarged block.
fn zoom_point(x: f32, y: f32, zoom: u32) -> (f32, f32) {
    let z = zoom.max(1) as f32;
    ((x + 0.5) * z - 0.5, (y + 0.5) * z - 0.5)
}

/// Images A and B side by side (B to the right of A, tops aligned, black where one is
/// shorter), enlarged `zoom` times, with a line from each match's source in A to its target
/// in B.
///
/// At most `max_lines` matches are drawn (0 = all), evenly spread over the list.
pub fn side_by_side(
    a: &RgbImage,
    b: &RgbImage,
    matches: &[Match],
    max_lines: usize,
    zoom: u32,
) -> RgbImage {
    let zoom = zoom.max(1);
    let (wa, wb) = (a.width() * zoom, b.width() * zoom);
    let height = a.height().max(b.height()) * zoom;
    let mut canvas = RgbImage::new(wa + wb, height);
    image::imageops::overlay(&mut canvas, &zoomed(a, zoom), 0, 0);
    image::imageops::overlay(&mut canvas, &zoomed(b, zoom), i64::from(wa), 0);
    let offset = wa as f32;
    for m in subsample(matches, max_lines) {
        let colour = direction_colour(m.x2 - m.x, m.y2 - m.y);
        let from = zoom_point(m.x, m.y, zoom);
        let (tx, ty) = zoom_point(m.x2, m.y2, zoom);
        let to = (tx + offset, ty);
        draw_line(&mut canvas, from, to, colour);
        draw_dot(&mut canvas, from, colour);
        draw_dot(&mut canvas, to, colour);
    }
    canvas
}

/// Flow arrows on image A, enlarged `zoom` times: from each match's source to its target.
///
/// At most `max_arrows` matches are drawn (0 = all), evenly spread over the list.
pub fn flow_arrows(a: &RgbImage, matches: &[Match], max_arrows: usize, zoom: u32) -> RgbImage {
    let mut canvas = zoomed(a, zoom);
    for m in subsample(matches, max_arrows) {
        let (x, y) = zoom_point(m.x, m.y, zoom);
        let (x2, y2) = zoom_point(m.x2, m.y2, zoom);
        let m = Match { x, y, x2, y2, ..m };
        let (dx, dy) = (m.x2 - m.x, m.y2 - m.y);
        let colour = direction_colour(dx, dy);
        let length = dx.hypot(dy);
        draw_line(&mut canvas, (m.x, m.y), (m.x2, m.y2), colour);
        if length >= 1.0 {
            let head = (0.35 * length).min(4.0);
            let angle = dy.atan2(dx);
            for side in [-1.0f32, 1.0] {
                let a = angle + std::f32::consts::PI + side * 0.45;
                draw_line(
                    &mut canvas,
                    (m.x2, m.y2),
                    (m.x2 + head * a.cos(), m.y2 + head * a.sin()),
                    colour,
                );
            }
        } else {
            draw_dot(&mut canvas, (m.x, m.y), colour);
        }
    }
    canvas
}

/// Why a picture could not be written; names the file.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum VizError {
    /// PNG encoding failed.
    #[error("{}: PNG encoding failed: {source}", path.display())]
    Encode {
        /// The file.
        path: PathBuf,
        /// The encoder's error.
        source: image::ImageError,
    },
    /// The file could not be written.
    #[error("{}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Encodes `image` as PNG and writes it atomically.
///
/// # Errors
/// Encoding or I/O errors ([`VizError`], naming the path).
pub fn write_png(path: &Path, image: &RgbImage) -> Result<(), VizError> {
    let mut bytes = Vec::new();
    DynamicImage::ImageRgb8(image.clone())
        .write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
        .map_err(|source| VizError::Encode {
            path: path.to_path_buf(),
            source,
        })?;
    write_bytes_atomic(path, &bytes).map_err(|source| VizError::Write {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attention_colours_follow_the_paper() {
        let colours = scale_colours(&[0.5, 1.0, 1.5, 2.0]);
        assert_eq!(colours[0], [252, 103, 105]);
        assert_eq!(colours[3], [176, 74, 251]);
        let x2 = scale_colours(&[1.0, 2.0]);
        assert_eq!(x2, vec![[254, 230, 74], [176, 74, 251]]);
        assert_eq!(scale_colours(&[3.0])[0], EXTRA_COLOURS[0]);
        // Pixel 0: all weight on the first scale; pixel 1: half-half.
        let picture = attention_picture(2, 1, &[1.0, 0.0, 0.5, 0.5], &x2);
        assert_eq!(picture.get_pixel(0, 0).0, [254, 230, 74]);
        assert_eq!(picture.get_pixel(1, 0).0, [215, 152, 163]);
        assert_eq!(q15_to_unit(&[32768, 16384]), vec![1.0, 0.5]);
    }

    #[test]
    fn side_by_side_layout_and_lines() {
        let a = RgbImage::from_pixel(4, 3, Rgb([100, 100, 100]));
        let b = RgbImage::from_pixel(5, 2, Rgb([200, 200, 200]));
        let m = Match {
            x: 1.0,
            y: 1.0,
            x2: 2.0,
            y2: 1.0,
            score: 1.0,
        };
        let canvas = side_by_side(&a, &b, &[m], 0, 1);
        assert_eq!(canvas.dimensions(), (9, 3));
        // Below B there is nothing: black.
        assert_eq!(canvas.get_pixel(8, 2).0, [0, 0, 0]);
        // The match's endpoints are drawn in the colour of a rightward displacement (red).
        assert_eq!(canvas.get_pixel(1, 1).0, [255, 0, 0]);
        assert_eq!(canvas.get_pixel(6, 1).0, [255, 0, 0]);
        let arrows = flow_arrows(&a, &[m], 0, 1);
        assert_eq!(arrows.dimensions(), (4, 3));
        assert_ne!(arrows.get_pixel(2, 1).0, arrows.get_pixel(0, 0).0);
        // At zoom 3 pixel (1, 1) is the block 3..6, centre (4, 4).
        let big = side_by_side(&a, &b, &[m], 0, 3);
        assert_eq!(big.dimensions(), (27, 9));
        assert_eq!(big.get_pixel(4, 4).0, [255, 0, 0]);
        assert_eq!(big.get_pixel(12 + 7, 4).0, [255, 0, 0]);
        assert_eq!(auto_zoom(320, 640), 2);
        assert_eq!(auto_zoom(100, 640), 4);
        assert_eq!(auto_zoom(1000, 640), 1);
    }

    #[test]
    fn subsampling_spreads_evenly() {
        let matches: Vec<Match> = (0..10)
            .map(|i| Match {
                x: i as f32,
                y: 0.0,
                x2: 0.0,
                y2: 0.0,
                score: 0.0,
            })
            .collect();
        let picked: Vec<f32> = subsample(&matches, 4).iter().map(|m| m.x).collect();
        assert_eq!(picked, vec![0.0, 2.0, 5.0, 7.0]);
        assert_eq!(subsample(&matches, 0).len(), 10);
    }
}
