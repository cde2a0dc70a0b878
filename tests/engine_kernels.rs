//! Each kernel against a plain reference on random shapes and values (property tests with a
//! fixed-seed PRNG).

mod engine_common;

use autoscaler::attention::softmax_tile;
use autoscaler::conv::{
    conv, conv_with, relu_in_place, ConvBuffers, ConvKernel, ConvParams, Frame, MapMut,
    PreparedLayer,
};
use autoscaler::graph::Requant;
use autoscaler::numerics::softmax_q15;
use autoscaler::ops::{
    concat_region, concat_region_with, upsample_region, upsample_region_with, MapRef, RequantTables,
};
use autoscaler::plan::{Interval, Rect};
use autoscaler::pyramid::pyramid_region;
use autoscaler::{prepared_len, seal, Error, ImageView, Model, PixelFormat, Prepared, Variant};
use engine_common::{random_blob, random_image, ref_conv, ref_pyramid, Rng, Spec};

fn rand_rect(rng: &mut Rng, w: usize, h: usize) -> Rect {
    let x0 = rng.below(w as u64) as usize;
    let y0 = rng.below(h as u64) as usize;
    let x1 = x0 + 1 + rng.below((w - x0) as u64) as usize;
    let y1 = y0 + 1 + rng.below((h - y0) as u64) as usize;
    Rect {
        x: Interval { start: x0, end: x1 },
        y: Interval { start: y0, end: y1 },
    }
}

/// The whole `w × h` map.
fn whole(w: usize, h: usize) -> Rect {
    Rect {
        x: Interval { start: 0, end: w },
        y: Interval { start: 0, end: h },
    }
}

/// The `frame` part of a `w × h` map stored in `data`.
fn view(data: &[i8], frame: Frame, (width, height): (usize, usize)) -> MapRef<'_> {
    MapRef {
        data,
        frame,
        width,
        height,
    }
}

/// [`view`], writable.
fn view_mut(data: &mut [i8], frame: Frame, (width, height): (usize, usize)) -> MapMut<'_> {
    MapMut {
        data,
        frame,
        width,
        height,
    }
}

/// Copies the `frame` part of a whole `w`-wide map.
fn crop(map: &[i8], w: usize, frame: &Frame) -> Vec<i8> {
    let mut out = vec![0i8; frame.len().unwrap()];
    for y in 0..frame.height {
        for x in 0..frame.width {
            for c in 0..frame.channels {
                out[(y * frame.width + x) * frame.channels + c] =
                    map[((frame.y0 + y) * w + frame.x0 + x) * frame.channels + c];
            }
        }
    }
    out
}

#[test]
fn conv_region_matches_plain_conv_on_random_shapes() {
    let mut rng = Rng::new(11);
    for case in 0..60 {
        let c = 1 + rng.below(9) as u16;
        let spec = if case % 3 == 0 {
            Spec::attention(c, 1, 1, &[(1, 1), (2, 1)])
        } else {
            Spec::single(c, 1 + rng.below(2) as u8)
        };
        let spec = if case % 2 == 0 { spec.gray() } else { spec };
        let blob = random_blob(&spec, &mut rng);
        let model = Model::parse(&blob).unwrap();
        let (w, h) = (1 + rng.below(12) as usize, 1 + rng.below(12) as usize);
        for index in 0..model.layer_count() {
            let layer = model.layer(index).unwrap();
            let cin = usize::from(layer.record.in_channels);
            let cout = usize::from(layer.record.out_channels);
            let input: Vec<i8> = rng
                .bytes(w * h * cin)
                .into_iter()
                .map(|b| b as i8)
                .collect();
            let resid: Vec<i8> = rng
                .bytes(w * h * cout)
                .into_iter()
                .map(|b| b as i8)
                .collect();
            let want = ref_conv(&model, index, &input, w, h, Some(&resid));
            // Output region anywhere; input frame = region + 1 (clipped) or larger.
            let region = rand_rect(&mut rng, w, h);
            let k = layer.record.kind.kernel() / 2;
            let in_rect = region.expand(k + rng.below(2) as usize, w, h);
            let out_rect = region.expand(rng.below(3) as usize, w, h);
            let in_frame = Frame::of(&in_rect, cin);
            let out_frame = Frame::of(&out_rect, cout);
            let in_data = crop(&input, w, &in_frame);
            let mut out_data = crop(&resid, w, &out_frame);
            let before = out_data.clone();
            conv(
                ConvKernel::detect(),
                &ConvParams::of(&layer),
                &view(&in_data, in_frame, (w, h)),
                &mut view_mut(&mut out_data, out_frame, (w, h)),
                &region,
            )
            .unwrap();
            for y in out_rect.y.start..out_rect.y.end {
                for x in out_rect.x.start..out_rect.x.end {
                    for o in 0..cout {
                        let got = out_data[out_frame.index(x, y) + o];
                        let inside = x >= region.x.start
                            && x < region.x.end
                            && y >= region.y.start
                            && y < region.y.end;
                        let expect = if inside {
                            want[(y * w + x) * cout + o]
                        } else {
                            before[out_frame.index(x, y) + o]
                        };
                        assert_eq!(got, expect, "case {case} layer {index} ({x},{y},{o})");
                    }
                }
            }
            // A frame lacking a tap is refused, not read out of bounds.
            if k == 1 && region.x.start > 0 {
                let short = Rect {
                    x: Interval {
                        start: region.x.start,
                        end: in_rect.x.end,
                    },
                    ..in_rect
                };
                let f = Frame::of(&short, cin);
                let d = crop(&input, w, &f);
                assert_eq!(
                    conv(
                        ConvKernel::detect(),
                        &ConvParams::of(&layer),
                        &view(&d, f, (w, h)),
                        &mut view_mut(&mut out_data, out_frame, (w, h)),
                        &region,
                    ),
                    Err(Error::KernelShape)
                );
            }
        }
    }
}

