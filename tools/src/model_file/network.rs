//! [`Network`], the one description of the float network, and its loading from the
//! tensors with BN folded (NUMERICS.md §4, §11).

use super::*;
use safetensors::{Dtype, SafeTensors};

/// A convolution with BN folded in (NUMERICS.md §4, §11): `y[o] = bias[o] + Σ w·x`.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv {
    /// Kernel side: 3 (zero padding 1) or 1.
    pub kernel: usize,
    /// 1 or 2: output size `ceil(n/stride)`, output pixel `o` reads `stride·o − pad + t`.
    pub stride: usize,
    /// One filter per channel: output channel `c` reads input channel `c` only.
    pub depthwise: bool,
    /// Input channels.
    pub in_channels: usize,
    /// Output channels (= input channels when depthwise).
    pub out_channels: usize,
    /// Weights, `[out][ky][kx][in]` (depthwise: `[out][ky][kx]`), the order of the quantized
    /// blob (FORMAT.md §2, §2.1).
    pub weights: Vec<f32>,
    /// Bias per output channel.
    pub bias: Vec<f32>,
}

impl Conv {
    /// Weights per output channel: `k·k·in` (depthwise `k·k`).
    pub fn taps_per_channel(&self) -> usize {
        let per = if self.depthwise { 1 } else { self.in_channels };
        self.kernel * self.kernel * per
    }

    /// Weights of output channel `o`, `[ky][kx][in]` (depthwise `[ky][kx]`).
    pub fn channel_weights(&self, o: usize) -> &[f32] {
        let n = self.taps_per_channel();
        &self.weights[o * n..(o + 1) * n]
    }
}

/// Which net an op belongs to: the feature net runs on every pyramid level, the attention net
/// once, on F_1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubNet {
    /// The feature net (NUMERICS.md §4, §11); its input is the pyramid level.
    Feature,
    /// The attention net's own part (NUMERICS.md §6, §11); its input is F_1.
    Attention,
}

/// Where an op reads a tensor from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Src {
    /// The net's input: the pyramid level (feature net) or F_1 (attention net).
    Input,
    /// Op `.0` of [`Network::ops`] (an earlier op of the same net).
    Op(usize),
}

/// What an op computes (NUMERICS.md §11).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FloatOpKind {
    /// Conv `layer` of [`Network::convs`] (its index in the blob's layer table).
    Conv {
        /// Index into [`Network::convs`].
        layer: usize,
        /// Added after BN, before the ReLU.
        residual: Option<Src>,
        /// ReLU at the end.
        relu: bool,
    },
    /// `max(x, 0)`; the int8 output keeps the input's `(s, z)`.
    Relu,
    /// Bilinear resampling (§3) to the size of `to`; keeps the input's `(s, z)`.
    Upsample {
        /// The tensor whose map size the output takes.
        to: Src,
    },
    /// Channel concatenation of the inputs, in order.
    Concat,
    /// Sum of two inputs.
    Add {
        /// ReLU after the sum.
        relu: bool,
    },
}

/// One node of the network.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FloatOp {
    /// `feature.L` / `attention.L` (version 2: the layer name; version 1: `stem`,
    /// `feature.{i}.conv{1,2}`, `attention.relu`, `attention.{j}.conv{1,2}`, `attention.head`).
    pub name: String,
    /// Its net.
    pub net: SubNet,
    /// What it computes.
    pub kind: FloatOpKind,
    /// Its inputs: one, or two for add, one or more for concat.
    pub inputs: Vec<Src>,
    /// Output channels.
    pub channels: usize,
}

impl FloatOp {
    /// Whether the int8 output has its own calibrated `(s, z)` (conv, concat, add), rather than
    /// its input's (relu, upsample; NUMERICS.md §11).
    pub fn is_calibrated(&self) -> bool {
        matches!(
            self.kind,
            FloatOpKind::Conv { .. } | FloatOpKind::Concat | FloatOpKind::Add { .. }
        )
    }

    /// Whether the int8 output is clamped at its zero point (NUMERICS.md §8).
    pub fn relu_output(&self) -> bool {
        matches!(
            self.kind,
            FloatOpKind::Conv { relu: true, .. }
                | FloatOpKind::Add { relu: true }
                | FloatOpKind::Relu
        )
    }

    /// Every tensor the op reads: inputs, residual, upsample target.
    pub fn references(&self) -> Vec<Src> {
        let mut r = self.inputs.clone();
        match self.kind {
            FloatOpKind::Conv {
                residual: Some(s), ..
            } => r.push(s),
            FloatOpKind::Upsample { to } => r.push(to),
            _ => {}
        }
        r
    }
}

