//! Sampling an RGB picture at real-valued coordinates: how the examples' synthetic pairs
//! (`warp_pair`, `flow_pair`, `stereo_pair`) warp a photo with exact ground truth.

use image::{Rgb, RgbImage};

/// The bilinear sample of `image` at `(x, y)` (pixel centres at integers), rounded to u8 per
/// channel; `None` outside `[0, w − 1] × [0, h − 1]`. At an integer `y` it is the 1-D sample
/// along the row (the second row's weight is 0).
pub fn bilinear_rgb(image: &RgbImage, x: f64, y: f64) -> Option<Rgb<u8>> {
    let (w, h) = (f64::from(image.width()), f64::from(image.height()));
    if !(x >= 0.0 && y >= 0.0 && x <= w - 1.0 && y <= h - 1.0) {
        return None;
    }
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (x0, y0) = (x0 as u32, y0 as u32);
    let (x1, y1) = (
        (x0 + 1).min(image.width() - 1),
        (y0 + 1).min(image.height() - 1),
    );
    let mut out = [0u8; 3];
    for (c, value) in out.iter_mut().enumerate() {
        let p = |x: u32, y: u32| f64::from(image.get_pixel(x, y).0[c]);
        let top = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
        let bottom = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
        *value = (top * (1.0 - fy) + bottom * fy).round().clamp(0.0, 255.0) as u8;
    }
    Some(Rgb(out))
}

#[cfg(test)]
mod tests {
    use super::bilinear_rgb;
    use image::{Rgb, RgbImage};

    #[test]
    fn samples_pixels_midpoints_and_refuses_outside() {
        let mut im = RgbImage::new(2, 2);
        im.put_pixel(0, 0, Rgb([0, 10, 200]));
        im.put_pixel(1, 0, Rgb([100, 20, 0]));
        im.put_pixel(0, 1, Rgb([0, 30, 0]));
        im.put_pixel(1, 1, Rgb([100, 40, 0]));
        assert_eq!(bilinear_rgb(&im, 1.0, 0.0), Some(Rgb([100, 20, 0])));
        assert_eq!(bilinear_rgb(&im, 0.5, 0.0), Some(Rgb([50, 15, 100])));
        assert_eq!(bilinear_rgb(&im, 0.5, 0.5), Some(Rgb([50, 25, 50])));
        assert_eq!(bilinear_rgb(&im, -0.1, 0.0), None);
        assert_eq!(bilinear_rgb(&im, 0.0, 1.1), None);
    }
}
