//! End-to-end extraction at 160×120 and 320×240, and the 3×3 conv kernel alone; throughput is
//! reported in MAC/s (criterion's "elem/s" = MAC/s; each benchmark also prints its MAC count).
//!
//! Model: `AUTOSCALER_BENCH_MODEL=path/to/model.asq` if set, else the shipped
//! `model-weights/autoscaler-x4-c32.asq` if it exists, else a random blob with the shipped model's shape (x4, C = 32, 5 + 4 blocks, RGB),
//! which runs exactly the same arithmetic. Tile size: `AUTOSCALER_BENCH_TILE=WxH` (default 32x32).
//! The conv kernel is timed in every shape this CPU runs (`ConvKernel::available()`); build with
//! `RUSTFLAGS="-C target-cpu=native" CARGO_TARGET_DIR=target/native` for the AVX-512 VNNI one.

#[path = "../tests/engine_common/mod.rs"]
mod engine_common;

use autoscaler::conv::{conv, ConvKernel, ConvParams, Frame, MapMut};
use autoscaler::ops::MapRef;
use autoscaler::plan::{Interval, Rect};
use autoscaler::{
    extract, extract_prepared, prepared_len, scratch_len, DescriptorTile, ExtractConfig, ImageView,
    Model, PixelFormat, Plan, Prepared,
};
use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use engine_common::{random_blob, random_image, Rng, Spec};
use std::time::Duration;

fn load_blob() -> (Vec<u8>, String) {
    if let Ok(p) = std::env::var("AUTOSCALER_BENCH_MODEL") {
        let b = std::fs::read(&p).unwrap_or_else(|e| panic!("AUTOSCALER_BENCH_MODEL={p}: {e}"));
        return (b, p);
    }
    let shipped = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/model-weights/autoscaler-x4-c32.asq"
    );
    if let Ok(b) = std::fs::read(shipped) {
        return (b, shipped.to_string());
    }
    let mut rng = Rng::new(2017);
    (
        random_blob(&Spec::x4(32), &mut rng),
        "random x4-c32 blob".to_string(),
    )
}

fn tile() -> (usize, usize) {
    std::env::var("AUTOSCALER_BENCH_TILE")
        .ok()
        .and_then(|s| {
            let (w, h) = s.split_once('x')?;
            Some((w.parse().ok()?, h.parse().ok()?))
        })
        .unwrap_or((32, 32))
}

fn end_to_end(c: &mut Criterion) {
    let (blob, name) = load_blob();
    let model = Model::parse(&blob).expect("benchmark model parses");
    let fmt = match model.input() {
        autoscaler::InputKind::Gray => PixelFormat::Gray8,
        autoscaler::InputKind::Rgb => PixelFormat::Rgb8,
    };
    let (tw, th) = tile();
    let mut group = c.benchmark_group("extract");
    group.sample_size(10);
    group.warm_up_time(Duration::from_millis(1));
    group.measurement_time(Duration::from_secs(1));
    for (w, h) in [(160usize, 120usize), (320, 240)] {
        let mut rng = Rng::new(7);
        let pixels = random_image(w, h, fmt, &mut rng);
        let img = ImageView::packed(&pixels, w, h, fmt).unwrap();
        let cfg = ExtractConfig::new(tw, th);
        let plan = Plan::new(&model, w, h, &cfg).unwrap();
        let macs = plan.macs();
        eprintln!(
            "extract {w}x{h} ({name}), tile {tw}x{th}: {} MACs tiled, {} untiled (x{:.2}), scratch {} bytes",
            macs.tiled,
            macs.untiled,
            macs.overhead(),
            plan.scratch_len()
        );
        // `extract` is unprepared: the plan's scratch and the kernel's packing space.
        let mut scratch = vec![0i8; scratch_len(&model, w, h, &cfg).unwrap()];
        group.throughput(Throughput::Elements(macs.tiled));
        group.bench_function(format!("{w}x{h}"), |b| {
            b.iter(|| {
                let mut sum = 0i64;
                extract(
                    &model,
                    &img,
                    &cfg,
                    &mut scratch,
                    &mut |t: &DescriptorTile<'_>| {
                        sum += t.descriptors.iter().map(|&d| i64::from(d)).sum::<i64>();
                        Ok::<(), ()>(())
                    },
                )
                .unwrap();
                black_box(sum)
            })
        });
    }
    group.finish();
}

