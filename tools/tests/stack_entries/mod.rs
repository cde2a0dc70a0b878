//! The public entry points whose stack issue 41 item 4 bounds, each runnable on a thread of a
//! given stack size: shared by the `stack_probe` example (which `tools/scripts/stack.sh`
//! bisects) and the `stack_bound` test (every entry on a 64 KiB thread).
#![allow(dead_code)]

use std::borrow::Cow;

use autoscaler::conv::{conv, ConvKernel, ConvParams, Frame, MapMut};
use autoscaler::map::{Interval, Rect};
use autoscaler::ops::MapRef;
use autoscaler::{
    extract, extract_into, extract_observed, extract_planned, extract_prepared, prepared_len,
    scratch_len, DescriptorTile, ExtractConfig, ExtractObserver, ImageView, InputKind, LayerKind,
    Model, PixelFormat, Plan, Prepared, Stage,
};
use autoscaler_tools::cli::backend::Backend;
use autoscaler_tools::cli::input::InputImage;
use autoscaler_tools::flow::{interpolate, seeds_from_matches, InterpolationOptions};
use autoscaler_tools::matching::{
    grid_points, match_points, DescriptorMap, MatchOptions, WholeImageSearch,
};
use autoscaler_tools::npy::AnyDescriptorMap;

/// Image size every entry runs on.
pub const WIDTH: usize = 40;
/// See [`WIDTH`].
pub const HEIGHT: usize = 32;

/// The schedules of the extraction entry points.
const SCHEDULES: [&str; 5] = ["rows", "streamed", "tiles", "untiled", "part"];

/// Every entry point name this CPU runs (`ENTRY` or `ENTRY/SCHEDULE/KERNEL`).
pub fn names() -> Vec<String> {
    let kernels: Vec<&str> = ConvKernel::available().iter().map(|k| k.name()).collect();
    let mut names = vec!["baseline".to_string(), "parse".into(), "scratch_len".into()];
    names.push("plan".into());
    for k in &kernels {
        names.push(format!("prepare/{k}"));
    }
    for entry in ["extract", "extract_prepared"] {
        for s in SCHEDULES {
            for k in &kernels {
                names.push(format!("{entry}/{s}/{k}"));
            }
        }
    }
    for entry in ["extract_into", "extract_planned", "extract_observed"] {
        for k in &kernels {
            names.push(format!("{entry}/rows/{k}"));
        }
    }
    for entry in ["conv", "conv_prepared"] {
        for k in &kernels {
            names.push(format!("{entry}/{k}"));
        }
    }
    for entry in [
        "tools/extract",
        "tools/match",
        "tools/match_whole",
        "tools/match_whole_exhaustive",
        "tools/flow",
    ] {
        names.push(entry.into());
    }
    names
}

/// Runs `entry` with the model `blob` on a thread of `stack` bytes (the model parsed and the
/// image made outside it, except for `parse`) and returns a checksum of what it computed.
pub fn run_on_stack(entry: &str, blob: &[u8], stack: usize) -> Result<u64, String> {
    let model = Model::parse(blob).map_err(|e| e.to_string())?;
    let image = test_image(&model, 0);
    std::thread::scope(|s| {
        std::thread::Builder::new()
            .stack_size(stack)
            .spawn_scoped(s, || run(entry, blob, &model, &image))
            .map_err(|e| e.to_string())?
            .join()
            .map_err(|_| format!("{entry} panicked"))?
    })
}

/// The pixels of a deterministic `WIDTH × HEIGHT` picture in the model's input format,
/// shifted right by `shift` pixels (for matching).
pub fn test_image(model: &Model<'_>, shift: usize) -> Vec<u8> {
    let channels = model.input().channels();
    let mut pixels = Vec::with_capacity(WIDTH * HEIGHT * channels);
    for y in 0..HEIGHT {
        for x in 0..WIDTH {
            let xs = x + 64 - shift;
            for c in 0..channels {
                let v = (xs * 37 + y * 91 + c * 53) ^ (xs * y + 7 * c);
                pixels.push((v % 251) as u8);
            }
        }
    }
    pixels
}

fn format_of(model: &Model<'_>) -> PixelFormat {
    if model.input() == InputKind::Gray {
        PixelFormat::Gray8
    } else {
        PixelFormat::Rgb8
    }
}

