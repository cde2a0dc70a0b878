//! Where a run's time goes: every op of the graph timed per scale, printed as Markdown tables
//! (BENCHMARKS.md, "Per-op profile of the shipped small models").
//!
//! ```text
//! op_profile [--runs N] [--kernel NAME] [--schedule untiled|default|tiles:WxH|streamed:BxS]...
//!            --image IMAGE.png MODEL.asq...
//! ```
//! For every model and schedule (default: `untiled` and `default`, `ExtractConfig::default()`):
//! the model prepared for the kernel (`--kernel` forces one, else the engine detects it) and
//! planned once, one warm-up run, then `N` (default 9) runs of `extract_observed` on this
//! thread. An `ExtractObserver` reads this thread's CPU clock (`CLOCK_THREAD_CPUTIME_ID`: on a
//! shared machine it leaves out the time the thread waited for a core) at each stage's begin
//! and end, so each op's time is its own calls' CPU time summed over tiles or strips, and the
//! table is the median over the runs of each cell. The clock costs a system call per read
//! (about 0.3 µs here), which a streamed run's thousands of stages add to its total. "Other" is the run's time outside every stage (the driver, the
//! sink, copies of F_k's fusion region). MACs per kind are counted from the graph and the map
//! sizes and checked against `Plan::macs().untiled`; GMAC/s credits a kind with its untiled
//! MACs, so a tiled schedule's halo recomputation shows as a lower rate.

use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::collections::HashMap;
use std::path::PathBuf;

use autoscaler::conv::ConvKernel;
use autoscaler::graph::{Input, Net, OpKind};
use autoscaler::{
    extract_observed, extract_planned, DescriptorTile, ExtractConfig, ExtractObserver, ImageView,
    Model, PixelFormat, Plan, Prepared, Stage,
};
use autoscaler_tools::cli::input::load_image;

/// This thread's CPU time in nanoseconds.
fn thread_cpu_ns() -> u64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid, writable timespec; the call writes only it.
    let ok = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) } == 0;
    if ok {
        t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
    } else {
        0
    }
}

/// CPU nanoseconds per stage, summed over one run.
#[derive(Default)]
struct Profile {
    started: Cell<u64>,
    nanos: RefCell<HashMap<Stage, u64>>,
}

impl ExtractObserver for Profile {
    fn begin(&self, _stage: Stage) {
        self.started.set(thread_cpu_ns());
    }
    fn end(&self, stage: Stage) {
        let ns = thread_cpu_ns().saturating_sub(self.started.get());
        *self.nanos.borrow_mut().entry(stage).or_default() += ns;
    }
}

/// The row an op's time goes to: its kind, with what sets a kernel's cost.
fn op_label(model: &Model<'_>, op: usize) -> String {
    let o = &model.graph().ops()[op];
    match o.kind {
        OpKind::Conv {
            layer,
            kernel,
            stride,
            depthwise,
            residual,
            ..
        } => {
            let rec = model.layer(layer).map(|l| l.record);
            let (cin, cout) = rec.map_or((0, 0), |r| (r.in_channels, r.out_channels));
            let res = if residual.is_some() {
                " + residual"
            } else {
                ""
            };
            if depthwise {
                format!("depthwise {kernel}×{kernel} s{stride}{res}")
            } else {
                format!("conv {kernel}×{kernel} s{stride}, {cin}→{cout}{res}")
            }
        }
        OpKind::Relu => "relu".into(),
        OpKind::Upsample { .. } => "upsample (bilinear)".into(),
        OpKind::Concat { .. } => "concat (requantize)".into(),
        OpKind::Add { .. } => "add (requantize)".into(),
    }
}

fn stage_label(model: &Model<'_>, stage: &Stage) -> (String, Option<usize>) {
    match *stage {
        Stage::Pyramid { scale } => ("pyramid level".into(), Some(scale)),
        Stage::Op { op, scale } => (op_label(model, op), Some(scale)),
        Stage::Softmax { scale } => ("attention softmax".into(), Some(scale)),
        Stage::Fuse => ("fusion".into(), None),
        Stage::Normalize => ("L2 normalisation".into(), None),
        _ => ("other stage".into(), None),
    }
}

