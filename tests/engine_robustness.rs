//! Hostile input never panics: random, truncated and bit-flipped blobs (with and without a
//! repaired CRC), absurd image and tile sizes, short buffers.

mod engine_common;

use autoscaler::format::{HEADER_LEN, LAYER_RECORD_LEN};
use autoscaler::FormatErrorKind;
use autoscaler::{
    extract, scratch_len, seal, DescriptorTile, Error, ExtractConfig, ExtractError, ImageView,
    Model, PixelFormat, MAX_DIMENSION,
};
use engine_common::{random_blob, random_image, Rng, Spec};

/// Parses, and when the parse succeeds runs a tiny extraction: a corrupt blob that passes the
/// parser must still not make the engine panic.
fn parse_and_maybe_run(bytes: &[u8]) -> bool {
    let Ok(model) = Model::parse(bytes) else {
        return false;
    };
    let fmt = match model.input() {
        autoscaler::InputKind::Gray => PixelFormat::Gray8,
        autoscaler::InputKind::Rgb => PixelFormat::Rgb8,
    };
    let pixels = vec![77u8; 3 * 2 * fmt.bytes_per_pixel()];
    let img = ImageView::packed(&pixels, 3, 2, fmt).unwrap();
    let cfg = ExtractConfig::new(2, 2);
    let n = scratch_len(&model, 3, 2, &cfg).unwrap();
    let mut scratch = vec![0i8; n];
    let r = extract(
        &model,
        &img,
        &cfg,
        &mut scratch,
        &mut |_: &DescriptorTile<'_>| Ok::<(), ()>(()),
    );
    assert!(r.is_ok(), "{r:?}");
    true
}

fn specs() -> Vec<Spec> {
    vec![
        Spec::single(2, 1),
        Spec::concat(2, 1, &[(1, 1), (2, 1)]).gray(),
        Spec::attention(2, 1, 1, &[(1, 2), (1, 1), (3, 2), (2, 1)]),
    ]
}

#[test]
fn random_bytes_are_rejected() {
    let mut rng = Rng::new(21);
    for i in 0..3000 {
        let n = rng.below(600) as usize;
        let mut b = rng.bytes(n);
        if i % 2 == 0 && n >= 16 {
            b[..8].copy_from_slice(b"ASCALER\0");
            b[8..10].copy_from_slice(&1u16.to_le_bytes());
            b[12..16].copy_from_slice(&(n as u32).to_le_bytes());
            seal(&mut b);
        }
        assert!(!parse_and_maybe_run(&b));
    }
}

#[test]
fn truncated_blobs_are_rejected() {
    let mut rng = Rng::new(22);
    for spec in specs() {
        let blob = random_blob(&spec, &mut rng);
        for n in 0..blob.len() {
            let e = Model::parse(&blob[..n]).unwrap_err();
            assert!(matches!(e.kind(), FormatErrorKind::Truncated), "{e}");
            // With the length field and CRC repaired, a cut blob is rejected unless the cut
            // only lost trailing tensor bytes (then it is a different valid blob); either way
            // nothing panics.
            if n >= HEADER_LEN + 4 {
                let mut b = blob[..n].to_vec();
                b[12..16].copy_from_slice(&(n as u32).to_le_bytes());
                seal(&mut b);
                let parsed = parse_and_maybe_run(&b);
                assert!(
                    !parsed || n + 8 > blob.len(),
                    "cut at {n} of {} parses",
                    blob.len()
                );
            }
        }
    }
}

#[test]
fn bit_flips_are_caught_by_the_crc_or_the_validation() {
    let mut rng = Rng::new(23);
    for spec in specs() {
        let blob = random_blob(&spec, &mut rng);
        for _ in 0..1500 {
            let mut b = blob.clone();
            let bit = rng.below(b.len() as u64 * 8) as usize;
            b[bit / 8] ^= 1 << (bit % 8);
            let e = Model::parse(&b).unwrap_err();
            assert!(
                matches!(
                    e.kind(),
                    FormatErrorKind::Checksum
                        | FormatErrorKind::Truncated
                        | FormatErrorKind::NotSupported
                ),
                "{e}"
            );
        }
    }
}

