//! `autoscaler match`: exact matches on crafted descriptor maps (via .npy inputs), the outputs
//! of a picture pair on the int8 engine, and the error cases.

mod cli_support;

use std::path::Path;

use cli_support::*;

use autoscaler_tools::flow_io::read_flo;
use autoscaler_tools::matching::DescriptorMap;
use autoscaler_tools::npy::{write_descriptors, AnyDescriptorMap};

/// A map whose descriptor at (x, y) is a pseudo-random ±60 vector (32 channels) of the scene
/// point `(x, y) − shift`: the true match of A's pixel p in the shifted copy is p + shift.
fn coded_map(width: usize, height: usize, shift: (i64, i64)) -> DescriptorMap<i8> {
    let channels = 32;
    let mut data = Vec::with_capacity(width * height * channels);
    for y in 0..height {
        for x in 0..width {
            let (sx, sy) = (x as i64 - shift.0, y as i64 - shift.1);
            let mut state = ((sx as u64) << 32) ^ (sy as u64 & 0xFFFF_FFFF);
            for _ in 0..channels {
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^= z >> 31;
                data.push(if z >> 63 == 0 { 60 } else { -60 });
            }
        }
    }
    DescriptorMap::new(width, height, channels, data).unwrap()
}

fn write_pair(dir: &Path) -> (String, String) {
    let a = dir.join("a.npy");
    let b = dir.join("b.npy");
    write_descriptors(&a, &AnyDescriptorMap::Int8(coded_map(24, 20, (0, 0)))).unwrap();
    write_descriptors(&b, &AnyDescriptorMap::Int8(coded_map(24, 20, (3, -2)))).unwrap();
    (
        a.to_str().unwrap().to_string(),
        b.to_str().unwrap().to_string(),
    )
}

