//! The network as data: one list of ops, in topological order, that the parser validates, the
//! planner walks backwards (regions, halos, scratch, MACs) and [`crate::extract()`] walks
//! forwards.
//!
//! An op reads one main input — the net's input or an earlier op — and, for a residual conv, a
//! concat or an add, a second op. The feature net's input is the pyramid level (NUMERICS.md §2);
//! the attention net (§6) starts from the feature output F_1 and runs at the factor-1 level
//! only; its last op is the head, whose K logits go to the softmax over scales. Ops live on
//! maps: a stride-2 conv makes a new map of half the size (rounded up), an upsample returns to
//! the map of the op it names, every other op stays on its input's map.
//!
//! Format version 2 stores the op list ([`Graph::from_records`]); a version-1 header fixes the
//! layout by its block counts (stem, two convs per residual block, no ReLU after each net's last
//! block, ReLU(F_1), head), and [`Graph::from_header`] is the one place that layout is spelt
//! out. Each op also gets a buffer slot: ops whose lives do not overlap share one, and a residual
//! conv or a ReLU writes in place over the tensor it consumes last, so a chain of residual
//! blocks needs two activation buffers whatever its depth.

use crate::error::FormatError;
use crate::format::{
    Header, LayerKind, LayerRecord, OpCode, OpRecord, Variant, MAX_BLOCKS, NET_INPUT,
};
use crate::numerics::multiplier_is_valid;

/// Largest number of ops.
pub const MAX_OPS: usize = 64;
/// Largest number of activation buffers a graph may need at once.
pub const MAX_SLOTS: usize = 8;

/// Ops of the largest version-1 graph: stem, 2 × 8 feature convs, ReLU, 2 × 8 attention
/// convs, head.
const MAX_V1_OPS: usize = 1 + 2 * MAX_BLOCKS as usize + 1 + 2 * MAX_BLOCKS as usize + 1;
const _: () = assert!(MAX_V1_OPS <= MAX_OPS);

/// Which net an op belongs to: the feature net runs on every pyramid level, the attention net
/// on the factor-1 level only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Net {
    /// The shared feature net (NUMERICS.md §4, §11).
    Feature,
    /// The attention net's own part (NUMERICS.md §6, §11).
    Attention,
}

/// Where an op's main input comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    /// The pyramid level (§1 values, zero point 0).
    Level,
    /// The output of op `.0` (an earlier index).
    Op(usize),
}

/// A per-tensor requantization `rq(x − z, M, n)` (NUMERICS.md §8).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Requant {
    /// Multiplier `M`.
    pub multiplier: i32,
    /// Shift `n`.
    pub shift: u8,
}

/// What an op computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpKind {
    /// A convolution of layer-table entry `layer` (NUMERICS.md §8, §11): kernel, depthwise or
    /// not, ReLU and the residual's requantization come from the layer record.
    Conv {
        /// Index into the blob's layer table.
        layer: usize,
        /// Spatial kernel k (1 or 3).
        kernel: usize,
        /// 1 or 2.
        stride: usize,
        /// Depthwise (one input channel per output channel).
        depthwise: bool,
        /// The op whose output is added (the block input).
        residual: Option<usize>,
        /// Whether the output is clamped at its zero point.
        relu: bool,
    },
    /// `max(x, z)` with the input's `(s, z)` (the attention net's ReLU(F_1), NUMERICS.md §6).
    Relu,
    /// Bilinear resampling to the map of op `to`, keeping the input's `(s, z)` (§11).
    Upsample {
        /// The op whose map size the output has.
        to: usize,
    },
    /// The main input's channels, then `second`'s, each requantized to the output (§11).
    Concat {
        /// The second input.
        second: usize,
        /// Requantization of the main input and of `second`.
        requant: [Requant; 2],
    },
    /// Main input plus `second`, each requantized to the output (§11).
    Add {
        /// The second input.
        second: usize,
        /// Requantization of the main input and of `second`.
        requant: [Requant; 2],
        /// Whether the sum is clamped at its zero point.
        relu: bool,
    },
}

/// One node of the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Op {
    /// What it computes.
    pub kind: OpKind,
    /// Which net it belongs to.
    pub net: Net,
    /// Its main input.
    pub input: Input,
    /// Output channels.
    pub channels: usize,
    /// Output zero point.
    pub zero: i8,
    /// Activation buffer its output lives in.
    pub slot: usize,
}

impl Op {
    /// How far an output pixel's taps reach into the main input on each side: `(k − 1)/2`.
    pub fn reach(&self) -> usize {
        match self.kind {
            OpKind::Conv { kernel, .. } => kernel / 2,
            _ => 0,
        }
    }