#[test]
fn conv_with_reused_buffers_matches_conv() {
    // One ConvBuffers through layers of every shape in turn, prepared and not: whatever an
    // earlier call left in it (a wider patch's tail, more columns, other sums) must not show.
    let mut rng = Rng::new(12);
    let mut buffers = ConvBuffers::new();
    for case in 0..40 {
        let c = 1 + rng.below(12) as u16;
        let spec = Spec::attention(c, 1 + rng.below(2) as u8, 1, &[(1, 1), (2, 1)]);
        let spec = if case % 2 == 0 { spec.gray() } else { spec };
        let blob = random_blob(&spec, &mut rng);
        let model = Model::parse(&blob).unwrap();
        let (w, h) = (1 + rng.below(20) as usize, 1 + rng.below(6) as usize);
        for kernel in ConvKernel::available() {
            let mut memory = vec![0i64; prepared_len(&model, kernel)];
            let prepared = Prepared::new(&model, kernel, &mut memory).unwrap();
            for index in (0..model.layer_count()).rev() {
                let layer = model.layer(index).unwrap();
                let cin = usize::from(layer.record.in_channels);
                let cout = usize::from(layer.record.out_channels);
                let input: Vec<i8> = rng
                    .bytes(w * h * cin)
                    .into_iter()
                    .map(|b| b as i8)
                    .collect();
                let resid: Vec<i8> = rng
                    .bytes(w * h * cout)
                    .into_iter()
                    .map(|b| b as i8)
                    .collect();
                let full = whole(w, h);
                for params in [
                    ConvParams::of(&layer),
                    ConvParams {
                        prepared: prepared.layer(index),
                        ..ConvParams::of(&layer)
                    },
                ] {
                    let input = view(&input, Frame::of(&full, cin), (w, h));
                    let (mut want, mut got) = (resid.clone(), resid.clone());
                    let frame = Frame::of(&full, cout);
                    conv(
                        kernel,
                        &params,
                        &input,
                        &mut view_mut(&mut want, frame, (w, h)),
                        &full,
                    )
                    .unwrap();
                    conv_with(
                        kernel,
                        &params,
                        &input,
                        &mut view_mut(&mut got, frame, (w, h)),
                        &full,
                        &mut buffers,
                    )
                    .unwrap();
                    assert_eq!(got, want, "case {case} layer {index} {kernel:?}");
                }
            }
        }
    }
}

