//! Format-2 graph models (FORMAT.md §2.1, NUMERICS.md §11-§12): a random blob using every op
//! kind — stride-2 and depthwise convs, 1×1 with residual, upsample, concat, add, ReLU, a
//! strided attention net whose logits are upsampled, normalisation — against a plain
//! whole-map reference written from NUMERICS.md, and bit-identical for every tile size,
//! including tiles whose edges do not line up with a stride.

mod engine_common;

use autoscaler::format::{
    FusionRecord, Header, InputKind, InputNorm, LayerKind, LayerRecord, NormRounding, OpCode,
    OpRecord, Variant, FUSION_RECORD_LEN, HEADER_LEN, LAYER_RECORD_LEN, NET_INPUT, OP_RECORD_LEN,
    VERSION,
};
use autoscaler::numerics::{
    bilinear_q20, clamp_i8, correct_descriptor_norm, normalize_descriptor, quantize_multiplier,
    requantize, resample_tap, softmax_exp_table, softmax_q15, upsample_q4,
};
use autoscaler::pyramid::InputTables;
use autoscaler::{seal, ExtractConfig, FormatError, ImageView, Model, PixelFormat, Plan};
use engine_common::{random_image, ref_pyramid, run_engine, Rng};

/// One op of the test graph, by index: what `OpRecord` says plus the layer shape of a conv.
#[derive(Clone, Copy)]
enum T {
    Conv {
        input: u16,
        k: usize,
        stride: u8,
        depthwise: bool,
        out: u16,
        relu: bool,
        residual: u16,
    },
    Relu(u16),
    Upsample(u16, u16),
    Concat(u16, u16),
    Add(u16, u16, bool),
}

const L: u16 = NET_INPUT;
const F_CHANNELS: u16 = 5;

/// A small U-Net-shaped feature net and a strided attention net (2 scales).
fn graph() -> (Vec<T>, usize) {
    let conv = |input, k, stride, out, relu, residual| T::Conv {
        input,
        k,
        stride,
        depthwise: false,
        out,
        relu,
        residual,
    };
    let ops = vec![
        conv(L, 3, 1, 6, true, L), // 0 full-resolution path
        conv(L, 3, 2, 6, true, L), // 1 e0, half resolution
        T::Conv {
            input: 1,
            k: 3,
            stride: 1,
            depthwise: true,
            out: 6,
            relu: true,
            residual: 1,
        }, // 2 depthwise + residual e0 (read again by 3: not in place)
        conv(2, 1, 1, 6, true, 1), // 3 pointwise + residual e0
        conv(3, 3, 2, 8, true, L), // 4 e1, quarter resolution
        // 5 the skip's projection, 6 → 4 channels: its input has a second reader (e1), so the
        // streamed schedule runs it ahead (`Graph::runs_ahead`).
        conv(3, 1, 1, 4, true, L),
        T::Upsample(4, 3),                    // 6 back to e0's map
        T::Concat(6, 5),                      // 7: 12 channels
        conv(7, 1, 1, 6, true, L),            // 8
        T::Upsample(8, 0),                    // 9 back to full resolution
        T::Add(9, 0, true),                   // 10
        conv(10, 1, 1, F_CHANNELS, false, L), // 11 F
        T::Relu(L),                           // 12 attention: ReLU(F_1)
        T::Conv {
            input: 12,
            k: 3,
            stride: 2,
            depthwise: true,
            out: F_CHANNELS,
            relu: true,
            residual: L,
        }, // 13
        conv(13, 1, 1, 2, false, L),          // 14 head: K = 2 logits at half resolution
    ];
    (ops, 12) // the attention net starts at op 12
}

fn requant(rng: &mut Rng) -> (i32, u8) {
    quantize_multiplier(0.6 + 0.8 * rng.unit())
}