    /// The layer-table entry whose weights the op uses.
    pub fn layer(&self) -> Option<usize> {
        match self.kind {
            OpKind::Conv { layer, .. } => Some(layer),
            _ => None,
        }
    }

    /// The op's second input: a conv's residual, a concat's or an add's second operand.
    pub fn second(&self) -> Option<usize> {
        match self.kind {
            OpKind::Conv { residual, .. } => residual,
            OpKind::Concat { second, .. } | OpKind::Add { second, .. } => Some(second),
            _ => None,
        }
    }

    /// Whether the op overwrites, in its own slot, a tensor it consumes.
    pub fn in_place(&self) -> bool {
        matches!(
            self.kind,
            OpKind::Relu
                | OpKind::Conv {
                    residual: Some(_),
                    ..
                }
        )
    }
}

/// The op list of a model, with its buffer slots.
#[derive(Debug, Clone)]
pub struct Graph {
    ops: heapless::Vec<Op, MAX_OPS>,
    features: usize,
    head: Option<usize>,
    slots: usize,
    /// Whether op `i` is a projection the streamed schedule runs ahead ([`Graph::runs_ahead`]);
    /// bytes, not bits of a `u64`: the schedule asks per op and wave, and a 64-bit shift is
    /// several instructions on Cortex-M.
    ahead: [bool; MAX_OPS],
    /// For an op that reads the level and that the streamed schedule computes only when its
    /// consumer is about to read its rows ([`Graph::on_demand`]), that consumer; `u8::MAX` for
    /// the others.
    on_demand: [u8; MAX_OPS],
}

/// The graph-level error of op `op`.
fn op_error(op: usize, field: &'static str, expected: i64, found: i64) -> FormatError {
    FormatError::InvalidOp {
        op: op as u16,
        field,
        expected,
        found,
    }
}

impl Graph {
    /// The graph a format-1 header describes (FORMAT.md §2's layer order: stem; feature block i
    /// conv1, conv2; attention block j conv1, conv2; head). Zero points are left 0 for
    /// [`Graph::set_zero`]. The header must have passed [`Header::decode`], which bounds the
    /// block counts; `None` only if it did not.
    pub fn from_header(header: &Header) -> Option<Self> {
        let mut ops: heapless::Vec<Op, MAX_OPS> = heapless::Vec::new();
        let c = usize::from(header.channels);
        let mut layer = 0;
        let push = |ops: &mut heapless::Vec<Op, MAX_OPS>, kind, net, input| {
            ops.push(Op {
                kind,
                net,
                input,
                channels: c,
                zero: 0,
                slot: 0,
            })
            .ok()
            .map(|_| ops.len() - 1)
        };
        let conv = |layer: &mut usize, kernel, residual, relu| {
            *layer += 1;
            OpKind::Conv {
                layer: *layer - 1,
                kernel,
                stride: 1,
                depthwise: false,
                residual,
                relu,
            }
        };
        // NUMERICS.md §4, §6: every conv but a net's last is followed by ReLU.
        let stem = conv(&mut layer, 3, None, true);
        let stem = push(&mut ops, stem, Net::Feature, Input::Level)?;
        let mut x = stem;
        for b in 0..header.feature_blocks {
            let last = b + 1 == header.feature_blocks;
            let c1 = conv(&mut layer, 3, None, true);
            let c1 = push(&mut ops, c1, Net::Feature, Input::Op(x))?;
            let c2 = conv(&mut layer, 3, Some(x), !last);
            x = push(&mut ops, c2, Net::Feature, Input::Op(c1))?;
        }
        let features = x;
        let mut head = None;
        if header.variant == Variant::Attention {
            x = push(&mut ops, OpKind::Relu, Net::Attention, Input::Op(features))?;
            for b in 0..header.attention_blocks {
                let last = b + 1 == header.attention_blocks;
                let c1 = conv(&mut layer, 3, None, true);
                let c1 = push(&mut ops, c1, Net::Attention, Input::Op(x))?;
                let c2 = conv(&mut layer, 3, Some(x), !last);
                x = push(&mut ops, c2, Net::Attention, Input::Op(c1))?;
            }
            let h = conv(&mut layer, 1, None, false);
            let h = push(&mut ops, h, Net::Attention, Input::Op(x))?;
            ops[h].channels = usize::from(header.scale_count);
            head = Some(h);
        }
        let mut graph = Graph {
            ops,
            features,
            head,
            slots: 0,
            ahead: [false; MAX_OPS],
            on_demand: [u8::MAX; MAX_OPS],
        };
        graph.assign_slots()?;
        graph.mark_streaming();
        Some(graph)
    }

