//! The engine against the whole-image reference, and bit-identity across tile and image sizes
//! (NUMERICS.md §9).

mod engine_common;

use autoscaler::{ExtractConfig, ImageView, Model, PixelFormat};
use engine_common::{random_blob, random_image, reference, run_engine, Rng, Spec};

fn check(spec: &Spec, sizes: &[(usize, usize)], tiles: &[(usize, usize)], seed: u64) {
    let mut rng = Rng::new(seed);
    let blob = random_blob(spec, &mut rng);
    let model = Model::parse(&blob).unwrap();
    let fmt = match spec.input {
        autoscaler::InputKind::Gray => PixelFormat::Gray8,
        autoscaler::InputKind::Rgb => PixelFormat::Rgb8,
    };
    let attention = spec.variant == autoscaler::Variant::Attention;
    for &(w, h) in sizes {
        let pixels = random_image(w, h, fmt, &mut rng);
        let img = ImageView::packed(&pixels, w, h, fmt).unwrap();
        let want = reference(&model, &img);
        let (untiled, untiled_att) = run_engine(&model, &img, &ExtractConfig::untiled(), attention);
        assert_eq!(
            untiled, want.descriptors,
            "untiled vs reference, {w}x{h}, {spec:?}"
        );
        if attention {
            assert_eq!(
                untiled_att, want.attention,
                "attention vs reference, {w}x{h}"
            );
        }
        // Not a degenerate model: descriptors are not all saturated or constant.
        let distinct = {
            let mut seen = [false; 256];
            for &d in &untiled {
                seen[d as u8 as usize] = true;
            }
            seen.iter().filter(|&&s| s).count()
        };
        assert!(
            distinct > 8 || untiled.len() < 64,
            "only {distinct} distinct descriptor values"
        );
        for &(tw, th) in tiles {
            let (d, a) = run_engine(&model, &img, &ExtractConfig::new(tw, th), attention);
            assert_eq!(d, untiled, "tile {tw}x{th} on {w}x{h}, {spec:?}");
            if attention {
                assert_eq!(a, untiled_att, "attention, tile {tw}x{th} on {w}x{h}");
            }
            let (d, a) = run_engine(&model, &img, &ExtractConfig::streamed(tw, th), attention);
            assert_eq!(d, untiled, "streamed {tw}x{th} on {w}x{h}, {spec:?}");
            if attention {
                assert_eq!(a, untiled_att, "attention, streamed {tw}x{th} on {w}x{h}");
            }
        }
    }
}

const TILES: &[(usize, usize)] = &[(1, 1), (3, 2), (5, 7), (8, 8), (16, 3), (100, 100)];

#[test]
fn single_matches_reference_for_every_tiling() {
    check(
        &Spec::single(4, 2),
        &[(1, 1), (2, 3), (9, 7), (17, 12)],
        TILES,
        1,
    );
}

#[test]
fn gray_single_matches_reference() {
    check(
        &Spec::single(3, 1).gray(),
        &[(1, 1), (7, 5), (13, 9)],
        TILES,
        2,
    );
}

#[test]
fn concat_matches_reference_for_every_tiling() {
    check(
        &Spec::concat(3, 2, &[(1, 1), (2, 1)]),
        &[(1, 1), (5, 3), (11, 9)],
        TILES,
        3,
    );
}

#[test]
fn concat_without_unit_factor() {
    check(
        &Spec::concat(2, 1, &[(3, 2), (1, 3), (5, 1)]),
        &[(1, 2), (7, 10)],
        TILES,
        4,
    );
}

#[test]
fn x2_attention_matches_reference_for_every_tiling() {
    check(
        &Spec::attention(4, 2, 2, &[(1, 1), (2, 1)]),
        &[(1, 1), (3, 1), (10, 7), (15, 13)],
        TILES,
        5,
    );
}

#[test]
fn x4_attention_matches_reference_for_every_tiling() {
    check(
        &Spec::x4(4),
        &[(1, 1), (6, 5), (13, 11)],
        &[(1, 1), (4, 3), (7, 7), (64, 64)],
        6,
    );
}

#[test]
fn three_scales_unit_last_gray() {
    check(
        &Spec::attention(3, 1, 3, &[(1, 2), (3, 2), (1, 1)]).gray(),
        &[(2, 2), (9, 8)],
        &[(1, 1), (2, 5), (6, 4)],
        7,
    );
}

#[test]
fn extreme_factors() {
    check(
        &Spec::concat(2, 1, &[(16, 1), (1, 16)]),
        &[(1, 1), (5, 3), (20, 17)],
        &[(1, 1), (3, 3), (7, 2)],
        8,
    );
}