/// The network as one list of ops: the feature ops, then the attention ops, each referring only
/// to earlier ops of its own net (or the net's input). Convs are numbered in op order.
#[derive(Debug, Clone, PartialEq)]
pub struct Network {
    /// Ops in topological order.
    pub ops: Vec<FloatOp>,
    /// The BN-folded convs, in op order (the blob's layer table).
    pub convs: Vec<Conv>,
    /// The op whose output is F (the feature net's last op).
    pub features: usize,
    /// The attention head (the attention net's last op, a conv with K outputs), if any.
    pub head: Option<usize>,
}

impl Network {
    /// The conv ops, in layer-table order: `(op index, conv)`.
    pub fn conv_ops(&self) -> impl Iterator<Item = (usize, &Conv)> + '_ {
        self.ops
            .iter()
            .enumerate()
            .filter_map(|(i, op)| match op.kind {
                FloatOpKind::Conv { layer, .. } => Some((i, &self.convs[layer])),
                _ => None,
            })
    }

    /// Channels of a source as op `op` of net `net` sees it (`input_channels`: the net's input).
    pub fn src_channels(&self, src: Src, input_channels: usize) -> usize {
        match src {
            Src::Input => input_channels,
            Src::Op(j) => self.ops[j].channels,
        }
    }

    /// The version-1 layout (FORMAT.md §2's layer order, NUMERICS.md §4, §6): stem; feature
    /// block i conv1 (ReLU), conv2 (+ block input, ReLU but in the last block); with attention,
    /// ReLU(F_1), the attention blocks the same way, and the 1×1 head with bias. `convs` are in
    /// that order.
    pub fn from_blocks(
        feature_blocks: usize,
        attention_blocks: usize,
        head: bool,
        channels: usize,
        scales: usize,
        convs: Vec<Conv>,
    ) -> Self {
        let mut ops = Vec::new();
        let mut layer = 0;
        let mut conv = |ops: &mut Vec<FloatOp>, name: String, net, input, residual, relu, c| {
            ops.push(FloatOp {
                name,
                net,
                kind: FloatOpKind::Conv {
                    layer,
                    residual,
                    relu,
                },
                inputs: vec![input],
                channels: c,
            });
            layer += 1;
            Src::Op(ops.len() - 1)
        };
        let c = channels;
        let mut x = conv(
            &mut ops,
            "stem".into(),
            SubNet::Feature,
            Src::Input,
            None,
            true,
            c,
        );
        for i in 0..feature_blocks {
            let last = i + 1 == feature_blocks;
            let y = conv(
                &mut ops,
                format!("feature.{i}.conv1"),
                SubNet::Feature,
                x,
                None,
                true,
                c,
            );
            let n = format!("feature.{i}.conv2");
            x = conv(&mut ops, n, SubNet::Feature, y, Some(x), !last, c);
        }
        let features = ops.len() - 1;
        let mut head_op = None;
        if head {
            ops.push(FloatOp {
                name: "attention.relu".into(),
                net: SubNet::Attention,
                kind: FloatOpKind::Relu,
                inputs: vec![Src::Input],
                channels: c,
            });
            let mut x = Src::Op(ops.len() - 1);
            for j in 0..attention_blocks {
                let last = j + 1 == attention_blocks;
                let n1 = format!("attention.{j}.conv1");
                let y = conv(&mut ops, n1, SubNet::Attention, x, None, true, c);
                let n2 = format!("attention.{j}.conv2");
                x = conv(&mut ops, n2, SubNet::Attention, y, Some(x), !last, c);
            }
            conv(
                &mut ops,
                "attention.head".into(),
                SubNet::Attention,
                x,
                None,
                false,
                scales,
            );
            head_op = Some(ops.len() - 1);
        }
        Network {
            ops,
            convs,
            features,
            head: head_op,
        }
    }
}

/// What happens after a layer's conv (FORMAT.md §2 layer flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerFlags {
    /// ReLU after the conv (and after the residual sum).
    pub relu: bool,
    /// A residual is added before the ReLU.
    pub residual: bool,
    /// Part of the attention net's own part (computed at factor 1 only).
    pub attention: bool,
}

