//! Rewrites of [`Network`] that keep its float function and cut its int8 cost.
//!
//! One so far, for the U-Net decoders of the strided models: a 1×1 conv over
//! `concat(upsample(a), b)` is `conv_b(b) + upsample(conv_a(a))`, because bilinear
//! up-sampling is a per-pixel affine combination with weights summing to 1 (NUMERICS.md §3)
//! and a 1×1 conv is linear per pixel: both commute. The rewritten graph computes the `a`
//! half of the conv at `a`'s lower resolution, up-samples its `C_out` channels instead of
//! `a`'s, and adds them as the conv's residual, which is applied before the ReLU as the
//! original conv's sum was. The concat goes. Every op the rewrite emits is one the engine
//! already runs; only the int8 rounding points move (the low-resolution conv's output is
//! quantized once, where the original quantized `a`'s up-sampled copy and the concat).

use super::*;

impl Network {
    /// The network with every 1×1 conv over `concat(upsample(a), b)` split as the module doc
    /// says, and a line per split naming it; the same network and no lines when none applies.
    ///
    /// A conv is split when it is 1×1, stride 1, dense, without a residual; its one input is a
    /// concat of two tensors that only it reads; and one of those is an upsample op that only
    /// the concat reads. The op list keeps its length and order, so `features`, `head` and
    /// every other op's references stay valid: the upsample's place takes the low-resolution
    /// conv (named after the split conv, `.low`), the concat's the new upsample (the old one's
    /// name), and the conv keeps its place and name. Convs are renumbered in op order.
    pub fn with_low_resolution_decoders(&self) -> (Network, Vec<String>) {
        let mut readers = vec![0usize; self.ops.len()];
        for op in &self.ops {
            for s in op.references() {
                if let Src::Op(j) = s {
                    readers[j] += 1;
                }
            }
        }
        let only_read_once = |s: Src| match s {
            Src::Op(j) => readers[j] == 1 && j != self.features && Some(j) != self.head,
            Src::Input => false,
        };
        let mut ops = self.ops.clone();
        // Per op, the conv it runs (taken out of `self.convs` or split), in op order.
        let mut convs: Vec<Option<Conv>> = vec![None; ops.len()];
        for (i, op) in self.ops.iter().enumerate() {
            if let FloatOpKind::Conv { layer, .. } = op.kind {
                convs[i] = Some(self.convs[layer].clone());
            }
        }
        let mut lines = Vec::new();
        for (c, op) in self.ops.iter().enumerate() {
            let FloatOpKind::Conv {
                layer,
                residual: None,
                relu,
            } = op.kind
            else {
                continue;
            };
            let conv = &self.convs[layer];
            let (&[Src::Op(k)], true) = (
                &op.inputs[..],
                conv.kernel == 1 && conv.stride == 1 && !conv.depthwise,
            ) else {
                continue;
            };
            let concat = &self.ops[k];
            if concat.kind != FloatOpKind::Concat
                || concat.inputs.len() != 2
                || !only_read_once(Src::Op(k))
            {
                continue;
            }
            let upsampled = concat.inputs.iter().position(|&s| {
                only_read_once(s)
                    && matches!(s, Src::Op(u) if matches!(self.ops[u].kind, FloatOpKind::Upsample { .. }))
            });
            let Some(p) = upsampled else {
                continue;
            };
            let Src::Op(u) = concat.inputs[p] else {
                continue;
            };
            let (up, other) = (&self.ops[u], concat.inputs[1 - p]);
            let FloatOpKind::Upsample { to } = up.kind else {
                continue;
            };
            let low_input = up.inputs[0];
            let cu = up.channels;
            let cb = concat.channels - cu;
            // The conv's input channels of each part: the concat's order.
            let (up_at, other_at) = if p == 0 { (0, cu) } else { (cb, 0) };
            let part = |at: usize, n: usize, bias: Vec<f32>| Conv {
                kernel: 1,
                stride: 1,
                depthwise: false,
                in_channels: n,
                out_channels: conv.out_channels,
                weights: (0..conv.out_channels)
                    .flat_map(|o| conv.channel_weights(o)[at..at + n].iter().copied())
                    .collect(),
                bias,
            };
            let low_name = format!("{}.low", op.name);
            ops[u] = FloatOp {
                name: low_name.clone(),
                net: op.net,
                kind: FloatOpKind::Conv {
                    layer: 0,
                    residual: None,
                    relu: false,
                },
                inputs: vec![low_input],
                channels: conv.out_channels,
            };
            convs[u] = Some(part(up_at, cu, vec![0.0; conv.out_channels]));
            ops[k] = FloatOp {
                name: up.name.clone(),
                net: op.net,
                kind: FloatOpKind::Upsample { to },
                inputs: vec![Src::Op(u)],
                channels: conv.out_channels,
            };
            convs[k] = None;
            ops[c] = FloatOp {
                kind: FloatOpKind::Conv {
                    layer: 0,
                    residual: Some(Src::Op(k)),
                    relu,
                },
                inputs: vec![other],
                ..op.clone()
            };
            convs[c] = Some(part(other_at, cb, conv.bias.clone()));
            let name = |s: Src| match s {
                Src::Input => "input".to_string(),
                Src::Op(j) => self.ops[j].name.clone(),
            };
            let parts = if p == 0 {
                [up.name.clone(), name(other)]
            } else {
                [name(other), up.name.clone()]
            };
            lines.push(format!(
                "{}: 1x1 over concat({}, {}) split: {low_name} ({cu} -> {} channels) at the \
                 resolution of {}, up-sampled by {}, added as {}'s residual",
                op.name,
                parts[0],
                parts[1],
                conv.out_channels,
                name(low_input),
                up.name,
                op.name,
            ));
        }
        let mut table = Vec::new();
        for (op, conv) in ops.iter_mut().zip(convs) {
            if let (FloatOpKind::Conv { layer, .. }, Some(conv)) = (&mut op.kind, conv) {
                *layer = table.len();
                table.push(conv);
            }
        }
        let net = Network {
            ops,
            convs: table,
            features: self.features,
            head: self.head,
        };
        (net, lines)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::{Reference, ReferenceImage, ReferenceOutput, Tensor};

    /// A committed float model, by its path from the repository root without the extension.
    fn load(stem: &str) -> FloatModel {
        let root = format!("{}/../{stem}", env!("CARGO_MANIFEST_DIR"));
        FloatModel::load(
            Path::new(&format!("{root}.safetensors")),
            Path::new(&format!("{root}.json")),
        )
        .unwrap()
    }

    /// The shipped MCU model, whose decoder has three splittable convs.
    fn mcu() -> FloatModel {
        load("model-weights/autoscaler-mcu-c32")
    }

    /// The committed random graph model: its `mix` is a 1×1 conv over `concat(up, full)`.
    fn graph_model() -> FloatModel {
        load("tests/data/random/random-graph-c8")
    }

    /// The largest difference between `a` and `b`, which must have the same shape.
    fn largest_difference(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(
            (a.height, a.width, a.channels),
            (b.height, b.width, b.channels)
        );
        let d = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs());
        d.fold(0f32, f32::max)
    }

