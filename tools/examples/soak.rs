//! Soak of the `autoscaler` CLI (issue 41 item 3): `extract`, `match` and `flow` over a
//! thousand generated pictures, each run checked for a clean outcome.
//!
//! ```sh
//! cargo build --release -p autoscaler-tools --bin autoscaler --example soak
//! nice -n 10 target/release/examples/soak [--runs 1000] [--seed 41] [--large 6]
//!     [--bin target/release/autoscaler] [--work DIR] [--keep]
//! ```
//!
//! Run `i` draws, from `--seed` and `i` alone (SplitMix64), a picture A and a copy B shifted by
//! a few pixels (the same texture function sampled at an offset): width and height each
//! log-uniform in 1..=4000 and 1..=3000 (about half of them odd), at most `--large` pictures
//! above 2 MP (a draw beyond that is drawn again); a format among 8-bit PNG gray, gray+alpha,
//! RGB, RGBA, 16-bit PNG gray and RGB (refused by the CLI) and JPEG gray and RGB; or, one run in
//! eight, a broken A: zero bytes, truncated PNG or JPEG, random bytes, text named `.png`, a PNG
//! named `.jpg`, a PNG header claiming 100000×100000 or 0 columns, a JPEG header claiming
//! 65500×65500, a PNG claiming 20000×10000 with one row of data, a missing file, a folder.
//! Even runs use the embedded model, odd runs `model-weights/autoscaler-mcu-c32.asq`.
//!
//! Each run works in a fresh folder and runs `extract A` (odd `--tile`, `--threads`,
//! `--attention` sometimes), then `match` (from the pictures, or for pictures above 0.5 MP
//! from the `.npy` maps of `extract A` and `extract B`; odd `--step`, `--radius`, filters,
//! `--whole-image` with either search, `--geometry`, a tiny `--max-memory` now and then; `-o`
//! CSV or JSON, `--flo`, `--viz`), then `flow` (from `match`'s matches when it wrote them,
//! else from the pictures; every interpolation, odd `--neighbours` and so on; `.flo` or KITTI
//! `.png`, `--viz`). Every command must either exit 0 with each output it was asked for present
//! and readable (decoded and its size checked), or exit 1 with stderr exactly one line
//! `autoscaler: …` (with `--progress`, where progress lines come first, the last line); never a
//! signal, a panic (`panicked at`), a usage error (exit 2: the soak only passes valid flags), a
//! hang (`--timeout`, default 600 s) — and its folder must never hold a temporary
//! `.autoscaler-*.tmp`, a file nobody asked for, or an output of a failed command.
//!
//! `soak --memory [--cycles 8] [--work DIR] [--adaptive-malloc]` is the in-process half: one
//! process repeats a fixed cycle of pictures (1×1 to 2449×1633, every readable format, both
//! models, odd engine strides) through the library — `autoscaler_tools::cli::run` on parsed
//! command lines for `extract`, `match` and `flow` (the CLI's own code, files and all, with
//! failing inputs too), and `autoscaler::extract_into` on an `ImageView` whose rows are an odd
//! number of bytes apart — and samples its resident memory (`/proc/self/statm`) after every
//! call, and at the end of a cycle after `malloc_trim(0)`, with the live heap (glibc's
//! `mallinfo2`: bytes handed out and not freed). glibc's mmap threshold is pinned at 1 MiB
//! (`mallopt`) unless `--adaptive-malloc`: left adaptive, freed memory stays resident in steps
//! (docs/RELIABILITY.md, "Soak"). The first two cycles are warm-up; it fails if the live heap
//! at the end of a later cycle exceeds that at the end of the warm-up by more than 1 % or
//! 1 MiB (a leak), or the trimmed resident memory by more than 1 % or 4 MiB, whichever is
//! larger.
//!
//! Wall time and peak resident memory (`ru_maxrss`) of every command come from `wait4`. Prints
//! a summary table, the failure messages by kind and the slowest and largest commands; exits 1
//! on any violation (each printed with its command line and stderr). Writes only under `--work`
//! (default: a temporary folder, removed at the end unless `--keep`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use autoscaler_tools::flow_io::{read_flo, read_kitti_flow_png};
use autoscaler_tools::identity::read_identified;
use autoscaler_tools::matching::read_matches_document;
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};

/// SplitMix64.
struct Rng(u64);

impl Rng {
    fn new(seed: u64, stream: u64) -> Rng {
        let mut rng = Rng(seed ^ stream.wrapping_mul(0xA076_1D64_78BD_642F));
        rng.next();
        rng
    }
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }
    fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
    /// Log-uniform integer in `1..=max`.
    fn log_uniform(&mut self, max: usize) -> usize {
        ((self.unit() * (max as f64 + 1.0).ln()).exp().floor() as usize).clamp(1, max)
    }
}

/// A hash of integer coordinates in [0, 1).
fn hash2(x: i64, y: i64, salt: u64) -> f32 {
    let mut z = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ salt;
    z = (z ^ (z >> 29)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z ^= z >> 32;
    (z & 0xFFFF) as f32 / 65536.0
}

/// Bilinear value noise with cells of `cell` pixels.
fn value_noise(x: i64, y: i64, cell: i64, salt: u64) -> f32 {
    let (cx, cy) = (x.div_euclid(cell), y.div_euclid(cell));
    let (fx, fy) = (
        x.rem_euclid(cell) as f32 / cell as f32,
        y.rem_euclid(cell) as f32 / cell as f32,
    );
    let top = hash2(cx, cy, salt) * (1.0 - fx) + hash2(cx + 1, cy, salt) * fx;
    let bottom = hash2(cx, cy + 1, salt) * (1.0 - fx) + hash2(cx + 1, cy + 1, salt) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// The texture at integer pixel `(x, y)`, channel `c`: in [0, 1].
fn texture(x: i64, y: i64, c: u64, salt: u64) -> f32 {
    let s = salt.wrapping_add(c.wrapping_mul(0x1234_5678_9ABC));
    0.5 * value_noise(x, y, 23, s) + 0.3 * value_noise(x, y, 7, s ^ 1) + 0.2 * hash2(x, y, s ^ 2)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    PngGray,
    PngGrayAlpha,
    PngRgb,
    PngRgba,
    PngGray16,
    PngRgb16,
    JpegGray,
    JpegRgb,
}

impl Format {
    fn extension(self) -> &'static str {
        match self {
            Format::JpegGray | Format::JpegRgb => "jpg",
            _ => "png",
        }
    }
    fn name(self) -> &'static str {
        match self {
            Format::PngGray => "png-gray",
            Format::PngGrayAlpha => "png-gray-alpha",
            Format::PngRgb => "png-rgb",
            Format::PngRgba => "png-rgba",
            Format::PngGray16 => "png-gray16",
            Format::PngRgb16 => "png-rgb16",
            Format::JpegGray => "jpeg-gray",
            Format::JpegRgb => "jpeg-rgb",
        }
    }
    /// Whether the CLI reads it (8-bit only).
    fn readable(self) -> bool {
        !matches!(self, Format::PngGray16 | Format::PngRgb16)
    }
}