/// Untiled MACs of every op at every scale, keyed by label: the graph walked with the map
/// sizes of NUMERICS.md §2 and §11.
fn macs_by_label(model: &Model<'_>, w: usize, h: usize) -> BTreeMap<String, u64> {
    let graph = model.graph();
    let mut out = BTreeMap::new();
    for (k, scale) in model.scales().iter().enumerate() {
        let level = (scale.size(w).unwrap_or(0), scale.size(h).unwrap_or(0));
        let mut maps = vec![(0usize, 0usize); graph.ops().len()];
        for (i, op) in graph.ops().iter().enumerate() {
            let input = match op.input {
                Input::Level => level,
                Input::Op(j) => maps[j],
            };
            maps[i] = match op.kind {
                OpKind::Conv { stride, .. } => (input.0.div_ceil(stride), input.1.div_ceil(stride)),
                OpKind::Upsample { to } => maps[to],
                _ => input,
            };
            if op.net == Net::Attention && model.unit_scale() != Some(k) {
                continue;
            }
            if let OpKind::Conv {
                layer,
                kernel,
                depthwise,
                ..
            } = op.kind
            {
                let Some(rec) = model.layer(layer).map(|l| l.record) else {
                    continue;
                };
                let per_pixel = if depthwise {
                    kernel * kernel * rec.out_channels as usize
                } else {
                    kernel * kernel * rec.in_channels as usize * rec.out_channels as usize
                };
                *out.entry(op_label(model, i)).or_default() +=
                    (maps[i].0 * maps[i].1 * per_pixel) as u64;
            }
        }
    }
    out
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn config_of(name: &str) -> Result<ExtractConfig, String> {
    let size = |s: &str| -> Result<(usize, usize), String> {
        let (a, b) = s.split_once('x').ok_or(format!("{name}: expected WxH"))?;
        let n = |v: &str| v.parse::<usize>().map_err(|e| format!("{name}: {e}"));
        Ok((n(a)?, n(b)?))
    };
    match name.split_once(':') {
        None if name == "untiled" => Ok(ExtractConfig::untiled()),
        None if name == "default" => Ok(ExtractConfig::default()),
        Some(("tiles", s)) => size(s).map(|(w, h)| ExtractConfig::new(w, h)),
        Some(("streamed", s)) => size(s).map(|(b, s)| ExtractConfig::streamed(b, s)),
        _ => Err(format!(
            "--schedule {name}: untiled, default, tiles:WxH or streamed:BxS"
        )),
    }
}

struct Args {
    runs: usize,
    kernel: Option<String>,
    schedules: Vec<String>,
    image: PathBuf,
    models: Vec<PathBuf>,
}

fn parse_args() -> Result<Args, String> {
    let mut it = std::env::args().skip(1);
    let (mut runs, mut kernel, mut schedules, mut image, mut models) =
        (9, None, vec![], None, vec![]);
    while let Some(a) = it.next() {
        let mut value = || it.next().ok_or(format!("{a} needs a value"));
        match a.as_str() {
            "--runs" => runs = value()?.parse().map_err(|e| format!("--runs: {e}"))?,
            "--kernel" => kernel = Some(value()?),
            "--schedule" => schedules.push(value()?),
            "--image" => image = Some(PathBuf::from(value()?)),
            _ if a.starts_with("--") => return Err(format!("unknown flag {a}")),
            _ => models.push(PathBuf::from(a)),
        }
    }
    if schedules.is_empty() {
        schedules = vec!["untiled".into(), "default".into()];
    }
    if models.is_empty() {
        return Err("no model given".into());
    }
    Ok(Args {
        runs: runs.max(1),
        kernel,
        schedules,
        image: image.ok_or("--image is required")?,
        models,
    })
}

fn run() -> Result<(), String> {
    let args = parse_args()?;
    let image = load_image(&args.image).map_err(|e| e.to_string())?;
    let (w, h) = (image.width(), image.height());
    for path in &args.models {
        let blob = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let model = Model::parse(&blob).map_err(|e| format!("{}: {e}", path.display()))?;
        let kernel = match &args.kernel {
            Some(name) => ConvKernel::by_name(name)
                .ok_or(format!("--kernel {name}: not a kernel this CPU runs"))?,
            None => ConvKernel::detect(),
        };
        let (fmt, channels) = match model.input() {
            autoscaler::InputKind::Gray => (PixelFormat::Gray8, 1),
            autoscaler::InputKind::Rgb => (PixelFormat::Rgb8, 3),
        };
        let pixels = image.model_pixels(channels);
        let view = ImageView::packed(&pixels, w, h, fmt).map_err(|e| e.to_string())?;
        let mut memory = vec![0i64; autoscaler::prepared_len(&model, kernel)];
        let prepared = Prepared::new(&model, kernel, &mut memory).map_err(|e| e.to_string())?;
        let macs = macs_by_label(&model, w, h);
        let name = path.file_name().map_or("?".into(), |n| n.to_string_lossy());
        for schedule in &args.schedules {
            let config = config_of(schedule)?;
            let plan = Plan::new(&model, w, h, &config).map_err(|e| e.to_string())?;
            let counted: u64 = macs.values().sum();
            if counted != plan.macs().untiled {
                eprintln!(
                    "op_profile: {name}: counted {counted} MACs, Plan::macs().untiled {}",
                    plan.macs().untiled
                );
            }
            let mut scratch = vec![0i8; plan.scratch_len()];
            let mut runs: Vec<(f64, HashMap<Stage, u64>)> = vec![];
            for i in 0..=args.runs {
                let profile = Profile::default();
                let mut sink = |_: &DescriptorTile<'_>| Ok::<(), std::convert::Infallible>(());
                let t = thread_cpu_ns();
                extract_observed(&prepared, &plan, &view, &mut scratch, &mut sink, &profile)
                    .map_err(|e| format!("{name}: {e:?}"))?;
                let total = thread_cpu_ns().saturating_sub(t) as f64 * 1e-6;
                if i > 0 {
                    runs.push((total, profile.nanos.into_inner()));
                }
            }
            // (label, scale) → ms per run.
            let mut cells: BTreeMap<(String, Option<usize>), Vec<f64>> = BTreeMap::new();
            let mut other = vec![];
            for (total, nanos) in &runs {
                let mut per: BTreeMap<(String, Option<usize>), f64> = BTreeMap::new();
                for (stage, ns) in nanos {
                    *per.entry(stage_label(&model, stage)).or_default() += *ns as f64 * 1e-6;
                }
                other.push(total - per.values().sum::<f64>());
                for (key, v) in per {
                    cells.entry(key).or_default().push(v);
                }
            }
            let total = median(runs.iter().map(|r| r.0).collect());
            // The same runs without the observer: the schedule's own time, without the
            // clock's reads (thousands for a streamed run).
            let mut plain = vec![];
            for _ in 0..args.runs {
                let mut sink = |_: &DescriptorTile<'_>| Ok::<(), std::convert::Infallible>(());
                let t = thread_cpu_ns();
                extract_planned(&prepared, &plan, &view, &mut scratch, &mut sink)
                    .map_err(|e| format!("{name}: {e:?}"))?;
                plain.push(thread_cpu_ns().saturating_sub(t) as f64 * 1e-6);
            }
            let plain = median(plain);
            let scales = model.scales().len();
            let mut rows: BTreeMap<String, (Vec<f64>, f64)> = BTreeMap::new();
            for ((label, scale), v) in cells {
                let m = median(v);
                let row = rows
                    .entry(label)
                    .or_insert_with(|| (vec![0.0; scales + 1], 0.0));
                row.0[scale.unwrap_or(scales)] += m;
                row.1 += m;
            }
            let mut rows: Vec<_> = rows.into_iter().collect();
            rows.sort_by(|a, b| b.1 .1.total_cmp(&a.1 .1));
            println!(
                "\n**{name}**, {w}×{h}, `{schedule}` ({}; {} tiles or strips), kernel `{}`, \
                 one thread: **{plain:.2} ms** CPU without the observer ({:.1} GMAC/s \
                 effective), {total:.2} ms with it (the table), medians of {} runs; \
                 {:.1} M MACs untiled (×{:.2} executed), scratch {} bytes\n",
                match config.schedule {
                    autoscaler::Schedule::Tiles =>
                        format!("tiles {}×{}", plan.tile_width(), plan.tile_height()),
                    autoscaler::Schedule::Rows => format!(
                        "streamed bands {} × strips {}",
                        plan.tile_width(),
                        plan.tile_height()
                    ),
                },
                plan.tiles_x() * plan.tiles_y(),
                kernel.name(),
                plan.macs().untiled as f64 / (plain * 1e-3) * 1e-9,
                args.runs,
                plan.macs().untiled as f64 * 1e-6,
                plan.macs().overhead(),
                plan.scratch_len(),
            );
            let mut head = String::from("| op kind |");
            let mut rule = String::from("|---|");
            for (k, s) in model.scales().iter().enumerate() {
                head += &format!(" scale {k} (×{}/{}) ms |", s.den, s.num);
                rule += "---:|";
            }
            head += " once per tile ms | total ms | share | M MACs | GMAC/s |";
            rule += "---:|---:|---:|---:|---:|";
            println!("{head}\n{rule}");
            let cell = |v: f64| {
                if v == 0.0 {
                    "–".to_string()
                } else {
                    format!("{v:.2}")
                }
            };
            for (label, (per_scale, sum)) in &rows {
                let mut line = format!("| {label} |");
                for v in per_scale {
                    line += &format!(" {} |", cell(*v));
                }
                let m = macs.get(label).copied().unwrap_or(0);
                let (mm, rate) = if m == 0 {
                    ("–".to_string(), "–".to_string())
                } else {
                    (
                        format!("{:.1}", m as f64 * 1e-6),
                        format!("{:.1}", m as f64 / (sum * 1e-3) * 1e-9),
                    )
                };
                line += &format!(" {sum:.2} | {:.1} % | {mm} | {rate} |", sum / total * 100.0);
                println!("{line}");
            }
            let other = median(other);
            let mut line = String::from("| other (driver, sink, copies) |");
            for _ in 0..=scales {
                line += " |";
            }
            line += &format!(" {other:.2} | {:.1} % | | |", other / total * 100.0);
            println!("{line}");
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("op_profile: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