    /// The reference's outputs for `model` and for its split form on a `w`×`h` image whose
    /// pixels `pixel(i)` makes.
    fn run_both(
        model: &FloatModel,
        (w, h): (usize, usize),
        pixel: impl Fn(usize) -> u8,
    ) -> [ReferenceOutput; 2] {
        let (net, _) = model.net.with_low_resolution_decoders();
        let split = FloatModel {
            config: model.config.clone(),
            net,
        };
        let image: Vec<u8> = (0..w * h * 3).map(pixel).collect();
        let view = ReferenceImage {
            width: w,
            height: h,
            channels: 3,
            pixels: &image,
        };
        [model, &split].map(|m| Reference::new(m).run(view).unwrap())
    }

    #[test]
    fn splits_each_decoder_conv_and_keeps_the_rest() {
        let model = mcu();
        let (net, lines) = model.net.with_low_resolution_decoders();
        assert_eq!(lines.len(), 3, "{lines:#?}");
        assert_eq!(net.ops.len(), model.net.ops.len());
        assert_eq!(net.convs.len(), model.net.convs.len() + 3);
        assert!(!net.ops.iter().any(|op| op.kind == FloatOpKind::Concat));
        let f = &net.ops[net.features];
        assert_eq!(f.name, "feature.f");
        let FloatOpKind::Conv {
            residual: Some(Src::Op(r)),
            relu: false,
            layer,
        } = f.kind
        else {
            panic!("{f:?}")
        };
        assert!(matches!(net.ops[r].kind, FloatOpKind::Upsample { .. }));
        // F's own part reads `full` (12 channels); the 32 up-sampled ones moved to the low conv.
        assert_eq!(net.convs[layer].in_channels, 12);
        // Renumbered in op order.
        let layers: Vec<usize> = net.conv_ops().map(|(i, _)| i).collect();
        for (n, &i) in layers.iter().enumerate() {
            assert!(matches!(net.ops[i].kind, FloatOpKind::Conv { layer, .. } if layer == n));
        }
        // Nothing to split a second time.
        let (again, more) = net.with_low_resolution_decoders();
        assert!(more.is_empty());
        assert_eq!(again, net);
    }