#[test]
fn shifted_descriptors_give_exact_matches_in_every_output() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(dir.path());
    let csv = dir.path().join("m.csv");
    let json = dir.path().join("m.json");
    let flo = dir.path().join("m.flo");
    let args = |out: &Path| {
        vec![
            "match".to_string(),
            a.clone(),
            b.clone(),
            "-o".into(),
            out.to_str().unwrap().into(),
            "--step".into(),
            "4".into(),
            "--radius".into(),
            "5".into(),
            "--mutual".into(),
            "--no-subpixel".into(),
            "--flo".into(),
            flo.to_str().unwrap().into(),
        ]
    };
    let run = |out: &Path| {
        let args = args(out);
        autoscaler(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let stdout = assert_ok(&run(&csv));
    // 6 × 5 grid points (x = 1, 5, …, 21; y = 1, 5, …, 17, the grid centred in 24 × 20). The
    // 20 with x ≤ 20 and y ≥ 2 have their true match inside B; the other 10 find wrong ones:
    // 8 fail the forward-backward check, 1 fails the mutual check, and 1 — (21, 17) → (19, 18)
    // — survives, because the true source of (19, 18) is outside A too, so nothing in A beats
    // it (see `matching::tests::shifted_copy_is_recovered_exactly`).
    let expected_table = "source points                         30\n\
                          best match in window                  30\n\
                          forward-backward <= 3 px              22\n\
                          mutual nearest                        21\n";
    assert_eq!(stdout, expected_table);

    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("x,y,x2,y2,score"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 21);
    let exact: Vec<&Vec<f64>> = rows
        .iter()
        .filter(|r| r[2] - r[0] == 3.0 && r[3] - r[1] == -2.0)
        .collect();
    assert_eq!(exact.len(), 20);
    assert!(exact
        .iter()
        .all(|r| r[4] == 32.0 * 3600.0 && r[0] <= 20.0 && r[1] >= 2.0));
    let wrong: Vec<&Vec<f64>> = rows.iter().filter(|r| r[2] - r[0] != 3.0).collect();
    assert_eq!(&wrong[0][..4], &[21.0, 17.0, 19.0, 18.0]);

    let flow = read_flo(&flo).unwrap();
    assert_eq!((flow.width(), flow.height()), (24, 20));
    assert_eq!(flow.valid_count(), 21);
    assert_eq!(flow.get(5, 5), Some([3.0, -2.0]));
    assert_eq!(flow.get(21, 17), Some([-2.0, 1.0]));
    assert_eq!(flow.get(21, 5), None);
    assert_eq!(flow.get(2, 5), None);

    assert_ok(&run(&json));
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(doc["width"], 24);
    assert_eq!(doc["height"], 20);
    assert_eq!(doc["matches"].as_array().unwrap().len(), 21);
    assert_eq!(doc["stages"][3]["stage"], "mutual nearest");
    assert_eq!(doc["stages"][3]["remaining"], 21);
    assert_eq!(doc["matches"][0]["x"], 1.0);
    assert_eq!(doc["matches"][0]["x2"], 4.0);
}

#[test]
fn picture_pair_on_the_int8_engine_writes_consistent_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let image = test_image("astronaut.png");
    let image_s = image.to_str().unwrap();
    let csv = dir.path().join("m.csv");
    let viz = dir.path().join("m.png");
    let arrows = dir.path().join("arrows.png");
    let flo = dir.path().join("m.flo");
    let blob = random_blob().to_str().unwrap().to_string();
    let stdout = assert_ok(&autoscaler(&[
        "match",
        image_s,
        image_s,
        "-o",
        csv.to_str().unwrap(),
        "--viz",
        viz.to_str().unwrap(),
        "--flo",
        flo.to_str().unwrap(),
        "--step",
        "6",
        "--radius",
        "8",
        "--model",
        &blob,
    ]));
    let last: usize = stdout
        .lines()
        .last()
        .unwrap()
        .split_whitespace()
        .last()
        .unwrap()
        .parse()
        .unwrap();
    assert!(stdout.starts_with("source points"), "{stdout}");
    assert!(stdout.contains("forward-backward <= 3 px"), "{stdout}");
    let rows = std::fs::read_to_string(&csv).unwrap().lines().count() - 1;
    assert_eq!(rows, last);
    assert_eq!(read_flo(&flo).unwrap().valid_count(), rows);
    // 2 × 64 px wide: enlarged 4× (the most) towards 640 px.
    let picture = image::open(&viz).unwrap();
    assert_eq!((picture.width(), picture.height()), (512, 192));

    assert_ok(&autoscaler(&[
        "match",
        image_s,
        image_s,
        "--viz",
        arrows.to_str().unwrap(),
        "--viz-style",
        "arrows",
        "--viz-zoom",
        "1",
        "--step",
        "6",
        "--radius",
        "8",
        "--model",
        &blob,
        "--quiet",
    ]));
    let picture = image::open(&arrows).unwrap();
    assert_eq!((picture.width(), picture.height()), (64, 48));
}

#[test]
fn points_file_selects_the_sources() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(dir.path());
    let points = dir.path().join("points.txt");
    std::fs::write(&points, "# x y\n5 5\n10,12\n").unwrap();
    let csv = dir.path().join("m.csv");
    let stdout = assert_ok(&autoscaler(&[
        "match",
        &a,
        &b,
        "--points",
        points.to_str().unwrap(),
        "--radius",
        "4",
        "--no-subpixel",
        "-o",
        csv.to_str().unwrap(),
    ]));
    assert!(
        stdout.starts_with("source points                          2\n"),
        "{stdout}"
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[1..], ["5,5,8,3,115200", "10,12,13,10,115200"]);
}