/// Random model shapes, factor lists, image sizes and tiles, each against the reference.
#[test]
fn random_configurations_match_reference() {
    let mut rng = Rng::new(99);
    let factors: [(u8, u8); 9] = [
        (1, 1),
        (2, 1),
        (1, 2),
        (3, 2),
        (2, 3),
        (5, 4),
        (7, 3),
        (1, 3),
        (4, 1),
    ];
    for case in 0..500 {
        let k = 1 + rng.below(4) as usize;
        let mut scales: Vec<(u8, u8)> = Vec::new();
        while scales.len() < k {
            let f = factors[rng.below(factors.len() as u64) as usize];
            if !scales
                .iter()
                .any(|&(n, d)| u16::from(n) * u16::from(f.1) == u16::from(f.0) * u16::from(d))
            {
                scales.push(f);
            }
        }
        let c = 1 + rng.below(5) as u16;
        let fb = 1 + rng.below(2) as u8;
        let spec = match (k, rng.below(2)) {
            (1, _) => Spec::single(c, fb),
            (_, 0) => Spec::concat(c, fb, &scales),
            _ => {
                if !scales.contains(&(1, 1)) {
                    scales[0] = (1, 1);
                }
                Spec::attention(c, fb, 1 + rng.below(2) as u8, &scales)
            }
        };
        let spec = if rng.below(3) == 0 { spec.gray() } else { spec };
        let blob = random_blob(&spec, &mut rng);
        let model = Model::parse(&blob).unwrap();
        let fmt = match spec.input {
            autoscaler::InputKind::Gray => PixelFormat::Gray8,
            autoscaler::InputKind::Rgb => PixelFormat::Rgb8,
        };
        let (w, h) = (1 + rng.below(13) as usize, 1 + rng.below(11) as usize);
        let pixels = random_image(w, h, fmt, &mut rng);
        let img = ImageView::packed(&pixels, w, h, fmt).unwrap();
        let want = reference(&model, &img);
        let tile = (1 + rng.below(9) as usize, 1 + rng.below(9) as usize);
        let attention = spec.variant == autoscaler::Variant::Attention;
        let (d, a) = run_engine(&model, &img, &ExtractConfig::new(tile.0, tile.1), attention);
        assert_eq!(
            d, want.descriptors,
            "case {case}: {spec:?} {w}x{h} tile {tile:?}"
        );
        if attention {
            assert_eq!(a, want.attention, "case {case}");
        }
    }
}

/// The parts of a run (`ExtractConfig::with_part`, one per thread) compute disjoint tile rows
/// (bands, streamed) whose union is the whole map, with the same scratch; a part that does not
/// exist is an error.
#[test]
fn parts_together_give_the_whole_map() {
    let mut rng = Rng::new(31);
    let blob = random_blob(&Spec::x4(4), &mut rng);
    let model = Model::parse(&blob).unwrap();
    let (w, h) = (23, 17);
    let pixels = random_image(w, h, PixelFormat::Rgb8, &mut rng);
    let img = ImageView::packed(&pixels, w, h, PixelFormat::Rgb8).unwrap();
    let (whole, _) = run_engine(&model, &img, &ExtractConfig::untiled(), false);
    for config in [ExtractConfig::new(5, 4), ExtractConfig::streamed(6, 3)] {
        let n = autoscaler::scratch_len(&model, w, h, &config).unwrap();
        for count in [1, 2, 3, 7] {
            let mut map = vec![0i8; whole.len()];
            for index in 0..count {
                let part = config.with_part(index, count);
                assert_eq!(autoscaler::scratch_len(&model, w, h, &part), Ok(n));
                let mut scratch = vec![0i8; n];
                autoscaler::extract_into(&model, &img, &part, &mut scratch, &mut map, None)
                    .unwrap();
            }
            assert_eq!(map, whole, "{count} parts of {config:?}");
        }
        for (index, count) in [(0, 0), (3, 3)] {
            assert_eq!(
                autoscaler::scratch_len(&model, w, h, &config.with_part(index, count)),
                Err(autoscaler::Error::InvalidPart { index, count })
            );
        }
    }
}

/// A graph whose residual an Add reads again after the residual conv (found by the `capi`
/// fuzz target, `tests/data/fuzz/residual-read-twice.asq`): the conv cannot overwrite its
/// residual and gets a slot of its own, which the tiled plans sized as if it worked in place,
/// so untiled and tiled runs failed with `KernelShape` where the streamed one ran. Every
/// schedule and every kernel must now give the streamed run's bytes.
#[test]
fn a_residual_read_again_gets_a_slot_of_its_own() {
    let blob = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/fuzz/residual-read-twice.asq"
    ))
    .unwrap();
    let model = Model::parse(&blob).unwrap();
    let mut rng = Rng::new(41);
    let (w, h) = (12, 8);
    let pixels = random_image(w, h, PixelFormat::Rgb8, &mut rng);
    let img = ImageView::new(&pixels, w, h, w * 3, PixelFormat::Rgb8).unwrap();
    let (expected, _) = run_engine(&model, &img, &ExtractConfig::default(), false);
    let configs = [
        ExtractConfig::untiled(),
        ExtractConfig::new(5, 3),
        ExtractConfig::new(16, 16),
        ExtractConfig::streamed(4, 2),
    ];
    for config in configs {
        for kernel in autoscaler::conv::ConvKernel::available() {
            let config = config.with_kernel(Some(kernel));
            let (got, _) = run_engine(&model, &img, &config, false);
            assert_eq!(got, expected, "{config:?}");
        }
    }
}
