//! The blob `convert` writes parses with `autoscaler::Model::parse`, and every field holds what
//! the quantizer decided (NUMERICS.md §8, FORMAT.md §2).

use std::path::PathBuf;

use autoscaler::format::{LayerKind, Variant};
use autoscaler::numerics::softmax_exp_table;
use autoscaler::Model;
use autoscaler_tools::calibrate::{load_images, Clipping};
use autoscaler_tools::convert::convert;
use autoscaler_tools::model_file::{ConfigVariant, FloatModel};
use autoscaler_tools::quantize::QuantParams;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn load(name: &str) -> FloatModel {
    let dir = repo().join("tests/data/random");
    FloatModel::load(
        &dir.join(format!("{name}.safetensors")),
        &dir.join(format!("{name}.json")),
    )
    .unwrap()
}

#[test]
fn written_blob_parses_and_matches_the_quantizer() {
    for name in [
        "random-single-c8",
        "random-concat2-c8",
        "random-x2-c8",
        "random-x2-c8-gray",
        "random-x4-c8",
    ] {
        let model = load(name);
        let cfg = &model.config;
        let images =
            load_images(&[repo().join("tests/data/calibration")], cfg.input_channels).unwrap();
        let conv = convert(&model, &images, &[], Clipping::Mse).unwrap();
        let blob = &conv.quantized.blob;
        let parsed = Model::parse(blob).unwrap_or_else(|e| panic!("{name}: {e}"));

        // Header = config.
        let want_variant = match cfg.variant {
            ConfigVariant::Single => Variant::Single,
            ConfigVariant::Concat2 => Variant::Concat,
            ConfigVariant::X2 | ConfigVariant::X4 => Variant::Attention,
            ConfigVariant::Graph { .. } => unreachable!("version-1 models only"),
        };
        assert_eq!(parsed.variant(), want_variant, "{name}");
        assert_eq!(parsed.input().channels(), cfg.input_channels);
        assert_eq!(parsed.channels(), cfg.channels);
        assert_eq!(parsed.descriptor_channels(), cfg.descriptor_channels());
        assert_eq!(parsed.feature_blocks(), cfg.feature_blocks);
        assert_eq!(parsed.attention_blocks(), cfg.attention_blocks);
        let fr: Vec<(u32, u32)> = cfg.scales.iter().map(|s| (s.num, s.den)).collect();
        let got: Vec<(u32, u32)> = parsed
            .scale_fractions()
            .map(|(n, d)| (u32::from(n), u32::from(d)))
            .collect();
        assert_eq!(got, fr, "{name}");
        assert_eq!(parsed.layer_count(), model.layers().len());

        // Layers: zero points and scales are the calibration's, weights dequantize to the
        // folded float weights within half a step, biases and multipliers as NUMERICS.md §8.
        for (l, (fconv, role)) in model.layers().iter().enumerate() {
            let layer = parsed.layer(l).unwrap();
            let rec = layer.record;
            let out = conv.calibration.layers[l].params;
            let input = if l == 0 {
                QuantParams::INPUT
            } else {
                conv.calibration.layers[l - 1].params
            };
            assert_eq!((rec.output_zero, rec.output_scale), (out.zero, out.scale));
            assert_eq!((rec.input_zero, rec.input_scale), (input.zero, input.scale));
            assert_eq!(rec.relu, role.relu);
            assert_eq!(rec.residual, role.residual);
            assert_eq!(
                rec.kind,
                if fconv.kernel == 3 {
                    LayerKind::Conv3x3
                } else {
                    LayerKind::Conv1x1
                }
            );
            if role.residual {
                let res = conv.calibration.layers[l - 2].params;
                assert_eq!(rec.residual_zero, res.zero);
                let r =
                    f64::from(rec.residual_multiplier) * 2f64.powi(-i32::from(rec.residual_shift));
                let want = f64::from(res.scale) / f64::from(out.scale);
                assert!(
                    (r / want - 1.0).abs() < 1e-8,
                    "{name} layer {l}: {r} vs {want}"
                );
            }
            for o in 0..fconv.out_channels {
                let w = fconv.channel_weights(o);
                let absmax = w.iter().map(|v| f64::from(v.abs())).fold(0.0, f64::max);
                let s_w = if absmax > 0.0 { absmax / 127.0 } else { 1.0 };
                let filter = layer.filter(o).unwrap();
                assert_eq!(filter.len(), w.len());
                for (&q, &f) in filter.iter().zip(w) {
                    let back = f64::from(q as i8) * s_w;
                    assert!((back - f64::from(f)).abs() <= 0.5 * s_w + 1e-12);
                }
                let acc_scale = f64::from(input.scale) * s_w;
                let bias = layer.bias(o).unwrap();
                assert!((f64::from(bias) - f64::from(fconv.bias[o]) / acc_scale).abs() <= 0.5);
                let (m, n) = (layer.multiplier(o).unwrap(), layer.shift(o).unwrap());
                let r = f64::from(m) * 2f64.powi(-i32::from(n));
                let want = acc_scale / f64::from(out.scale);
                assert!((r / want - 1.0).abs() < 1e-8, "{name} layer {l}/{o}");
            }
        }

        // Fusion and softmax table.
        let fusion = parsed.fusion();
        let f = conv.calibration.op_params[model.net.features];
        assert_eq!(
            (fusion.feature_zero, fusion.feature_scale),
            (f.zero, f.scale)
        );
        assert_eq!(
            fusion.descriptor_scale,
            conv.calibration.descriptor.params.scale
        );
        let r = f64::from(fusion.multiplier) * 2f64.powi(-i32::from(fusion.shift));
        let want = f64::from(f.scale) / (524288.0 * f64::from(fusion.descriptor_scale));
        assert!((r / want - 1.0).abs() < 1e-8, "{name} fusion");
        match parsed.softmax_table() {
            Some(t) => {
                let s_l = conv.calibration.layers.last().unwrap().params.scale;
                assert_eq!(t, softmax_exp_table(s_l));
                assert!(cfg.variant.has_attention());
            }
            None => assert!(!cfg.variant.has_attention()),
        }
        println!(
            "{name}: {} bytes, descriptor SQNR {:.1} dB",
            blob.len(),
            conv.calibration.descriptor.sqnr_db
        );
    }
}

#[test]
fn calibration_is_deterministic_and_mse_never_loses_to_minmax() {
    let model = load("random-x2-c8");
    let images = load_images(&[repo().join("tests/data/calibration")], 3).unwrap();
    let a = convert(&model, &images, &[], Clipping::Mse).unwrap();
    let b = convert(&model, &images, &[], Clipping::Mse).unwrap();
    assert_eq!(a.quantized.blob, b.quantized.blob);
    let m = convert(&model, &images, &[], Clipping::MinMax).unwrap();
    for (l, lm) in a.calibration.layers.iter().zip(&m.calibration.layers) {
        // MSE picks the least-noise candidate, and min/max is one of the candidates.
        assert!(l.sqnr_db >= l.minmax_sqnr_db);
        assert_eq!(l.minmax_sqnr_db, lm.sqnr_db);
    }
}