/// A random valid version-2 blob of [`graph`].
fn random_graph_blob(rng: &mut Rng, normalize: bool) -> Vec<u8> {
    let (ops, first_attention) = graph();
    let align = |v: usize| v.div_ceil(4) * 4;
    // Channels and zero points along the graph.
    let mut channels = vec![0u16; ops.len()];
    let mut zeros = vec![0i8; ops.len()];
    let input_of = |i: u16, channels: &[u16], zeros: &[i8], att: bool| -> (u16, i8) {
        match (i, att) {
            (L, false) => (3, 0),
            (L, true) => (channels[11], zeros[11]),
            (j, _) => (channels[j as usize], zeros[j as usize]),
        }
    };
    let mut layers = Vec::new();
    let mut records = Vec::new();
    for (i, t) in ops.iter().enumerate() {
        let att = i >= first_attention;
        let mut rec = OpRecord {
            code: OpCode::Relu,
            attention: att,
            stride: 1,
            depthwise: false,
            relu: false,
            input_a: L,
            input_b: L,
            param: L,
            output_zero: 0,
            multiplier: [0, 0],
            shift: [0, 0],
        };
        match *t {
            T::Conv {
                input,
                k,
                stride,
                depthwise,
                out,
                relu,
                residual,
            } => {
                let (cin, zin) = input_of(input, &channels, &zeros, att);
                let z_out = if relu {
                    rng.range(-128, -100) as i8
                } else {
                    rng.range(-10, 10) as i8
                };
                let (rm, rn) = requant(rng);
                let has_res = residual != L;
                let kind = match (depthwise, k) {
                    (true, _) => LayerKind::Depthwise3x3,
                    (false, 1) => LayerKind::Conv1x1,
                    _ => LayerKind::Conv3x3,
                };
                layers.push(LayerRecord {
                    kind,
                    relu,
                    residual: has_res,
                    in_channels: cin,
                    out_channels: out,
                    input_zero: zin,
                    output_zero: z_out,
                    residual_zero: if has_res { zeros[residual as usize] } else { 0 },
                    residual_shift: if has_res { rn } else { 0 },
                    residual_multiplier: if has_res { rm } else { 0 },
                    input_scale: 0.02,
                    output_scale: 0.02,
                    weights_offset: 0,
                    bias_offset: 0,
                    multiplier_offset: 0,
                    shift_offset: 0,
                });
                rec.code = OpCode::Conv;
                rec.stride = stride;
                rec.depthwise = depthwise;
                rec.input_a = input;
                rec.input_b = residual;
                rec.param = (layers.len() - 1) as u16;
                rec.output_zero = z_out;
                channels[i] = out;
                zeros[i] = z_out;
            }
            T::Relu(a) | T::Upsample(a, _) => {
                let (c, z) = input_of(a, &channels, &zeros, att);
                rec.input_a = a;
                rec.output_zero = z;
                if let T::Upsample(_, to) = *t {
                    rec.code = OpCode::Upsample;
                    rec.param = to;
                }
                channels[i] = c;
                zeros[i] = z;
            }
            T::Concat(a, b) | T::Add(a, b, _) => {
                let (ca, _) = input_of(a, &channels, &zeros, att);
                let (m0, n0) = requant(rng);
                let (m1, n1) = requant(rng);
                let z = rng.range(-60, -20) as i8;
                rec.code = if matches!(t, T::Concat(..)) {
                    OpCode::Concat
                } else {
                    OpCode::Add
                };
                rec.relu = matches!(t, T::Add(_, _, true));
                rec.input_a = a;
                rec.input_b = b;
                rec.output_zero = z;
                rec.multiplier = [m0, m1];
                rec.shift = [n0, n1];
                channels[i] = if rec.code == OpCode::Concat {
                    ca + channels[b as usize]
                } else {
                    ca
                };
                zeros[i] = z;
            }
        }
        records.push(rec);
    }
    // Layout: header, layer table, op table, fusion, softmax table, tensors, CRC.
    let layer_table = HEADER_LEN;
    let op_table = align(layer_table + layers.len() * LAYER_RECORD_LEN);
    let fusion = align(op_table + records.len() * OP_RECORD_LEN);
    let softmax = align(fusion + FUSION_RECORD_LEN);
    let mut at = softmax + 1024;
    for l in layers.iter_mut() {
        let out = usize::from(l.out_channels);
        l.weights_offset = at as u32;
        at = align(at + l.weights_len());
        l.bias_offset = at as u32;
        at = align(at + 4 * out);
        l.multiplier_offset = at as u32;
        at = align(at + 4 * out);
        l.shift_offset = at as u32;
        at = align(at + out);
    }
    let total = at + 4;
    let header = Header {
        total_len: total as u32,
        variant: Variant::Attention,
        input: InputKind::Rgb,
        channels: F_CHANNELS,
        scale_count: 2,
        feature_blocks: 0,
        attention_blocks: 0,
        scale_num: [1, 2, 0, 0],
        scale_den: [1, 1, 0, 0],
        layer_count: layers.len() as u16,
        layer_table_offset: layer_table as u32,
        fusion_offset: fusion as u32,
        softmax_offset: softmax as u32,
        version: VERSION,
        normalize,
        input_norm: InputNorm::None,
        norm_rounding: NormRounding::Nearest,
        op_count: records.len() as u16,
        op_table_offset: op_table as u32,
    };
    let mut blob = vec![0u8; total];
    let mut hb = [0u8; HEADER_LEN];
    header.encode(&mut hb);
    blob[..HEADER_LEN].copy_from_slice(&hb);
    for (i, l) in layers.iter().enumerate() {
        let mut b = [0u8; LAYER_RECORD_LEN];
        l.encode(&mut b);
        let o = layer_table + i * LAYER_RECORD_LEN;
        blob[o..o + LAYER_RECORD_LEN].copy_from_slice(&b);
        let wl = l.weights_len();
        let w = rng.bytes(wl);
        blob[l.weights_offset as usize..l.weights_offset as usize + wl].copy_from_slice(&w);
        let taps = wl as f64 / f64::from(l.out_channels);
        for c in 0..usize::from(l.out_channels) {
            let bias = rng.range(-2000, 2000) as i32;
            let (m, n) = quantize_multiplier((0.5 + rng.unit()) / (taps.sqrt() * 45.0));
            let b = l.bias_offset as usize + 4 * c;
            blob[b..b + 4].copy_from_slice(&bias.to_le_bytes());
            let mo = l.multiplier_offset as usize + 4 * c;
            blob[mo..mo + 4].copy_from_slice(&m.to_le_bytes());
            blob[l.shift_offset as usize + c] = n;
        }
    }
    for (i, r) in records.iter().enumerate() {
        let mut b = [0u8; OP_RECORD_LEN];
        r.encode(&mut b);
        let o = op_table + i * OP_RECORD_LEN;
        blob[o..o + OP_RECORD_LEN].copy_from_slice(&b);
    }
    let (m, n) = quantize_multiplier((0.5 + rng.unit()) / f64::from(1u32 << 19));
    let f = FusionRecord {
        multiplier: m,
        shift: n,
        feature_zero: zeros[11],
        feature_scale: 0.05,
        descriptor_scale: 0.05,
    };
    let mut fb = [0u8; FUSION_RECORD_LEN];
    f.encode(&mut fb);
    blob[fusion..fusion + FUSION_RECORD_LEN].copy_from_slice(&fb);
    for (i, e) in softmax_exp_table(0.05).iter().enumerate() {
        blob[softmax + 4 * i..softmax + 4 * i + 4].copy_from_slice(&e.to_le_bytes());
    }
    seal(&mut blob);
    blob
}

