//! Op records → the op graph: [`graph`] checks an op table against the layer records it names
//! and builds the [`Graph`] every later stage walks; [`v1_records`] lowers format 1 — the
//! layout its header's block counts fix — to the op records of format 2 at the parse
//! boundary, so that both versions go through the one validator and the one graph builder.

use super::{Header, LayerKind, LayerRecord, OpCode, OpRecord, Variant};
use super::{MAX_BLOCKS, MAX_CHANNELS, NET_INPUT};
use crate::error::FormatError;
use crate::graph::{Graph, Input, Net, Op, OpKind, Requant, MAX_OPS, MAX_SLOTS};
use crate::numerics::multiplier_is_valid;

/// Ops of the largest version-1 graph: stem, 2 × 8 feature convs, ReLU, 2 × 8 attention
/// convs, head.
const MAX_V1_OPS: usize = 1 + 2 * MAX_BLOCKS as usize + 1 + 2 * MAX_BLOCKS as usize + 1;
const _: () = assert!(MAX_V1_OPS <= MAX_OPS);

/// The graph-level error of op `op`.
fn op_error(op: usize, field: &'static str, expected: i64, found: i64) -> FormatError {
    FormatError::InvalidOp {
        op: op as u16,
        field,
        expected,
        found,
    }
}

/// What layer record `index` of a format-1 table must be (FORMAT.md §2's order: the stem;
/// feature block b's conv1, conv2; attention block b's conv1, conv2; the head): a 3×3 conv C →
/// C (the stem from the input's channels) with ReLU but after each net's last block, the
/// second conv of a block residual, and the head a 1×1 conv C → K without ReLU. `None` past
/// the table.
pub(crate) fn v1_layer(header: &Header, index: usize) -> Option<V1Layer> {
    let (c, fb, ab) = (
        header.channels,
        header.feature_blocks,
        header.attention_blocks,
    );
    let conv = |relu, residual| V1Layer {
        kind: LayerKind::Conv3x3,
        in_channels: c,
        out_channels: c,
        relu,
        residual,
    };
    let Some(i) = index.checked_sub(1) else {
        let stem = conv(true, false);
        return Some(V1Layer {
            in_channels: header.input.channels() as u16,
            ..stem
        });
    };
    // Block conv 1 (even `i`) has ReLU; conv 2 is residual, with ReLU but in the last block.
    let block = |i: usize, blocks: u8| {
        let first = i.is_multiple_of(2);
        conv(first || i / 2 + 1 != usize::from(blocks), !first)
    };
    let (feature, attention) = (2 * usize::from(fb), 2 * usize::from(ab));
    if i < feature {
        return Some(block(i, fb));
    }
    if i < feature + attention {
        return Some(block(i - feature, ab));
    }
    (i == feature + attention && header.variant == Variant::Attention).then_some(V1Layer {
        kind: LayerKind::Conv1x1,
        out_channels: u16::from(header.scale_count),
        ..conv(false, false)
    })
}

/// The shape and flags [`v1_layer`] requires of a format-1 layer record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct V1Layer {
    pub(crate) kind: LayerKind,
    pub(crate) in_channels: u16,
    pub(crate) out_channels: u16,
    pub(crate) relu: bool,
    pub(crate) residual: bool,
}

/// The op records of a format-1 model whose layer records are `layers` (checked against
/// [`v1_layer`]): the stem; per feature block a conv and a residual conv reading the block's
/// input; for attention models ReLU(F_1) (NUMERICS.md §6), the attention blocks and the head.
/// Conv ops take their layer's output zero point, the ReLU its input's.
pub(super) fn v1_records(
    header: &Header,
    layers: &[LayerRecord],
) -> heapless::Vec<OpRecord, MAX_OPS> {
    let mut ops: heapless::Vec<OpRecord, MAX_OPS> = heapless::Vec::new();
    let push = |ops: &mut heapless::Vec<OpRecord, MAX_OPS>, rec: OpRecord| {
        // At most MAX_V1_OPS ≤ MAX_OPS records (the header bounds the block counts).
        let _ = ops.push(rec);
        (ops.len() - 1) as u16
    };
    let op = |code, attention, input_a, input_b, param, output_zero| OpRecord {
        code,
        attention,
        stride: 1,
        depthwise: false,
        relu: false,
        input_a,
        input_b,
        param,
        output_zero,
        multiplier: [0; 2],
        shift: [0; 2],
    };
    let mut layer = 0u16;
    let mut conv = |ops: &mut heapless::Vec<OpRecord, MAX_OPS>, attention, input, residual| {
        let zero = layers.get(usize::from(layer)).map_or(0, |l| l.output_zero);
        layer += 1;
        push(
            ops,
            op(OpCode::Conv, attention, input, residual, layer - 1, zero),
        )
    };
    let mut x = conv(&mut ops, false, NET_INPUT, NET_INPUT);
    for _ in 0..header.feature_blocks {
        let c1 = conv(&mut ops, false, x, NET_INPUT);
        x = conv(&mut ops, false, c1, x);
    }
    if header.variant == Variant::Attention {
        let f_zero = ops.last().map_or(0, |f| f.output_zero);
        x = push(
            &mut ops,
            op(OpCode::Relu, true, NET_INPUT, NET_INPUT, NET_INPUT, f_zero),
        );
        for _ in 0..header.attention_blocks {
            let c1 = conv(&mut ops, true, x, NET_INPUT);
            x = conv(&mut ops, true, c1, x);
        }
        conv(&mut ops, true, x, NET_INPUT);
    }
    ops
}

