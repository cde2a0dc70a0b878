//! The public API's contracts: tile delivery, sink errors, buffer checks, scratch bounds, MAC
//! accounting, attention weights.

mod engine_common;

use autoscaler::digest::{digest_map, Digest};
use autoscaler::{
    extract, extract_into, scratch_len, DescriptorTile, Error, ErrorKind, ExtractConfig,
    ExtractError, FormatError, FormatErrorKind, ImageView, Model, PixelFormat, Plan,
};
use engine_common::{random_blob, random_image, run_engine, Rng, Spec};

fn setup(spec: &Spec, w: usize, h: usize, seed: u64) -> (Vec<u8>, Vec<u8>) {
    let mut rng = Rng::new(seed);
    let blob = random_blob(spec, &mut rng);
    (blob, random_image(w, h, PixelFormat::Rgb8, &mut rng))
}

#[test]
fn tiles_arrive_row_major_and_cover_the_image_once() {
    let (blob, px) = setup(&Spec::attention(3, 1, 1, &[(1, 1), (2, 1)]), 11, 7, 31);
    let model = Model::parse(&blob).unwrap();
    let img = ImageView::packed(&px, 11, 7, PixelFormat::Rgb8).unwrap();
    let cfg = ExtractConfig::new(4, 3).with_attention(true);
    let mut scratch = vec![0i8; scratch_len(&model, 11, 7, &cfg).unwrap()];
    let mut seen = [0u8; 77];
    let mut order = Vec::new();
    let mut digest = Digest::default();
    extract(
        &model,
        &img,
        &cfg,
        &mut scratch,
        &mut |t: &DescriptorTile<'_>| {
            order.push((t.y, t.x));
            assert_eq!(t.descriptors.len(), t.width * t.height * t.channels);
            assert!(t.has_attention());
            for r in 0..t.height {
                for c in 0..t.width {
                    seen[(t.y + r) * 11 + t.x + c] += 1;
                    let d = t.descriptor(c, r).unwrap();
                    digest.add_pixel(((t.y + r) * 11 + t.x + c) as u32, d);
                    let sum: u32 = (0..t.scales)
                        .map(|k| u32::from(t.attention(c, r, k).unwrap()))
                        .sum();
                    assert!(
                        (32768 - 2..=32768 + 2).contains(&sum),
                        "attention sums to {sum}"
                    );
                }
            }
            assert!(t.descriptor(t.width, 0).is_none() && t.attention(0, 0, t.scales).is_none());
            Ok::<(), ()>(())
        },
    )
    .unwrap();
    assert!(seen.iter().all(|&s| s == 1));
    let mut sorted = order.clone();
    sorted.sort();
    assert_eq!(order, sorted);
    assert_eq!(order.len(), 3 * 3);
    let (full, _) = run_engine(&model, &img, &ExtractConfig::untiled(), false);
    assert_eq!(
        digest.value(),
        digest_map(&full, 11, model.descriptor_channels())
    );
}

#[test]
fn sink_error_stops_the_run() {
    let (blob, px) = setup(&Spec::single(2, 1), 9, 9, 32);
    let model = Model::parse(&blob).unwrap();
    let img = ImageView::packed(&px, 9, 9, PixelFormat::Rgb8).unwrap();
    let cfg = ExtractConfig::new(3, 3);
    let mut scratch = vec![0i8; scratch_len(&model, 9, 9, &cfg).unwrap()];
    let mut calls = 0;
    let r = extract(
        &model,
        &img,
        &cfg,
        &mut scratch,
        &mut |_: &DescriptorTile<'_>| {
            calls += 1;
            if calls == 4 {
                Err("disk full")
            } else {
                Ok(())
            }
        },
    );
    assert_eq!(r, Err(ExtractError::Sink("disk full")));
    assert_eq!(calls, 4);
    assert_eq!(
        format!("{}", r.unwrap_err()),
        "descriptor sink failed: disk full"
    );
}

