//! A planar test pair with a known homography from one photo: A is the photo resized to
//! W×H; B is the same plane seen after the camera orbits it by an angle about the vertical
//! axis through its centre (pinhole, focal length = W), bilinear, black outside.
//!
//! `cargo run --release -p autoscaler-tools --example warp_pair -- PHOTO OUT_DIR [DEGREES]
//! [W H]` writes `OUT_DIR/a.png`, `OUT_DIR/b.png` and `OUT_DIR/h.txt` (A → B, row-major), for
//! `autoscaler match … --geometry homography` and `autoscaler eval --homography`.

use std::path::PathBuf;

use autoscaler_tools::matching::geometry::transfer;
use autoscaler_tools::matching::linalg::{inverse, mul, Mat3};
use autoscaler_tools::resample::bilinear_rgb;
use image::{Rgb, RgbImage};

/// `H = K·[r₁ r₂ t₂]·(K·[e₁ e₂ t₁])⁻¹` for the plane Z = 0 at distance `d` in front of camera 1
/// and rotated by `degrees` about its vertical axis for camera 2.
fn orbit_homography(width: f64, height: f64, degrees: f64) -> Mat3 {
    let f = width;
    let k = [
        [f, 0.0, width / 2.0],
        [0.0, f, height / 2.0],
        [0.0, 0.0, 1.0],
    ];
    let d = 1.0;
    let (c, s) = (degrees.to_radians().cos(), degrees.to_radians().sin());
    // Columns: r₁ = (c, 0, −s), r₂ = (0, 1, 0), t = (0, 0, d).
    let view2 = [[c, 0.0, 0.0], [0.0, 1.0, 0.0], [-s, 0.0, d]];
    let view1 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, d]];
    let h = mul(
        &mul(&k, &view2),
        &inverse(&mul(&k, &view1)).expect("invertible"),
    );
    h.map(|row| row.map(|v| v / h[2][2]))
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: warp_pair PHOTO OUT_DIR [DEGREES] [W H]");
        std::process::exit(2);
    }
    let photo = PathBuf::from(&args[0]);
    let out = PathBuf::from(&args[1]);
    let degrees: f64 = args.get(2).map_or(40.0, |a| a.parse().expect("degrees"));
    let width: u32 = args.get(3).map_or(400, |a| a.parse().expect("width"));
    let height: u32 = args.get(4).map_or(320, |a| a.parse().expect("height"));
    let source = image::open(&photo).expect("photo").to_rgb8();
    let a = image::imageops::resize(
        &source,
        width,
        height,
        image::imageops::FilterType::Lanczos3,
    );
    let h = orbit_homography(f64::from(width), f64::from(height), degrees);
    let h_inv = inverse(&h).expect("invertible");
    let mut b = RgbImage::new(width, height);
    for (x, y, pixel) in b.enumerate_pixels_mut() {
        if let Some(p) = transfer(&h_inv, [f64::from(x), f64::from(y)]) {
            *pixel = bilinear_rgb(&a, p[0], p[1]).unwrap_or(Rgb([0, 0, 0]));
        }
    }
    std::fs::create_dir_all(&out).expect("output directory");
    a.save(out.join("a.png")).expect("write a.png");
    b.save(out.join("b.png")).expect("write b.png");
    let text: String = h
        .iter()
        .map(|r| format!("{:.12e} {:.12e} {:.12e}\n", r[0], r[1], r[2]))
        .collect();
    std::fs::write(out.join("h.txt"), text).expect("write h.txt");
    println!(
        "{}: {width}×{height}, {degrees}° orbit, H = {h:?}",
        out.display()
    );
}