/// A whole map: values, width, height, channels.
#[derive(Clone)]
struct Map {
    v: Vec<i8>,
    w: usize,
    h: usize,
    c: usize,
}

fn resample_map(m: &Map, w: usize, h: usize, z: i8) -> Map {
    let mut v = Vec::with_capacity(w * h * m.c);
    for y in 0..h {
        let ty = resample_tap(y, m.h, h).unwrap();
        for x in 0..w {
            let tx = resample_tap(x, m.w, w).unwrap();
            for ch in 0..m.c {
                let f = |xx: usize, yy: usize| {
                    i32::from(m.v[(yy * m.w + xx) * m.c + ch]) - i32::from(z)
                };
                let s = bilinear_q20(
                    f(tx.i0, ty.i0),
                    f(tx.i1, ty.i0),
                    f(tx.i0, ty.i1),
                    f(tx.i1, ty.i1),
                    tx.lambda10,
                    ty.lambda10,
                );
                v.push(clamp_i8(i32::from(z) + ((s + (1 << 19)) >> 20), -128));
            }
        }
    }
    Map { v, w, h, c: m.c }
}

/// The op graph on whole maps, straight from NUMERICS.md §8 and §11.
fn ref_net(model: &Model, level: Map, features_in: Option<Map>, attention: bool) -> Vec<Map> {
    let g = model.graph();
    let mut maps: Vec<Option<Map>> = vec![None; g.ops().len()];
    for (i, op) in g.ops().iter().enumerate() {
        let is_att = op.net == autoscaler::graph::Net::Attention;
        if is_att != attention {
            continue;
        }
        let input = match op.input {
            autoscaler::graph::Input::Level => level.clone(),
            autoscaler::graph::Input::Op(j) => match (&maps[j], &features_in) {
                (Some(m), _) => m.clone(),
                (None, Some(f)) => f.clone(),
                (None, None) => unreachable!(),
            },
        };
        let out = match op.kind {
            autoscaler::graph::OpKind::Conv {
                layer,
                stride,
                residual,
                ..
            } => {
                let l = model.layer(layer).unwrap();
                let r = l.record;
                let k = r.kind.kernel();
                let dw = r.kind == LayerKind::Depthwise3x3;
                let (ow, oh) = (input.w.div_ceil(stride), input.h.div_ceil(stride));
                let cout = usize::from(r.out_channels);
                let mut v = vec![0i8; ow * oh * cout];
                for y in 0..oh {
                    for x in 0..ow {
                        for o in 0..cout {
                            let mut acc = l.bias(o).unwrap();
                            for ky in 0..k {
                                for kx in 0..k {
                                    let iy = (stride * y + ky) as isize - (k / 2) as isize;
                                    let ix = (stride * x + kx) as isize - (k / 2) as isize;
                                    if iy < 0
                                        || ix < 0
                                        || iy >= input.h as isize
                                        || ix >= input.w as isize
                                    {
                                        continue;
                                    }
                                    let px = (iy as usize * input.w + ix as usize) * input.c;
                                    let chans: Vec<usize> =
                                        if dw { vec![o] } else { (0..input.c).collect() };
                                    for ci in chans {
                                        // A depthwise filter reads its own channel only.
                                        let w =
                                            l.weight(o, ky, kx, if dw { 0 } else { ci }).unwrap();
                                        acc += i32::from(w)
                                            * (i32::from(input.v[px + ci])
                                                - i32::from(r.input_zero));
                                    }
                                }
                            }
                            let mut val = i32::from(r.output_zero)
                                + requantize(acc, l.multiplier(o).unwrap(), l.shift(o).unwrap());
                            if let Some(rj) = residual {
                                let res = maps[rj].as_ref().unwrap();
                                let rv = i32::from(res.v[(y * ow + x) * cout + o])
                                    - i32::from(r.residual_zero);
                                val += requantize(rv, r.residual_multiplier, r.residual_shift);
                            }
                            v[(y * ow + x) * cout + o] =
                                clamp_i8(val, if r.relu { r.output_zero } else { -128 });
                        }
                    }
                }
                Map {
                    v,
                    w: ow,
                    h: oh,
                    c: cout,
                }
            }
            autoscaler::graph::OpKind::Relu => Map {
                v: input.v.iter().map(|&q| q.max(op.zero)).collect(),
                ..input
            },
            autoscaler::graph::OpKind::Upsample { to } => {
                let t = maps[to].as_ref().unwrap();
                resample_map(&input, t.w, t.h, op.zero)
            }
            autoscaler::graph::OpKind::Concat { second, requant: q }
            | autoscaler::graph::OpKind::Add {
                second, requant: q, ..
            } => {
                let b = maps[second].as_ref().unwrap();
                let za = match op.input {
                    autoscaler::graph::Input::Op(j) => g.ops()[j].zero,
                    _ => 0,
                };
                let zb = g.ops()[second].zero;
                let ra =
                    |x: i8| requantize(i32::from(x) - i32::from(za), q[0].multiplier, q[0].shift);
                let rb =
                    |x: i8| requantize(i32::from(x) - i32::from(zb), q[1].multiplier, q[1].shift);
                let z = i32::from(op.zero);
                let mut v = Vec::new();
                let concat = matches!(op.kind, autoscaler::graph::OpKind::Concat { .. });
                for p in 0..input.w * input.h {
                    let pa = &input.v[p * input.c..(p + 1) * input.c];
                    let pb = &b.v[p * b.c..(p + 1) * b.c];
                    if concat {
                        v.extend(pa.iter().map(|&x| clamp_i8(z + ra(x), -128)));
                        v.extend(pb.iter().map(|&x| clamp_i8(z + rb(x), -128)));
                    } else {
                        let lo = match op.kind {
                            autoscaler::graph::OpKind::Add { relu: true, .. } => op.zero,
                            _ => -128,
                        };
                        v.extend(
                            pa.iter()
                                .zip(pb)
                                .map(|(&x, &y)| clamp_i8(z + ra(x) + rb(y), lo)),
                        );
                    }
                }
                Map {
                    v,
                    w: input.w,
                    h: input.h,
                    c: op.channels,
                }
            }
        };
        maps[i] = Some(out);
    }
    maps.into_iter()
        .map(|m| {
            m.unwrap_or(Map {
                v: vec![],
                w: 0,
                h: 0,
                c: 0,
            })
        })
        .collect()
}