/// The graph of an op table, checked against the layer records it names (FORMAT.md §2.1
/// "The parser checks"): references, channels, zero points along every edge, residual and
/// operand maps, requantization pairs, and the head's shape.
///
/// # Errors
/// The first violated rule, as [`FormatError::InvalidOp`] (or `InvalidLayer`,
/// `InvalidMultiplier`).
pub(super) fn graph(
    header: &Header,
    records: impl Iterator<Item = OpRecord>,
    layers: &[LayerRecord],
) -> Result<Graph, FormatError> {
    let mut ops: heapless::Vec<Op, MAX_OPS> = heapless::Vec::new();
    // Which map an op's output lives on: a stride-2 conv opens a new one, an upsample
    // returns to its target's, everything else stays on its input's.
    let mut map_of = [0usize; MAX_OPS];
    let mut maps = 1; // map 0: the feature net's level; the attention net starts on F's
    let mut features = None;
    let mut layers_used = 0usize;
    for (i, rec) in records.enumerate() {
        let net = if rec.attention {
            Net::Attention
        } else {
            Net::Feature
        };
        if i >= MAX_OPS {
            return Err(op_error(i, "op count", MAX_OPS as i64, i as i64 + 1));
        }
        if net == Net::Attention && features.is_none() {
            features = Some(i.checked_sub(1).ok_or(op_error(i, "net", 0, 1))?);
        }
        if net == Net::Feature && features.is_some() {
            return Err(op_error(i, "net", 1, 0));
        }
        // An op of the same net, earlier; the attention net's input is F.
        let resolve = |r: u16, what: &'static str| -> Result<usize, FormatError> {
            let j = usize::from(r);
            if j >= i || ops[j].net != net {
                return Err(op_error(i, what, i as i64 - 1, r.into()));
            }
            Ok(j)
        };
        let input = match (rec.input_a, net) {
            (NET_INPUT, Net::Feature) => Input::Level,
            (NET_INPUT, Net::Attention) => Input::Op(features.unwrap_or(0)),
            (r, _) => Input::Op(resolve(r, "input a")?),
        };
        let (in_channels, in_zero, in_map) = match input {
            Input::Level => (header.input.channels(), 0i8, 0usize),
            Input::Op(j) => (ops[j].channels, ops[j].zero, map_of[j]),
        };
        let second = match rec.input_b {
            NET_INPUT => None,
            r => Some(resolve(r, "input b")?),
        };
        let no_param = |op: &OpRecord| {
            if op.param != NET_INPUT {
                return Err(op_error(i, "param", NET_INPUT.into(), op.param.into()));
            }
            Ok(())
        };
        let same_map = |j: usize, field| {
            if map_of[j] != in_map {
                return Err(op_error(i, field, in_map as i64, map_of[j] as i64));
            }
            Ok(())
        };
        let requant = |k: usize| -> Result<Requant, FormatError> {
            let (m, n) = (rec.multiplier[k], rec.shift[k]);
            if !multiplier_is_valid(m, n) {
                return Err(FormatError::InvalidMultiplier {
                    layer: None,
                    channel: k as u16,
                    multiplier: m,
                    shift: n,
                });
            }
            Ok(Requant {
                multiplier: m,
                shift: n,
            })
        };
        let (kind, channels, zero, map) = match rec.code {
            OpCode::Conv => {
                let l = usize::from(rec.param);
                if l != layers_used {
                    return Err(op_error(i, "layer", layers_used as i64, l as i64));
                }
                layers_used += 1;
                let lr =
                    layers
                        .get(l)
                        .ok_or(op_error(i, "layer", layers.len() as i64 - 1, l as i64))?;
                let depthwise = lr.kind == LayerKind::Depthwise3x3;
                if depthwise != rec.depthwise {
                    return Err(op_error(
                        i,
                        "flags.depthwise",
                        depthwise.into(),
                        rec.depthwise.into(),
                    ));
                }
                let lerr = |field, expected: i64, found: i64| FormatError::InvalidLayer {
                    layer: l as u16,
                    field,
                    expected,
                    found,
                };
                if usize::from(lr.in_channels) != in_channels {
                    return Err(lerr(
                        "input channels",
                        in_channels as i64,
                        lr.in_channels.into(),
                    ));
                }
                if depthwise && lr.out_channels != lr.in_channels {
                    return Err(lerr(
                        "output channels",
                        lr.in_channels.into(),
                        lr.out_channels.into(),
                    ));
                }
                if lr.input_zero != in_zero {
                    return Err(lerr(
                        "input zero point",
                        in_zero.into(),
                        lr.input_zero.into(),
                    ));
                }
                if lr.residual != second.is_some() {
                    return Err(lerr(
                        "flags.residual",
                        second.is_some().into(),
                        lr.residual.into(),
                    ));
                }
                if rec.output_zero != lr.output_zero {
                    return Err(op_error(
                        i,
                        "output zero point",
                        lr.output_zero.into(),
                        rec.output_zero.into(),
                    ));
                }
                let map = if rec.stride == 2 {
                    maps += 1;
                    maps - 1
                } else {
                    in_map
                };
                if let Some(r) = second {
                    if map_of[r] != map || ops[r].channels != usize::from(lr.out_channels) {
                        return Err(op_error(i, "input b", map as i64, map_of[r] as i64));
                    }
                    if lr.residual_zero != ops[r].zero {
                        return Err(lerr(
                            "residual zero point",
                            ops[r].zero.into(),
                            lr.residual_zero.into(),
                        ));
                    }
                }
                let kind = OpKind::Conv {
                    layer: l,
                    kernel: lr.kind.kernel(),
                    stride: usize::from(rec.stride),
                    depthwise,
                    residual: second,
                    relu: lr.relu,
                };
                (kind, usize::from(lr.out_channels), lr.output_zero, map)
            }
            OpCode::Relu | OpCode::Upsample => {
                if second.is_some() {
                    return Err(op_error(i, "input b", NET_INPUT.into(), rec.input_b.into()));
                }
                if rec.output_zero != in_zero {
                    return Err(op_error(
                        i,
                        "output zero point",
                        in_zero.into(),
                        rec.output_zero.into(),
                    ));
                }
                if rec.code == OpCode::Relu {
                    no_param(&rec)?;
                    (OpKind::Relu, in_channels, in_zero, in_map)
                } else {
                    let to = resolve(rec.param, "param")?;
                    (OpKind::Upsample { to }, in_channels, in_zero, map_of[to])
                }
            }
            OpCode::Concat | OpCode::Add => {
                no_param(&rec)?;
                let b = second.ok_or(op_error(i, "input b", i as i64 - 1, NET_INPUT.into()))?;
                same_map(b, "input b")?;
                let requant = [requant(0)?, requant(1)?];
                if rec.code == OpCode::Concat {
                    let kind = OpKind::Concat { second: b, requant };
                    (kind, in_channels + ops[b].channels, rec.output_zero, in_map)
                } else {
                    if ops[b].channels != in_channels {
                        return Err(op_error(
                            i,
                            "input b",
                            in_channels as i64,
                            ops[b].channels as i64,
                        ));
                    }
                    let kind = OpKind::Add {
                        second: b,
                        requant,
                        relu: rec.relu,
                    };
                    (kind, in_channels, rec.output_zero, in_map)
                }
            }
        };
        if channels == 0 || channels > usize::from(MAX_CHANNELS) {
            return Err(op_error(i, "channels", 1, channels as i64));
        }
        map_of[i] = map;
        let _ = ops.push(Op {
            kind,
            net,
            input,
            channels,
            zero,
            slot: 0,
        });
    }
    let n = ops.len();
    if layers_used != layers.len() {
        return Err(op_error(
            n,
            "layer count",
            layers.len() as i64,
            layers_used as i64,
        ));
    }
    let attention = header.variant == Variant::Attention;
    let features = match features {
        Some(f) => f,
        None if !attention && n > 0 => n - 1,
        None => return Err(op_error(n, "net", 1, 0)),
    };
    if !attention && features + 1 != n {
        return Err(op_error(features + 1, "net", 0, 1));
    }
    if ops[features].channels != usize::from(header.channels) {
        return Err(op_error(
            features,
            "channels",
            header.channels.into(),
            ops[features].channels as i64,
        ));
    }
    let head = if attention {
        // The head: a conv with K outputs and no ReLU, on F_1's map or one strided from it.
        let h = n - 1;
        let ok = matches!(
            ops[h].kind,
            OpKind::Conv {
                relu: false,
                depthwise: false,
                ..
            }
        ) && ops[h].channels == usize::from(header.scale_count)
            && ops[h].net == Net::Attention;
        if !ok {
            return Err(op_error(
                h,
                "head",
                header.scale_count.into(),
                ops[h].channels as i64,
            ));
        }
        Some(h)
    } else {
        None
    };
    Graph::new(ops, features, head).ok_or(op_error(
        n,
        "buffers",
        MAX_SLOTS as i64,
        MAX_SLOTS as i64 + 1,
    ))
}
