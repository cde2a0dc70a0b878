//! Time of `autoscaler match --whole-image` (forward search over every pixel of B, backward
//! search over every pixel of A for the mutual check) on pseudo-random int8 descriptor maps,
//! C = 32 as the shipped model, grid step 8 and 4, at 320×240 and 640×480 (`QUICK=1`: the
//! first size and step only). CPU time comes from `/proc/self/stat` (Linux), so the rate is
//! meaningful on a loaded machine too.
//!
//! `cargo run --release -p autoscaler-tools --example whole_image_bench [-- THREADS...]`
//! (thread counts, 0 = all cores; default 1 and 0)

use std::time::Instant;

use autoscaler_tools::matching::{
    grid_points, match_points, DescriptorMap, MatchOptions, Similarity,
};

fn random_map(width: usize, height: usize, channels: usize, seed: u64) -> DescriptorMap<i8> {
    let mut state = seed;
    let data = (0..width * height * channels)
        .map(|_| {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (state >> 56) as i8
        })
        .collect();
    DescriptorMap::new(width, height, channels, data).expect("consistent shape")
}

/// CPU seconds of this process so far (Linux `/proc/self/stat`, 100 ticks a second), or NaN.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the parenthesised name: utime and stime are the 12th and 13th.
    let after = stat.rsplit(')').next().unwrap_or("");
    let fields: Vec<f64> = after
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|f| f.parse().ok())
        .collect();
    fields.iter().sum::<f64>() / 100.0
}

fn main() {
    let threads: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("thread counts"))
        .collect();
    let threads = if threads.is_empty() {
        vec![1, 0]
    } else {
        threads
    };
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    println!(
        "{cores} cores; C = 32 int8, cosine, mutual; wall and CPU time of match_points (best of 3)"
    );
    println!(
        "{:<12}{:>6}{:>8}{:>10}{:>10}{:>10}{:>12}",
        "size", "step", "points", "threads", "wall s", "CPU s", "GMAC/CPU-s"
    );
    let sizes: &[(usize, usize)] = if std::env::var_os("QUICK").is_some() {
        &[(320, 240)]
    } else {
        &[(320, 240), (640, 480)]
    };
    for &(w, h) in sizes {
        let a = random_map(w, h, 32, 1);
        let b = random_map(w, h, 32, 2);
        for step in if std::env::var_os("QUICK").is_some() {
            vec![8]
        } else {
            vec![8, 4]
        } {
            let points = grid_points(w, h, step).expect("step > 0");
            for &t in &threads {
                let options = MatchOptions {
                    whole_image: true,
                    threads: t,
                    similarity: Similarity::Cosine,
                    fb_threshold: None,
                    mutual: true,
                    ..MatchOptions::default()
                };
                let (mut best, mut cpu) = (f64::INFINITY, f64::INFINITY);
                let mut backward = 0;
                for _ in 0..3 {
                    let (started, cpu_started) = (Instant::now(), cpu_seconds());
                    let result =
                        match_points(&a, &b, &points, &options, &|_| {}).expect("valid input");
                    best = best.min(started.elapsed().as_secs_f64());
                    cpu = cpu.min(cpu_seconds() - cpu_started);
                    backward = result.stages[1].remaining;
                }
                // Forward: points × W·H; backward: one search per distinct target (≤ points).
                let macs = (points.len() + backward) as f64 * (w * h) as f64 * 32.0;
                println!(
                    "{:<12}{:>6}{:>8}{:>10}{:>10.3}{:>10.2}{:>12.1}",
                    format!("{w}×{h}"),
                    step,
                    points.len(),
                    if t == 0 { cores } else { t },
                    best,
                    cpu,
                    macs / cpu / 1e9
                );
            }
        }
    }
}