/// The version-1 network with its tensors (FORMAT.md §1).
pub(super) fn block_network(config: &ModelConfig, st: &SafeTensors) -> Result<Network, ModelError> {
    let c = config.channels;
    let eps = config.bn_eps;
    let cbn = |conv: &str, bn: &str, c_in| {
        let spec = ConvSpec {
            k: 3,
            stride: 1,
            c_in,
            out: c,
            depthwise: false,
            bias: false,
        };
        load_conv(st, conv, Some(bn), &spec, eps)
    };
    let mut convs = vec![cbn("stem.conv", "stem.bn", config.input_channels)?];
    for (net, n) in [
        ("feature", config.feature_blocks),
        ("attention", config.attention_blocks),
    ] {
        for i in 0..n {
            for j in 1..=2 {
                let p = format!("{net}.blocks.{i}");
                convs.push(cbn(&format!("{p}.conv{j}"), &format!("{p}.bn{j}"), c)?);
            }
        }
    }
    let head = config.variant.has_attention();
    if head {
        let k = config.scales.len();
        let spec = ConvSpec {
            k: 1,
            stride: 1,
            c_in: c,
            out: k,
            depthwise: false,
            bias: true,
        };
        convs.push(load_conv(st, "attention.head", None, &spec, eps)?);
    }
    Ok(Network::from_blocks(
        config.feature_blocks,
        config.attention_blocks,
        head,
        c,
        config.scales.len(),
        convs,
    ))
}

/// The version-2 network (FORMAT.md §1.1): each list in an order where every reference —
/// upsample targets included, which the JSON may name before they are defined — is earlier
/// (the JSON order wherever it already is), feature ops first.
pub(super) fn graph_network(config: &ModelConfig, st: &SafeTensors) -> Result<Network, ModelError> {
    let mut ops: Vec<FloatOp> = Vec::new();
    let mut convs = Vec::new();
    let mut features = 0;
    let mut head = None;
    let lists = [
        (
            SubNet::Feature,
            "feature",
            &config.feature,
            config.input_channels,
        ),
        (
            SubNet::Attention,
            "attention",
            &config.attention,
            config.channels,
        ),
    ];
    for (net, list, layers, c_input) in lists {
        if layers.is_empty() {
            continue;
        }
        let channels = list_channels(layers, list, c_input)?;
        let order = reference_order(layers, list)?;
        let base = ops.len();
        let mut index: Vec<usize> = vec![usize::MAX; layers.len()];
        for (pos, &i) in order.iter().enumerate() {
            index[i] = base + pos;
        }
        let src = |n: &str| -> Src {
            if n == "input" {
                Src::Input
            } else {
                // list_channels and reference_order checked that every name exists.
                let i = layers.iter().position(|l| l.name == n).unwrap_or(0);
                Src::Op(index[i])
            }
        };
        for &i in &order {
            let l = &layers[i];
            let inputs: Vec<Src> = l.inputs.iter().map(|n| src(n)).collect();
            let kind = match &l.op {
                LayerOp::Conv {
                    k,
                    stride,
                    out,
                    depthwise,
                    relu,
                    residual,
                    bias,
                } => {
                    let c_in = match inputs[0] {
                        Src::Input => c_input,
                        Src::Op(j) => ops[j].channels,
                    };
                    let spec = ConvSpec {
                        k: *k,
                        stride: *stride,
                        c_in,
                        out: *out,
                        depthwise: *depthwise,
                        bias: *bias,
                    };
                    let prefix = format!("{list}.{}", l.name);
                    let bn = format!("{prefix}.bn");
                    let conv = format!("{prefix}.conv");
                    let bn = (!bias).then_some(bn.as_str());
                    convs.push(load_conv(st, &conv, bn, &spec, config.bn_eps)?);
                    FloatOpKind::Conv {
                        layer: convs.len() - 1,
                        residual: residual.as_deref().map(src),
                        relu: *relu,
                    }
                }
                LayerOp::Upsample { to } => FloatOpKind::Upsample { to: src(to) },
                LayerOp::Concat => FloatOpKind::Concat,
                LayerOp::Add { relu } => FloatOpKind::Add { relu: *relu },
                LayerOp::Relu => FloatOpKind::Relu,
            };
            ops.push(FloatOp {
                name: format!("{list}.{}", l.name),
                net,
                kind,
                inputs,
                channels: channels[i],
            });
        }
        let last = index[layers.len() - 1];
        match net {
            SubNet::Feature => features = last,
            SubNet::Attention => head = Some(last),
        }
    }
    Ok(Network {
        ops,
        convs,
        features,
        head,
    })
}