/// Encodes the texture over `[ox, ox + w) × [oy, oy + h)` in `format`.
fn encode_picture(format: Format, w: usize, h: usize, ox: i64, oy: i64, salt: u64) -> Vec<u8> {
    let (channels, wide, colour) = match format {
        Format::PngGray | Format::JpegGray => (1, false, ExtendedColorType::L8),
        Format::PngGrayAlpha => (2, false, ExtendedColorType::La8),
        Format::PngRgb | Format::JpegRgb => (3, false, ExtendedColorType::Rgb8),
        Format::PngRgba => (4, false, ExtendedColorType::Rgba8),
        Format::PngGray16 => (1, true, ExtendedColorType::L16),
        Format::PngRgb16 => (3, true, ExtendedColorType::Rgb16),
    };
    let bytes_per_sample = if wide { 2 } else { 1 };
    let mut raw = Vec::with_capacity(w * h * channels * bytes_per_sample);
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            for c in 0..channels as u64 {
                let v = if channels == 2 && c == 1 || channels == 4 && c == 3 {
                    0.75 + 0.25 * hash2(x + ox, y + oy, salt ^ 77)
                } else {
                    texture(x + ox, y + oy, c, salt)
                };
                if wide {
                    raw.extend_from_slice(&((v * 65535.0) as u16).to_be_bytes());
                } else {
                    raw.push((v * 255.0) as u8);
                }
            }
        }
    }
    if wide {
        // PngEncoder takes 16-bit samples in native order.
        for pair in raw.chunks_exact_mut(2) {
            let v = u16::from_be_bytes([pair[0], pair[1]]);
            pair.copy_from_slice(&v.to_ne_bytes());
        }
    }
    let mut out = Vec::new();
    let (w32, h32) = (w as u32, h as u32);
    match format {
        Format::JpegGray | Format::JpegRgb => JpegEncoder::new_with_quality(&mut out, 90)
            .write_image(&raw, w32, h32, colour)
            .expect("jpeg"),
        _ => PngEncoder::new(&mut out)
            .write_image(&raw, w32, h32, colour)
            .expect("png"),
    }
    out
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut body = kind.to_vec();
    body.extend_from_slice(data);
    out.extend_from_slice(&body);
    out.extend_from_slice(&crc32(&body).to_be_bytes());
}

/// A PNG whose header claims `w × h` 8-bit gray, with `idat` as its (too short) data.
fn png_with_header(w: u32, h: u32, idat: &[u8]) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
    png_chunk(&mut out, b"IHDR", &ihdr);
    png_chunk(&mut out, b"IDAT", idat);
    png_chunk(&mut out, b"IEND", &[]);
    out
}