/// FNV-1a over `bytes`, continuing from `h`.
fn fnv(mut h: u64, bytes: impl IntoIterator<Item = u8>) -> u64 {
    for b in bytes {
        h = (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
    }
    h
}

const FNV0: u64 = 0xcbf2_9ce4_8422_2325;

fn config_of(schedule: &str) -> Result<ExtractConfig, String> {
    Ok(match schedule {
        "rows" => ExtractConfig::default(),
        "streamed" => ExtractConfig::streamed(16, 4),
        "tiles" => ExtractConfig::new(16, 16),
        "untiled" => ExtractConfig::untiled(),
        "part" => ExtractConfig::new(16, 8).with_part(1, 2),
        _ => return Err(format!("no schedule {schedule}")),
    })
}

fn kernel_of(name: &str) -> Result<ConvKernel, String> {
    ConvKernel::by_name(name).ok_or_else(|| format!("kernel {name} not on this CPU"))
}

struct NoObserver;
impl ExtractObserver for NoObserver {
    fn begin(&self, _: Stage) {}
    fn end(&self, _: Stage) {}
}

/// The entry point itself, on the current thread: a dispatch to one out-of-line function per
/// entry, so that only that entry's frames are on the stack.
pub fn run(entry: &str, blob: &[u8], model: &Model<'_>, pixels: &[u8]) -> Result<u64, String> {
    let parts: Vec<&str> = entry.split('/').collect();
    match parts.as_slice() {
        ["baseline"] => Ok(FNV0),
        ["parse"] => run_parse(blob),
        ["scratch_len"] => run_scratch_len(model),
        ["plan"] => run_plan(model),
        ["prepare", k] => run_prepare(model, kernel_of(k)?),
        [e @ ("extract" | "extract_into"), s, k] => run_unprepared(
            e,
            model,
            pixels,
            config_of(s)?.with_kernel(Some(kernel_of(k)?)),
        ),
        [e @ ("extract_prepared" | "extract_planned" | "extract_observed"), s, k] => {
            run_prepared(e, model, pixels, config_of(s)?, kernel_of(k)?)
        }
        [e @ ("conv" | "conv_prepared"), k] => {
            run_conv(model, kernel_of(k)?, *e == "conv_prepared")
        }
        ["tools", what] => run_tools(what, blob, model),
        _ => Err(format!("no entry point {entry}")),
    }
}

fn err(e: autoscaler::Error) -> String {
    e.to_string()
}

fn sink_err(e: autoscaler::ExtractError<String>) -> String {
    match e {
        autoscaler::ExtractError::Engine(e) => e.to_string(),
        autoscaler::ExtractError::Sink(e) => e,
    }
}

/// A sink hashing every tile into `sum`.
fn hashing(sum: &mut u64) -> impl FnMut(&DescriptorTile<'_>) -> Result<(), String> + '_ {
    |t: &DescriptorTile<'_>| {
        *sum = fnv(*sum, [t.x as u8, t.y as u8]);
        *sum = fnv(*sum, t.descriptors.iter().map(|&d| d as u8));
        Ok(())
    }
}

#[inline(never)]
fn run_parse(blob: &[u8]) -> Result<u64, String> {
    let m = Model::parse(blob).map_err(|e| e.to_string())?;
    Ok(m.layer_count() as u64)
}

#[inline(never)]
fn run_scratch_len(model: &Model<'_>) -> Result<u64, String> {
    let mut n = 0;
    for s in SCHEDULES {
        n ^= scratch_len(model, WIDTH, HEIGHT, &config_of(s)?).map_err(err)?;
    }
    Ok(n as u64)
}

#[inline(never)]
fn run_plan(model: &Model<'_>) -> Result<u64, String> {
    let plan = Plan::new(model, WIDTH, HEIGHT, &ExtractConfig::default()).map_err(err)?;
    Ok(plan.scratch_len() as u64)
}

#[inline(never)]
fn run_prepare(model: &Model<'_>, kernel: ConvKernel) -> Result<u64, String> {
    let mut memory = vec![0i64; prepared_len(model, kernel)];
    Prepared::new(model, kernel, &mut memory).map_err(err)?;
    Ok(fnv(FNV0, memory.iter().flat_map(|w| w.to_le_bytes())))
}

/// `extract` or `extract_into`, on [`scratch_len`] bytes of scratch.
fn run_unprepared(
    entry: &str,
    model: &Model<'_>,
    pixels: &[u8],
    config: ExtractConfig,
) -> Result<u64, String> {
    let image = ImageView::packed(pixels, WIDTH, HEIGHT, format_of(model)).map_err(err)?;
    let mut scratch = vec![0i8; scratch_len(model, WIDTH, HEIGHT, &config).map_err(err)?];
    if entry == "extract" {
        run_extract(model, &image, &config, &mut scratch)
    } else {
        run_extract_into(model, &image, &config, &mut scratch)
    }
}

#[inline(never)]
fn run_extract(
    model: &Model<'_>,
    image: &ImageView<'_>,
    config: &ExtractConfig,
    scratch: &mut [i8],
) -> Result<u64, String> {
    let mut sum = FNV0;
    extract(model, image, config, scratch, &mut hashing(&mut sum)).map_err(sink_err)?;
    Ok(sum)
}

#[inline(never)]
fn run_extract_into(
    model: &Model<'_>,
    image: &ImageView<'_>,
    config: &ExtractConfig,
    scratch: &mut [i8],
) -> Result<u64, String> {
    let mut out = vec![0i8; WIDTH * HEIGHT * model.descriptor_channels()];
    extract_into(model, image, config, scratch, &mut out, None).map_err(err)?;
    Ok(fnv(FNV0, out.iter().map(|&d| d as u8)))
}

/// A plan made outside the measured entry's frames (a caller keeps it where it likes).
#[inline(never)]
fn boxed_plan(model: &Model<'_>, config: &ExtractConfig) -> Result<Box<Plan>, String> {
    Plan::new(model, WIDTH, HEIGHT, config)
        .map(Box::new)
        .map_err(err)
}

/// `extract_prepared`, `extract_planned` or `extract_observed`, on [`Plan::scratch_len`]
/// bytes of scratch.
fn run_prepared(
    entry: &str,
    model: &Model<'_>,
    pixels: &[u8],
    config: ExtractConfig,
    kernel: ConvKernel,
) -> Result<u64, String> {
    let image = ImageView::packed(pixels, WIDTH, HEIGHT, format_of(model)).map_err(err)?;
    let mut memory = vec![0i64; prepared_len(model, kernel)];
    let prepared = Box::new(Prepared::new(model, kernel, &mut memory).map_err(err)?);
    let plan = boxed_plan(model, &config)?;
    let mut scratch = vec![0i8; plan.scratch_len()];
    match entry {
        "extract_prepared" => run_extract_prepared(&prepared, &image, &config, &mut scratch),
        _ => run_extract_planned(
            &prepared,
            &plan,
            &image,
            &mut scratch,
            entry == "extract_observed",
        ),
    }
}

#[inline(never)]
fn run_extract_prepared(
    prepared: &Prepared<'_, '_>,
    image: &ImageView<'_>,
    config: &ExtractConfig,
    scratch: &mut [i8],
) -> Result<u64, String> {
    let mut sum = FNV0;
    extract_prepared(prepared, image, config, scratch, &mut hashing(&mut sum)).map_err(sink_err)?;
    Ok(sum)
}

#[inline(never)]
fn run_extract_planned(
    prepared: &Prepared<'_, '_>,
    plan: &Plan,
    image: &ImageView<'_>,
    scratch: &mut [i8],
    observed: bool,
) -> Result<u64, String> {
    let mut sum = FNV0;
    let mut sink = hashing(&mut sum);
    if observed {
        extract_observed(prepared, plan, image, scratch, &mut sink, &NoObserver)
    } else {
        extract_planned(prepared, plan, image, scratch, &mut sink)
    }
    .map_err(sink_err)?;
    drop(sink);
    Ok(sum)
}

#[inline(never)]
fn run_conv(model: &Model<'_>, kernel: ConvKernel, prepared: bool) -> Result<u64, String> {
    let layer = (0..model.layer_count())
        .filter_map(|i| model.layer(i))
        .filter(|l| l.record.kind == LayerKind::Conv3x3)
        .max_by_key(|l| usize::from(l.record.in_channels) * usize::from(l.record.out_channels))
        .ok_or("no 3×3 layer")?;
    let (cin, cout) = (
        usize::from(layer.record.in_channels),
        usize::from(layer.record.out_channels),
    );
    let map = Rect {
        x: Interval {
            start: 0,
            end: WIDTH,
        },
        y: Interval {
            start: 0,
            end: HEIGHT,
        },
    };
    let input: Vec<i8> = (0..WIDTH * HEIGHT * cin)
        .map(|i| ((i * 37) % 251) as u8 as i8)
        .collect();
    let mut output = vec![0i8; WIDTH * HEIGHT * cout];
    let mut memory = vec![
        0i64;
        if prepared {
            prepared_len(model, kernel)
        } else {
            0
        }
    ];
    let prep = if prepared {
        Some(Prepared::new(model, kernel, &mut memory).map_err(|e| e.to_string())?)
    } else {
        None
    };
    let index = (0..model.layer_count())
        .find(|&i| model.layer(i).is_some_and(|l| l.record == layer.record))
        .ok_or("layer")?;
    let params = ConvParams {
        prepared: prep
            .as_ref()
            .map_or(autoscaler::conv::PreparedLayer::NONE, |p| p.layer(index)),
        ..ConvParams::of(&layer)
    };
    conv(
        kernel,
        &params,
        &MapRef {
            data: &input,
            frame: Frame::of(&map, cin),
            width: WIDTH,
            height: HEIGHT,
        },
        &mut MapMut {
            data: &mut output,
            frame: Frame::of(&map, cout),
            width: WIDTH,
            height: HEIGHT,
        },
        &map,
    )
    .map_err(|e| e.to_string())?;
    Ok(fnv(FNV0, output.iter().map(|&d| d as u8)))
}

/// The tools' library entry points: the CLI's extraction (`Backend::extract`, one thread),
/// local and whole-image matching of the picture against itself shifted by 3 pixels, and
/// dense flow from those matches.
#[inline(never)]
fn run_tools(what: &str, blob: &[u8], model: &Model<'_>) -> Result<u64, String> {
    let backend = Backend::from_blob("probe".into(), Cow::Owned(blob.to_vec()), false, None)
        .map_err(|e| e.0)?;
    let picture = |shift: usize| -> Result<InputImage, String> {
        let pixels = test_image(model, shift);
        let rgb: Vec<u8> = if model.input() == InputKind::Gray {
            pixels.iter().flat_map(|&v| [v, v, v]).collect()
        } else {
            pixels
        };
        let rgb = image::RgbImage::from_raw(WIDTH as u32, HEIGHT as u32, rgb).ok_or("image")?;
        Ok(InputImage {
            rgb,
            was_gray: false,
        })
    };
    let descriptors = |shift: usize| -> Result<DescriptorMap<i8>, String> {
        match backend
            .extract(&picture(shift)?, false, 1, &|_, _| {})
            .map_err(|e| e.0)?
            .descriptors
        {
            AnyDescriptorMap::Int8(d) => Ok(d),
            AnyDescriptorMap::Float(_) => Err("float descriptors".into()),
        }
    };
    let a = descriptors(0)?;
    if what == "extract" {
        return Ok(fnv(FNV0, a.data().iter().map(|&d| d as u8)));
    }
    let b = descriptors(3)?;
    let points = grid_points(WIDTH, HEIGHT, 4).map_err(|e| e.to_string())?;
    let options = MatchOptions {
        radius: 6,
        whole_image: what.starts_with("match_whole"),
        search: if what == "match_whole_exhaustive" {
            WholeImageSearch::Exhaustive
        } else {
            WholeImageSearch::CoarseToFine
        },
        threads: 1,
        ..MatchOptions::default()
    };
    let result = match_points(&a, &b, &points, &options, &|_| {}).map_err(|e| e.to_string())?;
    let mut sum = fnv(
        FNV0,
        result
            .matches
            .iter()
            .flat_map(|m| [m.x, m.y, m.x2, m.y2].map(f32::to_bits))
            .flat_map(u32::to_le_bytes),
    );
    if what == "flow" {
        let seeds =
            seeds_from_matches(&result.matches, WIDTH, HEIGHT).map_err(|e| e.to_string())?;
        let luma = autoscaler_tools::flow::edges::luma(&picture(0)?.rgb);
        let (flow, _) = interpolate(
            &luma,
            WIDTH,
            HEIGHT,
            &seeds,
            &InterpolationOptions::default(),
        )
        .map_err(|e| e.to_string())?;
        sum = fnv(
            sum,
            flow.vectors()
                .iter()
                .flat_map(|v| v.unwrap_or([f32::NAN; 2]).map(f32::to_bits))
                .flat_map(u32::to_le_bytes),
        );
    }
    Ok(sum)
}