#[test]
fn upsample_in_runs_matches_corner_by_corner() {
    // Up-sampling, down-sampling and equal sizes, channel counts up to 70, working memory from
    // none to more than a run needs: the same bytes as four corners a pixel.
    let mut rng = Rng::new(14);
    for case in 0..200 {
        let c = 1 + rng.below(70) as usize;
        let (iw, ih) = (1 + rng.below(12) as usize, 1 + rng.below(6) as usize);
        let (ow, oh) = (1 + rng.below(30) as usize, 1 + rng.below(8) as usize);
        let input: Vec<i8> = rng
            .bytes(iw * ih * c)
            .into_iter()
            .map(|b| b as i8)
            .collect();
        let before: Vec<i8> = rng
            .bytes(ow * oh * c)
            .into_iter()
            .map(|b| b as i8)
            .collect();
        let region = rand_rect(&mut rng, ow, oh);
        let mut columns = vec![0i32; [0, 1, c, 3 * c, 512, 4096][case % 6]];
        let (mut want, mut got) = (before.clone(), before);
        for (data, columns) in [(&mut want, None), (&mut got, Some(&mut columns[..]))] {
            let input = view(&input, Frame::of(&whole(iw, ih), c), (iw, ih));
            let mut output = view_mut(&mut data[..], Frame::of(&whole(ow, oh), c), (ow, oh));
            match columns {
                Some(columns) => upsample_region_with(&input, &mut output, &region, columns),
                None => upsample_region(&input, &mut output, &region),
            }
            .unwrap();
        }
        assert_eq!(
            got, want,
            "case {case}: {c} channels, {iw}x{ih} -> {ow}x{oh}"
        );
    }
}

#[test]
fn concat_with_kept_tables_matches_concat() {
    // One RequantTables through more distinct requantizations than it keeps (evictions), on
    // random shapes, channel counts not multiples of 4, and shifts on both sides of 32.
    let mut rng = Rng::new(13);
    let mut tables = RequantTables::new();
    for case in 0..300 {
        let (w, h) = (1 + rng.below(9) as usize, 1 + rng.below(4) as usize);
        let (ca, cb) = (1 + rng.below(13) as usize, 1 + rng.below(13) as usize);
        let requant = |rng: &mut Rng| Requant {
            multiplier: (1 << 30) + rng.below(1 << 30) as i32,
            shift: 20 + rng.below(24) as u8,
        };
        let req = [requant(&mut rng), requant(&mut rng)];
        let zeros = (
            rng.range(-128, 127) as i8,
            rng.range(-128, 127) as i8,
            rng.range(-128, 127) as i8,
        );
        let full = whole(w, h);
        let region = rand_rect(&mut rng, w, h);
        let a: Vec<i8> = rng.bytes(w * h * ca).into_iter().map(|b| b as i8).collect();
        let b: Vec<i8> = rng.bytes(w * h * cb).into_iter().map(|b| b as i8).collect();
        let before: Vec<i8> = rng
            .bytes(w * h * (ca + cb))
            .into_iter()
            .map(|b| b as i8)
            .collect();
        let (mut want, mut got) = (before.clone(), before);
        let frame = Frame::of(&full, ca + cb);
        let out = |data: &mut [i8], tables: Option<&mut RequantTables>| {
            let mut out = view_mut(data, frame, (w, h));
            let map = |data, c| view(data, Frame::of(&full, c), (w, h));
            let (a, b) = (map(&a[..], ca), map(&b[..], cb));
            match tables {
                Some(t) => concat_region_with(&a, &b, req, zeros, &mut out, &region, t),
                None => concat_region(&a, &b, req, zeros, &mut out, &region),
            }
            .unwrap();
        };
        out(&mut want, None);
        out(&mut got, Some(&mut tables));
        assert_eq!(got, want, "case {case}");
    }
}