/// Descriptors (and Q15 attention) of the whole image, from whole maps.
fn reference(model: &Model, img: &ImageView) -> (Vec<i8>, Vec<u16>) {
    let (w, h) = (img.width(), img.height());
    let g = model.graph();
    let c = model.channels();
    let mut feats = Vec::new();
    let mut attention = vec![0u16; w * h * 2];
    for s in model.scales() {
        let (lw, lh) = (s.size(w).unwrap(), s.size(h).unwrap());
        let level = Map {
            v: ref_pyramid(img, lw, lh),
            w: lw,
            h: lh,
            c: 3,
        };
        let maps = ref_net(model, level, None, false);
        let f = maps[g.features()].clone();
        if s.is_unit() {
            let att = ref_net(
                model,
                Map {
                    v: vec![],
                    w: 0,
                    h: 0,
                    c: 0,
                },
                Some(f.clone()),
                true,
            );
            let head = g.head().unwrap();
            let logits = resample_map(&att[head], w, h, g.ops()[head].zero);
            let table = model.softmax_table().unwrap();
            for p in 0..w * h {
                softmax_q15(
                    &logits.v[p * 2..p * 2 + 2],
                    &table,
                    &mut attention[p * 2..p * 2 + 2],
                );
            }
        }
        feats.push(f);
    }
    let fr = model.fusion();
    let z_f = fr.feature_zero;
    let mut desc = vec![0i8; w * h * c];
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            for ch in 0..c {
                let mut acc = 0i32;
                for (k, f) in feats.iter().enumerate() {
                    let tx = resample_tap(x, f.w, w).unwrap();
                    let ty = resample_tap(y, f.h, h).unwrap();
                    let v = |xx: usize, yy: usize| {
                        i32::from(f.v[(yy * f.w + xx) * c + ch]) - i32::from(z_f)
                    };
                    let u = upsample_q4(bilinear_q20(
                        v(tx.i0, ty.i0),
                        v(tx.i1, ty.i0),
                        v(tx.i0, ty.i1),
                        v(tx.i1, ty.i1),
                        tx.lambda10,
                        ty.lambda10,
                    ));
                    acc += i32::from(attention[p * 2 + k]) * u;
                }
                desc[p * c + ch] = clamp_i8(requantize(acc, fr.multiplier, fr.shift), -128);
            }
            if model.normalize() {
                normalize_descriptor(&mut desc[p * c..(p + 1) * c]);
            }
        }
    }
    (desc, attention)
}