/// A stable topological order of a layer list with upsample targets as dependencies: the
/// earliest layer (JSON order) whose references are all placed comes next.
pub(super) fn reference_order(layers: &[LayerSpec], list: &str) -> Result<Vec<usize>, ModelError> {
    let pos = |n: &str| layers.iter().position(|l| l.name == n);
    let deps: Vec<Vec<usize>> = layers
        .iter()
        .map(|l| {
            let mut d: Vec<&str> = l.inputs.iter().map(String::as_str).collect();
            match &l.op {
                LayerOp::Conv {
                    residual: Some(r), ..
                } => d.push(r),
                LayerOp::Upsample { to } => d.push(to),
                _ => {}
            }
            d.into_iter().filter_map(pos).collect()
        })
        .collect();
    let mut placed = vec![false; layers.len()];
    let mut order = Vec::with_capacity(layers.len());
    while order.len() < layers.len() {
        let next = (0..layers.len()).find(|&i| !placed[i] && deps[i].iter().all(|&d| placed[d]));
        let Some(i) = next else {
            let stuck = (0..layers.len()).find(|&i| !placed[i]).unwrap_or(0);
            return Err(ModelError::Config(format!(
                "{list}.{}: its size depends on itself (upsample `to` cycle)",
                layers[stuck].name
            )));
        };
        placed[i] = true;
        order.push(i);
    }
    // The feature list's last layer is F, the attention list's the head: they must stay last.
    if order.last() != Some(&(layers.len() - 1)) {
        let last = &layers[layers.len() - 1].name;
        return Err(ModelError::Config(format!(
            "{list}.{last}: the last layer must not be an upsample target of an earlier layer"
        )));
    }
    Ok(order)
}

/// Shape of a conv to load.
pub(super) struct ConvSpec {
    k: usize,
    stride: usize,
    c_in: usize,
    out: usize,
    depthwise: bool,
    bias: bool,
}

/// Loads a conv and, without `bias`, its BN `bn`, folded in f64 (NUMERICS.md §4):
/// `w' = w·γ/sqrt(σ²+ε)`, `b' = β − μ·γ/sqrt(σ²+ε)`, each rounded once to f32; with `bias`
/// (no BN) weights and bias are taken as they are. Weights go from PyTorch's
/// `[out][in/groups][ky][kx]` to the blob's `[out][ky][kx][in/groups]`.
pub(super) fn load_conv(
    st: &SafeTensors,
    conv: &str,
    bn: Option<&str>,
    s: &ConvSpec,
    eps: f64,
) -> Result<Conv, ModelError> {
    let per = if s.depthwise { 1 } else { s.c_in };
    let kk = s.k * s.k;
    let w = read_f32(st, &format!("{conv}.weight"), &[s.out, per, s.k, s.k])?;
    let (scale, bias): (Vec<f64>, Vec<f32>) = match bn {
        Some(bn) => {
            let gamma = read_f32(st, &format!("{bn}.weight"), &[s.out])?;
            let beta = read_f32(st, &format!("{bn}.bias"), &[s.out])?;
            let mean = read_f32(st, &format!("{bn}.running_mean"), &[s.out])?;
            let var_name = format!("{bn}.running_var");
            let var = read_f32(st, &var_name, &[s.out])?;
            if let Some(v) = var.iter().find(|v| **v < 0.0) {
                return Err(ModelError::Tensor {
                    name: var_name,
                    problem: format!("holds a negative variance {v}"),
                });
            }
            (0..s.out)
                .map(|o| {
                    let k = f64::from(gamma[o]) / (f64::from(var[o]) + eps).sqrt();
                    (k, (f64::from(beta[o]) - f64::from(mean[o]) * k) as f32)
                })
                .unzip()
        }
        None => {
            let b = if s.bias {
                read_f32(st, &format!("{conv}.bias"), &[s.out])?
            } else {
                vec![0.0; s.out]
            };
            (vec![1.0; s.out], b)
        }
    };
    let mut weights = vec![0f32; s.out * kk * per];
    for o in 0..s.out {
        for i in 0..per {
            for t in 0..kk {
                let src = (o * per + i) * kk + t;
                weights[(o * kk + t) * per + i] = (f64::from(w[src]) * scale[o]) as f32;
            }
        }
    }
    Ok(Conv {
        kernel: s.k,
        stride: s.stride,
        depthwise: s.depthwise,
        in_channels: s.c_in,
        out_channels: s.out,
        weights,
        bias,
    })
}

/// Reads tensor `name` as f32, checking dtype, shape and finiteness.
pub(super) fn read_f32(
    st: &SafeTensors,
    name: &str,
    shape: &[usize],
) -> Result<Vec<f32>, ModelError> {
    let err = |problem: String| ModelError::Tensor {
        name: name.to_string(),
        problem,
    };
    let view = st
        .tensor(name)
        .map_err(|_| err("is missing from the weights file".into()))?;
    if view.dtype() != Dtype::F32 {
        return Err(err(format!("has dtype {:?}, expected F32", view.dtype())));
    }
    if view.shape() != shape {
        return Err(err(format!(
            "has shape {:?}, expected {:?}",
            view.shape(),
            shape
        )));
    }
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(v) = values.iter().find(|v| !v.is_finite()) {
        return Err(err(format!("holds a non-finite value {v}")));
    }
    Ok(values)
}