    /// The graph of a format-2 op table, checked against the layer records it names
    /// (FORMAT.md §2.1 "The parser checks"): references, channels, zero points along every
    /// edge, residual and operand maps, requantization pairs, and the head's shape.
    ///
    /// # Errors
    /// The first violated rule, as [`FormatError::InvalidOp`] (or `InvalidMultiplier`).
    pub fn from_records(
        header: &Header,
        records: impl Iterator<Item = OpRecord>,
        layers: &[LayerRecord],
    ) -> Result<Self, FormatError> {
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
                    let lr = layers.get(l).ok_or(op_error(
                        i,
                        "layer",
                        layers.len() as i64 - 1,
                        l as i64,
                    ))?;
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
            if channels == 0 || channels > usize::from(crate::format::MAX_CHANNELS) {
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
        let mut graph = Graph {
            ops,
            features,
            head,
            slots: 0,
            ahead: [false; MAX_OPS],
            on_demand: [u8::MAX; MAX_OPS],
        };
        graph.assign_slots().ok_or(op_error(
            n,
            "buffers",
            MAX_SLOTS as i64,
            MAX_SLOTS as i64 + 1,
        ))?;
        graph.mark_streaming();
        Ok(graph)
    }

    /// The ops in topological order.
    pub fn ops(&self) -> &[Op] {
        &self.ops
    }

    /// Index of the op whose output is the feature map F (the feature net's last op).
    pub fn features(&self) -> usize {
        self.features
    }

    /// Index of the attention head (K logits), for attention models.
    pub fn head(&self) -> Option<usize> {
        self.head
    }

    /// Number of activation buffers a run needs.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// Sets op `i`'s output zero point (version-1 graphs take them from the layer records).
    pub fn set_zero(&mut self, i: usize, zero: i8) {
        if let Some(op) = self.ops.get_mut(i) {
            op.zero = zero;
        }
    }

    /// Channels of an op's main input: the level's (`level_channels`) or the input op's.
    pub fn input_channels(&self, op: &Op, level_channels: usize) -> usize {
        match op.input {
            Input::Level => level_channels,
            Input::Op(j) => self.ops.get(j).map_or(0, |o| o.channels),
        }
    }

    /// Whether the streamed schedule computes op `i`'s rows as soon as its input holds them,
    /// not when a consumer first needs them: a 1×1 conv (no look-ahead) of the same net with
    /// fewer channels than its input, where that input has another consumer too — a skip
    /// connection's projection. Why: the projection is read late (by a decoder concat), so run
    /// on demand it kept its wider input for all of that lag; run ahead, the input is freed as
    /// soon as its other readers pass, and the lag is held at the projection's width. A model
    /// with a 24→8 projection on its first skip held 18 rows of 24 channels; ahead, 3 of them
    /// and 19 of 8 (−33 KB of 295 KB at 160×120). Which op computes a row when does not change
    /// any value.
    pub fn runs_ahead(&self, i: usize) -> bool {
        self.ahead.get(i).copied().unwrap_or(false)
    }

    /// The consumer whose next row, once its other input is ready for it, is the only time the
    /// streamed schedule computes op `i`'s rows (not as soon as the level holds them), if op `i`
    /// is such an op: it reads the level alone (no second input), is neither F nor the head,
    /// and has exactly one consumer. Why: its input is never held (each reader of the level
    /// keeps its own window, made again from the caller's image), so computing late holds
    /// nothing, while computing early held its output until a late consumer came: the MCU
    /// model's `full` (3×3, 12 channels at full resolution) held 8 rows for the decoder conv
    /// that reads it after the deep path, 13 KB of 312 KB at 160×120. One consumer, so the
    /// test per wave is one lookup (with every consumer scanned it cost 0.4 % of the MCU
    /// model's instructions on the M7). Which op computes a row when does not change any value.
    pub fn on_demand(&self, i: usize) -> Option<usize> {
        self.on_demand
            .get(i)
            .filter(|&&c| c != u8::MAX)
            .map(|&c| usize::from(c))
    }

    /// Marks the ops the streamed schedule runs ahead ([`Graph::runs_ahead`]) and on demand
    /// ([`Graph::on_demand`]).
    fn mark_streaming(&mut self) {
        let mut on_demand = [u8::MAX; MAX_OPS];
        for (i, op) in self.ops.iter().enumerate() {
            let mut consumers = self.consumers(i);
            if let (Some(c), None) = (consumers.next(), consumers.next()) {
                if op.input == Input::Level
                    && op.second().is_none()
                    && i != self.features
                    && self.head != Some(i)
                {
                    // MAX_OPS ≤ 255: an op index fits u8 and is never u8::MAX.
                    on_demand[i] = c as u8;
                }
            }
        }
        self.on_demand = on_demand;
        let mut ahead = [false; MAX_OPS];
        for (i, op) in self.ops.iter().enumerate() {
            let OpKind::Conv { kernel: 1, .. } = op.kind else {
                continue;
            };
            let Input::Op(j) = op.input else {
                continue;
            };
            let input = &self.ops[j];
            if input.net == op.net && op.channels < input.channels && self.consumers(j).count() >= 2
            {
                ahead[i] = true;
            }
        }
        self.ahead = ahead;
    }

    /// The ops that read op `i`'s output, as main or second input.
    pub(crate) fn consumers(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        self.ops.iter().enumerate().filter_map(move |(j, op)| {
            (op.input == Input::Op(i) || op.second() == Some(i)).then_some(j)
        })
    }

    /// Gives every op a slot. An in-place op takes its consumed tensor's slot when that tensor
    /// dies there (and, for a residual conv, the main input lives elsewhere); any other op the
    /// lowest slot whose tenants are all dead before it. The feature output F is copied out for
    /// the fusion when it is computed, so it dies at its last consumer in the graph.
    fn assign_slots(&mut self) -> Option<()> {
        let n = self.ops.len();
        let mut last_use = [0usize; MAX_OPS];
        for i in 0..n {
            last_use[i] = self.consumers(i).max().unwrap_or(i);
        }
        let mut busy_until = [0usize; MAX_SLOTS];
        let mut used = 0;
        for i in 0..n {
            let op = self.ops[i];
            let slot_of = |input: Input, ops: &[Op]| match input {
                Input::Op(j) => Some(ops[j].slot),
                Input::Level => None,
            };
            let consumed = match (op.kind, op.input) {
                (
                    OpKind::Conv {
                        residual: Some(r), ..
                    },
                    _,
                ) => Some(r),
                (OpKind::Relu, Input::Op(j)) => Some(j),
                _ => None,
            };
            let reuse = consumed.filter(|&r| {
                let main_elsewhere = matches!(op.kind, OpKind::Relu)
                    || slot_of(op.input, &self.ops) != Some(self.ops[r].slot);
                last_use[r] == i && main_elsewhere
            });
            let slot = match reuse {
                Some(r) => self.ops[r].slot,
                None => {
                    let free = (0..MAX_SLOTS).find(|&s| s >= used || busy_until[s] < i)?;
                    used = used.max(free + 1);
                    free
                }
            };
            busy_until[slot] = busy_until[slot].max(last_use[i]);
            self.ops[i].slot = slot;
        }
        self.slots = used;
        Some(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::format::{InputKind, InputNorm, NormRounding};

    fn header(variant: Variant, fb: u8, ab: u8, k: u8) -> Header {
        Header {
            total_len: 0,
            variant,
            input: InputKind::Rgb,
            channels: 8,
            scale_count: k,
            feature_blocks: fb,
            attention_blocks: ab,
            scale_num: [1, 2, 0, 0],
            scale_den: [1, 1, 0, 0],
            layer_count: 0,
            layer_table_offset: 0,
            fusion_offset: 0,
            softmax_offset: 0,
            version: crate::format::VERSION_1,
            normalize: false,
            input_norm: InputNorm::None,
            norm_rounding: NormRounding::Nearest,
            op_count: 0,
            op_table_offset: 0,
        }
    }

    #[test]
    fn attention_layout_walks_the_layer_table_in_order() {
        let g = Graph::from_header(&header(Variant::Attention, 2, 1, 2)).unwrap();
        let layers: heapless::Vec<usize, MAX_OPS> =
            g.ops().iter().filter_map(|op| op.layer()).collect();
        assert_eq!(&layers[..], &[0, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(g.features(), 4);
        assert_eq!(g.ops()[5].kind, OpKind::Relu);
        assert_eq!(g.ops()[5].input, Input::Op(4));
        assert_eq!(g.head(), Some(8));
        assert_eq!(g.ops()[8].channels, 2);
        // Residual blocks ping-pong between two buffers; second convs write in place.
        let slots: heapless::Vec<usize, MAX_OPS> = g.ops().iter().map(|op| op.slot).collect();
        assert_eq!(&slots[..], &[0, 1, 0, 1, 0, 0, 1, 0, 1]);
        assert_eq!(g.slots(), 2);
    }

    #[test]
    fn single_has_no_attention_ops() {
        let g = Graph::from_header(&header(Variant::Single, 5, 0, 1)).unwrap();
        assert_eq!(g.ops().len(), 11);
        assert!(g.ops().iter().all(|op| op.net == Net::Feature));
        assert_eq!(g.features(), 10);
        assert_eq!(g.head(), None);
        assert_eq!(g.slots(), 2);
    }

    #[test]
    fn largest_version_1_graph_fits() {
        let g = Graph::from_header(&header(Variant::Attention, 8, 8, 2)).unwrap();
        assert_eq!(g.ops().len(), 35);
    }
}