#[test]
fn graph_model_matches_reference_for_every_tiling() {
    for (seed, normalize) in [(1u64, false), (2, true)] {
        let mut rng = Rng::new(seed);
        let blob = random_graph_blob(&mut rng, normalize);
        let model = Model::parse(&blob).expect("graph blob parses");
        let step = if normalize {
            1.0 / 127.0
        } else {
            model.fusion().descriptor_scale
        };
        assert_eq!(model.descriptor_scale(), step);
        assert_eq!(model.graph().ops().len(), 15);
        let ahead: Vec<usize> = (0..15).filter(|&i| model.graph().runs_ahead(i)).collect();
        assert_eq!(ahead, [5], "only the skip projection runs ahead");
        // Run ahead, the projection leaves its input (op 3) only to e1's 3×3 stride-2 reads.
        let plan = Plan::new(&model, 64, 64, &ExtractConfig::streamed(64, 1)).unwrap();
        assert!(plan.op_ring(0, 3).unwrap().rows <= 3);
        for (w, h) in [(1, 1), (2, 3), (9, 7), (17, 12), (23, 16)] {
            let pixels = random_image(w, h, PixelFormat::Rgb8, &mut rng);
            let img = ImageView::packed(&pixels, w, h, PixelFormat::Rgb8).unwrap();
            let (want_d, want_a) = reference(&model, &img);
            let (d, a) = run_engine(&model, &img, &ExtractConfig::untiled(), true);
            assert_eq!(a, want_a, "attention vs reference, {w}x{h}");
            assert_eq!(d, want_d, "descriptors vs reference, {w}x{h}");
            let distinct = d
                .iter()
                .map(|&v| v as u8)
                .collect::<std::collections::BTreeSet<_>>();
            assert!(
                distinct.len() > 8 || d.len() < 64,
                "degenerate model: {} values",
                distinct.len()
            );
            for (tw, th) in [(1, 1), (3, 2), (5, 7), (8, 8), (16, 3), (100, 100)] {
                let (dt, at) = run_engine(&model, &img, &ExtractConfig::new(tw, th), true);
                assert_eq!(dt, d, "tile {tw}x{th} on {w}x{h}");
                assert_eq!(at, a, "attention, tile {tw}x{th} on {w}x{h}");
                // Streamed: bands of tw, strips of th rows (strides 2 and 4, upsample, concat,
                // add and residuals all cross strip edges).
                let (ds, as_) = run_engine(&model, &img, &ExtractConfig::streamed(tw, th), true);
                assert_eq!(ds, d, "streamed {tw}x{th} on {w}x{h}");
                assert_eq!(as_, a, "attention, streamed {tw}x{th} on {w}x{h}");
            }
        }
        if normalize {
            let pixels = random_image(9, 7, PixelFormat::Rgb8, &mut rng);
            let img = ImageView::packed(&pixels, 9, 7, PixelFormat::Rgb8).unwrap();
            let (d, _) = run_engine(&model, &img, &ExtractConfig::untiled(), false);
            for px in d.chunks_exact(usize::from(F_CHANNELS)) {
                let n: i32 = px.iter().map(|&q| i32::from(q) * i32::from(q)).sum();
                assert!(
                    n == 0 || (127 * 127 - 700..=127 * 127 + 700).contains(&n),
                    "norm² {n}"
                );
            }
        }
    }
}