#[test]
fn metadata_corruption_with_repaired_crc_never_panics() {
    // Flip bits in the header, layer table, fusion record and softmax table and repair the CRC:
    // the parser must reject the blob or the engine must run it without panicking.
    let mut rng = Rng::new(24);
    let mut accepted = 0;
    let mut rejected = 0;
    for spec in specs() {
        let blob = random_blob(&spec, &mut rng);
        let model = Model::parse(&blob).unwrap();
        let h = *model.header();
        let meta_end = h.fusion_offset as usize + 16;
        let soft = h.softmax_offset as usize;
        for _ in 0..2500 {
            let mut b = blob.clone();
            for _ in 0..1 + rng.below(3) {
                let at = if rng.below(4) == 0 && soft != 0 {
                    soft + rng.below(1024) as usize
                } else {
                    rng.below(meta_end as u64) as usize
                };
                if rng.below(2) == 0 {
                    b[at] ^= 1 << rng.below(8);
                } else {
                    b[at] = rng.next() as u8;
                }
            }
            seal(&mut b);
            if parse_and_maybe_run(&b) {
                accepted += 1;
            } else {
                rejected += 1;
            }
        }
    }
    // Most metadata bytes are constrained; informational scales and weight bytes are not.
    assert!(
        rejected > accepted,
        "rejected {rejected}, accepted {accepted}"
    );
}

#[test]
fn specific_inconsistencies_are_named() {
    let mut rng = Rng::new(25);
    let blob = random_blob(&Spec::attention(3, 2, 1, &[(1, 1), (2, 1)]), &mut rng);
    let model = Model::parse(&blob).unwrap();
    let h = *model.header();
    let rec = |i: usize| h.layer_table_offset as usize + i * LAYER_RECORD_LEN;
    let mutate = |f: &dyn Fn(&mut Vec<u8>)| {
        let mut b = blob.clone();
        f(&mut b);
        seal(&mut b);
        Model::parse(&b).unwrap_err()
    };
    use autoscaler::FormatError as F;
    assert!(matches!(
        mutate(&|b| b[rec(1) + 4] = 9),
        F::InvalidLayer {
            layer: 1,
            field: "output channels",
            ..
        }
    ));
    assert!(matches!(
        mutate(&|b| b[rec(4) + 1] = 3),
        F::InvalidLayer {
            layer: 4,
            field: "flags.relu",
            ..
        }
    ));
    assert!(matches!(
        mutate(&|b| b[rec(0) + 24] = 1),
        F::Misaligned { .. }
    ));
    assert!(matches!(
        mutate(&|b| b[rec(0) + 27] = 0x7f),
        F::SectionOutOfBounds { .. }
    ));
    let shift_at = model.layer_records()[3].shift_offset as usize;
    assert!(matches!(
        mutate(&|b| b[shift_at] = 0),
        F::InvalidMultiplier {
            layer: Some(3),
            channel: 0,
            ..
        }
    ));
    let sm = h.softmax_offset as usize;
    assert!(matches!(
        mutate(&|b| b[sm + 8..sm + 12].copy_from_slice(&70000u32.to_le_bytes())),
        F::InvalidSoftmaxTable { index: 2, .. }
    ));
    assert!(matches!(
        mutate(&|b| b[8] = 3),
        F::UnsupportedVersion { found: 3 }
    ));
    let mut b = blob.clone();
    b.push(0);
    assert!(matches!(Model::parse(&b), Err(F::LengthMismatch { .. })));
    // Display never panics and names the value.
    let text = format!("{}", mutate(&|b| b[rec(1) + 4] = 9));
    assert!(text.contains("layer 1") && text.contains('9'), "{text}");
}