#[test]
fn pyramid_region_matches_whole_level() {
    let mut rng = Rng::new(12);
    for _ in 0..300 {
        let fmt = if rng.below(2) == 0 {
            PixelFormat::Gray8
        } else {
            PixelFormat::Rgb8
        };
        let (w, h) = (1 + rng.below(20) as usize, 1 + rng.below(20) as usize);
        let num = 1 + rng.below(16) as usize;
        let den = 1 + rng.below(16) as usize;
        let lw = autoscaler::numerics::pyramid_size(w, num as u32, den as u32).unwrap();
        let lh = autoscaler::numerics::pyramid_size(h, num as u32, den as u32).unwrap();
        let pixels = random_image(w, h, fmt, &mut rng);
        // A stride with padding the kernel must skip.
        let pad = rng.below(4) as usize;
        let stride = w * fmt.bytes_per_pixel() + pad;
        let mut padded = vec![0xAAu8; stride * h];
        for y in 0..h {
            padded[y * stride..y * stride + w * fmt.bytes_per_pixel()].copy_from_slice(
                &pixels[y * w * fmt.bytes_per_pixel()..(y + 1) * w * fmt.bytes_per_pixel()],
            );
        }
        let img = ImageView::new(&padded, w, h, stride, fmt).unwrap();
        let whole = ref_pyramid(&img, lw, lh);
        let region = rand_rect(&mut rng, lw, lh);
        let frame = Frame::of(&region, fmt.bytes_per_pixel());
        let mut out = vec![0i8; frame.len().unwrap()];
        pyramid_region(&img, None, lw, lh, &frame, &mut out).unwrap();
        assert_eq!(out, crop(&whole, lw, &frame), "{w}x{h} at {num}/{den}");
    }
}

#[test]
fn head_conv_then_softmax_matches_plain_head_and_softmax() {
    let mut rng = Rng::new(13);
    for case in 0..40 {
        let k = 2 + rng.below(3) as usize;
        let scales = [(1u8, 1u8), (2, 1), (1, 2), (3, 2)];
        let c = 1 + rng.below(8) as u16;
        let blob = random_blob(&Spec::attention(c, 1, 1, &scales[..k]), &mut rng);
        let model = Model::parse(&blob).unwrap();
        assert_eq!(model.variant(), Variant::Attention);
        let head_index = model.layer_count() - 1;
        let head = model.layer(head_index).unwrap();
        let (w, h) = (1 + rng.below(9) as usize, 1 + rng.below(9) as usize);
        let input: Vec<i8> = rng
            .bytes(w * h * usize::from(c))
            .into_iter()
            .map(|b| b as i8)
            .collect();
        let logits = ref_conv(&model, head_index, &input, w, h, None);
        let table = model.softmax_table().unwrap();
        let tile = rand_rect(&mut rng, w, h);
        let frame = Frame::of(&tile.expand(rng.below(2) as usize, w, h), usize::from(c));
        let data = crop(&input, w, &frame);
        let mut out = vec![0i8; tile.area() * 2 * k];
        let logits_frame = Frame::of(&tile, k);
        let mut logits_buf = vec![0i8; logits_frame.len().unwrap()];
        conv(
            ConvKernel::detect(),
            &ConvParams::of(&head),
            &view(&data, frame, (w, h)),
            &mut view_mut(&mut logits_buf, logits_frame, (w, h)),
            &tile,
        )
        .unwrap();
        let map = view(&logits_buf, logits_frame, (w, h));
        softmax_tile(&map, &tile, w, h, &table, &mut out).unwrap();
        let mut i = 0;
        for y in tile.y.start..tile.y.end {
            for x in tile.x.start..tile.x.end {
                let mut a = [0u16; 4];
                softmax_q15(
                    &logits[(y * w + x) * k..(y * w + x + 1) * k],
                    &table,
                    &mut a[..k],
                );
                for &ak in &a[..k] {
                    let got = u16::from_le_bytes([out[i] as u8, out[i + 1] as u8]);
                    assert_eq!(got, ak, "case {case} ({x},{y})");
                    i += 2;
                }
            }
        }
    }
}

#[test]
fn relu_in_place_clamps_only_the_region() {
    let mut rng = Rng::new(14);
    for _ in 0..200 {
        let (w, h, c) = (
            1 + rng.below(10) as usize,
            1 + rng.below(10) as usize,
            1 + rng.below(5) as usize,
        );
        let frame = Frame {
            x0: 3,
            y0: 2,
            width: w,
            height: h,
            channels: c,
            ring: false,
        };
        let mut data: Vec<i8> = rng.bytes(w * h * c).into_iter().map(|b| b as i8).collect();
        let before = data.clone();
        let r = rand_rect(&mut rng, w, h);
        let region = Rect {
            x: Interval {
                start: r.x.start + 3,
                end: r.x.end + 3,
            },
            y: Interval {
                start: r.y.start + 2,
                end: r.y.end + 2,
            },
        };
        let z = rng.below(256) as u8 as i8;
        relu_in_place(&mut data, &frame, &region, z).unwrap();
        for y in 2..2 + h {
            for x in 3..3 + w {
                for ch in 0..c {
                    let i = frame.index(x, y) + ch;
                    let inside = region.x.start <= x
                        && x < region.x.end
                        && region.y.start <= y
                        && y < region.y.end;
                    assert_eq!(data[i], if inside { before[i].max(z) } else { before[i] });
                }
            }
        }
        let outside = Rect {
            x: Interval { start: 0, end: 1 },
            ..region
        };
        assert_eq!(
            relu_in_place(&mut data, &frame, &outside, z),
            Err(Error::KernelShape)
        );
    }
}