#[test]
fn neighbour_support_keeps_a_coherent_shift_and_drops_lone_points() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(dir.path());
    let points = dir.path().join("points.txt");
    // A 3×3 block of sources, all moving by (3, −2), and one source on its own.
    let mut text = String::new();
    for y in 6..9 {
        for x in 6..9 {
            text.push_str(&format!("{x} {y}\n"));
        }
    }
    text.push_str("18 14\n");
    std::fs::write(&points, text).unwrap();
    let json = dir.path().join("m.json");
    let stdout = assert_ok(&autoscaler(&[
        "match",
        &a,
        &b,
        "--points",
        points.to_str().unwrap(),
        "--radius",
        "4",
        "--support",
        "8",
        "--support-radius",
        "1",
        "--no-subpixel",
        "-o",
        json.to_str().unwrap(),
    ]));
    assert!(stdout.contains("support >= 8 within 1 px"), "{stdout}");
    let document: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let matches = document["matches"].as_array().unwrap();
    // Only the block's centre has all 8 neighbours.
    assert_eq!(matches.len(), 1, "{matches:?}");
    assert_eq!(matches[0]["x"], 7.0);
    assert_eq!(matches[0]["y"], 7.0);
}

#[test]
fn error_cases_leave_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(dir.path());
    let csv = dir.path().join("m.csv");
    let csv_s = csv.to_str().unwrap();
    let blob = random_blob().to_str().unwrap().to_string();
    let astronaut = test_image("astronaut.png");
    let chelsea = test_image("chelsea.png");

    assert_fails_with(
        &autoscaler(&[
            "match",
            astronaut.to_str().unwrap(),
            chelsea.to_str().unwrap(),
            "-o",
            csv_s,
            "--model",
            &blob,
            "--geometry",
            "fundamental",
            "--quiet",
            "--min-score",
            "1e12",
        ]),
        "a fundamental needs at least 8 matches, 0 survived",
    );
    assert_fails_with(
        &autoscaler(&["match", &a, &b, "-o", csv_s, "--min-score", "1e12"]),
        "no match survived",
    );
    assert_fails_with(
        &autoscaler(&["match", &a, astronaut.to_str().unwrap(), "-o", csv_s]),
        "both be pictures or both be .npy",
    );
    assert_fails_with(
        &autoscaler(&[
            "match",
            &a,
            &b,
            "--viz",
            dir.path().join("v.png").to_str().unwrap(),
        ]),
        "--viz needs pictures",
    );
    assert_fails_with(
        &autoscaler(&[
            "match",
            &a,
            &b,
            "-o",
            dir.path().join("m.txt").to_str().unwrap(),
        ]),
        ".csv or .json",
    );
    assert_fails_with(&autoscaler(&["match", &a, &b, "--step", "0"]), "step");
    assert_fails_with(&autoscaler(&["match", &a, &b, "--ratio", "1.5"]), "ratio");
    assert_fails_with(
        &autoscaler(&["match", &a, &b, "--support", "0"]),
        "neighbour support",
    );
    assert_fails_with(
        &autoscaler(&[
            "match",
            &a,
            &b,
            "--support",
            "2",
            "--support-tolerance",
            "nan",
        ]),
        "neighbour support",
    );
    let points = dir.path().join("points.txt");
    std::fs::write(&points, "30 1\n").unwrap();
    assert_fails_with(
        &autoscaler(&["match", &a, &b, "--points", points.to_str().unwrap()]),
        "outside",
    );
    let missing = dir.path().join("missing.npy");
    assert_fails_with(
        &autoscaler(&["match", &a, missing.to_str().unwrap()]),
        "missing.npy",
    );
    let leftovers: Vec<String> = files_in(dir.path())
        .into_iter()
        .filter(|f| !["a.npy", "b.npy", "points.txt"].contains(&f.as_str()))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