fn conv_kernel(c: &mut Criterion) {
    let (blob, _) = load_blob();
    let model = Model::parse(&blob).unwrap();
    let layer = model.layer(1).expect("a C → C 3×3 layer");
    let cin = usize::from(layer.record.in_channels);
    let cout = usize::from(layer.record.out_channels);
    let (w, h) = (64usize, 64usize);
    let map = Rect {
        x: Interval { start: 0, end: w },
        y: Interval { start: 0, end: h },
    };
    let in_frame = Frame::of(&map, cin);
    let out_frame = Frame::of(&map, cout);
    let mut rng = Rng::new(3);
    let input: Vec<i8> = rng
        .bytes(w * h * cin)
        .into_iter()
        .map(|b| b as i8)
        .collect();
    let mut output = vec![0i8; w * h * cout];
    let macs = (w * h * 9 * cin * cout) as u64;
    eprintln!(
        "conv3x3 {w}x{h}x{cin} -> {cout}: {macs} MACs; native kernel {:?}",
        ConvKernel::detect()
    );
    let mut group = c.benchmark_group("conv3x3");
    group.sample_size(20);
    group.throughput(Throughput::Elements(macs));
    // Every kernel this CPU runs (the VNNI one where cpuid reports it).
    for kernel in ConvKernel::available() {
        group.bench_function(format!("{w}x{h}_c{cin}_{kernel:?}"), |b| {
            b.iter(|| {
                conv(
                    kernel,
                    &ConvParams::of(&layer),
                    &MapRef {
                        data: &input,
                        frame: in_frame,
                        width: w,
                        height: h,
                    },
                    &mut MapMut {
                        data: &mut output,
                        frame: out_frame,
                        width: w,
                        height: h,
                    },
                    &map,
                )
                .unwrap();
                black_box(output[0])
            })
        });
    }
    group.finish();
}

/// Extraction with the native kernel, the model unprepared (the kernel prepares each layer for
/// every tile and scale) and prepared once (`autoscaler::prepare`), at 160×120 on tiles of
/// 8×8, 16×16 and 32×32 and untiled.
fn prepare_once(c: &mut Criterion) {
    let (blob, name) = load_blob();
    let model = Model::parse(&blob).expect("benchmark model parses");
    let fmt = match model.input() {
        autoscaler::InputKind::Gray => PixelFormat::Gray8,
        autoscaler::InputKind::Rgb => PixelFormat::Rgb8,
    };
    let kernel = ConvKernel::detect();
    let mut memory = vec![0i64; prepared_len(&model, kernel)];
    eprintln!(
        "prepare ({name}) for {kernel:?}: {} bytes of prepared memory",
        memory.len() * 8
    );
    let prepared = Prepared::new(&model, kernel, &mut memory).unwrap();
    let (w, h) = (160usize, 120usize);
    let mut rng = Rng::new(7);
    let pixels = random_image(w, h, fmt, &mut rng);
    let img = ImageView::packed(&pixels, w, h, fmt).unwrap();
    let mut group = c.benchmark_group("prepare");
    group.sample_size(10);
    group.warm_up_time(Duration::from_millis(1));
    group.measurement_time(Duration::from_secs(2));
    for (tw, th) in [(8usize, 8usize), (16, 16), (32, 32), (w, h)] {
        let cfg = ExtractConfig::new(tw, th).with_kernel(Some(kernel));
        let plan = Plan::new(&model, w, h, &cfg).unwrap();
        // Enough for the unprepared run, which also packs each layer's form into it.
        let mut scratch = vec![0i8; scratch_len(&model, w, h, &cfg).unwrap()];
        group.throughput(Throughput::Elements(plan.macs().tiled));
        let mut sink = |t: &DescriptorTile<'_>| {
            black_box(t.descriptors[0]);
            Ok::<(), ()>(())
        };
        group.bench_function(format!("{w}x{h}_tile{tw}x{th}_unprepared"), |b| {
            b.iter(|| extract(&model, &img, &cfg, &mut scratch, &mut sink).unwrap())
        });
        group.bench_function(format!("{w}x{h}_tile{tw}x{th}_prepared"), |b| {
            b.iter(|| extract_prepared(&prepared, &img, &cfg, &mut scratch, &mut sink).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, conv_kernel, end_to_end, prepare_once);
criterion_main!(benches);