    #[test]
    fn splits_only_where_nothing_else_reads_the_concat_or_the_upsample() {
        let model = graph_model();
        let (_, lines) = model.net.with_low_resolution_decoders();
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert!(lines[0].starts_with("feature.mix: 1x1 over concat(feature.up, feature.full)"));
        let find = |name: &str| model.net.ops.iter().position(|o| o.name == name).unwrap();
        let (cat, up) = (find("feature.cat"), find("feature.up"));
        // A second reader of the concat, or of the upsample, keeps the graph as it is.
        for read in [cat, up] {
            let mut net = model.net.clone();
            let channels = net.ops[read].channels;
            let extra = FloatOp {
                name: "feature.extra".into(),
                net: SubNet::Feature,
                kind: FloatOpKind::Relu,
                inputs: vec![Src::Op(read)],
                channels,
            };
            net.ops.insert(net.features, extra);
            net.features += 1;
            // Ops after the insertion point moved by one.
            for op in &mut net.ops[net.features + 1..] {
                for s in op.inputs.iter_mut() {
                    if let Src::Op(j) = s {
                        if *j >= net.features - 1 {
                            *j += 1;
                        }
                    }
                }
            }
            net.head = net.head.map(|h| h + 1);
            let (same, lines) = net.with_low_resolution_decoders();
            assert!(lines.is_empty(), "{lines:?}");
            assert_eq!(same, net);
        }
    }

    #[test]
    fn the_split_graph_model_computes_the_same_descriptors() {
        let [a, b] = run_both(&graph_model(), (23, 17), |i| ((i * 131 + 7) % 253) as u8);
        let worst = largest_difference(&a.descriptors, &b.descriptors);
        assert!(worst < 1e-4, "largest difference {worst}");
    }

    #[test]
    fn the_split_network_computes_the_same_descriptors() {
        let [a, b] = run_both(&mcu(), (61, 45), |i| {
            ((i * 7919 + (i / 3) * 31) % 251) as u8
        });
        let attention =
            largest_difference(a.attention.as_ref().unwrap(), b.attention.as_ref().unwrap());
        assert!(attention < 1e-5, "largest attention difference {attention}");
        let worst = largest_difference(&a.descriptors, &b.descriptors);
        assert!(worst < 1e-4, "largest difference {worst}");
    }
}
