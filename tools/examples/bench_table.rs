//! Engine / f32-reference side of the benchmark table (BENCHMARKS.md, `tools/bench/run.sh`).
//!
//! ```text
//! bench_table --blob M.asq [--weights M.safetensors --config M.json] [--runs N]
//!             [--label BUILD] [--kernel NAME] [--one-thread] [--prepared] IMAGE.png...
//! ```
//! For every image: the int8 engine untiled and with 32×32 tiles (one thread), the
//! f32 reference (threads as rayon's pool has them: `RAYON_NUM_THREADS=1` for one), two
//! pictures at once on two threads as `autoscaler match` runs them, and one picture's tiles in
//! two parts on two threads as `autoscaler extract --threads 2` runs them. Prints one JSON object per
//! line with the median wall and CPU time of `N` runs and the exact MAC counts (`Plan::macs`);
//! without `--weights`/`--config` the f32 reference is skipped. `BUILD` labels the rows.
//! `--kernel` forces a conv kernel (`block8`, `pairs`, `vnni512`, `avxvnni`, `avx2`, … as
//! `ConvKernel::by_name` takes them; `AUTOSCALER_KERNEL` does the same), else the engine detects
//! one; the rows name the kernel. `--one-thread` skips the two-thread rows. `--prepared`
//! prepares the model for the kernel once (`autoscaler::Prepared`, as the CLI does) and times
//! `extract_prepared`; without it each run calls `extract_into` on the unprepared model (the
//! vector kernels then pack each layer's weights per call and tile).

use std::path::{Path, PathBuf};
use std::time::Instant;

use autoscaler::conv::ConvKernel;
use autoscaler::{
    extract_into, packing_len, scratch_len, ExtractConfig, ImageView, Model, PixelFormat, Plan,
};
use autoscaler_tools::cli::input::load_image;
use autoscaler_tools::model_file::FloatModel;
use autoscaler_tools::reference::{self, Reference};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// CPU time of all live threads of this process in seconds (the first field of
/// `/proc/self/task/*/schedstat`, nanoseconds on the CPU): on a shared, oversubscribed machine
/// it leaves out the time the threads waited for a core. Counts rayon's pool threads too (the
/// f32 reference runs there even with `RAYON_NUM_THREADS=1`).
fn process_cpu_s() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return f64::NAN;
    };
    let mut ns = 0u64;
    for task in tasks.flatten() {
        let stat = std::fs::read_to_string(task.path().join("schedstat")).unwrap_or_default();
        match stat.split_whitespace().next().map(str::parse::<u64>) {
            Some(Ok(v)) => ns += v,
            _ => return f64::NAN,
        }
    }
    ns as f64 * 1e-9
}

/// Median wall time, the wall times, and the median CPU time of the process.
fn timed(runs: usize, mut f: impl FnMut()) -> (f64, Vec<f64>, f64) {
    f(); // warm-up
    let (mut wall, mut cpu) = (vec![], vec![]);
    for _ in 0..runs {
        let (t, c) = (Instant::now(), process_cpu_s());
        f();
        cpu.push(process_cpu_s() - c);
        wall.push(t.elapsed().as_secs_f64());
    }
    (median(wall.clone()), wall, median(cpu))
}

struct Args {
    blob: PathBuf,
    weights: Option<PathBuf>,
    config: Option<PathBuf>,
    runs: usize,
    label: String,
    kernel: Option<String>,
    one_thread: bool,
    prepared: bool,
    images: Vec<PathBuf>,
}

