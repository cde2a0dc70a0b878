//! `autoscaler flow`: dense flow from matches on small synthetic pairs with exact flow (an
//! exact translation, a piecewise-affine field across an edge), the output formats, an end-to-
//! end run through the int8 engine, and the error cases (no output file left behind).

mod cli_support;

use std::path::Path;

use cli_support::*;

use autoscaler_tools::flow_io::{read_flo, read_kitti_flow_png, write_flo, Flow};
use image::{Rgb, RgbImage};

const W: u32 = 64;
const H: u32 = 48;

/// A textured picture with a vertical edge at x = 32: dark noise on the left, bright noise on
/// the right.
fn picture() -> RgbImage {
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    RgbImage::from_fn(W, H, |x, _| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let noise = (state % 40) as u8;
        let v = if x < 32 { 30 + noise } else { 180 + noise };
        Rgb([v, v, v])
    })
}

/// Writes `a.png`, the seeds of `field` on a grid of spacing `step` as `m.csv`, and the exact
/// field as `gt.flo`; returns the three paths as strings.
fn write_case(dir: &Path, step: usize, field: impl Fn(f32, f32) -> [f32; 2]) -> [String; 3] {
    let a = dir.join("a.png");
    picture().save(&a).unwrap();
    let mut csv = String::from("x,y,x2,y2,score\n");
    for y in (2..H as usize).step_by(step) {
        for x in (2..W as usize).step_by(step) {
            let [u, v] = field(x as f32, y as f32);
            csv += &format!("{x},{y},{},{},1\n", x as f32 + u, y as f32 + v);
        }
    }
    let m = dir.join("m.csv");
    std::fs::write(&m, csv).unwrap();
    let mut truth = Flow::new_invalid(W as usize, H as usize);
    for y in 0..H as usize {
        for x in 0..W as usize {
            truth.set(x, y, Some(field(x as f32, y as f32)));
        }
    }
    let gt = dir.join("gt.flo");
    write_flo(&gt, &truth).unwrap();
    [a, m, gt].map(|p| p.to_str().unwrap().to_string())
}

fn eval_all(flow: &str, gt: &str) -> (f64, f64) {
    let out = assert_ok(&autoscaler(&["eval", "--flo", flow, "--gt", gt, "--json"]));
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(report["coverage"], 1.0, "dense");
    (
        report["all"]["epe"].as_f64().unwrap(),
        report["all"]["fl"].as_f64().unwrap(),
    )
}

#[test]
fn an_exact_translation_is_recovered_by_every_interpolation() {
    let dir = tempfile::tempdir().unwrap();
    let [a, m, gt] = write_case(dir.path(), 5, |_, _| [2.5, -1.25]);
    for method in ["affine", "nw", "nearest"] {
        let out = dir.path().join(format!("{method}.flo"));
        let stdout = assert_ok(&autoscaler(&[
            "flow",
            &a,
            "--matches",
            &m,
            "-o",
            out.to_str().unwrap(),
            "--interpolation",
            method,
        ]));
        assert!(stdout.starts_with("seeds (matches)"), "{stdout}");
        let flow = read_flo(&out).unwrap();
        assert_eq!((flow.width(), flow.height()), (W as usize, H as usize));
        assert_eq!(flow.valid_count(), (W * H) as usize);
        for v in flow.vectors().iter().flatten() {
            assert!(
                (v[0] - 2.5).abs() < 1e-3 && (v[1] + 1.25).abs() < 1e-3,
                "{method}: {v:?}"
            );
        }
        let (epe, fl) = eval_all(out.to_str().unwrap(), &gt);
        assert!(epe < 1e-3 && fl == 0.0, "{method}: EPE {epe}");
    }
}