#[test]
fn extract_into_checks_output_lengths() {
    let (blob, px) = setup(&Spec::concat(2, 1, &[(1, 1), (2, 1)]), 5, 4, 33);
    let model = Model::parse(&blob).unwrap();
    assert_eq!(model.descriptor_channels(), 4);
    let img = ImageView::packed(&px, 5, 4, PixelFormat::Rgb8).unwrap();
    let cfg = ExtractConfig::default();
    let mut scratch = vec![0i8; scratch_len(&model, 5, 4, &cfg).unwrap()];
    let mut out = vec![0i8; 5 * 4 * 4 - 1];
    assert_eq!(
        extract_into(&model, &img, &cfg, &mut scratch, &mut out, None),
        Err(Error::OutputSizeMismatch {
            needed: 80,
            provided: 79
        })
    );
    let mut out = vec![0i8; 80];
    let mut att = vec![0u16; 40];
    assert_eq!(
        extract_into(&model, &img, &cfg, &mut scratch, &mut out, Some(&mut att)),
        Err(Error::NoAttention)
    );
    extract_into(&model, &img, &cfg, &mut scratch, &mut out, None).unwrap();
}

#[test]
fn scratch_is_exact_and_bounded_by_the_tile() {
    let (blob, px) = setup(&Spec::x4(3), 37, 29, 34);
    let model = Model::parse(&blob).unwrap();
    let img = ImageView::packed(&px, 37, 29, PixelFormat::Rgb8).unwrap();
    let cfg = ExtractConfig::new(8, 8);
    let n = scratch_len(&model, 37, 29, &cfg).unwrap();
    // Bytes past the stated length are never touched.
    let mut scratch = vec![0x5Ai8; n + 64];
    extract(
        &model,
        &img,
        &cfg,
        &mut scratch,
        &mut |_: &DescriptorTile<'_>| Ok::<(), ()>(()),
    )
    .unwrap();
    assert!(scratch[n..].iter().all(|&b| b == 0x5A));
    // Once the image is larger than tile + halo, scratch no longer depends on the image size.
    let a = scratch_len(&model, 200, 150, &cfg).unwrap();
    let b = scratch_len(&model, 1000, 3000, &cfg).unwrap();
    assert_eq!(a, b);
    assert!(scratch_len(&model, 200, 150, &ExtractConfig::new(16, 16)).unwrap() > a);
    // The layout adds up.
    let plan = Plan::new(&model, 200, 150, &cfg).unwrap();
    assert_eq!(plan.scratch_layout().total(), Some(plan.scratch_len()));
}

#[test]
fn mac_counts() {
    let mut rng = Rng::new(35);
    let spec = Spec::attention(4, 2, 1, &[(1, 1), (2, 1)]);
    let blob = random_blob(&spec, &mut rng);
    let model = Model::parse(&blob).unwrap();
    let (w, h) = (40usize, 30usize);
    let c = 4u64;
    // Untiled: every layer once over its level (factor 2: 20×15), attention at 40×30.
    let per_level = |area: u64| area * (9 * 3 * c + 4 * 9 * c * c);
    let attention = (w * h) as u64 * (2 * 9 * c * c + c * 2);
    let want = per_level((w * h) as u64) + per_level(20 * 15) + attention;
    let untiled = Plan::new(&model, w, h, &ExtractConfig::untiled())
        .unwrap()
        .macs();
    assert_eq!(untiled.untiled, want);
    assert_eq!(untiled.tiled, want);
    let tiled = Plan::new(&model, w, h, &ExtractConfig::new(8, 8))
        .unwrap()
        .macs();
    assert_eq!(tiled.untiled, want);
    assert!(tiled.tiled > want && tiled.overhead() > 1.0);
    let one = Plan::new(&model, w, h, &ExtractConfig::new(1, 1))
        .unwrap()
        .macs();
    assert!(one.tiled > tiled.tiled);
}