#[test]
fn conv_region_wide_channels_use_smaller_pixel_blocks() {
    // 9·C_in beyond the 8-pixel patch budget: C = 70 gives blocks of 3 pixels, C = 256 of 1.
    let mut rng = Rng::new(15);
    for c in [70u16, 256] {
        let blob = random_blob(&Spec::single(c, 1), &mut rng);
        let model = Model::parse(&blob).unwrap();
        let (w, h) = (5, 3);
        let layer = model.layer(1).unwrap();
        let n = usize::from(c);
        let input: Vec<i8> = rng.bytes(w * h * n).into_iter().map(|b| b as i8).collect();
        let want = ref_conv(&model, 1, &input, w, h, None);
        let map = whole(w, h);
        let frame = Frame::of(&map, n);
        let mut out = vec![0i8; w * h * n];
        conv(
            ConvKernel::detect(),
            &ConvParams::of(&layer),
            &view(&input, frame, (w, h)),
            &mut view_mut(&mut out, frame, (w, h)),
            &map,
        )
        .unwrap();
        assert_eq!(out, want, "C = {c}");
    }
}

#[test]
fn every_kernel_shape_gives_identical_results() {
    // ConvKernel::available() includes the vector kernels this CPU runs (AVX-512 VNNI, AVX2;
    // NEON, sdot).
    let mut rng = Rng::new(16);
    for case in 0..40 {
        let c = 1 + rng.below(40) as u16;
        let (w, h) = (1 + rng.below(19) as usize, 1 + rng.below(6) as usize);
        every_kernel_matches_reference(&mut rng, case, c, w, h);
    }
}

/// The vector kernels' edges: channel counts around their vector widths (4, 8, 16) and their
/// budgets (64 channels for 3×3; 65 falls back to the portable kernel), odd and even widths
/// (the AVX2 kernel pairs pixels), every width of a pixel block.
#[test]
fn vector_kernels_match_at_channel_and_width_edges() {
    let mut rng = Rng::new(61);
    let channels = [
        1u16, 2, 3, 4, 5, 7, 8, 9, 15, 16, 17, 24, 31, 32, 33, 48, 63, 64, 65, 96, 128, 129,
    ];
    for (case, &c) in channels.iter().enumerate() {
        let w = 1 + case % 13;
        let h = 1 + rng.below(4) as usize;
        every_kernel_matches_reference(&mut rng, case, c, w, h);
    }
}

/// The vector kernels take every 3×3 layer of up to 64 channels (their budgets) rather than
/// falling back to the portable kernel: each prepares a form for it.
#[test]
fn vector_kernels_take_layers_up_to_64_channels() {
    let mut rng = Rng::new(62);
    for c in [32u16, 48, 64] {
        let blob = random_blob(&Spec::single(c, 1), &mut rng);
        let model = Model::parse(&blob).unwrap();
        for kernel in ConvKernel::available() {
            if matches!(
                kernel.name(),
                "vnni512" | "avxvnni" | "avx2" | "neon" | "sdot"
            ) {
                let index = (0..model.layer_count())
                    .find(|&i| {
                        let r = model.layer(i).unwrap().record;
                        r.in_channels == c && r.out_channels == c
                    })
                    .expect("a C → C layer");
                let mut memory = vec![0i64; prepared_len(&model, kernel)];
                let prepared = Prepared::new(&model, kernel, &mut memory).unwrap();
                let form = format!("{:?}", prepared.layer(index));
                assert_ne!(form, "PreparedLayer(0 words)", "{kernel:?}, C = {c}");
            }
        }
    }
}