#[test]
fn absurd_sizes_are_errors() {
    let mut rng = Rng::new(26);
    let blob = random_blob(&Spec::x4(2), &mut rng);
    let model = Model::parse(&blob).unwrap();
    let cfg = ExtractConfig::default();
    for (w, h) in [
        (0, 5),
        (5, 0),
        (MAX_DIMENSION + 1, 1),
        (1, usize::MAX),
        (usize::MAX, usize::MAX),
    ] {
        assert!(matches!(
            scratch_len(&model, w, h, &cfg),
            Err(Error::InvalidImageSize { .. })
        ));
    }
    assert!(matches!(
        scratch_len(&model, 8, 8, &ExtractConfig::new(0, 4)),
        Err(Error::InvalidTileSize { .. })
    ));
    // Huge tiles clamp to the image; the largest image plans quickly.
    let big = scratch_len(
        &model,
        MAX_DIMENSION,
        MAX_DIMENSION,
        &ExtractConfig::new(1, 1),
    )
    .unwrap();
    assert_eq!(
        big,
        scratch_len(&model, 300, 200, &ExtractConfig::new(1, 1)).unwrap()
    );
    assert!(scratch_len(
        &model,
        MAX_DIMENSION,
        3,
        &ExtractConfig::new(usize::MAX, usize::MAX)
    )
    .is_ok());
    // Image views.
    let px = [0u8; 12];
    assert!(ImageView::packed(&px, 2, 2, PixelFormat::Rgb8).is_ok());
    assert!(matches!(
        ImageView::packed(&px, 3, 2, PixelFormat::Rgb8),
        Err(Error::ImageBufferTooSmall {
            needed: 18,
            provided: 12
        })
    ));
    assert!(matches!(
        ImageView::new(&px, 2, 2, 5, PixelFormat::Rgb8),
        Err(Error::InvalidStride { .. })
    ));
    assert!(matches!(
        ImageView::new(&px, 1, 2, usize::MAX, PixelFormat::Gray8),
        Err(Error::SizeOverflow)
    ));
    assert!(matches!(
        ImageView::packed(&px, usize::MAX, 1, PixelFormat::Rgb8),
        Err(Error::SizeOverflow)
    ));
}

#[test]
fn short_scratch_and_wrong_input_are_errors() {
    let mut rng = Rng::new(27);
    let blob = random_blob(&Spec::attention(3, 1, 1, &[(1, 1), (2, 1)]), &mut rng);
    let model = Model::parse(&blob).unwrap();
    let pixels = random_image(9, 7, PixelFormat::Rgb8, &mut rng);
    let img = ImageView::packed(&pixels, 9, 7, PixelFormat::Rgb8).unwrap();
    let cfg = ExtractConfig::new(4, 4);
    let n = scratch_len(&model, 9, 7, &cfg).unwrap();
    let mut calls = 0;
    for short in [0, 1, n / 2, n - 1] {
        let mut scratch = vec![0i8; short];
        let r = extract(
            &model,
            &img,
            &cfg,
            &mut scratch,
            &mut |_: &DescriptorTile<'_>| {
                calls += 1;
                Ok::<(), ()>(())
            },
        );
        assert_eq!(
            r,
            Err(ExtractError::Engine(Error::ScratchTooSmall {
                needed: n,
                provided: short
            }))
        );
    }
    assert_eq!(calls, 0, "nothing is delivered before the checks");
    let gray = vec![0u8; 63];
    let gimg = ImageView::packed(&gray, 9, 7, PixelFormat::Gray8).unwrap();
    let mut scratch = vec![0i8; n];
    let r = extract(
        &model,
        &gimg,
        &cfg,
        &mut scratch,
        &mut |_: &DescriptorTile<'_>| Ok::<(), ()>(()),
    );
    assert_eq!(
        r,
        Err(ExtractError::Engine(Error::InputMismatch {
            model_channels: 3,
            image_channels: 1
        }))
    );
    // Attention output from a model without attention.
    let single = random_blob(&Spec::single(2, 1), &mut rng);
    let single = Model::parse(&single).unwrap();
    assert_eq!(
        scratch_len(&single, 9, 7, &cfg.with_attention(true)),
        Err(Error::NoAttention)
    );
}
