//! A version-2 model (FORMAT.md §1.1) converts to a format-version-2 blob (FORMAT.md §2.1):
//! the header, op table and layer records are read back here by hand, field by field, and
//! hold what the network and the calibration say (NUMERICS.md §8, §11); the int8 engine runs
//! the blob close to the f32 reference.

use std::path::PathBuf;

use autoscaler_tools::blob::{DEPTHWISE_3X3, NO_OP, OP_RECORD_LEN};
use autoscaler_tools::calibrate::{load_images, Clipping};
use autoscaler_tools::convert::{convert, Conversion};
use autoscaler_tools::model_file::{FloatModel, FloatOpKind, Src};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn load() -> FloatModel {
    let dir = repo().join("tests/data/random");
    FloatModel::load(
        &dir.join("random-graph-c8.safetensors"),
        &dir.join("random-graph-c8.json"),
    )
    .unwrap()
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn i32_at(b: &[u8], at: usize) -> i32 {
    u32_at(b, at) as i32
}

fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_bits(u32_at(b, at))
}

fn converted(model: &FloatModel) -> Conversion {
    let images = load_images(&[repo().join("tests/data/calibration")], 3).unwrap();
    let eval = load_images(&[repo().join("tests/data/images")], 3).unwrap();
    convert(model, &images, &eval, Clipping::Mse).unwrap()
}