#[test]
fn graph_blob_errors_are_named() {
    let mut rng = Rng::new(3);
    let blob = random_graph_blob(&mut rng, false);
    let h = *Model::parse(&blob).unwrap().header();
    let op = |i: usize| h.op_table_offset as usize + i * OP_RECORD_LEN;
    let mutate = |f: &dyn Fn(&mut Vec<u8>)| {
        let mut b = blob.clone();
        f(&mut b);
        seal(&mut b);
        Model::parse(&b).unwrap_err()
    };
    // A forward reference: op 3 reading op 5.
    assert!(matches!(
        mutate(&|b| b[op(3) + 4..op(3) + 6].copy_from_slice(&5u16.to_le_bytes())),
        FormatError::InvalidOp {
            op: 3,
            field: "input a",
            ..
        }
    ));
    // An unknown kind, a stride of 3.
    assert!(matches!(
        mutate(&|b| b[op(0)] = 9),
        FormatError::InvalidOp {
            op: 0,
            field: "kind",
            ..
        }
    ));
    assert!(matches!(
        mutate(&|b| b[op(1) + 2] = 3),
        FormatError::InvalidOp {
            op: 1,
            field: "stride",
            ..
        }
    ));
    // A residual on another map: op 3's residual moved from e0 (half) to the full path.
    assert!(matches!(
        mutate(&|b| b[op(3) + 6..op(3) + 8].copy_from_slice(&0u16.to_le_bytes())),
        FormatError::InvalidOp {
            op: 3,
            field: "input b",
            ..
        } | FormatError::InvalidLayer { .. }
    ));
    // Concat operands on different maps: op 7 = concat(up1, e1) instead of concat(up1, proj).
    assert!(matches!(
        mutate(&|b| b[op(7) + 6..op(7) + 8].copy_from_slice(&4u16.to_le_bytes())),
        FormatError::InvalidOp {
            op: 7,
            field: "input b",
            ..
        }
    ));
    // An upsample whose zero point is not its input's.
    assert!(matches!(
        mutate(&|b| b[op(6) + 10] = b[op(6) + 10].wrapping_add(1)),
        FormatError::InvalidOp {
            op: 6,
            field: "output zero point",
            ..
        }
    ));
    // The whole op table truncated: fewer ops than layers use.
    assert!(matches!(
        mutate(&|b| b[56..58].copy_from_slice(&10u16.to_le_bytes())),
        FormatError::InvalidOp { .. } | FormatError::InvalidField { .. }
    ));
}