/// A forced kernel is found by name wherever the CPU runs it (what `AUTOSCALER_KERNEL`
/// does), and the engine's own detection agrees with `std`'s.
#[test]
fn kernels_are_found_by_name_where_the_cpu_has_them() {
    for kernel in ConvKernel::available() {
        assert_eq!(ConvKernel::by_name(kernel.name()), Some(kernel));
    }
    assert_eq!(ConvKernel::by_name("block8"), Some(ConvKernel::Block8));
    assert_eq!(ConvKernel::by_name("no-such-kernel"), None);
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = ConvKernel::by_name("avx2");
        assert_eq!(avx2.is_some(), std::arch::is_x86_feature_detected!("avx2"));
        if let Some(k) = avx2 {
            assert_eq!(k.name(), "avx2");
        }
        let vnni = std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vnni");
        assert_eq!(ConvKernel::by_name("vnni512").is_some(), vnni);
        let avx_vnni = std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("avxvnni");
        assert_eq!(ConvKernel::by_name("avxvnni").is_some(), avx_vnni);
        eprintln!("x86-64 kernels: {:?}", ConvKernel::available());
    }
    #[cfg(target_arch = "aarch64")]
    {
        assert!(ConvKernel::by_name("neon").is_some());
        let dotprod = std::arch::is_aarch64_feature_detected!("dotprod");
        assert_eq!(ConvKernel::by_name("sdot").is_some(), dotprod);
        eprintln!(
            "aarch64 kernels: {:?} (std reports dotprod: {dotprod})",
            ConvKernel::available()
        );
    }
}

/// Layers whose biases, multipliers and shifts make NUMERICS.md §8's saturations happen (the
/// vector kernels then leave their unclamped fast requantization for the exact general one):
/// every kernel still gives the reference's bytes.
#[test]
fn every_kernel_matches_where_requantization_saturates() {
    let mut rng = Rng::new(77);
    for case in 0..12 {
        let c = [8u16, 16, 32, 5, 33, 64][case % 6];
        let (w, h) = (1 + rng.below(12) as usize, 1 + rng.below(4) as usize);
        let mut blob = random_blob(&Spec::single(c, 1), &mut rng);
        let model = Model::parse(&blob).unwrap();
        let records: Vec<_> = model.layer_records().to_vec();
        for r in &records {
            let n = usize::from(r.out_channels);
            for o in 0..n {
                let big = (rng.below(1 << 31) as i64 - (1 << 30)) as i32;
                let bias = if o % 3 == 0 {
                    big.saturating_mul(2)
                } else {
                    big / 64
                };
                let at = r.bias_offset as usize + 4 * o;
                blob[at..at + 4].copy_from_slice(&bias.to_le_bytes());
                let m = (1u32 << 30) + rng.below(1 << 30) as u32;
                let at = r.multiplier_offset as usize + 4 * o;
                blob[at..at + 4].copy_from_slice(&m.to_le_bytes());
                blob[r.shift_offset as usize + o] =
                    1 + rng.below(if o % 2 == 0 { 8 } else { 40 }) as u8;
            }
        }
        seal(&mut blob);
        every_kernel_matches_blob(&mut rng, case, &blob, w, h);
    }
}

/// Shifts on both sides of 32 without saturation (the vector kernels' fast requantizations
/// split their 64-bit products there): every kernel gives the reference's bytes.
#[test]
fn every_kernel_matches_with_shifts_around_32() {
    let mut rng = Rng::new(78);
    for case in 0..12 {
        let c = [8u16, 16, 32, 5, 33, 64][case % 6];
        let (w, h) = (1 + rng.below(12) as usize, 1 + rng.below(4) as usize);
        let mut blob = random_blob(&Spec::single(c, 1), &mut rng);
        let model = Model::parse(&blob).unwrap();
        let records: Vec<_> = model.layer_records().to_vec();
        for (li, r) in records.iter().enumerate() {
            for o in 0..usize::from(r.out_channels) {
                let bias = rng.below(1 << 13) as i32 - (1 << 12);
                let at = r.bias_offset as usize + 4 * o;
                blob[at..at + 4].copy_from_slice(&bias.to_le_bytes());
                // Even cases: some shifts below 32; odd cases: all at least 32.
                let n = if case % 2 == 0 {
                    29 + rng.below(8)
                } else {
                    32 + rng.below(8)
                } as u8;
                let n = n + (li % 3) as u8;
                blob[r.shift_offset as usize + o] = n;
            }
        }
        seal(&mut blob);
        every_kernel_matches_blob(&mut rng, case, &blob, w, h);
    }
}

