//! `autoscaler match --whole-image`, `--geometry` and `eval --homography` on a synthetic
//! warped pair with a known homography: descriptor maps whose pixels carry a pseudo-random code
//! of the scene point they see, A the scene itself, B the scene through `H` (another size).

mod cli_support;

use std::path::Path;

use cli_support::*;

use autoscaler_tools::matching::geometry::transfer;
use autoscaler_tools::matching::linalg::{inverse, Mat3};
use autoscaler_tools::matching::DescriptorMap;
use autoscaler_tools::npy::{write_descriptors, AnyDescriptorMap};

const CHANNELS: usize = 32;

/// The ±60 code of the integer scene point `(sx, sy)` (splitmix64).
fn code(sx: i64, sy: i64, out: &mut Vec<i8>) {
    let mut state = ((sx as u64) << 32) ^ (sy as u64 & 0xFFFF_FFFF);
    for _ in 0..CHANNELS {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        out.push(if z >> 63 == 0 { 60 } else { -60 });
    }
}

/// A `width × height` map whose pixel `q` sees the scene point `round(H⁻¹·q)`.
fn warped_map(width: usize, height: usize, h: &Mat3) -> DescriptorMap<i8> {
    let h_inv = inverse(h).unwrap();
    let mut data = Vec::with_capacity(width * height * CHANNELS);
    for y in 0..height {
        for x in 0..width {
            let [sx, sy] = transfer(&h_inv, [x as f64, y as f64]).unwrap();
            code(sx.round() as i64, sy.round() as i64, &mut data);
        }
    }
    DescriptorMap::new(width, height, CHANNELS, data).unwrap()
}

/// 8° rotation, a shift and a little perspective.
fn homography() -> Mat3 {
    let (c, s) = (8f64.to_radians().cos(), 8f64.to_radians().sin());
    [[c, -s, 9.0], [s, c, 2.0], [2e-4, -1e-4, 1.0]]
}

struct Pair {
    a: String,
    b: String,
    h: String,
}

fn write_pair(dir: &Path) -> Pair {
    write_pair_sized(dir, (48, 40), (60, 52))
}

/// The pair with A of size `a` and B of size `b`.
fn write_pair_sized(dir: &Path, a: (usize, usize), b: (usize, usize)) -> Pair {
    let (size_a, size_b) = (a, b);
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let a = dir.join("a.npy");
    let b = dir.join("b.npy");
    let h = dir.join("h.txt");
    let map_a = warped_map(size_a.0, size_a.1, &identity);
    write_descriptors(&a, &AnyDescriptorMap::Int8(map_a)).unwrap();
    let map_b = warped_map(size_b.0, size_b.1, &homography());
    write_descriptors(&b, &AnyDescriptorMap::Int8(map_b)).unwrap();
    let text: String = homography()
        .iter()
        .map(|r| format!("{} {} {}\n", r[0], r[1], r[2]))
        .collect();
    std::fs::write(&h, text).unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    Pair {
        a: s(&a),
        b: s(&b),
        h: s(&h),
    }
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn whole_image_matches_score_high_against_the_true_homography() {
    let dir = tempfile::tempdir().unwrap();
    let pair = write_pair(dir.path());
    let out = dir.path().join("m.json");
    let out3 = dir.path().join("m3.json");
    let run = |out: &Path, threads: &str| {
        assert_ok(&autoscaler(&[
            "match",
            &pair.a,
            &pair.b,
            "--whole-image",
            "--step",
            "3",
            "--threads",
            threads,
            "-o",
            out.to_str().unwrap(),
        ]))
    };
    let stdout = run(&out, "1");
    assert!(stdout.contains("best match in B"), "{stdout}");
    assert!(stdout.contains("mutual nearest"), "{stdout}");
    run(&out3, "3");
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(&out3).unwrap(),
        "the thread count changes nothing"
    );
    let report: serde_json::Value = serde_json::from_str(&assert_ok(&autoscaler(&[
        "eval",
        "--matches",
        out.to_str().unwrap(),
        "--homography",
        &pair.h,
        "--json",
    ])))
    .unwrap();
    // Measured: 218 of the 224 source points are mutual matches, all within 1 px of H·p
    // (each B pixel sees a rounded scene point; mean error 0.38 px).
    let mma = report["mma"].as_array().unwrap();
    assert!(mma[0].as_f64().unwrap() >= 0.95, "{report}");
    assert_eq!(mma[3].as_f64().unwrap(), 1.0, "{report}");
    assert_eq!(report["source_points"], 16 * 14);
    let share = report["mutual_share"].as_f64().unwrap();
    assert!(share > 0.5, "{report}");
    assert_eq!(
        report["matches"].as_f64().unwrap(),
        (share * 224.0).round(),
        "{report}"
    );

    // A CSV has no stages: no mutual share, same MMA.
    let csv = dir.path().join("m.csv");
    run(&csv, "2");
    let table = assert_ok(&autoscaler(&[
        "eval",
        "--matches",
        csv.to_str().unwrap(),
        "--homography",
        &pair.h,
    ]));
    assert!(table.contains("MMA@3 (%)"), "{table}");
    assert!(!table.contains("mutual share"), "{table}");
}