/// `blob` with header flag bit 1 (NUMERICS.md §13, `"image"`) set, resealed.
fn with_input_norm(blob: &[u8]) -> Vec<u8> {
    let mut b = blob.to_vec();
    b[21] |= 0b10;
    seal(&mut b);
    b
}

/// `pixels` (RGB) mapped through §13's tables of the whole picture.
fn normalised(pixels: &[u8], w: usize, h: usize) -> Vec<u8> {
    let img = ImageView::packed(pixels, w, h, PixelFormat::Rgb8).unwrap();
    let t = InputTables::measure(&img);
    pixels
        .iter()
        .enumerate()
        .map(|(i, &p)| t.map(i % 3, p))
        .collect()
}

/// A §13 model reads the picture through the whole picture's tables before the pyramid, and
/// nothing else changes: its bytes are those of the same blob without the flag on the mapped
/// picture, for every schedule (tiles and strips measure the whole picture, not their part).
#[test]
fn input_norm_image_reads_the_picture_through_the_whole_pictures_tables() {
    let mut rng = Rng::new(4);
    let plain_blob = random_graph_blob(&mut rng, true);
    let norm_blob = with_input_norm(&plain_blob);
    let plain = Model::parse(&plain_blob).unwrap();
    let norm = Model::parse(&norm_blob).unwrap();
    assert_eq!(plain.input_norm(), InputNorm::None);
    assert_eq!(norm.input_norm(), InputNorm::Image);
    for (w, h) in [(1, 1), (9, 7), (23, 16)] {
        // Dark, so the tables stretch it (σ ≈ 14 grey levels, above §13's floor of 8).
        let pixels: Vec<u8> = random_image(w, h, PixelFormat::Rgb8, &mut rng)
            .iter()
            .map(|&p| 20 + p / 2)
            .collect();
        let mapped = normalised(&pixels, w, h);
        assert!(w * h == 1 || mapped != pixels);
        let img = ImageView::packed(&pixels, w, h, PixelFormat::Rgb8).unwrap();
        let img_mapped = ImageView::packed(&mapped, w, h, PixelFormat::Rgb8).unwrap();
        let (want, want_a) = run_engine(&plain, &img_mapped, &ExtractConfig::untiled(), true);
        for config in [
            ExtractConfig::untiled(),
            ExtractConfig::new(5, 3),
            ExtractConfig::streamed(4, 2),
        ] {
            let (d, a) = run_engine(&norm, &img, &config, true);
            assert_eq!(d, want, "{w}x{h} {config:?}");
            assert_eq!(a, want_a, "{w}x{h} {config:?}");
        }
        // A gain and black-level change of the whole picture cancels, up to the rounding of
        // the brighter copy's pixels and of the tables: the model sees the same picture.
        let brighter: Vec<u8> = pixels.iter().map(|&p| p + p / 2 + 5).collect();
        let off = normalised(&brighter, w, h)
            .iter()
            .zip(&mapped)
            .map(|(&a, &b)| a.abs_diff(b))
            .max();
        assert!(off <= Some(2), "{w}x{h}: {off:?}");
    }
}