/// Zlib stream (stored blocks) of `data`.
fn zlib_stored(data: &[u8]) -> Vec<u8> {
    let mut out = vec![0x78, 0x01];
    let chunks: Vec<&[u8]> = data.chunks(65535).collect();
    for (i, chunk) in chunks.iter().enumerate() {
        out.push(u8::from(i + 1 == chunks.len()));
        let len = chunk.len() as u16;
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&(!len).to_le_bytes());
        out.extend_from_slice(chunk);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &byte in data {
        a = (a + u32::from(byte)) % 65521;
        b = (b + a) % 65521;
    }
    out.extend_from_slice(&((b << 16) | a).to_be_bytes());
    out
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Broken {
    Empty,
    TruncatedPng,
    TruncatedJpeg,
    Garbage,
    TextAsPng,
    PngNamedJpg,
    HugePngHeader,
    ZeroWidthPng,
    HugeJpegHeader,
    BigPngOneRow,
    Missing,
    Folder,
}

const BROKEN: [Broken; 12] = [
    Broken::Empty,
    Broken::TruncatedPng,
    Broken::TruncatedJpeg,
    Broken::Garbage,
    Broken::TextAsPng,
    Broken::PngNamedJpg,
    Broken::HugePngHeader,
    Broken::ZeroWidthPng,
    Broken::HugeJpegHeader,
    Broken::BigPngOneRow,
    Broken::Missing,
    Broken::Folder,
];

/// Writes the broken A of `kind` into `dir`; returns its path.
fn write_broken(kind: Broken, dir: &Path, rng: &mut Rng, salt: u64) -> PathBuf {
    let small = |format| encode_picture(format, 37, 29, 0, 0, salt);
    let (name, bytes): (&str, Option<Vec<u8>>) = match kind {
        Broken::Empty => ("a.png", Some(Vec::new())),
        Broken::TruncatedPng => {
            let full = small(Format::PngRgb);
            let cut = 1 + rng.below(full.len() - 13);
            ("a.png", Some(full[..cut].to_vec()))
        }
        Broken::TruncatedJpeg => {
            let full = small(Format::JpegRgb);
            let cut = 1 + rng.below(full.len() - 3);
            ("a.jpg", Some(full[..cut].to_vec()))
        }
        Broken::Garbage => {
            let n = 1 + rng.below(4096);
            ("a.png", Some((0..n).map(|_| rng.next() as u8).collect()))
        }
        Broken::TextAsPng => ("a.png", Some(b"this is not a picture\n".to_vec())),
        Broken::PngNamedJpg => ("a.jpg", Some(small(Format::PngGray))),
        Broken::HugePngHeader => (
            "a.png",
            Some(png_with_header(100_000, 100_000, &zlib_stored(&[0; 64]))),
        ),
        Broken::ZeroWidthPng => ("a.png", Some(png_with_header(0, 17, &zlib_stored(&[0])))),
        Broken::HugeJpegHeader => {
            let mut jpeg = small(Format::JpegGray);
            // The SOF0 marker: FF C0, length, precision, height, width.
            let at = jpeg
                .windows(2)
                .position(|w| w == [0xFF, 0xC0])
                .expect("baseline JPEG");
            jpeg[at + 5..at + 9].copy_from_slice(&[0xFF, 0xDC, 0xFF, 0xDC]);
            ("a.jpg", Some(jpeg))
        }
        Broken::BigPngOneRow => (
            "a.png",
            Some(png_with_header(20_000, 10_000, &zlib_stored(&[0; 20_001]))),
        ),
        Broken::Missing => ("a.png", None),
        Broken::Folder => {
            std::fs::create_dir_all(dir.join("a.png")).expect("folder");
            ("a.png", None)
        }
    };
    let path = dir.join(name);
    if let Some(bytes) = bytes {
        std::fs::write(&path, bytes).expect("write input");
    }
    path
}

/// What a command is asked to write, and how to check it.
#[derive(Debug, Clone)]
enum Output {
    /// A descriptor map of `w × h` (with its sidecar).
    Npy(PathBuf, usize, usize),
    /// A PNG picture (any size).
    Png(PathBuf),
    /// A matches file of A of `w × h`.
    Matches(PathBuf, usize, usize),
    /// A flow of `w × h` (.flo or KITTI .png).
    Flow(PathBuf, usize, usize),
}

impl Output {
    fn paths(&self) -> Vec<PathBuf> {
        match self {
            Output::Npy(p, ..) => vec![p.clone(), PathBuf::from(format!("{}.json", p.display()))],
            Output::Png(p) | Output::Matches(p, ..) | Output::Flow(p, ..) => vec![p.clone()],
        }
    }

    /// Reads the output back; `Err` says what is wrong.
    fn check(&self) -> Result<(), String> {
        match self {
            Output::Npy(p, w, h) => {
                let (map, _) = read_identified(p).map_err(|e| e.to_string())?;
                let (mw, mh, _) = map.shape();
                if (mw, mh) != (*w, *h) {
                    return Err(format!("{}: map {mw}×{mh}, picture {w}×{h}", p.display()));
                }
                let sidecar = std::fs::read_to_string(format!("{}.json", p.display()))
                    .map_err(|e| format!("sidecar: {e}"))?;
                serde_json::from_str::<serde_json::Value>(&sidecar)
                    .map_err(|e| format!("sidecar: {e}"))?;
            }
            Output::Png(p) => {
                image::open(p).map_err(|e| format!("{}: {e}", p.display()))?;
            }
            Output::Matches(p, w, h) => {
                let doc = read_matches_document(p).map_err(|e| e.to_string())?;
                if doc.matches.is_empty() {
                    return Err(format!("{}: no match", p.display()));
                }
                for m in &doc.matches {
                    if m.x < 0.0 || m.y < 0.0 || m.x >= *w as f32 || m.y >= *h as f32 {
                        return Err(format!(
                            "{}: source ({}, {}) outside A",
                            p.display(),
                            m.x,
                            m.y
                        ));
                    }
                }
            }
            Output::Flow(p, w, h) => {
                let flow = if p.extension().is_some_and(|e| e == "png") {
                    read_kitti_flow_png(p)
                } else {
                    read_flo(p)
                }
                .map_err(|e| e.to_string())?;
                if (flow.width(), flow.height()) != (*w, *h) {
                    return Err(format!(
                        "{}: flow {}×{}, picture {w}×{h}",
                        p.display(),
                        flow.width(),
                        flow.height()
                    ));
                }
            }
        }
        Ok(())
    }
}

/// One command of a run.
struct Step {
    name: &'static str,
    args: Vec<String>,
    outputs: Vec<Output>,
    /// Whether `--progress` is on (stderr may then carry progress lines before the error).
    progress: bool,
}

/// What became of one command.
struct Outcome {
    status: Option<i32>,
    signal: Option<i32>,
    timed_out: bool,
    stderr: String,
    wall: f64,
    max_rss: u64,
}

fn run_command(bin: &Path, args: &[String], log: &Path, timeout: Duration) -> Outcome {
    let stderr_file = std::fs::File::create(log).expect("stderr log");
    let started = Instant::now();
    // Reaped by `wait4` below, not `Child::wait`: it also gives the child's peak memory.
    #[allow(clippy::zombie_processes)]
    let child = Command::new(bin)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr_file)
        .spawn()
        .expect("spawn the CLI");
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value, filled in by wait4.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let mut timed_out = false;
    loop {
        // SAFETY: pid is our child, status and usage are valid for writes.
        let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
        if r == pid {
            break;
        }
        assert!(r == 0, "wait4: {}", std::io::Error::last_os_error());
        if !timed_out && started.elapsed() > timeout {
            timed_out = true;
            // SAFETY: sending a signal to our own child.
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let wall = started.elapsed().as_secs_f64();
    let stderr = String::from_utf8_lossy(&std::fs::read(log).unwrap_or_default()).into_owned();
    let (exited, signalled) = (libc::WIFEXITED(status), libc::WIFSIGNALED(status));
    Outcome {
        status: exited.then(|| libc::WEXITSTATUS(status)),
        signal: signalled.then(|| libc::WTERMSIG(status)),
        timed_out,
        stderr,
        wall,
        max_rss: usage.ru_maxrss as u64 * 1024,
    }
}

/// Files in `dir` (names), sorted.
fn listing(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .filter_map(Result::ok)
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

fn s(v: impl ToString) -> String {
    v.to_string()
}

/// The picture of one run.
struct Picture {
    a: PathBuf,
    b: PathBuf,
    w: usize,
    h: usize,
    /// A is readable (a valid 8-bit picture).
    readable: bool,
    label: String,
}

#[derive(Default)]
struct Tally {
    commands: usize,
    successes: usize,
    one_line_failures: usize,
    panics: usize,
    multi_line: usize,
    signals: usize,
    usage: usize,
    timeouts: usize,
    partial: usize,
    unreadable: usize,
    max_rss: u64,
    max_rss_what: String,
    total_wall: f64,
    violations: Vec<String>,
    messages: BTreeMap<String, usize>,
    per_command: BTreeMap<&'static str, (usize, usize, f64, u64)>,
    slowest: Vec<(f64, String)>,
}

/// The kind of a failure message: its text with paths, numbers and quoted parts elided.
fn message_kind(line: &str, work: &Path) -> String {
    let line = line.replace(&work.display().to_string(), "…");
    let mut out = String::new();
    let mut last_digit = false;
    for c in line.chars() {
        if c.is_ascii_digit() {
            if !last_digit {
                out.push('#');
            }
            last_digit = true;
        } else {
            last_digit = false;
            out.push(c);
        }
    }
    let out: String = out
        .split_whitespace()
        .map(|w| if w.starts_with('…') { "PATH" } else { w })
        .collect::<Vec<_>>()
        .join(" ");
    out.chars().take(110).collect()
}

struct Soak {
    bin: PathBuf,
    work: PathBuf,
    mcu: PathBuf,
    timeout: Duration,
    tally: Tally,
}

impl Soak {
    /// Runs `step` in `out` (whose files before it are `before`) and checks it; returns
    /// whether it succeeded.
    fn check_step(&mut self, run: usize, step: &Step, out: &Path) -> bool {
        let before = listing(out);
        let log = self.work.join(format!("run-{run:04}-{}.stderr", step.name));
        let o = run_command(&self.bin, &step.args, &log, self.timeout);
        let _ = std::fs::remove_file(&log);
        let t = &mut self.tally;
        t.commands += 1;
        t.total_wall += o.wall;
        let line = format!("{} {}", self.bin.display(), step.args.join(" "));
        if o.max_rss > t.max_rss {
            t.max_rss = o.max_rss;
            t.max_rss_what = line.clone();
        }
        t.slowest.push((o.wall, line.clone()));
        let entry = t.per_command.entry(step.name).or_default();
        entry.0 += 1;
        entry.2 += o.wall;
        entry.3 = entry.3.max(o.max_rss);
        let mut problems = Vec::new();
        if o.stderr.contains("panicked at") || o.stderr.contains("stack backtrace") {
            t.panics += 1;
            problems.push("panic".to_string());
        }
        let after = listing(out);
        let expected: Vec<String> = step
            .outputs
            .iter()
            .flat_map(Output::paths)
            .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .collect();
        if after
            .iter()
            .any(|n| n.contains(".autoscaler-") || n.ends_with(".tmp"))
        {
            t.partial += 1;
            problems.push(format!("temporary file left: {after:?}"));
        }
        let succeeded = o.status == Some(0) && !o.timed_out;
        if let Some(signal) = o.signal {
            if o.timed_out {
                t.timeouts += 1;
                problems.push(format!("no end within {:?}", self.timeout));
            } else {
                t.signals += 1;
                problems.push(format!("killed by signal {signal}"));
            }
        } else if succeeded {
            t.successes += 1;
            entry.1 += 1;
            let mut want: Vec<String> = before.clone();
            want.extend(expected.iter().cloned());
            want.sort();
            want.dedup();
            if after != want {
                t.partial += 1;
                problems.push(format!("files {after:?}, expected {want:?}"));
            }
            for output in &step.outputs {
                if let Err(e) = output.check() {
                    t.unreadable += 1;
                    problems.push(format!("unreadable output: {e}"));
                }
            }
        } else {
            let lines: Vec<&str> = o.stderr.lines().collect();
            let last = lines.last().copied().unwrap_or("");
            let one_line = if step.progress {
                last.starts_with("autoscaler: ")
                    && lines
                        .iter()
                        .filter(|l| l.starts_with("autoscaler: "))
                        .count()
                        == 1
            } else {
                lines.len() == 1 && last.starts_with("autoscaler: ")
            };
            if o.status == Some(2) {
                t.usage += 1;
                problems.push("usage error (exit 2)".into());
            } else if one_line && o.status == Some(1) {
                t.one_line_failures += 1;
                *t.messages
                    .entry(format!("{}: {}", step.name, message_kind(last, &self.work)))
                    .or_default() += 1;
            } else {
                t.multi_line += 1;
                problems.push(format!(
                    "exit {:?} with {} lines of stderr",
                    o.status,
                    lines.len()
                ));
            }
            if after != before {
                t.partial += 1;
                problems.push(format!(
                    "failed, but files changed: {before:?} -> {after:?}"
                ));
            }
        }
        if !problems.is_empty() {
            let report = format!(
                "run {run} {}: {}\n    {line}\n    stderr: {}",
                step.name,
                problems.join("; "),
                o.stderr.trim().replace('\n', "\n            ")
            );
            eprintln!("VIOLATION {report}");
            t.violations.push(report);
        }
        succeeded
    }

    fn picture(
        &mut self,
        run: usize,
        rng: &mut Rng,
        dir: &Path,
        large: &mut usize,
        max_large: usize,
    ) -> Picture {
        let salt = rng.next();
        if rng.chance(1.0 / 8.0) {
            let kind = *rng.pick(&BROKEN);
            let a = write_broken(kind, dir, rng, salt);
            let b = dir.join("b.png");
            std::fs::write(&b, encode_picture(Format::PngGray, 37, 29, 2, 1, salt)).expect("b");
            return Picture {
                a,
                b,
                w: 37,
                h: 29,
                readable: kind == Broken::PngNamedJpg,
                label: format!("broken:{kind:?}"),
            };
        }
        let (w, h) = loop {
            let (mut w, mut h) = (rng.log_uniform(4000), rng.log_uniform(3000));
            if rng.chance(0.5) {
                w = (w | 1).min(3999);
                h = (h | 1).min(2999);
            }
            if w * h <= 2_000_000 {
                break (w, h);
            }
            if *large < max_large {
                *large += 1;
                break (w, h);
            }
        };
        let formats = [
            Format::PngGray,
            Format::PngGrayAlpha,
            Format::PngRgb,
            Format::PngRgba,
            Format::JpegGray,
            Format::JpegRgb,
            Format::PngGray,
            Format::PngRgb,
            Format::JpegRgb,
            Format::PngGray16,
            Format::PngRgb16,
        ];
        let mut format = *rng.pick(&formats);
        if w * h > 500_000 && !format.readable() {
            format = Format::PngRgb;
        }
        let (dx, dy) = (rng.below(9) as i64 - 4, rng.below(7) as i64 - 3);
        let a = dir.join(format!("a.{}", format.extension()));
        let b = dir.join(format!("b.{}", format.extension()));
        std::fs::write(&a, encode_picture(format, w, h, 0, 0, salt)).expect("a");
        std::fs::write(&b, encode_picture(format, w, h, dx, dy, salt)).expect("b");
        let _ = run;
        Picture {
            a,
            b,
            w,
            h,
            readable: format.readable(),
            label: format!("{}x{}:{}", w, h, format.name()),
        }
    }

    fn run(&mut self, run: usize, seed: u64, large: &mut usize, max_large: usize) {
        let mut rng = Rng::new(seed, run as u64);
        let dir = self.work.join(format!("run-{run:04}"));
        let input = dir.join("in");
        let out = dir.join("out");
        std::fs::create_dir_all(&input).expect("input folder");
        std::fs::create_dir_all(&out).expect("output folder");
        let pic = self.picture(run, &mut rng, &input, large, max_large);
        let (w, h) = (pic.w, pic.h);
        let pixels = w * h;
        let big = pic.readable && pixels > 500_000;
        let mut model: Vec<String> = Vec::new();
        if run % 2 == 1 {
            model = vec![s("--model"), s(self.mcu.display())];
        }
        let progress = rng.chance(0.15);
        let verbosity = if progress { s("--progress") } else { s("-q") };
        let p = |path: &Path| s(path.display());

        // extract A (and B for a large picture).
        let mut extract = |name: &'static str, src: &Path, npy: &Path, rng: &mut Rng| {
            let mut args = vec![s("extract"), p(src), s("-o"), p(npy), verbosity.clone()];
            args.extend(model.iter().cloned());
            let mut outputs = vec![Output::Npy(npy.to_path_buf(), w, h)];
            if rng.chance(0.3) {
                // One thread on a large picture would only make the soak longer.
                args.extend([s("--threads"), s(if big { 2 } else { 1 + rng.below(3) })]);
            }
            if rng.chance(0.3) {
                // Small tiles recompute wide halos: only on small pictures.
                let tiles: &[usize] = if pixels <= 100_000 {
                    &[5, 7, 13, 31, 64, 129]
                } else {
                    &[63, 100, 129, 333]
                };
                args.extend([s("--tile"), s(*rng.pick(tiles))]);
            }
            if !big && rng.chance(0.15) {
                let att = npy.with_extension("att.png");
                args.extend([s("--attention"), p(&att)]);
                outputs.push(Output::Png(att));
            }
            let step = Step {
                name,
                args,
                outputs,
                progress,
            };
            self.check_step(run, &step, &out)
        };
        let a_npy = out.join("a.npy");
        let extracted_a = extract("extract", &pic.a, &a_npy, &mut rng);
        let b_npy = out.join("b.npy");
        let maps = big && extracted_a && extract("extract-b", &pic.b, &b_npy, &mut rng);

        // match.
        let search = |rng: &mut Rng| -> Vec<String> {
            let mut a = Vec::new();
            // At most about 4,000 source points: the soak is about robustness, not speed.
            let min_step = ((pixels as f64 / 4000.0).sqrt().ceil() as usize).max(1);
            let step = (min_step + rng.below(17)) | usize::from(rng.chance(0.5));
            a.extend([s("--step"), s(step.max(1))]);
            let whole = !big && pixels <= 300_000 && rng.chance(0.2);
            if whole {
                a.push(s("--whole-image"));
                if pixels <= 20_000 && rng.chance(0.5) {
                    a.extend([s("--search"), s("exhaustive")]);
                }
                if rng.chance(0.5) {
                    a.extend([s("--threads"), s(1 + rng.below(2))]);
                }
            } else {
                a.extend([s("--radius"), s(*rng.pick(&[1usize, 3, 7, 16, 32, 45]))]);
                if rng.chance(0.2) {
                    a.extend([s("--radius-y"), s(rng.below(5))]);
                }
                if rng.chance(0.15) {
                    a.push(s("--no-fb"));
                } else if rng.chance(0.3) {
                    a.extend([s("--fb-threshold"), s(*rng.pick(&["0.5", "1", "2.5", "7"]))]);
                }
            }
            if rng.chance(0.2) {
                a.extend([s("--similarity"), s(*rng.pick(&["cosine", "dot"]))]);
            }
            if rng.chance(0.15) {
                a.push(s("--mutual"));
            }
            if rng.chance(0.1) {
                a.extend([s("--ratio"), s(*rng.pick(&["0.8", "0.95", "1"]))]);
            }
            if rng.chance(0.1) {
                a.extend([s("--min-score"), s(*rng.pick(&["-5", "0", "100", "8000"]))]);
            }
            if rng.chance(0.1) {
                a.push(s("--no-subpixel"));
            }
            if rng.chance(0.1) {
                a.extend([
                    s("--support"),
                    s(rng.below(5)),
                    s("--support-radius"),
                    s(1 + rng.below(9)),
                ]);
                if rng.chance(0.5) {
                    a.extend([s("--support-tolerance"), s("0.5")]);
                }
            }
            if rng.chance(0.15) {
                a.extend([
                    s("--geometry"),
                    s(*rng.pick(&["homography", "fundamental"])),
                ]);
                if rng.chance(0.5) {
                    a.extend([
                        s("--seed"),
                        s(rng.below(1000)),
                        s("--inlier-threshold"),
                        s("1.5"),
                    ]);
                }
            }
            if rng.chance(0.04) {
                a.extend([s("--max-memory"), s(*rng.pick(&["1", "64K", "3M"]))]);
            }
            a
        };
        let matches_path = out.join(if rng.chance(0.5) { "m.csv" } else { "m.json" });
        let mut args = vec![s("match")];
        if maps {
            args.extend([p(&a_npy), p(&b_npy)]);
        } else {
            args.extend([p(&pic.a), p(&pic.b)]);
        }
        args.extend([s("-o"), p(&matches_path), verbosity.clone()]);
        let mut outputs = vec![Output::Matches(matches_path.clone(), w, h)];
        if rng.chance(0.3) {
            let flo = out.join("m.flo");
            args.extend([s("--flo"), p(&flo)]);
            outputs.push(Output::Flow(flo, w, h));
        }
        if !big && pixels <= 300_000 && rng.chance(0.3) {
            let viz = out.join("m.png");
            args.extend([s("--viz"), p(&viz)]);
            if rng.chance(0.5) {
                args.extend([s("--viz-style"), s("arrows")]);
            }
            if rng.chance(0.3) {
                args.extend([
                    s("--viz-zoom"),
                    s(1 + rng.below(3)),
                    s("--viz-max"),
                    s(rng.below(50)),
                ]);
            }
            outputs.push(Output::Png(viz));
        }
        args.extend(search(&mut rng));
        if !maps {
            args.extend(model.iter().cloned());
        }
        let matched = self.check_step(
            run,
            &Step {
                name: "match",
                args,
                outputs,
                progress,
            },
            &out,
        );

        // flow.
        let flow_path = out.join(if rng.chance(0.5) { "f.flo" } else { "f.png" });
        let mut args = vec![s("flow"), p(&pic.a)];
        if matched {
            args.extend([s("--matches"), p(&matches_path)]);
        } else if big {
            // The pictures would be extracted again: not worth it for a large one.
            return;
        } else {
            args.push(p(&pic.b));
            args.extend(search(&mut rng));
            args.extend(model.iter().cloned());
        }
        args.extend([s("-o"), p(&flow_path), verbosity.clone()]);
        let mut outputs = vec![Output::Flow(flow_path, w, h)];
        if pixels <= 300_000 && rng.chance(0.3) {
            let viz = out.join("fv.png");
            args.extend([s("--viz"), p(&viz)]);
            outputs.push(Output::Png(viz));
        }
        if rng.chance(0.4) {
            args.extend([
                s("--interpolation"),
                s(*rng.pick(&["affine", "nw", "nearest"])),
            ]);
        }
        if rng.chance(0.3) {
            args.extend([s("--neighbours"), s(*rng.pick(&[1usize, 2, 3, 7, 33]))]);
        }
        if rng.chance(0.2) {
            args.extend([s("--tau"), s(*rng.pick(&["0.5", "5", "20", "100"]))]);
        }
        if rng.chance(0.2) {
            args.extend([s("--edge-weight"), s(*rng.pick(&["0", "1", "10", "50"]))]);
        }
        if rng.chance(0.2) {
            args.extend([s("--edge-sigma"), s(*rng.pick(&["0.5", "1", "2.5"]))]);
        }
        if rng.chance(0.15) {
            args.extend([s("--ridge"), s(*rng.pick(&["0", "1", "30"]))]);
        }
        if rng.chance(0.15) {
            args.push(s("--no-outlier-filter"));
        } else if rng.chance(0.2) {
            args.extend([s("--outlier-threshold"), s(*rng.pick(&["0.5", "3", "10"]))]);
        }
        self.check_step(
            run,
            &Step {
                name: "flow",
                args,
                outputs,
                progress,
            },
            &out,
        );
        let _ = pic.label;
    }
}

fn mib(bytes: u64) -> String {
    format!("{:.0} MiB", bytes as f64 / (1 << 20) as f64)
}

/// Resident memory of this process, from `/proc/self/statm`.
/// Bytes the allocator has handed out and not had back (glibc's `mallinfo2`: in-use heap
/// chunks plus mmapped blocks): what the process really holds, whatever the allocator keeps
/// of freed memory in its arenas or above a grown mmap threshold.
fn live_heap_bytes() -> u64 {
    // SAFETY: mallinfo2 has no preconditions.
    let info = unsafe { libc::mallinfo2() };
    (info.uordblks + info.hblkhd) as u64
}

fn resident_bytes() -> u64 {
    let statm = std::fs::read_to_string("/proc/self/statm").expect("/proc/self/statm");
    let pages: u64 = statm
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .expect("statm's resident field");
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    pages * page as u64
}

/// One call of the in-process cycle; returns whether it succeeded.
fn library_call(args: &[String]) -> bool {
    use clap::Parser;
    let cli = autoscaler_tools::cli::Cli::try_parse_from(
        std::iter::once("autoscaler".to_string()).chain(args.iter().cloned()),
    )
    .unwrap_or_else(|e| panic!("{args:?}: {e}"));
    autoscaler_tools::cli::run(cli).is_ok()
}

/// The engine directly, on a copy of the picture whose rows are `pad` bytes longer than needed.
fn engine_call(blob: &[u8], picture: &Path, pad: usize) -> bool {
    let model = autoscaler::Model::parse(blob).expect("model");
    let rgb = image::open(picture).expect("picture").to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let gray = model.input() == autoscaler::InputKind::Gray;
    let (bpp, format) = if gray {
        (1, autoscaler::PixelFormat::Gray8)
    } else {
        (3, autoscaler::PixelFormat::Rgb8)
    };
    let stride = w * bpp + pad;
    let mut data = vec![0x5Au8; stride * h];
    for (y, row) in rgb.rows().enumerate() {
        for (x, p) in row.enumerate() {
            let at = y * stride + x * bpp;
            if gray {
                data[at] = autoscaler::numerics::luma(p.0[0], p.0[1], p.0[2]);
            } else {
                data[at..at + 3].copy_from_slice(&p.0);
            }
        }
    }
    let view = autoscaler::ImageView::new(&data, w, h, stride, format).expect("view");
    let config = autoscaler::ExtractConfig::new(61, 29);
    let mut scratch =
        vec![0i8; autoscaler::scratch_len(&model, w, h, &config).expect("scratch length")];
    let mut descriptors = vec![0i8; w * h * model.descriptor_channels()];
    autoscaler::extract_into(&model, &view, &config, &mut scratch, &mut descriptors, None).is_ok()
}

/// `soak --memory`: see the file's header.
fn memory_soak(cycles: usize, work: &Path, adaptive_malloc: bool) {
    if !adaptive_malloc {
        // glibc raises its mmap threshold each time a large mmapped block is freed; later
        // blocks of that size then come from the heap, and what they leave there stays
        // resident (45 MiB of freed memory after 8 cycles with 0.6 MiB live). Pinned, resident
        // memory measures what the process holds. `--adaptive-malloc` keeps glibc's default.
        // SAFETY: mallopt has no preconditions; it runs before this process's first thread.
        unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 20) };
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let mcu_path = root.join("model-weights/autoscaler-mcu-c32.asq");
    let mcu = std::fs::read(&mcu_path).expect("MCU model");
    let mid = std::fs::read(root.join("model-weights/autoscaler-mid-c64.asq")).expect("mid model");
    let formats = [
        Format::PngGray,
        Format::PngRgb,
        Format::JpegRgb,
        Format::PngRgba,
        Format::JpegGray,
        Format::PngGrayAlpha,
    ];
    let sizes: [(usize, usize); 14] = [
        (1, 1),
        (1, 7),
        (7, 1),
        (2, 3),
        (17, 9),
        (64, 48),
        (101, 77),
        (320, 240),
        (333, 1),
        (1, 555),
        (641, 479),
        (1001, 751),
        (1201, 901),
        (2449, 1633),
    ];
    let p = |path: &Path| s(path.display());
    // The pictures, written once: A and a shifted B of each size.
    let mut items = Vec::new();
    for (i, &(w, h)) in sizes.iter().enumerate() {
        let format = formats[i % formats.len()];
        let dir = work.join(format!("item-{i:02}"));
        std::fs::create_dir_all(&dir).expect("folder");
        let a = dir.join(format!("a.{}", format.extension()));
        let b = dir.join(format!("b.{}", format.extension()));
        std::fs::write(&a, encode_picture(format, w, h, 0, 0, i as u64)).expect("a");
        std::fs::write(&b, encode_picture(format, w, h, 3, -2, i as u64)).expect("b");
        items.push((w, h, dir, a, b, i % 2 == 1));
    }
    let broken = work.join("broken.jpg");
    let full = encode_picture(Format::JpegRgb, 37, 29, 0, 0, 1);
    std::fs::write(&broken, &full[..full.len() / 3]).expect("broken");
    let huge = work.join("huge.png");
    std::fs::write(
        &huge,
        png_with_header(100_000, 100_000, &zlib_stored(&[0; 64])),
    )
    .expect("huge");

    // stdout (the match and flow summaries) to /dev/null while the cycles run.
    let null = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/null")
        .expect("/dev/null");
    use std::os::fd::AsRawFd;
    // SAFETY: duplicating and replacing this process's own file descriptors.
    let saved = unsafe { libc::dup(1) };
    unsafe { libc::dup2(null.as_raw_fd(), 1) };

    let started = Instant::now();
    let mut ends = Vec::new();
    let mut raw_ends = Vec::new();
    let mut lives = Vec::new();
    let mut peaks = Vec::new();
    let (mut calls, mut ok) = (0usize, 0usize);
    let mut first_rss = 0;
    for cycle in 0..cycles {
        let mut peak = 0u64;
        let sample = |peak: &mut u64| {
            let rss = resident_bytes();
            *peak = (*peak).max(rss);
            rss
        };
        for (i, (w, h, dir, a, b, use_mcu)) in items.iter().enumerate() {
            let model = if *use_mcu {
                vec![s("--model"), p(&mcu_path)]
            } else {
                Vec::new()
            };
            let out = dir.join("out");
            let _ = std::fs::remove_dir_all(&out);
            std::fs::create_dir_all(&out).expect("output folder");
            let npy = out.join("a.npy");
            let mut run = |args: Vec<String>| {
                calls += 1;
                ok += usize::from(library_call(&args));
            };
            let mut args = vec![s("extract"), p(a), s("-o"), p(&npy), s("-q")];
            args.extend(model.iter().cloned());
            if i % 3 == 0 {
                args.extend([s("--tile"), s(if w * h > 100_000 { 129 } else { 7 })]);
            }
            run(args);
            let m = out.join("m.csv");
            let mut args = vec![s("match")];
            if w * h > 500_000 {
                // The map against itself: no second extraction of a large picture.
                args.extend([p(&npy), p(&npy), s("--step"), s(37)]);
            } else {
                args.extend([p(a), p(b), s("--step"), s(1 + i % 5)]);
                args.extend(model.iter().cloned());
                if i % 4 == 1 {
                    args.push(s("--whole-image"));
                }
            }
            args.extend([s("-o"), p(&m), s("-q")]);
            run(args);
            if m.exists() {
                run(vec![
                    s("flow"),
                    p(a),
                    s("--matches"),
                    p(&m),
                    s("-o"),
                    p(&out.join(if i % 2 == 0 { "f.flo" } else { "f.png" })),
                    s("-q"),
                ]);
            } else {
                run(vec![
                    s("flow"),
                    p(a),
                    p(b),
                    s("-o"),
                    p(&out.join("f.flo")),
                    s("-q"),
                ]);
            }
            if w * h <= 300_000 {
                calls += 1;
                let blob = if *use_mcu { &mcu } else { &mid };
                ok += usize::from(engine_call(blob, a, 1 + 2 * (i % 4)));
            }
            sample(&mut peak);
        }
        // Failing calls: their error paths must not leak either.
        for bad in [&broken, &huge] {
            for command in ["extract", "match"] {
                let out = work.join(if command == "extract" {
                    "x.npy"
                } else {
                    "x.csv"
                });
                let mut args = vec![s(command), p(bad)];
                if command == "match" {
                    args.push(p(&items[5].3));
                }
                args.extend([s("-o"), p(&out), s("-q")]);
                calls += 1;
                ok += usize::from(library_call(&args));
            }
        }
        let raw = sample(&mut peak);
        // What the allocator keeps of freed memory (per-thread arenas) varies from cycle to
        // cycle; the live memory is what is left once it hands that back.
        // SAFETY: malloc_trim has no preconditions.
        unsafe { libc::malloc_trim(0) };
        let end = resident_bytes();
        lives.push(live_heap_bytes());
        if cycle == 0 {
            first_rss = end;
        }
        ends.push(end);
        raw_ends.push(raw);
        peaks.push(peak);
        eprintln!(
            "memory soak: cycle {} of {cycles}: resident {} at the end ({} before malloc_trim), \
             live heap {}, {} at most, {:.0} s",
            cycle + 1,
            mib_exact(end),
            mib_exact(raw),
            mib_exact(*lives.last().expect("this cycle's")),
            mib_exact(peak),
            started.elapsed().as_secs_f64()
        );
    }
    // SAFETY: restoring the saved stdout.
    unsafe { libc::dup2(saved, 1) };
    let warm = 2.min(cycles - 1);
    let base = ends[warm - 1];
    let last = *ends.last().expect("a cycle");
    let growth = ends[warm..]
        .iter()
        .map(|&e| e as i64 - base as i64)
        .max()
        .unwrap_or(0);
    let peak_growth = peaks[warm..]
        .iter()
        .map(|&e| e as i64 - peaks[warm - 1] as i64)
        .max()
        .unwrap_or(0);
    let bound = (base / 100).max(4 << 20) as i64;
    let live_base = lives[warm - 1];
    let live_growth = lives[warm..]
        .iter()
        .map(|&e| e as i64 - live_base as i64)
        .max()
        .unwrap_or(0);
    let live_bound = (live_base / 100).max(1 << 20) as i64;
    println!(
        "\n## memory soak: {cycles} cycles of {} pictures in one process\n",
        items.len()
    );
    println!("| | |\n|---|---:|");
    println!("| library calls | {calls} |");
    println!("| succeeded | {ok} |");
    let raw_range = (
        raw_ends[warm..].iter().min().copied().unwrap_or(0),
        raw_ends[warm..].iter().max().copied().unwrap_or(0),
    );
    println!("| resident after cycle 1 | {} |", mib_exact(first_rss));
    println!(
        "| resident after warm-up (cycle {warm}) | {} |",
        mib_exact(base)
    );
    println!("| resident at the end | {} |", mib_exact(last));
    println!(
        "| largest growth after warm-up (cycle ends) | {} |",
        signed_mib(growth)
    );
    println!(
        "| largest growth of a cycle's peak after warm-up | {} |",
        signed_mib(peak_growth)
    );
    println!(
        "| cycle ends after warm-up before malloc_trim | {} to {} |",
        mib_exact(raw_range.0),
        mib_exact(raw_range.1)
    );
    println!(
        "| peak resident | {} |",
        mib_exact(*peaks.iter().max().expect("a cycle"))
    );
    println!(
        "| live heap after warm-up, at the end | {}, {} |",
        mib_exact(live_base),
        mib_exact(*lives.last().expect("a cycle"))
    );
    println!(
        "| largest live heap growth after warm-up | {} |",
        signed_mib(live_growth)
    );
    println!("| bound (resident) | {} |", mib_exact(bound as u64));
    println!("| bound (live heap) | {} |", mib_exact(live_bound as u64));
    println!("| time | {:.0} s |", started.elapsed().as_secs_f64());
    let mut violated = false;
    if live_growth > live_bound {
        println!(
            "\nVIOLATION: the live heap grew by {} after warm-up (a leak)",
            signed_mib(live_growth)
        );
        violated = true;
    }
    if growth > bound {
        println!(
            "\nVIOLATION: resident memory grew by {} after warm-up",
            signed_mib(growth)
        );
        violated = true;
    }
    if violated {
        std::process::exit(1);
    }
    println!("\nno violation");
}

fn mib_exact(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1 << 20) as f64)
}