#[test]
fn interpolation_beats_nearest_fill_on_a_piecewise_affine_field() {
    let dir = tempfile::tempdir().unwrap();
    // Left of the edge: zoom-like affine motion; right: another motion, 5 px away.
    let field = |x: f32, y: f32| {
        if x < 32.0 {
            [2.0 + 0.06 * x, 0.05 * y]
        } else {
            [-3.0, 1.0 - 0.05 * (x - 32.0)]
        }
    };
    let [a, m, gt] = write_case(dir.path(), 6, field);
    let mut results = Vec::new();
    for method in ["affine", "nw", "nearest"] {
        let out = dir.path().join(format!("{method}.flo"));
        let out = out.to_str().unwrap();
        assert_ok(&autoscaler(&[
            "flow",
            &a,
            "--matches",
            &m,
            "-o",
            out,
            "--interpolation",
            method,
            "-q",
        ]));
        results.push(eval_all(out, &gt));
    }
    let [(la, la_fl), (nw, _), (nn, nn_fl)] = [results[0], results[1], results[2]];
    // Measured: LA 0.23, NN fill 0.31 px; K = 32 seeds reach across the edge of this small
    // picture, so the cells next to it mix both motions.
    assert!(la < 0.8 * nn, "LA EPE {la} vs NN fill {nn}");
    // NW (a weighted mean, constant per cell) flattens the affine parts: on exact seeds it
    // is worse than NN fill here (measured 0.41 px); it wins on noisy real matches
    // (tools/README.md's benchmark). Only that it is finite and bounded is checked.
    assert!(nw < 1.0, "NW EPE {nw}");
    assert!(la_fl <= nn_fl, "LA Fl {la_fl} vs NN fill {nn_fl}");
}

#[test]
fn outputs_kitti_png_and_colour_picture_and_drops_an_outlier() {
    let dir = tempfile::tempdir().unwrap();
    let [a, m, gt] = write_case(dir.path(), 5, |_, _| [1.0, 2.0]);
    // One wild match among the exact ones.
    let mut csv = std::fs::read_to_string(&m).unwrap();
    csv = csv.replacen("\n12,12,13,14,1\n", "\n12,12,40,-20,1\n", 1);
    assert!(csv.contains("12,12,40,-20"));
    std::fs::write(&m, csv).unwrap();
    let png = dir.path().join("flow.png");
    let viz = dir.path().join("viz.png");
    let stdout = assert_ok(&autoscaler(&[
        "flow",
        &a,
        "--matches",
        &m,
        "-o",
        png.to_str().unwrap(),
        "--viz",
        viz.to_str().unwrap(),
    ]));
    let dropped = stdout.lines().nth(1).unwrap();
    assert!(
        dropped.starts_with("dropped as outliers") && dropped.ends_with(" 1"),
        "{stdout}"
    );
    let flow = read_kitti_flow_png(&png).unwrap();
    assert_eq!(flow.valid_count(), (W * H) as usize);
    let (epe, _) = eval_all(png.to_str().unwrap(), &gt);
    assert!(epe < 0.02, "EPE {epe} (KITTI PNG quantises to 1/64 px)");
    // Uniform flow: one colour everywhere, the wheel's colour at full saturation.
    let picture = image::open(&viz).unwrap().to_rgb8();
    assert_eq!(picture.dimensions(), (W, H));
    assert!(picture.pixels().all(|p| p == picture.get_pixel(0, 0)));
    assert_ne!(picture.get_pixel(0, 0).0, [255, 255, 255]);
}