fn every_kernel_matches_reference(rng: &mut Rng, case: usize, c: u16, w: usize, h: usize) {
    let blob = random_blob(&Spec::single(c, 1), rng);
    every_kernel_matches_blob(rng, case, &blob, w, h);
}

fn every_kernel_matches_blob(rng: &mut Rng, case: usize, blob: &[u8], w: usize, h: usize) {
    {
        let model = Model::parse(blob).unwrap();
        for index in 0..model.layer_count() {
            let layer = model.layer(index).unwrap();
            let cin = usize::from(layer.record.in_channels);
            let cout = usize::from(layer.record.out_channels);
            let input: Vec<i8> = rng
                .bytes(w * h * cin)
                .into_iter()
                .map(|b| b as i8)
                .collect();
            let resid: Vec<i8> = rng
                .bytes(w * h * cout)
                .into_iter()
                .map(|b| b as i8)
                .collect();
            let want = ref_conv(&model, index, &input, w, h, Some(&resid));
            let map = whole(w, h);
            for kernel in ConvKernel::available() {
                // Unprepared, and with the layer's form from `Prepared` (VNNI packs weights).
                let mut memory = vec![0i64; prepared_len(&model, kernel)];
                let prepared = Prepared::new(&model, kernel, &mut memory).unwrap();
                for form in [PreparedLayer::NONE, prepared.layer(index)] {
                    let mut out = resid.clone();
                    let params = ConvParams {
                        layer: &layer,
                        stride: 1,
                        prepared: form,
                    };
                    let input = view(&input, Frame::of(&map, cin), (w, h));
                    let mut output = view_mut(&mut out, Frame::of(&map, cout), (w, h));
                    conv(kernel, &params, &input, &mut output, &map).unwrap();
                    assert_eq!(out, want, "case {case} layer {index} {kernel:?} {form:?}");
                }
            }
        }
    }
}

/// Strided 3×3 convs (the vector kernels that take them gather each pixel's patch,
/// `Strip::patches`) on every kernel this CPU runs, prepared and not, against the portable
/// kernel: channel counts around the vector widths and the budgets (AVX-512 VNNI: patches of 8
/// pixels up to 64 input channels, of 4 up to 128, and 64 unprepared), the shipped models'
/// (3, 12, 16, 24, 32, 40, 48, 64, 96, 128), odd and even map sizes, regions that start off
/// the stride's grid and inputs stored in a frame offset from the map's origin.
#[test]
fn strided_convs_match_the_portable_kernel_on_every_kernel() {
    let mut rng = Rng::new(71);
    let channels = [
        1u16, 3, 4, 5, 7, 8, 12, 15, 16, 17, 24, 31, 32, 33, 40, 48, 63, 64, 65, 72, 96, 125, 128,
        129,
    ];
    for (case, &c) in channels.iter().enumerate() {
        let blob = random_blob(&Spec::single(c, 1), &mut rng);
        let model = Model::parse(&blob).unwrap();
        let (w, h) = (1 + rng.below(23) as usize, 1 + rng.below(9) as usize);
        let (ow, oh) = (w.div_ceil(2), h.div_ceil(2));
        for index in 0..model.layer_count() {
            let layer = model.layer(index).unwrap();
            let cin = usize::from(layer.record.in_channels);
            let cout = usize::from(layer.record.out_channels);
            let input: Vec<i8> = rng
                .bytes(w * h * cin)
                .into_iter()
                .map(|b| b as i8)
                .collect();
            let resid: Vec<i8> = rng
                .bytes(ow * oh * cout)
                .into_iter()
                .map(|b| b as i8)
                .collect();
            let out_map = whole(ow, oh);
            let region = if case % 2 == 0 {
                out_map
            } else {
                rand_rect(&mut rng, ow, oh)
            };
            // The input the region reads (rows and columns 2·start − 1 ..= 2·(end − 1) + 1),
            // stored on its own, as a tile's frame holds it.
            let reads = |i: Interval, n: usize| Interval {
                start: (2 * i.start).saturating_sub(1),
                end: (2 * (i.end - 1) + 2).min(n),
            };
            let in_rect = Rect {
                x: reads(region.x, w),
                y: reads(region.y, h),
            };
            let in_frame = Frame::of(&in_rect, cin);
            let framed = crop(&input, w, &in_frame);
            let run = |kernel: ConvKernel, form: PreparedLayer<'_>| {
                let mut out = resid.clone();
                let params = ConvParams {
                    layer: &layer,
                    stride: 2,
                    prepared: form,
                };
                let input = view(&framed, in_frame, (w, h));
                let mut output = view_mut(&mut out, Frame::of(&out_map, cout), (ow, oh));
                conv(kernel, &params, &input, &mut output, &region).unwrap();
                out
            };
            let want = run(ConvKernel::Block8, PreparedLayer::NONE);
            for kernel in ConvKernel::available() {
                let mut memory = vec![0i64; prepared_len(&model, kernel)];
                let prepared = Prepared::new(&model, kernel, &mut memory).unwrap();
                for form in [PreparedLayer::NONE, prepared.layer(index)] {
                    assert_eq!(
                        run(kernel, form),
                        want,
                        "C = {c}, {w}×{h}, layer {index}, {kernel:?}, {form:?}, {region:?}"
                    );
                }
            }
        }
    }
}