#[test]
fn graph_model_writes_a_version_2_blob_field_by_field() {
    let model = load();
    let net = &model.net;
    // The JSON names `up`'s target `full` after it: the description puts `full` first.
    let names: Vec<&str> = net.ops.iter().map(|o| o.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "feature.s1",
            "feature.dw",
            "feature.pw",
            "feature.full",
            "feature.up",
            "feature.cat",
            "feature.mix",
            "feature.side",
            "feature.sum",
            "feature.f",
            "attention.r",
            "attention.a1",
            "attention.a1dw",
            "attention.head"
        ]
    );
    let conv = converted(&model);
    let b = &conv.quantized.blob;
    let p = &conv.calibration.op_params;

    // Header (FORMAT.md §2.1).
    assert_eq!(&b[..8], b"ASCALER\0");
    assert_eq!(u16_at(b, 8), 2, "format version");
    assert_eq!(u16_at(b, 10), 64);
    assert_eq!(u32_at(b, 12) as usize, b.len());
    assert_eq!(b[16], 2, "variant attention");
    assert_eq!(b[17], 3, "RGB");
    assert_eq!(u16_at(b, 18), 6, "descriptor channels = F's");
    assert_eq!(b[20], 2, "K");
    assert_eq!(b[21], 1, "flags: normalise");
    assert_eq!(b[22], 0);
    assert_eq!(&b[24..28], &[1, 2, 0, 0]);
    assert_eq!(&b[32..36], &[1, 1, 0, 0]);
    assert_eq!(u16_at(b, 40) as usize, net.convs.len());
    assert_eq!(u16_at(b, 42), 48);
    let (layers_at, fusion_at, softmax_at) = (
        u32_at(b, 44) as usize,
        u32_at(b, 48) as usize,
        u32_at(b, 52) as usize,
    );
    assert_eq!(u16_at(b, 56) as usize, net.ops.len());
    assert_eq!(u16_at(b, 58) as usize, OP_RECORD_LEN);
    let ops_at = u32_at(b, 60) as usize;
    assert_eq!(layers_at, 64);
    assert_eq!(ops_at, 64 + 48 * net.convs.len());
    assert_eq!(fusion_at, ops_at + OP_RECORD_LEN * net.ops.len());
    assert_eq!(softmax_at, fusion_at + 16);
    let crc = u32_at(b, b.len() - 4);
    assert_eq!(crc, autoscaler::format::crc32(&b[..b.len() - 4]));

    // Op table: kind, net, stride, flags, references, zero points, requantization.
    let src = |s: Src| match s {
        Src::Input => NO_OP,
        Src::Op(j) => j as u16,
    };
    let input_params = |op: &autoscaler_tools::model_file::FloatOp, s: Src| match s {
        Src::Op(j) => p[j],
        Src::Input if op.net == autoscaler_tools::model_file::SubNet::Attention => p[net.features],
        Src::Input => autoscaler_tools::quantize::QuantParams::INPUT,
    };
    for (i, op) in net.ops.iter().enumerate() {
        let r = &b[ops_at + i * OP_RECORD_LEN..][..OP_RECORD_LEN];
        let what = &op.name;
        assert_eq!(
            r[1],
            u8::from(op.net == autoscaler_tools::model_file::SubNet::Attention)
        );
        assert_eq!(u16_at(r, 4), src(op.inputs[0]), "{what} input a");
        assert_eq!(r[10] as i8, p[i].zero, "{what} output zero");
        assert_eq!((r[11], r[22], r[23]), (0, 0, 0), "{what} reserved");
        match op.kind {
            FloatOpKind::Conv {
                layer, residual, ..
            } => {
                let c = &net.convs[layer];
                assert_eq!(r[0], 0, "{what}");
                assert_eq!(r[2] as usize, c.stride, "{what}");
                assert_eq!(r[3], u8::from(c.depthwise), "{what}");
                assert_eq!(u16_at(r, 6), residual.map_or(NO_OP, src), "{what}");
                assert_eq!(u16_at(r, 8) as usize, layer, "{what}");
                // Its layer record: kind, channels, zero points chained along the edges.
                let lr = &b[layers_at + 48 * layer..][..48];
                let want_kind = match (c.depthwise, c.kernel) {
                    (true, _) => DEPTHWISE_3X3,
                    (false, 3) => 0,
                    _ => 1,
                };
                assert_eq!(lr[0], want_kind, "{what} layer kind");
                assert_eq!(u16_at(lr, 2) as usize, c.in_channels, "{what}");
                assert_eq!(u16_at(lr, 4) as usize, c.out_channels, "{what}");
                let input = input_params(op, op.inputs[0]);
                assert_eq!(lr[6] as i8, input.zero, "{what} input zero");
                assert_eq!(f32_at(lr, 16), input.scale, "{what} input scale");
                assert_eq!(lr[7] as i8, p[i].zero, "{what} output zero");
                if let Some(res) = residual {
                    assert_eq!(lr[1] & 2, 2);
                    assert_eq!(
                        lr[8] as i8,
                        input_params(op, res).zero,
                        "{what} residual zero"
                    );
                }
                let (w_at, b_at) = (u32_at(lr, 24) as usize, u32_at(lr, 28) as usize);
                let w_len = c.out_channels * c.taps_per_channel();
                assert!(
                    b_at >= w_at + w_len && b_at < w_at + w_len + 4,
                    "{what} weights"
                );
            }
            FloatOpKind::Relu | FloatOpKind::Upsample { .. } => {
                assert_eq!(p[i], input_params(op, op.inputs[0]), "{what} keeps (s, z)");
                assert_eq!(r[3], 0);
                assert_eq!(u16_at(r, 6), NO_OP);
                if let FloatOpKind::Upsample { to } = op.kind {
                    assert_eq!(r[0], 2);
                    assert_eq!(u16_at(r, 8), src(to), "{what} to");
                } else {
                    assert_eq!(r[0], 1);
                    assert_eq!(u16_at(r, 8), NO_OP);
                }
                assert_eq!(&r[12..22], &[0; 10]);
            }
            FloatOpKind::Concat | FloatOpKind::Add { .. } => {
                let add = matches!(op.kind, FloatOpKind::Add { .. });
                assert_eq!(r[0], if add { 4 } else { 3 }, "{what}");
                assert_eq!(r[3], if add { 2 } else { 0 }, "{what} flags");
                assert_eq!(u16_at(r, 6), src(op.inputs[1]), "{what} input b");
                for (k, &s) in op.inputs.iter().enumerate() {
                    let x = input_params(op, s);
                    let (m, n) = (i32_at(r, 12 + 4 * k), r[20 + k]);
                    let real = f64::from(m) * 2f64.powi(-i32::from(n));
                    let want = f64::from(x.scale) / f64::from(p[i].scale);
                    assert!((real / want - 1.0).abs() < 1e-8, "{what} input {k}");
                    assert!(
                        (1 << 30..=i32::MAX).contains(&m),
                        "{what} M in [2^30, 2^31)"
                    );
                }
            }
        }
    }
    // Fusion record: F's parameters; softmax table of the head's scale.
    assert_eq!(b[fusion_at + 5] as i8, p[net.features].zero);
    assert_eq!(f32_at(b, fusion_at + 8), p[net.features].scale);
    let table = autoscaler::numerics::softmax_exp_table(p[net.head.unwrap()].scale);
    for (k, e) in table.iter().enumerate() {
        assert_eq!(u32_at(b, softmax_at + 4 * k), *e);
    }
    // Deterministic.
    assert_eq!(converted(&model).quantized.blob, *b);
}