#[test]
fn geometry_recovers_the_homography_and_keeps_inliers() {
    let dir = tempfile::tempdir().unwrap();
    let pair = write_pair(dir.path());
    let out = dir.path().join("m.json");
    let stdout = assert_ok(&autoscaler(&[
        "match",
        &pair.a,
        &pair.b,
        "--whole-image",
        "--step",
        "2",
        "--geometry",
        "homography",
        "-o",
        out.to_str().unwrap(),
    ]));
    assert!(stdout.contains("homography <= 3 px"), "{stdout}");
    let doc = json(&out);
    let geometry = &doc["geometry"];
    assert_eq!(geometry["kind"], "homography");
    let inliers = geometry["inliers"].as_u64().unwrap() as usize;
    assert_eq!(inliers, doc["matches"].as_array().unwrap().len());
    let matrix: Vec<Vec<f64>> = serde_json::from_value(geometry["matrix"].clone()).unwrap();
    let fitted = [
        [matrix[0][0], matrix[0][1], matrix[0][2]],
        [matrix[1][0], matrix[1][1], matrix[1][2]],
        [matrix[2][0], matrix[2][1], matrix[2][2]],
    ];
    let corner_error = [[0.0, 0.0], [47.0, 0.0], [0.0, 39.0], [47.0, 39.0]]
        .iter()
        .map(|&p| {
            let (u, v) = (
                transfer(&fitted, p).unwrap(),
                transfer(&homography(), p).unwrap(),
            );
            (u[0] - v[0]).hypot(u[1] - v[1])
        })
        .fold(0.0, f64::max);
    assert!(corner_error < 0.5, "corner error {corner_error} px");
    let report: serde_json::Value = serde_json::from_str(&assert_ok(&autoscaler(&[
        "eval",
        "--matches",
        out.to_str().unwrap(),
        "--homography",
        &pair.h,
        "--json",
    ])))
    .unwrap();
    let mean_corner = report["model_corner_error"].as_f64().unwrap();
    assert!(mean_corner <= corner_error, "{report}");

    // Too few matches for a model: an error, and no output.
    let points = dir.path().join("p.txt");
    std::fs::write(&points, "10 10\n20 20\n").unwrap();
    let none = dir.path().join("none.json");
    assert_fails_with(
        &autoscaler(&[
            "match",
            &pair.a,
            &pair.b,
            "--whole-image",
            "--points",
            points.to_str().unwrap(),
            "--geometry",
            "homography",
            "-o",
            none.to_str().unwrap(),
        ]),
        "needs at least 4 matches",
    );
    assert!(!none.exists());
}

/// MMA@3 and the number of matches of `m` against the pair's homography.
fn score(m: &Path, pair: &Pair) -> (f64, f64) {
    let report: serde_json::Value = serde_json::from_str(&assert_ok(&autoscaler(&[
        "eval",
        "--matches",
        m.to_str().unwrap(),
        "--homography",
        &pair.h,
        "--json",
    ])))
    .unwrap();
    (
        report["mma"][2].as_f64().unwrap(),
        report["matches"].as_f64().unwrap(),
    )
}