#[test]
fn header_flags_beyond_the_known_two_are_refused() {
    let mut rng = Rng::new(5);
    let mut blob = random_graph_blob(&mut rng, false);
    // Bit 3 is unknown; bit 2 (the norm correction) is a way of normalising, so needs bit 0.
    for flags in [0b1000, 0b100, 0b110] {
        blob[21] = flags;
        seal(&mut blob);
        let e = Model::parse(&blob).unwrap_err();
        assert!(e.to_string().contains("flags"), "{flags:#b}: {e}");
    }
    for flags in [0b101, 0b111, 0b011] {
        blob[21] = flags;
        seal(&mut blob);
        assert!(Model::parse(&blob).is_ok(), "{flags:#b}");
    }
}

/// A blob with header flag bit 2 (NUMERICS.md §12's norm correction) gives, for every
/// schedule, the nearest-rounded blob's descriptors with `correct_descriptor_norm` applied to
/// each, and their `Σ y²` closer to 127².
#[test]
fn norm_exact_blobs_correct_every_descriptor_norm() {
    let mut rng = Rng::new(6);
    let nearest_blob = random_graph_blob(&mut rng, true);
    let mut exact_blob = nearest_blob.clone();
    exact_blob[21] |= 0b100;
    seal(&mut exact_blob);
    let nearest = Model::parse(&nearest_blob).unwrap();
    let exact = Model::parse(&exact_blob).unwrap();
    assert_eq!(nearest.norm_rounding(), NormRounding::Nearest);
    assert_eq!(exact.norm_rounding(), NormRounding::NormExact);
    let c = usize::from(F_CHANNELS);
    let (mut before, mut after) = (0i64, 0i64);
    for (w, h) in [(1, 1), (9, 7), (23, 16)] {
        let pixels = random_image(w, h, PixelFormat::Rgb8, &mut rng);
        let img = ImageView::packed(&pixels, w, h, PixelFormat::Rgb8).unwrap();
        let (mut want, _) = run_engine(&nearest, &img, &ExtractConfig::untiled(), false);
        for px in want.chunks_exact(c) {
            let e = px.iter().map(|&q| i32::from(q).pow(2)).sum::<i32>() - 127 * 127;
            before += i64::from(e).pow(2);
        }
        want.chunks_exact_mut(c).for_each(correct_descriptor_norm);
        for px in want.chunks_exact(c) {
            let e = px.iter().map(|&q| i32::from(q).pow(2)).sum::<i32>() - 127 * 127;
            after += i64::from(e).pow(2);
        }
        for config in [
            ExtractConfig::untiled(),
            ExtractConfig::new(5, 3),
            ExtractConfig::streamed(4, 2),
        ] {
            let (d, _) = run_engine(&exact, &img, &config, false);
            assert_eq!(d, want, "{w}x{h} {config:?}");
        }
    }
    assert!(after * 4 < before, "Σ(Σy² − 127²)²: {before} → {after}");
}