#[test]
fn end_to_end_on_the_int8_engine_an_identical_pair_gives_zero_flow() {
    let dir = tempfile::tempdir().unwrap();
    let image = test_image("astronaut.png");
    let image = image.to_str().unwrap();
    let out = dir.path().join("f.flo");
    let blob = random_blob().to_str().unwrap().to_string();
    let stdout = assert_ok(&autoscaler(&[
        "flow",
        image,
        image,
        "-o",
        out.to_str().unwrap(),
        "--model",
        &blob,
        "--similarity",
        "cosine",
        "--radius",
        "6",
    ]));
    assert!(stdout.starts_with("source points"), "{stdout}");
    assert!(stdout.contains("seeds (matches)"), "{stdout}");
    let flow = read_flo(&out).unwrap();
    let still = flow
        .vectors()
        .iter()
        .flatten()
        .filter(|v| v[0].hypot(v[1]) < 0.5)
        .count();
    // A random-init model: most, not all, matches are exact (measured: 88 %).
    assert!(
        still * 4 >= flow.valid_count() * 3,
        "{still} of {} pixels still",
        flow.valid_count()
    );
}

#[test]
fn bad_inputs_give_one_line_errors_and_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let [a, m, _] = write_case(dir.path(), 8, |_, _| [1.0, 0.0]);
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let before = files_in(dir.path());
    let out = p("out.flo");
    let run = |args: &[&str]| {
        let mut all = vec!["flow"];
        all.extend_from_slice(args);
        autoscaler(&all)
    };

    std::fs::write(p("empty.csv"), "x,y,x2,y2,score\n").unwrap();
    assert_fails_with(
        &run(&[&a, "--matches", &p("empty.csv"), "-o", &out]),
        "no matches",
    );
    std::fs::write(p("outside.csv"), "x,y,x2,y2\n64,3,65,3\n").unwrap();
    assert_fails_with(
        &run(&[&a, "--matches", &p("outside.csv"), "-o", &out]),
        "outside image A (64×48)",
    );
    std::fs::write(p("twice.csv"), "x,y,x2,y2\n3,3,4,3\n3,3,5,3\n").unwrap();
    assert_fails_with(
        &run(&[&a, "--matches", &p("twice.csv"), "-o", &out]),
        "two matches start from pixel (3, 3)",
    );
    std::fs::write(
        p("sized.json"),
        r#"{"width": 32, "height": 24, "stages": [], "matches": [{"x": 1, "y": 1, "x2": 2, "y2": 1, "score": 1}]}"#,
    )
    .unwrap();
    assert_fails_with(
        &run(&[&a, "--matches", &p("sized.json"), "-o", &out]),
        "the matches are for a 32×24 image A",
    );
    assert_fails_with(
        &run(&[&a, "--matches", &m, "-o", &p("out.txt")]),
        "must end in .flo or .png",
    );
    assert_fails_with(
        &run(&[&a, "--matches", &m, "-o", &p("missing/out.flo")]),
        "does not exist",
    );
    assert_fails_with(
        &run(&[&a, "--matches", &m, "-o", &out, "--tau", "0"]),
        "tau = 0 is out of range",
    );
    assert_fails_with(
        &run(&[&a, "--matches", &m, "-o", &out, "--neighbours", "0"]),
        "k = 0 is out of range",
    );
    assert_fails_with(
        &run(&[&a, "--matches", &m, "-o", &out, "--viz", &out]),
        "must end in .png",
    );
    std::fs::write(p("fake.png"), "not a picture").unwrap();
    assert_fails_with(
        &run(&[&p("fake.png"), "--matches", &m, "-o", &out]),
        "fake.png",
    );
    std::fs::write(p("a.npy"), "x").unwrap();
    assert_fails_with(
        &run(&[&p("a.npy"), &p("a.npy"), "-o", &out]),
        "flow needs pictures",
    );
    assert_fails_with(&run(&[&a, &p("nothing.png"), "-o", &out]), "nothing.png");
    // Neither B nor --matches: a usage error.
    assert_eq!(run(&[&a, "-o", &out]).status.code(), Some(2));

    let mut after = files_in(dir.path());
    after.retain(|f| !before.contains(f));
    after.sort();
    assert_eq!(
        after,
        [
            "a.npy",
            "empty.csv",
            "fake.png",
            "outside.csv",
            "sized.json",
            "twice.csv"
        ],
        "no output written"
    );
}