#[test]
fn coarse_to_fine_search_keeps_exhaustive_quality_for_any_thread_count() {
    // Big enough for one pooled level (over 16,384 cells).
    let dir = tempfile::tempdir().unwrap();
    let pair = write_pair_sized(dir.path(), (180, 100), (200, 120));
    let run = |search: &str, threads: &str, name: &str| {
        let out = dir.path().join(name);
        let stdout = assert_ok(&autoscaler(&[
            "match",
            &pair.a,
            &pair.b,
            "--whole-image",
            "--search",
            search,
            "--step",
            "6",
            "--threads",
            threads,
            "-o",
            out.to_str().unwrap(),
        ]));
        assert!(stdout.contains("mutual nearest"), "{stdout}");
        out
    };
    let exhaustive = run("exhaustive", "2", "e.json");
    let coarse = run("coarse-to-fine", "1", "c1.json");
    let default = dir.path().join("d.json");
    assert_ok(&autoscaler(&[
        "match",
        &pair.a,
        &pair.b,
        "--whole-image",
        "--step",
        "6",
        "-o",
        default.to_str().unwrap(),
    ]));
    for other in [run("coarse-to-fine", "3", "c3.json"), default] {
        assert_eq!(
            std::fs::read(&coarse).unwrap(),
            std::fs::read(&other).unwrap(),
            "coarse to fine is the default and the same on any thread count"
        );
    }
    let (mma_e, n_e) = score(&exhaustive, &pair);
    let (mma_c, n_c) = score(&coarse, &pair);
    assert!(mma_e >= 0.95, "exhaustive MMA@3 {mma_e}");
    // White-noise codes are the worst case for pooling (neighbouring pixels share nothing), so
    // the bound here is looser than on photos (docs/RELIABILITY.md): measured 0.945 against
    // 0.988 (326 matches against 497).
    assert!(mma_c >= mma_e - 0.05, "coarse {mma_c}, exhaustive {mma_e}");
    assert!(n_c >= 0.6 * n_e, "coarse {n_c} matches, exhaustive {n_e}");
}

#[test]
fn a_match_over_the_memory_limit_is_refused_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let pair = write_pair(dir.path());
    let out = dir.path().join("m.json");
    let o = out.to_str().unwrap();
    assert_fails_with(
        &autoscaler(&[
            "match",
            &pair.a,
            &pair.b,
            "--whole-image",
            "--max-memory",
            "100K",
            "-o",
            o,
        ]),
        "of memory, more than the limit of 100.0 KiB (--max-memory)",
    );
    assert!(!out.exists());
    // The two maps are 48·40·32 + 60·52·32 bytes (161 KiB), twice with cosine.
    assert_ok(&autoscaler(&[
        "match",
        &pair.a,
        &pair.b,
        "--whole-image",
        "--max-memory",
        "1M",
        "-o",
        o,
    ]));
    for bad in ["12Q", "0", "-5"] {
        let usage = autoscaler(&["match", &pair.a, &pair.b, "--max-memory", bad]);
        assert_eq!(usage.status.code(), Some(2), "{bad}");
    }
}

#[test]
fn progress_is_shown_on_a_pipe_only_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let pair = write_pair(dir.path());
    let run = |extra: &[&str]| {
        let mut args = vec!["match", &pair.a, &pair.b, "--whole-image"];
        args.extend_from_slice(extra);
        let out = autoscaler(&args);
        assert_ok(&out);
        String::from_utf8(out.stderr).unwrap()
    };
    let plain = run(&[]);
    assert!(!plain.contains("ETA"), "{plain}");
    let asked = run(&["--progress"]);
    assert!(
        asked.contains("matching [") && asked.contains("ETA"),
        "{asked}"
    );
    let usage = autoscaler(&["match", &pair.a, &pair.b, "-q", "--progress"]);
    assert_eq!(usage.status.code(), Some(2));
}

#[test]
fn flag_errors() {
    let dir = tempfile::tempdir().unwrap();
    let pair = write_pair(dir.path());
    assert_fails_with(
        &autoscaler(&["match", &pair.a, &pair.b, "--whole-image", "--threads", "0"]),
        "--threads must be at least 1",
    );
    let usage = autoscaler(&["match", &pair.a, &pair.b, "--whole-image", "--radius", "4"]);
    assert_eq!(usage.status.code(), Some(2));
    let usage = autoscaler(&["match", &pair.a, &pair.b, "--search", "exhaustive"]);
    assert_eq!(usage.status.code(), Some(2), "--search needs --whole-image");
    let bad_h = dir.path().join("bad.txt");
    std::fs::write(&bad_h, "1 0 0\n0 1 0\n").unwrap();
    let csv = dir.path().join("m.csv");
    assert_ok(&autoscaler(&[
        "match",
        &pair.a,
        &pair.b,
        "--whole-image",
        "-o",
        csv.to_str().unwrap(),
    ]));
    assert_fails_with(
        &autoscaler(&[
            "eval",
            "--matches",
            csv.to_str().unwrap(),
            "--homography",
            bad_h.to_str().unwrap(),
        ]),
        "9 numbers",
    );
    let usage = autoscaler(&["eval", "--flo", "x.flo", "--homography", &pair.h]);
    assert_eq!(usage.status.code(), Some(2));
}