/// Zero-mean, unit-norm 9×9 gray patches (edge-padded): a normalised-cross-correlation
/// descriptor, so matching by inner product is NCC matching.
fn ncc_descriptors(path: &Path) -> DescriptorMap<f32> {
    let image = image::open(path).unwrap().to_rgb8();
    let (w, h) = (image.width() as i64, image.height() as i64);
    let gray: Vec<f32> = image
        .pixels()
        .map(|p| p.0.iter().map(|&v| f32::from(v)).sum::<f32>() / 3.0)
        .collect();
    let at = |x: i64, y: i64| gray[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize];
    let mut data = Vec::with_capacity((w * h * 81) as usize);
    for y in 0..h {
        for x in 0..w {
            let patch: Vec<f32> = (-4..=4)
                .flat_map(|dy| (-4..=4).map(move |dx| (dx, dy)))
                .map(|(dx, dy)| at(x + dx, y + dy))
                .collect();
            let mean = patch.iter().sum::<f32>() / 81.0;
            let norm = patch.iter().map(|v| (v - mean).powi(2)).sum::<f32>().sqrt() + 1e-3;
            data.extend(patch.iter().map(|v| (v - mean) / norm));
        }
    }
    DescriptorMap::new(w as usize, h as usize, 81, data).unwrap()
}

/// The whole pipeline on the bundled real stereo pair, with NCC descriptors standing in for
/// a trained model: match → csv → eval against the Middlebury ground truth.
#[test]
fn bundled_pair_with_ncc_descriptors_matches_the_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let data = repo().join("examples/data");
    let a = dir.path().join("left.npy");
    let b = dir.path().join("right.npy");
    let left = ncc_descriptors(&data.join("motorcycle-left.png"));
    let right = ncc_descriptors(&data.join("motorcycle-right.png"));
    write_descriptors(&a, &AnyDescriptorMap::Float(left)).unwrap();
    write_descriptors(&b, &AnyDescriptorMap::Float(right)).unwrap();
    let csv = dir.path().join("m.csv");
    assert_ok(&autoscaler(&[
        "match",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--radius",
        "20",
        "-o",
        csv.to_str().unwrap(),
    ]));
    let gt = data.join("motorcycle-disp.pfm");
    let out = assert_ok(&autoscaler(&[
        "eval",
        "--matches",
        csv.to_str().unwrap(),
        "--gt",
        gt.to_str().unwrap(),
        "--json",
    ]));
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    let epe = report["matched"]["epe"].as_f64().unwrap();
    let within = report["matched"]["within_3px"].as_f64().unwrap();
    // Measured: 300 grid points, EPE ≈ 0.7 px, ≈ 95 % within 3 px; a sign or axis mistake
    // anywhere (disparity convention, flow direction, row order of the PFM) breaks this.
    assert!(epe < 1.2, "EPE {epe}");
    assert!(within > 0.9, "within 3 px {within}");
    assert!(
        report["predicted_pixels"].as_u64().unwrap() > 150,
        "{report}"
    );
}

#[test]
fn float_reference_path_and_dtype_mismatch() {
    let dir = tempfile::tempdir().unwrap();
    let image = test_image("coffee.png");
    let image_s = image.to_str().unwrap();
    let (weights, _) = random_float("random-single-c8");
    let csv = dir.path().join("m.csv");
    let stdout = assert_ok(&autoscaler(&[
        "match",
        image_s,
        image_s,
        "--float",
        "--weights",
        weights.to_str().unwrap(),
        "--radius",
        "6",
        "--no-fb",
        "-o",
        csv.to_str().unwrap(),
    ]));
    // 37 × 29 with step 8: x = 2, 10, 18, 26, 34 and y = 2, 10, 18, 26 (centred grid).
    assert!(
        stdout.starts_with("source points                         20\n"),
        "{stdout}"
    );
    assert_eq!(std::fs::read_to_string(&csv).unwrap().lines().count(), 21);

    let (a, _) = write_pair(dir.path());
    let float = dir.path().join("f.npy");
    let map = DescriptorMap::new(24, 20, 32, vec![0.5f32; 24 * 20 * 32]).unwrap();
    write_descriptors(&float, &AnyDescriptorMap::Float(map)).unwrap();
    assert_fails_with(
        &autoscaler(&["match", &a, float.to_str().unwrap()]),
        "different dtypes",
    );
}
