//! The Middlebury flow colour picture (Baker et al., "A Database and Evaluation Methodology
//! for Optical Flow", the `flowToColor` / `computeColor` code): hue from the direction on the
//! 55-colour wheel (red–yellow–green–cyan–blue–magenta), saturation from the magnitude relative
//! to the largest valid one; larger than that (never, with the default scale) is dimmed to 75 %;
//! invalid pixels are black.

use image::{Rgb, RgbImage};

use crate::flow_io::Flow;

/// The Middlebury colour wheel: 15 red→yellow, 6 yellow→green, 4 green→cyan, 11 cyan→blue,
/// 13 blue→magenta, 6 magenta→red.
pub fn colour_wheel() -> Vec<[f32; 3]> {
    let mut wheel = Vec::with_capacity(55);
    let ramp = |i: usize, n: usize| 255.0 * i as f32 / n as f32;
    for i in 0..15 {
        wheel.push([255.0, ramp(i, 15), 0.0]);
    }
    for i in 0..6 {
        wheel.push([255.0 - ramp(i, 6), 255.0, 0.0]);
    }
    for i in 0..4 {
        wheel.push([0.0, 255.0, ramp(i, 4)]);
    }
    for i in 0..11 {
        wheel.push([0.0, 255.0 - ramp(i, 11), 255.0]);
    }
    for i in 0..13 {
        wheel.push([ramp(i, 13), 0.0, 255.0]);
    }
    for i in 0..6 {
        wheel.push([255.0, 0.0, 255.0 - ramp(i, 6)]);
    }
    wheel
}

/// The colour of the flow `(u, v)` already divided by the normalising magnitude.
fn compute_colour(wheel: &[[f32; 3]], u: f32, v: f32) -> [u8; 3] {
    let n = wheel.len();
    let radius = u.hypot(v);
    let angle = (-v).atan2(-u) / std::f32::consts::PI;
    let fk = (angle + 1.0) / 2.0 * (n - 1) as f32;
    let k0 = (fk.floor() as usize).min(n - 1);
    let k1 = (k0 + 1) % n;
    let f = fk - k0 as f32;
    let mut out = [0u8; 3];
    for (c, value) in out.iter_mut().enumerate() {
        let col = ((1.0 - f) * wheel[k0][c] + f * wheel[k1][c]) / 255.0;
        let col = if radius <= 1.0 {
            1.0 - radius * (1.0 - col)
        } else {
            col * 0.75
        };
        *value = (255.0 * col).round().clamp(0.0, 255.0) as u8;
    }
    out
}

/// The colour picture of `flow`, normalised by its largest valid magnitude (by 1 px if every
/// vector is zero).
pub fn flow_colour_picture(flow: &Flow) -> RgbImage {
    let wheel = colour_wheel();
    let largest = flow
        .vectors()
        .iter()
        .flatten()
        .map(|f| f[0].hypot(f[1]))
        .fold(0.0f32, f32::max);
    let scale = if largest > 1e-6 { largest } else { 1.0 };
    let mut picture = RgbImage::new(flow.width() as u32, flow.height() as u32);
    for (i, vector) in flow.vectors().iter().enumerate() {
        let (x, y) = ((i % flow.width()) as u32, (i / flow.width()) as u32);
        let colour = match vector {
            Some([u, v]) => compute_colour(&wheel, u / scale, v / scale),
            None => [0, 0, 0],
        };
        picture.put_pixel(x, y, Rgb(colour));
    }
    picture
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wheel_directions_match_middlebury() {
        let wheel = colour_wheel();
        assert_eq!(wheel.len(), 55);
        // Zero flow is white; full rightward flow is red-ish (angle 0 → wheel end, magenta→red);
        // upward (v < 0) is the wheel's yellow-green quarter; leftward is cyan.
        assert_eq!(compute_colour(&wheel, 0.0, 0.0), [255, 255, 255]);
        let right = compute_colour(&wheel, 1.0, 0.0);
        assert!(
            right[0] == 255 && right[1] == 0 && right[2] < 60,
            "{right:?}"
        );
        let left = compute_colour(&wheel, -1.0, 0.0);
        assert!(left[0] == 0 && left[1] > 150 && left[2] > 150, "{left:?}");
        let mut flow = Flow::new_invalid(2, 1);
        flow.set(0, 0, Some([2.0, 0.0]));
        let picture = flow_colour_picture(&flow);
        assert_eq!(picture.get_pixel(1, 0).0, [0, 0, 0]);
        assert_eq!(picture.get_pixel(0, 0).0, right);
    }
}
