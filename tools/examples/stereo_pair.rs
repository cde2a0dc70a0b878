//! A synthetic rectified stereo pair with exact disparity from one photo, for the stereo
//! measurement of issue 19 (`autoscaler match --radius 80 --radius-y 0`, docs/CLI.md). A
//! substitute for a benchmark pair: nothing is tuned on Middlebury / KITTI ground truth.
//!
//! `cargo run --release -p autoscaler-tools --example stereo_pair -- PHOTO OUT_DIR [W H]`
//! writes `OUT_DIR/left.png`, `OUT_DIR/right.png` and `OUT_DIR/disp.pfm` (left-image disparity:
//! left pixel `(x, y)` is right pixel `(x − d, y)`; valid where `x − d ≥ 0`, occluded pixels
//! included, as in Middlebury's `disp0`). Default size 741×500 (scikit-image's Motorcycle).
//!
//! The scene: the photo (centre-cropped to W:H and resized) on a slanted background plane,
//! `d = 8 + 32·y/(H − 1)` (a floor: 8 px at the top, 40 px at the bottom); in front of it two
//! elliptical layers cut from the photo turned by 180°: a fronto-parallel one at `d = 44.6`, and
//! a slanted one in front, `d = 62 + 8·(x − cx)/rx` (54–70 px). The right image is rendered by
//! inverse mapping with bilinear sampling: at each right pixel the front-most surface wins, so
//! occlusions and disocclusions are exact. The right camera differs photometrically, as a real
//! one does: gain 0.93, offset +5 and uniform noise of ±4 grey levels (seeded, the same every
//! run).

use std::path::PathBuf;

use autoscaler_tools::flow_io::{write_pfm, Disparity};
use autoscaler_tools::resample::bilinear_rgb;
use image::{Rgb, RgbImage};

/// An elliptical layer with disparity `d = base + slope·(x − cx)` over its ellipse in the
/// left image.
struct Layer {
    centre: [f64; 2],
    radii: [f64; 2],
    base: f64,
    slope: f64,
}

impl Layer {
    fn contains(&self, x: f64, y: f64) -> bool {
        let dx = (x - self.centre[0]) / self.radii[0];
        let dy = (y - self.centre[1]) / self.radii[1];
        dx * dx + dy * dy <= 1.0
    }

    fn disparity(&self, x: f64) -> f64 {
        self.base + self.slope * (x - self.centre[0])
    }

    /// The left column seen at right column `q`: `x − d(x) = q`.
    fn source_of(&self, q: f64) -> f64 {
        (q + self.base - self.slope * self.centre[0]) / (1.0 - self.slope)
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: stereo_pair PHOTO OUT_DIR [W H]");
        std::process::exit(2);
    }
    let photo = PathBuf::from(&args[0]);
    let out = PathBuf::from(&args[1]);
    let width: u32 = args.get(2).map_or(741, |a| a.parse().expect("width"));
    let height: u32 = args.get(3).map_or(500, |a| a.parse().expect("height"));
    let source = image::open(&photo).expect("photo").to_rgb8();
    let (sw, sh) = (source.width(), source.height());
    let (cw, ch) = if u64::from(sw) * u64::from(height) > u64::from(sh) * u64::from(width) {
        (
            (u64::from(sh) * u64::from(width) / u64::from(height)) as u32,
            sh,
        )
    } else {
        (
            sw,
            (u64::from(sw) * u64::from(height) / u64::from(width)) as u32,
        )
    };
    let cropped =
        image::imageops::crop_imm(&source, (sw - cw) / 2, (sh - ch) / 2, cw, ch).to_image();
    let base = image::imageops::resize(
        &cropped,
        width,
        height,
        image::imageops::FilterType::Lanczos3,
    );
    let turned = image::imageops::rotate180(&base);
    let (w, h) = (f64::from(width), f64::from(height));
    let background = |y: f64| 8.0 + 32.0 * y / (h - 1.0);
    // Back to front.
    let layers = [
        Layer {
            centre: [0.3 * w, 0.45 * h],
            radii: [0.15 * w, 0.22 * h],
            base: 44.6,
            slope: 0.0,
        },
        Layer {
            centre: [0.66 * w, 0.58 * h],
            radii: [0.13 * w, 0.2 * h],
            base: 62.0,
            slope: 8.0 / (0.13 * w),
        },
    ];
    let mut left = base.clone();
    let mut values = Vec::with_capacity((width * height) as usize);
    for y in 0..height {
        for x in 0..width {
            let (xf, yf) = (f64::from(x), f64::from(y));
            let d = match layers.iter().rposition(|l| l.contains(xf, yf)) {
                Some(i) => {
                    left.put_pixel(x, y, *turned.get_pixel(x, y));
                    layers[i].disparity(xf)
                }
                None => background(yf),
            };
            values.push((xf - d >= 0.0).then_some(d as f32));
        }
    }
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut noise = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % 9) as f64 - 4.0
    };
    let mut right = RgbImage::new(width, height);
    for y in 0..height {
        let yf = f64::from(y);
        for q in 0..width {
            let qf = f64::from(q);
            let front = layers.iter().rev().find_map(|l| {
                let x = l.source_of(qf);
                l.contains(x, yf).then_some(x)
            });
            let pixel = match front {
                Some(x) => bilinear_rgb(&turned, x, f64::from(y)),
                None => bilinear_rgb(&base, qf + background(yf), f64::from(y)),
            };
            let Rgb(rgb) = pixel.unwrap_or(Rgb([0, 0, 0]));
            let camera = rgb.map(|v| {
                (0.93 * f64::from(v) + 5.0 + noise())
                    .round()
                    .clamp(0.0, 255.0) as u8
            });
            right.put_pixel(q, y, Rgb(camera));
        }
    }
    std::fs::create_dir_all(&out).expect("output directory");
    left.save(out.join("left.png")).expect("write left.png");
    right.save(out.join("right.png")).expect("write right.png");
    let disparity =
        Disparity::from_values(width as usize, height as usize, values).expect("finite");
    write_pfm(&out.join("disp.pfm"), &disparity.to_pfm()).expect("write disp.pfm");
    println!("{}: {width}×{height}, disparities 8–70 px", out.display());
}