fn signed_mib(bytes: i64) -> String {
    format!("{:+.1} MiB", bytes as f64 / (1 << 20) as f64)
}

/// Exits 2 with `message` on one line: the soak's own arguments get the rule it checks.
fn usage_error(message: &str) -> ! {
    eprintln!("soak: {message}");
    std::process::exit(2)
}

/// `value` of `flag` as a number, or a usage error.
fn number<T: std::str::FromStr>(flag: &str, value: &str) -> T {
    value.parse().unwrap_or_else(|_| {
        usage_error(&format!(
            "{flag} takes a non-negative integer, got '{value}'"
        ))
    })
}

fn main() {
    let mut runs = 1000usize;
    let mut seed = 41u64;
    let mut max_large = 6usize;
    let mut bin = PathBuf::from("target/release/autoscaler");
    let mut work: Option<PathBuf> = None;
    let mut keep = false;
    let mut timeout = 600u64;
    let mut memory = false;
    let mut cycles = 8usize;
    let mut adaptive_malloc = false;
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        let mut value = || {
            args.next()
                .unwrap_or_else(|| usage_error(&format!("{flag} needs a value")))
        };
        match flag.as_str() {
            "--runs" => runs = number(&flag, &value()),
            "--seed" => seed = number(&flag, &value()),
            "--large" => max_large = number(&flag, &value()),
            "--bin" => bin = PathBuf::from(value()),
            "--work" => work = Some(PathBuf::from(value())),
            "--timeout" => timeout = number(&flag, &value()),
            "--keep" => keep = true,
            "--memory" => memory = true,
            "--adaptive-malloc" => adaptive_malloc = true,
            "--cycles" => cycles = number(&flag, &value()),
            other => usage_error(&format!("unknown flag {other} (see the file's header)")),
        }
    }
    if memory {
        let temp = tempfile::tempdir().expect("temporary folder");
        let work = work.unwrap_or_else(|| temp.path().to_path_buf());
        std::fs::create_dir_all(&work).expect("work folder");
        memory_soak(cycles.max(2), &work, adaptive_malloc);
        return;
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let mcu = root.join("model-weights/autoscaler-mcu-c32.asq");
    if !bin.is_file() {
        usage_error(&format!(
            "{}: build it first (see the file's header)",
            bin.display()
        ));
    }
    if !mcu.is_file() {
        usage_error(&format!("{}: missing", mcu.display()));
    }
    let temp = tempfile::tempdir().expect("temporary folder");
    let work = work.unwrap_or_else(|| temp.path().to_path_buf());
    std::fs::create_dir_all(&work).expect("work folder");
    let mut soak = Soak {
        bin: std::fs::canonicalize(&bin).expect("bin"),
        work: std::fs::canonicalize(&work).expect("work"),
        mcu,
        timeout: Duration::from_secs(timeout),
        tally: Tally::default(),
    };
    let started = Instant::now();
    let mut large = 0usize;
    for run in 0..runs {
        soak.run(run, seed, &mut large, max_large);
        if !keep {
            let _ = std::fs::remove_dir_all(soak.work.join(format!("run-{run:04}")));
        }
        if (run + 1) % 50 == 0 {
            let t = &soak.tally;
            eprintln!(
                "soak: {} runs, {} commands, {} ok, {} one-line failures, {} violations, {:.0} s",
                run + 1,
                t.commands,
                t.successes,
                t.one_line_failures,
                t.violations.len(),
                started.elapsed().as_secs_f64()
            );
        }
    }
    let total = started.elapsed().as_secs_f64();
    let t = &mut soak.tally;
    println!("\n## soak: seed {seed}, {runs} runs, {large} pictures above 2 MP\n");
    println!("| | |\n|---|---:|");
    println!("| runs | {runs} |");
    println!("| commands | {} |", t.commands);
    println!(
        "| successes (outputs complete and readable) | {} |",
        t.successes
    );
    println!("| one-line failures | {} |", t.one_line_failures);
    println!("| panics | {} |", t.panics);
    println!("| multi-line or odd-status failures | {} |", t.multi_line);
    println!("| usage errors (exit 2) | {} |", t.usage);
    println!("| killed by a signal | {} |", t.signals);
    println!("| hangs (over {timeout} s) | {} |", t.timeouts);
    println!("| partial or stray outputs | {} |", t.partial);
    println!("| unreadable outputs | {} |", t.unreadable);
    println!("| max RSS of a command | {} |", mib(t.max_rss));
    println!("| commands' wall time | {:.0} s |", t.total_wall);
    println!("| total time | {total:.0} s |");
    println!("\nmax RSS: {}", t.max_rss_what);
    println!("\n| command | runs | ok | wall s | max RSS |\n|---|---:|---:|---:|---:|");
    for (name, (n, ok, wall, rss)) in &t.per_command {
        println!("| {name} | {n} | {ok} | {wall:.0} | {} |", mib(*rss));
    }
    println!("\n| failure message (paths and numbers elided) | count |\n|---|---:|");
    for (message, count) in &t.messages {
        println!("| `{}` | {count} |", message.replace('|', "\\|"));
    }
    t.slowest.sort_by(|a, b| b.0.total_cmp(&a.0));
    println!("\nslowest commands:");
    for (wall, line) in t.slowest.iter().take(5) {
        println!("  {wall:.1} s  {line}");
    }
    if keep {
        println!("\nwork folder kept: {}", soak.work.display());
        std::mem::forget(temp);
    }
    if !t.violations.is_empty() {
        println!("\n{} VIOLATIONS:", t.violations.len());
        for v in &t.violations {
            println!("{v}");
        }
        std::process::exit(1);
    }
    println!("\nno violation");
}