/// The depthwise 3×3 layers of the shipped MCU and mid models (every channel count they use:
/// 12 to 128, groups of 16, 8, 4 and 1 lanes), at strides 1 and 2, on every kernel this CPU
/// runs (the vector kernels' pixel-major loop, `depthwise::by_lanes`) against the portable
/// kernel's channel-outer loop: odd map sizes, regions off the stride's grid, inputs stored in
/// a frame offset from the map's origin, outputs written into random bytes.
#[test]
fn depthwise_convs_match_the_portable_kernel_on_every_kernel() {
    use autoscaler::format::LayerKind;
    let mut rng = Rng::new(73);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("model-weights");
    let mut seen = std::collections::BTreeSet::new();
    for name in ["autoscaler-mcu-c32.asq", "autoscaler-mid-c64.asq"] {
        let blob = std::fs::read(root.join(name)).unwrap();
        let model = Model::parse(&blob).unwrap();
        for index in 0..model.layer_count() {
            let layer = model.layer(index).unwrap();
            if layer.record.kind != LayerKind::Depthwise3x3 {
                continue;
            }
            let c = usize::from(layer.record.out_channels);
            seen.insert(c);
            for (case, stride) in [1usize, 2, 1, 2].into_iter().enumerate() {
                let (w, h) = (1 + rng.below(37) as usize, 1 + rng.below(9) as usize);
                let (ow, oh) = (w.div_ceil(stride), h.div_ceil(stride));
                let input: Vec<i8> = rng.bytes(w * h * c).into_iter().map(|b| b as i8).collect();
                let before: Vec<i8> = rng
                    .bytes(ow * oh * c)
                    .into_iter()
                    .map(|b| b as i8)
                    .collect();
                let out_map = whole(ow, oh);
                let region = if case < 2 {
                    out_map
                } else {
                    rand_rect(&mut rng, ow, oh)
                };
                let reads = |i: Interval, n: usize| Interval {
                    start: (stride * i.start).saturating_sub(1),
                    end: (stride * (i.end - 1) + 2).min(n),
                };
                let in_rect = Rect {
                    x: reads(region.x, w),
                    y: reads(region.y, h),
                };
                let in_frame = Frame::of(&in_rect, c);
                let framed = crop(&input, w, &in_frame);
                let run = |kernel: ConvKernel| {
                    let mut out = before.clone();
                    let params = ConvParams {
                        layer: &layer,
                        stride,
                        prepared: PreparedLayer::NONE,
                    };
                    let input = view(&framed, in_frame, (w, h));
                    let mut output = view_mut(&mut out, Frame::of(&out_map, c), (ow, oh));
                    conv(kernel, &params, &input, &mut output, &region).unwrap();
                    out
                };
                let want = run(ConvKernel::Block8);
                for kernel in ConvKernel::available() {
                    assert_eq!(
                        run(kernel),
                        want,
                        "{name} layer {index} (C = {c}), stride {stride}, {w}×{h}, {kernel:?}, {region:?}"
                    );
                }
            }
        }
    }
    assert!(seen.len() >= 4, "depthwise channel counts {seen:?}");
}