/// Plan once, extract many (`extract_planned`): the bytes of `extract_prepared` on every
/// schedule, frame after frame on one plan, and a clear error for a plan made for another
/// image size or model, or for scratch the plan does not fit.
#[test]
fn a_plan_made_once_runs_every_frame_and_is_checked() {
    use autoscaler::conv::ConvKernel;
    use autoscaler::digest::DigestSink;
    use autoscaler::{extract_planned, extract_prepared, prepared_len, Prepared};
    let spec = Spec::attention(8, 1, 1, &[(1, 1), (2, 1)]);
    let (blob, pixels) = setup(&spec, 23, 17, 41);
    let (other_blob, _) = setup(&spec, 23, 17, 42);
    let model = Model::parse(&blob).unwrap();
    let other = Model::parse(&other_blob).unwrap();
    let image = ImageView::packed(&pixels, 23, 17, PixelFormat::Rgb8).unwrap();
    let kernel = ConvKernel::detect();
    let mut memory = vec![0i64; prepared_len(&model, kernel)];
    let prepared = Prepared::new(&model, kernel, &mut memory).unwrap();
    for config in [
        ExtractConfig::new(8, 8),
        ExtractConfig::streamed(23, 1),
        ExtractConfig::streamed(9, 2),
        ExtractConfig::untiled(),
    ] {
        let plan = Plan::new(&model, 23, 17, &config).unwrap();
        assert!(plan.is_for(&model, 23, 17));
        let mut scratch = vec![0i8; plan.scratch_len()];
        let mut want = DigestSink::new(23);
        extract_prepared(&prepared, &image, &config, &mut scratch, &mut want).unwrap();
        for frame in 0..2 {
            let mut got = DigestSink::new(23);
            extract_planned(&prepared, &plan, &image, &mut scratch, &mut got).unwrap();
            assert_eq!(got.value(), want.value(), "{config:?} frame {frame}");
        }
        let short = &mut scratch[..plan.scratch_len() - 1];
        let mut sink = DigestSink::new(23);
        assert_eq!(
            extract_planned(&prepared, &plan, &image, short, &mut sink),
            Err(ExtractError::Engine(Error::ScratchTooSmall {
                needed: plan.scratch_len(),
                provided: plan.scratch_len() - 1,
            }))
        );
        let smaller = Plan::new(&model, 22, 17, &config).unwrap();
        let foreign = Plan::new(&other, 23, 17, &config).unwrap();
        assert!(!smaller.is_for(&model, 23, 17) && !foreign.is_for(&model, 23, 17));
        for plan in [&smaller, &foreign] {
            let mut sink = DigestSink::new(23);
            assert_eq!(
                extract_planned(&prepared, plan, &image, &mut scratch, &mut sink),
                Err(ExtractError::Engine(Error::PlanMismatch))
            );
        }
    }
}

/// Every error has a coarse kind (embedded-hal 1.0 style); an internal one names its site.
#[test]
fn errors_have_a_kind() {
    let short = FormatError::TooShort { len: 3, min: 64 };
    assert_eq!(short.kind(), FormatErrorKind::Truncated);
    assert_eq!(Error::from(short).kind(), ErrorKind::Model);
    let scratch = Error::ScratchTooSmall {
        needed: 2,
        provided: 1,
    };
    assert_eq!(scratch.kind(), ErrorKind::Buffer);
    assert_eq!(
        Error::InvalidPart { index: 1, count: 1 }.kind(),
        ErrorKind::Config
    );
    assert_eq!(Error::SizeOverflow.kind(), ErrorKind::Overflow);
    let site = core::panic::Location::caller();
    let internal = Error::Internal { site };
    assert_eq!(internal.kind(), ErrorKind::Internal);
    let text = internal.to_string();
    assert!(
        text.contains(site.file()) && text.contains("a bug"),
        "{text}"
    );
}
