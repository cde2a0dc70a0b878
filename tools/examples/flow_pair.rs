//! A synthetic flow pair with exact ground truth from one photo, for `autoscaler flow` and
//! `autoscaler eval` (tools/scripts/flow_benchmark.sh).
//!
//! `cargo run --release -p autoscaler-tools --example flow_pair -- PHOTO OUT_DIR MOTION [W H]`
//! writes `OUT_DIR/a.png`, `OUT_DIR/b.png` and `OUT_DIR/gt.flo` (the flow A → B, valid where
//! `p + u(p)` lies inside B). A is the photo centre-cropped to W:H and resized to W×H (default
//! 320×240); B is sampled bilinearly from it (black outside). MOTION is one of
//! - `translation`: every pixel moves by (6.5, −3.25);
//! - `homography`: zoom 1.06 and a 4° rotation about the centre, a shift (5, 3) and a slight
//!   perspective term;
//! - `piecewise`: the background zooms by 1.04 about the centre and shifts by (−5, 2); two
//!   elliptical foreground layers, cut from the photo turned by 180° (other texture), move by
//!   (14, 6) and (−10, −8) over it, the second in front. Background pixels they cover in B keep
//!   their true (occluded) motion in the ground truth.

use std::path::PathBuf;

use autoscaler_tools::flow_io::{write_flo, Flow};
use autoscaler_tools::matching::geometry::transfer;
use autoscaler_tools::matching::linalg::{inverse, Mat3};
use autoscaler_tools::resample::bilinear_rgb;
use image::{Rgb, RgbImage};

/// `T(c)·Z·R·T(−c)` plus a shift and a perspective row: zoom `s` and rotation `deg` about
/// the centre `c`.
fn similarity_about(c: [f64; 2], s: f64, deg: f64, shift: [f64; 2], persp: [f64; 2]) -> Mat3 {
    let (cos, sin) = (deg.to_radians().cos() * s, deg.to_radians().sin() * s);
    let tx = c[0] - cos * c[0] + sin * c[1] + shift[0];
    let ty = c[1] - sin * c[0] - cos * c[1] + shift[1];
    [[cos, -sin, tx], [sin, cos, ty], [persp[0], persp[1], 1.0]]
}

/// A foreground layer: an ellipse in A (centre, radii) moving by `shift`.
struct Layer {
    centre: [f64; 2],
    radii: [f64; 2],
    shift: [f64; 2],
}

impl Layer {
    fn contains(&self, x: f64, y: f64) -> bool {
        let dx = (x - self.centre[0]) / self.radii[0];
        let dy = (y - self.centre[1]) / self.radii[1];
        dx * dx + dy * dy <= 1.0
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        eprintln!("usage: flow_pair PHOTO OUT_DIR translation|homography|piecewise [W H]");
        std::process::exit(2);
    }
    let photo = PathBuf::from(&args[0]);
    let out = PathBuf::from(&args[1]);
    let motion = args[2].as_str();
    let width: u32 = args.get(3).map_or(320, |a| a.parse().expect("width"));
    let height: u32 = args.get(4).map_or(240, |a| a.parse().expect("height"));
    let source = image::open(&photo).expect("photo").to_rgb8();
    // Centre crop to the W:H aspect, then resize.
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
    let centre = [(w - 1.0) / 2.0, (h - 1.0) / 2.0];
    let (background, layers): (Mat3, Vec<Layer>) = match motion {
        "translation" => (
            similarity_about(centre, 1.0, 0.0, [6.5, -3.25], [0.0, 0.0]),
            Vec::new(),
        ),
        "homography" => (
            similarity_about(centre, 1.06, 4.0, [5.0, 3.0], [2e-5, -1e-5]),
            Vec::new(),
        ),
        "piecewise" => (
            similarity_about(centre, 1.04, 0.0, [-5.0, 2.0], [0.0, 0.0]),
            vec![
                Layer {
                    centre: [0.3 * w, 0.4 * h],
                    radii: [0.16 * w, 0.2 * h],
                    shift: [14.0, 6.0],
                },
                Layer {
                    centre: [0.68 * w, 0.62 * h],
                    radii: [0.14 * w, 0.16 * h],
                    shift: [-10.0, -8.0],
                },
            ],
        ),
        other => {
            eprintln!("unknown motion {other:?}: translation, homography or piecewise");
            std::process::exit(2);
        }
    };
    let background_inverse = inverse(&background).expect("invertible");
    // The topmost layer of A at (x, y), if any (later layers are in front).
    let layer_at = |x: f64, y: f64| layers.iter().rposition(|l| l.contains(x, y));
    let mut a = base.clone();
    let mut truth = Flow::new_invalid(width as usize, height as usize);
    for y in 0..height {
        for x in 0..width {
            let (xf, yf) = (f64::from(x), f64::from(y));
            let target = match layer_at(xf, yf) {
                Some(i) => {
                    a.put_pixel(x, y, *turned.get_pixel(x, y));
                    [xf + layers[i].shift[0], yf + layers[i].shift[1]]
                }
                None => transfer(&background, [xf, yf]).expect("finite"),
            };
            if target[0] >= 0.0 && target[1] >= 0.0 && target[0] <= w - 1.0 && target[1] <= h - 1.0
            {
                truth.set(
                    x as usize,
                    y as usize,
                    Some([(target[0] - xf) as f32, (target[1] - yf) as f32]),
                );
            }
        }
    }
    let mut b = RgbImage::new(width, height);
    for (x, y, pixel) in b.enumerate_pixels_mut() {
        let (xf, yf) = (f64::from(x), f64::from(y));
        // The front-most layer whose moved ellipse covers (x, y), else the background.
        let front = layers
            .iter()
            .rposition(|l| l.contains(xf - l.shift[0], yf - l.shift[1]));
        *pixel = match front {
            Some(i) => bilinear_rgb(&turned, xf - layers[i].shift[0], yf - layers[i].shift[1]),
            None => transfer(&background_inverse, [xf, yf])
                .and_then(|p| bilinear_rgb(&base, p[0], p[1])),
        }
        .unwrap_or(Rgb([0, 0, 0]));
    }
    std::fs::create_dir_all(&out).expect("output directory");
    a.save(out.join("a.png")).expect("write a.png");
    b.save(out.join("b.png")).expect("write b.png");
    write_flo(&out.join("gt.flo"), &truth).expect("write gt.flo");
    println!(
        "{}: {width}×{height}, {motion}, {} valid GT pixels",
        out.display(),
        truth.valid_count()
    );
}