fn parse_args() -> Result<Args, String> {
    let mut it = std::env::args().skip(1);
    let (mut blob, mut weights, mut config, mut runs, mut images) = (None, None, None, 5, vec![]);
    let mut label = String::from("default");
    let (mut kernel, mut one_thread, mut prepared) = (None, false, false);
    while let Some(a) = it.next() {
        let mut value = || it.next().ok_or(format!("{a} needs a value"));
        match a.as_str() {
            "--blob" => blob = Some(PathBuf::from(value()?)),
            "--weights" => weights = Some(PathBuf::from(value()?)),
            "--config" => config = Some(PathBuf::from(value()?)),
            "--runs" => runs = value()?.parse().map_err(|e| format!("--runs: {e}"))?,
            "--label" => label = value()?,
            "--kernel" => kernel = Some(value()?),
            "--one-thread" => one_thread = true,
            "--prepared" => prepared = true,
            _ if a.starts_with("--") => return Err(format!("unknown flag {a}")),
            _ => images.push(PathBuf::from(a)),
        }
    }
    Ok(Args {
        blob: blob.ok_or("--blob is required")?,
        weights,
        config,
        runs: runs.max(1),
        label,
        kernel,
        one_thread,
        prepared,
        images,
    })
}

fn run() -> Result<(), String> {
    let args = parse_args()?;
    let blob = std::fs::read(&args.blob).map_err(|e| format!("{}: {e}", args.blob.display()))?;
    let model = Model::parse(&blob).map_err(|e| format!("{}: {e}", args.blob.display()))?;
    let float = match (&args.weights, &args.config) {
        (Some(w), Some(c)) => Some(FloatModel::load(w, c).map_err(|e| e.to_string())?),
        _ => None,
    };
    let fmt = match model.input() {
        autoscaler::InputKind::Gray => PixelFormat::Gray8,
        autoscaler::InputKind::Rgb => PixelFormat::Rgb8,
    };
    let channels = if fmt == PixelFormat::Gray8 { 1 } else { 3 };
    let kernel = match &args.kernel {
        Some(name) => autoscaler::conv::ConvKernel::by_name(name)
            .ok_or(format!("--kernel {name}: not a kernel this CPU runs"))?,
        None => autoscaler_tools::cli::backend::kernel_from_env().map_err(|e| e.to_string())?,
    };
    let label = &args.label;
    let untiled = ExtractConfig::untiled().with_kernel(Some(kernel));
    // The default until issue 37 (`ExtractConfig::default()` now streams full-width bands).
    let tiled = ExtractConfig::new(32, 32).with_kernel(Some(kernel));
    let mut memory = vec![0i64; autoscaler::prepared_len(&model, kernel)];
    let prepared =
        autoscaler::Prepared::new(&model, kernel, &mut memory).map_err(|e| e.to_string())?;
    let kernel = kernel.name();
    let prepared = args.prepared.then_some(&prepared);
    for path in &args.images {
        let image = load_image(Path::new(path)).map_err(|e| e.to_string())?;
        let (w, h) = (image.width(), image.height());
        let pixels = image.model_pixels(channels);
        let view = ImageView::packed(&pixels, w, h, fmt).map_err(|e| e.to_string())?;
        let untiled_macs = Plan::new(&model, w, h, &ExtractConfig::untiled())
            .map_err(|e| e.to_string())?
            .macs()
            .untiled;
        let engine = |cfg: &ExtractConfig| -> Result<(f64, Vec<f64>, f64, u64), String> {
            let plan = Plan::new(&model, w, h, cfg).map_err(|e| e.to_string())?;
            // The unprepared run also packs each layer's form into its scratch.
            let packing = match prepared {
                Some(_) => 0,
                None => packing_len(&model, cfg.kernel.unwrap_or_else(ConvKernel::detect)),
            };
            let mut scratch = vec![0i8; plan.scratch_len() + packing];
            let mut desc = vec![0i8; w * h * model.descriptor_channels()];
            let mut fail = None;
            let (m, t, c) = timed(args.runs, || {
                let result = match prepared {
                    Some(p) => {
                        let dc = model.descriptor_channels();
                        let mut sink = |tile: &autoscaler::DescriptorTile<'_>| {
                            let row = tile.width * dc;
                            for r in 0..tile.height {
                                let at = ((tile.y + r) * w + tile.x) * dc;
                                desc[at..at + row]
                                    .copy_from_slice(&tile.descriptors[r * row..(r + 1) * row]);
                            }
                            Ok::<(), std::convert::Infallible>(())
                        };
                        autoscaler::extract_prepared(p, &view, cfg, &mut scratch, &mut sink)
                            .map_err(|e| e.to_string())
                    }
                    None => extract_into(&model, &view, cfg, &mut scratch, &mut desc, None)
                        .map_err(|e| e.to_string()),
                };
                if let Err(e) = result {
                    fail = Some(e);
                }
            });
            fail.map_or(Ok((m, t, c, plan.macs().tiled)), Err)
        };
        // cpu: median CPU time of the process (NaN where it does not apply).
        let print = |name: &str, threads: usize, m: f64, t: &[f64], cpu: f64, macs: u64| {
            let cpu = if cpu.is_finite() {
                cpu.to_string()
            } else {
                "null".into()
            };
            println!(
                "{{\"runtime\":\"{name}\",\"build\":\"{label}\",\"kernel\":\"{kernel}\",\"prepared\":{},\"width\":{w},\"height\":{h},\"threads\":{threads},\
                 \"median_s\":{m},\"cpu_median_s\":{cpu},\"times_s\":{t:?},\
                 \"macs_executed\":{macs},\"macs_model\":{untiled_macs}}}",
                prepared.is_some() && name.starts_with("engine") && threads == 1
            );
        };
        let (m, t, c, macs) = engine(&untiled)?;
        print("engine-int8-untiled", 1, m, &t, c, macs);
        let (m, t, c, macs) = engine(&tiled)?;
        print("engine-int8-tiles32", 1, m, &t, c, macs);
        if args.one_thread {
            continue;
        }
        // Two pictures on two threads, one per core, the way `autoscaler match` extracts A and B.
        let cfg = untiled;
        let len = scratch_len(&model, w, h, &cfg).map_err(|e| e.to_string())?;
        let (m, t, _) = timed(args.runs, || {
            std::thread::scope(|s| {
                for _ in 0..2 {
                    s.spawn(|| {
                        let mut scratch = vec![0i8; len];
                        let mut desc = vec![0i8; w * h * model.descriptor_channels()];
                        extract_into(&model, &view, &cfg, &mut scratch, &mut desc, None)
                            .expect("same call succeeded single-threaded");
                    });
                }
            })
        });
        print(
            "engine-int8-untiled-2pictures",
            2,
            m,
            &t,
            f64::NAN,
            2 * untiled_macs,
        );
        // One picture on two threads, as `autoscaler extract --threads 2` runs it: the default
        // tiles' rows in two parts (`ExtractConfig::with_part`), each part its own scratch.
        let parts: Vec<ExtractConfig> = (0..2).map(|i| tiled.with_part(i, 2)).collect();
        let tiled_macs = Plan::new(&model, w, h, &tiled)
            .map_err(|e| e.to_string())?
            .macs()
            .tiled;
        let (m, t, _) = timed(args.runs, || {
            std::thread::scope(|s| {
                for cfg in &parts {
                    s.spawn(|| {
                        let mut scratch =
                            vec![0i8; scratch_len(&model, w, h, cfg).expect("planned above")];
                        let mut desc = vec![0i8; w * h * model.descriptor_channels()];
                        extract_into(&model, &view, cfg, &mut scratch, &mut desc, None)
                            .expect("same call succeeded single-threaded");
                    });
                }
            })
        });
        print(
            "engine-int8-tiles32-2threads",
            2,
            m,
            &t,
            f64::NAN,
            tiled_macs,
        );
        if let Some(float) = &float {
            let r = Reference::new(float);
            let rv = reference::ReferenceImage {
                width: w,
                height: h,
                channels,
                pixels: &pixels,
            };
            let mut fail = None;
            let (m, t, c) = timed(args.runs, || {
                if let Err(e) = r.run(rv) {
                    fail = Some(e.to_string());
                }
            });
            if let Some(e) = fail {
                return Err(e);
            }
            let threads = rayon::current_num_threads();
            let c = if threads == 1 { c } else { f64::NAN };
            print("reference-f32", threads, m, &t, c, untiled_macs);
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("bench_table: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