/// The int8 engine runs the version-2 blob (issue 15, engine side) and agrees with the f32
/// reference, normalised descriptors included (NUMERICS.md §12).
#[test]
fn graph_model_int8_engine_tracks_the_f32_reference() {
    let conv = converted(&load());
    let cal = &conv.calibration_fidelity;
    let eval = conv.eval_fidelity.as_ref().unwrap();
    println!(
        "graph c8: cosine {:.4} (calibration), {:.4} (eval), attention MAE {:?}",
        cal.mean_cosine, eval.mean_cosine, eval.attention_mae
    );
    assert!(cal.mean_cosine >= 0.998, "{}", cal.mean_cosine);
    assert!(eval.mean_cosine >= 0.995, "{}", eval.mean_cosine);
    assert!(eval.attention_mae.unwrap() < 0.05);
}

/// A version-2 config with `"input_norm": "image"` (NUMERICS.md §13) converts: header flag
/// bit 1, calibration and the fidelity check on normalised pictures (the reference reads
/// through the engine's tables), and the engine's bytes are the same blob's without the flag on
/// the picture mapped beforehand.
#[test]
fn an_input_normalising_model_converts_and_reads_pictures_through_its_tables() {
    use autoscaler::format::InputNorm;
    use autoscaler::pyramid::InputTables;
    use autoscaler::{extract_into, scratch_len, ExtractConfig, ImageView, Model, PixelFormat};

    let mut model = load();
    model.config.input_norm = InputNorm::Image;
    let conv = converted(&model);
    let b = conv.quantized.blob.clone();
    assert_eq!(b[21], 0b11, "flags: normalise descriptors, input norm");
    let eval = conv.eval_fidelity.as_ref().unwrap();
    assert!(eval.mean_cosine >= 0.995, "{}", eval.mean_cosine);

    let norm = Model::parse(&b).unwrap();
    assert_eq!(norm.input_norm(), InputNorm::Image);
    let mut plain_blob = b.clone();
    plain_blob[21] = 0b01;
    autoscaler::seal(&mut plain_blob);
    let plain = Model::parse(&plain_blob).unwrap();
    let run = |m: &Model, px: &[u8], w: usize, h: usize| {
        let img = ImageView::packed(px, w, h, PixelFormat::Rgb8).unwrap();
        let cfg = ExtractConfig::untiled();
        let mut scratch = vec![0i8; scratch_len(m, w, h, &cfg).unwrap()];
        let mut d = vec![0i8; w * h * m.descriptor_channels()];
        extract_into(m, &img, &cfg, &mut scratch, &mut d, None).unwrap();
        d
    };
    let images = load_images(&[repo().join("tests/data/images")], 3).unwrap();
    for im in &images {
        let (w, h) = (im.width, im.height);
        let t =
            InputTables::measure(&ImageView::packed(&im.pixels, w, h, PixelFormat::Rgb8).unwrap());
        let mapped: Vec<u8> = im
            .pixels
            .iter()
            .enumerate()
            .map(|(i, &p)| t.map(i % 3, p))
            .collect();
        assert_eq!(run(&norm, &im.pixels, w, h), run(&plain, &mapped, w, h));
    }
}
